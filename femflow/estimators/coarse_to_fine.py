"""The one coarse-to-fine driver every dense estimator plugs into (thesis §4.1.3).

Pyramid × scale space × symmetric warping:

1. Both frames are reduced to a dyadic pyramid (mask ``[1/8 3/8 3/8 1/8]``).
2. From the coarsest level on, the current total field (u, v), located at
   the *midpoints* of the symmetric data term (§4.1.2), is prolongated to the
   next level (doubled).
3. At each level the frames pass through the scale-space pre-filters
   (cut-offs π/2 … π); for each cut-off and each warp both frames are warped
   symmetrically, ``I₁(x − u/2)`` and ``I₂(x + u/2)``, and linearised at the
   current field: the data residual for a new *total* field is
   ``Ix (u − u0) + Iy (v − v0) + It`` with ``Ix, Iy`` the average of both
   warped frames' derivatives and ``It = I₂(x + u0/2) − I₁(x − u0/2)``.
   The method's ``solve_level`` returns the new total field, so the
   regulariser acts on the total field, never on the increment.
4. Pixels whose warped samples leave the image (Ω₀) carry no data term;
   nor do pixels whose samples fall in (or within the derivative filters'
   reach of) a masked solid body — the regulariser fills in there.  With a
   fluid mask the fluid and the bodies are kept apart at every level: the
   pyramid reduces them separately and the contrast normalisation averages
   over each alone (a static, textured body would otherwise bleed into the
   fluid beside it on the coarse levels), and each linearisation hands the
   method that level's fluid pixels (:attr:`Linearisation.fluid`), so the
   regulariser can be cut at the bodies (Horn–Schunck does).
5. Finally the midpoint field is moved to the frame-1 grid (back-warp):
   each vector is placed at ``x − u/2`` and interpolated back to the pixel
   centres through a Delaunay triangulation of the moved positions (§4.1.2).

A method supplies ``solve_level(lin, state, cache) -> (state, info)``.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import partial

import numpy as np
from scipy import ndimage

from .._validate import as_mask, check_positive
from ..fem import solvers
from ..flow import Flow
from ..imaging import filters, pyramid
from ..imaging.warp import SplineWarper, warp
from .quality import confidence_map, misfit_map, quality, unreliable_mask

log = logging.getLogger(__name__)

__all__ = ["Linearisation", "CoarseToFineResult", "coarse_to_fine", "backwarp_midpoint",
           "midpoint_from_frame1", "repair_regions",
           "prolong_state", "summarise_steps"]

#: default upper bound on the displacement (px) used for the automatic pyramid depth
DEFAULT_MAX_DISPLACEMENT = 16.0
#: the measured depth covers at least this displacement (px).  It was 16 px: a 256² pair
#: of 5 px motion then got a fifth, 16 × 16 level, on which an illumination patch (σ = 30
#: px, 2 coarse px there) is matched as motion; that level sent estimates 50–70 px astray
#: with patches of 20–60 % near the image centre (docs/robustness.md, "Coarse levels:
#: less smoothing and a brightness field")
MIN_MEASURED_DISPLACEMENT = 8.0
#: σ (px of each level) of the local contrast normalisation of both frames
DEFAULT_NORMALISE = 4.0
#: σ (px) of the 5-tap derivative-of-Gaussian filters (and the matching smoothing of the
#: frames' difference, :func:`_with_derivatives`) on the finest pyramid level.  It was the
#: coarse levels' 1.0 (thesis §4.1.4).  A sweep of 1.0 … 0.4 on tuning pairs no table uses
#: (seeds 8000+: turbulence, vortex drifts, rotations, Lamb–Oseen, a uniform shift, a
#: cellular flow; docs/horn_schunck.md, "Derivative filters") had the lowest geometric
#: mean error at 0.85 (0.980 of σ = 1): less smoothing resolves turbulence better (−7 % at
#: 0.85, −15 % at 0.5) and costs clean pairs accuracy (a clean rotation +3 % at 0.85, +54 %
#: at 0.6).  The coarse levels keep 1.0: with 0.7 there too a 25-px vortex drift locked
#: (0.19 → 0.48 px)
DERIVATIVE_SIGMA = 0.85
#: σ of the derivative filters on the coarser levels
COARSE_DERIVATIVE_SIGMA = 1.0
#: floor of the pair's contrast (the finest level's high-pass RMS, :func:`filters.contrast_scale`,
#: gray values jointly scaled to [0, 1]) below which the normalised frames are scaled up to it.
#: The default weights were chosen and checked on pairs of contrast 0.095–0.33 (benchmark,
#: synthetic and real pairs, docs/robustness.md "Dim recordings"); a dim recording — particles
#: far below its brightest pixels (a small reflection, a hot pixel) — has a data term
#: (contrast)² times weaker, so the same λ smoothed it far more (particles at 3 % of a hot
#: spot: 17× the error).  Pairs at or above the floor are unchanged, bit for bit.
MIN_CONTRAST = 0.08
#: the automatic depth covers this multiple of the measured displacement
DEPTH_MARGIN = 1.5
#: warp cap per scale-space step with ``warps="auto"``
MAX_AUTO_WARPS = 5
#: ``warps="auto"`` stops a step's warps once the mean change of the field is below this
#: (px of the level).  With scale space, only the coarser levels re-warp: they decide
#: whether a large motion is caught and a warp there costs ¼ⁿ of a finest-level one; on
#: the finest level the field is within a fraction of a pixel and its scale-space steps
#: are the re-linearisations (re-warping there too moved real recordings away from
#: correlation, PIV Challenge 2003 A median 0.398 → 0.455 px, for no gain on the
#: synthetic pairs: docs/robustness.md, "Adaptive warps")
AUTO_WARP_TOL = 0.03
#: Q₀ of the noise weight of the finest data term (:func:`noise_level`; chosen on vortex/rotation
#: pairs with seeds 7000+ that no table uses: Q₀ = λ₀ = 5·10⁻³ leaves every benchmark pair with
#: truth whose best λ is ≤ 5·10⁻³ untouched, Q followed the best λ of a sweep on the others)
NOISE_RATIO_REF = 5e-3
#: c of ``w = Q₀ / (Q₀ + c·max(0, Q − Q₀))`` (H&S: effective λ = λ + c·max(0, Q − Q₀));
#: on the tuning pairs c = 2 beat c = 1 on 6 of 8 noisy pairs (rotation 5–20 %: −18 to −22 %,
#: vortex drift 5 %: −9 %; vortex drift 20 %: +7 %), but on the tables' check it cost the
#: PIV Challenge 2003 A pair 17 % (0.41 → 0.48 px median difference to correlation; c = 1:
#: 0.40), so c = 1 (effective λ = max(λ, Q) at the default)
NOISE_GAIN = 1.0
#: σ (px) of the local motion fit that separates noise from misfit in :func:`noise_level`
NOISE_WINDOW = 2.0
#: extension of both frames beyond the image (:func:`extend_pair`) in units of the
#: contrast normalisation's σ; 0 = the frames mirrored at their edges (before)
BORDER_REACH = 3.0
#: least extension (px): the derivative, scale-space and spline taps' reach
BORDER_MIN = 8
#: pyramid levels extended, from the finest (coarser ones mirror their frames: there the
#: field the extension follows is still rough, and a wrong one confirmed itself — a
#: 16-px pair with one warp per step: 0.107 px with the finest level only, 0.138 with all)
BORDER_LEVELS = 1

#: σ (px) over which the field is smoothed before its roughness is measured
ROUGHNESS_WINDOW = 4.0
#: ε² (px², finest level) of the misfit test of the robust data weight ``w = 1 / (1 + r)²``,
#: ``r ≥ m/ε²`` (the default ``robust_data`` of H&S, div-curl, second order and Optical Stokes
#: Flow; the driver's own default is None, the quadratic term; :func:`outlier_weight`, whose
#: light test adds the constants below): chosen by hand on vortex-drift pairs with 5 / 20 %
#: of the particles replaced (seed 61003) and checked on turbulence, DNS, Cai SQG and Quénot
#: pairs (docs/robustness.md, "Particles without a partner")
ROBUST_DATA_EPS2 = 0.3
#: ε² is at least this multiple of a low percentile of the misfit ``m`` over the data support
#: (:data:`ROBUST_DATA_QUANTILE`; 0 = the fixed ε²): outliers are pixels far beyond the pair's
#: typical misfit.  With the fixed ε² a pair with 20 % noise (median m 0.16 px², a quarter of
#: its pixels above ε² = 0.3) lost 10–14 % against the quadratic term, and 1.5-px particles at
#: 10 % noise 27 %.  The low percentile is the noise's: particles without a partner raise the
#: median (20 % replaced: 0.09 px², 10th percentile 0.009) but not the 10th percentile (20 %
#: noise: 0.06).  Chosen by hand (seeds 62200–62211, 62400), against the quadratic term's
#: error: 20 % noise 1.14× fixed, 0.99× at 20 × the median, 0.99× at 50 × the 10th percentile;
#: 1.5-px particles 1.27 / 1.04 / 1.07×; 20 % replaced 0.44 / 0.54 / 0.42×; 10 % replaced
#: 0.42 / 0.42 / 0.41×; the PIV Challenge 2003 A pair's median difference to correlation
#: 0.374 / 0.382 / 0.388 px (quadratic 0.364; docs/robustness.md, "Particles without a partner")
ROBUST_DATA_SCALE = 50.0
#: the percentile of ``m`` that ROBUST_DATA_SCALE multiplies
ROBUST_DATA_QUANTILE = 10.0
#: σ (px) of the local motion fit whose misfit ``m`` the robust data weight reads
ROBUST_DATA_WINDOW = 1.5
#: the lower misfit threshold (ε², px²) of :func:`outlier_weight` that applies where the
#: warped frames also differ in light (``l``, :data:`ROBUST_LIGHT_EPS2`): a particle without
#: a partner that the misfit alone flagged only in part (on a vortex drift with 10 % of the
#: particles replaced its pixels kept a mean weight of 0.4, the rest 0.8).  Chosen by hand with
#: the light thresholds below on seeds 62001–62031 (docs/robustness.md, "Particles without a
#: partner": 5 % replaced 0.14–0.15 → 0.085–0.087 px, 10 % 0.15–0.16 → 0.106–0.124 px; the
#: turbulence and noisy pairs within 1 %, the Quénot pairs up to +4 %)
ROBUST_MISFIT_EPS2 = 0.05
#: σ (px) of the window over which :func:`_light_change` averages ``It``
ROBUST_LIGHT_WINDOW = 1.0
#: ε² floor (px²) of the light change ``l``: lower floors cost the turbulence pairs (the light
#: change alone at 0.03: FLUID DNS +21 %, Cai SQG +26 %; at 0.01 femflow's own turbulence pair
#: +3.5 %), a higher one lost the gain (0.2: 5 % replaced 0.085 → 0.101 px)
ROBUST_LIGHT_EPS2 = 0.1
#: ε_l² is at least this multiple of the median of ``l`` (``l`` is a squared local mean:
#: its low percentiles are near 0 on any pair, so the median sets its scale); 0 turns the
#: light test off (the misfit alone).  Out-of-plane motion changes every particle's light a
#: little and raises the median with it
ROBUST_LIGHT_SCALE = 40.0
#: radius (px) of the largest disk a low-weight region (w < ½) may hold and
#: still be outliers: particles without a partner are blobs of a particle's size; a region
#: holding a larger disk (and 2 px around it) is a motion the field has not reached yet and
#: keeps its data term (without this rule, with every level weighted, the IRLS feedback — a
#: wrong region loses its data and stays wrong — cost a vortex drift with 30 % out-of-plane
#: motion 25 %: 0.33 → 0.41 px; 3 px lost most of the gain on the replaced particles,
#: docs/robustness.md)
ROBUST_DATA_EXTENT = 5


@dataclass(frozen=True)
class Linearisation:
    """The data term of one warp, linearised at the current field.

    Attributes
    ----------
    Ix, Iy : (h, w) float
        Averaged spatial derivatives of both symmetrically warped frames.
    It : (h, w) float
        ``I₂(x + u0/2) − I₁(x − u0/2)``.
    valid : (h, w) bool
        Data-term support: user mask ∩ (Ω ∖ Ω₀).
    u0, v0 : (h, w) float
        Total field the data term is linearised at (midpoint grid, px of this level).
    level : int
        Pyramid level, 0 = finest.
    cutoff : float
        Scale-space cut-off frequency of the pre-filter (π = none).
    fluid : (h, w) bool or None
        The user's fluid mask at this level (reduced with the pyramid, > 0.5),
        ``None`` without a mask: where a method may cut its regulariser.
    """

    Ix: np.ndarray
    Iy: np.ndarray
    It: np.ndarray
    valid: np.ndarray
    u0: np.ndarray
    v0: np.ndarray
    level: int
    cutoff: float
    fluid: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.It.shape

    @property
    def unfiltered(self) -> bool:
        """The step without scale-space pre-filter (cut-off π): on the finest level, the result."""
        return self.cutoff >= math.pi - 1e-9

    def residual(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Linearised data residual ``Ix (u − u0) + Iy (v − v0) + It``."""
        return self.Ix * (u - self.u0) + self.Iy * (v - self.v0) + self.It


class CoarseToFineResult:
    """Output of :func:`coarse_to_fine`.

    ``u, v`` are on the frame-1 pixel grid (back-warped unless disabled);
    ``state`` holds the finest-level midpoint fields (``"u"``, ``"v"`` and the
    method's own, e.g. ``"b"``); ``info`` the per-step solver records; ``kept``
    the midpoint state after pyramid level ``keep_level``.  The confidence map is
    either given (``confidence``) or computed on first use of :attr:`confidence`
    (``confidence_fn() -> (H, W)``, its time added to ``info["timings"]["confidence"]``):
    a run that is only compared and then discarded, like a dropped iterated-Tikhonov
    step, does not pay for its map.  ``misfit_fn() -> (H, W)`` gives :meth:`misfit`, the
    frames' pixel misfit at the field (what ``boundary="auto"`` compares).
    """

    def __init__(self, u: np.ndarray, v: np.ndarray, state: dict, info: dict | None = None,
                 confidence: np.ndarray | None = None, kept: dict | None = None, *,
                 confidence_fn: Callable[[], np.ndarray] | None = None,
                 misfit_fn: Callable[[], np.ndarray] | None = None):
        self.u, self.v, self.state = u, v, state
        self.info = {} if info is None else info
        self.kept = kept
        self._confidence, self._confidence_fn = confidence, confidence_fn
        self._misfit_fn = misfit_fn

    def misfit(self) -> np.ndarray:
        """The frames' pixel misfit at this field (:func:`~femflow.estimators.quality.misfit_map`;
        a result built without its frames raises ``ValueError``)."""
        if self._misfit_fn is None:
            raise ValueError("this result carries no frames to compute a misfit from")
        return self._misfit_fn()

    @property
    def confidence(self) -> np.ndarray | None:
        """The confidence map (:func:`~femflow.estimators.quality.confidence_map`)."""
        if self._confidence is None and self._confidence_fn is not None:
            t = time.perf_counter()
            self._confidence = self._confidence_fn()
            self._confidence_fn = None
            timings = self.info.setdefault("timings", {})
            timings["confidence"] = timings.get("confidence", 0.0) + time.perf_counter() - t
        return self._confidence

    def to_flow(self, method: str, options: dict, *, mask=None, fields: dict | None = None,
                stacklevel: int = 3) -> Flow:
        """The :class:`~femflow.Flow` every dense method returns; solver warnings are raised.

        ``fields["confidence"]`` and ``info["quality"]`` come from
        :mod:`~femflow.estimators.quality`; an implausible estimate adds its
        warnings to the solver's.
        """
        info = dict(self.info, method=method, options=options)
        fields = dict(fields or {})
        if self.confidence is not None:
            fields.setdefault("confidence", self.confidence)
            q, qw = quality(self.u, self.v, self.confidence, mask=mask,
                            reach=2.0 ** (info["levels"] + 1))
            info["quality"] = q
            info["warnings"] = list(info["warnings"]) + qw
        for w in info["warnings"]:
            warnings.warn(w, RuntimeWarning, stacklevel=stacklevel)
        return Flow(u=self.u, v=self.v, fields=fields, info=info, mask=mask)


SolveLevel = Callable[[Linearisation, dict, dict], tuple[dict, dict]]


#: pixels this close to a masked body lose their data term (derivative filter radius)
MASK_MARGIN = 2
#: the same margin on the coarser pyramid levels (px of the level).  Their frames are reduced
#: and normalised with the fluid and the bodies apart, so no body texture reaches the fluid;
#: measured on the Quénot two-cylinder pair at twice its motion (frames 1→3, fluid mask):
#: 0.77 px mean error with 0, 0.82 px with 1, 1.88 px with 2 (a 2-px band of a 1/16 level is
#: 32 px of the image: it took the data out of the wake between the cylinders)
COARSE_MASK_MARGIN = 0
#: fewest pixels at the maximum gray value that count as saturation
SATURATION_MIN_PIXELS = 8
#: saturated pixels also take this many neighbouring pixels out of the finest data term
#: (measured: 0 px keeps dense, overlapping seeding usable — turbulence pair 0.124 px against
#: 0.147 px with 1 px and 0.198 px with 2 px; a rotation pair 0.0077 against 0.0104 px without
#: any exclusion)
SATURATION_MARGIN = 0


def _build_pyramid(image: np.ndarray, levels: int, fluid: list) -> list[np.ndarray]:
    """Image pyramid; with a mask the fluid and the bodies are reduced apart.

    A coarse fluid pixel averages fine fluid pixels only (normalised
    convolution with the pyramid filter), a body pixel body pixels: the
    static texture of a body does not bleed into the fluid beside it.
    """
    if fluid[0] is None:
        return pyramid.build_pyramid(image, levels)
    out = [np.asarray(image, dtype=np.float64)]
    for lev in range(levels - 1):
        a = out[-1]
        w = fluid[lev].astype(np.float64)
        coarse = np.empty(fluid[lev + 1].shape)
        for wt, region in ((w, fluid[lev + 1]), (1.0 - w, ~fluid[lev + 1])):
            num = pyramid.reduce(a * wt)
            den = pyramid.reduce(wt)
            plain = pyramid.reduce(a) if not np.all(den[region] > 1e-6) else None
            val = num / np.maximum(den, 1e-12)
            if plain is not None:
                val = np.where(den > 1e-6, val, plain)
            coarse[region] = val[region]
        out.append(coarse)
    return out


def masked_contrast(image: np.ndarray, fluid: np.ndarray, sigma: float, *,
                    scale: float) -> np.ndarray:
    """:func:`~femflow.imaging.filters.local_contrast` of the fluid and the bodies apart.

    The local mean and standard deviation of a fluid pixel are Gaussian
    averages over fluid pixels only (normalised convolution), and those of a
    body pixel over body pixels only: a bright or strongly textured static
    body does not dim the particles beside it, nor their contrast its texture.
    """
    a = np.asarray(image, dtype=np.float64)
    out = np.zeros_like(a)
    floor2 = (filters.CONTRAST_FLOOR * scale) ** 2
    for region in (fluid, ~fluid):
        if not region.any():
            continue
        w = region.astype(np.float64)
        g = np.maximum(ndimage.gaussian_filter(w, sigma, mode="mirror"), 1e-12)
        high = a - ndimage.gaussian_filter(a * w, sigma, mode="mirror") / g
        local = ndimage.gaussian_filter(high * high * w, sigma, mode="mirror") / g
        out[region] = (high * (scale / np.sqrt(local + floor2)))[region]
    return out


def _fluid_pyramid(mask: np.ndarray | None, levels: int) -> list[np.ndarray | None]:
    """The fluid mask per level: reduced with the image pyramid, fluid where > 0.5."""
    if mask is None:
        return [None] * levels
    out = []
    m = mask.astype(np.float64)
    for lev in range(levels):
        if lev:
            m = pyramid.reduce(m)
        out.append(m > 0.5)
    return out


def _reduce_mask(fluid: list, levels: int) -> list[np.ndarray | None]:
    """Data support per level: the level's fluid mask minus the filters' reach into the body."""
    if fluid[0] is None:
        return [None] * levels
    out = []
    for lev, f in enumerate(fluid):
        margin = MASK_MARGIN if lev == 0 else COARSE_MASK_MARGIN
        out.append(ndimage.binary_erosion(f, iterations=margin, border_value=1) if margin else f)
    return out


def coarse_to_fine(
    im1: np.ndarray,
    im2: np.ndarray,
    solve_level: SolveLevel,
    *,
    levels: int | None = None,
    max_displacement: float | None = None,
    scale_space: int = 5,
    warps: int | str = 1,
    warp_tol: float | None = None,
    mask: np.ndarray | None = None,
    backwarp: bool = True,
    order: int = 3,
    initial: dict | None = None,
    normalise: float | None = DEFAULT_NORMALISE,
    noise_weight: bool = False,
    robust_data: float | None = None,
    derivative_sigma: float = DERIVATIVE_SIGMA,
    progress: Callable[[int, int], None] | None = None,
    keep_level: int | None = None,
) -> CoarseToFineResult:
    """Run ``solve_level`` over pyramid levels, scale-space steps and warps.

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames scaled jointly to [0, 1].
    solve_level : callable
        ``solve_level(lin, state, cache) -> (state, info)``; ``state`` is a dict
        of (h, w) arrays at the current level with at least ``"u"``, ``"v"``
        (total midpoint field); ``cache`` persists over one level.
    levels : int, optional
        Pyramid levels; ``None`` chooses from the image size and
        ``max_displacement`` (:func:`femflow.imaging.pyramid.levels_for`).
    max_displacement : float, optional
        Upper bound of the displacement in px.  Default (with ``levels`` None):
        1.5 × the displacement a coarse correlation measures
        (:func:`measure_displacement`), at least 8 px.
    scale_space : int
        Scale-space steps per level (cut-offs π/2 … π); 0 disables (R only).
    warps : int or "auto"
        Warps (re-linearisations) per scale-space step.  ``"auto"`` repeats
        the warp (at most :data:`MAX_AUTO_WARPS` times) until the mean change
        of the field over the data support falls below ``warp_tol``: needed
        without scale space (variant R) and with strong regularisation, where
        one linearisation per step leaves large motions under-estimated.
    warp_tol : float, optional
        Stopping tolerance of ``warps="auto"`` in px of the current level
        (``None``: :data:`AUTO_WARP_TOL`).  With scale-space steps the finest
        level keeps one warp per step; without (variant R) it re-warps too.
    mask : (H, W) bool, optional
        True = fluid.  Bodies (False) carry no data term, are reduced and
        normalised apart from the fluid, and are handed to the method per
        level (:attr:`Linearisation.fluid`).
    backwarp : bool
        Move the midpoint field to the frame-1 grid (§4.1.2).  ``False``
        returns the midpoint field (the thesis' "without back-warp" column).
    order : int
        Spline order of the warping interpolation.  The thesis used 2; cubic
        (default) cuts the sub-pixel bias on particle images ≈ 5× (0.014 →
        0.0025 px on a 0.3 px shift) and quintic another 8×.
    initial : dict, optional
        Initial finest-level state (e.g. ``{"u": u, "v": v}``), reduced to the
        coarsest level.
    normalise : float or None
        σ (px of each pyramid level) of the local contrast normalisation
        applied to both frames at every level
        (:func:`femflow.imaging.filters.local_contrast`): invariance to
        smooth additive and multiplicative illumination changes (uneven light
        sheets, a brighter second pulse, reflections).  ``None`` works on the
        raw gray values (the thesis' setting).  A pair whose contrast is below
        :data:`MIN_CONTRAST` is scaled up to it (``info["contrast"]``), so the
        weights mean what they mean on the pairs they were chosen on.
    noise_weight : bool
        Weight the data term of the finest unfiltered linearisation by
        :func:`noise_level`'s ``weight`` (image noise against the field's
        roughness).  Off by default in the driver; Horn–Schunck, div-curl,
        second order and Optical Stokes Flow turn it on (vorticity transport's
        tests failed with it).
    robust_data : float or None
        ε² (px²) of a robust data term: each linearisation of the finest level
        (once a field exists) is weighted per pixel by :func:`outlier_weight`;
        pixels whose frames no local displacement can match (a particle without
        a partner: out-of-plane loss, a particle that entered the sheet) lose
        their pull.  The coarser levels keep the quadratic term (there it cost
        the Quénot pair without scale space 0.08 → 0.24 px).
        ``None`` (the driver's default) keeps the quadratic data term;
        Horn–Schunck, div-curl, second order and Optical Stokes Flow turn it on
        with :data:`ROBUST_DATA_EPS2` (measured in docs/robustness.md, "Particles
        without a partner", and docs/stokes.md); vorticity transport does not take it.
    derivative_sigma : float
        σ (px) of the finest level's 5-tap derivative-of-Gaussian filters
        (:data:`DERIVATIVE_SIGMA`); the coarser levels use
        :data:`COARSE_DERIVATIVE_SIGMA`.  1.0 is the thesis' filter.
    progress : callable, optional
        ``progress(done, total)`` after every warp (fixed ``warps``) or every
        scale-space step (``warps="auto"``), for the CLI's bar.
    keep_level : int, optional
        Keep a copy of the midpoint state after this pyramid level in
        ``result.kept`` (px of that level): a second run of the finer levels
        can start from it (:func:`prolong_state`, ``initial``).
    """
    shape = im1.shape
    measured = None
    if max_displacement is None and levels is None:
        # cover the motion actually present: a coarse correlation measures it
        measured = measure_displacement(im1, im2)
        max_displacement = max(MIN_MEASURED_DISPLACEMENT, DEPTH_MARGIN * measured)
    elif max_displacement is None:
        max_displacement = DEFAULT_MAX_DISPLACEMENT
    if levels is None:
        levels = pyramid.levels_for(shape, max_displacement)
    if not isinstance(levels, (int, np.integer)) or levels < 1:
        raise ValueError(f"levels must be a positive integer or None, got {levels!r}")
    if min(shape) / 2 ** (levels - 1) < 4:
        raise ValueError(f"levels={levels} is too deep for a {shape} image "
                         "(the coarsest level would be smaller than 4 px); use fewer levels")
    if isinstance(scale_space, bool):
        scale_space = 5 if scale_space else 0
    if not isinstance(scale_space, (int, np.integer)) or scale_space < 0:
        raise ValueError(f"scale_space must be a non-negative integer, got {scale_space!r}")
    if order not in (1, 2, 3, 4, 5):
        raise ValueError(f"order (warp interpolation) must be 1…5, got {order!r}")
    adaptive = isinstance(warps, str)
    if adaptive and warps != "auto":
        raise ValueError(f"warps must be a positive integer or 'auto', got {warps!r}")
    if not adaptive and (not isinstance(warps, (int, np.integer)) or warps < 1):
        raise ValueError(f"warps must be a positive integer or 'auto', got {warps!r}")
    max_warps = MAX_AUTO_WARPS if adaptive else int(warps)
    if warp_tol is not None and not warp_tol > 0:
        raise ValueError(f"warp_tol must be a positive number of px, got {warp_tol!r}")
    tol = AUTO_WARP_TOL if warp_tol is None else float(warp_tol)
    if isinstance(derivative_sigma, bool) or not (
            isinstance(derivative_sigma, (int, float, np.integer, np.floating))
            and 0.3 <= derivative_sigma <= 2.0):
        raise ValueError("derivative_sigma must be a number of px in [0.3, 2] (5-tap filters; "
                         f"default {DERIVATIVE_SIGMA}, thesis 1.0), got {derivative_sigma!r}")
    robust_data = check_positive(robust_data, "robust_data", allow_none=True)
    cutoffs = filters.scale_space_cutoffs(scale_space) if scale_space else np.array([math.pi])

    t0 = time.perf_counter()
    mask = as_mask(mask, shape)
    # the fluid per level (an all-fluid mask is no mask)
    fluid = _fluid_pyramid(None if mask is None or mask.all() else mask, levels)
    pyr1 = _build_pyramid(im1, levels, fluid)
    pyr2 = _build_pyramid(im2, levels, fluid)
    # data support per frame: the fluid mask minus saturated pixels (and the filters' reach)
    mpyr = _reduce_mask(fluid, levels)
    mpyr1 = _with_saturation(mpyr, saturated(im1))
    mpyr2 = _with_saturation(mpyr, saturated(im2))

    state = _initial_state(initial, pyr1[-1].shape, levels)
    kept = None
    noise = None  # noise_level of the finest unfiltered linearisation (noise_weight)
    contrast = None
    if normalise:  # one factor for every level: the pyramid keeps its relative contrasts
        c0 = filters.contrast_scale(pyr1[0], pyr2[0], sigma=normalise)
        contrast = {"scale": c0, "floor": MIN_CONTRAST,
                    "factor": MIN_CONTRAST / c0 if 0 < c0 < MIN_CONTRAST else 1.0}
    steps = []
    # progress counts warps when their number is fixed, scale-space steps with warps="auto"
    total = levels * len(cutoffs) * (1 if adaptive else max_warps)
    done = 0
    for level in range(levels - 1, -1, -1):
        r1, r2 = pyr1[level], pyr2[level]
        if level + 1 < levels:
            pyr1[level + 1] = pyr2[level + 1] = None  # coarser level done (memory)
        sc = (filters.contrast_scale(r1, r2, sigma=normalise) * contrast["factor"]
              if normalise else None)
        if state["u"].shape != r1.shape:
            state = prolong_state(state, r1.shape)
        cache: dict = {}
        # warps per step on this level: with warps="auto" and scale space the finest level
        # does not re-warp (its scale-space steps are its re-linearisations, AUTO_WARP_TOL)
        step_warps = 1 if adaptive and level == 0 and len(cutoffs) > 1 else max_warps
        margin = border_margin(normalise, r1.shape, level)
        fl = fluid[level]
        if margin and fl is not None:
            fl = np.pad(fl, margin, mode="edge")
        f1, f2 = prepare_frames(r1, r2, state, margin, normalise, sc, fl)
        for step, cutoff in enumerate(cutoffs):
            if margin and step:
                # the extension follows the field: again at every scale-space step (once
                # per level: Poiseuille Stokes RMS 0.0352 instead of 0.0325 px)
                f1, f2 = prepare_frames(r1, r2, state, margin, normalise, sc, fl)
            g1 = filters.prefilter(f1, cutoff)
            g2 = filters.prefilter(f2, cutoff)
            sd = float(derivative_sigma) if level == 0 else COARSE_DERIVATIVE_SIGMA
            d1 = SplineWarper(_with_derivatives(g1, sd), order=order, margin=margin)
            del g1
            d2 = SplineWarper(_with_derivatives(g2, sd), order=order, margin=margin)
            del g2
            for k in range(step_warps):
                lin = _linearise(d1, d2, state["u"], state["v"], mpyr1[level], mpyr2[level],
                                 level, cutoff, order, fluid[level])
                # measured only once a field exists (not at a first linearisation at u = 0:
                # levels=1 without scale space, where It is the whole motion)
                if noise_weight and level == 0 and lin.unfiltered and steps:
                    if noise is None:
                        noise = noise_level(lin)
                    lin = _weighted(lin, noise["weight"])
                if robust_data is not None and level == 0 and (steps or initial is not None):
                    lin = _weighted(lin, outlier_weight(lin, robust_data))
                if k == step_warps - 1:
                    # last warp of the step: free the splines before the solve (memory: six
                    # full-size coefficient arrays, 200 MiB at 2048²)
                    d1 = d2 = None
                ts = time.perf_counter()
                # one BLAS thread for the whole step: after a single-threaded CG loop the
                # next BLAS call (a multigrid's small dense coarse factor) made OpenBLAS
                # re-spawn its thread pool, 50–180 ms per step on a busy 2-core machine,
                # no useful parallel work (H&S 256²: 1.29 → 0.82 s wall, 2.48 → 0.81 s
                # CPU; Optical Stokes Flow 192²: unchanged; docs/speed.md)
                with solvers.single_threaded_blas():
                    state, sinfo = solve_level(lin, state, cache)
                change = _mean_change(lin, state)
                sinfo = dict(sinfo, level=level, cutoff=float(cutoff),
                             seconds=time.perf_counter() - ts,
                             omega0_fraction=float(1 - lin.valid.mean()), warp=k,
                             change=change)
                steps.append(sinfo)
                del lin  # not alive while the next step warps (memory)
                if not adaptive:
                    done += 1
                    if progress is not None:
                        progress(done, total)
                elif change < tol:
                    break
            if adaptive:
                done += 1
                if progress is not None:
                    progress(done, total)
        if level == keep_level:
            kept = {k: a.copy() for k, a in state.items()}
    t_est = time.perf_counter() - t0

    u_mid, v_mid = state["u"], state["v"]
    if backwarp:
        u, v = backwarp_midpoint(u_mid, v_mid)
    else:
        u, v = u_mid.copy(), v_mid.copy()
    conf = partial(confidence_map, im1, im2, u, v, mask=mask, midpoint=not backwarp)
    misfit = partial(misfit_map, im1, im2, u, v, midpoint=not backwarp)
    info = {
        "levels": int(levels),
        "measured_displacement": measured,
        "scale_space": int(scale_space),
        "cutoffs": [float(c) for c in cutoffs],
        "warps": warps if adaptive else int(warps),
        "noise": noise,
        "contrast": contrast,
        **summarise_steps(steps),
        "timings": {"estimate": t_est, "backwarp": time.perf_counter() - t0 - t_est,
                    "confidence": 0.0},  # the map's time is added when it is computed
    }
    return CoarseToFineResult(u=u, v=v, state=state, info=info, confidence_fn=conf, kept=kept,
                              misfit_fn=misfit)


def summarise_steps(steps: list[dict]) -> dict:
    """``info``'s ``steps`` with their totals: CG ``iterations``, ``converged``, ``warnings``."""
    return {"steps": steps,
            "iterations": int(sum(s.get("iterations", 0) for s in steps)),
            "converged": all(s.get("converged", True) for s in steps),
            "warnings": [s["warning"] for s in steps if s.get("warning")]}


def measure_displacement(im1: np.ndarray, im2: np.ndarray, *, size: int = 128) -> float:
    """Robust largest displacement (px) by cross-correlation on a coarse pyramid level.

    Both frames are reduced until the shorter side is at most ``size`` px;
    single-pass FFT correlation with 32-px windows (50 % overlap, median
    validation) on that level measures shifts up to ≈ 16 coarse px; the
    98th percentile of the vector lengths, scaled back, is returned.  Used
    for the automatic pyramid depth when ``max_displacement`` is not given.
    """
    from .correlation import estimate as correlate  # the one correlation implementation

    a, b = np.asarray(im1, np.float64), np.asarray(im2, np.float64)
    k = 0
    while min(a.shape) > size and min(a.shape) // 2 >= 32:
        a, b = pyramid.reduce(a), pyramid.reduce(b)
        k += 1
    if min(a.shape) < 32 or a.std() == 0 or b.std() == 0:
        return 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        f = correlate(a, b, window_sizes=(32,), overlaps=(16,), deformation=False)
    vec = f.info["vectors"]
    mag = np.hypot(vec["u"], vec["v"])[vec["valid"]]
    if not mag.size:
        return 0.0
    return float(np.percentile(mag, 98) * 2 ** k)


def noise_level(lin: Linearisation) -> dict:
    """Image noise against flow structure, from the finest unfiltered linearisation.

    ``It`` there holds image noise (independent in the two frames) *and* the
    field's remaining misfit ``∇I·δu``, which the regulariser leaves where the
    flow has structure finer than λ lets it follow.  A local least-squares
    fit of a constant δu in a Gaussian window (σ = :data:`NOISE_WINDOW`, the
    Lucas–Kanade normal equations ``J δ = b``) takes the misfit out; the
    energy left, ``G*It² − bᵀ J⁻¹ b``, over the window's gradient energy
    ``tr J`` is ν² (px²: the displacement uncertainty of one pixel's
    constraint; medians over the data support).  The flow's roughness is
    ``R = mean |∇ū|²`` of the current field smoothed over
    :data:`ROUGHNESS_WINDOW` px.  Their ratio ``Q = ν² G / R`` (G the mean
    gradient energy) is the λ a Wiener-type balance of noise against flow
    structure asks for; ``weight = Q₀ / (Q₀ + c·max(0, Q − Q₀))`` scales the
    data term (:data:`NOISE_RATIO_REF` = Q₀, :data:`NOISE_GAIN` = c): noisy
    images of smooth flows get a proportionally stronger regulariser, clean
    or structured pairs none.

    Returns
    -------
    dict
        ``nu`` (px), ``ratio`` Q, ``weight`` w ∈ (0, 1].
    """
    sel = lin.valid if lin.valid.any() else np.ones(lin.shape, bool)
    g2 = lin.Ix * lin.Ix + lin.Iy * lin.Iy
    misfit, tr, ok = _local_misfit(lin, sel, NOISE_WINDOW)
    ok &= sel
    if not ok.any():
        return {"nu": 0.0, "ratio": 0.0, "weight": 1.0}
    nu = math.sqrt(float(np.median(misfit[ok])) / float(np.median(tr[ok])))
    gu = np.gradient(ndimage.gaussian_filter(lin.u0, ROUGHNESS_WINDOW, mode="nearest"))
    gv = np.gradient(ndimage.gaussian_filter(lin.v0, ROUGHNESS_WINDOW, mode="nearest"))
    rough = float(np.mean((gu[0] ** 2 + gu[1] ** 2 + gv[0] ** 2 + gv[1] ** 2)[sel]))
    ratio = nu * nu * float(np.mean(g2[sel])) / max(rough, 1e-12)
    excess = max(0.0, ratio - NOISE_RATIO_REF)
    weight = NOISE_RATIO_REF / (NOISE_RATIO_REF + NOISE_GAIN * excess)
    return {"nu": nu, "ratio": ratio, "weight": weight}


def _local_misfit(lin: Linearisation, sel: np.ndarray, sigma: float, dtype=np.float64):
    """``(m, tr J, ok)``: the data energy a local constant displacement cannot fit.

    In a Gaussian window of σ px (over ``sel``) the Lucas–Kanade normal
    equations ``J δ = b`` fit the best constant correction δ of the current
    field; ``m = G*It² − bᵀ J⁻¹ b ≥ 0`` is the energy left.  ``ok`` marks
    windows whose ``J`` is invertible (``m`` is 0 elsewhere).  ``dtype``
    float32 halves the cost (the robust weight); the noise level keeps float64.
    """
    v = sel.astype(dtype)
    ix, iy, it = (np.asarray(a, dtype=dtype) for a in (lin.Ix, lin.Iy, lin.It))

    def g(a):
        return ndimage.gaussian_filter(a * v, sigma, mode="mirror")

    j11, j12, j22 = g(ix * ix), g(ix * iy), g(iy * iy)
    b1, b2, c = g(ix * it), g(iy * it), g(it * it)
    det = j11 * j22 - j12 * j12
    tr = j11 + j22
    ok = (det > 1e-6 * tr * tr if dtype == np.float32 else det > 1e-12 * tr * tr) & (tr > 0)
    fit = np.zeros_like(c)
    fit[ok] = (j22 * b1 * b1 - 2 * j12 * b1 * b2 + j11 * b2 * b2)[ok] / det[ok]
    return np.where(ok, np.maximum(c - fit, 0.0), 0.0), tr, ok


def _over_gradient_energy(energy: np.ndarray, tr: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """``energy / (tr + 0.1 ⟨tr⟩)``: a local data energy in px² (``tr``: the window's
    gradient energy, floored at 0.1 of its mean over ``sel`` so that textureless windows do
    not divide by ≈ 0)."""
    return energy / (tr + np.float32(0.1 * float(np.mean(tr[sel])) + 1e-30))


def _light_change(lin: Linearisation, sel: np.ndarray, sigma: float) -> np.ndarray:
    """``l`` (px²): the squared local mean of ``It`` over the window's gradient energy.

    A displacement moves light, it does not make or remove it: where the field
    is nearly right, the Gaussian mean ``G*It`` (σ px) of the warped frames'
    difference nearly cancels over a particle (``It ≈ ∇I·δ`` changes sign across
    it).  A particle without a partner in the other frame is all of one sign
    there.  ``l = (G*It)² / (G*|∇I|² + 0.1 ⟨G*|∇I|²⟩)``, float32.
    """
    v = sel.astype(np.float32)

    def g(a):
        return ndimage.gaussian_filter(a, sigma, mode="mirror")

    ix, iy, it = (np.asarray(a, dtype=np.float32) for a in (lin.Ix, lin.Iy, lin.It))
    mean = g(it * v)
    tr = g((ix * ix + iy * iy) * v)
    return _over_gradient_energy(mean * mean, tr, sel)


def outlier_weight(lin: Linearisation, eps2: float) -> np.ndarray:
    """Per-pixel weight of a robust data term (``robust_data``; IRLS, lagged by one warp).

    Two local measures, both in px² (the misfit over the window's gradient energy):

    * ``m`` (:func:`_local_misfit`, σ = :data:`ROBUST_DATA_WINDOW`): the data energy no
      constant correction of the field explains — a few 10⁻³ for image noise and a
      converging field, ≈ 1 where a particle has no partner in the other frame;
    * ``l`` (:func:`_light_change`, σ = :data:`ROBUST_LIGHT_WINDOW`): the light the
      warped frames do not share (a displacement moves light, a particle without a
      partner adds or removes it).

    A pixel is an outlier when ``m`` is large (``m/ε_m²`` with ε_m² at least ``eps2``),
    or when ``m`` is moderately large (ε² at least :data:`ROBUST_MISFIT_EPS2`) *and* the
    frames differ in light (``l/ε_l²``, ε_l² at least :data:`ROBUST_LIGHT_EPS2`):
    ``w = 1 / (1 + r)²`` (Geman–McClure) with ``r = max(m/ε_m², min(m/ε₁², l/ε_l²))``.
    Every ε² also follows the pair — at least :data:`ROBUST_DATA_SCALE` × the
    :data:`ROBUST_DATA_QUANTILE`-th percentile of ``m`` (the misfit thresholds) and
    :data:`ROBUST_LIGHT_SCALE` × the median of ``l`` — so that on a noisy pair the
    typical misfit is not an outlier.  The weight takes those pixels' pull off the
    field and leaves the rest at w ≈ 1; the regulariser fills them in from their
    neighbours.  A low-weight region larger than :data:`ROBUST_DATA_EXTENT` is not an
    outlier and keeps w = 1.
    """
    sel = lin.valid if lin.valid.any() else np.ones(lin.shape, bool)
    misfit, tr, _ = _local_misfit(lin, sel, ROBUST_DATA_WINDOW, np.float32)
    m = _over_gradient_energy(misfit, tr, sel)
    del misfit, tr
    typical = ROBUST_DATA_SCALE * float(np.percentile(m[sel], ROBUST_DATA_QUANTILE))
    r = m / np.float32(max(eps2, typical))
    if ROBUST_LIGHT_SCALE:
        light = _light_change(lin, sel, ROBUST_LIGHT_WINDOW)
        el2 = max(ROBUST_LIGHT_EPS2, ROBUST_LIGHT_SCALE * float(np.median(light[sel])))
        both = np.minimum(m / np.float32(max(ROBUST_MISFIT_EPS2, typical)),
                          light / np.float32(el2))
        r = np.maximum(r, both)
        del light, both
    w = (1.0 / (1.0 + r) ** 2).astype(np.float64)
    low = w < 0.5
    if low.any():  # an extended region: a motion the field has not reached, not an outlier
        core = ndimage.distance_transform_edt(low) > ROBUST_DATA_EXTENT
        if core.any():
            w[ndimage.distance_transform_edt(~core) <= ROBUST_DATA_EXTENT + 2] = 1.0
    return w


def _weighted(lin: Linearisation, w) -> Linearisation:
    """The linearisation with its data term scaled by ``w`` (Ix, Iy, It by √w).

    ``w`` is a number or a per-pixel (H, W) array."""
    if np.isscalar(w):
        if w >= 1.0:
            return lin
        r = math.sqrt(w)
    else:
        r = np.sqrt(w)
    return replace(lin, Ix=lin.Ix * r, Iy=lin.Iy * r, It=lin.It * r)


def _mean_change(lin: Linearisation, state: dict) -> float:
    """Mean |Δu| of one warp over the data support (px of the level)."""
    d = np.hypot(state["u"] - lin.u0, state["v"] - lin.v0)
    sel = lin.valid if lin.valid.any() else slice(None)
    return float(d[sel].mean())


def _initial_state(initial: dict | None, coarse_shape, levels: int) -> dict:
    if initial is None:
        return {"u": np.zeros(coarse_shape), "v": np.zeros(coarse_shape)}
    out = {}
    for k, a in initial.items():
        a = np.asarray(a, dtype=np.float64)
        for _ in range(levels - 1):
            a = pyramid.reduce(a)
        if k in ("u", "v"):
            a = a / 2 ** (levels - 1)
        out[k] = a
    if "u" not in out or "v" not in out:
        raise ValueError("initial must contain 'u' and 'v'")
    return out


def prolong_state(state: dict, shape) -> dict:
    """A level's midpoint state on the next finer level of ``shape`` (u, v in its px)."""
    u, v = pyramid.prolong_flow(state["u"], state["v"], shape)
    out = {"u": u, "v": v}
    for k, a in state.items():
        if k not in ("u", "v"):
            out[k] = pyramid.prolong(a, shape)
    return out


def _with_derivatives(image: np.ndarray, sigma: float) -> list[np.ndarray]:
    """``[smoothed image, Ix, Iy]`` with the 5-tap filters of ``sigma`` px.

    The derivative-of-Gaussian filters measure the gradient of a smoothed
    image; the temporal difference ``It`` must see the same smoothing (the
    Gaussian taps of the filters in both axes) or the linearised constraint is
    inconsistent (displacements biased ≈ 2× on particle images, whose energy
    sits at high frequencies).
    """
    g = filters.smoothing_taps(sigma)
    out = ndimage.correlate1d(image, g, axis=0, mode="mirror")
    return [ndimage.correlate1d(out, g, axis=1, mode="mirror"),
            *filters.gradient(image, sigma=sigma)]


def border_margin(normalise: float | None, shape: tuple[int, int], level: int = 0) -> int:
    """Width (px) of :func:`extend_pair`'s extension at a level of ``shape``.

    :data:`BORDER_REACH` × the contrast normalisation's σ (its local mean and
    deviation reach furthest), at least :data:`BORDER_MIN` px for the
    derivative, pre-filter and spline taps, at most a third of the level;
    0 (the frames mirrored at their edges) with ``BORDER_REACH = 0``, on the
    coarser levels (:data:`BORDER_LEVELS`) and on raw gray values
    (``normalise=None``): those are the thesis' setting, which its variants
    reproduce, and a brightness field there changes frame 2 alone, which
    copying frame 2's content into frame 1's extension does not respect
    (case B of the rotation study, R+S+B: RMS 0.0261 → 0.0275 px with it).
    """
    if not BORDER_REACH or not normalise or level >= BORDER_LEVELS:
        return 0
    m = max(BORDER_MIN, int(math.ceil(BORDER_REACH * normalise)))
    return int(min(m, (min(shape) - 1) // 3))


def prepare_frames(r1, r2, state: dict, margin: int, normalise: float | None, scale,
                   fluid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """One level's frames for the filters: extended (:func:`extend_pair`) and normalised.

    ``fluid`` is the level's fluid mask padded by ``margin`` (None without a mask);
    ``scale`` the pair's common contrast scale (with ``normalise``).
    """
    e1, e2 = extend_pair(r1, r2, state["u"], state["v"], margin)
    if not normalise:
        return e1, e2
    if fluid is None:
        return (filters.local_contrast(e1, normalise, scale=scale),
                filters.local_contrast(e2, normalise, scale=scale))
    return (masked_contrast(e1, fluid, normalise, scale=scale),
            masked_contrast(e2, fluid, normalise, scale=scale))


def extend_pair(f1: np.ndarray, f2: np.ndarray, u: np.ndarray, v: np.ndarray,
                margin: int) -> tuple[np.ndarray, np.ndarray]:
    """Both frames extended by ``margin`` px with content consistent with the motion.

    A filter near the image border sees mirrored content, and the mirror
    image does not move with the flow, so filtered frames disagree there
    even at the true field: on the 257² Poiseuille pair of docs/stokes.md the
    truth's data residual is 7–27× the bulk's in the first and last 7 columns
    and 2–4× up to the 10th; with this extension ≈ 1× but for 2.5–3.7× in the
    last 3 columns.  Outside the image, frame 1 takes what frame 2 shows where that
    content moved to (``I₂(x + u)``: the inflow side) and its own mirror
    image elsewhere, and frame 2 is that extended frame 1 moved on by the
    field (``E₁(x − u)``); the same with the frames' roles swapped (frame 2
    filled from frame 1, frame 1 = it moved back), and the two averaged, so
    that swapping the frames negates the estimate exactly.  Both use the
    current midpoint field ``u, v`` (edge-extended): outside the image the
    pair agrees with the field being solved for as the image content agrees
    with the true one.  The data term is still only taken inside the image.

    Returns
    -------
    E1, E2 : (h + 2 margin, w + 2 margin) float
    """
    if not margin:
        return f1, f2
    m = int(margin)
    h, w = f1.shape
    up = np.pad(u, m, mode="edge")
    vp = np.pad(v, m, mode="edge")
    ring = np.ones(up.shape, dtype=bool)
    ring[m:m + h, m:m + w] = False
    r, c = np.nonzero(ring)
    du, dv = up[r, c], vp[r, c]

    # the ring's four sides (corners with the top and bottom): each is sampled from a
    # crop around its sample points, not from a spline of the whole frame
    sides = [r < m, r >= m + h, (r >= m) & (r < m + h) & (c < m),
             (r >= m) & (r < m + h) & (c >= m + w)]

    def sample(a, y, x, keep):
        out = np.empty(y.shape)
        for side in sides:
            sel = side & keep
            if not sel.any():
                continue
            ys, xs = y[sel], x[sel]
            # the cubic spline's prefilter decays ≈ 0.27× per px: 12 px of context.  The
            # crop holds at least one row and column: samples beyond the frame (a diverged
            # field moves the ring far outside) take the nearest edge, as without a crop
            r0 = min(max(int(np.floor(ys.min())) - 12, 0), a.shape[0] - 1)
            r1 = max(min(int(np.ceil(ys.max())) + 13, a.shape[0]), r0 + 1)
            c0 = min(max(int(np.floor(xs.min())) - 12, 0), a.shape[1] - 1)
            c1 = max(min(int(np.ceil(xs.max())) + 13, a.shape[1]), c0 + 1)
            out[sel] = ndimage.map_coordinates(a[r0:r1, c0:c1], [ys - r0, xs - c0], order=3,
                                               mode="nearest")
        return out[keep]

    def extend(fa, fb, sign):
        # fa extended (fb's view of fa's content, else fa's mirror) and the ring of fb
        # (that extension moved on)
        ea = np.pad(fa, m, mode="reflect")  # numpy 'reflect' = mirror at the edge pixel
        x, y = c - m + sign * du, r - m + sign * dv
        seen = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        if seen.any():
            ea[r[seen], c[seen]] = sample(fb, y, x, seen)
        return ea, sample(ea, r - sign * dv, c - sign * du, np.ones(r.shape, dtype=bool))

    e1, ring2 = extend(f1, f2, 1.0)
    e2, ring1 = extend(f2, f1, -1.0)
    # the two constructions averaged (symmetric in the frames); inside they agree
    e1[r, c], e2[r, c] = 0.5 * (e1[r, c] + ring1), 0.5 * (ring2 + e2[r, c])
    return e1, e2


def saturated(image: np.ndarray) -> np.ndarray | None:
    """Saturated pixels: a plateau at the frame's maximum gray value (None if there is none).

    A camera clips at its full-scale value; particles (or reflections) there
    have flat tops and their gray values no longer follow the motion.  A
    maximum shared by at least :data:`SATURATION_MIN_PIXELS` pixels (and
    1e-4 of the image) counts as saturation.
    """
    a = np.asarray(image)
    top = a.max()
    if not np.isfinite(top) or top <= a.min():
        return None
    sat = a >= top - 1e-9 * (top - a.min())
    n = int(sat.sum())
    if n < max(SATURATION_MIN_PIXELS, 1e-4 * a.size) or n > 0.5 * a.size:
        return None
    return sat


def _with_saturation(mpyr: list, sat: np.ndarray | None) -> list:
    """Remove saturated pixels from each level's data support.

    Finest level: the saturated pixels (and :data:`SATURATION_MARGIN` px
    around them); coarser levels: pixels whose footprint is mostly
    saturated (reduction by the pyramid filter, > 0.5) — a clipped particle
    top is a small distortion once blurred, not a reason to drop its
    neighbourhood at every scale.
    """
    if sat is None:
        return mpyr
    out = []
    s = sat.astype(np.float64)
    for lev, m in enumerate(mpyr):
        if lev:
            s = pyramid.reduce(s)
            ok = s <= 0.5
        else:
            ok = ~(ndimage.binary_dilation(sat, iterations=SATURATION_MARGIN)
                   if SATURATION_MARGIN else sat)
        out.append(ok if m is None else m & ok)
    return out


def _linearise(d1, d2, u0, v0, mask1, mask2, level, cutoff, order,
               fluid=None) -> Linearisation:
    """Warp frames and their derivatives symmetrically and form Ix, Iy, It.

    ``mask1``, ``mask2`` are the level's data supports of frame 1 and frame 2
    (None = everywhere): each is warped with its frame, so a pixel keeps its
    data term only if its samples, ``x − u/2`` in frame 1 and ``x + u/2`` in
    frame 2, fall in them.
    """
    hu, hv = 0.5 * u0, 0.5 * v0
    (s1, x1, y1), ok1 = d1.warp(-hu, -hv)  # I1(x − u/2) and its derivatives
    (s2, x2, y2), ok2 = d2.warp(hu, hv)    # I2(x + u/2)
    valid = ok1 & ok2
    if mask1 is not None:
        valid &= warp(mask1.astype(np.float64), -hu, -hv, order=1)[0] > 0.999
    if mask2 is not None:
        valid &= warp(mask2.astype(np.float64), hu, hv, order=1)[0] > 0.999
    Ix = 0.5 * (x1 + x2)
    Iy = 0.5 * (y1 + y2)
    It = s2 - s1
    return Linearisation(Ix=Ix, Iy=Iy, It=It, valid=valid, u0=u0, v0=v0, level=level,
                         cutoff=float(cutoff), fluid=fluid)


_MAX_TRIANGLE_SPAN = 16


def backwarp_midpoint(u_mid: np.ndarray, v_mid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move a midpoint field to the frame-1 grid (thesis §4.1.2, Fig. 4.1).

    The symmetric data term places the vector ``u(x)`` at the midpoint ``x``
    of a trajectory that starts at ``x − u/2`` in frame 1.  Each vector is
    moved there; the moved positions are triangulated and the field is
    interpolated linearly back to the pixel centres.

    The triangulation is the deformed pixel grid's own (two triangles per
    pixel cell): for a fold-free motion it is a valid triangulation of the
    moved points, equal in accuracy to the thesis' Delaunay triangulation,
    and it makes the back-warp O(N) instead of a 2-D Delaunay of every pixel.
    Pixel centres no moved triangle covers (the image border, folds) take the
    fixed point of ``u₁(x) = u_mid(x + u₁(x)/2)`` instead.

    Parameters
    ----------
    u_mid, v_mid : (H, W) float
        Midpoint field.

    Returns
    -------
    u, v : (H, W) float
        Field at the frame-1 pixel centres.
    """
    h, w = u_mid.shape
    out_u = np.full((h, w), np.nan)
    out_v = np.full((h, w), np.nan)
    # corners of each cell: a=(r,c) b=(r,c+1) c=(r+1,c) d=(r+1,c+1); triangles abd, adc;
    # cells in blocks of rows so that the temporaries stay a fraction of the image (the
    # write order, all abd before all adc, is the unblocked one)
    rows_per_block = max(1, BACKWARP_BLOCK // w)
    for tri in (("a", "b", "d"), ("a", "d", "c")):
        for r0 in range(0, h - 1, rows_per_block):
            _backwarp_triangles(u_mid, v_mid, tri, r0, min(h - 1, r0 + rows_per_block),
                                out_u, out_v)
    missing = ~np.isfinite(out_u)
    if missing.any():
        fu, fv = _fixed_point_backwarp(u_mid, v_mid, where=missing)
        out_u[missing] = fu
        out_v[missing] = fv
    return out_u, out_v


#: cells per block of the back-warp's triangle loop (bounds its temporaries)
BACKWARP_BLOCK = 1 << 17


def _backwarp_triangles(u_mid, v_mid, tri, r0: int, r1: int, out_u, out_v) -> None:
    """Write the moved triangles ``tri`` of cell rows ``r0 … r1-1`` into ``out_u, out_v``."""
    h, w = u_mid.shape
    um, vm = u_mid[r0:r1 + 1], v_mid[r0:r1 + 1]
    px = np.arange(w, dtype=np.float64)[None, :] - 0.5 * um
    py = np.arange(r0, r1 + 1, dtype=np.float64)[:, None] - 0.5 * vm
    sl = {"a": (slice(0, -1), slice(0, -1)), "b": (slice(0, -1), slice(1, None)),
          "c": (slice(1, None), slice(0, -1)), "d": (slice(1, None), slice(1, None))}
    X = [px[sl[k]].ravel() for k in tri]
    Y = [py[sl[k]].ravel() for k in tri]
    U = [um[sl[k]].ravel() for k in tri]
    V = [vm[sl[k]].ravel() for k in tri]
    x0 = np.ceil(np.minimum(np.minimum(X[0], X[1]), X[2]))
    y0 = np.ceil(np.minimum(np.minimum(Y[0], Y[1]), Y[2]))
    x1 = np.floor(np.maximum(np.maximum(X[0], X[1]), X[2]))
    y1 = np.floor(np.maximum(np.maximum(Y[0], Y[1]), Y[2]))
    det = (Y[1] - Y[2]) * (X[0] - X[2]) + (X[2] - X[1]) * (Y[0] - Y[2])
    # a moved pixel triangle spans ~1-2 px; one wider than _MAX_TRIANGLE_SPAN comes from a
    # torn/diverged field and is left to the fixed point (else the raster loop below runs
    # span² times: a field of 1e6 px hung it)
    ok = (np.abs(det) > 1e-12) & (x1 - x0 < _MAX_TRIANGLE_SPAN) & (y1 - y0 < _MAX_TRIANGLE_SPAN)
    span = int(max(np.max(np.where(ok, x1 - x0, 0), initial=0),
                   np.max(np.where(ok, y1 - y0, 0), initial=0))) + 1
    for oy in range(span):
        for ox in range(span):
            gx, gy = x0 + ox, y0 + oy
            cand = ok & (gx <= x1) & (gy <= y1) & (gx >= 0) & (gx <= w - 1) & (gy >= 0) \
                & (gy <= h - 1)
            if not cand.any():
                continue
            idx = np.flatnonzero(cand)
            qx, qy = gx[idx], gy[idx]
            x_0, x_1, x_2 = X[0][idx], X[1][idx], X[2][idx]
            y_0, y_1, y_2 = Y[0][idx], Y[1][idx], Y[2][idx]
            l0 = ((y_1 - y_2) * (qx - x_2) + (x_2 - x_1) * (qy - y_2)) / det[idx]
            l1 = ((y_2 - y_0) * (qx - x_2) + (x_0 - x_2) * (qy - y_2)) / det[idx]
            l2 = 1.0 - l0 - l1
            tol = -1e-10
            inside = (l0 >= tol) & (l1 >= tol) & (l2 >= tol)
            if not inside.any():
                continue
            idx, l0, l1, l2 = idx[inside], l0[inside], l1[inside], l2[inside]
            r, c = qy[inside].astype(int), qx[inside].astype(int)
            out_u[r, c] = l0 * U[0][idx] + l1 * U[1][idx] + l2 * U[2][idx]
            out_v[r, c] = l0 * V[0][idx] + l1 * V[1][idx] + l2 * V[2][idx]


def _fixed_point_backwarp(u_mid, v_mid, *, where=None, iterations: int = 30,
                          half: float = 0.5):
    """Solve ``u₁(x) = u_mid(x + half·u₁(x))`` by fixed-point iteration (bilinear).

    ``half = 0.5`` moves a midpoint field to the frame-1 grid; ``half = -0.5``
    is the inverse, a frame-1 field to the midpoint grid
    (:func:`midpoint_from_frame1`).  Returns the values at the pixels selected
    by the boolean ``where`` (all pixels, flattened, when None).
    """
    h, w = u_mid.shape
    sel = np.ones((h, w), bool) if where is None else where
    yy, xx = (a.astype(np.float64) for a in np.nonzero(sel))
    u, v = u_mid[sel], v_mid[sel]
    for _ in range(iterations):
        coords = np.array([yy + half * v, xx + half * u])
        u_new = ndimage.map_coordinates(u_mid, coords, order=1, mode="nearest")
        v_new = ndimage.map_coordinates(v_mid, coords, order=1, mode="nearest")
        change = max(np.abs(u_new - u).max(), np.abs(v_new - v).max())
        u, v = u_new, v_new
        if change < 1e-10:
            break
    return u, v


def midpoint_from_frame1(u: np.ndarray, v: np.ndarray, *, iterations: int = 60
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The midpoint field of a frame-1 displacement field (the inverse of the back-warp).

    A particle at ``x`` in frame 1 is at ``x + d(x)/2`` half-way; the midpoint
    field solves ``d_m(m) = d(m − d_m(m)/2)`` (fixed point, bilinear sampling).
    The iteration contracts by ≈ |∇d|/2, so it converges where |∇d| < 2.
    """
    u, v = np.asarray(u, np.float64), np.asarray(v, np.float64)
    um, vm = _fixed_point_backwarp(u, v, iterations=iterations, half=-0.5)
    return um.reshape(u.shape), vm.reshape(v.shape)


#: px over which a repaired region's hypothesis is blended into the field around it
REPAIR_BLEND = 8.0
#: a hypothesis replaces a region only if its mean confidence there is higher by this
REPAIR_MARGIN = 0.02
#: a re-run whose regions gained ≥ REPAIR_MARGIN is kept if the rest of the fluid lost
#: less than this fraction of the gain (and no unreliable region appeared elsewhere)
REPAIR_REST = 0.1
#: finest pyramid levels re-run from the repaired field
REPAIR_LEVELS = 2
#: the hypotheses are estimated on the regions' bounding box padded by this many px, at
#: least REPAIR_PAD_DISPLACEMENT × the largest displacement (the crop must hold the particles
#: that cross the regions and context for the coarse levels); a box above half the image is
#: the whole image
REPAIR_PAD = 64
REPAIR_PAD_DISPLACEMENT = 4.0


def repair_regions(res: CoarseToFineResult, hypotheses: dict,
                   rerun: Callable | dict, *,
                   mask: np.ndarray | None = None, midpoint: bool = False
                   ) -> CoarseToFineResult:
    """Re-start the regions where an estimate failed from a better hypothesis.

    A coarse-to-fine estimate can lock into a wrong minimum in one region
    (a vortex core that turns by ≈ 1 rad between the frames: > 2 px off
    there, right elsewhere), which :func:`~femflow.estimators.quality.unreliable_mask`
    finds.  For each such region the hypothesis (another method's estimate of
    the same pair) with the highest mean confidence there replaces the field,
    if that is higher than the estimate's own by :data:`REPAIR_MARGIN`,
    blended over :data:`REPAIR_BLEND` px.  The finest :data:`REPAIR_LEVELS`
    levels are then re-run from that field, and the re-run is kept if the
    mean confidence over the regions rose and that over the whole image (the
    fluid) did not fall -- or if the regions rose by at least
    :data:`REPAIR_MARGIN`, the rest of the fluid lost less than
    :data:`REPAIR_REST` of that gain, and every unreliable region of the
    re-run touches one of the old ones (within :data:`REPAIR_BLEND` px): no
    failure elsewhere.  A pair without unreliable regions is returned
    unchanged (no cost).

    Parameters
    ----------
    res : CoarseToFineResult
        The estimate, with its confidence.
    hypotheses : dict
        name -> callable ``(box) -> Flow``: the candidate estimate of the crop
        ``box`` (a pair of slices: the regions' bounding box padded by
        :data:`REPAIR_PAD` px or 4× the largest displacement, or the whole
        image when that box is more than half of it), computed only when a
        region needs it.
    rerun : callable or dict
        ``rerun(initial, levels) -> CoarseToFineResult``: the same method,
        started from the midpoint state ``initial`` on ``levels`` levels; or
        name -> such a callable: each is run and the one with the highest mean
        confidence over the regions is the re-run (``info["repair"]["rerun"]``,
        the scores in ``["reruns"]``).
    mask : (H, W) bool, optional
        Fluid mask (regions are looked for in the fluid).
    midpoint : bool
        ``res`` and the hypotheses are midpoint fields (``backwarp=False``),
        not frame-1 fields.

    Returns
    -------
    CoarseToFineResult
        The repaired estimate (or ``res``); ``info["repair"]`` records the
        regions, each hypothesis' confidence there, the choices and whether
        the re-run was kept.
    """
    if res.confidence is None:
        return res
    bad = unreliable_mask(res.confidence, res.u, res.v, mask=mask)
    if not bad.any():
        return res
    lab, n = ndimage.label(bad)
    idx = np.arange(1, n + 1)
    own = ndimage.mean(res.confidence, lab, idx)
    record = {"regions": int(n), "confidence": [float(c) for c in own], "hypotheses": {},
              "chosen": [None] * n, "kept": False}
    box = _repair_box(bad, float(np.nanmax(np.hypot(res.u, res.v))))
    record["box"] = [[box[0].start, box[0].stop], [box[1].start, box[1].stop]]
    flows = {}
    for name, make in hypotheses.items():
        with warnings.catch_warnings():  # the candidates' own quality warnings
            warnings.simplefilter("ignore", RuntimeWarning)
            f = make(box)
        if "confidence" not in f.fields:
            continue
        # embedded in the image: the regions lie inside the box with their blend ramps
        g = {k: np.full(res.u.shape, np.nan) for k in ("u", "v", "confidence")}
        for k, a in (("u", f.u), ("v", f.v), ("confidence", f.fields["confidence"])):
            g[k][box] = a
        flows[name] = g
        record["hypotheses"][name] = [float(c) for c in
                                      ndimage.mean(g["confidence"], lab, idx)]
    u0, v0 = np.array(res.u), np.array(res.v)
    weight_total = np.zeros(res.u.shape)
    for k in range(n):
        best, conf = None, own[k] + REPAIR_MARGIN
        for name, c in record["hypotheses"].items():
            if c[k] > conf:
                best, conf = name, c[k]
        if best is None:
            continue
        record["chosen"][k] = best
        d = ndimage.distance_transform_edt(lab != k + 1)
        wgt = np.clip(1.0 - d / REPAIR_BLEND, 0.0, 1.0)
        wgt = np.minimum(wgt, 1.0 - weight_total)  # regions closer than the ramp: no overlap
        sel = wgt > 0
        u0[sel] += wgt[sel] * (flows[best]["u"][sel] - res.u[sel])
        v0[sel] += wgt[sel] * (flows[best]["v"][sel] - res.v[sel])
        weight_total += wgt
    if not any(record["chosen"]):
        res.info["repair"] = record
        return res
    um, vm = (u0, v0) if midpoint else midpoint_from_frame1(u0, v0)
    levels = min(REPAIR_LEVELS, int(res.info["levels"]))
    reruns = rerun if isinstance(rerun, dict) else {"rerun": rerun}
    new, scores = None, {}
    for name, fn in reruns.items():
        r = fn({"u": um, "v": vm}, levels)
        scores[name] = float(r.confidence[bad].mean()) if r.confidence is not None else -1.0
        if new is None or scores[name] > scores[record["rerun"]]:
            new, record["rerun"] = r, name
    if len(reruns) > 1:
        record["reruns"] = scores
    fluid = np.ones(bad.shape, bool) if mask is None else np.asarray(mask, bool)
    before, before_all = float(res.confidence[bad].mean()), float(res.confidence[fluid].mean())
    after, after_all = ((float(new.confidence[bad].mean()), float(new.confidence[fluid].mean()))
                        if new.confidence is not None else (-1.0, -1.0))
    # kept if the regions gained and the image as a whole did not lose: a re-run that buys
    # a little confidence in the regions with errors elsewhere is not a repair.  Re-solving
    # the finest levels also moves the rest of the image's confidence by a few 0.01 %,
    # which must not veto a real repair: a re-run whose regions gained at least the
    # candidates' margin is kept if the rest of the fluid lost less than a tenth of that
    # gain and no unreliable region appeared away from the old ones
    gain = after - before
    rest = fluid & ~bad
    rest_loss = (float(res.confidence[rest].mean() - new.confidence[rest].mean())
                 if new.confidence is not None and rest.any() else 0.0)
    spread = False
    if new.confidence is not None:
        lab_new, n_new = ndimage.label(unreliable_mask(new.confidence, new.u, new.v,
                                                       mask=mask))
        near = ndimage.binary_dilation(bad, iterations=int(REPAIR_BLEND))
        spread = n_new > np.unique(lab_new[near & (lab_new > 0)]).size
    kept = gain > 0 and (after_all >= before_all
                         or (gain >= REPAIR_MARGIN and rest_loss < REPAIR_REST * gain
                             and not spread))
    record.update(confidence_before=before, confidence_after=after,
                  mean_confidence_before=before_all, mean_confidence_after=after_all,
                  rest_confidence_loss=rest_loss, new_regions=spread, kept=kept,
                  levels=levels)
    if not kept:
        res.info["repair"] = record
        return res
    # the re-run's result with the whole run's record: the full pyramid's depth and
    # measured displacement, the steps of both runs
    new.info = dict(new.info, levels=res.info["levels"],
                    measured_displacement=res.info.get("measured_displacement"),
                    **summarise_steps(res.info["steps"] + new.info["steps"]), repair=record)
    return new


def _repair_box(bad: np.ndarray, dmax: float) -> tuple[slice, slice]:
    """Bounding box of ``bad`` padded by max(REPAIR_PAD, 4 dmax); the image if that is most."""
    h, w = bad.shape
    rows, cols = np.nonzero(bad.any(axis=1))[0], np.nonzero(bad.any(axis=0))[0]
    pad = int(np.ceil(max(REPAIR_PAD,
                          REPAIR_PAD_DISPLACEMENT * dmax if np.isfinite(dmax) else 0.0)))
    box = (slice(max(0, rows[0] - pad), min(h, rows[-1] + 1 + pad)),
           slice(max(0, cols[0] - pad), min(w, cols[-1] + 1 + pad)))
    if (box[0].stop - box[0].start) * (box[1].stop - box[1].start) > 0.5 * h * w:
        return slice(0, h), slice(0, w)
    return box
