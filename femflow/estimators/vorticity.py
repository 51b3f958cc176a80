"""Vorticity-transport spatio-temporal estimation (thesis §5.4, App. D; METHODS.md §6).

Per frame pair, at one linearisation of the symmetric data term, minimise
(eq. 5.35) for the *total* field u and the vorticity ω::

    E = ½ ∫_{Ω∖Ω₀} (Ix (u − u0) + Iy (v − v0) + It)² dx
        + ½ ∫ λ (ω − ω_T)² + κ |∇ω|² dx
    s.t.  ∇·u = 0,  ∇×u = ω

where ω_T is the vorticity of the previous pair transported over one frame
interval by :func:`femflow.flows.transport.transport` (Fromm–van Leer +
Crank–Nicolson, viscosity ν).  With multipliers p, q the optimality system
is the saddle point (5.36)–(5.38); the augmented Lagrangian (5.39) adds
``μ (∇·u)(∇·ũ)`` and splits ``λ ω ω̃`` into ``½λ (ω ω̃ + (∇×u)(∇×ũ))``, which
leaves the minimiser unchanged and makes the primal block
``A = diag(A_u, A_ω)`` SPD::

    A_u = D_data + ½λ C + μ D          (C: ∫(∇×u)(∇×ũ), D: ∫(∇·u)(∇·ũ))
    A_ω = ½λ M + κ K
    B   = [[−Bd, 0], [−Bc, M]]         (rows p, q: ∫ p ∇·ũ, ∫ q (∇×ũ − ω̃))
    f   = (data rhs, λ M ω_T)

solved by CG on the Schur complement ``B A⁻¹ Bᵀ`` of (p, q) (eq. 5.40;
:func:`femflow.fem.solvers.solve_schur_cg`).  A further augmentation
``γ ∫(∇×u − ω)(∇×ũ − ω̃) [+ γ ∫(∇·u)(∇·ũ)]`` (``schur_augmentation``, zero on
the continuous constraint set) couples u and ω in ``A`` and makes the Schur
complement ≈ M/γ, so CG converges in ≈ 15 iterations independent of the
image size; the inner ``A⁻¹`` is a sparse LU factorisation per linearisation
(``inner="direct"``, default) or AMG-preconditioned CG (``inner="amg"``,
slower on this data-dominated block, see :class:`VorticityTransportSolver`).
The relaxed
model (5.41), ``∇·u = d`` with ``+ μ|d|²``, drops the p constraint and keeps
``μ ∫(∇·u)²`` as a real penalty (``divergence="relaxed"``; 2-D projections
of 3-D flows).

Discretisation (thesis Fig. 5.29): Taylor–Hood on a quadrilateral mesh of
2 × 2-pixel cells, Q2 velocity with one node per pixel and Q1 for ω, p, q on
every other pixel.  The mesh needs an odd number of pixels per axis: an
even-sized level is padded by one row/column (replicated data, no data
term there) and cropped after the solve.  The data term uses the pixel
(trapezoidal) quadrature at the Q2 nodes, so it is the pointwise 2×2 block
of Horn–Schunck per pixel.

Coarse-to-fine: the levels coarser than ``vorticity_levels`` are solved by
Horn–Schunck (their job is to bring the warp within the linear range); the
vorticity prior acts on the finest level(s).

The sequence driver :func:`estimate_sequence` runs on-line (receding
horizon: one pair, one prediction, fixed memory per frame) or as a
forward–backward smoother over a recorded sequence (``mode="smoothing"``).
"""

from __future__ import annotations

import functools
import logging
import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._validate import check_positive
from ..fem import grid as fgrid
from ..fem import solvers
from ..flow import Flow
from ..flows.transport import transport
from .coarse_to_fine import Linearisation, coarse_to_fine
from .horn_schunck import DEFAULT_SMOOTHNESS, HornSchunckSolver, pointwise_data_blocks

log = logging.getLogger(__name__)

__all__ = ["TaylorHoodGrid", "taylor_hood_grid", "VorticityTransportSolver", "estimate_pair",
           "estimate_sequence", "predict",
           "DEFAULT_LAMBDA", "DEFAULT_MU", "DEFAULT_NU", "DEFAULT_KAPPA"]

#: thesis §5.4.3 parameters (gray values in [0, 1], px, frames)
DEFAULT_LAMBDA = 5e-3
DEFAULT_MU = 2.5e-3
DEFAULT_NU = 1.0
DEFAULT_KAPPA = 5e-4


@dataclass(frozen=True)
class TaylorHoodGrid:
    """Taylor–Hood (Q2–Q1) operators on a pixel grid with 2 × 2-pixel cells.

    Attributes
    ----------
    shape : (int, int)
        Padded (odd) pixel shape ``(Hp, Wp)``; Q2 nodes = pixels.
    nu, n1 : int
        Number of velocity dofs (``2 Hp Wp``) and of Q1 nodes
        (``(Hp+1)/2 · (Wp+1)/2``).
    iu, iv : (Hp*Wp,) int
        Velocity dof of the u- and v-component at pixel ``row*Wp + col``.
    q1_pixels : (n1,) int
        Pixel of each Q1 node (even rows and columns).
    C, D : (nu, nu) csr
        ``∫ (∇×u)(∇×ũ)``, ``∫ (∇·u)(∇·ũ)`` (forms ``curl_curl``, ``div_div``).
    Bd, Bc : (n1, nu) csr
        ``∫ (∇·u) q̃``, ``∫ (∇×u) q̃`` (forms ``div_scalar``, ``curl_scalar``).
    M, K : (n1, n1) csr
        Q1 mass and stiffness.
    P1 : (Hp*Wp, n1) csr
        Bilinear interpolation of a Q1 field to the pixels.
    """

    shape: tuple[int, int]
    nu: int
    n1: int
    iu: np.ndarray
    iv: np.ndarray
    q1_pixels: np.ndarray
    C: sp.csr_matrix
    D: sp.csr_matrix
    Bd: sp.csr_matrix
    Bc: sp.csr_matrix
    M: sp.csr_matrix
    K: sp.csr_matrix
    P1: sp.csr_matrix

    def velocity_dofs(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Pixel fields ``(Hp, Wp)`` → velocity dof vector ``(nu,)``."""
        x = np.empty(self.nu)
        x[self.iu] = u.ravel()
        x[self.iv] = v.ravel()
        return x

    def velocity_fields(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Velocity dof vector → pixel fields ``u, v`` ``(Hp, Wp)``."""
        return x[self.iu].reshape(self.shape), x[self.iv].reshape(self.shape)

    def q1_from_pixels(self, f: np.ndarray) -> np.ndarray:
        """Pixel field → Q1 nodal values (sampled at the even pixels)."""
        return f.ravel()[self.q1_pixels]

    def q1_to_pixels(self, w: np.ndarray) -> np.ndarray:
        """Q1 nodal values → pixel field (bilinear interpolation)."""
        return (self.P1 @ w).reshape(self.shape)


@functools.lru_cache(maxsize=4)
def _th_grid(shape: tuple[int, int]) -> TaylorHoodGrid:
    from skfem import asm

    from ..fem import forms, meshes, spaces

    Hp, Wp = shape
    mesh = meshes.image_grid(((Hp + 1) // 2, (Wp + 1) // 2), spacing=2.0)
    bu, bp = spaces.taylor_hood(mesh)
    iu, iv = fgrid.taylor_hood_pixel_dofs(bu, shape)
    q1 = np.rint(bp.doflocs).astype(np.int64)
    q1_pixels = q1[1] * Wp + q1[0]
    if not np.array_equal(q1_pixels, (2 * np.arange((Hp + 1) // 2)[:, None] * Wp
                                      + 2 * np.arange((Wp + 1) // 2)[None, :]).ravel()):
        raise RuntimeError("unexpected Q1 dof order (expected node k = row*Wc + col)")
    P1 = fgrid.q1_to_pixels_matrix(shape)
    csr = functools.partial(sp.csr_matrix)
    return TaylorHoodGrid(
        shape=(Hp, Wp), nu=bu.N, n1=bp.N, iu=iu, iv=iv, q1_pixels=q1_pixels,
        C=csr(asm(forms.curl_curl, bu)), D=csr(asm(forms.div_div, bu)),
        Bd=csr(asm(forms.div_scalar, bu, bp)), Bc=csr(asm(forms.curl_scalar, bu, bp)),
        M=csr(asm(forms.mass, bp)), K=csr(asm(forms.laplace, bp)), P1=P1)


def taylor_hood_grid(shape: tuple[int, int]) -> TaylorHoodGrid:
    """Cached :class:`TaylorHoodGrid` of an ``(H, W)`` level (padded to odd sizes)."""
    (H, W), _ = fgrid.check_grid(shape)
    if H < 3 or W < 3:
        raise ValueError(f"the Taylor–Hood grid needs at least 3x3 pixels, got {(H, W)}")
    return _th_grid(fgrid.odd_shape((H, W)))


def _padded_lin(lin: Linearisation, shape) -> Linearisation:
    if lin.shape == tuple(shape):
        return lin
    valid = np.zeros(shape, dtype=bool)
    valid[: lin.shape[0], : lin.shape[1]] = lin.valid
    def pad(a):
        return fgrid.pad_to(a, shape)

    return Linearisation(Ix=pad(lin.Ix), Iy=pad(lin.Iy), It=pad(lin.It), valid=valid,
                         u0=pad(lin.u0), v0=pad(lin.v0), level=lin.level, cutoff=lin.cutoff)


@dataclass
class VorticityTransportSolver:
    """Per-level solve of (5.36)/(5.39) plugged into :func:`coarse_to_fine`.

    Parameters
    ----------
    omega_pred : (H, W) float or None
        Predicted vorticity ω_T on the finest level (1/frame); ``None`` = 0.
    smoothness : float
        λ, weight of ``(ω − ω_T)²``.
    augmentation : float
        μ of the augmented Lagrangian (exact model) or of the divergence
        penalty (relaxed model, eq. 5.41).
    vorticity_smoothness : float
        κ, weight of ``|∇ω|²``.
    divergence : {"exact", "relaxed"}
        ∇·u = 0 as a constraint (5.35) or penalised (5.41).
    vorticity_levels : int
        Number of finest pyramid levels that use the vorticity prior;
        coarser levels run Horn–Schunck with ``hs_smoothness``.
    hs_smoothness : float
        λ of the coarse-level Horn–Schunck solves.
    rtol, maxiter : float, int
        Schur-complement CG tolerance and iteration cap per linearisation.
    inner_rtol : float
        Tolerance of the inner AMG-CG solves (``inner="amg"``).
    schur_augmentation : float
        γ of ``γ ∫(∇×u − ω)(∇×ũ − ω̃) + γ ∫(∇·u)(∇·ũ)`` (the second only for the
        exact model) added to the primal block.  On the continuous constraint
        set both vanish, like the thesis' own split (5.39); in the Taylor–Hood
        discretisation the weak constraints fix only the Q1 projections of
        ∇×u and ∇·u, so γ also damps their parts outside Q1.  With γ ≫ λ, μ the
        Schur complement is ≈ M/γ and CG needs ≈ 15 iterations at every size
        (measured 16–18 from 65² to 257² px, against 51 at 65² and 94 at 129²
        with γ = 0); γ = 1 is the default (endpoint errors on one 64² and one
        128² turbulent pair: γ = 0 0.569/—, 0.1 0.510/—, 0.3 —/0.198,
        1 0.500/0.197, 3 —/0.199, 10 0.535/—, 100 0.658/— px).
    inner : {"direct", "amg"}
        Inner solver of the primal block: sparse LU, factorised once per
        linearisation (default), or AMG-preconditioned CG to ``inner_rtol``
        (O(n) memory, but ≈ 75 CG iterations per inner solve on this
        data-dominated block: 6× slower at 65²).
    """

    omega_pred: np.ndarray | None = None
    smoothness: float = DEFAULT_LAMBDA
    augmentation: float = DEFAULT_MU
    vorticity_smoothness: float = DEFAULT_KAPPA
    divergence: str = "exact"
    vorticity_levels: int = 1
    hs_smoothness: float = DEFAULT_SMOOTHNESS
    rtol: float = 1e-5
    maxiter: int = 300
    inner_rtol: float = 1e-8
    schur_augmentation: float = 1.0
    inner: str = "direct"

    def __post_init__(self):
        self._hs = HornSchunckSolver(smoothness=self.hs_smoothness, brightness=None)

    def __call__(self, lin: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        if lin.level >= self.vorticity_levels:
            return self._hs(lin, state, cache)
        return self._saddle(lin, state, cache)

    def _prior_at(self, level: int, shape, cache) -> np.ndarray:
        """ω_T reduced to pyramid ``level`` (vorticity, 1/frame, is scale-free)."""
        if "prior" not in cache:
            from ..imaging import pyramid

            w = self.omega_pred
            for _ in range(level):
                w = pyramid.reduce(w)
            if w.shape != tuple(shape):
                raise ValueError(f"omega_pred reduced to level {level} has shape {w.shape}, "
                                 f"the level has {tuple(shape)}")
            cache["prior"] = w
        return cache["prior"]

    def _level(self, shape, cache):
        if "th" not in cache:
            th = taylor_hood_grid(shape)
            lam, mu, kap, gam = (self.smoothness, self.augmentation, self.vorticity_smoothness,
                                 self.schur_augmentation)
            n1 = th.n1
            exact = self.divergence == "exact"
            Bp, Bq = -th.Bd, sp.hstack([-th.Bc, th.M])
            if exact:
                B = sp.vstack([sp.hstack([Bp, sp.csr_matrix((n1, n1))]), Bq]).tocsr()
            else:
                B = Bq.tocsr()
            # (5.39) plus γ ∫(∇×u − ω)(∇×ũ − ω̃) [+ γ ∫(∇·u)(∇·ũ)]: zero on the constraint
            # set, so the minimiser is unchanged; γ ≫ λ, μ makes B A⁻¹ Bᵀ ≈ M/γ
            Ruu = (0.5 * lam + gam) * th.C + (mu + (gam if exact else 0.0)) * th.D
            Ruw = -gam * th.Bc.T
            Rww = (0.5 * lam + gam) * th.M + kap * th.K
            cache["R"] = sp.bmat([[Ruu, Ruw], [Ruw.T, Rww]], format="csr")
            m = np.asarray(th.M.sum(axis=1)).ravel()
            # Schur preconditioner: (B A⁻¹ Bᵀ)⁻¹ ≈ (S₀⁻¹ + γ) M_L⁻¹ with S₀ ≈ diag(M/μ, (4/λ)M),
            # the data-free low-frequency limit
            pre = [(mu + gam) / m] if exact else []
            pre.append((0.25 * lam + gam) / m)
            pdiag = np.concatenate(pre)
            cache["th"], cache["B"] = th, B
            cache["Mschur"] = spla.LinearOperator((B.shape[0],) * 2, matvec=lambda r: pdiag * r,
                                                  dtype=np.float64)
        return cache["th"]

    def _saddle(self, lin0: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        H, W = lin0.shape
        th = self._level(lin0.shape, cache)
        lin = _padded_lin(lin0, th.shape)
        nu, ntot = th.nu, th.nu + th.n1
        weight = fgrid.grid_operators(th.shape).m_lumped * lin.valid.ravel()
        blocks, rhs = pointwise_data_blocks(lin, weight, False)
        rows = np.stack([th.iu, th.iv], axis=1)                   # (npix, 2) dofs per pixel
        r = np.repeat(rows[:, :, None], 2, axis=2).ravel()
        c = np.repeat(rows[:, None, :], 2, axis=1).ravel()
        Dd = sp.csr_matrix((blocks.ravel(), (r, c)), shape=(ntot, ntot))
        A = (cache["R"] + Dd).tocsr()
        f = np.zeros(ntot)
        f[th.iu] = rhs[:, 0]
        f[th.iv] = rhs[:, 1]
        if self.omega_pred is not None:
            prior = self._prior_at(lin0.level, (H, W), cache)
            wT = th.q1_from_pixels(fgrid.pad_to(prior, th.shape))
            f[nu:] = self.smoothness * (th.M @ wT)
        ts = time.perf_counter()
        if self.inner == "direct" and "perm" not in cache:
            # geometric nested dissection: separators on element edges (even pixel lines)
            ux, uy = fgrid.velocity_dof_coordinates(th.iu, th.iv, th.shape)
            qr, qc = np.divmod(th.q1_pixels, th.shape[1])
            cache["perm"] = fgrid.taylor_hood_order(np.concatenate([ux, qc]),
                                                    np.concatenate([uy, qr]), th.shape)
        inner = solvers.InnerSolve(A, method=self.inner, rtol=self.inner_rtol,
                                   perm=cache.get("perm"))
        y0 = cache.get("multipliers")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            x, y, info = solvers.solve_schur_cg(inner, cache["B"], f, y0=y0, M=cache["Mschur"],
                                                rtol=self.rtol, maxiter=self.maxiter)
        cache["multipliers"] = y
        u, v = th.velocity_fields(x[:nu])
        om = th.q1_to_pixels(x[nu:])
        out = dict(state)
        out["u"], out["v"] = u[:H, :W].copy(), v[:H, :W].copy()
        out["vorticity"] = om[:H, :W].copy()
        m = np.asarray(th.M.sum(axis=1)).ravel()
        div = (th.Bd @ x[:nu]) / m
        cres = (th.Bc @ x[:nu] - th.M @ x[nu:]) / m
        rec = {"iterations": info.iterations, "residual": info.residual,
               "converged": bool(info.converged and inner.converged),
               "inner_iterations": inner.iterations, "inner_calls": inner.calls,
               "inner_setup_seconds": inner.setup_time,
               "divergence_rms": float(np.sqrt(np.mean(div**2))),
               "curl_constraint_rms": float(np.sqrt(np.mean(cres**2))),
               "schur_seconds": time.perf_counter() - ts, "padded": th.shape != (H, W)}
        msgs = []
        if not info.converged:
            msgs.append(f"Schur-complement CG did not converge at level {lin.level} (cut-off "
                        f"{lin.cutoff:.3f}): relative residual {info.residual:.2e} after "
                        f"{info.iterations} iterations")
        if not inner.converged:
            msgs.append(f"inner AMG-CG solves reached only residual {inner.worst:.2e}")
        if msgs:
            rec["warning"] = "; ".join(msgs)
        return out, rec


def estimate_pair(
    im1: np.ndarray,
    im2: np.ndarray,
    *,
    omega_pred: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    smoothness: float = DEFAULT_LAMBDA,
    augmentation: float = DEFAULT_MU,
    vorticity_smoothness: float = DEFAULT_KAPPA,
    divergence: str = "exact",
    vorticity_levels: int = 1,
    hs_smoothness: float = DEFAULT_SMOOTHNESS,
    levels: int | None = None,
    scale_space: int = 5,
    max_displacement: float | None = None,
    warps: int | str = 1,
    rtol: float = 1e-5,
    maxiter: int = 300,
    schur_augmentation: float = 1.0,
    inner: str = "direct",
    initial: dict | None = None,
) -> tuple[Flow, dict]:
    """One frame pair of the vorticity-transport estimator, given the prediction ω_T.

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames jointly scaled to [0, 1].
    omega_pred : (H, W) float, optional
        Predicted vorticity ω_T at the *midpoint* grid (1/frame); ``None`` = 0.
    smoothness, augmentation, vorticity_smoothness : float
        λ, μ, κ of (5.35)/(5.39) (thesis 0.005, 0.0025, 0.0005).
    divergence : {"exact", "relaxed"}
        Constraint (5.35) or penalty (5.41) on ∇·u.
    vorticity_levels, hs_smoothness
        See :class:`VorticityTransportSolver`.
    levels, scale_space, max_displacement, warps, mask, initial
        As for :func:`femflow.estimators.horn_schunck.estimate`.
    rtol, maxiter : float, int
        Schur-complement CG tolerance and cap per linearisation.
    schur_augmentation : float
        γ, see :class:`VorticityTransportSolver`.
    inner : {"direct", "amg"}
        Inner solver of the primal block, see :class:`VorticityTransportSolver`.

    Returns
    -------
    flow : Flow
        ``u, v`` on the frame-1 grid; ``fields["vorticity"]`` (frame-1 grid) and
        ``fields["vorticity_predicted"]`` (ω_T moved to the frame-1 grid).
    midpoint : dict
        ``"u", "v", "vorticity"``: the finest-level midpoint fields (the
        input of the next prediction).
    """
    check_positive(smoothness, "smoothness")
    check_positive(augmentation, "augmentation")
    check_positive(vorticity_smoothness, "vorticity_smoothness")
    check_positive(hs_smoothness, "hs_smoothness")
    if divergence not in ("exact", "relaxed"):
        raise ValueError(f"divergence must be 'exact' or 'relaxed', got {divergence!r}")
    if inner not in ("direct", "amg"):
        raise ValueError(f"inner must be 'direct' or 'amg', got {inner!r}")
    check_positive(schur_augmentation, "schur_augmentation", allow_zero=True)
    if isinstance(vorticity_levels, bool) or not isinstance(vorticity_levels, (int, np.integer)) \
            or vorticity_levels < 1:
        raise ValueError(f"vorticity_levels must be a positive integer, got {vorticity_levels!r}")
    if omega_pred is not None:
        omega_pred = np.asarray(omega_pred, dtype=np.float64)
        if omega_pred.shape != np.shape(im1):
            raise ValueError(f"omega_pred has shape {omega_pred.shape}, the frames have "
                             f"{np.shape(im1)}")
        if not np.all(np.isfinite(omega_pred)):
            raise ValueError("omega_pred contains NaN/inf")
    solver = VorticityTransportSolver(
        omega_pred=omega_pred,
        smoothness=float(smoothness), augmentation=float(augmentation),
        vorticity_smoothness=float(vorticity_smoothness), divergence=divergence,
        vorticity_levels=int(vorticity_levels), hs_smoothness=float(hs_smoothness),
        rtol=float(rtol), maxiter=int(maxiter), schur_augmentation=float(schur_augmentation),
        inner=inner)
    res = coarse_to_fine(im1, im2, solver, levels=levels, max_displacement=max_displacement,
                         scale_space=scale_space, warps=warps, mask=mask, initial=initial)
    om_mid = res.state.get("vorticity")
    if om_mid is None:  # pragma: no cover - the finest level always runs the saddle solve
        raise RuntimeError("the vorticity prior did not run on the finest level")
    from .div_curl import _to_frame1

    pred = np.zeros_like(om_mid) if omega_pred is None else np.asarray(omega_pred)
    fields = {"vorticity": _to_frame1(om_mid, res.u, res.v),
              "vorticity_predicted": _to_frame1(pred, res.u, res.v)}
    options = dict(smoothness=smoothness, augmentation=augmentation,
                   vorticity_smoothness=vorticity_smoothness, divergence=divergence,
                   vorticity_levels=vorticity_levels, hs_smoothness=hs_smoothness,
                   levels=res.info["levels"], scale_space=scale_space,
                   max_displacement=max_displacement, warps=warps, rtol=rtol, maxiter=maxiter,
                   schur_augmentation=schur_augmentation, inner=inner)
    flow = res.to_flow("vorticity-transport", options, mask=mask, fields=fields)
    mid = {"u": res.state["u"], "v": res.state["v"], "vorticity": om_mid}
    return flow, mid


def predict(mid: dict, *, nu: float = DEFAULT_NU) -> np.ndarray:
    """ω_T for the next pair: transport the midpoint vorticity by the midpoint velocity."""
    return transport(mid["vorticity"], mid["u"], mid["v"], nu=nu, dt=1.0)


# --------------------------------------------------------------------------- sequences
def _load_frame(item, index: int, shape) -> np.ndarray:
    """One frame of a sequence: an array or a file path, checked, naming the frame."""
    import os

    from .._validate import as_image

    if isinstance(item, (str, os.PathLike)):
        from ..imaging import read_image

        try:
            item = read_image(item)
        except (OSError, ValueError) as exc:
            raise ValueError(f"frame {index} ({item}) could not be read: {exc}") from exc
    a = as_image(item, name=f"frame {index}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"frame {index} has shape {a.shape}, frame 0 has {shape}: every frame "
                         "of a sequence must have the same size (crop or pad them)")
    return a


def _frame_pairs(frames):
    """Yield ``(k, im1, im2)`` for consecutive pairs, holding only two frames at a time."""
    from .._validate import as_image_pair

    it = iter(frames)
    shape = None
    prev = None
    k = -1
    for k, item in enumerate(it):
        cur = _load_frame(item, k, shape)
        shape = cur.shape
        if prev is not None:
            yield (k - 1, *as_image_pair(prev, cur))
        prev = cur
    if k < 1:
        raise ValueError(f"a sequence needs at least 2 frames, got {k + 1}")


def _hs_vorticity(im1, im2, pair_options) -> np.ndarray:
    """ω₀ from a Horn–Schunck estimate of the first pair (midpoint grid)."""
    from .div_curl import nodal_div_curl

    keys = ("levels", "scale_space", "max_displacement", "warps", "mask")
    opts = {k: pair_options[k] for k in keys if k in pair_options}
    res = coarse_to_fine(im1, im2, HornSchunckSolver(
        smoothness=pair_options.get("hs_smoothness", DEFAULT_SMOOTHNESS), brightness=None),
        **opts)
    return nodal_div_curl(res.state["u"], res.state["v"])[1]


def _reverse(mid: dict) -> np.ndarray:
    """Backward prediction: transport ``mid``'s vorticity by −u over one frame.

    Pure advection: diffusion backwards in time would be anti-diffusion (ill
    posed) and forward diffusion blurs twice; the limiter's numerical
    dissipation keeps the step stable.
    """
    return transport(mid["vorticity"], -mid["u"], -mid["v"], nu=0.0, dt=1.0)


def estimate_sequence(
    frames,
    *,
    mode: str = "online",
    initial: str = "horn-schunck",
    viscosity: float = DEFAULT_NU,
    smoothness: float = DEFAULT_LAMBDA,
    augmentation: float = DEFAULT_MU,
    vorticity_smoothness: float = DEFAULT_KAPPA,
    **options,
):
    """Vorticity-transport estimation over a frame sequence (thesis §5.4; METHODS.md §6).

    A generator yielding one :class:`~femflow.Flow` per consecutive frame pair.

    ``mode="online"`` (the thesis' receding horizon): pair k is estimated
    with the prior ω_T = transport of pair k−1's vorticity by its velocity
    over one frame interval (Fromm–van Leer + Crank–Nicolson, viscosity ν);
    only two frames and one set of fields are held, so memory per frame is
    fixed and ``frames`` may be an iterator over file paths that never all
    sit in memory.  Each flow is yielded as soon as its second frame is read.

    ``mode="smoothing"`` (beyond the thesis, its §6.2 a-posteriori variant):
    an on-line forward pass runs to the end of the sequence, where the
    estimate has accumulated the whole history; a backward sweep then
    re-estimates the pairs from the last to the first, each with the prior
    transported *backwards* from the pair after it (its backward-sweep
    vorticity carried by −u over one interval without diffusion —
    anti-diffusion would be ill posed, and forward diffusion blurred the
    prior: mean endpoint error 0.569 on-line, 0.551 smoothing without and
    no gain with diffusion, 48² turbulence, seed 3, 6 pairs; the last pair
    keeps its forward prior).  Early frames thus profit from the memory built up over
    the later ones.  This mode holds the list of frames (file paths are
    re-read, arrays are kept) and the yielded flows, and yields only after
    both passes.

    Parameters
    ----------
    frames : iterable of (H, W) arrays or file paths
        At least two frames of equal shape; each pair is scaled jointly to [0, 1].
    mode : {"online", "smoothing"}
    initial : {"horn-schunck", "zero"}
        ω₀, the prior of the first pair: the vorticity of a Horn–Schunck
        estimate of that pair (default; lower error over the first frames on
        the turbulence sequences of docs/vorticity.md) or 0 (the thesis).
    viscosity : float
        ν of the transport (px²/frame; thesis 1).
    smoothness, augmentation, vorticity_smoothness : float
        λ, μ, κ (thesis 0.005, 0.0025, 0.0005).
    **options
        Passed to :func:`estimate_pair` (``divergence="relaxed"``, ``levels``,
        ``scale_space``, ``mask``, …).

    Yields
    ------
    Flow
        ``u, v`` (frame-1 grid of the pair), ``fields["vorticity"]`` (the
        estimated ω) and ``fields["vorticity_predicted"]`` (the prior ω_T
        it was estimated with), ``info["frame"]`` = index of the pair's
        first frame, ``info["mode"]``.

    Raises
    ------
    ValueError
        Fewer than two frames, a frame of another shape, a non-finite or
        unreadable frame (the message names the frame), unknown mode/initial.
    """
    if mode not in ("online", "smoothing"):
        raise ValueError(f"mode must be 'online' or 'smoothing', got {mode!r}")
    if initial not in ("zero", "horn-schunck"):
        raise ValueError(f"initial must be 'zero' or 'horn-schunck', got {initial!r}")
    check_positive(viscosity, "viscosity", allow_zero=True)
    params = dict(smoothness=smoothness, augmentation=augmentation,
                  vorticity_smoothness=vorticity_smoothness, **options)
    nu = float(viscosity)

    def _tag(flow, k, m, t0):
        flow.info.update(frame=k, mode=m, initial=initial, viscosity=nu)
        flow.info.setdefault("timings", {})["total"] = time.perf_counter() - t0
        flow.info["options"] = dict(flow.info.get("options", {}), viscosity=nu, mode=m,
                                    initial=initial)
        return flow

    def prior(mid, im1, im2):
        """ω_T: transported from the previous pair, else the first pair's start (ω₀)."""
        if mid is not None:
            return predict(mid, nu=nu)
        return _hs_vorticity(im1, im2, params) if initial == "horn-schunck" else None

    if mode == "online":
        mid = None
        for k, im1, im2 in _frame_pairs(frames):
            t0 = time.perf_counter()
            flow, mid = estimate_pair(im1, im2, omega_pred=prior(mid, im1, im2), **params)
            yield _tag(flow, k, "online", t0)
        return

    # smoothing: an on-line forward pass, then a backward sweep started from its end
    items = list(frames)
    mid = prev = None
    npairs = 0
    for _k, im1, im2 in _frame_pairs(items):
        prev, mid = mid, estimate_pair(im1, im2, omega_pred=prior(mid, im1, im2), **params)[1]
        npairs += 1
    out: list[Flow | None] = [None] * npairs
    back = None
    for k in range(npairs - 1, -1, -1):
        t0 = time.perf_counter()
        im1, im2 = _pair(items, k)
        if back is not None:
            pred = _reverse(back)
        elif prev is not None:   # the last pair: the forward prediction, as on-line
            pred = predict(prev, nu=nu)
        else:                    # a single pair: its own forward estimate
            pred = mid["vorticity"]
        flow, back = estimate_pair(im1, im2, omega_pred=pred, **params)
        out[k] = _tag(flow, k, "smoothing", t0)
    yield from out


def _pair(items, k):
    from .._validate import as_image_pair

    a = _load_frame(items[k], k, None)
    b = _load_frame(items[k + 1], k + 1, a.shape)
    return as_image_pair(a, b)
