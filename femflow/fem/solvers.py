"""Linear solvers: AMG-preconditioned CG for SPD systems and a reusable Stokes solver.

* :func:`solve_spd` — conjugate gradients (scipy) with a pyamg smoothed-aggregation
  V-cycle preconditioner (:func:`amg`) by default.  Non-convergence is never silent:
  it is recorded in :class:`SolveInfo` and raised as a :class:`RuntimeWarning`.
* :class:`StokesSolver` — Taylor–Hood (Q2–Q1 / P2–P1) Stokes operator assembled once,
  solved by block-diagonal preconditioned MINRES (AMG V-cycle on the vector-Laplacian
  velocity block, pressure mass-matrix diagonal scaled by 1/μ for the Schur complement).
  The same operator and preconditioner serve every right-hand side (state and adjoint
  solves of Optical Stokes Flow, §5.3, App. B: the Stokes operator is self-adjoint).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["SolveInfo", "solve_spd", "cg_columns", "single_threaded_blas", "amg", "StokesSolver",
           "InnerSolve", "solve_schur_cg", "QuasiDefiniteLU"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SolveInfo:
    """Outcome of an iterative solve.

    Attributes
    ----------
    iterations : int
        Number of Krylov iterations.
    residual : float
        Final relative residual ``‖b − A x‖ / ‖b‖`` (true residual, recomputed).
    converged : bool
        Whether ``residual <= rtol`` was reached (within a small safety factor).
    method : str
        Solver and preconditioner, e.g. ``"cg+amg"``.
    time : float
        Wall time of the solve in seconds (excluding preconditioner setup).
    """

    iterations: int
    residual: float
    converged: bool
    method: str
    time: float = 0.0


def amg(
    A: sp.spmatrix,
    *,
    B: np.ndarray | None = None,
    block_size: int | None = None,
    cycle: str = "V",
    **opts,
) -> spla.LinearOperator:
    """Smoothed-aggregation AMG V-cycle as a preconditioner.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
    B : (n, k) array, optional, keyword-only
        Near-nullspace candidates.  Default: constants (scalar problems) or, with
        ``block_size=d``, one constant per component (interleaved vector dofs, as in
        skfem vector bases: dof ``d*i + c`` is component c of node i).
    block_size : int, optional, keyword-only
        Number of interleaved components for vector systems (e.g. 2 for a 2-D vector
        Laplacian); sets the default ``B``.  The matrix stays CSR (measured ~2x faster
        V-cycles than BSR blocks for the Taylor–Hood velocity block at equal CG
        iteration counts).
    cycle : str
        Multigrid cycle, ``"V"`` (default) or ``"W"``.
    **opts
        Passed to :func:`pyamg.smoothed_aggregation_solver` (e.g. ``max_coarse``,
        ``strength``, ``smooth``).  Defaults: ``max_coarse=50``,
        ``smooth=("jacobi", {"omega": 4/3, "weighting": "local"})``.

    Returns
    -------
    scipy.sparse.linalg.LinearOperator
        Applies one multigrid cycle; ``.hierarchy`` holds the pyamg solver.
    """
    import pyamg

    A = sp.csr_matrix(A)
    n = A.shape[0]
    if A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    if block_size is not None and block_size > 1:
        if n % block_size:
            raise ValueError(f"matrix size {n} is not a multiple of block_size={block_size}")
        if B is None:
            B = np.kron(np.ones((n // block_size, 1)), np.eye(block_size))
    if cycle not in ("V", "W"):
        raise ValueError(f"cycle must be 'V' or 'W', got {cycle!r}")
    opts.setdefault("max_coarse", 50)
    # locally weighted Jacobi prolongation smoothing needs no spectral-radius estimate
    # (Arnoldi); measured: setup 10-15x faster at equal or +1 CG iterations
    opts.setdefault("smooth", ("jacobi", {"omega": 4.0 / 3.0, "weighting": "local"}))
    ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="symmetric", **opts)
    op = _MultigridCycle(ml, cycle)
    op.hierarchy = ml
    return op


class _MultigridCycle(spla.LinearOperator):
    """One multigrid cycle of a pyamg hierarchy from a zero initial guess.

    Same recursion as pyamg's ``aspreconditioner`` but without its per-call residual
    norms (which cost as much as a fine-level smoothing sweep in a Krylov loop).
    The cycle is symmetric (symmetric Gauss–Seidel smoothing, R = Pᵀ), hence a valid
    CG / MINRES preconditioner.
    """

    def __init__(self, ml, cycle: str) -> None:
        A = ml.levels[0].A
        super().__init__(dtype=np.float64, shape=A.shape)
        self._ml = ml
        self._ncoarse = 2 if cycle == "W" else 1

    def _cycle(self, lvl: int, b: np.ndarray) -> np.ndarray:
        levels = self._ml.levels
        level = levels[lvl]
        x = np.zeros_like(b)
        level.presmoother(level.A, x, b)
        coarse_b = level.R @ (b - level.A @ x)
        if lvl == len(levels) - 2:
            coarse_x = self._ml.coarse_solver(levels[-1].A, coarse_b)
        else:
            coarse_x = self._cycle(lvl + 1, coarse_b)
            for _ in range(self._ncoarse - 1):
                r = coarse_b - levels[lvl + 1].A @ coarse_x
                coarse_x = coarse_x + self._cycle(lvl + 1, r)
        x += level.P @ coarse_x
        level.postsmoother(level.A, x, b)
        return x

    def _matvec(self, b):
        b = np.asarray(b, dtype=np.float64).ravel()
        if len(self._ml.levels) == 1:
            return self._ml.coarse_solver(self._ml.levels[0].A, b)
        return self._cycle(0, b)


def single_threaded_blas():
    """Limit BLAS to one thread inside a Krylov loop (a no-op without threadpoolctl).

    CG on sparse matrices does only level-1 BLAS on vectors of the system size;
    multithreaded OpenBLAS made those 20–60× slower on a busy 2-core machine
    (a 10k-particle PTV pair: 155 s → 5.7 s) and gains nothing on an idle one.
    The limit is lifted again when the loop ends.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - optional
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _as_operator(A):
    return A if isinstance(A, spla.LinearOperator) else spla.aslinearoperator(A)


def solve_spd(
    A: sp.spmatrix,
    b: np.ndarray,
    *,
    x0: np.ndarray | None = None,
    M: spla.LinearOperator | sp.spmatrix | bool | None = None,
    rtol: float = 1e-8,
    maxiter: int | None = None,
) -> tuple[np.ndarray, SolveInfo]:
    """Solve the SPD system ``A x = b`` by preconditioned conjugate gradients.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix (or LinearOperator when ``M`` is given)
    b : (n,) array
    x0 : (n,) array, optional
        Initial guess (warm start, e.g. the previous warp's solution).
    M : LinearOperator or False, optional
        Preconditioner (approximation of A⁻¹).  ``None`` (default): build
        :func:`amg` of ``A`` (pass an :func:`amg` operator to reuse a hierarchy across
        right-hand sides).  ``False``: no preconditioner.
    rtol : float
        Relative residual tolerance ``‖b − A x‖ ≤ rtol ‖b‖``.
    maxiter : int, optional
        Iteration cap (default ``10 n`` as in scipy).

    Returns
    -------
    x : (n,) array
    info : SolveInfo
        ``converged=False`` comes with a :class:`RuntimeWarning` stating the residual.
    """
    b = np.asarray(b, dtype=np.float64)
    if b.ndim != 1 or b.shape[0] != A.shape[0]:
        raise ValueError(f"b must have shape ({A.shape[0]},), got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError("right-hand side b contains NaN/inf")
    if M is None:
        if isinstance(A, spla.LinearOperator):
            raise ValueError("A is a LinearOperator: pass a preconditioner M (or M=False)")
        M = amg(A)
        method = "cg+amg"
    elif M is False:
        M = None
        method = "cg"
    else:
        method = "cg+user"
    bnorm = np.linalg.norm(b)
    if bnorm == 0.0:
        return np.zeros_like(b), SolveInfo(0, 0.0, True, method, 0.0)
    iters = 0

    def _count(_xk):
        nonlocal iters
        iters += 1

    t0 = time.perf_counter()
    with single_threaded_blas():
        x, _ = spla.cg(A, b, x0=x0, rtol=rtol, atol=0.0, maxiter=maxiter, M=M, callback=_count)
    elapsed = time.perf_counter() - t0
    res = float(np.linalg.norm(b - _as_operator(A).matvec(x)) / bnorm)
    converged = bool(res <= 10.0 * rtol)
    info = SolveInfo(iters, res, converged, method, elapsed)
    logger.debug("solve_spd: %s", info)
    if not converged:
        warnings.warn(
            f"solve_spd ({method}) did not converge: relative residual {res:.3e} > rtol "
            f"{rtol:.1e} after {iters} iterations; raise maxiter or improve the preconditioner",
            RuntimeWarning,
            stacklevel=2,
        )
    return x, info


def cg_columns(A, B: np.ndarray, X0: np.ndarray, dinv: np.ndarray, *,
               rtol: float, maxiter: int) -> tuple[np.ndarray, int, np.ndarray]:
    """Jacobi-preconditioned CG on d right-hand sides of one SPD matrix at once.

    The d systems share the matrix, so one sparse matrix × (n, d) block product
    serves all columns per iteration (one pass over A instead of d); every column
    keeps its own CG coefficients and stops at ``‖r‖ ≤ rtol ‖b‖`` (used by the
    PTV grid solve for the d displacement components).

    Parameters
    ----------
    A : (n, n) sparse matrix or any object with ``@`` on (n, d) arrays
    B, X0 : (n, d) right-hand sides and initial guesses
    dinv : (n,) inverse of A's diagonal (the Jacobi preconditioner)
    rtol, maxiter : relative residual tolerance, iteration cap

    Returns
    -------
    X : (n, d) solution, iterations (max over columns), converged (d,) bool.
    The caller reports unconverged columns (the PTV solver counts them in
    ``info`` and warns).
    """
    X = np.array(X0, dtype=float, order="C")
    R = B - A @ X
    bn = np.linalg.norm(B, axis=0)
    bn[bn == 0] = 1.0
    Z = dinv[:, None] * R
    P = Z.copy()
    rz = np.einsum("ij,ij->j", R, Z)
    active = np.linalg.norm(R, axis=0) > rtol * bn
    it = 0
    while active.any() and it < maxiter:
        Q = A @ P
        pq = np.einsum("ij,ij->j", P, Q)
        alpha = np.divide(rz, pq, out=np.zeros_like(rz), where=active & (pq > 0))
        X += alpha * P
        R -= alpha * Q
        active &= np.linalg.norm(R, axis=0) > rtol * bn
        Z = dinv[:, None] * R
        rz_new = np.einsum("ij,ij->j", R, Z)
        beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
        P = Z + beta * P
        rz = rz_new
        it += 1
    return X, it, ~active


class StokesSolver:
    r"""Reusable Taylor–Hood solver for the steady Stokes system.

    Find velocity u (Q2/P2) and pressure p (Q1/P1) with

    .. math::
        μ ∫ ∇u : ∇v \,dx − ∫ p \, \mathrm{div}\, v \,dx = ∫ f · v \,dx, \qquad
        −∫ q \, \mathrm{div}\, u \,dx = 0, \qquad u = g \text{ on } Γ_D,

    (state equation of Optical Stokes Flow, §5.3, App. B).  The saddle-point matrix
    ``[[μA, Bᵀ], [B, 0]]`` and its block-diagonal preconditioner
    ``diag(AMG(μA), μ⁻¹ diag(M_p))`` are built once and reused for every right-hand
    side.  The operator is symmetric, so the *adjoint* Stokes problem of the optimal
    control formulation is solved with the same instance: pass its assembled
    right-hand side as ``rhs`` (and ``g=0``).

    Parameters
    ----------
    mesh : skfem MeshQuad, MeshTri (image grid, Delaunay or fitted) or MeshTet
    mu : float, keyword-only
        Dynamic viscosity μ (> 0).
    dirichlet : array_like of int, str, sequence of str, or None, keyword-only
        Velocity dofs with Dirichlet data: ``None`` = all boundary dofs (pressure is
        then fixed by zero mean); a boundary name / list of names of
        ``mesh.boundaries``; an integer array of velocity dof indices (of
        ``spaces.taylor_hood(mesh)[0]``) or an skfem ``DofsView`` of that basis.
    rtol : float, keyword-only
        Default relative tolerance of :meth:`solve`.
    maxiter : int, keyword-only
        Default MINRES iteration cap.

    Attributes
    ----------
    basis_u, basis_p : skfem.Basis
        Velocity (vector, interleaved dofs ``d*i + c``) and pressure bases.
    dirichlet_dofs : (n_D,) int array
    timings : dict
        ``"assembly"``, ``"preconditioner"`` (AMG setup, done at the first solve).
    """

    def __init__(
        self,
        mesh,
        *,
        mu: float = 1.0,
        dirichlet=None,
        rtol: float = 1e-10,
        maxiter: int = 1000,
    ) -> None:
        from skfem import asm

        from . import forms, spaces

        mu = float(mu)
        if not np.isfinite(mu) or mu <= 0:
            raise ValueError(f"viscosity mu must be positive, got {mu}")
        self.mesh = mesh
        self.mu = mu
        self.rtol = float(rtol)
        self.maxiter = int(maxiter)
        t0 = time.perf_counter()
        self.basis_u, self.basis_p = spaces.taylor_hood(mesh)
        bu, bp = self.basis_u, self.basis_p
        self.dim = mesh.dim()
        A = mu * asm(forms.vector_laplace, bu)
        B = -asm(forms.divergence, bu, bp)  # (Np, Nu)
        Mp = asm(forms.mass, bp)
        self._A, self._B = A.tocsr(), B.tocsr()
        self._mass_p = np.asarray(Mp.sum(axis=0)).ravel()  # ∫ φ_i, for the mean of p
        self._mp_diag = Mp.diagonal()

        all_bnd = bu.get_dofs().all()
        if dirichlet is None:
            D = all_bnd
        elif isinstance(dirichlet, str) or (
            isinstance(dirichlet, (list, tuple)) and dirichlet and isinstance(dirichlet[0], str)
        ):
            names = [dirichlet] if isinstance(dirichlet, str) else list(dirichlet)
            missing = [n for n in names if n not in (mesh.boundaries or {})]
            if missing:
                raise ValueError(f"unknown boundary name(s) {missing}; mesh has "
                                 f"{sorted(mesh.boundaries or {})}")
            D = np.unique(np.concatenate([bu.get_dofs(n).all() for n in names]))
        else:
            if hasattr(dirichlet, "all") and not isinstance(dirichlet, np.ndarray):
                dirichlet = dirichlet.all()  # skfem DofsView from basis_u.get_dofs(...)
            D = np.unique(np.asarray(dirichlet, dtype=np.int64).ravel())
            if D.size and (D.min() < 0 or D.max() >= bu.N):
                raise ValueError(f"dirichlet dof indices must lie in [0, {bu.N}), got "
                                 f"[{D.min()}, {D.max()}]")
        self.dirichlet_dofs = D.astype(np.int64)
        #: pressure only defined up to a constant when u is prescribed on all of ∂Ω
        self.pressure_nullspace = bool(np.isin(all_bnd, D).all())

        nu, n_p = bu.N, bp.N
        keep = np.ones(nu)
        keep[D] = 0.0
        Pk = sp.diags(keep)
        # Dirichlet rows: identity scaled like the interior diagonal of μA (keeps the
        # condensed operator well scaled for any μ and h)
        diag = self._A.diagonal()
        self._dscale = float(diag[keep > 0].mean()) if (keep > 0).any() else 1.0
        A0 = (Pk @ self._A @ Pk + sp.diags(self._dscale * (1.0 - keep))).tocsr()
        B0 = (self._B @ Pk).tocsr()
        self._A0, self._B0 = A0, B0
        self._K = sp.bmat([[A0, B0.T], [B0, None]], format="csr")
        self._nu, self._np = nu, n_p
        self._prec: spla.LinearOperator | None = None
        self.timings = {"assembly": time.perf_counter() - t0}
        logger.info("StokesSolver: %d velocity + %d pressure dofs, %d Dirichlet, assembly %.2fs",
                    nu, n_p, D.size, self.timings["assembly"])

    # ------------------------------------------------------------------ helpers
    @property
    def operator(self) -> sp.csr_matrix:
        """Condensed saddle-point matrix ``(Nu+Np, Nu+Np)`` (scaled identity on the
        Dirichlet rows and columns)."""
        return self._K

    @property
    def velocity_matrix(self) -> sp.csr_matrix:
        """Unconstrained viscous block ``μA`` ``(Nu, Nu)`` (before the Dirichlet condensation)."""
        return self._A

    @property
    def divergence_matrix(self) -> sp.csr_matrix:
        """``B = −∫ q div φ`` ``(Np, Nu)`` (before the Dirichlet condensation)."""
        return self._B

    @property
    def dirichlet_scale(self) -> float:
        """Diagonal entry of the Dirichlet rows of :attr:`operator` (``b_D = s · g``)."""
        return self._dscale

    def preconditioner(self) -> spla.LinearOperator:
        """Block-diagonal preconditioner ``diag(AMG V-cycle of μA, μ diag(M_p)⁻¹)``
        (built on first use, then cached)."""
        if self._prec is None:
            t0 = time.perf_counter()
            Pa = amg(self._A0, block_size=self.dim)
            sdiag = self.mu / self._mp_diag
            nu = self._nu

            def _apply(r):
                r = np.asarray(r).ravel()
                out = np.empty_like(r)
                out[:nu] = Pa.matvec(r[:nu])
                out[nu:] = sdiag * r[nu:]
                return out

            n = nu + self._np
            self._prec = spla.LinearOperator((n, n), matvec=_apply, dtype=np.float64)
            self.timings["preconditioner"] = time.perf_counter() - t0
        return self._prec

    def interpolate(self, func: Callable[..., np.ndarray]) -> np.ndarray:
        """Nodal interpolation of a vector field ``func(x, y[, z]) -> (d, n)`` onto the
        velocity dofs; returns ``(Nu,)``."""
        bu = self.basis_u
        out = np.zeros(bu.N)
        for c, idx in enumerate(bu.split_indices()):
            out[idx] = np.asarray(func(*bu.doflocs[:, idx]))[c]
        return out

    def _load(self, f) -> np.ndarray:
        from skfem import asm

        from . import forms

        bu = self.basis_u
        if f is None:
            return np.zeros(bu.N)
        if callable(f):
            x = np.asarray(bu.global_coordinates())
            return asm(forms.vector_source, bu, f=np.asarray(f(*x), dtype=np.float64))
        f = np.asarray(f, dtype=np.float64)
        if f.shape != (bu.N,):
            raise ValueError(f"f must be a callable or a velocity dof vector of shape "
                             f"({bu.N},), got {f.shape}")
        return asm(forms.vector_source, bu, f=f)

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        f=None,
        g=None,
        *,
        rhs: np.ndarray | None = None,
        rhs_p: np.ndarray | None = None,
        x0: np.ndarray | None = None,
        rtol: float | None = None,
        maxiter: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, SolveInfo]:
        """Solve for one right-hand side.

        Parameters
        ----------
        f : callable or (Nu,) array, optional
            Body force: ``f(x, y[, z]) -> (d, ...)`` evaluated at quadrature points, or
            velocity dofs (interpolated).
        g : callable, (Nu,) or (n_D,) array, optional
            Dirichlet data: ``g(x, y[, z]) -> (d, n)`` (nodal interpolation), a velocity
            dof vector (only the Dirichlet entries are used) or the values at
            :attr:`dirichlet_dofs` in that order.  Default 0.
        rhs : (Nu,) array, optional, keyword-only
            Extra assembled velocity load ``∫ r · v`` (adjoint right-hand sides).
        rhs_p : (Np,) array, optional, keyword-only
            Assembled load of the continuity row, ``−∫ q div u = ∫ q d`` (a prescribed
            divergence ``div u = −d``, e.g. the relaxed incompressibility of §5.3.1:
            pass ``M_p d``).
        x0 : (Nu+Np,) array, optional
            Initial guess ``[u; p]``.

        Returns
        -------
        u : (Nu,) array
            Velocity dofs (interleaved components, see :attr:`basis_u`).
        p : (Np,) array
            Pressure dofs; zero mean ``∫ p dx = 0`` if u is prescribed on all of ∂Ω.
        info : SolveInfo
            MINRES iterations and true relative residual; a warning on non-convergence.
        """
        rtol = self.rtol if rtol is None else float(rtol)
        maxiter = self.maxiter if maxiter is None else int(maxiter)
        nu, D = self._nu, self.dirichlet_dofs
        bu_rhs = self._load(f)
        if rhs is not None:
            rhs = np.asarray(rhs, dtype=np.float64)
            if rhs.shape != (nu,):
                raise ValueError(f"rhs must have shape ({nu},), got {rhs.shape}")
            bu_rhs = bu_rhs + rhs
        gd = np.zeros(nu)
        if g is not None:
            gv = self.interpolate(g) if callable(g) else np.asarray(g, dtype=np.float64)
            if gv.shape == (nu,):
                gd[D] = gv[D]
            elif gv.shape == (D.size,):
                gd[D] = gv
            else:
                raise ValueError(f"g must be a callable, a velocity dof vector ({nu},) or "
                                 f"the values at dirichlet_dofs ({D.size},); got {gv.shape}")
        b_u = bu_rhs - self._A @ gd
        b_u[D] = self._dscale * gd[D]
        b_p = -(self._B @ gd)
        if rhs_p is not None:
            rhs_p = np.asarray(rhs_p, dtype=np.float64)
            if rhs_p.shape != (self._np,):
                raise ValueError(f"rhs_p must have shape ({self._np},), got {rhs_p.shape}")
            b_p = b_p + rhs_p
        if self.pressure_nullspace:
            # compatibility ∮ g·n = 0 at the discrete level: project out the constant
            b_p = b_p - b_p.mean()
        b = np.concatenate([b_u, b_p])
        P = self.preconditioner()
        iters = 0

        def _count(_xk):
            nonlocal iters
            iters += 1

        t0 = time.perf_counter()
        x, flag = spla.minres(self._K, b, x0=x0, M=P, rtol=rtol, maxiter=maxiter,
                              callback=_count)
        elapsed = time.perf_counter() - t0
        u, p = x[:nu].copy(), x[nu:].copy()
        u[D] = gd[D]
        if self.pressure_nullspace:
            p -= (self._mass_p @ p) / self._mass_p.sum()
        r = b - self._K @ np.concatenate([u, p])
        bn = np.linalg.norm(b)
        res = float(np.linalg.norm(r) / bn) if bn > 0 else 0.0
        converged = flag == 0
        info = SolveInfo(iters, res, bool(converged), "minres+blockdiag(amg, mass)", elapsed)
        logger.debug("StokesSolver.solve: %s", info)
        if not converged:
            warnings.warn(
                f"StokesSolver MINRES did not converge (flag {flag}): relative residual "
                f"{res:.3e} after {iters} iterations (rtol {rtol:.1e}); raise maxiter",
                RuntimeWarning,
                stacklevel=2,
            )
        return u, p, info


class InnerSolve:
    """``r ↦ A⁻¹ r`` for the primal block of a Schur complement.

    The inner solves of a Schur-complement CG must act like a fixed linear
    operator, so they start from zero and run to a tight ``rtol``.  Two
    engines: AMG-preconditioned CG (``method="amg"``, :func:`amg` hierarchy
    built once here, memory O(n)) or a sparse LU factorisation
    (``method="direct"``, SuperLU with a symmetric ordering; exact, factorised
    once, then two triangular solves per call — far fewer operations per call
    on 2-D problems whose AMG convergence is poor, at the price of fill-in).
    Iterations are counted in :attr:`iterations` and the worst residual in
    :attr:`worst`.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
    method : {"amg", "direct"}, keyword-only
    perm : (n,) int array, optional, keyword-only
        Elimination order of ``method="direct"`` (default SuperLU's MMD on ``Aᵀ + A``).
    M : LinearOperator, optional, keyword-only
        Preconditioner for ``method="amg"`` (default :func:`amg` of ``A``).
    block_size : int, optional, keyword-only
        Interleaved components of ``A`` for the default AMG.
    rtol, maxiter : float, int
        Tolerance and iteration cap of every AMG-CG solve.
    """

    def __init__(self, A, *, method: str = "amg", M=None, block_size: int | None = None,
                 rtol: float = 1e-8, maxiter: int = 500, perm: np.ndarray | None = None) -> None:
        if method not in ("amg", "direct"):
            raise ValueError(f"method must be 'amg' or 'direct', got {method!r}")
        self.A = sp.csr_matrix(A)
        self.method = method
        t0 = time.perf_counter()
        if method == "direct":
            # SPD: symmetric ordering, diagonal pivots (no partial pivoting needed); a
            # given fill-reducing order (e.g. grid.nested_dissection) is kept as it is
            self._lu = QuasiDefiniteLU(self.A, perm=perm, refine=0)
            self.M = None
        else:
            self.M = amg(self.A, block_size=block_size) if M is None else M
        self.setup_time = time.perf_counter() - t0
        self.rtol, self.maxiter = float(rtol), int(maxiter)
        self.iterations = 0
        self.calls = 0
        self.worst = 0.0
        self.converged = True

    def __call__(self, r: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.method == "direct":
            return self._lu.apply(np.asarray(r, dtype=np.float64))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            x, info = solve_spd(self.A, r, M=self.M, rtol=self.rtol, maxiter=self.maxiter)
        self.iterations += info.iterations
        self.worst = max(self.worst, info.residual)
        self.converged &= info.converged
        return x


def solve_schur_cg(
    solve_a: Callable[[np.ndarray], np.ndarray],
    B: sp.spmatrix,
    f: np.ndarray,
    g: np.ndarray | None = None,
    *,
    y0: np.ndarray | None = None,
    M: spla.LinearOperator | None = None,
    rtol: float = 1e-6,
    maxiter: int = 500,
) -> tuple[np.ndarray, np.ndarray, SolveInfo]:
    """Solve ``A x + Bᵀ y = f, B x = g`` by CG on the Schur complement (eq. 5.40).

    ``(B A⁻¹ Bᵀ) y = B A⁻¹ f − g`` is SPD when ``A`` is SPD and ``B`` has full
    row rank; each CG iteration costs one application of ``solve_a``; then
    ``x = A⁻¹ (f − Bᵀ y)``.

    Parameters
    ----------
    solve_a : callable
        ``r ↦ A⁻¹ r`` for the SPD primal block (e.g. :class:`InnerSolve`).
    B : (m, n) sparse
        Constraint matrix.
    f : (n,) array
        Primal right-hand side.
    g : (m,) array, optional
        Constraint right-hand side (default 0).
    y0 : (m,) array, optional, keyword-only
        Initial multipliers (warm start).
    M : LinearOperator, optional
        Preconditioner of the Schur complement (≈ (B A⁻¹ Bᵀ)⁻¹, e.g. scaled inverse
        lumped masses).
    rtol, maxiter : float, int
        Relative residual tolerance of the Schur system and the CG iteration cap.

    Returns
    -------
    x : (n,) array
    y : (m,) array
    info : SolveInfo
        Outer CG iterations and the relative Schur residual; ``converged=False``
        comes with a :class:`RuntimeWarning`.
    """
    B = sp.csr_matrix(B)
    m, n = B.shape
    f = np.asarray(f, dtype=np.float64)
    if f.shape != (n,):
        raise ValueError(f"f must have shape ({n},), got {f.shape}")
    g = np.zeros(m) if g is None else np.asarray(g, dtype=np.float64)
    if g.shape != (m,):
        raise ValueError(f"g must have shape ({m},), got {g.shape}")
    BT = B.T.tocsr()
    S = spla.LinearOperator((m, m), matvec=lambda y: B @ solve_a(BT @ np.ravel(y)),
                            dtype=np.float64)
    t0 = time.perf_counter()
    x_f = solve_a(f)
    rhs = B @ x_f - g
    bnorm = np.linalg.norm(rhs)
    iters = 0

    def _count(_yk):
        nonlocal iters
        iters += 1

    if bnorm == 0.0:
        y = np.zeros(m) if y0 is None else np.asarray(y0, dtype=np.float64).copy()
        if y0 is None:
            return x_f, y, SolveInfo(0, 0.0, True, "schur-cg", time.perf_counter() - t0)
    with single_threaded_blas():
        y, _ = spla.cg(S, rhs, x0=y0, rtol=rtol, atol=0.0, maxiter=maxiter, M=M,
                       callback=_count)
    x = solve_a(f - BT @ y)
    r = B @ x - g
    scale = max(bnorm, np.linalg.norm(B @ x_f), 1e-300)
    res = float(np.linalg.norm(r) / scale)
    converged = bool(res <= 10.0 * rtol)
    info = SolveInfo(iters, res, converged, "schur-cg", time.perf_counter() - t0)
    logger.debug("solve_schur_cg: %s", info)
    if not converged:
        warnings.warn(
            f"solve_schur_cg did not converge: relative constraint residual {res:.3e} > rtol "
            f"{rtol:.1e} after {iters} iterations; raise maxiter or improve the Schur "
            "preconditioner",
            RuntimeWarning,
            stacklevel=2,
        )
    return x, y, info


class QuasiDefiniteLU:
    """Sparse LU of a symmetric quasi-definite matrix ``[[H, Gᵀ], [G, −Z]]`` (H, Z SPD)
    in a given fill-reducing order, without pivoting.

    Quasi-definite matrices are strongly factorisable: every symmetric permutation has
    an LDLᵀ (here LU, SuperLU) factorisation with diagonal pivots, so a geometric order
    (:func:`femflow.fem.grid.nested_dissection`) is kept as given.  :meth:`solve` adds
    ``refine`` steps of iterative refinement against the original matrix.

    Parameters
    ----------
    K : (n, n) sparse matrix
    perm : (n,) int array, optional
        Elimination order (default: SuperLU's MMD on ``Kᵀ + K``).
    refine : int
        Iterative refinement steps per solve.

    Attributes
    ----------
    fill : int
        Nonzeros of L + U.
    setup_time : float
    """

    def __init__(self, K, *, perm: np.ndarray | None = None, refine: int = 1) -> None:
        self.K = sp.csr_matrix(K)
        n = self.K.shape[0]
        self.perm = np.arange(n) if perm is None else np.asarray(perm, dtype=np.int64)
        if self.perm.shape != (n,) or np.unique(self.perm).size != n:
            raise ValueError("perm must be a permutation of the matrix rows")
        t0 = time.perf_counter()
        Kp = self.K[self.perm][:, self.perm].tocsc()
        spec = "MMD_AT_PLUS_A" if perm is None else "NATURAL"
        self._lu = spla.splu(Kp, permc_spec=spec, diag_pivot_thresh=0.0,
                             options={"SymmetricMode": True})
        self.fill = int(self._lu.L.nnz + self._lu.U.nnz)
        self.setup_time = time.perf_counter() - t0
        self.refine = int(refine)
        self.residual = np.nan

    def apply(self, b: np.ndarray) -> np.ndarray:
        """``K⁻¹ b`` from the factors alone (no refinement, no residual)."""
        x = np.empty_like(b)
        x[self.perm] = self._lu.solve(b[self.perm])
        return x

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        x = self.apply(b)
        for _ in range(self.refine):
            x = x + self.apply(b - self.K @ x)
        bn = float(np.linalg.norm(b))
        self.residual = float(np.linalg.norm(b - self.K @ x) / bn) if bn > 0 else 0.0
        return x
