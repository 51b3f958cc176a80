"""Horn–Schunck with the symmetric data term and a brightness field (thesis §3.4, §4.1).

Energy at one linearisation (eq. 3.4 with the brightness term of §4.1.1 and
the symmetric constraint of §4.1.2), for the *total* field (u, v, b)::

    J = ∫_{Ω∖Ω₀} (Ix (u − u0) + Iy (v − v0) + It − b)² dx
        + λ ∫ |∇u|² + |∇v|² dx + μ ∫ |∇b|² dx

Discretisation: one Q1 basis function per pixel (the image grid), the
regulariser with the exact Q1 stiffness matrix K, the data term with nodal
(lumped) quadrature, which makes it a pointwise 2×2 (3×3 with b) block.
The unknowns are interleaved per node (u_i, v_i[, b_i]).  The resulting SPD
system is solved by CG preconditioned with a geometric multigrid V-cycle
built for the pixel grid (:mod:`femflow.fem.multigrid`: 2×2 aggregates,
exact Galerkin coarse operators, Chebyshev block-Jacobi smoothing with the
pointwise blocks); its grid part is built once per level shape, and a new
linearisation only replaces the data blocks.

With a fluid mask Ω_f the energy is restricted to it: no data term outside
(nor within the derivative filters' reach of a body), and the regulariser
integrates over the fluid cells only — a cell (the square between four
pixel centres) belongs to the fluid when its four corners do — so nothing
is smoothed across a solid body and the mask edge is a natural boundary.
The cut stiffness has its own Galerkin hierarchy
(:func:`femflow.fem.multigrid.masked_grid_hierarchy`, built once per
pyramid level from that level's reduced mask).  Pixels of no fluid cell
take the value of the nearest fluid pixel, at every level (what the next
level's prolongation and warps see) and in the result.

``boundary="no-slip"`` holds the bodies at rest on the finest level instead
(the regulariser uncut there, the body pixels pulled to u = 0 with weight
:data:`NO_SLIP_WEIGHT`): a static wall with a resolved viscous boundary
layer.  The coarse levels stay cut (at rest there, a body drags the fast
flow beside it, which is what the cut avoids).  ``boundary="auto"`` (the
default) runs the finest level with both and keeps, body by body, the one the
frames confirm better next to it (:func:`choose_boundary`).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, replace
from functools import partial
from types import MappingProxyType

import numpy as np
from scipy import ndimage

from .._validate import check_positive
from ..fem import grid as fgrid
from ..fem import multigrid, solvers
from ..flow import Flow
from . import smoothness as _auto
from .coarse_to_fine import (
    DEFAULT_NORMALISE,
    DERIVATIVE_SIGMA,
    ROBUST_DATA_EPS2,
    Linearisation,
    coarse_to_fine,
    prolong_state,
    repair_regions,
    summarise_steps,
)

log = logging.getLogger(__name__)

__all__ = ["estimate", "HornSchunckSolver", "pointwise_data_blocks", "fluid_cells",
           "nearest_fill_index", "robust_cell_weights", "rest_nodes", "hold_at_rest",
           "solve_with_boundary",
           "DEFAULT_SMOOTHNESS",
           "DEFAULT_BRIGHTNESS", "DEFAULT_COARSE_ROBUST", "DEFAULT_COARSE_SMOOTHNESS",
           "DEFAULT_COARSE_BRIGHTNESS", "DEFAULT_INTEGRATION", "THESIS_COARSE_LEVELS",
           "THESIS_DERIVATIVES", "THESIS_DATA_TERM", "THESIS_HS"]

#: thesis §4.1.4: λ = 5·10⁻³ (gray values in [0, 1])
DEFAULT_SMOOTHNESS = 5e-3
#: thesis §4.1.4: μ = 10
DEFAULT_BRIGHTNESS = 10.0
#: weight per pixel (× lumped mass) of u = 0 on the bodies with ``boundary="no-slip"``
#: (200 λ: measured on the Quénot pair 1→2, 0.1 gives the same 0.064 px)
NO_SLIP_WEIGHT = 1.0
#: conditions at the edge of the fluid mask
BOUNDARIES = ("auto", "natural", "no-slip")
#: ``boundary="auto"`` compares the two wall conditions' mean pixel misfit over the fluid
#: within this many px of a body, the contrast window's reach (docs/robustness.md, "Masks":
#: for H&S it picked the better wall on every body of the masks table's 17 pairs — the
#: Quénot cylinders at rest, slip potential flow, boundary-layer cylinders with and without
#: divergence, the annular gap's turning cylinder inside a wall at rest — where the band
#: confidence it replaced missed the divergence-free layers; with it the mask beat no mask
#: on 9 of 10 held-out bodies, 5 of 10 with the confidence)
BOUNDARY_BAND = 8.0
#: ε of the coarse levels' robust regulariser, relative to the field's RMS gradient
#: (docs/robustness.md, "Robust coarse levels": 0.75 and 0.85 made a 16-px vortex drift
#: 12 % and 9 % worse; 1.0 and 1.5 broke a 50 % illumination patch near the image corner
#: on 4 and 2 of 4 seeds (0.013 -> 0.04-0.28 px), 2.0 on none; 1.0 / 1.5 / 2.0 left every
#: pair up to 16 px within 0.1 % and took Quénot mixed10 1→3 from 4.16 px to 0.44 / 0.54
#: / 0.63 px, measured against the pathline truth the studies used then)
DEFAULT_COARSE_ROBUST = 2.0
#: λ of the coarse levels as a multiple of the finest level's (docs/robustness.md, "Coarse
#: levels: less smoothing and a brightness field"): with the coarse brightness field below,
#: 0.4 takes the Quénot pairs at twice their motion from 0.34–0.47 to 0.20–0.28 px and
#: leaves every pair up to 16 px within 0.5 %; alone it broke illumination patches
#: (0.0145 -> 0.56 px); 0.2 broke them even with the brightness field (16-px depth floor)
DEFAULT_COARSE_SMOOTHNESS = 0.4
#: μ of a brightness field b on the coarse levels when the estimate has none: on a coarse
#: level an illumination patch is narrower than the contrast normalisation's window, and b
#: (thesis §4.1.1, μ = 10) takes up what is left of it instead of the motion
DEFAULT_COARSE_BRIGHTNESS = 10.0
#: the coarse brightness field starts at this level: level 1 holds a quarter of the finest
#: pixels, and b there cost 15 % of a 512² estimate (3.88 against 3.29 s CPU) with the same
#: errors on every patch and large-motion pair measured (docs/robustness.md); from level 2
#: on it costs 3 %
COARSE_BRIGHTNESS_LEVEL = 2
#: options of :func:`estimate` that give the thesis' coarse levels: the finest level's
#: quadratic regulariser and no brightness field (the thesis-replication studies use it)
THESIS_COARSE_LEVELS = MappingProxyType(dict(coarse_robust=None, coarse_smoothness=None,
                                             coarse_brightness=None))
#: options of :func:`estimate` that give the thesis' derivative filters on the finest level
#: (σ = 1 px, as on the coarse levels; the default is :data:`DERIVATIVE_SIGMA`)
THESIS_DERIVATIVES = MappingProxyType(dict(derivative_sigma=1.0))
#: σ_ρ (px) of the integrated data term by default (``integration="auto"``; the combined
#: local–global term of Bruhn, Weickert & Schnörr 2005): each node's constraint is the
#: least-squares fit of a local translation of the particle pattern, which the particles
#: obey (round particle images do not deform with the flow; a pointwise constraint asks
#: them to).  Measured on 53 pairs with truth (docs/robustness.md, "The integrated data
#: term", against ``integration=None``): with the Tikhonov rule's thresholds for it (below)
#: ρ = 2 lowers the error on 51 of them (geometric mean 0.84, the 25-px vortex drift 0.169
#: -> 0.133 px, femflow's own turbulence −4 to −13 %), worst +5.7 % (a clean rotation);
#: ρ = 3 gained more on smooth flows and lost up to +23 % on that turbulence
DEFAULT_INTEGRATION = 2.0
#: options of :func:`estimate` that give the thesis' pointwise data term
THESIS_DATA_TERM = MappingProxyType(dict(integration=None))
#: the three together, as the thesis-replication studies pass them: the thesis' coarse
#: levels, finest-level derivative filters and pointwise data term
THESIS_HS = MappingProxyType({**THESIS_COARSE_LEVELS, **THESIS_DERIVATIVES, **THESIS_DATA_TERM})
#: σ (px) of the Gaussian that smooths one Tikhonov step's midpoint field before it becomes
#: the next step's prior (``tikhonov_steps``).  The unsmoothed prior passes the previous
#: step's noise on: measured (by hand) on the FLUID DNS pair 0.113 px with one step, 0.088
#: with the plain prior, 0.078 with σ = 2 and 0.084 with σ = 4 (femflow's own turbulence
#: pair 0.104 / 0.103 / 0.085 / 0.087)
TIKHONOV_PRIOR_SIGMA = 2.0
#: ``tikhonov_steps="auto"`` makes the second step and keeps it when its change from the
#: first is large against the image noise (mean |Δu| ≥ TIKHONOV_AUTO_CHANGE × ν, ν the noise
#: weight's displacement uncertainty per pixel) and mostly smooth (mean |G * Δu| ≥
#: TIKHONOV_AUTO_SMOOTH × mean |Δu|, G a Gaussian of TIKHONOV_AUTO_SIGMA px): a step that
#: recovers flow structure moves the field coherently, one that passes noise on moves it
#: by less than the noise and roughly.  Chosen on the 19 small-motion pairs of
#: docs/robustness.md "Iterated Tikhonov": the pairs the step improved had a change of
#: 0.79–1.31 ν and a smooth fraction of 0.77–0.94, the pairs it made worse 0.02–0.36 ν, or
#: 1.41 ν with a smooth fraction of 0.46 (Cai uniform); the thresholds sit in those gaps
TIKHONOV_AUTO_CHANGE = 0.5
TIKHONOV_AUTO_SMOOTH = 0.6
#: the same two thresholds with the integrated data term (``integration``): there the field
#: follows less of the pixel-scale misfit, so ν reads 1.4–1.9× higher and the step's change
#: is smaller against it.  Chosen on the same pairs (docs/robustness.md, "The integrated data
#: term", ρ = 2): the step improved those with a change of 0.22–0.46 ν and a smooth fraction
#: of 0.76–0.95 (Quénot noisy pairs, cellular flows, turbulence, Cai cylinder) and made worse
#: those with 0.15–0.36 ν at a smooth fraction of 0.55–0.70 (noisy smooth vortices, shear
#: layers, the backstep) or 0.55 ν at 0.59 (Cai uniform); the pairs it left within 3 % had
#: 0.01–0.21 ν at 0.76–0.97
TIKHONOV_AUTO_CHANGE_INTEGRATED = 0.2
TIKHONOV_AUTO_SMOOTH_INTEGRATED = 0.73
TIKHONOV_AUTO_SIGMA = 3.0
#: pixels of the image border left out of the change measure (extrapolated there)
TIKHONOV_AUTO_BORDER = 8


def rest_nodes(lin: Linearisation, boundary: str, rest_bodies: np.ndarray | None
               ) -> np.ndarray | None:
    """Flat bool of the nodes held at rest (``boundary="no-slip"``), or None.

    Only on the finest level and only outside the fluid: the bodies of the mask,
    or those of them in ``rest_bodies`` (a per-body choice of :func:`choose_boundary`).
    """
    if lin.fluid is None or boundary != "no-slip" or lin.level != 0:
        return None
    rest = ~lin.fluid if rest_bodies is None else rest_bodies & ~lin.fluid
    return rest.ravel()


def hold_at_rest(blocks: np.ndarray, rhs: np.ndarray, at_rest: np.ndarray,
                 mass: np.ndarray) -> np.ndarray:
    """Add the no-slip pull ``NO_SLIP_WEIGHT·m_i |u_i|²`` of the ``at_rest`` nodes to the
    pointwise blocks ``(N, c, c)`` and zero their right-hand side ``(N, c)`` (u, v only);
    returns the pull per held node (for the energy)."""
    pull = NO_SLIP_WEIGHT * mass[at_rest]
    blocks[at_rest, 0, 0] += pull
    blocks[at_rest, 1, 1] += pull
    rhs[at_rest, :2] = 0.0
    return pull


def pointwise_data_blocks(lin: Linearisation, weight: np.ndarray, with_b: bool,
                          integration: float | None = None):
    """Data-term blocks and right-hand side per node (lumped quadrature).

    Returns ``(blocks (N, c, c), rhs (N, c))`` with ``c = 2`` or ``3``; the
    residual is ``Ix u + Iy v − b − r0`` with ``r0 = Ix u0 + Iy v0 − It``.
    With ``integration = ρ`` the constraint on the increment from the
    linearisation point, ``∇I·(u − u0) + It``, is averaged over a Gaussian
    window of σ = ρ px (the combined local–global data term of Bruhn, Weickert
    & Schnörr 2005: the motion tensor ``G_ρ * (∇I ∇Iᵀ)`` — least squares over a
    neighbourhood, as correlation does): blocks ``G_ρ * (g gᵀ)`` and right-hand
    side ``G_ρ * (g gᵀ) u0(x) − G_ρ * (g It)``.  Averaging ``g r0`` instead would
    mix the u0 of the whole window into each node (a bias of the window's
    texture-weighted mean of u0 against u0(x) wherever u0 varies).
    """
    ix = lin.Ix.ravel()
    iy = lin.Iy.ravel()
    g = np.stack([ix, iy, -np.ones_like(ix)] if with_b else [ix, iy], axis=1)  # ∂ρ/∂(u, v, b)
    gw = g * weight[:, None]
    blocks = gw[:, :, None] * g[:, None, :]
    if not integration:
        r0 = (lin.Ix * lin.u0 + lin.Iy * lin.v0 - lin.It).ravel()
        return blocks, gw * r0[:, None]
    h, w = lin.shape
    c = g.shape[1]

    def smooth(a):
        return ndimage.gaussian_filter(a.reshape(h, w), integration, mode="mirror").ravel()

    for i in range(c):
        for j in range(i, c):
            e = smooth(blocks[:, i, j])
            blocks[:, i, j] = e
            blocks[:, j, i] = e
    x0 = np.stack([lin.u0.ravel(), lin.v0.ravel()], axis=1)
    it = lin.It.ravel()
    rhs = np.empty_like(gw)
    for i in range(c):
        rhs[:, i] = np.einsum("nj,nj->n", blocks[:, i, :2], x0) - smooth(gw[:, i] * it)
    return blocks, rhs


def fluid_cells(fluid: np.ndarray | None) -> np.ndarray | None:
    """Cell weights ``(h-1, w-1)`` of the cut regulariser: 1 where all four corners are fluid.

    ``None`` (the uncut regulariser) without a mask, when every cell is fluid,
    or when no cell is (a level too coarse for the mask; logged).
    """
    if fluid is None:
        return None
    f = np.asarray(fluid, dtype=bool)
    cells = f[:-1, :-1] & f[1:, :-1] & f[:-1, 1:] & f[1:, 1:]
    if cells.all():
        return None
    if not cells.any():
        log.info("no fluid cell on a %s level: the regulariser is not cut there", f.shape)
        return None
    return cells.astype(np.float64)


def nearest_fill_index(active: np.ndarray) -> np.ndarray:
    """Flat index of the nearest ``active`` pixel of every pixel (itself where active)."""
    h, w = active.shape
    r, c = ndimage.distance_transform_edt(~active, return_distances=False, return_indices=True)
    return (r * w + c).ravel()


def robust_cell_weights(u: np.ndarray, v: np.ndarray, scale: float,
                        cells: np.ndarray | None = None) -> np.ndarray | None:
    """Cell weights ``ψ'(|∇u|²) = 1/√(1 + |∇u|²/ε²)`` of a Charbonnier regulariser.

    ``|∇u|²`` is the squared Frobenius norm of the field's gradient at each cell
    centre (the mean of the cell's two edge differences per axis), and
    ``ε = scale · √⟨|∇u|²⟩`` with the mean over the (fluid) cells: the weight
    is 1/√2 where the gradient is ``scale`` times its RMS and falls off beyond,
    whatever the units or the level.  ``cells`` (:func:`fluid_cells`) multiplies
    in.  ``None`` for a uniform field (nothing to weigh: the plain regulariser).
    """
    def cell_diffs(a):
        ax = 0.5 * (a[1:, 1:] - a[1:, :-1] + a[:-1, 1:] - a[:-1, :-1])
        ay = 0.5 * (a[1:, 1:] - a[:-1, 1:] + a[1:, :-1] - a[:-1, :-1])
        return ax * ax + ay * ay

    g2 = cell_diffs(np.asarray(u, dtype=np.float64)) + cell_diffs(np.asarray(v, dtype=np.float64))
    mean = float(np.mean(g2) if cells is None else np.sum(g2 * cells) / max(np.sum(cells), 1.0))
    if not mean > 0 or not np.isfinite(mean):
        return None
    w = 1.0 / np.sqrt(1.0 + g2 / (scale * scale * mean))
    return w if cells is None else w * cells


@dataclass
class HornSchunckSolver:
    """The per-level solve of H&S (+B) plugged into :func:`coarse_to_fine`.

    Parameters
    ----------
    smoothness : float
        λ of (3.4).
    brightness : float or None
        μ of the brightness field b (§4.1.1); ``None`` disables b.
    rtol : float
        Relative residual tolerance of CG at each linearisation.
    maxiter : int
        CG iteration cap per linearisation.
    coarse_robust : float or None
        ε of the coarse levels' Charbonnier regulariser relative to the field's
        RMS gradient (:func:`robust_cell_weights`; ``None``: quadratic on every
        level).  Every method that runs H&S on its coarse levels (Optical Stokes
        Flow, vorticity transport's pyramid) gets it with this class.
    coarse_smoothness : float or None
        λ of the coarse levels as a multiple of ``smoothness`` (``None`` = 1).
    coarse_brightness : float or None
        μ of a brightness field b on the coarse levels from
        :data:`COARSE_BRIGHTNESS_LEVEL` (2) on, when ``brightness`` is None
        (``None``: no b there either).
    rest_bodies : (H, W) bool or None
        With ``boundary="no-slip"``: the body pixels held at rest on the finest
        level (``None``: every body); the other bodies keep the natural boundary.
    prior : dict or None
        ``{"u": (H, W), "v": (H, W)}`` on the finest level's midpoint grid: the
        regulariser there becomes ``λ|∇(u − prior)|²`` (a step of iterated
        Tikhonov; the right-hand side gains ``λ K prior``).  ``None``: ``λ|∇u|²``.

    Notes
    -----
    The system ``K ⊗ diag(λ, λ[, μ]) + blockdiag(data blocks)`` is solved by
    :class:`femflow.fem.multigrid.GridMultigrid` (CG with a geometric V-cycle
    on the pixel grid); its grid hierarchy is built once per level shape and
    only the pointwise data blocks change from one linearisation to the next.
    """

    smoothness: float = DEFAULT_SMOOTHNESS
    brightness: float | None = DEFAULT_BRIGHTNESS
    rtol: float = 1e-3
    maxiter: int = 400
    integration: float | None = None
    boundary: str = "natural"
    auto: bool = False
    coarse_robust: float | None = DEFAULT_COARSE_ROBUST
    coarse_smoothness: float | None = DEFAULT_COARSE_SMOOTHNESS
    coarse_brightness: float | None = DEFAULT_COARSE_BRIGHTNESS
    rest_bodies: np.ndarray | None = None
    prior: dict | None = None

    def level_weights(self, level: int) -> list[float]:
        """Regulariser weights of pyramid ``level``: ``[λ, λ]`` or ``[λ, λ, μ]`` (with b)."""
        lam, mu = self.smoothness, self.brightness
        if level > 0:
            lam *= 1.0 if self.coarse_smoothness is None else self.coarse_smoothness
            if level >= COARSE_BRIGHTNESS_LEVEL:
                mu = self.coarse_brightness if mu is None else mu
        return [lam] * 2 + ([] if mu is None else [mu])

    def __call__(self, lin: Linearisation, state: dict, cache: dict) -> tuple[dict, dict]:
        shape = lin.shape
        weights = self.level_weights(lin.level)
        c = len(weights)
        # no-slip: the bodies of the finest level are held at u = 0
        at_rest = rest_nodes(lin, self.boundary, self.rest_bodies)
        if "mg" not in cache:
            # no-slip bodies join the uncut regulariser, the others stay cut off
            cells = fluid_cells(lin.fluid if at_rest is None
                                else lin.fluid | at_rest.reshape(shape))
            cache["mg"] = multigrid.GridMultigrid(shape, weights, cell_weights=cells)
            cache["cells"] = cells
            cache["fill"] = None if cells is None else \
                nearest_fill_index(cache["mg"].hierarchy.active[0].reshape(shape))
        mg, fill = cache["mg"], cache["fill"]  # its blocks were released after the last solve
        if self.coarse_robust is not None and lin.level > 0:
            # robust coarse levels: the regulariser weighed down where the current field
            # is steep (a motion edge), with its own hierarchy for this linearisation; the
            # fluid cells (and so the fill) are those of the level's plain one
            rw = robust_cell_weights(state["u"], state["v"], self.coarse_robust,
                                     cache["cells"])
            if rw is not None:
                mg = multigrid.GridMultigrid(shape, weights, cell_weights=rw)
        weight = fgrid.lumped_mass(shape) * lin.valid.ravel()
        if fill is not None:
            weight = weight * mg.hierarchy.active[0]
        blocks, rhs = pointwise_data_blocks(lin, weight, c == 3, self.integration)
        del weight
        if self.prior is not None and lin.level == 0:
            # iterated Tikhonov: the regulariser penalises the change from the prior (cut at
            # the mask as the level's own stiffness is); fixed over the level's linearisations
            if "prior_rhs" not in cache:
                prior = np.stack([np.asarray(self.prior["u"], np.float64).ravel(),
                                  np.asarray(self.prior["v"], np.float64).ravel()], axis=1)
                cache["prior_rhs"] = weights[0] * (cache["mg"].hierarchy.K[0] @ prior)
            rhs[:, :2] += cache["prior_rhs"]
        if at_rest is not None:
            hold_at_rest(blocks, rhs, at_rest, fgrid.lumped_mass(shape))
        select = (self.auto and lin.level == 0 and lin.unfiltered
                  and "auto" not in cache)
        if not select:
            mg.update(blocks)  # only the pointwise blocks change between linearisations
            del blocks
        x0 = np.empty((shape[0] * shape[1], c))
        x0[:, 0] = state["u"].ravel()
        x0[:, 1] = state["v"].ravel()
        if c == 3:
            x0[:, 2] = state["b"].ravel() if "b" in state else 0.0
        if fill is not None:  # decoupled nodes outside the fluid: rhs 0, solution 0
            off = ~mg.hierarchy.active[0]
            rhs[off] = 0.0
            x0[off] = 0.0
        if select:  # the finest level's first unfiltered linearisation: choose λ by GCV
            weight = fgrid.lumped_mass(shape) * lin.valid.ravel()
            if fill is not None:
                weight = weight * mg.hierarchy.active[0]
            extra = weights[2:]
            gres = _auto.choose(lin, weight, blocks, rhs, x0=x0, start=self.smoothness,
                                extra_weights=extra, cell_weights=cache["cells"],
                                rtol=self.rtol, maxiter=self.maxiter)
            del blocks, weight
            cache["auto"] = gres
            cache["mg"] = multigrid.GridMultigrid(shape, [gres.smoothness] * 2 + extra,
                                                  cell_weights=cache["cells"])
            x = gres.x
            # the candidate solves converge to rtol (their residuals are not kept)
            info = solvers.SolveInfo(gres.iterations, self.rtol if gres.converged else 1.0,
                                     gres.converged, "cg+gmg (gcv)", 0.0)
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                x, info = mg.solve(rhs, x0=x0, rtol=self.rtol, maxiter=self.maxiter)
        del rhs, x0
        cache["mg"].release()  # the blocks are not needed while the driver warps the next step
        mg.release()  # (the robust coarse levels' own hierarchy, if any)
        if fill is not None:
            x = x[fill]
        out = dict(state)
        out["u"] = x[:, 0].reshape(shape)
        out["v"] = x[:, 1].reshape(shape)
        if c == 3:
            out["b"] = x[:, 2].reshape(shape)
        else:  # the coarse levels' brightness field ends where the finest level has none
            out.pop("b", None)
        rec = {"iterations": info.iterations, "residual": info.residual,
               "converged": info.converged}
        if select:
            rec["auto_smoothness"] = gres.record()
        if not info.converged:
            rec["warning"] = (f"CG did not converge at level {lin.level} (cut-off "
                              f"{lin.cutoff:.3f}): relative residual {info.residual:.2e} after "
                              f"{info.iterations} iterations")
        return out, rec


class _ChainedProgress:
    """One ``progress(done, total)`` over consecutive driver runs: each run's steps are
    added after those of the runs before it (the total grows when a run starts)."""

    def __init__(self, progress):
        self.progress, self.offset, self.last = progress, 0, 0

    def next(self):
        """The callback of the next run (None without a progress callback)."""
        if self.progress is None:
            return None
        self.offset += self.last
        self.last, offset = 0, self.offset

        def step(done: int, total: int) -> None:
            self.last = total
            self.progress(offset + done, offset + total)

        return step


def _body_bands(fluid: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """``(labels, near, n)``: the bodies labelled 1…n and, per fluid pixel within
    :data:`BOUNDARY_BAND` px of a body, the label of the nearest one (0 elsewhere)."""
    labels, n = ndimage.label(~fluid)
    dist, (ri, ci) = ndimage.distance_transform_edt(fluid, return_indices=True)
    near = np.where(fluid & (dist <= BOUNDARY_BAND), labels[ri, ci], 0)
    return labels, near, n


def choose_boundary(run, solver, *, levels, max_displacement, initial, progress,
                    mask: np.ndarray):
    """``boundary="auto"``: a free or an at-rest wall per body, from one coarse run.

    ``run(solver, **kw)`` is :func:`coarse_to_fine` bound to the pair and the
    shared options.  The natural boundary runs every level and keeps the state
    after level 1; the no-slip one runs the finest level from it (the coarse
    levels are the same for both: no-slip acts on the finest level only).  Each
    body (a connected part of the mask's complement) keeps the condition under
    which the warped frames agree better next to it: the lower mean pixel misfit
    (:meth:`~femflow.estimators.coarse_to_fine.CoarseToFineResult.misfit`) over
    the fluid within :data:`BOUNDARY_BAND` px of it (its band: the fluid pixels
    nearest to it); when the bodies disagree,
    a third finest level holds only the no-slip ones at rest.  The result's
    ``info["boundary"]`` holds the choice and each body's two means; its steps
    are the coarse levels' and its own finest level's, its timings the sum of
    every run.
    """
    fluid = np.asarray(mask, dtype=bool)
    chained = _ChainedProgress(progress)
    nat = run(replace(solver, boundary="natural"), levels=levels,
              max_displacement=max_displacement, initial=initial, progress=chained.next(),
              keep_level=1)
    if nat.kept is None:  # a single level: nothing shared, the no-slip run starts afresh
        start, finest_levels = initial, nat.info["levels"]
    else:
        start, finest_levels = prolong_state(nat.kept, fluid.shape), 1

    def finest(rest_bodies=None):
        return run(replace(solver, boundary="no-slip", rest_bodies=rest_bodies),
                   levels=finest_levels, initial=start, progress=chained.next())

    runs = {"natural": nat, "no-slip": finest()}
    labels, near, n = _body_bands(fluid)
    pixels = np.bincount(labels.ravel(), minlength=n + 1)
    sums = {}  # per wall: each band's summed misfit and pixel count (x + u in the image)
    for b, r in runs.items():
        m = r.misfit()
        ok = np.isfinite(m) & (near > 0)
        sums[b] = (np.bincount(near[ok], weights=m[ok], minlength=n + 1),
                   np.bincount(near[ok], minlength=n + 1))
    bodies, held = [], []
    for k in range(1, n + 1):
        if not all(c[k] for _, c in sums.values()):  # no fluid in its band
            continue
        mis = {b: float(sm[k] / c[k]) for b, (sm, c) in sums.items()}
        wall = "no-slip" if mis["no-slip"] < mis["natural"] else "natural"
        bodies.append({"pixels": int(pixels[k]), "band_misfit": mis, "chosen": wall})
        if wall == "no-slip":
            held.append(k)
    if not held:
        res, chosen = nat, "natural"
    elif len(held) == len(bodies):
        res, chosen = runs["no-slip"], "no-slip"
    else:
        res, chosen = finest(np.isin(labels, held)), "per body"
    info = res.info
    if res is not nat and nat.kept is not None:
        coarse = [s for s in nat.info["steps"] if s["level"] > 0]
        info = dict(info, levels=nat.info["levels"],
                    measured_displacement=nat.info["measured_displacement"],
                    **summarise_steps(coarse + info["steps"]))
    every = [*runs.values(), *([res] if chosen == "per body" else [])]
    info["timings"] = {k: sum(r.info["timings"][k] for r in every) for k in nat.info["timings"]}
    info["boundary"] = {"chosen": chosen, "band_px": BOUNDARY_BAND, "bodies": bodies,
                        "band_misfit": {b: float(sm[1:].sum() / max(int(c[1:].sum()), 1))
                                        for b, (sm, c) in sums.items()}}
    res.info = info
    return res


def solve_with_boundary(run, solver, boundary: str, mask: np.ndarray | None, *, levels,
                        max_displacement, initial, progress):
    """Run the coarse-to-fine ``run(solver, **kw)`` with the wall condition ``boundary``.

    ``"auto"`` with bodies in the mask is :func:`choose_boundary`; otherwise one run
    with that condition (``"auto"`` without bodies: ``"natural"``).  ``solver`` is any
    per-level solver with ``boundary`` and ``rest_bodies`` fields (Horn–Schunck,
    div-curl, second order); ``info["boundary"]`` records the choice.  A value not in
    :data:`BOUNDARIES` raises a ``ValueError`` naming them, before any work.
    """
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    if boundary == "auto" and mask is not None and not np.all(mask):
        return choose_boundary(run, solver, levels=levels, max_displacement=max_displacement,
                               initial=initial, progress=progress, mask=mask)
    wall = "natural" if boundary == "auto" else boundary
    res = run(replace(solver, boundary=wall), levels=levels,
              max_displacement=max_displacement, initial=initial, progress=progress)
    res.info["boundary"] = {"chosen": wall, "band_misfit": None}
    return res


def estimate(
    im1: np.ndarray,
    im2: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    smoothness: float | str = DEFAULT_SMOOTHNESS,
    brightness: float | None = None,
    levels: int | None = None,
    scale_space: int = 5,
    max_displacement: float | None = None,
    warps: int | str = "auto",
    backwarp: bool = True,
    interpolation_order: int = 3,
    rtol: float = 1e-3,
    maxiter: int = 400,
    initial: dict | None = None,
    normalise: float | None = DEFAULT_NORMALISE,
    integration: float | str | None = "auto",
    boundary: str = "auto",
    noise_weight: bool = True,
    robust_data: float | None = ROBUST_DATA_EPS2,
    derivative_sigma: float = DERIVATIVE_SIGMA,
    coarse_robust: float | None = DEFAULT_COARSE_ROBUST,
    coarse_smoothness: float | str | None = "auto",
    coarse_brightness: float | None = DEFAULT_COARSE_BRIGHTNESS,
    repair: bool = True,
    tikhonov_steps: int | str = "auto",
    progress=None,
) -> Flow:
    """Horn–Schunck estimate (variants R, R+S, R+S+B are option settings).

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames jointly scaled to [0, 1] (done by :func:`femflow.estimate`).
    mask : (H, W) bool, optional
        True = fluid.  The bodies (False) carry no data term and the
        regulariser is cut at them (no smoothing across a body, a natural
        boundary at its edge); the result there is the nearest fluid value
        (``flow.mask`` marks it).
    smoothness : float or "auto"
        λ (thesis 5·10⁻³).  ``"auto"`` chooses λ for this pair on the finest
        level's first unfiltered linearisation, by modified generalised
        cross-validation with a Hutchinson (Rademacher) estimate of the
        influence matrix's trace (:mod:`femflow.estimators.smoothness`: 3–5
        candidate λ in [10⁻³, 0.2], two multigrid solves each, and one solve
        at the interpolated minimum); the coarse levels use 5·10⁻³.  The
        chosen value is ``flow.info["smoothness"]``, the GCV curve
        ``flow.info["auto_smoothness"]``.  Needs ``integration=None``.
    brightness : float or None
        μ of the additive illumination field b (thesis 10); ``None``
        (default) disables b.  With b the result has ``fields["brightness"]``.
    levels : int or None
        Pyramid levels (R); ``None`` = automatic from the image size and
        ``max_displacement``.
    scale_space : int
        Scale-space pre-filter steps per level (S); 0 = off (variant R).
    max_displacement : float or None
        Hint for the automatic depth (px, default 16).
    warps : int or "auto"
        Re-linearisations per scale-space step.  ``"auto"`` (default) repeats
        a step's linearisation on the coarser levels (at most 5 times) until
        the mean change of the field is below 0.03 px of the level; the
        finest level's scale-space steps are its re-linearisations (without
        scale space it re-warps too).  Large motions converge on the coarse
        levels, small ones cost a few extra coarse warps (docs/robustness.md,
        "Adaptive warps").  An integer is a fixed count per step everywhere
        (``1``: the thesis' setting and the earlier default).
    backwarp : bool
        Move the midpoint field to the frame-1 grid (§4.1.2).
    interpolation_order : int
        Spline order of the warps (thesis 2; default 3, see
        :func:`~femflow.estimators.coarse_to_fine.coarse_to_fine`).
    rtol, maxiter : float, int
        CG tolerance and iteration cap per linearisation.  Each solve is only
        one linearisation of a warping fixed-point iteration, so 10⁻³ is as
        accurate as 10⁻⁶ on the rotation benchmark (mean endpoint error
        0.0391 vs 0.0395 px) at a third of the cost.
    initial : dict, optional
        ``{"u": (H, W), "v": (H, W)}`` initial field.
    normalise : float or None
        σ (px) of the local contrast normalisation of both frames at every
        pyramid level (default 4); ``None`` = raw gray values (thesis).
    integration : float, "auto" or None
        σ_ρ (px) of the local integration of the data term (combined
        local–global, :func:`pointwise_data_blocks`: each node fits a local
        translation of the particle pattern, on every pyramid level);
        ``None`` = pointwise (thesis, :data:`THESIS_DATA_TERM`).  ``"auto"``
        (default) is :data:`DEFAULT_INTEGRATION`, and pointwise with
        ``smoothness="auto"`` (GCV needs the pointwise term).
    boundary : {"auto", "natural", "no-slip"}
        Condition at the edge of ``mask``: ``"natural"`` leaves the fluid free
        at the body (slip, or a boundary layer thinner than the pixels
        resolve); ``"no-slip"`` holds static bodies at rest on the finest
        level (a resolved viscous boundary layer).  ``"auto"`` (default)
        solves the finest level with both from the same coarse levels (which
        the condition does not change) and gives each body the one under which
        the warped frames agree better (lower mean pixel misfit) over the fluid
        within :data:`BOUNDARY_BAND` px of it; ``flow.info["boundary"]`` records
        the choice per body.  It costs one more finest level when the mask has
        bodies, two when they disagree (measured in docs/robustness.md, "Masks").
    noise_weight : bool
        Weight the finest data term down when the images are noisy against
        the flow's structure (:func:`~femflow.estimators.coarse_to_fine.noise_level`:
        the effective λ becomes ``λ + max(0, Q − 5·10⁻³)``; ``flow.info["noise"]``);
        ``False`` keeps λ as given (the thesis).  Off with
        ``smoothness="auto"`` (GCV already weighs noise against structure).
    robust_data : float or None
        Robust data term: every linearisation of the finest level weighs its data term
        per pixel by ``1 / (1 + r)²`` (:func:`~femflow.estimators.coarse_to_fine.outlier_weight`),
        ``r`` large where no constant displacement explains the local misfit ``m``
        (``m/ε²``, ε² = ``robust_data`` px² or 50× the pair's 10th percentile of ``m``
        when that is larger), or where a smaller misfit comes with a change of the
        local light between the warped frames (a displacement moves light; a particle
        without a partner adds or removes it): particles without a partner in the
        other frame (out-of-plane loss, particles entering the sheet, static dirt) no
        longer drag the field.  Default 0.3
        (:data:`~femflow.estimators.coarse_to_fine.ROBUST_DATA_EPS2`): where 5–10 % of
        the particles are replaced between the frames it takes the error to 0.3–0.55 of
        the quadratic term's and lowers it a little on noisy pairs; on strong
        out-of-plane motion it costs 1–3 %, on the Quénot pairs up to 9 %; ``None`` is
        the quadratic data term (the thesis).  Measured in docs/robustness.md
        ("Particles without a partner").
    derivative_sigma : float
        σ (px) of the finest pyramid level's 5-tap derivative-of-Gaussian
        filters (default 0.85; the coarser levels keep the thesis' 1.0; ``1.0``
        everywhere is the thesis' filter; docs/horn_schunck.md, "Derivative filters").
    coarse_robust : float or None
        Robust regulariser on the coarse pyramid levels: each linearisation
        there weighs ``λ|∇u|²`` per cell by ``1/√(1 + |∇u|²/ε²)`` (Charbonnier,
        one reweighting per warp) with ε = ``coarse_robust`` × the RMS gradient
        of the current field (:func:`robust_cell_weights`), so that a fast
        stream beside a static body or a vortex core is not dragged towards its
        neighbours before the finest level resolves it.  The finest level keeps
        the quadratic regulariser (smooth flows: unchanged within 0.1 %).
        Default 2.0; ``None`` = quadratic everywhere (the thesis).  Measured in
        docs/robustness.md ("Robust coarse levels").  0.5 suits static, textured
        bodies in view without a mask (Quénot 1 → 3: 0.199 → 0.135 px) when the
        light is even: it lets strong illumination patches (50–60 %) through as
        motion (docs/robustness.md, "What limits the targets").
    coarse_smoothness : float, "auto" or None
        λ of the coarse pyramid levels as a multiple of ``smoothness`` (with
        ``smoothness="auto"``: of 5·10⁻³).  ``"auto"`` (default): 0.4 on
        contrast-normalised frames — the coarse levels only start the finer
        ones, and less smoothing there lets a large motion beside a slow region
        through — and 1 with ``normalise=None``, where the coarse levels see
        the raw illumination (case B with b: 0.078 px RMS at 1, 1.40 px at
        0.4); ``None`` = the same λ everywhere (the thesis).
    coarse_brightness : float or None
        μ of a brightness field b (§4.1.1) on the coarse levels from the
        second coarser one on (level ≥ 2) when ``brightness`` is None: on a
        coarse level an illumination patch is
        narrower than the contrast normalisation's window, and b takes up
        what is left of it instead of the motion.  Default 10 (the thesis' μ);
        ``None`` = no b on any level (the thesis).  Both measured in
        docs/robustness.md ("Coarse levels: less smoothing and a brightness
        field").
    repair : bool
        Where the estimate fails locally (an unreliable region of
        :func:`~femflow.estimators.quality.unreliable_mask`: a vortex core
        that turns by ≈ 1 rad between the frames locks to a wrong minimum),
        take the second-order or div-curl estimate of the same pair there if
        its confidence is higher, and re-run the finest two levels from it,
        with and without their scale space, keeping the more confident run
        (:func:`~femflow.estimators.coarse_to_fine.repair_regions`;
        ``flow.info["repair"]``).  Costs nothing on a pair without such
        regions; measured in docs/robustness.md ("Local failures").
        ``False``: the plain coarse-to-fine estimate.
    tikhonov_steps : int or "auto"
        Steps of iterated Tikhonov on the finest level.  Each further step re-solves
        the finest level (re-warped until it settles, without its scale space) with
        the regulariser ``λ|∇(u − ū)|²``, ``ū`` the previous step's field smoothed
        with a Gaussian of :data:`TIKHONOV_PRIOR_SIGMA` px: the first-order
        regulariser no longer pulls the field's own gradients down, only the change.
        It helps where the smoothing, not the noise, limits the estimate (2 steps:
        FLUID DNS turbulence 0.109 → 0.078 px, Quénot cylinders 1 → 2 0.062 → 0.049)
        and costs where noise does (smooth flows at 1–5 % noise +4–41 %;
        docs/robustness.md, "Iterated Tikhonov").  The default ``"auto"`` makes the
        second step and keeps it only if it moved the field coherently: by at least
        :data:`TIKHONOV_AUTO_CHANGE` × the noise weight's ν on average, mostly at
        scales above :data:`TIKHONOV_AUTO_SIGMA` px (:func:`_auto_tikhonov`); on 42
        pairs it gained on 21, up to 31 %, and lost on none.  It always costs the
        second step (about one more finest level, 1.0–1.9× the CPU time); ``1`` is
        the plain estimate.  The rule compares with the noise weight's ν, so with
        ``noise_weight=False`` or ``smoothness="auto"`` ``"auto"`` makes one step
        (``info["tikhonov"]["skipped"]`` says why).  ``info["tikhonov"]`` records
        the steps (with ``"auto"``: the figures it decided from and whether the
        step was kept).
    progress : callable, optional
        ``progress(done, total)`` (used by the CLI).

    Returns
    -------
    Flow
        ``u, v`` (px/frame, frame-1 grid); ``fields["brightness"]`` with b;
        ``info`` with the per-step CG records and the λ used (``"smoothness"``).
    """
    auto = isinstance(smoothness, str)
    if auto and smoothness != "auto":
        raise ValueError(f"smoothness must be a positive number or 'auto', got {smoothness!r}")
    if isinstance(integration, str):
        if integration != "auto":
            raise ValueError(f"integration must be a positive number (px), 'auto' or None, "
                             f"got {integration!r}")
        integration = None if auto else DEFAULT_INTEGRATION
    elif auto and integration:
        raise ValueError("smoothness='auto' needs the pointwise data term (integration=None)")
    integration = check_positive(integration, "integration", allow_none=True)
    if not auto:
        check_positive(smoothness, "smoothness")
    check_positive(brightness, "brightness", allow_none=True)
    check_positive(rtol, "rtol")
    if max_displacement is not None:
        check_positive(max_displacement, "max_displacement")
    coarse_robust = check_positive(coarse_robust, "coarse_robust", allow_none=True)
    if coarse_smoothness == "auto":
        coarse_smoothness = DEFAULT_COARSE_SMOOTHNESS if normalise else None
    elif isinstance(coarse_smoothness, str):
        raise ValueError("coarse_smoothness must be a positive number, 'auto' or None, "
                         f"got {coarse_smoothness!r}")
    coarse_smoothness = check_positive(coarse_smoothness, "coarse_smoothness", allow_none=True)
    coarse_brightness = check_positive(coarse_brightness, "coarse_brightness", allow_none=True)
    skip_auto = None
    if tikhonov_steps == "auto":
        if not noise_weight:
            skip_auto = "noise_weight=False: no ν to compare the step's change with"
        elif auto:
            skip_auto = "smoothness='auto' has no noise weight: no ν to compare the change with"
    elif (isinstance(tikhonov_steps, bool)
          or not isinstance(tikhonov_steps, (int, np.integer)) or tikhonov_steps < 1):
        raise ValueError(f"tikhonov_steps must be a positive integer (1 = the plain "
                         f"estimate) or 'auto', got {tikhonov_steps!r}")
    solver = HornSchunckSolver(boundary=boundary, auto=auto, coarse_robust=coarse_robust,
                               coarse_smoothness=coarse_smoothness,
                               coarse_brightness=coarse_brightness,
                               smoothness=DEFAULT_SMOOTHNESS if auto else float(smoothness),
                               brightness=None if brightness is None else float(brightness),
                               rtol=float(rtol), maxiter=int(maxiter),
                               integration=None if not integration else float(integration))
    run = partial(coarse_to_fine, im1, im2, scale_space=scale_space, warps=warps, mask=mask,
                  backwarp=backwarp, order=interpolation_order, normalise=normalise,
                  noise_weight=bool(noise_weight) and not auto, robust_data=robust_data,
                  derivative_sigma=derivative_sigma)
    chained = _ChainedProgress(progress)  # the Tikhonov steps tick after the pyramid
    res = solve_with_boundary(run, solver, boundary, mask, levels=levels,
                              max_displacement=max_displacement, initial=initial,
                              progress=chained.next())
    if repair:  # one pass: a second one was measured and never kept (docs/robustness.md)
        res = repair_estimate(res, im1, im2, run, solver, boundary=boundary, mask=mask,
                              scale_space=scale_space, backwarp=backwarp,
                              max_displacement=max_displacement,
                              derivative_sigma=derivative_sigma, robust_data=robust_data)
    if tikhonov_steps == "auto" and skip_auto:
        res.info["tikhonov"] = {"steps": 1, "auto": True, "kept": False, "skipped": skip_auto}
    elif tikhonov_steps == "auto":
        res = _auto_tikhonov(run, solver, boundary, mask, res, progress=chained)
    elif tikhonov_steps > 1:
        res = _iterated_tikhonov(run, solver, boundary, mask, res, int(tikhonov_steps),
                                 progress=chained)
    fields = {}
    if brightness is not None:
        fields["brightness"] = res.state["b"]
    options = dict(smoothness=smoothness, brightness=brightness, levels=res.info["levels"],
                   scale_space=scale_space, max_displacement=max_displacement, warps=warps,
                   backwarp=backwarp, interpolation_order=interpolation_order, rtol=rtol,
                   maxiter=maxiter, normalise=normalise, integration=integration,
                   boundary=boundary, noise_weight=bool(noise_weight), robust_data=robust_data,
                   derivative_sigma=derivative_sigma,
                   coarse_robust=coarse_robust, coarse_smoothness=coarse_smoothness,
                   coarse_brightness=coarse_brightness, repair=bool(repair),
                   tikhonov_steps=tikhonov_steps if tikhonov_steps == "auto"
                   else int(tikhonov_steps))
    if auto:
        rec = _auto_smoothness_record(res)
        res.info["smoothness"] = rec["smoothness"] if rec else DEFAULT_SMOOTHNESS
        res.info["auto_smoothness"] = rec
    else:
        res.info["smoothness"] = float(smoothness)
    return res.to_flow("horn-schunck", options, mask=mask, fields=fields)


def _auto_tikhonov(run, solver, boundary, mask, res, *, progress=None):
    """``tikhonov_steps="auto"``: the second step, kept if it moved the field coherently.

    The change ``Δ`` of the second step over the first (frame-1 grid, the fluid
    without a :data:`TIKHONOV_AUTO_BORDER`-px border) is kept when its mean is at
    least :data:`TIKHONOV_AUTO_CHANGE` × ν (the noise weight's displacement
    uncertainty of one pixel, ``info["noise"]["nu"]``) and at least
    :data:`TIKHONOV_AUTO_SMOOTH` of it survives a Gaussian of
    :data:`TIKHONOV_AUTO_SIGMA` px (with the integrated data term
    :data:`TIKHONOV_AUTO_CHANGE_INTEGRATED` and :data:`TIKHONOV_AUTO_SMOOTH_INTEGRATED`).
    ``info["tikhonov"]`` records both figures and the thresholds.
    """
    nu = float((res.info.get("noise") or {}).get("nu") or 0.0)
    if solver.integration is None:
        min_change, min_smooth = TIKHONOV_AUTO_CHANGE, TIKHONOV_AUTO_SMOOTH
    else:
        min_change, min_smooth = TIKHONOV_AUTO_CHANGE_INTEGRATED, TIKHONOV_AUTO_SMOOTH_INTEGRATED
    two = _iterated_tikhonov(run, solver, boundary, mask, res, 2, progress=progress)
    du, dv = two.u - res.u, two.v - res.v
    sel = np.zeros(du.shape, bool)
    b = TIKHONOV_AUTO_BORDER
    sel[b:-b or None, b:-b or None] = True
    if mask is not None:
        sel &= np.asarray(mask, bool)
    if not sel.any():
        sel[:] = True
    change = float(np.hypot(du, dv)[sel].mean())
    smooth = float(np.hypot(ndimage.gaussian_filter(du, TIKHONOV_AUTO_SIGMA),
                            ndimage.gaussian_filter(dv, TIKHONOV_AUTO_SIGMA))[sel].mean())
    fraction = smooth / change if change > 0 else 0.0
    kept = nu > 0 and change >= min_change * nu and fraction >= min_smooth
    rec = dict(two.info["tikhonov"], auto=True, kept=kept, nu=nu,
               change_over_nu=change / nu if nu > 0 else None, smooth_fraction=fraction,
               thresholds={"change_over_nu": min_change, "smooth_fraction": min_smooth})
    out = two if kept else res
    if not kept:  # the plain estimate, with the tried step's cost
        rec.update(steps=1, tried_change=rec.pop("change"), change=[])
        res.info["timings"] = dict(two.info["timings"])
    out.info["tikhonov"] = rec
    return out


def _auto_smoothness_record(res) -> dict | None:
    """The GCV record of ``smoothness="auto"`` in ``res`` (``None`` without the choice)."""
    return next((s["auto_smoothness"] for s in res.info["steps"] if "auto_smoothness" in s),
                None)


def _iterated_tikhonov(run, solver, boundary, mask, res, steps: int, *, progress=None):
    """Steps 2…``steps`` of iterated Tikhonov on the finest level (``tikhonov_steps``).

    Each starts from the previous step's midpoint state and penalises the change
    from it, smoothed with :data:`TIKHONOV_PRIOR_SIGMA` (:attr:`HornSchunckSolver.prior`);
    the finest level is re-warped without its scale space.  With
    ``smoothness="auto"`` the steps keep the λ the first one chose; with a mask and
    ``boundary="auto"`` each step chooses the wall condition again from its own run.  The result
    carries every run's steps and the summed timings, and ``info["tikhonov"]``.
    ``progress`` (a :class:`_ChainedProgress`) ticks on after the first step's run.
    """
    rec = _auto_smoothness_record(res) if solver.auto else None
    base = replace(solver, auto=False,
                   smoothness=solver.smoothness if rec is None else float(rec["smoothness"]))
    first, runs = res, [res]
    for _ in range(1, steps):
        prior = {k: ndimage.gaussian_filter(res.state[k], TIKHONOV_PRIOR_SIGMA, mode="nearest")
                 for k in ("u", "v")}
        res = solve_with_boundary(partial(run, scale_space=0), replace(base, prior=prior),
                                  boundary, mask, levels=1, max_displacement=None,
                                  initial=res.state,
                                  progress=None if progress is None else progress.next())
        runs.append(res)
    info = dict(res.info, levels=first.info["levels"],
                measured_displacement=first.info.get("measured_displacement"),
                **summarise_steps([s for r in runs for s in r.info["steps"]]))
    if "repair" in first.info:
        info["repair"] = first.info["repair"]
    info["timings"] = {k: sum(r.info["timings"].get(k, 0.0) for r in runs)
                       for k in first.info["timings"]}
    info["tikhonov"] = {"steps": steps, "prior_sigma": TIKHONOV_PRIOR_SIGMA,
                        "smoothness": base.smoothness,
                        "change": [float(np.hypot(b.u - a.u, b.v - a.v).mean())
                                   for a, b in zip(runs[:-1], runs[1:], strict=True)]}
    res.info = info
    return res


def _rerun(run, solver, boundary, mask, initial, levels):
    """The repair's re-run: ``run`` from the midpoint state ``initial`` on ``levels`` levels.

    The repair tries it with the finest levels' scale space and without it
    (with ``warps="auto"`` each level is then re-warped until it settles):
    from a repaired start the blurred first scale-space steps can move a
    rapidly turning core off again (Lamb–Oseen vortex 0.153 px with them,
    0.141 without), while a start further off needs their capture range
    (25-px vortex drift 0.189 with, 0.239 without); the more confident over
    the regions is kept (docs/robustness.md, "Local failures").
    """
    return solve_with_boundary(run, solver, boundary, mask, levels=levels,
                               max_displacement=None, initial=initial, progress=None)


#: the estimators the local repair may take a failed region from (:func:`_repair_hypotheses`)
REPAIR_CANDIDATES = ("second-order", "div-curl")


def repair_estimate(res, im1, im2, run, solver, *, boundary, mask, scale_space, backwarp,
                    max_displacement, derivative_sigma, robust_data,
                    candidates=REPAIR_CANDIDATES):
    """The local repair of Horn–Schunck, div-curl and second order (``repair=True``, one pass).

    :func:`~femflow.estimators.coarse_to_fine.repair_regions` with the
    ``candidates`` of :func:`_repair_hypotheses` (the method's own name left
    out by the caller) and the method's own re-run (``run``, ``solver``) with
    and without the finest levels' scale space (:func:`_rerun`).
    """
    return repair_regions(
        res, _repair_hypotheses(im1, im2, mask=mask, max_displacement=max_displacement,
                                backwarp=backwarp, derivative_sigma=derivative_sigma,
                                robust_data=robust_data, candidates=candidates),
        {name: partial(_rerun, r, solver, boundary, mask)
         for name, r in (("scale space", run), ("no scale space", partial(run, scale_space=0)))
         if scale_space or name == "scale space"},
        mask=mask, midpoint=not backwarp)


def _repair_hypotheses(im1, im2, *, mask=None, max_displacement=None, backwarp=True,
                       derivative_sigma=DERIVATIVE_SIGMA, robust_data=None,
                       candidates=REPAIR_CANDIDATES) -> dict:
    """The candidate estimates :func:`repair_regions` may take a failed region from.

    Second order and div-curl extend a field affinely where the data are
    ambiguous (their regularisers do not penalise a rotation), which is what
    a rapidly turning vortex core needs; measured in docs/robustness.md
    ("Local failures").  Each is computed on the crop ``box`` it is asked for,
    with the automatic pyramid depth (``max_displacement`` as given): a
    candidate is a fresh estimate, not one from the caller's start or depth.
    The candidates share the estimate's data term (``robust_data``): with the
    quadratic one they lost to a robust estimate where particles had no partner
    (30 % out-of-plane motion: no candidate chosen, 0.318 px; with it 0.244 px).
    They are plain estimates (``repair=False``): a candidate does not repair
    itself from the others.
    """
    from .div_curl import estimate_div_curl, estimate_second_order

    fns = {"second-order": estimate_second_order, "div-curl": estimate_div_curl}

    def run(fn, box):
        return fn(im1[box], im2[box], mask=None if mask is None else np.asarray(mask)[box],
                  max_displacement=max_displacement, backwarp=backwarp,
                  derivative_sigma=derivative_sigma, robust_data=robust_data, repair=False)

    return {name: partial(run, fns[name]) for name in candidates}
