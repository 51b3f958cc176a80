"""Optical Stokes Flow: motion estimation as optimal control of the Stokes equations (§5.3, App. B).

At one linearisation of the symmetric data term (the coarse-to-fine driver
supplies ``Ix, Iy, It`` and the field ``u0`` it linearised at), the controls
body force f, boundary velocity g (and, relaxed, the divergence d) minimise
(eq. 5.15, with the β-term of §5.3.1)::

    J(f, g, d) = ½ ∫_Ω (Ix (u − u0) + Iy (v − v0) + It)² dx
                 + α/2 ∫_{Ω∖Ω₀} |f|² dx + α/2 ∫_{Ω₀} (ε|f|² + κ|∇f|²) dx
                 + γ/2 ∫_Γ |∂_t g|² dΓ + β/2 ∫_Ω d² dx

(in the no-penalty region Ω₀ the force is smooth rather than small: ε = 10⁻³,
κ = 100 px²; :data:`NO_PENALTY_SMOOTHNESS`)

subject to the state equation (5.14 / 5.24)::

    −μ Δu + ∇p = f,   ∇·u = −d (d = 0 unless β is given),   u = g on Γ.

The reduced gradient (5.23) needs one adjoint Stokes solve with the data
residual as right-hand side; the Stokes operator is self-adjoint, so state and
adjoint share one assembled Taylor–Hood operator and one preconditioner per
pyramid level (:class:`femflow.fem.solvers.StokesSolver`).

Discretisation
--------------
* One Q2–Q1 element per 2×2 pixel block (mesh spacing 2 px): the nine Q2
  velocity nodes are pixel centres, the Q1 pressure nodes every second pixel.
  An even side gets one extra row/column (bottom/right) that carries no data
  term; it is cropped from the result.
* The data term is integrated with pixel quadrature (one point per pixel
  centre with the pixel-area weights of the image grid: ¼ at corners, ½ on
  edges) — the velocity nodes are the pixels, so the data term and the adjoint
  load are pointwise; everything else is assembled from the forms in
  :mod:`femflow.fem.forms.stokes` (consistent vector mass for the force load,
  :func:`~femflow.fem.forms.force_penalty_mass` for α,
  :func:`~femflow.fem.forms.stokes.force_smoothness` for κ in Ω₀,
  :func:`~femflow.fem.forms.tangential_stiffness` on a facet basis for γ,
  the Q1 mass for d).
* Controls: f at the velocity nodes, g at the boundary velocity nodes, d at
  the pressure nodes.  The gradients of the discrete J are dual vectors; the
  descent directions are their L² Riesz representers (lumped masses of Ω, Γ
  and the pressure space), so step sizes and L-BFGS mean the same on every
  level.  g is kept flux-free (``∫_Γ g·n = 0``, the discrete form
  ``∑ g_i ∫_Ω div φ_i = 0``) and d mean-free by L²-orthogonal projections
  (the thesis' mean subtraction in 5.23b), after every update.
* At one linearisation J is quadratic in the controls, so a line search along
  a direction p costs one state solve (``δu = S p``) and is exact; L-BFGS
  (default) then needs one state and one adjoint solve per iteration, the
  gradient Algorithm 1 (``optimizer="gradient"``, two adaptive step sizes
  halved on increase and ×3/2 on success) two of each.
* Coarse-to-fine: Horn–Schunck on the coarse levels and on the scale-space
  steps before the last one (the thesis' cheaper option; with H&S's default
  robust coarse levels, ``HornSchunckSolver.coarse_robust``), Optical Stokes Flow
  on the last scale-space step (and its warps) of the ``stokes_levels`` finest
  levels.  Each Stokes step starts from the controls that reproduce the
  current field's divergence-free part (g its boundary trace, f the solenoidal
  part of its viscous force; the gradient part is carried by the pressure).
  Forces are reported in finest-level units (μ·(px/frame)/px²), the pressure
  is level-independent.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from .._validate import as_mask, check_positive
from ..fem import forms, meshes, solvers
from ..fem import grid as fgrid
from ..fem.forms.divcurl import grid_divcurl_operators
from ..fem.forms.stokes import force_smoothness, force_tangential_smoothness
from ..flow import Flow
from ..imaging import pyramid
from .coarse_to_fine import ROBUST_DATA_EPS2, Linearisation, coarse_to_fine
from .horn_schunck import NO_SLIP_WEIGHT, HornSchunckSolver, rest_nodes, solve_with_boundary

log = logging.getLogger(__name__)

#: σ (px) of the finest level's derivative filters for Optical Stokes Flow (the driver's
#: ``derivative_sigma``; H&S and the other dense methods use 0.85).  The sweep of
#: ``studies/derivative_filters.py stokes`` on the tuning pairs (seeds 8000+) had the lowest
#: geometric mean error at 0.6 (0.927 of σ = 1, 0.972 at 0.85; turbulence −13 to −15 %):
#: the force penalty holds the small scales that less smoothing lets the data see
STOKES_DERIVATIVE_SIGMA = 0.6

__all__ = ["estimate", "StokesLevel", "StokesControlSolver", "Controls", "DEFAULT_VISCOSITY",
           "STOKES_DERIVATIVE_SIGMA", "DEFAULT_FORCE_PENALTY", "DEFAULT_BOUNDARY_SMOOTHNESS",
           "PRESSURE_UNITS", "FORCE_UNITS", "auto_crops", "influence_terms"]

#: thesis §5.3.3: μ = 1, α = 10⁻³, γ = 2·10⁻³ (gray values in [0, 1]).  femflow's default
#: α is 30× the thesis': the thesis stopped its gradient method early, which regularises
#: on its own; the *exact* minimiser with the thesis α over-fits (turbulence: vorticity
#: error 1.2× H&S's).  α = 3·10⁻² (γ = 2α as in the thesis) was chosen on two 128² crops
#: of femflow's turbulence pair (seeds 7, 11) and one small Poiseuille pair, and checked
#: on seeds and flows not used for it (docs/stokes.md).  It is the start of the search of
#: ``force_penalty="auto"`` (the default), which raises α where the data support a
#: smoother flow.  With the σ = 0.6 derivative filters and two steps of iterated Tikhonov
#: (the defaults) creeping flows without body forces get 1.1–1.9, the Cemagref-like
#: turbulence pairs 0.19–0.31 and the FLUID DNS pair 0.057 (one step: 0.4–0.95, 0.07–0.12
#: and 3·10⁻²; σ = 1 and one step: 0.2–0.27, and 3·10⁻² on all turbulence pairs).
THESIS_FORCE_PENALTY = 1e-3
THESIS_BOUNDARY_SMOOTHNESS = 2e-3
DEFAULT_VISCOSITY = 1.0
DEFAULT_FORCE_PENALTY = 3e-2
#: γ / α when ``boundary_smoothness`` is not given (the thesis' ratio, 2·10⁻³ / 10⁻³)
BOUNDARY_SMOOTHNESS_RATIO = 2.0
DEFAULT_BOUNDARY_SMOOTHNESS = BOUNDARY_SMOOTHNESS_RATIO * DEFAULT_FORCE_PENALTY
#: ``force_penalty="auto"``: α minimising the modified GCV score (γ_GCV = AUTO_GCV_GAMMA,
#: :func:`~femflow.estimators.smoothness.gcv_score`) of the exact minimiser on up to four
#: AUTO_CROP² crops of the first Stokes linearisation (:func:`auto_crops`), on
#: the grid DEFAULT_FORCE_PENALTY · AUTO_STEP^k within AUTO_RANGE, AUTO_PROBES
#: Hutchinson probes per candidate.  The range starts at the default: GCV may only raise
#: α.  GCV under-smooths where the residuals are correlated (measured: a 97² Poiseuille
#: pair at 25 % noise, GCV's α 0.044 gives 0.546 px, α = 0.3 0.455 px; the clean FLUID
#: DNS pair, GCV's α 3·10⁻³ lowers the EPE 9 % but raises the vorticity error 15 %),
#: while a GCV minimum above the default is real (creeping flows without body forces:
#: Poiseuille 257² RMS 0.0325 → 0.0238 px at α 0.227, measured with σ = 1 derivative
#: filters; 0.0197 px at α 0.43 with the default σ = 0.6, 0.0191 px at α 1.36 with two
#: Tikhonov steps).
AUTO_RANGE = (DEFAULT_FORCE_PENALTY, 10.0)
#: steps of iterated Tikhonov of the exact minimiser (``tikhonov_steps``): the second step
#: fits the data residual the first left, penalising only its own increment of the
#: controls.  A mode the data determine with a weight s relative to the penalty keeps
#: 1 − (1 + s)⁻² of its amplitude instead of s / (1 + s): less loss where the data are good,
#: as little noise where they are not, and GCV raises α to match.  Chosen on the 256²
#: turbulence pair of seed 7 (EPE 0.0677 → 0.0653 px with two steps, three the same);
#: the analytic, turbulence and moderately noisy pairs checked after that improved by
#: 3–10 %; the out-of-plane pair and a Poiseuille pair at 50 % noise lost 7–10 %, and the
#: relaxed model (β), which lost 6–32 %, keeps one step (docs/stokes.md, "Iterated Tikhonov").
TIKHONOV_STEPS = 2
AUTO_STEP = 10 ** 0.5
AUTO_GCV_GAMMA = 2.0
AUTO_CROP = 96
AUTO_PROBES = 2
#: units of the outputs (the image grid: lengths in px, time in frame intervals)
PRESSURE_UNITS = "viscosity * (px/frame) / px"
FORCE_UNITS = "viscosity * (px/frame) / px^2"
_OPTIMIZERS = ("auto", "direct", "tiled", "lbfgs", "gradient")
#: force penalty inside Ω₀ relative to α: an exactly unpenalised force leaves the velocity
#: in Ω₀ undetermined wherever the image has no texture (the exact minimiser is singular)
NO_PENALTY_FACTOR = 1e-3
#: smoothness of the force inside Ω₀: ``κ/2 ∫_{Ω₀} |∇f|²`` with κ = NO_PENALTY_SMOOTHNESS·α
#: (a length², px² of the level's grid; ℓ = 10 px).  0 = a pointwise force, which never
#: helped with the exact minimiser (large noisy forces in the bands, docs/stokes.md).
#: Chosen on the annular gap and Poiseuille pairs of seed 3 (133², 129²; flat from 30 to
#: 300) and checked on seed 17 and the thesis-size pairs of seed 101.
NO_PENALTY_SMOOTHNESS = 100.0
#: which derivative of f the smoothness in Ω₀ penalises: "gradient" (|∇f|², default) or
#: "tangential" (|∂_t f|² only, t the bands' direction from the mask's structure tensor;
#: 1–4 % lower RMS on the annular gap but 1.5–2.2× the pressure spread)
NO_PENALTY_DERIVATIVE = "gradient"
_DERIVATIVES = ("gradient", "tangential")
#: tightest MINRES tolerance L-BFGS falls back to when an inexact step raised J
LBFGS_MIN_RTOL = 1e-10
#: padded finest level (pixels) up to which "auto" always uses the direct optimiser
DIRECT_MAX_PIXELS = 320 * 320
#: peak resident memory of the direct optimiser, measured on the annular-gap pairs:
#: 3.3 GB at 257², 11.3 GB at 441² (fill 1.2·10⁸ and 4.4·10⁸ entries); the fit
#: ``DIRECT_PEAK_GB_257 · (N / 257²) ** DIRECT_PEAK_EXPONENT`` through both
DIRECT_PEAK_GB_257 = 3.3
DIRECT_PEAK_EXPONENT = 1.15
#: side (px) and overlap (px) of the tiles of ``optimizer="tiled"`` (the default above
#: DIRECT_MAX_PIXELS): each tile is solved exactly, the tiles are blended with weights
#: that ramp from 0 (TILE_SKIP px inside a seam's tile edge, where a free boundary
#: control leaves the field noisy) to 1 across the overlap
TILE_SIZE = 256
TILE_OVERLAP = 64
TILE_SKIP = 8


def direct_peak_bytes(pixels: int) -> float:
    """Predicted peak memory (bytes) of :meth:`StokesLevel.minimise` on ``pixels`` pixels."""
    return DIRECT_PEAK_GB_257 * 1e9 * (float(pixels) / 257.0**2) ** DIRECT_PEAK_EXPONENT


def auto_optimizer(pixels: int) -> str:
    """The optimiser ``optimizer="auto"`` uses on a padded level of ``pixels`` pixels:
    ``"direct"`` (the exact minimiser) up to :data:`DIRECT_MAX_PIXELS`, ``"tiled"``
    (the exact minimiser per overlapping tile, the memory of one tile) above.

    Measured on the 441² annular gap (seed 5): tiled RMS 0.04237 px in 67 s and
    3.5 GB peak, direct 0.04232 px in 84 s and 11.3 GB, L-BFGS 0.114 px after its
    25-iteration budget (549 s, J 9× the minimum), H&S 0.069 px.
    """
    return "direct" if pixels <= DIRECT_MAX_PIXELS else "tiled"


def tile_starts(n: int, size: int, overlap: int) -> list[int]:
    """Start indices of tiles of ``size`` covering ``[0, n)`` with overlaps ≥ ``overlap``."""
    if n <= size:
        return [0]
    k = math.ceil((n - overlap) / (size - overlap))
    return [int(round(a)) for a in np.linspace(0, n - size, k)]


def tile_weight(n: int, start: int, stop: int, overlap: int, skip: int) -> np.ndarray:
    """1-D blending weight of the tile ``[start, stop)`` of ``[0, n)``: 1 inside, a sin²
    ramp from 0 (``skip`` px inside a seam edge) to 1 (``overlap`` px inside) towards
    every edge shared with another tile; no ramp at the image's own border."""
    i = np.arange(stop - start, dtype=np.float64) + 0.5
    w = np.ones(stop - start)

    def ramp(d):
        t = np.clip((d - skip) / max(overlap - skip, 1), 0.0, 1.0)
        return np.sin(0.5 * np.pi * t) ** 2

    if start > 0:
        w *= ramp(i)
    if stop < n:
        w *= ramp((stop - start) - i)
    return w


def pressure_from_momentum(u: np.ndarray, v: np.ndarray, fx: np.ndarray, fy: np.ndarray,
                           viscosity: float) -> np.ndarray:
    """Zero-mean pressure whose gradient best fits the momentum balance ``f + μΔu``.

    The least-squares pressure ``min_p ∫ |∇p − (f + μΔu)|²`` on the pixel grid (Q1,
    natural boundary condition): ``K p = Gₓᵀ hₓ + G_yᵀ h_y`` with ``h = f + μΔu``,
    ``Δu = −M_L⁻¹K u`` (the boundary ring copies its inner neighbours, where the
    natural-boundary rows of K are no Laplacian).  Used for the tiled optimiser, whose
    tiles' own pressures differ from the global one by more than a constant (each tile
    leaves the flux through its border free): 441² annular gap, pressure spread
    0.11–0.15 τ_w blended against 0.023–0.031 τ_w for the direct solution.
    """
    shape = u.shape
    n = u.size
    g = fgrid.grid_operators(shape)

    def laplacian(a):
        lap = -(g.K @ a.ravel()) / g.m_lumped
        lap = lap.reshape(shape)
        lap[0], lap[-1] = lap[1], lap[-2]
        lap[:, 0], lap[:, -1] = lap[:, 1], lap[:, -2]
        return lap

    hx = fx + viscosity * laplacian(u)
    hy = fy + viscosity * laplacian(v)
    bd = grid_divcurl_operators(shape).Bd  # [Gₓ, G_y]: ∫ φ_i ∂x φ_j, ∫ φ_i ∂y φ_j
    b = bd[:, :n].T @ hx.ravel() + bd[:, n:].T @ hy.ravel()
    b -= b.mean()  # exactly compatible with the constant null space
    A = (g.K + 1e-10 * sp.diags(g.m_lumped)).tocsr()
    p, _ = solvers.solve_spd(A, b, rtol=1e-8)
    p = p.reshape(shape)
    return p - p.mean()


def _empty_stats() -> dict:
    """Solve counters of a level (:attr:`StokesLevel.stats`), summed in ``info["stokes"]``."""
    return {"direct_solves": 0, "direct_time": 0.0, "direct_fill": 0, "state_solves": 0,
            "adjoint_solves": 0, "state_time": 0.0, "adjoint_time": 0.0,
            "minres_iterations": 0, "minres_failures": 0}


class _TileRecord:
    """What :func:`estimate` reads from a solved level (shape, padding, statistics) for a
    level solved in tiles; the tiles' own levels are freed after each solve."""

    def __init__(self, shape) -> None:
        self.shape = tuple(int(a) for a in shape)
        self.padded = fgrid.odd_shape(self.shape)
        self.stats = _empty_stats()


@dataclass
class Controls:
    """Control vector of one level: body force f (Nu,), boundary values g (n_D,), divergence d.

    ``d`` is ``None`` for the incompressible model (β = None).
    """

    f: np.ndarray
    g: np.ndarray
    d: np.ndarray | None = None

    def copy(self) -> Controls:
        return Controls(self.f.copy(), self.g.copy(), None if self.d is None else self.d.copy())

    def axpy(self, t: float, p: Controls) -> Controls:
        """``self + t p``."""
        return Controls(self.f + t * p.f, self.g + t * p.g,
                        None if self.d is None else self.d + t * p.d)

    def scaled(self, t: float) -> Controls:
        return Controls(t * self.f, t * self.g, None if self.d is None else t * self.d)


class StokesLevel:
    """The Taylor–Hood discretisation of one image-grid level, assembled once.

    Parameters
    ----------
    shape : (h, w)
        Pixel grid of the level; an even side is padded by one row/column.
    viscosity : float
        μ.
    force_penalty : float
        α.
    boundary_smoothness : float
        γ.
    divergence_penalty : float or None
        β; ``None`` = incompressible (no d control).
    no_penalty : (h, w) bool or None
        Ω₀ (True = no pointwise force penalty).
    rtol : float
        Relative MINRES tolerance of the state and adjoint solves.
    tikhonov_steps : int
        Steps of :meth:`minimise` (iterated Tikhonov, :meth:`solve_iterated`); 1 (default)
        = the exact minimiser of J.
    no_penalty_factor, no_penalty_smoothness, no_penalty_derivative
        The force penalty in Ω₀: ``α/2 ∫_{Ω₀} (factor |f|² + κ|∇f|²)`` (or ``κ|∂_t f|²``
        with ``"tangential"``) with κ = smoothness·α; defaults
        :data:`NO_PENALTY_FACTOR`, :data:`NO_PENALTY_SMOOTHNESS`,
        :data:`NO_PENALTY_DERIVATIVE`.

    Attributes
    ----------
    solver : StokesSolver
        The one operator/preconditioner of the level (state and adjoint).
    dof_x, dof_y : (hp·wp,) int
        Velocity dof of each (padded) pixel, per component.
    Mf : (Nu, Nu) sparse
        The whole force penalty ``½ fᵀ Mf f`` (α M_χ + ακ K_Ω₀).
    band : int array
        Interior velocity dofs coupled by the smoothness in Ω₀ (explicit unknowns f_b of
        the direct optimality system).
    """

    def __init__(self, shape, *, viscosity: float, force_penalty: float,
                 boundary_smoothness: float, divergence_penalty: float | None,
                 no_penalty: np.ndarray | None, rtol: float = 1e-6, maxiter: int = 500,
                 lumped: bool = True, no_penalty_factor: float | None = None,
                 no_penalty_smoothness: float | None = None,
                 no_penalty_derivative: str | None = None,
                 tikhonov_steps: int = 1) -> None:
        from skfem import FacetBasis, asm

        h, w = (int(s) for s in shape)
        self.shape = (h, w)
        self.tikhonov_steps = int(tikhonov_steps)
        self.padded = fgrid.odd_shape((h, w))
        hp, wp = self.padded
        self.mu = float(viscosity)
        self.alpha = float(force_penalty)
        self.gamma = float(boundary_smoothness)
        self.beta = None if divergence_penalty is None else float(divergence_penalty)
        mesh = meshes.image_grid(((hp + 1) // 2, (wp + 1) // 2), spacing=2.0)
        self.solver = solvers.StokesSolver(mesh, mu=self.mu, rtol=rtol, maxiter=maxiter)
        bu, bp = self.solver.basis_u, self.solver.basis_p
        self.nu, self.np_ = bu.N, bp.N
        # pixel <-> dof maps (Q2 nodes are the pixel centres)
        self.dof_x, self.dof_y = fgrid.taylor_hood_pixel_dofs(bu, self.padded)
        # pixel-area weights: data quadrature and the lumped mass of the Riesz map on Ω
        self.m_pix = np.asarray(fgrid.grid_operators(self.padded).m_lumped)
        self.m_u = np.empty(self.nu)
        self.m_u[self.dof_x] = self.m_pix
        self.m_u[self.dof_y] = self.m_pix
        chi = np.ones(self.padded, dtype=bool)
        if no_penalty is not None:
            chi = ~self.pad(no_penalty.astype(bool))
        self.no_penalty = ~chi
        self.lumped = bool(lumped)
        factor = NO_PENALTY_FACTOR if no_penalty_factor is None else float(no_penalty_factor)
        kappa = (NO_PENALTY_SMOOTHNESS if no_penalty_smoothness is None
                 else float(no_penalty_smoothness))
        deriv = NO_PENALTY_DERIVATIVE if no_penalty_derivative is None else no_penalty_derivative
        if deriv not in _DERIVATIVES:
            raise ValueError(f"no_penalty_derivative must be one of {_DERIVATIVES}, got {deriv!r}")
        if factor <= 0.0 or kappa < 0.0:
            raise ValueError("no_penalty_factor must be > 0 and no_penalty_smoothness >= 0 "
                             f"(got {factor}, {kappa}): the force in Ω₀ needs some penalty")
        self.no_penalty_factor, self.no_penalty_smoothness = factor, kappa
        self.no_penalty_derivative = deriv
        # force-penalty weight per pixel: 1 outside Ω₀, no_penalty_factor inside
        pen = np.where(chi, 1.0, factor).ravel()
        self.pen_u = np.empty(self.nu)
        self.pen_u[self.dof_x] = pen
        self.pen_u[self.dof_y] = pen
        if self.lumped:
            # pixel quadrature for the force too (the data term's rule): diagonal masses
            self.Mc = sp.diags(self.m_u).tocsr()
            self.Malpha = sp.diags(self.m_u * self.pen_u).tocsr()
        else:
            self.Mc = asm(forms.vector_mass, bu).tocsr()
            xq = np.asarray(bu.global_coordinates())  # (2, nelems, nqp), x = col, y = row
            rq = np.clip(np.rint(xq[1]).astype(np.int64), 0, hp - 1)
            cq = np.clip(np.rint(xq[0]).astype(np.int64), 0, wp - 1)
            self.Malpha = asm(forms.force_penalty_mass, bu,
                              chi=np.where(chi, 1.0, factor)[rq, cq]).tocsr()
        # boundary Γ: all boundary velocity dofs are controls
        D = self.solver.dirichlet_dofs
        self.D = D
        keep = np.ones(self.nu)
        keep[D] = 0.0
        self.keep = keep
        self.momentum_rows = np.flatnonzero(keep > 0)  # interior velocity dofs
        # the force's smoothness in Ω₀ (quadrature points in Ω₀; interior dofs only, the
        # force on Γ does not enter the state): Mf = α (M_χ + κ K_Ω₀) is the whole f-penalty
        self.Mf = self.alpha * self.Malpha
        self.band = np.zeros(0, dtype=np.int64)
        if kappa > 0.0 and self.no_penalty.any():
            xq = np.asarray(bu.global_coordinates())
            rq = np.clip(np.rint(xq[1]).astype(np.int64), 0, hp - 1)
            cq = np.clip(np.rint(xq[0]).astype(np.int64), 0, wp - 1)
            chi0 = self.no_penalty[rq, cq].astype(np.float64)
            if deriv == "tangential":
                t = _band_tangent(self.no_penalty)
                K0 = asm(force_tangential_smoothness, bu, chi=chi0,
                         t=np.stack([t[0][rq, cq], t[1][rq, cq]]))
            else:
                K0 = asm(force_smoothness, bu, chi=chi0)
            K0 = (sp.diags(keep) @ K0 @ sp.diags(keep)).tocsr()
            K0.eliminate_zeros()
            self.band = np.flatnonzero(np.diff(K0.indptr) > 0)  # dofs the smoothness couples
            self.Mf = (self.Mf + (self.alpha * kappa) * K0).tocsr()
        fb = FacetBasis(mesh, bu.elem, intorder=4)
        self.L = asm(forms.tangential_stiffness, fb).tocsr()[D][:, D].tocsr()
        self.m_g = np.asarray(asm(forms.vector_mass, fb).sum(axis=1)).ravel()[D]
        # ∫_Ω div φ_i = ∫_Γ φ_i · n: the discrete flux functional of g
        self.flux = -np.asarray(self.solver.divergence_matrix.sum(axis=0)).ravel()[D]
        self.n_hat = self.flux / self.m_g  # Riesz representer of the flux in L²(Γ)
        self._flux_norm = float(self.flux @ self.n_hat)
        self.Mp = asm(forms.mass, bp).tocsr()
        self.m_p = np.asarray(self.Mp.sum(axis=1)).ravel()
        if self.lumped:
            self.Mp = sp.diags(self.m_p).tocsr()
        self.p_shape = ((hp + 1) // 2, (wp + 1) // 2)
        self.P1 = fgrid.q1_to_pixels_matrix(self.padded)  # Q1 pressure -> pixel centres
        self.A = self.solver.velocity_matrix
        self.B = self.solver.divergence_matrix
        self.s = self.solver.dirichlet_scale
        self.stats = _empty_stats()

    def set_weights(self, force_penalty: float, boundary_smoothness: float) -> None:
        """New α and γ (the force penalty ``Mf`` is α times a fixed matrix)."""
        self.Mf = (self.Mf * (float(force_penalty) / self.alpha)).tocsr()
        self.alpha = float(force_penalty)
        self.gamma = float(boundary_smoothness)

    # ------------------------------------------------------------ pixel <-> dofs
    def pad(self, a: np.ndarray) -> np.ndarray:
        """(h, w) pixel field -> (hp, wp), edge-replicated in the extra row/column."""
        return fgrid.pad_to(a, self.padded)

    def crop(self, a: np.ndarray) -> np.ndarray:
        h, w = self.shape
        return a[:h, :w]

    def to_dofs(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Padded pixel fields (hp, wp) -> velocity dof vector (Nu,)."""
        x = np.empty(self.nu)
        x[self.dof_x] = u.ravel()
        x[self.dof_y] = v.ravel()
        return x

    def to_pixels(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Velocity dof vector -> padded pixel fields (hp, wp)."""
        return x[self.dof_x].reshape(self.padded), x[self.dof_y].reshape(self.padded)

    def pressure_pixels(self, p: np.ndarray) -> np.ndarray:
        """Q1 pressure dofs -> bilinear values at the padded pixel centres (hp, wp)."""
        return (self.P1 @ p).reshape(self.padded)

    # ------------------------------------------------------------ projections
    def project_g(self, g: np.ndarray) -> np.ndarray:
        """L²(Γ)-orthogonal projection onto flux-free boundary data (∫_Γ g·n = 0)."""
        return g - self.n_hat * (self.flux @ g) / self._flux_norm

    def project_d(self, d: np.ndarray) -> np.ndarray:
        """L²-orthogonal projection onto mean-free divergence controls (∫ d = 0)."""
        return d - (self.m_p @ d) / self.m_p.sum()

    def project(self, x: Controls) -> Controls:
        return Controls(x.f, self.project_g(x.g), None if x.d is None else self.project_d(x.d))

    def zero_controls(self) -> Controls:
        return Controls(np.zeros(self.nu), np.zeros(self.D.size),
                        None if self.beta is None else np.zeros(self.np_))

    def inner(self, a: Controls, b: Controls) -> float:
        """L² inner product of two controls (lumped masses of Ω, Γ, pressure space)."""
        out = float(np.sum(self.m_u * a.f * b.f) + np.sum(self.m_g * a.g * b.g))
        if a.d is not None:
            out += float(np.sum(self.m_p * a.d * b.d))
        return out

    def solenoidal_part(self, h: np.ndarray) -> np.ndarray:
        """``h − ∇p₀`` with p₀ minimising ``‖h − ∇p₀‖²`` (lumped L², interior nodes): the
        discrete Helmholtz split of a force into the part a pressure cannot balance.
        ``∇p`` is the velocity field ``M_L⁻¹ P Bᵀ p``; p₀ solves the pressure Poisson
        system ``B P M_L⁻¹ P Bᵀ p₀ = B P h`` (AMG-CG)."""
        PBt = sp.diags(self.keep / self.m_u) @ self.B.T.tocsr()
        S = (self.B @ sp.diags(self.keep) @ PBt).tocsr()
        rhs = self.B @ (self.keep * h)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            p0, _ = solvers.solve_spd(S, rhs - rhs.mean(), rtol=1e-8, maxiter=500)
        return h - PBt @ p0

    # ------------------------------------------------------------ state / adjoint
    def _solve(self, kind: str, **kw):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            u, p, info = self.solver.solve(**kw)
        st = self.stats
        st[kind + "_solves"] += 1
        st[kind + "_time"] += time.perf_counter() - t0
        st["minres_iterations"] += info.iterations
        st["minres_failures"] += int(not info.converged)
        return u, p

    def state(self, x: Controls, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Solve ``−μΔu + ∇p = f, ∇·u = −d, u = g on Γ`` -> (u (Nu,), p (Np,))."""
        x = self.project(x)
        return self._solve("state", g=x.g, rhs=self.Mc @ x.f,
                           rhs_p=None if x.d is None else self.Mp @ x.d, x0=x0)

    def adjoint(self, e: np.ndarray, x0: np.ndarray | None = None):
        """Solve ``K λ = [e; 0]`` (adjoint Stokes with the data-term load ``e``, same operator).

        Returns ``(λ_u (Nu,), λ_p (Np,))``; on Γ ``λ_u = e / s`` (identity rows).
        """
        lu, lp = self._solve("adjoint", rhs=e, x0=x0)
        lu[self.D] = e[self.D] / self.s
        return lu, lp - lp.mean()  # the transpose of the solver's mean projection of b_p

    def gradient(self, x: Controls, lu: np.ndarray, lp: np.ndarray) -> Controls:
        """Dual gradient of the reduced J (eq. 5.23 discretised) at controls ``x`` given λ."""
        lu_in = self.keep * lu
        gf = self.Mc @ lu_in + self.Mf @ x.f
        D = self.D
        gg = (-(self.A @ lu_in) + self.s * (1.0 - self.keep) * lu - self.B.T @ lp)[D]
        gg = gg + self.gamma * (self.L @ x.g)
        gd = None
        if x.d is not None:
            gd = self.Mp @ lp + self.beta * self.m_p * x.d
        return Controls(gf, gg, gd)

    def riesz(self, dual: Controls) -> Controls:
        """L² Riesz representer of a dual gradient, projected onto the admissible controls
        (the gradient of ``J(P x)``)."""
        d = None if dual.d is None else self.project_d(dual.d / self.m_p)
        return Controls(dual.f / self.m_u, self.project_g(dual.g / self.m_g), d)

    def dual_projected(self, dual: Controls) -> Controls:
        """Dual gradient of ``x ↦ J(P x)``: ``Pᵀ`` applied to the g and d blocks."""
        g = dual.g - self.flux * (self.n_hat @ dual.g) / self._flux_norm
        d = None if dual.d is None else dual.d - self.m_p * dual.d.sum() / self.m_p.sum()
        return Controls(dual.f, g, d)

    def minimise(self, data: _Data) -> tuple[Controls, np.ndarray, np.ndarray]:
        """Exact minimiser of J at one linearisation (``lumped=True`` only): the first-order
        optimality system solved at once by a sparse LU factorisation.

        With the pixel-quadrature masses the force of the state equation is nodal,
        ``m_i f_i = (μA u + Bᵀp)_i`` on the interior velocity dofs, so eliminating the
        state leaves ``min ½‖ρ(u)‖²_W + α/2 Σ_i χ_i (μA u + Bᵀp)_i² / m_i + γ/2 ‖∂_t u_Γ‖²``
        over (u, p) with ``B u = M_p d`` (β-penalised d, or d = 0).  In mixed form with the
        multipliers ``λ = α χ f`` (momentum rows) and ``λ_p = β d`` (continuity rows) the
        optimality system keeps the Taylor–Hood stencils and is quasi-definite::

            [ H_data + γL + εM_u   0             G_uᵀ         Bᵀ        ] [u  ]   [−∇data(0)]
            [ 0                    εM_p + ε'K_p  G_pᵀ         0         ] [p  ] = [ 0       ]
            [ G_u                  G_p           −M_u/(αχ)    0         ] [λ  ]   [ 0       ]
            [ B                    0             0            −M_p/β    ] [λ_p]   [ 0       ]

        (β = None: ``−δ M_p`` with δ = 10⁻¹⁰/α, i.e. ∇·u = 0 to that relative accuracy;
        ε = 10⁻¹⁰ and ε' = 10⁻⁸α only remove the constant pressure and the undetermined
        parts of u and p; the pressure's mean is removed afterwards).

        With the force's smoothness in Ω₀ (κ > 0) the penalty ``½ fᵀ Mf f`` is no longer
        diagonal on the band dofs b that κ couples, so their forces stay unknowns: a row
        ``Mf_bb f_b − M_b λ_b = 0`` joins the positive block (Mf_bb is SPD), and the band's
        momentum rows become ``G_b z − M_b f_b − δ' λ_b = 0`` (δ' = 10⁻¹⁰ m/α, the state
        equation to that accuracy) instead of ``−M_b/(αχ)``.  The system stays
        quasi-definite; ``Mf_bb`` is a Q2 stiffness, which couples within elements only, so
        the f_b unknowns sit at their nodes in the same nested-dissection order.
        It is factorised without pivoting in a geometric nested-dissection order
        (:class:`femflow.fem.solvers.QuasiDefiniteLU`), one refinement step.
        With :attr:`tikhonov_steps` > 1 the steps of iterated Tikhonov follow with the same
        factorisation (:meth:`solve_iterated`): the result is then no longer J's minimiser.
        Returns ``(controls, u, p)``; the controls reproduce ``u`` through :meth:`state`.
        """
        lu = self.factorise(data)
        z = self.solve_iterated(lu, data)
        self.stats["direct_residual"] = lu.residual
        return self.unpack(z)

    def solve_iterated(self, lu, data: _Data) -> np.ndarray:
        """:attr:`tikhonov_steps` steps of iterated Tikhonov with one factorisation: the first
        the minimiser of J, each next one the minimiser for the data residual the previous
        steps left, penalising only its own increment of the controls (the system is
        linear: one more solve of ``lu`` with the data gradient at the current ``u``)."""
        steps = self.tikhonov_steps
        size = lu.K.shape[0]
        z = lu.solve(self.rhs(data, size))
        for _ in range(steps - 1):
            b = np.zeros(size)
            b[:self.nu] = -data.load(self, data.rho(self, z[:self.nu]))
            z = z + lu.solve(b)
        return z

    def factorise(self, data: _Data):
        """The optimality system of :meth:`minimise` at this level's weights, factorised
        (:class:`femflow.fem.solvers.QuasiDefiniteLU`; ``solve`` takes :meth:`rhs`)."""
        if not self.lumped:
            raise RuntimeError("the exact minimiser needs the pixel-quadrature masses "
                               "(StokesLevel(..., lumped=True))")
        from skfem import asm

        nu, n_p, D = self.nu, self.np_, self.D
        dx, dy = data.dx, data.dy
        w, ix, iy = data.w, data.ix, data.iy
        rows = np.concatenate([dx, dx, dy, dy])
        cols = np.concatenate([dx, dy, dx, dy])
        vals = np.concatenate([w * ix * ix, w * ix * iy, w * iy * ix, w * iy * iy])
        Lc = sp.coo_matrix(self.L)
        Huu = (sp.coo_matrix((vals, (rows, cols)), shape=(nu, nu))
               + sp.coo_matrix((self.gamma * Lc.data, (D[Lc.row], D[Lc.col])),
                               shape=(nu, nu))
               + sp.diags(1e-10 * self.m_u)).tocsr()
        if not hasattr(self, "_Kp"):
            self._Kp = asm(forms.laplace, self.solver.basis_p).tocsr()
        Hpp = (1e-8 * self.alpha) * self._Kp + sp.diags(1e-10 * self.m_p)
        rows_m = self.momentum_rows
        G = sp.hstack([self.A, self.B.T]).tocsr()[rows_m]
        C = sp.hstack([self.B, sp.csr_matrix((n_p, n_p))]).tocsr()
        weight = self.alpha * self.pen_u[rows_m]
        Zc = (-(1e-10 / self.alpha) * self.m_p if self.beta is None
              else -self.m_p / self.beta)
        band = self.band  # forces coupled by the smoothness in Ω₀: explicit unknowns f_b
        nb = band.size
        jb = np.searchsorted(rows_m, band)
        Zl = -self.m_u[rows_m] / weight
        Zl[jb] = -(1e-10 / self.alpha) * self.m_u[band]  # M_b f_b = (G z)_b to 10⁻¹⁰
        Sb = sp.csr_matrix((self.m_u[band], (jb, np.arange(nb))), shape=(rows_m.size, nb))
        Wb = self.Mf[band][:, band]
        blocks = [[sp.block_diag([Huu, Hpp]), None, G.T, C.T],
                  [None, Wb, -Sb.T, None],
                  [G, -Sb, sp.diags(Zl), None],
                  [C, None, None, sp.diags(Zc)]]
        if nb == 0:
            blocks = [[r[0]] + r[2:] for r in (blocks[0], blocks[2], blocks[3])]
        if self.beta is not None:
            # ∫_Γ g·n = 0 (so that d is mean-free, as the projections of the controls ask)
            fl = np.zeros(nu + n_p)
            fl[D] = self.flux
            E = sp.csr_matrix(fl[None])
            blocks[0].append(E.T)
            for r in blocks[1:]:
                r.append(None)
            blocks.append([E] + [None] * (len(blocks[0]) - 2)
                          + [sp.csr_matrix(([-1e-10 / self.alpha], ([0], [0])), shape=(1, 1))])
        K = sp.bmat(blocks, format="csr")
        if not hasattr(self, "_perm"):
            ux, uy = fgrid.velocity_dof_coordinates(self.dof_x, self.dof_y, self.padded)
            px, py = self.solver.basis_p.doflocs[:2]
            X = np.concatenate([ux, px, ux[band], ux[rows_m], px])
            Y = np.concatenate([uy, py, uy[band], uy[rows_m], py])
            self._perm = fgrid.taylor_hood_order(X, Y, self.padded)
            if self.beta is not None:  # the dense flux row last
                self._perm = np.append(self._perm, X.size)
        lu = solvers.QuasiDefiniteLU(K, perm=self._perm, refine=1)
        st = self.stats
        st["direct_solves"] += 1
        st["direct_time"] += lu.setup_time
        st["direct_fill"] = max(st["direct_fill"], lu.fill)
        return lu

    def rhs(self, data: _Data, size: int) -> np.ndarray:
        """Right-hand side of the optimality system: ``−∂ data/∂u`` at u = 0."""
        b = np.zeros(size)
        b[:self.nu] = -data.load(self, data.r0)
        return b

    def unpack(self, z: np.ndarray) -> tuple[Controls, np.ndarray, np.ndarray]:
        """``(controls, u, p)`` from a solution of the optimality system."""
        nu, n_p, band, D = self.nu, self.np_, self.band, self.D
        nb = band.size
        rows_m = self.momentum_rows
        weight = self.alpha * self.pen_u[rows_m]
        u, p = z[:nu], z[nu:nu + n_p]
        p = p - (self.m_p @ p) / self.m_p.sum()
        o = nu + n_p + nb
        lam = z[o:o + rows_m.size]
        f = np.zeros(nu)
        f[rows_m] = lam / weight
        f[band] = z[nu + n_p:o]
        d = None
        if self.beta is not None:
            o += rows_m.size
            d = self.project_d(z[o:o + n_p] / self.beta)
        return Controls(f, u[D].copy(), d), u, p

    def penalty(self, x: Controls) -> float:
        """``α/2 ∫_{Ω∖Ω₀}|f|² + γ/2 ∫_Γ |∂_t g|² + β/2 ∫ d²``."""
        out = 0.5 * float(x.f @ (self.Mf @ x.f))
        out += 0.5 * self.gamma * float(x.g @ (self.L @ x.g))
        if x.d is not None:
            out += 0.5 * self.beta * float(np.sum(self.m_p * x.d * x.d))
        return out


def _band_tangent(band: np.ndarray, sigma: float = 1.0, rho: float = 4.0) -> np.ndarray:
    """Unit tangent (x, y components, (2, h, w)) of thin bands: the normal is the principal
    eigenvector of the structure tensor of the smoothed indicator (both edges of a band
    give the same normal axis, so it is defined on the band's centre line too)."""
    c = ndimage.gaussian_filter(band.astype(np.float64), sigma)
    gy, gx = np.gradient(c)
    jxx, jxy, jyy = (ndimage.gaussian_filter(a, rho) for a in (gx * gx, gx * gy, gy * gy))
    # principal direction angle of [[jxx, jxy], [jxy, jyy]]
    theta = 0.5 * np.arctan2(2.0 * jxy, jxx - jyy)
    nx, ny = np.cos(theta), np.sin(theta)
    return np.stack([-ny, nx])


@dataclass
class _Data:
    """Pixel-quadrature data term of one linearisation on the padded grid.

    One row per pixel, ``ρ = ix·u[dx] + iy·v[dy] + r0`` weighted by ``w``; with bodies held
    at rest (``boundary="no-slip"``) two more rows per held pixel, ``u = 0`` and ``v = 0``
    weighted by the no-slip pull (:func:`~femflow.estimators.horn_schunck.hold_at_rest`'s
    weight), so every optimiser sees the pull as part of the data energy.
    """

    ix: np.ndarray
    iy: np.ndarray
    r0: np.ndarray  # residual at u = 0: It − Ix u0 − Iy v0
    w: np.ndarray   # pixel weight × valid
    dx: np.ndarray  # velocity dof of each row's u
    dy: np.ndarray  # and of its v

    @classmethod
    def from_lin(cls, lin: Linearisation, level: StokesLevel,
                 rest: np.ndarray | None = None) -> _Data:
        """The data rows of ``lin``; ``rest`` (bool, ``lin.shape``): pixels held at u = 0."""
        def embed(a):  # a pixel mask on the padded grid: the padding is neither valid nor held
            out = np.zeros(level.padded, dtype=bool)
            out[: a.shape[0], : a.shape[1]] = a
            return out.ravel()

        ix, iy = level.pad(lin.Ix).ravel(), level.pad(lin.Iy).ravel()
        r0 = level.pad(lin.It - lin.Ix * lin.u0 - lin.Iy * lin.v0).ravel()
        data = cls(ix, iy, r0, level.m_pix * embed(lin.valid), level.dof_x, level.dof_y)
        if rest is None or not rest.any():
            return data
        k = np.flatnonzero(embed(rest))
        one, zero = np.ones(k.size), np.zeros(k.size)
        pull = NO_SLIP_WEIGHT * level.m_pix[k]
        return cls(np.concatenate([ix, one, zero]), np.concatenate([iy, zero, one]),
                   np.concatenate([r0, zero, zero]), np.concatenate([data.w, pull, pull]),
                   np.concatenate([data.dx, level.dof_x[k], level.dof_x[k]]),
                   np.concatenate([data.dy, level.dof_y[k], level.dof_y[k]]))

    def rho(self, level: StokesLevel, u: np.ndarray) -> np.ndarray:
        return self.ix * u[self.dx] + self.iy * u[self.dy] + self.r0

    def drho(self, level: StokesLevel, du: np.ndarray) -> np.ndarray:
        return self.ix * du[self.dx] + self.iy * du[self.dy]

    def energy(self, rho: np.ndarray) -> float:
        return 0.5 * float(np.sum(self.w * rho * rho))

    def load(self, level: StokesLevel, rho: np.ndarray) -> np.ndarray:
        """``∂J_data/∂u`` as a velocity dual vector (adjoint right-hand side, 5.17b)."""
        wr = self.w * rho
        return (np.bincount(self.dx, wr * self.ix, minlength=level.nu)
                + np.bincount(self.dy, wr * self.iy, minlength=level.nu))


def reduced_functional(level: StokesLevel, lin: Linearisation, x: Controls,
                       rest: np.ndarray | None = None) -> float:
    """``J(P x)`` at one linearisation (one state solve); for checks such as Taylor tests.
    ``rest``: pixels held at u = 0 (the no-slip pull, :meth:`_Data.from_lin`)."""
    data = _Data.from_lin(lin, level, rest)
    x = level.project(x)
    u, _ = level.state(x)
    return data.energy(data.rho(level, u)) + level.penalty(x)


def reduced_gradient(level: StokesLevel, lin: Linearisation, x: Controls,
                     rest: np.ndarray | None = None) -> Controls:
    """Dual gradient of ``x ↦ J(P x)`` (one state and one adjoint solve)."""
    data = _Data.from_lin(lin, level, rest)
    x = level.project(x)
    u, _ = level.state(x)
    lu, lp = level.adjoint(data.load(level, data.rho(level, u)))
    return level.dual_projected(level.gradient(x, lu, lp))


@dataclass
class StokesControlSolver:
    """The per-level solve of Optical Stokes Flow plugged into :func:`coarse_to_fine`.

    Parameters
    ----------
    viscosity, force_penalty, boundary_smoothness, divergence_penalty
        μ, α, γ, β (see :func:`estimate`).
    no_penalty_mask : (H, W) bool or None
        Ω₀ on the finest grid.
    optimizer : {"lbfgs", "gradient"}
    stokes_levels : int
        Number of finest pyramid levels solved with Stokes (H&S below).
    max_iterations : int
        Optimiser iterations per Stokes linearisation.
    tol : float
        Stop when the relative decrease of J in one iteration falls below ``tol``
        (thesis' ε of Algorithm 1).
    rtol : float
        MINRES tolerance of the state and adjoint solves.
    memory : int
        L-BFGS memory (pairs).
    tikhonov_steps : int
        Steps of iterated Tikhonov of the direct and tiled optimisers
        (:meth:`StokesLevel.solve_iterated`; 1 = the minimiser of J).
    hs : HornSchunckSolver
        Solver of the coarse levels (it gets this solver's ``boundary`` and
        ``rest_bodies``).
    boundary, rest_bodies
        Wall condition at the bodies of the fluid mask, as for Horn–Schunck
        (:func:`~femflow.estimators.horn_schunck.rest_nodes`): ``"no-slip"`` pulls
        the bodies (or those in ``rest_bodies``) to u = 0 on the finest level, the
        pull a part of the data term of every optimiser.
    """

    viscosity: float = DEFAULT_VISCOSITY
    force_penalty: float | str = DEFAULT_FORCE_PENALTY
    boundary_smoothness: float | None = None
    divergence_penalty: float | None = None
    no_penalty_mask: np.ndarray | None = None
    optimizer: str = "auto"
    stokes_levels: int = 1
    max_iterations: int = 25
    tol: float = 1e-4
    rtol: float = 1e-5
    memory: int = 10
    hs: HornSchunckSolver = field(default_factory=HornSchunckSolver)
    levels: list = field(default_factory=list)
    max_cutoff: float = math.pi
    lumped: bool = True
    tile_size: int | None = None  # None: TILE_SIZE at call time
    tile_overlap: int | None = None  # None: TILE_OVERLAP
    boundary: str = "natural"
    rest_bodies: np.ndarray | None = None
    #: steps of iterated Tikhonov of the exact minimiser (1 = the minimiser of J)
    tikhonov_steps: int = 1
    #: ``force_penalty="auto"``: the choice (shared by the copies of one estimate)
    auto: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        # the Horn–Schunck steps before the Stokes one hold the same walls
        self.hs = dataclasses.replace(self.hs, boundary=self.boundary,
                                      rest_bodies=self.rest_bodies)

    def _rest(self, lin: Linearisation) -> np.ndarray | None:
        """Pixels held at rest on this linearisation (``lin.shape``), or None."""
        at_rest = rest_nodes(lin, self.boundary, self.rest_bodies)
        return None if at_rest is None else at_rest.reshape(lin.shape)

    def _resolve(self, shape) -> str:
        if self.optimizer != "auto":
            return self.optimizer
        hp, wp = fgrid.odd_shape(tuple(shape))
        return auto_optimizer(hp * wp)

    def _no_penalty(self, level: int, shape) -> np.ndarray | None:
        if self.no_penalty_mask is None:
            return None
        m = self.no_penalty_mask.astype(np.float64)
        for _ in range(level):
            m = pyramid.reduce(m)
        if m.shape != tuple(shape):
            raise RuntimeError(f"no-penalty mask {m.shape} does not match level {shape}")
        return m > 0.25

    def __call__(self, lin: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        last = lin.cutoff >= self.max_cutoff - 1e-12
        if lin.level >= self.stokes_levels or (not last and "level" not in cache):
            # coarse levels and the scale-space steps before the last one: Horn–Schunck
            return self.hs(lin, state, cache)
        scale = 2.0 ** lin.level  # forces of level L = 2^L × finest-level units
        if self.force_penalty == "auto" and "force_penalty" not in self.auto:
            self.auto.update(self._choose_force_penalty(lin))
        opt = self._resolve(lin.shape)
        if opt == "tiled":
            out, rec = self._tiled(lin, state, scale)
            return out, self._finish(rec, lin, last, opt, None)
        if "level" not in cache:
            lev = self._new_level(lin.shape, self._no_penalty(lin.level, lin.shape),
                                  self.lumped)
            cache["level"] = lev
            self.levels.append(lev)
            cache.update(memory=[], tau=None)
            if opt != "direct":  # the iterative optimisers need a start
                x = self._initial_controls(lev, state)
                u, p = lev.state(x)
                cache.update(x=lev.project(x), u=u, p=p)
        lev: StokesLevel = cache["level"]
        data = _Data.from_lin(lin, lev, self._rest(lin))
        maxit = self.max_iterations
        run = {"lbfgs": self._lbfgs, "gradient": self._gradient, "direct": self._direct}[opt]
        rec = run(lev, data, cache, maxit)
        x, u, p = cache["x"], cache["u"], cache["p"]
        uu, vv = lev.to_pixels(u)
        out = dict(state)
        out["u"], out["v"] = lev.crop(uu), lev.crop(vv)
        fx, fy = lev.to_pixels(x.f)
        out["force_x"], out["force_y"] = lev.crop(fx) / scale, lev.crop(fy) / scale
        if x.d is not None:
            out["divergence_control"] = lev.crop(lev.pressure_pixels(x.d))
        out["pressure"] = lev.crop(lev.pressure_pixels(p))
        return out, self._finish(rec, lin, last, opt, lev)

    def weights(self, force_penalty: float | None = None) -> tuple[float, float]:
        """``(α, γ)``: the given or chosen α (or ``force_penalty``), γ = the given one or
        :data:`BOUNDARY_SMOOTHNESS_RATIO` · α."""
        a = force_penalty
        if a is None:
            a = self.auto["force_penalty"] if self.force_penalty == "auto" else self.force_penalty
        g = self.boundary_smoothness
        return float(a), float(BOUNDARY_SMOOTHNESS_RATIO * a if g is None else g)

    def _new_level(self, shape, no_penalty, lumped: bool,
                   force_penalty: float | None = None) -> StokesLevel:
        """A :class:`StokesLevel` with this solver's parameters."""
        alpha, gamma = self.weights(force_penalty)
        return StokesLevel(shape, viscosity=self.viscosity, force_penalty=alpha,
                           boundary_smoothness=gamma,
                           divergence_penalty=self.divergence_penalty, no_penalty=no_penalty,
                           rtol=self.rtol, lumped=lumped, tikhonov_steps=self.tikhonov_steps)

    def _crop_problem(self, lin: Linearisation, sl, npm, rest,
                      force_penalty: float | None = None) -> tuple[StokesLevel, _Data]:
        """The exact-minimiser problem of the crop ``sl`` of ``lin``: its own level (lumped
        masses, a free boundary control on the crop's border) and data rows; ``npm``,
        ``rest`` the whole linearisation's Ω₀ and held pixels (or None)."""
        sub = dataclasses.replace(lin, Ix=lin.Ix[sl], Iy=lin.Iy[sl], It=lin.It[sl],
                                  valid=lin.valid[sl], u0=lin.u0[sl], v0=lin.v0[sl],
                                  fluid=None if lin.fluid is None else lin.fluid[sl])
        lev = self._new_level(sub.shape, None if npm is None else npm[sl], True,
                              force_penalty=force_penalty)
        return lev, _Data.from_lin(sub, lev, None if rest is None else rest[sl])

    def _choose_force_penalty(self, lin: Linearisation) -> dict:
        """α for ``force_penalty="auto"``: the modified GCV score of the exact minimiser.

        The score of a candidate α is ``(RSS/n) / (1 − γ_GCV tr H/n)²`` (as for
        Horn–Schunck's ``smoothness="auto"``, :mod:`femflow.estimators.smoothness`), with
        RSS the weighted data residual of the minimiser, n the data weight and tr H the
        trace of the influence matrix ``W^½ G K⁻¹ Gᵀ W^½`` (Hutchinson, Rademacher probes;
        each probe is one more solve with the candidate's factorisation).  RSS, n and tr H
        are summed over :func:`auto_crops` of this linearisation (up to four
        :data:`AUTO_CROP`² crops, at the centres of the image's quadrants), each its own
        Stokes problem with a free boundary control: a factorisation of a 96² crop costs
        ≈ 1 s against ≈ 12 s for the whole 256² image.  ``γ_GCV`` = :data:`AUTO_GCV_GAMMA`
        = 2 charges each effective parameter twice: the data residuals are correlated over
        the derivative filters' support, and their autocorrelation sums to ≈ 2 (px²; 2.1 on
        the 257² Poiseuille pair, 1.9–2.4 on the 256² turbulence pair, at the truth and at
        the estimate), so n counts about twice the independent data (docs/stokes.md,
        "Automatic α").
        """
        from .smoothness import gcv_score, log_grid_search

        t0 = time.perf_counter()
        npm = self._no_penalty(lin.level, lin.shape)
        rest = self._rest(lin)
        rng = np.random.default_rng(0)
        problems = []
        crops = auto_crops(lin.shape)
        for sl in crops:
            lev, data = self._crop_problem(lin, sl, npm, rest, DEFAULT_FORCE_PENALTY)
            if float(data.w.sum()) <= 0.0:
                continue
            on = data.w > 0
            probes = rng.choice([-1.0, 1.0], size=(AUTO_PROBES, on.size)) * on
            problems.append((lev, data, probes))
        if not problems:
            raise ValueError("force_penalty='auto' needs data: the frames have no texture "
                             "where the fluid is")
        curve: dict = {}

        def evaluate(alpha: float) -> float:
            tot = np.zeros(3)
            for lev, data, probes in problems:
                lev.set_weights(*self.weights(alpha))
                tot += influence_terms(lev, data, probes)
            rss, n, tr = tot
            curve[alpha] = (gcv_score(rss, n, tr, AUTO_GCV_GAMMA), tr / n)
            return curve[alpha][0]

        alpha, _ = log_grid_search(evaluate, DEFAULT_FORCE_PENALTY, *AUTO_RANGE, AUTO_STEP)
        seconds = time.perf_counter() - t0
        log.info("force_penalty='auto': GCV chose α = %.3g (%d candidates on %d crops, "
                 "%.1f s)", alpha, len(curve), len(problems), seconds)
        keys = sorted(curve)
        return {"force_penalty": float(alpha), "candidates": [float(a) for a in keys],
                "gcv": [float(curve[a][0]) for a in keys],
                "trace_fraction": [float(curve[a][1]) for a in keys],
                "crops": [[sl[0].start, sl[1].start, sl[0].stop - sl[0].start,
                           sl[1].stop - sl[1].start] for sl in crops],
                "seconds": seconds}

    def _finish(self, rec: dict, lin: Linearisation, last: bool, opt: str, lev) -> dict:
        """The step record: optimiser, convergence of the finest level's last step, warnings."""
        rec["stokes"] = True
        rec["optimizer"] = opt
        final = last and lin.level == 0
        if not final:
            # earlier steps stop on purpose after a few iterations (warm starts for the next
            # step); only the finest level's last step decides the result's convergence
            rec["optimizer_converged"] = rec.pop("converged")
        elif not rec["converged"]:
            rec["warning"] = (f"Optical Stokes Flow ({opt}) did not converge at the "
                              f"finest level: relative decrease of J "
                              f"{rec['relative_decrease']:.2e} > tol {self.tol:.1e} after "
                              f"{rec['iterations']} iterations; raise max_iterations"
                              + ("" if opt == "direct" else
                                 ", or use optimizer='direct' (exact; predicted peak "
                                 f"{direct_peak_bytes(lev.padded[0] * lev.padded[1]) / 1e9:.1f}"
                                 " GB) or 'tiled' (exact per tile)"))
        if lev is not None and lev.stats["minres_failures"] and "warning" not in rec and final:
            rec["warning"] = (f"{lev.stats['minres_failures']} Stokes solves did not reach "
                              f"rtol {self.rtol:.0e}")
        return rec

    def _tiled(self, lin: Linearisation, state: dict, scale: float) -> tuple[dict, dict]:
        """The exact minimiser on overlapping tiles, blended (``optimizer="tiled"``).

        Each tile of :data:`TILE_SIZE` px (overlap :data:`TILE_OVERLAP`) is its own
        Optical Stokes Flow problem with a free boundary control on the tile's border,
        solved by :meth:`StokesLevel.minimise`; velocity and forces are blended with
        :func:`tile_weight`, and the pressure of the whole image follows from the
        blended momentum balance (:func:`pressure_from_momentum`).  Memory is that of
        one tile (≈ 3.3 GB at 256²); the result is not the global minimiser, but near it
        away from seams that the ramps cover (docs/stokes.md, "Large images").
        """
        h, w = lin.shape
        size = int(TILE_SIZE if self.tile_size is None else self.tile_size)
        overlap = int(TILE_OVERLAP if self.tile_overlap is None else self.tile_overlap)
        if not 0 <= overlap < size:
            raise ValueError(f"tile_overlap must be in [0, tile_size), got {overlap}, {size}")
        npm = self._no_penalty(lin.level, lin.shape)
        rest = self._rest(lin)
        keys = ["u", "v", "force_x", "force_y", "pressure"]  # a single tile keeps its own p
        if self.divergence_penalty is not None:
            keys.append("divergence_control")
        acc = {k: np.zeros((h, w)) for k in keys}
        wsum = np.zeros((h, w))
        record = _TileRecord(lin.shape)
        J = J0 = 0.0
        tiles = 0
        rows, cols = tile_starts(h, size, overlap), tile_starts(w, size, overlap)
        for r0 in rows:
            wr = tile_weight(h, r0, min(r0 + size, h), overlap, TILE_SKIP)
            for c0 in cols:
                sl = (slice(r0, min(r0 + size, h)), slice(c0, min(c0 + size, w)))
                lev, data = self._crop_problem(lin, sl, npm, rest)
                J0 += data.energy(data.rho(lev, np.zeros(lev.nu)))
                x, u, p = lev.minimise(data)
                J += data.energy(data.rho(lev, u)) + lev.penalty(x)
                uu, vv = lev.to_pixels(u)
                fx, fy = lev.to_pixels(x.f)
                part = {"u": lev.crop(uu), "v": lev.crop(vv), "force_x": lev.crop(fx) / scale,
                        "force_y": lev.crop(fy) / scale,
                        "pressure": lev.crop(lev.pressure_pixels(p))}
                if x.d is not None:
                    part["divergence_control"] = lev.crop(lev.pressure_pixels(x.d))
                wt = np.outer(wr, tile_weight(w, c0, min(c0 + size, w), overlap, TILE_SKIP))
                for k in keys:
                    acc[k][sl] += wt * part[k]
                wsum[sl] += wt
                for k in record.stats:
                    if k == "direct_fill":
                        record.stats[k] = max(record.stats[k], lev.stats[k])
                    else:
                        record.stats[k] += lev.stats[k]
                tiles += 1
                log.info("Optical Stokes Flow: tile %d/%d (rows %d–%d, columns %d–%d) solved "
                         "in %.1f s", tiles, len(rows) * len(cols), sl[0].start, sl[0].stop,
                         sl[1].start, sl[1].stop, lev.stats["direct_time"])
                del lev, data
        self.levels.append(record)
        out = dict(state)
        for k in keys:
            out[k] = acc[k] / wsum
        if tiles > 1:  # one pressure for the whole image from the blended momentum balance
            out["pressure"] = pressure_from_momentum(
                out["u"], out["v"], out["force_x"] * scale, out["force_y"] * scale,
                self.viscosity)
        rec = {"iterations": 1, "energy": J, "energy_start": J0, "relative_decrease": 0.0,
               "converged": True, "tiles": tiles, "tile_size": size, "tile_overlap": overlap}
        return out, rec

    # ------------------------------------------------------------ initial controls
    def _initial_controls(self, lev: StokesLevel, state: dict) -> Controls:
        """Controls that reproduce the current (Horn–Schunck) field's divergence-free part:
        g = its boundary trace (flux-projected), f = the solenoidal part of its viscous
        force ``M⁻¹ μA₀ u`` (CG on the well-conditioned mass matrix; the gradient part is
        the pressure's, which costs no penalty), d = its divergence ``−∇·u`` with β."""
        u = lev.to_dofs(lev.pad(state["u"]), lev.pad(state["v"]))
        x = lev.zero_controls()
        x.g = lev.project_g(u[lev.D])
        h, _ = solvers.solve_spd(lev.Mc, lev.keep * (lev.A @ u), M=False, rtol=1e-8)
        x.f = lev.solenoidal_part(h)
        if x.d is not None:
            # −∫ q div u = (B u)_q = ∫ q d  ->  d = M_L⁻¹ B u
            x.d = lev.project_d((lev.B @ u) / lev.m_p)
        return x

    # ------------------------------------------------------------ optimisers
    @staticmethod
    def _curvature(lev: StokesLevel, data: _Data, p: Controls, drho: np.ndarray) -> float:
        return 2.0 * (data.energy(drho) + lev.penalty(p))

    def _lbfgs(self, lev: StokesLevel, data: _Data, cache: dict, maxit: int) -> dict:
        """L-BFGS in the L² inner product with exact line search (J is quadratic here).

        The line search and the gradient are exact only up to the MINRES tolerance of the
        state and adjoint solves.  On large grids (441² and up) a relative residual of
        10⁻⁵ leaves errors in u large enough that an "exact" step *raises* J (measured:
        the annular gap at 441², J 472 → 499 after one step).  Such a step is rejected:
        the solve tolerance is tightened 100× (down to :data:`LBFGS_MIN_RTOL`), the state
        and the gradient are recomputed at the current controls, the memory is cleared,
        and the iteration goes on.  A step that still raises J at the tightest tolerance
        ends the run unconverged.
        """
        x, u, p = cache["x"], cache["u"], cache["p"]
        rho = data.rho(lev, u)
        J = data.energy(rho) + lev.penalty(x)
        J0 = J
        lu, lp = lev.adjoint(data.load(lev, rho), x0=cache.get("adj"))
        dual = lev.gradient(x, lu, lp)
        G = lev.riesz(dual)
        mem: list = cache["memory"]
        it, rel, converged = 0, np.inf, False
        rejected = 0
        for k in range(maxit):
            it = k + 1
            # two-loop recursion in the L² inner product
            q = G.copy()
            alphas = []
            for s, y, ry in reversed(mem):
                a = ry * lev.inner(s, q)
                alphas.append(a)
                q = q.axpy(-a, y)
            if mem:
                s, y, _ = mem[-1]
                q = q.scaled(lev.inner(s, y) / lev.inner(y, y))
            for (s, y, ry), a in zip(mem, reversed(alphas), strict=True):
                b = ry * lev.inner(y, q)
                q = q.axpy(a - b, s)
            d = lev.project(q.scaled(-1.0))
            slope = lev.inner(G, d)
            if slope >= 0:  # not a descent direction (stale memory): restart
                mem.clear()
                d = G.scaled(-1.0)
                slope = lev.inner(G, d)
            if slope == 0.0:
                converged, rel = True, 0.0
                break
            du, dp = lev.state(d)
            drho = data.drho(lev, du)
            curv = self._curvature(lev, data, d, drho)
            t = -slope / curv
            x_new = x.axpy(t, d)
            rho_new = rho + t * drho
            J_new = data.energy(rho_new) + lev.penalty(x_new)
            if J_new > J * (1.0 + 1e-12):
                # the solves are too inexact for this step: reject it, tighten, recompute
                rejected += 1
                mem.clear()
                if lev.solver.rtol <= LBFGS_MIN_RTOL * (1 + 1e-9):
                    rel = (J - J_new) / max(abs(J_new), 1e-300)
                    break
                lev.solver.rtol = max(LBFGS_MIN_RTOL, 0.01 * lev.solver.rtol)
                u, p = lev.state(x, x0=np.concatenate([u, p]))
                rho = data.rho(lev, u)
                J = data.energy(rho) + lev.penalty(x)
                lu, lp = lev.adjoint(data.load(lev, rho), x0=np.concatenate([lu, lp]))
                G = lev.riesz(lev.gradient(x, lu, lp))
                continue
            x = x_new
            u, p, rho = u + t * du, p + t * dp, rho_new
            rel = (J - J_new) / max(abs(J_new), 1e-300)
            J = J_new
            lu, lp = lev.adjoint(data.load(lev, rho), x0=np.concatenate([lu, lp]))
            G_new = lev.riesz(lev.gradient(x, lu, lp))
            s, y = d.scaled(t), G_new.axpy(-1.0, G)
            sy = lev.inner(s, y)
            if sy > 0:
                mem.append((s, y, 1.0 / sy))
                if len(mem) > self.memory:
                    mem.pop(0)
            G = G_new
            if rel < self.tol:
                converged = True
                break
        cache.update(x=x, u=u, p=p, adj=np.concatenate([lu, lp]))
        return {"iterations": it, "energy": J, "energy_start": J0,
                "relative_decrease": float(rel), "converged": converged,
                "rejected_steps": rejected, "solve_rtol": float(lev.solver.rtol),
                "gradient_norm": math.sqrt(max(lev.inner(G, G), 0.0))}

    def _direct(self, lev: StokesLevel, data: _Data, cache: dict, maxit: int) -> dict:
        """The exact minimiser of this linearisation (:meth:`StokesLevel.minimise`).
        ``energy_start`` is J at the previous iterate, or at zero controls on a level's
        first step (the minimiser needs no starting controls)."""
        if "x" in cache:
            J0 = data.energy(data.rho(lev, cache["u"])) + lev.penalty(cache["x"])
        else:
            J0 = data.energy(data.rho(lev, np.zeros(lev.nu)))
        x, u, p = lev.minimise(data)
        J = data.energy(data.rho(lev, u)) + lev.penalty(x)
        cache.update(x=x, u=u, p=p)
        return {"iterations": 1, "energy": J, "energy_start": J0, "relative_decrease": 0.0,
                "converged": True}

    def _gradient(self, lev: StokesLevel, data: _Data, cache: dict, maxit: int) -> dict:
        """Algorithm 1: alternating f-, g- (and d-) steps with separate adaptive step sizes."""
        x, u, p = cache["x"], cache["u"], cache["p"]
        blocks = ["f", "g"] + ([] if x.d is None else ["d"])
        tau = cache["tau"] or {b: 1.0 for b in blocks}
        rho = data.rho(lev, u)
        J = data.energy(rho) + lev.penalty(x)
        J0 = J
        adj = cache.get("adj")
        it, rel, converged = 0, np.inf, False
        for k in range(maxit):
            it = k + 1
            J_start = J
            for b in blocks:
                lu, lp = lev.adjoint(data.load(lev, rho), x0=adj)
                adj = np.concatenate([lu, lp])
                G = lev.riesz(lev.gradient(x, lu, lp))
                d = lev.zero_controls()
                setattr(d, b, -getattr(G, b))
                slope = lev.inner(G, d)
                if slope == 0.0:
                    continue
                du, dp = lev.state(d)
                drho = data.drho(lev, du)
                curv = self._curvature(lev, data, d, drho)
                for _ in range(60):  # J(x + τ d) is a parabola in τ: trials cost no solve
                    if tau[b] * slope + 0.5 * tau[b] ** 2 * curv < 0:
                        break
                    tau[b] *= 0.5
                t = tau[b]
                x = x.axpy(t, d)
                u, p, rho = u + t * du, p + t * dp, rho + t * drho
                tau[b] *= 1.5
            J = data.energy(rho) + lev.penalty(x)
            rel = (J_start - J) / max(abs(J), 1e-300)
            if rel < self.tol:
                converged = True
                break
        cache.update(x=x, u=u, p=p, adj=adj, tau=tau)
        return {"iterations": it, "energy": J, "energy_start": J0,
                "relative_decrease": float(rel), "converged": converged}


def auto_crops(shape, size: int | None = None) -> list[tuple[slice, slice]]:
    """The crops of ``force_penalty="auto"``: ``size`` (:data:`AUTO_CROP`) px squares at
    the centres of the image's halves along each axis that holds two of them, else
    centred (four crops on a 256² image, one on a 128² image; the whole of a smaller
    side)."""
    size = int(AUTO_CROP if size is None else size)
    starts = []
    for n in shape:
        c = min(size, n)
        if n >= 2 * c:
            starts.append(([int(round(n / 4 - c / 2)), int(round(3 * n / 4 - c / 2))], c))
        else:
            starts.append(([(n - c) // 2], c))
    (rows, ch), (cols, cw) = starts
    return [(slice(r, r + ch), slice(q, q + cw)) for r in rows for q in cols]


def influence_terms(lev: StokesLevel, data: _Data, probes: np.ndarray) -> np.ndarray:
    """``(RSS, n, tr H)`` of the direct estimate at ``lev``'s weights, for the GCV score.

    ``H = W^½ G K⁻¹ Gᵀ W^½`` maps the weighted data to the weighted fitted values
    (``G`` the data rows, ``K`` the optimality system); tr H is the mean of ``zᵀ H z``
    over the rows of ``probes`` (zero where the weight is), each one more solve with
    the same factorisation: the data vector ``r0 = −W^-½ z`` has the minimiser
    ``u = K⁻¹ Gᵀ W^½ z``.  RSS is the weighted data residual, n the data weight.
    With ``lev.tikhonov_steps`` = k > 1 every solve is the k-step one
    (:meth:`StokesLevel.solve_iterated`), so H is that of the estimate, ``I − (I − H₁)ᵏ``.
    """
    on = data.w > 0
    sw = np.sqrt(np.where(on, data.w, 0.0))
    lu = lev.factorise(data)
    u = lev.unpack(lev.solve_iterated(lu, data))[1]
    rho = data.rho(lev, u)
    tr = 0.0
    for z in probes:
        r0 = np.zeros(on.size)
        r0[on] = -z[on] / sw[on]
        dz = _Data(data.ix, data.iy, r0, data.w, data.dx, data.dy)
        uz = lev.unpack(lev.solve_iterated(lu, dz))[1]
        tr += float(np.sum(z * sw * dz.drho(lev, uz))) / len(probes)
    return np.array([float(np.sum(data.w * rho * rho)), float(data.w.sum()), tr])


def _wall_forces(no_penalty: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> list[dict]:
    """Integrated force ``∫ f dx`` over each connected part of Ω₀ (pixel-area quadrature)."""
    labels, n = ndimage.label(no_penalty, structure=np.ones((3, 3)))
    m = np.asarray(fgrid.grid_operators(no_penalty.shape).m_lumped).reshape(no_penalty.shape)
    out = []
    for k in range(1, n + 1):
        sel = labels == k
        rows, cols = np.nonzero(sel)
        out.append({"part": k, "pixels": int(sel.sum()),
                    "force": [float(np.sum(m[sel] * fx[sel])), float(np.sum(m[sel] * fy[sel]))],
                    "centroid": [float(cols.mean()), float(rows.mean())],
                    "bbox": [int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())]})
    return out


def estimate(
    im1: np.ndarray,
    im2: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    viscosity: float = DEFAULT_VISCOSITY,
    force_penalty: float | str = "auto",
    boundary_smoothness: float | None = None,
    no_penalty_mask: np.ndarray | None = None,
    divergence_penalty: float | None = None,
    optimizer: str = "auto",
    stokes_levels: int = 1,
    max_iterations: int = 25,
    tol: float = 1e-4,
    rtol: float = 1e-5,
    levels: int | None = None,
    scale_space: int = 5,
    max_displacement: float | None = None,
    warps: int | str = "auto",
    backwarp: bool = True,
    interpolation_order: int = 3,
    initial: dict | None = None,
    noise_weight: bool = True,
    robust_data: float | None = ROBUST_DATA_EPS2,
    derivative_sigma: float = STOKES_DERIVATIVE_SIGMA,
    tikhonov_steps: int | None = None,
    boundary: str = "natural",
    progress=None,
) -> Flow:
    """Optical Stokes Flow estimate (thesis §5.3): the flow is a Stokes flow driven by
    the body force f and the boundary velocity g found by an adjoint gradient method.

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames jointly scaled to [0, 1] (done by :func:`femflow.estimate`).
    mask : (H, W) bool, optional
        True = fluid; no data term elsewhere (the Stokes prior fills in).
    viscosity : float
        μ (thesis 1).  Only the ratios α/μ², γ/μ² matter for the velocity;
        pressure and forces scale with μ.
    force_penalty : float or "auto"
        α of ``α/2 ∫_{Ω∖Ω₀} |f|²``.  ``"auto"`` (default): chosen per pair by the
        modified GCV score of the exact minimiser on up to four 96² crops of the first
        Stokes linearisation (the finest level's, with the default ``stokes_levels``;
        :meth:`StokesControlSolver._choose_force_penalty`; 2–5 candidates, one
        factorisation per crop each: 6–20 s at 256²), searched upwards from
        :data:`DEFAULT_FORCE_PENALTY` = 3·10⁻² (the best fixed value on turbulence
        pairs; thesis 10⁻³) within :data:`AUTO_RANGE` (GCV under-smooths on noisy pairs,
        so it may only raise α); the choice and its GCV curve are in
        ``info["stokes"]["auto"]``, the α used in ``info["options"]``.  Creeping flows
        without body forces get 1.1–1.9 (Poiseuille 257² RMS 0.0191 px at α 1.36),
        turbulence 0.057 (FLUID DNS) to 0.31 (with the default two steps of iterated
        Tikhonov, ``tikhonov_steps``; docs/stokes.md, "Automatic α", "Derivative
        filters", "Iterated Tikhonov").
    boundary_smoothness : float, optional
        γ of ``γ/2 ∫_Γ |∂_t g|²`` (default None: 2α, the thesis' ratio).
    no_penalty_mask : (H, W) bool, optional
        Ω₀: where forces are expected (thin bands along solid–fluid interfaces).
        There the force is not penalised pointwise but as a force distributed along
        the wall, like a wall shear stress: ``α/2 ∫_{Ω₀} (ε|f|² + κ|∇f|²)`` with
        ε = ``NO_PENALTY_FACTOR`` (10⁻³; exactly zero would leave the velocity there
        undetermined where the image has no texture) and κ = ``NO_PENALTY_SMOOTHNESS``
        (100 px²).  The pointwise model (κ = 0) put large noisy forces into the bands
        and never helped; with κ the bands lower the annular gap's RMS by 4–9 % and
        leave Poiseuille unchanged (docs/stokes.md, "The force in Ω₀").
        Must not cover the whole image.
    divergence_penalty : float, optional
        β of the relaxed model ``∇·u = −d`` with ``β/2 ∫ d²`` (§5.3.1) for
        out-of-plane motion; ``None`` (default) = incompressible.
    optimizer : {"auto", "direct", "tiled", "lbfgs", "gradient"}
        ``"direct"``: the exact minimiser of every linearisation, the optimality system
        factorised once in a nested-dissection order (:meth:`StokesLevel.minimise`;
        memory grows like N log N: about 3.4 GB peak at 256²).  ``"lbfgs"``: L-BFGS on the
        reduced functional in the L² inner product (state and adjoint Stokes solves);
        ``"gradient"``: the thesis' Algorithm 1 with two adaptive step sizes.
        ``"tiled"``: the direct minimiser on overlapping 256² tiles (overlap 64 px),
        blended (:meth:`StokesControlSolver._tiled`): the memory of one tile (≈ 3.3 GB)
        at any image size.  ``"auto"`` (default): direct up to 320² pixels, tiled above
        (:func:`auto_optimizer`; on the 441² annular gap tiled and direct differ by
        0.1 % RMS, at 3.5 against 11.3 GB).  L-BFGS's default budget leaves it far
        from the minimiser on such grids (the warning says so).
    stokes_levels : int
        Number of finest pyramid levels whose last scale-space step is solved with
        Optical Stokes Flow; everything before uses Horn–Schunck (default λ) to
        supply the large displacements and the starting field.
    max_iterations : int
        L-BFGS / gradient iterations per Stokes linearisation (default 25: a budget, not
        a convergence guarantee; a warning says when the relative decrease of J is
        still above ``tol``).  The direct optimiser needs none.
    tol : float
        Relative decrease of J per iteration below which a linearisation stops.
    rtol : float
        MINRES tolerance of the state and adjoint Stokes solves.
    noise_weight : bool
        Weight the finest data term by the measured image noise against the field's
        roughness (:func:`femflow.estimators.coarse_to_fine.noise_level`), as
        Horn–Schunck does by default; clean pairs are unchanged (weight 1).  That
        linearisation is the Stokes step.  Poiseuille 129² (tuning seed 305) at
        10 / 25 / 50 % noise: RMS 0.184 / 0.354 / 0.799 → 0.132 / 0.223 / 0.547 px.
    robust_data : float or None
        ε² (px²) of the finest level's robust data term, as for Horn–Schunck
        (:func:`~femflow.estimators.coarse_to_fine.outlier_weight`: particles without
        a partner lose their pull; default
        :data:`~femflow.estimators.coarse_to_fine.ROBUST_DATA_EPS2`, H&S's).  By hand
        against the quadratic term (docs/stokes.md, "The robust data term"): 10 % of the
        particles replaced 0.387 → 0.150 px, 30 % out-of-plane motion 0.428 → 0.348;
        Poiseuille and the annular gap (Ω₀, seed 101) within 0.3 %, the FLUID DNS pair
        +0.4 %, femflow's turbulence pair equal.  ``None`` keeps the quadratic data term.
    derivative_sigma : float
        σ (px) of the finest pyramid level's 5-tap derivative-of-Gaussian
        filters (default 0.6, :data:`STOKES_DERIVATIVE_SIGMA`; the coarser levels keep
        the thesis' 1.0; ``1.0`` everywhere is the thesis' filter; docs/stokes.md,
        "Derivative filters").
    tikhonov_steps : int, optional
        Steps of iterated Tikhonov of the direct and tiled optimisers: the first step is
        the minimiser of J, each next one fits the data residual the previous left,
        penalising only its own increment of the controls (one more solve with the same
        factorisation; :data:`TIKHONOV_STEPS`).  It keeps more of the flow the data
        determine for as little noise; GCV (``force_penalty="auto"``) raises α to match.
        Default None: :data:`TIKHONOV_STEPS` = 2 for those optimisers and the
        incompressible model; 1 with ``divergence_penalty`` (two steps cost the relaxed
        model 6 % on the out-of-plane pair and 32 % on a 16-px drift) and for
        ``"lbfgs"`` and ``"gradient"``, which minimise J itself (they accept only 1).
        Measured on the incompressible model: EPE −3 to −10 % on the analytic,
        turbulence and moderately noisy pairs, +7–10 % on the out-of-plane pair and at
        50 % noise on a Poiseuille pair (docs/stokes.md, "Iterated Tikhonov").  The steps
        used are in ``info["options"]``.
    boundary : {"natural", "no-slip", "auto"}
        Wall condition at the bodies of ``mask`` (default ``"natural"``: no data in the
        bodies, nothing holds them).  ``"no-slip"`` pulls the bodies to u = 0 on the
        finest level (the Horn–Schunck steps before the Stokes step included), as for
        Horn–Schunck; ``"auto"`` chooses per body from the frames
        (:func:`~femflow.estimators.horn_schunck.choose_boundary`; ``info["stokes"]``
        then counts the solves of both finest levels).  For bodies known to be at rest
        say ``"no-slip"``; with a mask Stokes gained only at slip walls in the measured
        cases (docs/robustness.md, "The other dense methods").
    levels, scale_space, max_displacement, warps, backwarp, interpolation_order, initial, progress
        Coarse-to-fine options as for Horn–Schunck
        (:func:`femflow.estimators.horn_schunck.estimate`).

    Returns
    -------
    Flow
        ``u, v`` (px/frame, frame-1 grid) and ``fields``: ``"pressure"`` (zero
        mean, units μ·(px/frame)/px), ``"force_x"``, ``"force_y"`` (units
        μ·(px/frame)/px²), ``"boundary_u"``, ``"boundary_v"`` (g on the image
        border, NaN inside), ``"divergence_control"`` (d, 1/frame, with β).
        These fields live on the midpoint grid of the symmetric data term (not
        back-warped).  ``info["wall_forces"]``: the integrated force per connected
        part of Ω₀; ``info["stokes"]``: state/adjoint solve counts and times,
        MINRES iterations, optimiser iterations.
    """
    mu = check_positive(viscosity, "viscosity")
    if isinstance(force_penalty, str):
        if force_penalty != "auto":
            raise ValueError(f"force_penalty must be a positive number or 'auto', "
                             f"got {force_penalty!r}")
        alpha = "auto"
    else:
        alpha = check_positive(force_penalty, "force_penalty")
    gamma = check_positive(boundary_smoothness, "boundary_smoothness", allow_zero=True,
                           allow_none=True)
    beta = check_positive(divergence_penalty, "divergence_penalty", allow_none=True)
    check_positive(tol, "tol")
    check_positive(rtol, "rtol")
    if not isinstance(optimizer, str) or optimizer.lower() not in _OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {_OPTIMIZERS}, got {optimizer!r}")
    optimizer = optimizer.lower()
    iterative = optimizer in ("lbfgs", "gradient")
    if tikhonov_steps is None:
        # the relaxed model keeps one step (two: out-of-plane pair +6 %, 16-px drift +32 %)
        tikhonov_steps = 1 if iterative or beta is not None else TIKHONOV_STEPS
    elif iterative and tikhonov_steps != 1:
        raise ValueError(f"tikhonov_steps={tikhonov_steps!r} needs the exact minimiser: "
                         f"optimizer={optimizer!r} minimises J itself (tikhonov_steps=1); use "
                         "optimizer='direct', 'tiled' or 'auto'")
    for name, val in (("stokes_levels", stokes_levels), ("max_iterations", max_iterations),
                      ("tikhonov_steps", tikhonov_steps)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
            raise ValueError(f"{name} must be a positive integer, got {val!r}")
    omega0 = as_mask(no_penalty_mask, im1.shape, name="no_penalty_mask")
    if omega0 is not None:
        if omega0.all():
            raise ValueError("no_penalty_mask covers the whole image: the body force would be "
                             "unregularised; mark only thin bands along solid-fluid interfaces")
        if not omega0.any():
            omega0 = None
    if max_displacement is not None:
        check_positive(max_displacement, "max_displacement")
    solver = StokesControlSolver(viscosity=mu, force_penalty=alpha, boundary_smoothness=gamma,
                                 divergence_penalty=beta, no_penalty_mask=omega0,
                                 optimizer=optimizer, stokes_levels=int(stokes_levels),
                                 max_iterations=int(max_iterations), tol=float(tol),
                                 rtol=float(rtol), tikhonov_steps=int(tikhonov_steps))
    run = partial(coarse_to_fine, im1, im2, scale_space=scale_space, warps=warps, mask=mask,
                  backwarp=backwarp, order=interpolation_order, noise_weight=bool(noise_weight),
                  robust_data=robust_data, derivative_sigma=derivative_sigma)
    res = solve_with_boundary(run, solver, boundary, mask, levels=levels,
                              max_displacement=max_displacement, initial=initial,
                              progress=progress)
    st = res.state
    fields = {k: st[k] for k in ("pressure", "force_x", "force_y", "divergence_control")
              if k in st}
    if "pressure" in fields:
        fields["pressure"] = fields["pressure"] - fields["pressure"].mean()
        border = np.zeros(im1.shape, dtype=bool)
        border[[0, -1], :] = True
        border[:, [0, -1]] = True
        # the runs of solve_with_boundary are dataclasses.replace copies of ``solver``: they
        # share its ``levels`` list, so the last run's finest level is its last entry
        fin = solver.levels[-1]
        hp, wp = fin.padded
        border[-1, :] &= hp == im1.shape[0]  # a padded side has its Γ outside the image
        border[:, -1] &= wp == im1.shape[1]
        for k, comp in (("boundary_u", "u"), ("boundary_v", "v")):
            fields[k] = np.where(border, st[comp], np.nan)
    info = res.info
    stats = _empty_stats()
    for lev in solver.levels:
        for k in stats:
            stats[k] += lev.stats[k]
    stokes_steps = [s for s in info["steps"] if s.get("stokes")]
    stats["optimizer_iterations"] = int(sum(s["iterations"] for s in stokes_steps))
    stats["optimizer"] = sorted({s.get("optimizer", optimizer) for s in stokes_steps})
    stats["levels"] = [lev.shape for lev in solver.levels]
    stats["padded"] = [lev.padded for lev in solver.levels]
    if stokes_steps:
        stats["energy"] = stokes_steps[-1]["energy"]
    if solver.auto:
        stats["auto"] = dict(solver.auto)
    info["stokes"] = stats
    info["units"] = {"pressure": PRESSURE_UNITS, "force": FORCE_UNITS}
    info["wall_forces"] = ([] if omega0 is None or "force_x" not in fields
                           else _wall_forces(omega0, fields["force_x"], fields["force_y"]))
    if solver.auto or alpha != "auto":
        alpha, gamma = solver.weights()
    options = dict(viscosity=mu, force_penalty=alpha, boundary_smoothness=gamma,
                   no_penalty_mask=None if omega0 is None else "given",
                   divergence_penalty=beta, optimizer=optimizer, stokes_levels=stokes_levels,
                   max_iterations=max_iterations, tol=tol, rtol=rtol, levels=info["levels"],
                   noise_weight=bool(noise_weight), robust_data=robust_data,
                   derivative_sigma=derivative_sigma,
                   tikhonov_steps=int(tikhonov_steps), boundary=boundary,
                   scale_space=scale_space, max_displacement=max_displacement, warps=warps,
                   backwarp=backwarp, interpolation_order=interpolation_order)
    return res.to_flow("stokes", options, mask=mask, fields=fields)
