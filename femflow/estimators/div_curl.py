"""Div-curl regularisation, first and second order (thesis §5.1, eqs. 5.4–5.6).

First order (5.4), at one linearisation of the symmetric data term, for the
*total* field u = (u, v)::

    J(u) = ∫_{Ω∖Ω₀} (Ix (u − u0) + Iy (v − v0) + It)² dx
           + α ∫ (div u)² dx + β ∫ (curl u)² dx [+ ε ∫ |∇u|² dx]

Second order (5.6), with auxiliary fields ξ ≈ div u and ω ≈ curl u (the
mollified form of ``∫ α|∇ div u|² + β|∇ curl u|²``, eq. 5.5)::

    E(u, ξ, ω) = ∫_{Ω∖Ω₀} (…)² dx + λ ∫ (div u − ξ)² + (curl u − ω)² dx
                 + μ ∫ |∇ξ|² + |∇ω|² dx [+ ε ∫ |∇u|² dx]

minimised alternately (Corpetti, Mémin & Pérez 2002; ``scheme="alternating"``)
or jointly (``scheme="coupled"``, default, see :class:`SecondOrderSolver`): the u-step is a
first-order div-curl problem with right-hand side ``λ(Bdᵀξ + Bcᵀω)``, the
ξ- and ω-steps are the SPD Helmholtz problems ``(λM + μK) ξ = λ Bd u``,
``(λM + μK) ω = λ Bc u``.  Each step minimises E exactly in its block, so E
decreases monotonically within one linearisation (CG from the previous
iterate also decreases the quadratic energy at every iteration); the energy
per alternation is recorded in ``info`` and a rise is reported as a warning.

Discretisation: Q1 on the pixel grid, exact div/curl matrices of
:mod:`femflow.fem.forms.divcurl`, data term with nodal (lumped) quadrature
as in Horn–Schunck; unknowns interleaved per node.  First order and the
alternating scheme use AMG-preconditioned CG (hierarchy built once per
pyramid level); the coupled second-order scheme uses CG with a block
factorisation whose velocity part is one V-cycle of the pixel-grid
multigrid of Horn–Schunck (:meth:`SecondOrderSolver._coupled_grid`).  The
optional ε term (default 0) is a small first-order stabiliser for regions
without texture: D + C alone controls a Q1 field only up to a 4-dimensional
kernel (translations, the linear field (x, −y) and the shear (y, x)).

Parameters and the thesis: the thesis ran an external implementation of the
second-order scheme with ``λ₁ = 0.5, λ₂ = 0.05`` in its own gray-value
scaling; femflow scales gray values to [0, 1] (as for H&S, λ = 5·10⁻³), so
the defaults here keep the thesis' ratio λ/μ = 10 and choose the magnitude
on femflow's own turbulent pair (docs/turbulence.md gives the sweep).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, replace
from functools import partial

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._validate import check_positive
from ..fem import grid as fgrid
from ..fem import multigrid, solvers
from ..fem.forms.divcurl import grid_divcurl_operators
from ..flow import Flow
from ..imaging.warp import warp
from .coarse_to_fine import DERIVATIVE_SIGMA, ROBUST_DATA_EPS2, Linearisation, coarse_to_fine
from .horn_schunck import (
    hold_at_rest,
    pointwise_data_blocks,
    repair_estimate,
    rest_nodes,
    solve_with_boundary,
)

log = logging.getLogger(__name__)

__all__ = ["estimate_div_curl", "estimate_second_order", "DivCurlSolver", "SecondOrderSolver",
           "DEFAULT_ALPHA", "DEFAULT_BETA", "DEFAULT_COUPLING", "DEFAULT_SMOOTHNESS_2ND",
           "DEFAULT_RTOL_2ND", "DEFAULT_COARSE_RTOL_2ND", "DEFAULT_RTOL_DIVCURL", "schur_weight",
           "interleave", "nodal_div_curl"]

#: first-order defaults: α ≫ β (2-D projections of incompressible flows have small div)
DEFAULT_ALPHA = 0.5
DEFAULT_BETA = 2e-3
#: second-order defaults (λ, μ of eq. 5.6), ratio λ/μ = 10 as the thesis' λ₁/λ₂
DEFAULT_COUPLING = 0.1
DEFAULT_SMOOTHNESS_2ND = 1e-2
#: second-order CG tolerances: finest level, coarser levels (docs/speed.md, "Second order")
DEFAULT_RTOL_2ND = 1e-2
DEFAULT_COARSE_RTOL_2ND = 5e-2
#: CG tolerance of first-order div-curl per linearisation.  10⁻⁶ before; at 10⁻³ the
#: endpoint error moved by ≤ 0.05 % (Cemagref-like seeds 2006 / 7: 0.07325 → 0.07329,
#: 0.08746 → 0.08748 px; FLUID DNS 0.07931 → 0.07928) and the estimate took 45–52 %
#: less CPU (682 → 264 CG iterations); 10⁻² cost +0.6–1.0 % error
DEFAULT_RTOL_DIVCURL = 1e-3


def interleave(A: sp.spmatrix, n: int) -> sp.csr_matrix:
    """Reorder a component-blocked ``(2n, 2n)`` matrix to node-interleaved ``(u_i, v_i)`` order."""
    perm = np.arange(2 * n).reshape(2, n).T.ravel()  # interleaved index 2k+c -> blocked c*n+k
    return sp.csr_matrix(A)[perm][:, perm].tocsr()


def _interleave_cols(B: sp.spmatrix, n: int) -> sp.csr_matrix:
    perm = np.arange(2 * n).reshape(2, n).T.ravel()
    return sp.csr_matrix(B)[:, perm].tocsr()


def nodal_div_curl(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Q1 divergence and curl of ``(u, v)``, L²-projected onto Q1 with the lumped mass.

    Returns two ``(H, W)`` arrays ``M_L⁻¹ Bd u`` and ``M_L⁻¹ Bc u``.
    """
    shape = u.shape
    ops = grid_divcurl_operators(shape)
    m = fgrid.grid_operators(shape).m_lumped
    x = np.concatenate([u.ravel(), v.ravel()])
    return (ops.Bd @ x / m).reshape(shape), (ops.Bc @ x / m).reshape(shape)


def _data_blocks(lin: Linearisation, ops_m: np.ndarray, at_rest: np.ndarray | None = None):
    """Data-term blocks ``(N, 2, 2)``, interleaved rhs and data-energy function (lumped).

    ``at_rest`` (flat bool, :func:`~femflow.estimators.horn_schunck.rest_nodes`): nodes
    pulled to u = 0 (``boundary="no-slip"``); the pull is part of the data energy.
    """
    n = lin.shape[0] * lin.shape[1]
    weight = ops_m * lin.valid.ravel()
    blocks, rhs = pointwise_data_blocks(lin, weight, False)
    pull = None if at_rest is None else hold_at_rest(blocks, rhs, at_rest, ops_m)
    ix, iy = lin.Ix.ravel(), lin.Iy.ravel()
    r0 = (lin.Ix * lin.u0 + lin.Iy * lin.v0 - lin.It).ravel()

    def energy(x):
        x = x.reshape(n, 2)
        e = float(np.sum(weight * (ix * x[:, 0] + iy * x[:, 1] - r0) ** 2))
        if pull is not None:
            e += float(np.sum(pull * (x[at_rest] ** 2).sum(axis=1)))
        return e

    return blocks, rhs.ravel(), energy


def _data(lin: Linearisation, ops_m: np.ndarray, at_rest: np.ndarray | None = None):
    """Interleaved data-term block matrix, rhs, and the data-energy function (lumped quadrature)."""
    blocks, rhs, energy = _data_blocks(lin, ops_m, at_rest)
    return multigrid.block_diagonal(blocks).tocsr(), rhs, energy


def schur_weight(coupling: float, smoothness: float, data: float) -> float:
    """Weight w of the second-order preconditioner's ``data + w K ⊗ I`` (see SecondOrderSolver).

    Eliminating ξ, ω from (5.6) leaves, for Fourier modes of wavenumber k far
    from the border, the u-operator ``d + λμk⁴ / (λ + μk²)`` (d: data term):
    fourth order where the data term does not dominate.  The second-order
    ``d + w k²`` meets it where ``μk⁴ ≈ d``, i.e. ``w ≈ √(dμ)``.  Measured on a
    256² turbulent pair (docs/turbulence.md): ``w = c√(dμ)`` with c = 1 / 2 / 3 / 4
    took 178 / 141 / 136 / 132 CG iterations over the whole estimate, w = λ
    1.6–1.7× more per fine-level linearisation than λ/3; c = 2 is used, and w
    never exceeds λ.
    """
    w = 2.0 * np.sqrt(max(float(data), 0.0) * smoothness)
    return float(min(coupling, max(w, 1e-3 * coupling)))


def _solve(A, b, x0, cache, key, rtol, maxiter, block_size, rebuild_ratio=2.0):
    """AMG-CG with a hierarchy cached per level under ``key`` (rebuilt when it degrades)."""
    rebuilt = False
    if key not in cache:
        cache[key] = solvers.amg(A, block_size=block_size)
        rebuilt = True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        x, info = solvers.solve_spd(A, b, x0=x0, M=cache[key], rtol=rtol, maxiter=maxiter)
    ref = cache.setdefault(key + "_ref", max(info.iterations, 5))
    if not rebuilt and (info.iterations > rebuild_ratio * ref or not info.converged):
        cache[key] = solvers.amg(A, block_size=block_size)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            x, info2 = solvers.solve_spd(A, b, x0=x, M=cache[key], rtol=rtol, maxiter=maxiter)
        info = solvers.SolveInfo(info.iterations + info2.iterations, info2.residual,
                                 info2.converged, info2.method, info.time + info2.time)
        cache[key + "_ref"] = max(info2.iterations, 5)
    return x, info


def _level_ops(shape, cache):
    if "ops" not in cache:
        n = shape[0] * shape[1]
        dc = grid_divcurl_operators(shape)
        g = fgrid.grid_operators(shape)
        cache["ops"] = dict(
            n=n, D=interleave(dc.D, n), C=interleave(dc.C, n),
            Bd=_interleave_cols(dc.Bd, n), Bc=_interleave_cols(dc.Bc, n),
            Kv=sp.kron(g.K, sp.eye(2), format="csr"), K=g.K, M=g.M, m=g.m_lumped,
            shape=tuple(shape))
    return cache["ops"]


def _second_order_ops(shape, cache, lam: float, mu: float, eps: float) -> dict:
    """Per-level matrices of the second-order system (5.6), built straight in interleaved order.

    ``D + C = K ⊗ I₂ + E`` (E: the u–v coupling of ``2∫det ∇u``, a border-only term,
    ``E_uv = G_y ⊗ G_xᵀ − G_yᵀ ⊗ G_x``; applied as the scalar K on the ``(N, 2)``
    field plus E, :func:`_dc_apply`), ``B = −λ [Bd; Bc]`` with
    ``Bd = [M_y ⊗ G_x, G_y ⊗ M_x]``, ``Bc = [−G_y ⊗ M_x, M_y ⊗ G_x]`` — the same
    Kronecker factors as :func:`femflow.fem.forms.divcurl.grid_divcurl_operators`
    (equal to it, tested), without its component-blocked copies.
    """
    if "so_ops" in cache:
        return cache["so_ops"]
    from ..fem.forms.divcurl import line_gradient

    H, W = shape
    n = H * W
    g = fgrid.grid_operators(shape)
    Ky, My = fgrid.line_operators(H)
    Kx, Mx = fgrid.line_operators(W)
    Gy, Gx = line_gradient(H), line_gradient(W)
    kron = lambda a, b: sp.kron(a, b, format="csr")  # noqa: E731
    E = kron(Gy, Gx.T) - kron(Gy.T, Gx)
    E.eliminate_zeros()
    gx, gy = kron(My, Gx), kron(Gy, Mx)
    S = (lam * g.M + mu * g.K).tocsr()
    # B and Bᵀ are applied through the scalar gx, gy on (N, 2) arrays (_b_apply, _bt_apply:
    # half the matrix entries read of the 2N × 2N CSR B); the assembled B for the other paths
    ops = dict(n=n, shape=tuple(shape), m=g.m_lumped, M=g.M, K=g.K, E=E, ET=E.T.tocsr(),
               lam=lam, eps=eps, gx=gx, gy=gy, gxT=gx.T.tocsr(), gyT=gy.T.tocsr(), S=S,
               sinv=np.tile(1.0 / S.diagonal(), 2))
    cache["so_ops"] = ops
    return ops


def _b_matrices(ops: dict) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """``B = −λ[Bd; Bc]`` (interleaved columns) and ``Bᵀ`` assembled, built once per level."""
    if "B" not in ops:
        gx, gy = ops["gx"], ops["gy"]
        kron = lambda a, b: sp.kron(a, b, format="csr")  # noqa: E731
        cu, cv = sp.csr_matrix(np.array([[1.0, 0.0]])), sp.csr_matrix(np.array([[0.0, 1.0]]))
        Bd = kron(gx, cu) + kron(gy, cv)
        Bc = kron(-gy, cu) + kron(gx, cv)
        B = (-ops["lam"] * sp.vstack([Bd, Bc])).tocsr()
        B.eliminate_zeros()
        ops["B"], ops["BT"] = B, B.T.tocsr()
    return ops["B"], ops["BT"]


def _joint_matrix(ops: dict, A: sp.spmatrix, fmt: str) -> sp.spmatrix:
    """The assembled joint (u, ξ, ω) Hessian ``[[A, Bᵀ], [B, S ⊗ I]]`` of second order."""
    B, BT = _b_matrices(ops)
    return sp.bmat([[A, BT], [B, sp.block_diag([ops["S"], ops["S"]])]], format=fmt)


def _b_apply(ops: dict, y: np.ndarray) -> np.ndarray:
    """``B y`` for interleaved ``y`` (2N,): ``−λ(Bd y, Bc y)`` blocked (ξ part, ω part).

    ``Bd y = gx u + gy v`` and ``Bc y = gx v − gy u``: two products of the scalar
    gx, gy with the (N, 2) field.
    """
    Y = y.reshape(-1, 2)
    n = Y.shape[0]
    GX, GY = ops["gx"] @ Y, ops["gy"] @ Y
    out = np.empty(2 * n)
    np.add(GX[:, 0], GY[:, 1], out=out[:n])
    np.subtract(GX[:, 1], GY[:, 0], out=out[n:])
    out *= -ops["lam"]
    return out


def _bt_apply(ops: dict, s: np.ndarray) -> np.ndarray:
    """``Bᵀ s`` for blocked ``s = (ξ, ω)`` (2N,), interleaved result (2N,)."""
    n = s.size // 2
    S2 = np.empty((n, 2))
    S2[:, 0], S2[:, 1] = s[:n], s[n:]
    GX, GY = ops["gxT"] @ S2, ops["gyT"] @ S2
    out = np.empty((n, 2))
    np.subtract(GX[:, 0], GY[:, 1], out=out[:, 0])
    np.add(GY[:, 0], GX[:, 1], out=out[:, 1])
    out *= -ops["lam"]
    return out.ravel()


def _s_apply(ops: dict, v: np.ndarray) -> np.ndarray:
    """``(S ⊗ I) v`` on the blocked ``(ξ, ω)`` (2N,): one product with an (N, 2) array."""
    n = v.size // 2
    return (ops["S"] @ v.reshape(2, n).T).T.ravel()


#: second order (coupled, grid preconditioner): levels up to this many pixels are solved
#: by a sparse LU of the joint system instead of CG (32²: 4096 unknowns)
DIRECT_LEVEL_PIXELS = 32 * 32
#: a small level's LU factor is reused as the CG preconditioner of its later
#: linearisations, to ``rtol`` / this factor …
DIRECT_REUSE_TIGHTEN = 10.0
#: … and replaced by a new factorisation when CG needs more iterations than this
DIRECT_REUSE_ITERATIONS = 8

#: above λ/μ = this ratio the preconditioner replaces S⁻¹ by Chebyshev-accelerated Jacobi
#: steps instead of one Jacobi step (128² turbulent pair: λ/μ = 100 took 1161 → 196 and
#: 194 → 65 CG iterations with 3 steps, 3.9× / 2× less time; at λ/μ = 10 fewer
#: iterations, 141 → 101 at 256², but no less time)
_CHEBYSHEV_RATIO = 30.0
_CHEBYSHEV_STEPS = 3


def _helmholtz_jacobi_interval(lam: float, mu: float) -> tuple[float, float]:
    """Spectral interval of the Jacobi-scaled ``S = λM + μK`` on the pixel grid (5 % margin).

    From the Fourier symbol of the interior rows: ``m(θ) = (2 + cos θ)/3`` and
    ``k(θ) = 2(1 − cos θ)`` per axis, ``M = m m``, ``K = k m + m k``, diagonal
    ``λ 4/9 + μ 8/3`` (unit spacing).
    """
    th = np.linspace(0.0, np.pi, 201)
    m1, k1 = (2.0 + np.cos(th)) / 3.0, 2.0 * (1.0 - np.cos(th))
    sym = (lam * np.outer(m1, m1) + mu * (np.outer(k1, m1) + np.outer(m1, k1)))
    sym /= lam * 4.0 / 9.0 + mu * 8.0 / 3.0
    return 0.95 * float(sym.min()), 1.05 * float(sym.max())


def _ru_apply(ops: dict, x: np.ndarray, stab: bool = True) -> np.ndarray:
    """``(λ(D + C) + εK ⊗ I₂) x`` for interleaved x (``stab=False``: without the ε term)."""
    X = x.reshape(-1, 2)
    out = ops["K"] @ X
    out *= ops["lam"] + (ops["eps"] if stab else 0.0)
    if ops["E"].nnz:
        out[:, 0] += ops["lam"] * (ops["E"] @ X[:, 1])
        out[:, 1] += ops["lam"] * (ops["ET"] @ X[:, 0])
    return out.ravel()


def _ru_matrix(ops: dict) -> sp.csr_matrix:
    """``λ(D + C) + εK ⊗ I₂`` assembled (interleaved; for the AMG and alternating paths)."""
    if "Ru" not in ops:
        up = sp.csr_matrix(([1.0], ([0], [1])), (2, 2))
        lo = sp.csr_matrix(([1.0], ([1], [0])), (2, 2))
        lam, eps = ops["lam"], ops["eps"]
        ops["Ru"] = (sp.kron((lam + eps) * ops["K"], sp.eye(2)) + sp.kron(lam * ops["E"], up)
                     + sp.kron(lam * ops["ET"], lo)).tocsr()
    return ops["Ru"]


#: ``preconditioner="auto"`` of first-order div-curl takes the grid multigrid up to this
#: weight ratio max(α, β)/min(α, β) and AMG above (Cemagref-like 256² pair, rtol 10⁻⁶, CPU
#: time grid / AMG: 0.30 at α = β, 0.53 at 10, 1.12 at 50, 1.25 at 250; docs/speed.md)
GRID_WEIGHT_RATIO = 30.0


def divcurl_weight(alpha: float, beta: float) -> float:
    """Weight w of the first-order grid preconditioner ``data + w K ⊗ I`` (DivCurlSolver).

    ``αD + βC`` lies between ``min(α, β)(D + C)`` and ``max(α, β)(D + C)``, and
    ``D + C = K ⊗ I + E`` (E a border term): the geometric mean ``√(αβ)`` splits the
    spectral distance evenly, a condition number ``√(max/min)`` on either side.
    """
    return float(np.sqrt(alpha * beta))


@dataclass
class DivCurlSolver:
    """Per-level solve of first-order div-curl (5.4), plugged into :func:`coarse_to_fine`.

    Parameters
    ----------
    alpha, beta : float
        α (divergence) and β (curl) weights of (5.4).
    stabilisation : float
        ε of an optional ``ε ∫|∇u|²`` term (0 = pure div-curl).
    rtol, maxiter : float, int
        CG tolerance and iteration cap per linearisation.
    preconditioner : {"auto", "grid", "amg"}
        ``"auto"`` (default): ``"grid"`` if the weight ratio ``max(α, β)/min(α, β)``
        (ε added to both) is at most :data:`GRID_WEIGHT_RATIO`, else ``"amg"``.
        ``"grid"``: CG on the exact operator (the assembled regulariser
        ``αD + βC [+ εK ⊗ I]`` plus the block-diagonal data term, never summed into
        one matrix), preconditioned by one V-cycle of the pixel-grid multigrid of
        Horn–Schunck (:class:`femflow.fem.multigrid.GridMultigrid`) for
        ``data + (w + ε) K ⊗ I`` with ``w = √(αβ)`` (:func:`divcurl_weight`),
        spectrally equivalent for moderate α/β (CG iterations grow like
        ``(α/β)^¼``: 451 at α = β, 1737 at α/β = 250 on a 256² pair where AMG
        takes 336–685); no per-linearisation setup but a sum of the data blocks
        down the levels.  ``"amg"``: smoothed-aggregation
        AMG on the assembled matrix (hierarchy cached per level, rebuilt when it
        degrades).
    boundary, rest_bodies
        Wall condition at the bodies of the driver's mask, as for
        :class:`~femflow.estimators.horn_schunck.HornSchunckSolver`: ``"no-slip"`` holds
        the bodies (or those in ``rest_bodies``) at rest on the finest level.
    """

    alpha: float = DEFAULT_ALPHA
    beta: float = DEFAULT_BETA
    stabilisation: float = 0.0
    rtol: float = DEFAULT_RTOL_DIVCURL
    maxiter: int = 500
    preconditioner: str = "auto"
    boundary: str = "natural"
    rest_bodies: np.ndarray | None = None

    def resolved_preconditioner(self) -> str:
        """``"grid"`` or ``"amg"``: what ``preconditioner`` (possibly ``"auto"``) means here."""
        if self.preconditioner != "auto":
            return self.preconditioner
        a, b = self.alpha + self.stabilisation, self.beta + self.stabilisation
        return "grid" if max(a, b) <= GRID_WEIGHT_RATIO * min(a, b) else "amg"

    def _regulariser(self, shape, cache):
        if "R" not in cache:
            n = shape[0] * shape[1]
            dc = grid_divcurl_operators(shape)
            R = self.alpha * dc.D + self.beta * dc.C
            if self.stabilisation > 0:
                K = fgrid.grid_operators(shape).K
                R = R + self.stabilisation * sp.block_diag([K, K])
            cache["R"] = interleave(R, n)
            cache["m"] = fgrid.grid_operators(shape).m_lumped
        return cache["R"]

    def __call__(self, lin: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        shape = lin.shape
        R = self._regulariser(shape, cache)
        x0 = np.stack([state["u"].ravel(), state["v"].ravel()], axis=1).ravel()
        at_rest = rest_nodes(lin, self.boundary, self.rest_bodies)
        if self.resolved_preconditioner() == "grid":
            if "gmg" not in cache:
                w = divcurl_weight(self.alpha, self.beta) + self.stabilisation
                cache["gmg"] = multigrid.GridMultigrid(shape, [w, w])
            g = cache["gmg"]
            g.release()  # the previous blocks go before the new ones come
            blocks, rhs, _ = _data_blocks(lin, cache["m"], at_rest)
            g.update(blocks)
            Dm = multigrid.block_diagonal(blocks)

            def matvec(x):
                x = np.asarray(x, dtype=np.float64).ravel()
                out = R @ x
                out += Dm @ x
                return out

            A = spla.LinearOperator(R.shape, matvec=matvec, dtype=np.float64)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                x, info = solvers.solve_spd(A, rhs, x0=x0, M=g.preconditioner, rtol=self.rtol,
                                            maxiter=self.maxiter)
            info = solvers.SolveInfo(info.iterations, info.residual, info.converged,
                                     "cg+grid", info.time)
            del blocks, Dm
        else:
            Dd, rhs, _ = _data(lin, cache["m"], at_rest)
            A = (R + Dd).tocsr()
            x, info = _solve(A, rhs, x0, cache, "amg", self.rtol, self.maxiter, 2)
        x = x.reshape(-1, 2)
        out = dict(state)
        out["u"], out["v"] = x[:, 0].reshape(shape), x[:, 1].reshape(shape)
        rec = {"iterations": info.iterations, "residual": info.residual,
               "converged": info.converged}
        if not info.converged:
            rec["warning"] = (f"div-curl CG did not converge at level {lin.level} (cut-off "
                              f"{lin.cutoff:.3f}): relative residual {info.residual:.2e} after "
                              f"{info.iterations} iterations")
        return out, rec


@dataclass
class SecondOrderSolver:
    """Per-level alternating minimisation of the second-order div-curl energy (5.6).

    Parameters
    ----------
    coupling : float
        λ of (5.6): ties div u to ξ and curl u to ω.
    smoothness : float
        μ of (5.6): first-order smoothness of ξ and ω.
    alternations : int
        (ξ, ω)-step + u-step cycles per linearisation.
    stabilisation : float
        ε of an optional ``ε ∫|∇u|²`` term (0 = pure eq. 5.6).
    rtol, maxiter : float, int
        CG tolerance and iteration cap of each sub-solve (finest pyramid level).
    coarse_rtol : float or None
        CG tolerance on the coarser pyramid levels and, for the coupled scheme,
        on the finest level's filtered scale-space steps (None = ``rtol``).
    scheme : {"alternating", "coupled"}
        ``"alternating"``: the thesis' block minimisation (ξ, ω)-step / u-step.
        ``"coupled"``: CG on the joint SPD system in (u, ξ, ω) (E is jointly
        quadratic at a linearisation); same minimiser, and CG also decreases E
        monotonically.
    preconditioner : {"grid", "amg"}
        Of the coupled scheme.  ``"grid"``: the block factorisation of
        :meth:`_coupled_grid` with the pixel-grid multigrid
        (:mod:`femflow.fem.multigrid`); ``"amg"``: the earlier block-diagonal
        preconditioner (smoothed-aggregation AMG on the assembled u-block, grid
        multigrid on the (ξ, ω) block) — same system, 3–6× slower.
    boundary, rest_bodies
        Wall condition at the bodies of the driver's mask, as for
        :class:`DivCurlSolver`.
    """

    coupling: float = DEFAULT_COUPLING
    smoothness: float = DEFAULT_SMOOTHNESS_2ND
    alternations: int = 3
    stabilisation: float = 0.0
    rtol: float = DEFAULT_RTOL_2ND
    maxiter: int = 500
    scheme: str = "alternating"
    preconditioner: str = "grid"
    coarse_rtol: float | None = None
    boundary: str = "natural"
    rest_bodies: np.ndarray | None = None

    def energy_parts(self, x, xi, om, ops, data_energy) -> dict:
        """Terms of E (5.6) at interleaved ``x`` and nodal ``ξ``, ``ω``."""
        lam, mu = self.coupling, self.smoothness
        s = np.concatenate([xi, om])
        # λ∫(div u − ξ)² + (curl u − ω)² = λ xᵀ(D + C)x + 2 sᵀ B x + λ(ξᵀMξ + ωᵀMω)
        # with B = −λ[Bd; Bc] (exact Q1 integrals)
        cpl = (x @ _ru_apply(ops, x, stab=False) + 2 * (s @ _b_apply(ops, x))
               + lam * (xi @ (ops["M"] @ xi) + om @ (ops["M"] @ om)))
        smo = xi @ (ops["K"] @ xi) + om @ (ops["K"] @ om)
        parts = {"data": data_energy(x), "coupling": float(cpl),
                 "smoothness": mu * float(smo)}
        if self.stabilisation > 0:
            X = x.reshape(-1, 2)
            parts["stabilisation"] = self.stabilisation * float(np.sum(X * (ops["K"] @ X)))
        parts["total"] = sum(parts.values())
        return parts

    def __call__(self, lin: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        # only the finest level's unfiltered linearisation is the result; every earlier one
        # (coarser levels, and for the coupled scheme the finest level's filtered scale-space
        # steps) starts the next.  The alternating scheme's sub-solves do not converge the
        # joint system per linearisation, and loosening its filtered steps cost it 18–20 %
        # (FLUID DNS 0.0915 → 0.1087 px), so it keeps rtol there.
        filtered = self.scheme == "coupled" and not lin.unfiltered
        if (self.coarse_rtol is not None and self.coarse_rtol != self.rtol
                and (lin.level > 0 or filtered)):
            return replace(self, rtol=self.coarse_rtol)._step(lin, state, cache)
        return self._step(lin, state, cache)

    def _step(self, lin: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        shape = lin.shape
        lam, mu = self.coupling, self.smoothness
        ops = _second_order_ops(shape, cache, lam, mu, self.stabilisation)
        S = ops["S"]
        x = np.stack([state["u"].ravel(), state["v"].ravel()], axis=1).ravel()
        xi = state.get("divergence", np.zeros(shape)).ravel().copy()
        om = state.get("vorticity", np.zeros(shape)).ravel().copy()
        grid = self.scheme == "coupled" and self.preconditioner == "grid"
        if grid and "gmg_u" in cache:  # the data term stays a block diagonal (no (u, v) matrix)
            cache["gmg_u"].release()  # the previous blocks go before the new ones come
        at_rest = rest_nodes(lin, self.boundary, self.rest_bodies)
        if grid:
            blocks, rhs_data, data_energy = _data_blocks(lin, ops["m"], at_rest)
        else:
            Dd, rhs_data, data_energy = _data(lin, ops["m"], at_rest)
            A = (_ru_matrix(ops) + Dd).tocsr()
        iters, converged, resid = 0, True, 0.0
        if grid and ops["n"] <= DIRECT_LEVEL_PIXELS:
            x, xi, om, info, energies = self._coupled_direct(
                blocks, rhs_data, x, xi, om, ops, data_energy(np.zeros_like(x)), cache)
            del blocks
            iters, converged, resid = info.iterations, info.converged, info.residual
            energies = list(energies)
        elif grid:
            x, xi, om, info, energies = self._coupled_grid(
                blocks, rhs_data, x, xi, om, ops, cache, data_energy(np.zeros_like(x)))
            del blocks
            iters, converged, resid = info.iterations, info.converged, info.residual
            energies = list(energies)
        elif self.scheme == "coupled":
            energies = [self.energy_parts(x, xi, om, ops, data_energy)["total"]]
            x, xi, om, info = self._coupled(A, rhs_data, x, xi, om, ops, cache)
            energies.append(self.energy_parts(x, xi, om, ops, data_energy)["total"])
            iters, converged, resid = info.iterations, info.converged, info.residual
        else:
            energies = [self.energy_parts(x, xi, om, ops, data_energy)["total"]]
            x, xi, om, iters, converged, resid = self._alternate(A, S, rhs_data, x, xi, om, ops,
                                                                 cache, data_energy, energies)
        x = x.reshape(-1, 2)
        out = dict(state)
        out["u"], out["v"] = x[:, 0].reshape(shape), x[:, 1].reshape(shape)
        out["divergence"], out["vorticity"] = xi.reshape(shape), om.reshape(shape)
        e = np.array(energies)
        rise = float(np.max(np.diff(e) / np.maximum(np.abs(e[:-1]), 1e-300), initial=0.0))
        rec = {"iterations": iters, "residual": resid, "converged": bool(converged),
               "energy": e.tolist(), "energy_max_relative_rise": rise}
        msgs = []
        if not converged:
            msgs.append(f"second-order CG did not converge at level {lin.level} (cut-off "
                        f"{lin.cutoff:.3f}): worst relative residual {resid:.2e}")
        if rise > 1e-8:
            msgs.append(f"second-order energy rose by {rise:.2e} (relative) during the "
                        f"alternations at level {lin.level}; tighten rtol")
        if msgs:
            rec["warning"] = "; ".join(msgs)
        return out, rec

    def _alternate(self, A, S, rhs_data, x, xi, om, ops, cache, data_energy, energies):
        n = ops["n"]
        iters, converged, resid = 0, True, 0.0
        for _ in range(int(self.alternations)):
            # (b) ξ- and ω-steps: (λM + μK) ξ = λ Bd u, (λM + μK) ω = λ Bc u
            bs = -_b_apply(ops, x)  # λ Bd u, λ Bc u
            xi, i1 = _solve(S, bs[:n], xi, cache, "amg_s", self.rtol, self.maxiter, None)
            om, i2 = _solve(S, bs[n:], om, cache, "amg_s", self.rtol, self.maxiter, None)
            energies.append(self.energy_parts(x, xi, om, ops, data_energy)["total"])
            # (a) u-step: (data + λ(D + C)) u = data rhs + λ(Bdᵀ ξ + Bcᵀ ω)
            b = rhs_data - _bt_apply(ops, np.concatenate([xi, om]))
            x, i3 = _solve(A, b, x, cache, "amg_u", self.rtol, self.maxiter, 2)
            energies.append(self.energy_parts(x, xi, om, ops, data_energy)["total"])
            iters += i1.iterations + i2.iterations + i3.iterations
            converged &= i1.converged and i2.converged and i3.converged
            resid = max(resid, i1.residual, i2.residual, i3.residual)
        return x, xi, om, iters, converged, resid

    def _coupled_direct(self, blocks, rhs_data, x, xi, om, ops, c0, cache):
        """The joint (u, ξ, ω) system of :meth:`_coupled_grid` on small levels
        (≤ :data:`DIRECT_LEVEL_PIXELS`), by a sparse LU of the same matrix, assembled.

        On the coarse levels CG needed most of an estimate's iterations (FLUID DNS pair
        256²: 792 of 1009 on the 16² and 32² levels), each a preconditioner's worth of
        Python calls on a few thousand unknowns.  The first linearisation of a level is
        factorised (milliseconds); the later ones (the next warps and scale-space steps,
        whose data blocks differ a little) run CG preconditioned by that factor, to
        ``rtol``/:data:`DIRECT_REUSE_TIGHTEN`, and factorise again only if CG needs more
        than :data:`DIRECT_REUSE_ITERATIONS` iterations.  Returns as :meth:`_coupled_grid`
        (``iterations``: the CG iterations, 0 for a fresh factorisation; ``residual``:
        the true relative residual).
        """
        import time

        t0 = time.perf_counter()
        n = ops["n"]
        H = _joint_matrix(ops, _ru_matrix(ops) + multigrid.block_diagonal(blocks), "csc")
        b = np.concatenate([rhs_data, np.zeros(2 * n)])
        z0 = np.concatenate([x, xi, om])
        e_start = c0 - float(b @ z0) - float((b - H @ z0) @ z0)
        bnorm = float(np.linalg.norm(b)) or 1.0
        it, z = 0, None
        with solvers.single_threaded_blas():
            if "lu" in cache:  # the level's earlier factor as the preconditioner of CG
                lu = cache["lu"]
                M = spla.LinearOperator(H.shape, matvec=lu.solve, dtype=np.float64)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    zc, cinfo = solvers.solve_spd(H, b, x0=z0, M=M,
                                                  rtol=self.rtol / DIRECT_REUSE_TIGHTEN,
                                                  maxiter=DIRECT_REUSE_ITERATIONS)
                if cinfo.converged:
                    z, it = zc, cinfo.iterations
            if z is None:
                # symmetric positive definite: a symmetric fill-reducing order, no pivoting
                lu = spla.splu(H, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                               options={"SymmetricMode": True})
                cache["lu"] = lu
                z = lu.solve(b)
        r = b - H @ z
        e_end = c0 - float(b @ z) - float(r @ z)
        res = float(np.linalg.norm(r)) / bnorm
        info = solvers.SolveInfo(it, res, res <= self.rtol * (1 + 1e-9),
                                 "direct" if it == 0 else "cg+lu", time.perf_counter() - t0)
        return z[:2 * n], z[2 * n:3 * n], z[3 * n:], info, (e_start, e_end)

    def _coupled_grid(self, blocks, rhs_data, x, xi, om, ops, cache, c0):
        """PCG on the joint (u, ξ, ω) system with the block-factorised grid preconditioner.

        The joint Hessian is ``H = [[A, Bᵀ], [B, S ⊗ I]]`` with ``A = data + λ(D + C)
        [+ εK ⊗ I]``, ``B = −λ[Bd; Bc]``, ``S = λM + μK``.  Its exact inverse is
        ``Uᵀ diag(Σ⁻¹, S⁻¹) U`` with ``U = [[I, −Bᵀ S⁻¹], [0, I]]`` and the Schur
        complement ``Σ = A − Bᵀ S⁻¹ B``.  The preconditioner keeps that
        factorisation with two replacements: ``S⁻¹`` by its Jacobi inverse J (S is
        spectrally close to its diagonal: the scaled spectrum lies in [0.53, 1.41]
        at λ/μ = 10; above λ/μ = 30 three Chebyshev-accelerated Jacobi steps, since
        the Schur complement is then a small difference of large terms) and ``Σ⁻¹``
        by one V-cycle of the pixel-grid multigrid for ``data + (w + ε) K ⊗ I``
        (:func:`schur_weight`).  It is a congruence of an SPD block diagonal, hence SPD.

        CG runs on the exact operator.  Its product ``H y`` with a preconditioned
        residual ``y = (y₁, J(r₂ − B y₁))`` reuses the ``B y₁`` of the preconditioner,
        and ``H p`` follows from ``p = y + βp`` by the same recursion (one product with
        B fewer per iteration).  The energy (5.6) at an iterate z with residual r is
        ``E = c₀ − bᵀz − rᵀz`` (E is ``zᵀHz − 2bᵀz + c₀``, c₀ the data energy at u = 0):
        start and end energies cost no extra product.

        Returns ``x, ξ, ω, info, (E_start, E_end)``; ``info.residual`` is the relative
        norm of the recursively updated CG residual.
        """
        import time

        lam, n = self.coupling, ops["n"]
        sinv = ops["sinv"]
        if "gmg_u" not in cache:  # w from the first linearisation of the level
            d = float(np.sum(blocks[:, 0, 0] + blocks[:, 1, 1]) / np.sum(ops["m"]))
            w = schur_weight(lam, self.smoothness, d) + self.stabilisation
            cache["gmg_u"] = multigrid.GridMultigrid(ops["shape"], [w, w])
            cache["schur_weight"] = w
        g = cache["gmg_u"]  # updated with the blocks only if CG has to iterate (below)
        idx = np.arange(n + 1)
        Dm = sp.bsr_matrix((blocks, idx[:-1], idx), shape=(2 * n, 2 * n))

        def apply_s(v):  # (S ⊗ I) on the blocked (ξ, ω)
            return _s_apply(ops, v)

        def top(y1, y2):  # A y₁ + Bᵀ y₂
            out = _ru_apply(ops, y1)
            out += Dm @ y1
            out += _bt_apply(ops, y2)
            return out

        Y, HY, tmp = np.empty(4 * n), np.empty(4 * n), np.empty(4 * n)
        steps = 1 if lam <= _CHEBYSHEV_RATIO * self.smoothness else _CHEBYSHEV_STEPS
        a, c = _helmholtz_jacobi_interval(lam, self.smoothness)
        theta, delta = 0.5 * (a + c), 0.5 * (c - a)

        def jinv(v):  # J v: Jacobi, or Chebyshev-accelerated Jacobi steps, for S ⊗ I
            out = v * sinv
            if steps == 1:
                return out
            d = out / theta
            out = d.copy()
            res = v.copy()
            sigma = theta / delta
            rho = 1.0 / sigma
            for _ in range(steps - 1):
                res -= apply_s(d)
                rho_new = 1.0 / (2.0 * sigma - rho)
                d *= rho_new * rho
                d += (2.0 * rho_new / delta) * (res * sinv)
                rho = rho_new
                out += d
            return out

        def prec(r):  # preconditioned residual Y and the products HY = H Y (in place)
            s2 = jinv(r[2 * n:])
            t = _bt_apply(ops, s2)
            np.subtract(r[:2 * n], t, out=t)
            y1 = g.vcycle(t.reshape(n, 2)).ravel()
            by1 = _b_apply(ops, y1)
            Y[:2 * n] = y1
            y2 = Y[2 * n:]
            y2[:] = jinv(by1)
            np.subtract(s2, y2, out=y2)
            HY[:2 * n] = top(y1, y2)
            HY[2 * n:] = apply_s(y2)
            HY[2 * n:] += by1

        t0 = time.perf_counter()
        b = np.concatenate([rhs_data, np.zeros(2 * n)])
        z = np.concatenate([x, xi, om])
        with solvers.single_threaded_blas():
            hz = np.concatenate([top(z[:2 * n], z[2 * n:]),
                                 _b_apply(ops, z[:2 * n]) + apply_s(z[2 * n:])])
            r = b - hz
            e_start = c0 - float(b @ z) - float(r @ z)
            bnorm = float(np.linalg.norm(b)) or 1.0
            tol = self.rtol * bnorm
            rn, it = float(np.linalg.norm(r)), 0
            if rn > tol:
                g.update(blocks)
                prec(r)
                p, q = Y.copy(), HY.copy()
                rho = float(r @ Y)
                while True:
                    pq = float(p @ q)
                    if not pq > 0:  # breakdown (singular system without any data term)
                        break
                    alpha = rho / pq
                    np.multiply(p, alpha, out=tmp)
                    z += tmp
                    np.multiply(q, alpha, out=tmp)
                    r -= tmp
                    it += 1
                    rn = float(np.linalg.norm(r))
                    if rn <= tol or it >= self.maxiter:
                        break
                    prec(r)
                    rho_new = float(r @ Y)
                    beta = rho_new / rho
                    rho = rho_new
                    p *= beta
                    p += Y
                    q *= beta
                    q += HY
            e_end = c0 - float(b @ z) - float(r @ z)
        res = rn / bnorm
        info = solvers.SolveInfo(it, res, res <= self.rtol * (1 + 1e-9), "cg+grid",
                                 time.perf_counter() - t0)
        return z[:2 * n], z[2 * n:3 * n], z[3 * n:], info, (e_start, e_end)

    def _coupled(self, A, rhs_data, x, xi, om, ops, cache):
        lam = self.coupling
        n = ops["n"]
        full = _joint_matrix(ops, A, "csr")
        # block-diagonal preconditioner (preconditioner="amg"): AMG on the u-block and the
        # pixel-grid multigrid (fem.multigrid) on the (ξ, ω) block λM + μK, with λM replaced
        # by the spectrally equivalent lumped λM_L; the default "grid" path is _coupled_grid
        if "amg_u" not in cache:
            cache["amg_u"] = solvers.amg(A, block_size=2)
        if "gmg_s" not in cache:
            gs = multigrid.GridMultigrid(ops["shape"], [self.smoothness] * 2)
            gs.update(lam * ops["m"][:, None, None] * np.eye(2)[None])
            cache["gmg_s"] = gs
        Mu, Ms = cache["amg_u"], cache["gmg_s"]

        def prec(r):
            r = np.asarray(r).ravel()
            zs = Ms.vcycle(r[2 * n:].reshape(2, n).T)
            return np.concatenate([Mu @ r[:2 * n], zs.T.ravel()])

        M = spla.LinearOperator(full.shape, matvec=prec, dtype=np.float64)
        b = np.concatenate([rhs_data, np.zeros(2 * n)])
        z0 = np.concatenate([x, xi, om])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            z, info = solvers.solve_spd(full, b, x0=z0, M=M, rtol=self.rtol,
                                        maxiter=self.maxiter)
        return z[:2 * n], z[2 * n:3 * n], z[3 * n:], info


def _to_frame1(field: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Move a midpoint-grid field to the frame-1 grid: f₁(y) = f_mid(y + u₁(y)/2)."""
    out, _ = warp(field, 0.5 * u, 0.5 * v, order=1)
    return out


def _common_checks(levels, max_displacement, rtol):
    check_positive(rtol, "rtol")
    if max_displacement is not None:
        check_positive(max_displacement, "max_displacement")


def _run(im1, im2, solver, *, candidate, mask, scale_space, warps, backwarp, noise_weight,
         robust_data, derivative_sigma, boundary, levels, max_displacement, initial, progress,
         repair):
    """The shared driver run of div-curl and second order: ``solver`` through
    :func:`coarse_to_fine` with the wall condition, then the local repair
    (:func:`~femflow.estimators.horn_schunck.repair_estimate`) with the other method,
    ``candidate``, as the hypothesis."""
    run = partial(coarse_to_fine, im1, im2, scale_space=scale_space, warps=warps, mask=mask,
                  backwarp=backwarp, noise_weight=bool(noise_weight),
                  robust_data=robust_data, derivative_sigma=derivative_sigma)
    res = solve_with_boundary(run, solver, boundary, mask, levels=levels,
                              max_displacement=max_displacement, initial=initial,
                              progress=progress)
    if repair:
        res = repair_estimate(res, im1, im2, run, solver, boundary=boundary, mask=mask,
                              scale_space=scale_space, backwarp=backwarp,
                              max_displacement=max_displacement,
                              derivative_sigma=derivative_sigma, robust_data=robust_data,
                              candidates=(candidate,))
    return res


def estimate_div_curl(
    im1: np.ndarray,
    im2: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    alpha: float = DEFAULT_ALPHA,
    beta: float = DEFAULT_BETA,
    stabilisation: float = 0.0,
    levels: int | None = None,
    scale_space: int = 5,
    max_displacement: float | None = None,
    warps: int | str = "auto",
    backwarp: bool = True,
    rtol: float = DEFAULT_RTOL_DIVCURL,
    maxiter: int = 500,
    preconditioner: str = "auto",
    noise_weight: bool = True,
    robust_data: float | None = ROBUST_DATA_EPS2,
    derivative_sigma: float = DERIVATIVE_SIGMA,
    boundary: str = "natural",
    repair: bool = True,
    initial: dict | None = None,
    progress=None,
) -> Flow:
    """First-order div-curl estimate ``∫ α (div u)² + β (curl u)²`` (thesis eq. 5.4).

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames jointly scaled to [0, 1] (done by :func:`femflow.estimate`).
    mask : (H, W) bool, optional
        True = fluid; no data term elsewhere.
    alpha, beta : float
        α (divergence) and β (curl) weights; α ≫ β suits 2-D projections of
        incompressible flows.  α = β is close to Horn–Schunck with λ = α (the
        two differ by boundary terms).
    stabilisation : float
        ε of an optional ``ε ∫|∇u|²`` term.
    levels, scale_space, max_displacement, warps, backwarp, initial, progress
        As for :func:`femflow.estimators.horn_schunck.estimate`.
    rtol, maxiter : float, int
        CG tolerance (default :data:`DEFAULT_RTOL_DIVCURL`, 10⁻³) and iteration cap
        per linearisation.
    preconditioner : {"auto", "grid", "amg"}
        Of the CG (:class:`DivCurlSolver`): the pixel-grid multigrid or
        smoothed-aggregation AMG on the assembled matrix (same system); ``"auto"``
        (default) takes the grid one for weight ratios up to
        :data:`GRID_WEIGHT_RATIO` (the default α/β = 250 gets AMG).
        ``flow.info["preconditioner"]`` says which one ran.
    noise_weight : bool
        Weigh the finest data term by the measured image noise against the
        field's roughness (:func:`~femflow.estimators.coarse_to_fine.noise_level`,
        as for Horn–Schunck); clean pairs are unchanged (w = 1).  At 5 / 10 %
        noise it lowered the error by 24 / 40 % (second order) and 24 / 45 %
        (div-curl) on vortex-drift pairs (docs/turbulence.md).
    robust_data : float or None
        ε² (px²) of the finest level's robust data term, as for Horn–Schunck
        (:func:`~femflow.estimators.coarse_to_fine.outlier_weight`; default
        :data:`~femflow.estimators.coarse_to_fine.ROBUST_DATA_EPS2`, H&S's):
        pixels whose frames no local displacement matches (particles without a
        partner) lose their pull.  On 21 pairs (particles replaced, out-of-plane
        motion, turbulence, the third-party pairs with truth) it gave 0.69× the
        error of the quadratic term in the geometric mean (second order 0.72×),
        0.23–0.64× where particles were replaced; the largest losses are Quénot
        perfect 1 → 2 (+5 %; second order +10 %) and the FLUID DNS pair (+2 %)
        (docs/robustness.md, "Particles without a partner"), and for second order
        clean drifts of 25 / 30 px (+12 / +28 %; "Large displacement or large
        gradient?").  ``None`` keeps the quadratic data term (the thesis' functional).
    derivative_sigma : float
        σ (px) of the finest pyramid level's 5-tap derivative-of-Gaussian
        filters (default 0.85; the coarser levels keep the thesis' 1.0; ``1.0``
        everywhere is the thesis' filter; docs/horn_schunck.md, "Derivative filters").
    boundary : {"natural", "no-slip", "auto"}
        Condition at the bodies of ``mask``.  ``"natural"`` (default): the bodies carry
        no data and are not held (the regulariser is not cut at them yet, unlike
        Horn–Schunck's); ``"no-slip"``: on the finest level the bodies are held at rest
        (u = 0, weight :data:`~femflow.estimators.horn_schunck.NO_SLIP_WEIGHT`) — right
        for static bodies whose boundary layer the images resolve (second order, Quénot
        cylinders at twice their motion: 0.227 px without a mask, 0.214 natural, 0.095
        no-slip); ``"auto"`` chooses per body from the frames, as for Horn–Schunck
        (:func:`~femflow.estimators.horn_schunck.choose_boundary`).  For div-curl the
        default stays the free wall: with the band confidence (the cue before the band
        misfit) the choice was not reliable for it, and the misfit cue has not been
        measured on a div-curl masks table (docs/robustness.md, "Masks"); second order's
        default is ``"auto"``.  Without bodies in the mask nothing changes.
    repair : bool
        Where the estimate fails locally (an unreliable region of
        :func:`~femflow.estimators.quality.unreliable_mask`: a vortex core turning
        by ≈ 1 rad between the frames), take the second-order estimate there if its
        confidence is higher and re-run the finest levels from it, as Horn–Schunck
        does (:func:`~femflow.estimators.horn_schunck.repair_estimate`,
        ``flow.info["repair"]``; docs/robustness.md, "Local failures").  Costs
        nothing on a pair without such regions.  ``False``: the plain estimate.

    Returns
    -------
    Flow
        ``u, v`` (px/frame, frame-1 grid); ``fields["vorticity"]`` and
        ``fields["divergence"]``: Q1 curl/div of the estimate (lumped
        L² projection, 1/frame).
    """
    check_positive(alpha, "alpha")
    check_positive(beta, "beta")
    check_positive(stabilisation, "stabilisation", allow_zero=True)
    _common_checks(levels, max_displacement, rtol)
    if preconditioner not in ("auto", "grid", "amg"):
        raise ValueError(f"preconditioner must be 'auto', 'grid' or 'amg', got "
                         f"{preconditioner!r}")
    solver = DivCurlSolver(alpha=float(alpha), beta=float(beta),
                           stabilisation=float(stabilisation), rtol=float(rtol),
                           maxiter=int(maxiter), preconditioner=preconditioner)
    res = _run(im1, im2, solver, candidate="second-order", mask=mask, scale_space=scale_space,
               warps=warps, backwarp=backwarp, noise_weight=noise_weight,
               robust_data=robust_data, derivative_sigma=derivative_sigma, boundary=boundary,
               levels=levels, max_displacement=max_displacement, initial=initial,
               progress=progress, repair=repair)
    div, curl = nodal_div_curl(res.u, res.v)
    options = dict(alpha=alpha, beta=beta, stabilisation=stabilisation,
                   levels=res.info["levels"], scale_space=scale_space,
                   max_displacement=max_displacement, warps=warps, backwarp=backwarp,
                   rtol=rtol, maxiter=maxiter, preconditioner=preconditioner,
                   noise_weight=bool(noise_weight), robust_data=robust_data,
                   derivative_sigma=derivative_sigma,
                   boundary=boundary, repair=bool(repair))
    flow = res.to_flow("div-curl", options, mask=mask,
                       fields={"vorticity": curl, "divergence": div})
    flow.info["preconditioner"] = solver.resolved_preconditioner()
    return flow


def estimate_second_order(
    im1: np.ndarray,
    im2: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    coupling: float = DEFAULT_COUPLING,
    smoothness: float = DEFAULT_SMOOTHNESS_2ND,
    alternations: int = 3,
    scheme: str = "coupled",
    preconditioner: str = "grid",
    stabilisation: float = 0.0,
    levels: int | None = None,
    scale_space: int = 5,
    max_displacement: float | None = None,
    warps: int | str = "auto",
    backwarp: bool = True,
    rtol: float = DEFAULT_RTOL_2ND,
    coarse_rtol: float | None = DEFAULT_COARSE_RTOL_2ND,
    maxiter: int = 500,
    noise_weight: bool = True,
    robust_data: float | None = ROBUST_DATA_EPS2,
    derivative_sigma: float = DERIVATIVE_SIGMA,
    boundary: str = "auto",
    repair: bool = True,
    initial: dict | None = None,
    progress=None,
) -> Flow:
    """Second-order div-curl estimate with auxiliary ξ ≈ div u, ω ≈ curl u (thesis eq. 5.6).

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames jointly scaled to [0, 1].
    mask : (H, W) bool, optional
        True = fluid.
    coupling : float
        λ of (5.6).
    smoothness : float
        μ of (5.6) (``smoothness`` is the common option name of dense methods).
    alternations : int
        (ξ, ω)/u alternation cycles per linearisation (≥ 1).
    scheme : {"coupled", "alternating"}
        ``"coupled"`` (default): CG on the joint (u, ξ, ω) system, the exact
        minimiser of (5.6) at every linearisation.  ``"alternating"``: the
        thesis' alternating minimisation with ``alternations`` cycles per
        linearisation; it converges slowly when λ is large and, with few
        cycles, fails on large motions (VSJ-like case 02: 65–80 % relative
        error vs 1.5 % coupled; docs/turbulence.md).
    stabilisation : float
        ε of an optional ``ε ∫|∇u|²`` term.
    levels, scale_space, max_displacement, warps, backwarp, initial, progress
        As for :func:`femflow.estimators.horn_schunck.estimate`.
    rtol, maxiter : float, int
        CG tolerance and iteration cap of each sub-solve on the finest level.
        Each solve is one linearisation of the warping fixed point: the default
        10⁻² (with ``coarse_rtol`` 5·10⁻²) gave endpoint errors within +1.2 % of
        3·10⁻³ / 3·10⁻² on three Cemagref-like pairs and the FLUID DNS pair, equal
        or lower on the VSJ-like pairs (two seeds), at 39 % less CPU time; 3·10⁻³
        was itself within 0.3 % of 10⁻⁶ (docs/speed.md, "Second order").
    coarse_rtol : float or None
        CG tolerance on the coarser pyramid levels and (coupled scheme) on the
        finest level's filtered scale-space steps, whose field only starts the
        next linearisation (None = ``rtol``).  Before, the finest level's filtered
        steps used ``rtol``: loosening them saved 10–28 % of the time and
        lowered the error on 11 of 13 pairs with truth (FLUID DNS 0.0749 →
        0.0746 px, Cai et al. uniform 0.057 → 0.051), +4.8 % on Quénot perfect
        1 → 2 (docs/speed.md, "Second order to 2× H&S").
    preconditioner : {"grid", "amg"}
        Preconditioner of the coupled scheme (:class:`SecondOrderSolver`).
    noise_weight, robust_data
        As for :func:`estimate_div_curl`.
    boundary : {"auto", "natural", "no-slip"}
        The wall conditions of :func:`estimate_div_curl`; the default here is ``"auto"``,
        each body's wall chosen from the frames' band misfit
        (:func:`~femflow.estimators.horn_schunck.choose_boundary`): on the masks study's
        15 pairs it is lower than the free wall, the previous default, on 11 (the Quénot
        cylinders, 1 → 3 perfect 0.157 → 0.085 px, and five of six boundary layers),
        level on the three slip cylinders, +2 % on one (docs/robustness.md, "Masks").
        For second order a correct mask still loses to no mask next to most walls at
        rest (its regulariser is not cut at the bodies).
    repair : bool
        As for :func:`estimate_div_curl`, with the div-curl estimate as the candidate.

    Returns
    -------
    Flow
        ``u, v`` (px/frame, frame-1 grid); ``fields["vorticity"]`` = ω and
        ``fields["divergence"]`` = ξ moved to the frame-1 grid (1/frame);
        ``info["steps"][k]["energy"]``: E after every half-step.
    """
    check_positive(coupling, "coupling")
    check_positive(smoothness, "smoothness")
    check_positive(stabilisation, "stabilisation", allow_zero=True)
    if isinstance(alternations, bool) or not isinstance(alternations, (int, np.integer)) \
            or alternations < 1:
        raise ValueError(f"alternations must be a positive integer, got {alternations!r}")
    if scheme not in ("alternating", "coupled"):
        raise ValueError(f"scheme must be 'alternating' or 'coupled', got {scheme!r}")
    if preconditioner not in ("grid", "amg"):
        raise ValueError(f"preconditioner must be 'grid' or 'amg', got {preconditioner!r}")
    _common_checks(levels, max_displacement, rtol)
    if coarse_rtol is not None:
        check_positive(coarse_rtol, "coarse_rtol")
    solver = SecondOrderSolver(coupling=float(coupling), smoothness=float(smoothness),
                               alternations=int(alternations), scheme=scheme,
                               preconditioner=preconditioner,
                               stabilisation=float(stabilisation), rtol=float(rtol),
                               coarse_rtol=None if coarse_rtol is None else float(coarse_rtol),
                               maxiter=int(maxiter))
    res = _run(im1, im2, solver, candidate="div-curl", mask=mask, scale_space=scale_space,
               warps=warps, backwarp=backwarp, noise_weight=noise_weight,
               robust_data=robust_data, derivative_sigma=derivative_sigma, boundary=boundary,
               levels=levels, max_displacement=max_displacement, initial=initial,
               progress=progress, repair=repair)
    if backwarp:
        om = _to_frame1(res.state["vorticity"], res.u, res.v)
        xi = _to_frame1(res.state["divergence"], res.u, res.v)
    else:
        om, xi = res.state["vorticity"].copy(), res.state["divergence"].copy()
    options = dict(coupling=coupling, smoothness=smoothness, alternations=alternations,
                   scheme=scheme, preconditioner=preconditioner,
                   stabilisation=stabilisation, levels=res.info["levels"],
                   scale_space=scale_space, max_displacement=max_displacement, warps=warps,
                   backwarp=backwarp, rtol=rtol, coarse_rtol=coarse_rtol, maxiter=maxiter,
                   noise_weight=bool(noise_weight), robust_data=robust_data,
                   derivative_sigma=derivative_sigma,
                   boundary=boundary, repair=bool(repair))
    return res.to_flow("second-order", options, mask=mask,
                       fields={"vorticity": om, "divergence": xi})
