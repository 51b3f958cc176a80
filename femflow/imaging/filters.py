"""Image filters: derivative-of-Gaussian gradients, Gaussian smoothing, scale space.

Thesis §4.1.4 (METHODS.md §1): spatial derivatives are computed with
derivative-of-Gaussian FIR filters of size five.  Where the filter mask hangs
over the image border the image is

* *mirrored at its edge pixel* for smoothing (``… c b | a b c …``,
  :func:`scipy.ndimage.correlate1d` ``mode='mirror'``), and
* *reflected and inverted* for derivatives: the continuation is the point
  reflection through the edge pixel, ``I(-k) = 2 I(0) - I(k)``.  A linear
  ramp therefore continues as the same ramp, so its derivative is exact up to
  the border, and a constant image has zero derivative everywhere.

Scale space ("R+S", §4.1.3): at each pyramid level the images are
pre-filtered with Gaussian low-pass filters whose cut-off frequencies run
from π/2 to π (:func:`scale_space_cutoffs`, :func:`prefilter`).

Axes: ``x`` = column, ``y`` = row pointing down; ``Ix = ∂I/∂x`` (along
columns, axis 1), ``Iy = ∂I/∂y`` (along rows, axis 0).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .._validate import as_image, check_positive

__all__ = ["smooth", "gradient", "scale_space_cutoffs", "prefilter", "derivative_taps",
           "smoothing_taps", "sigma_for_cutoff", "prefilter_taps", "local_contrast",
           "contrast_scale"]

#: Half-width of the size-5 FIR filters of §4.1.4.
_RADIUS = 2


def smoothing_taps(sigma: float = 1.0, radius: int = _RADIUS) -> np.ndarray:
    """Sampled, normalised Gaussian taps ``g_j ∝ exp(-j²/2σ²)``, ``j = -radius … radius``.

    Returns
    -------
    (2 radius + 1,) ndarray summing to 1.
    """
    j = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (j / sigma) ** 2)
    return g / g.sum()


def derivative_taps(sigma: float = 1.0, radius: int = _RADIUS) -> np.ndarray:
    """Derivative-of-Gaussian correlation taps ``d_j ∝ j exp(-j²/2σ²)``.

    Normalised so that ``Σ_j j d_j = 1``: correlating a linear ramp ``x``
    with them returns exactly 1 (``out[k] = Σ_j d_j I[k + j]``).

    Returns
    -------
    (2 radius + 1,) ndarray, antisymmetric.
    """
    j = np.arange(-radius, radius + 1, dtype=np.float64)
    d = j * np.exp(-0.5 * (j / sigma) ** 2)
    return d / np.sum(j * d)


def smooth(image, sigma: float) -> np.ndarray:
    """Separable Gaussian smoothing with mirror-at-edge-pixel borders.

    Parameters
    ----------
    image : (H, W) array
        Gray values I.
    sigma : float
        Standard deviation in pixels (≥ 0; 0 returns a copy).

    Returns
    -------
    (H, W) float64
        Smoothed image; constants are preserved exactly (weights sum to 1).
    """
    a = as_image(image, allow_constant=True)
    s = check_positive(sigma, "sigma", allow_zero=True)
    if s == 0:
        return a.copy()
    return ndimage.gaussian_filter(a, s, mode="mirror", truncate=4.0)


def _pad_odd(a: np.ndarray, r: int, axis: int) -> np.ndarray:
    """Pad by ``r`` along ``axis`` with the point reflection ``2 I(edge) - I(mirror)``."""
    n = a.shape[axis]
    if n <= r:
        raise ValueError(f"image has only {n} pixels along axis {axis}; the derivative filter "
                         f"needs at least {r + 1}")
    mirrored = np.pad(a, [(r, r) if ax == axis else (0, 0) for ax in range(a.ndim)],
                      mode="reflect")
    first = np.take(a, [0], axis=axis)
    last = np.take(a, [n - 1], axis=axis)
    lo = 2.0 * first - np.take(mirrored, np.arange(r), axis=axis)
    hi = 2.0 * last - np.take(mirrored, np.arange(n + r, n + 2 * r), axis=axis)
    return np.concatenate([lo, a, hi], axis=axis)


def _derivative_1d(a: np.ndarray, axis: int, taps: np.ndarray) -> np.ndarray:
    r = (taps.size - 1) // 2
    p = _pad_odd(a, r, axis)
    out = ndimage.correlate1d(p, taps, axis=axis, mode="nearest")
    sl = [slice(None)] * a.ndim
    sl[axis] = slice(r, r + a.shape[axis])
    return out[tuple(sl)]


def gradient(image, *, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Spatial derivatives ``(Ix, Iy)`` with 5-tap derivative-of-Gaussian filters (§4.1.4).

    ``Ix`` = derivative taps along columns (x) times Gaussian taps along rows;
    ``Iy`` likewise with the axes swapped (the separable 2-D
    derivative-of-Gaussian ``∂G/∂x``).  Derivative borders: reflect and invert
    (point reflection through the edge pixel); smoothing borders: mirror at
    the edge pixel.

    Parameters
    ----------
    image : (H, W) array
        Gray values I.
    sigma : float, keyword-only
        Standard deviation of the Gaussian in pixels (default 1.0; the
        filters always have 5 taps).

    Returns
    -------
    Ix, Iy : (H, W) float64
        ``∂I/∂x`` (along columns) and ``∂I/∂y`` (along rows, y down).  Exact
        for linear ramps everywhere, zero for constants.
    """
    a = as_image(image, allow_constant=True)
    s = check_positive(sigma, "sigma")
    d = derivative_taps(s)
    g = smoothing_taps(s)
    ix = _derivative_1d(a, 1, d)
    ix = ndimage.correlate1d(ix, g, axis=0, mode="mirror")
    iy = _derivative_1d(a, 0, d)
    iy = ndimage.correlate1d(iy, g, axis=1, mode="mirror")
    return ix, iy


def scale_space_cutoffs(n: int = 9) -> np.ndarray:
    """Cut-off frequencies of the scale-space pre-filters, π/2 … π in ``n`` steps (§4.1.3).

    ``n = 9`` gives steps of π/16 (the thesis setting), ``n = 5`` gives
    π/2, 5π/8, 3π/4, 7π/8, π; ``n = 1`` gives ``[π]`` (no pre-filtering).

    Returns
    -------
    (n,) float64, increasing (coarse-to-fine order).
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer number of scale-space steps, got {n!r}")
    if n == 1:
        return np.array([math.pi])
    return np.linspace(math.pi / 2, math.pi, int(n))


def sigma_for_cutoff(cutoff: float) -> float:
    """Gaussian σ (px) whose frequency response ``exp(-σ²ω²/2)`` is 1/2 at ``ω = cutoff``.

    ``σ(ω_c) = sqrt(2 ln 2) / ω_c``.  The half-amplitude definition matches
    the pyramid's anti-aliasing filter [1/4 1/2 1/4] (response
    ``cos²(ω/2)``, 1/2 at π/2), which is why cut-offs below π/2 are never
    needed (thesis §4.1.3).  Returns 0 for ``cutoff ≥ π`` (no filtering).
    """
    c = check_positive(cutoff, "cutoff")
    if c >= math.pi:
        return 0.0
    return math.sqrt(2.0 * math.log(2.0)) / c


def prefilter_taps(cutoff: float) -> np.ndarray:
    """Taps of the scale-space pre-filter: inverse DTFT of ``exp(-σ²ω²/2)`` on [-π, π].

    ``h_n = (1/π) ∫_0^π exp(-σ²ω²/2) cos(nω) dω`` with ``σ = sigma_for_cutoff(cutoff)``,
    truncated to ``|n| ≤ max(4, ⌈4σ⌉)`` and normalised to sum 1 (thesis §4.1.3:
    "an inverse Fourier transform yields the filter coefficients").  Unlike
    a sampled Gaussian, its frequency response is 1/2 at the cut-off also
    for the small σ (< 0.75 px) of the fine scale-space steps.

    Returns
    -------
    (2R + 1,) float64, symmetric; ``[1.0]`` for ``cutoff ≥ π``.
    """
    sig = sigma_for_cutoff(cutoff)
    if sig == 0.0:
        return np.ones(1)
    r = max(4, int(math.ceil(4.0 * sig)))
    w = np.linspace(0.0, math.pi, 4097)
    n = np.arange(-r, r + 1, dtype=np.float64)
    resp = np.exp(-0.5 * (sig * w) ** 2)
    h = np.trapezoid(resp[None, :] * np.cos(np.outer(n, w)), w, axis=1) / math.pi
    return h / h.sum()


def prefilter(image, cutoff: float) -> np.ndarray:
    """Scale-space Gaussian low-pass with cut-off frequency ``cutoff`` (rad/px), mirror borders.

    The separable filter :func:`prefilter_taps` has the response
    ``exp(-σ²ω²/2)`` with σ from :func:`sigma_for_cutoff`, i.e. 1/2 at the
    cut-off: π/2 → σ = 0.750 px, 3π/4 → 0.500 px, 7π/8 → 0.428 px.
    ``cutoff ≥ π`` means no filtering and returns a copy.  Constants are
    preserved exactly.

    Parameters
    ----------
    image : (H, W) array
    cutoff : float
        Cut-off frequency ω_c in radians per pixel, > 0.

    Returns
    -------
    (H, W) float64
    """
    a = as_image(image, allow_constant=True)
    h = prefilter_taps(cutoff)
    if h.size == 1:
        return a.copy()
    out = ndimage.correlate1d(a, h, axis=0, mode="mirror")
    return ndimage.correlate1d(out, h, axis=1, mode="mirror")


#: floor of the local standard deviation, as a fraction of the image's global one
CONTRAST_FLOOR = 0.1


def contrast_scale(*images: np.ndarray, sigma: float) -> float:
    """RMS of the high-passed images ``I − G_σ * I`` (one common scale for a pair)."""
    sigma = check_positive(sigma, "sigma")
    ms = [np.mean((a - ndimage.gaussian_filter(a, sigma, mode="mirror")) ** 2) for a in images]
    return float(np.sqrt(np.mean(ms)))


def local_contrast(image, sigma: float = 8.0, *, scale: float | None = None,
                   floor: float = CONTRAST_FLOOR) -> np.ndarray:
    """Local contrast normalisation: ``(I − G_σ*I) / sqrt(G_σ*(I − G_σ*I)² + (floor·s)²) · s``.

    Removes smooth additive illumination (the local mean) and smooth
    multiplicative changes (the local standard deviation) — uneven light
    sheets, a brighter second laser pulse, reflections fading over tens of
    pixels — as correlation PIV's normalised correlation does implicitly.
    The result is scaled back by ``s`` (by default the RMS of the
    high-passed image, :func:`contrast_scale`; pass one common ``s`` for
    both frames of a pair), so gray-value differences keep their size and a
    regularisation weight means the same as on the raw image.  The floor
    keeps featureless regions (seeding holes, bodies) at low contrast
    instead of amplifying their noise.

    Parameters
    ----------
    image : (H, W) float
    sigma : float
        Gaussian window σ (px) of the local mean and standard deviation.
    scale : float, optional
        Output scale ``s``; default: the image's own high-pass RMS.
    floor : float
        Floor of the local standard deviation as a fraction of ``s``.

    Returns
    -------
    (H, W) float
    """
    a = as_image(image, allow_constant=True)
    sigma = check_positive(sigma, "sigma")
    high = a - ndimage.gaussian_filter(a, sigma, mode="mirror")
    s = float(np.sqrt(np.mean(high ** 2))) if scale is None else float(scale)
    if s <= 0:
        return high
    local = ndimage.gaussian_filter(high * high, sigma, mode="mirror")
    return high * (s / np.sqrt(local + (floor * s) ** 2))
