"""Cross-correlation PIV baseline (thesis §2.2.1, METHODS.md §2).

Interrogation windows of both frames are cross-correlated by FFT (the
correlation theorem); the highest peak of the normalised correlation map
``φ(k) = Σ_x a'(x) b'(x + k) / (N σ_a σ_b)`` (``a' = a − ā``, N pixels per
window) gives the integer shift, a three-point fit in x and y the sub-pixel
part:

- centroid   ``x₀ = i + (φ₊ − φ₋) / (φ₋ + φ₀ + φ₊)``
- parabolic  ``x₀ = i + (φ₋ − φ₊) / (2φ₋ − 4φ₀ + 2φ₊)``
- Gaussian   ``x₀ = i + (ln φ₋ − ln φ₊) / (2 ln φ₋ − 4 ln φ₀ + 2 ln φ₊)``

(the Gaussian fit falls back to the parabolic one where a neighbour is ≤ 0).
Multi-pass: the first pass measures with the largest windows; every later
pass interpolates the previous (validated) vector grid to a predictor and
either *deforms* both frames by it (first-order window deformation,
symmetric: ``I₁(x − d/2)``, ``I₂(x + d/2)``) or *offsets* the frame-2
window by the rounded predictor (discrete window offset); the correlation
then measures only the residual.  Each pass is validated by the normalised
median test (Westerweel & Scarano 2005) — the residual of a vector against
the median of its 8 neighbours, divided by the median neighbour residual
plus ε — and outliers are replaced by the mean of their valid neighbours.

All windows of a pass are processed at once: a strided (ny, nx, n, n)
stack, one batched ``scipy.fft.rfft2`` with ``workers``, vectorised peak
search and fits; no Python loop over windows.

Sign convention: the same as every femflow method (x = column, y = row
pointing down, u along x, v along y, px/frame).  Vectors measured with
symmetric deformation belong to the trajectory midpoint; the dense ``u, v``
are moved to the frame-1 pixel centres (fixed point ``d(x) = d_mid(x + d/2)``).

The vector grid is kept in ``flow.info["vectors"]`` = dict(x, y, u, v, s2n,
valid, masked) with (ny, nx) arrays; ``valid`` is False for vectors that
were replaced (outliers, untextured or masked windows), ``masked`` marks
windows with too little fluid.
"""

from __future__ import annotations

import logging
import numbers
import time
import warnings

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import fft as sfft
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

from ..flow import Flow
from .quality import confidence_map, quality

__all__ = [
    "estimate",
    "window_grid",
    "extract_windows",
    "correlate_windows",
    "find_peaks",
    "normalized_median_test",
    "replace_outliers",
    "grid_to_pixels",
    "midpoint_to_frame1",
    "PEAK_FITS",
    "S2N_METHODS",
]

log = logging.getLogger(__name__)

#: sub-pixel peak estimators
PEAK_FITS = ("gaussian", "parabolic", "centroid")
#: signal-to-noise definitions: first/second peak, first peak/mean |φ|
S2N_METHODS = ("peak2peak", "peak2mean")

_TINY = 1e-12


# --------------------------------------------------------------------------- checks
def _as_int_tuple(value, name: str) -> tuple[int, ...]:
    if isinstance(value, (numbers.Integral, np.integer)) and not isinstance(value, bool):
        return (int(value),)
    try:
        vals = tuple(value)
    except TypeError:
        raise TypeError(f"{name} must be an int or a sequence of ints, got {value!r}") from None
    if not vals:
        raise ValueError(f"{name} is empty; give at least one value, e.g. {name}=(32,)")
    out = []
    for x in vals:
        if isinstance(x, bool) or not isinstance(x, (numbers.Integral, np.integer)):
            if isinstance(x, numbers.Real) and float(x).is_integer():
                x = int(x)
            else:
                raise TypeError(f"{name} must contain integers (pixels), got {x!r}")
        out.append(int(x))
    return tuple(out)


def _check_windows(window_sizes, overlaps, shape) -> tuple[tuple[int, ...], tuple[int, ...]]:
    ws = _as_int_tuple(window_sizes, "window_sizes")
    if overlaps is None:
        ov = tuple(w // 2 for w in ws)
    else:
        ov = _as_int_tuple(overlaps, "overlaps")
        if len(ov) == 1 and len(ws) > 1:
            ov = ov * len(ws)
        if len(ov) != len(ws):
            raise ValueError(f"overlaps {ov} must have one entry per window size {ws} "
                             "(or a single value for all passes)")
    h, w = shape
    for n, o in zip(ws, ov, strict=True):
        if n < 4:
            raise ValueError(f"window size {n} px is too small; use at least 4 px (typically "
                             "16–64) so the three-point peak fit has neighbours")
        if n > min(h, w):
            raise ValueError(f"window size {n} px is larger than the image ({h}×{w} px); use "
                             f"window_sizes no larger than {min(h, w)}")
        if not 0 <= o < n:
            raise ValueError(f"overlap {o} px must satisfy 0 ≤ overlap < window size ({n} px); "
                             f"e.g. overlap={n // 2} for 50 %")
    return ws, ov


def _check_choice(value, name, choices):
    if not isinstance(value, str) or value.lower() not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value.lower()


# --------------------------------------------------------------------------- building blocks
def window_grid(shape: tuple[int, int], window: int, overlap: int, *, center: bool = True
                ) -> tuple[np.ndarray, np.ndarray]:
    """Top-left corners of the interrogation windows.

    Parameters
    ----------
    shape : (H, W)
        Image shape.
    window, overlap : int
        Window size n and overlap (px); the step is ``n − overlap``.
    center : bool, keyword-only
        Centre the grid in the image (equal margins); False starts at
        pixel 0 (OpenPIV's windef layout).

    Returns
    -------
    r0 : (ny,) int
        First row of each window row.
    c0 : (nx,) int
        First column of each window column.  Window centres are at
        ``r0 + (n − 1)/2``, ``c0 + (n − 1)/2``.
    """
    step = window - overlap
    out = []
    for size in shape:
        m = (size - window) // step + 1
        start = np.arange(m) * step
        if center:
            start = start + (size - (start[-1] + window)) // 2
        out.append(start.astype(np.intp))
    return out[0], out[1]


def extract_windows(image: np.ndarray, r0: np.ndarray, c0: np.ndarray, window: int
                    ) -> np.ndarray:
    """Stack of windows ``image[r0[i]:r0[i]+n, c0[j]:c0[j]+n]``.

    ``r0``/``c0`` are either 1-D (a regular grid, result (ny, nx, n, n)) or
    arrays of equal shape S holding one corner per window (result
    (*S, n, n)).  Corners must keep the window inside the image.
    """
    view = sliding_window_view(image, (window, window))
    if np.ndim(r0) == 1 and np.ndim(c0) == 1:
        return view[np.ix_(r0, c0)]
    return view[r0, c0]


def correlate_windows(wa: np.ndarray, wb: np.ndarray, *, weights: np.ndarray | None = None,
                      workers: int | None = -1) -> tuple[np.ndarray, np.ndarray]:
    """Normalised circular cross-correlation of window stacks by FFT.

    Parameters
    ----------
    wa, wb : (..., n, n) float
        Windows of frame 1 (a) and frame 2 (b).
    weights : (..., n, n) {0, 1} float, optional
        Fluid pixels (1); others are excluded from means, variances and
        products.
    workers : int, keyword-only
        Threads for :mod:`scipy.fft` (-1 = all cores).

    Returns
    -------
    corr : (..., n, n) float64
        ``φ(k)``, zero lag at index ``n // 2`` along both axes (fftshift);
        ``φ ∈ [−1, 1]``, 1 for identical windows.
    textured : (...) bool
        False where a window has no gray-value variance (φ set to 0).
    """
    n = wa.shape[-1]
    axes = (-2, -1)
    if weights is None:
        a = wa - wa.mean(axis=axes, keepdims=True)
        b = wb - wb.mean(axis=axes, keepdims=True)
        count = float(n * wa.shape[-2])
    else:
        count = weights.sum(axis=axes, keepdims=True)
        safe = np.maximum(count, 1.0)
        a = (wa - (wa * weights).sum(axis=axes, keepdims=True) / safe) * weights
        b = (wb - (wb * weights).sum(axis=axes, keepdims=True) / safe) * weights
    sa = np.sqrt((a * a).sum(axis=axes, keepdims=True))
    sb = np.sqrt((b * b).sum(axis=axes, keepdims=True))
    scale = sa * sb
    # an untextured window: variance below ~1e-6 of a [0, 1] gray-value range per pixel
    textured = (sa > 1e-6 * np.sqrt(count)) & (sb > 1e-6 * np.sqrt(count))
    # single precision FFTs: φ needs ~1e-6 relative accuracy, float32 gives 1e-7 at half the cost
    fa = sfft.rfft2(a.astype(np.float32), axes=axes, workers=workers)
    fb = sfft.rfft2(b.astype(np.float32), axes=axes, workers=workers)
    corr = sfft.irfft2(np.conj(fa) * fb, s=wa.shape[-2:], axes=axes, workers=workers)
    corr = sfft.fftshift(corr, axes=axes).astype(np.float64)
    corr = np.divide(corr, scale, out=np.zeros_like(corr), where=textured)
    return corr, textured[..., 0, 0]


def _subpixel(cm, c0, cp, method):
    """Three-point sub-pixel offset of a peak (values at −1, 0, +1)."""
    if method == "centroid":
        den = cm + c0 + cp
        off = np.divide(cp - cm, den, out=np.zeros_like(den), where=np.abs(den) > _TINY)
    else:
        den = 2.0 * cm - 4.0 * c0 + 2.0 * cp
        off = np.divide(cm - cp, den, out=np.zeros_like(den), where=np.abs(den) > _TINY)
        if method == "gaussian":
            pos = (cm > 0) & (c0 > 0) & (cp > 0)
            lm = np.log(np.where(pos, cm, 1.0))
            l0 = np.log(np.where(pos, c0, 1.0))
            lp = np.log(np.where(pos, cp, 1.0))
            den_g = 2.0 * lm - 4.0 * l0 + 2.0 * lp
            ok = pos & (np.abs(den_g) > _TINY)
            off_g = np.divide(lm - lp, den_g, out=np.zeros_like(den_g), where=ok)
            off = np.where(ok, off_g, off)
    # a genuine maximum has |offset| < 1; larger values come from degenerate maps
    return np.clip(off, -1.0, 1.0)


def find_peaks(corr: np.ndarray, *, peak_fit: str = "gaussian", s2n_method: str = "peak2peak",
               s2n_width: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Displacement and signal-to-noise ratio from correlation maps.

    Parameters
    ----------
    corr : (..., n, n) float
        Maps from :func:`correlate_windows` (zero lag at ``n // 2``).
    peak_fit : {"gaussian", "parabolic", "centroid"}, keyword-only
        Sub-pixel estimator, applied separately along y and x (neighbours
        wrap around, the map being periodic).
    s2n_method : {"peak2peak", "peak2mean"}, keyword-only
        ``φ₁/φ₂`` with φ₂ the highest value outside a (2w+1)² square
        around the first peak, or ``φ₁ / mean |φ|``.
    s2n_width : int, keyword-only
        Half-width w of the excluded square.

    Returns
    -------
    dy, dx : (...) float
        Displacement (rows, columns) in px.
    s2n : (...) float
        Signal-to-noise ratio (0 where φ₁ ≤ 0).
    peak : (...) float
        Height φ₁ of the first peak.
    """
    lead = corr.shape[:-2]
    ny_, nx_ = corr.shape[-2:]
    c = corr.reshape(-1, ny_, nx_)
    k = np.arange(c.shape[0])
    flat = c.reshape(c.shape[0], -1).argmax(axis=1)
    i, j = np.divmod(flat, nx_)
    c0 = c[k, i, j]
    dy = i - ny_ // 2 + _subpixel(c[k, (i - 1) % ny_, j], c0, c[k, (i + 1) % ny_, j], peak_fit)
    dx = j - nx_ // 2 + _subpixel(c[k, i, (j - 1) % nx_], c0, c[k, i, (j + 1) % nx_], peak_fit)
    if s2n_method == "peak2peak":
        off = np.arange(-s2n_width, s2n_width + 1)
        rr = (i[:, None, None] + off[None, :, None]) % ny_
        cc = (j[:, None, None] + off[None, None, :]) % nx_
        masked = c.copy()
        masked[k[:, None, None], rr, cc] = -np.inf
        second = masked.reshape(c.shape[0], -1).max(axis=1)
        second = np.maximum(second, 1e-3 * np.abs(c0) + _TINY)
        s2n = np.where(c0 > 0, c0 / second, 0.0)
    else:
        mean = np.abs(c).reshape(c.shape[0], -1).mean(axis=1)
        s2n = np.where(c0 > 0, c0 / np.maximum(mean, _TINY), 0.0)
    return (dy.reshape(lead), dx.reshape(lead), s2n.reshape(lead), c0.reshape(lead))


def _neighbours(f: np.ndarray) -> np.ndarray:
    """(ny, nx, 8) stack of the 8 neighbours of each grid point.

    Beyond the grid border the field is continued by linear extrapolation
    (odd reflection, ``f[−1] = 2 f[0] − f[1]``), so a border vector sees a
    neighbourhood consistent with a linear field instead of a one-sided one;
    extrapolated values that would involve the centre vector itself are NaN.
    NaN (invalid) vectors propagate into the values derived from them.
    """
    ny, nx = f.shape
    if ny >= 2 and nx >= 2:
        p = np.pad(f, 1, mode="reflect", reflect_type="odd")
    else:
        p = np.pad(f, 1, constant_values=np.nan)
    rows = np.arange(ny)[:, None]
    cols = np.arange(nx)[None, :]
    out = []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if not (di or dj):
                continue
            nb = p[1 + di:1 + di + ny, 1 + dj:1 + dj + nx].copy()
            rout = (rows + di < 0) | (rows + di >= ny)
            cout = (cols + dj < 0) | (cols + dj >= nx)
            nb[(rout | (di == 0)) & (cout | (dj == 0)) & (rout | cout)] = np.nan
            out.append(nb)
    return np.stack(out, axis=-1)


def normalized_median_test(u: np.ndarray, v: np.ndarray, *, threshold: float = 2.0,
                           epsilon: float = 0.1) -> np.ndarray:
    """Normalised median test (Westerweel & Scarano 2005, Exp. Fluids 39:1096).

    For each vector, with ``u_m`` the median of its 8 neighbours and
    ``r_m`` the median of the neighbour residuals ``|u_i − u_m|``, the
    normalised residual is ``r₀ = |u₀ − u_m| / (r_m + ε)``; a vector is an
    outlier when ``sqrt(r₀,u² + r₀,v²) > threshold`` (the paper's Eq. 2
    and its script).  Border vectors are tested against a linearly
    extrapolated neighbourhood (see ``_neighbours``), so that a uniform
    gradient is not flagged at the border of the grid.

    Parameters
    ----------
    u, v : (ny, nx) float
        Vector grid; NaN marks vectors that are already invalid (they are
        neither tested nor used as neighbours).
    threshold : float, keyword-only
        Typically 2.
    epsilon : float, keyword-only
        ε in px: the acceptable fluctuation level (0.1–0.2 px).

    Returns
    -------
    outlier : (ny, nx) bool
        True = outlier; vectors without any valid neighbour are not flagged.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods
        r2 = np.zeros(u.shape)
        for f in (u, v):
            nb = _neighbours(f)
            med = np.nanmedian(nb, axis=-1)
            rm = np.nanmedian(np.abs(nb - med[..., None]), axis=-1)
            r2 += ((f - med) / (rm + epsilon)) ** 2
    return np.isfinite(r2) & (np.sqrt(r2) > threshold)


def replace_outliers(u: np.ndarray, v: np.ndarray, invalid: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Replace invalid vectors by the mean of their valid neighbours.

    Repeated until every vector is filled (holes are filled from their rim
    inwards).

    Parameters
    ----------
    u, v : (ny, nx) float
        Vector grid.
    invalid : (ny, nx) bool
        Vectors to replace.

    Returns
    -------
    u, v : (ny, nx) float
        Filled copies.

    Raises
    ------
    ValueError
        if no vector is valid.
    """
    if invalid.all():
        raise ValueError("no valid vector left to interpolate from: every window was untextured, "
                         "masked or an outlier; check the images, the mask and the window sizes")
    u = np.where(invalid, np.nan, u)
    v = np.where(invalid, np.nan, v)
    todo = invalid.copy()
    while todo.any():
        nbu, nbv = _neighbours(u), _neighbours(v)
        good = np.isfinite(nbu)
        cnt = good.sum(axis=-1)
        fill = todo & (cnt > 0)
        su = np.where(good, nbu, 0.0).sum(axis=-1)
        sv = np.where(good, nbv, 0.0).sum(axis=-1)
        u[fill] = su[fill] / cnt[fill]
        v[fill] = sv[fill] / cnt[fill]
        todo &= ~fill
    return u, v


def grid_to_pixels(xc: np.ndarray, yc: np.ndarray, f: np.ndarray, cols: np.ndarray,
                   rows: np.ndarray, *, order: int = 3) -> np.ndarray:
    """Interpolate a vector-grid component to other positions (tensor grid).

    Bicubic interpolating spline through the (ny, nx) values at window
    centres ``yc`` (rows) × ``xc`` (columns).  Positions up to one grid
    spacing outside the outermost centres (the outer halves of the edge
    windows) use the spline's boundary polynomial, so linear fields stay
    exact there; farther positions take the value at that limit.

    Returns
    -------
    (len(rows), len(cols)) float64
    """
    xc = np.asarray(xc, float)
    yc = np.asarray(yc, float)
    f = np.asarray(f, float)
    if len(yc) == 1:
        yc, f = np.array([yc[0] - 0.5, yc[0] + 0.5]), np.repeat(f, 2, axis=0)
    if len(xc) == 1:
        xc, f = np.array([xc[0] - 0.5, xc[0] + 0.5]), np.repeat(f, 2, axis=1)
    ky = min(order, len(yc) - 1)
    kx = min(order, len(xc) - 1)
    spl = RectBivariateSpline(yc, xc, f, kx=ky, ky=kx, s=0)
    dy = yc[1] - yc[0]
    dx = xc[1] - xc[0]
    return spl(np.clip(rows, yc[0] - dy, yc[-1] + dy), np.clip(cols, xc[0] - dx, xc[-1] + dx))


def _sample(coef: np.ndarray, rows: np.ndarray, cols: np.ndarray, order: int) -> np.ndarray:
    return ndimage.map_coordinates(coef, [rows, cols], order=order, mode="nearest",
                                   prefilter=False)


def midpoint_to_frame1(um: np.ndarray, vm: np.ndarray, *, iterations: int = 4,
                       step: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Move a dense midpoint field to the frame-1 pixel centres.

    A vector measured with symmetric deformation at x belongs to the
    trajectory that starts at ``x − d/2``; the frame-1 field solves the
    fixed point ``d(x) = d_mid(x + d(x)/2)`` (bilinear sampling of the
    (H, W) midpoint field ``um, vm``; ``iterations`` steps, each contracting
    by ≈ |∇d|/2).  The smooth correction ``d − d_mid`` is computed on every
    ``step``-th pixel and interpolated bilinearly to all pixels (the vector
    spacing of PIV is ≥ 4 px, so this loses nothing).
    """
    h, w = um.shape
    rows = np.unique(np.r_[np.arange(0, h, step), h - 1]).astype(np.float64)
    cols = np.unique(np.r_[np.arange(0, w, step), w - 1]).astype(np.float64)
    yy, xx = np.meshgrid(rows, cols, indexing="ij")
    u0 = um[np.ix_(rows.astype(int), cols.astype(int))]
    v0 = vm[np.ix_(rows.astype(int), cols.astype(int))]
    u, v = u0.copy(), v0.copy()
    for _ in range(iterations):
        coords = [yy + 0.5 * v, xx + 0.5 * u]
        u = ndimage.map_coordinates(um, coords, order=1, mode="nearest")
        v = ndimage.map_coordinates(vm, coords, order=1, mode="nearest")
    ar, ac = np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64)
    du = RectBivariateSpline(rows, cols, u - u0, kx=1, ky=1, s=0)(ar, ac)
    dv = RectBivariateSpline(rows, cols, v - v0, kx=1, ky=1, s=0)(ar, ac)
    return um + du, vm + dv


# --------------------------------------------------------------------------- estimator
def estimate(im1: np.ndarray, im2: np.ndarray, *, mask: np.ndarray | None = None,
             window_sizes=(64, 32, 16), overlaps=None, deformation: bool = True,
             peak_fit: str = "gaussian", validation: bool = True,
             median_threshold: float = 2.0, median_epsilon: float = 0.1,
             s2n_method: str = "peak2peak", s2n_threshold: float | None = None,
             s2n_width: int = 2, min_fluid_fraction: float = 0.5,
             interpolation_order: int = 3, center: bool = True,
             workers: int | None = -1) -> Flow:
    """Multi-pass FFT cross-correlation PIV (thesis §2.2.1).

    Parameters
    ----------
    im1, im2 : (H, W) float
        Frames I₁, I₂ (scaled to [0, 1] by :func:`femflow.estimate`).
    mask : (H, W) bool, optional
        True = fluid.  Non-fluid pixels are excluded from the correlation;
        windows with less than ``min_fluid_fraction`` fluid are flagged
        (``valid = masked = False/True``) and filled by interpolation.
    window_sizes : int or sequence of int
        Window size n per pass (px), e.g. ``(64, 32, 16)``; any size ≥ 4
        works (powers of two are fastest).  One entry = single pass.
    overlaps : int or sequence of int, optional
        Overlap per pass (px), ``0 ≤ overlap < n``; default 50 %.
    deformation : bool
        Later passes deform both frames symmetrically by the interpolated
        predictor (first-order window deformation) if True, else shift the
        frame-2 window by the rounded predictor (window offset).
    peak_fit : {"gaussian", "parabolic", "centroid"}
        Sub-pixel peak estimator.
    validation : bool
        Apply the normalised median test after every pass.
    median_threshold, median_epsilon : float
        Threshold (2) and ε (px, 0.1) of the normalised median test.
    s2n_method : {"peak2peak", "peak2mean"}
        Signal-to-noise ratio definition.
    s2n_threshold : float, optional
        Also reject vectors with ``s2n < s2n_threshold`` (off by default).
    s2n_width : int
        Half-width of the square around the first peak excluded when
        searching the second peak.
    min_fluid_fraction : float
        Minimum fraction of fluid pixels (``mask``) for a valid window.
    interpolation_order : int
        Spline order of the image deformation (1–5; 3 = bicubic B-spline).
    center : bool
        Centre the window grid in the image (False = start at pixel 0).
    workers : int
        Threads for scipy.fft.

    Returns
    -------
    femflow.Flow
        Dense ``u, v`` (H, W) on the frame-1 grid, interpolated from the
        vector grid; ``fields["s2n"]``; ``info["vectors"]`` = dict(x, y, u,
        v, s2n, valid, masked) of (ny, nx) arrays at the window centres of
        the last pass; ``info["passes"]`` per-pass statistics.
    """
    t_start = time.perf_counter()
    im1 = np.asarray(im1, dtype=np.float64)
    im2 = np.asarray(im2, dtype=np.float64)
    if im1.ndim != 2 or im1.shape != im2.shape:
        raise ValueError(f"im1 and im2 must be 2-D of equal shape, got {im1.shape}, {im2.shape}")
    shape = im1.shape
    ws_list, ov_list = _check_windows(window_sizes, overlaps, shape)
    peak_fit = _check_choice(peak_fit, "peak_fit", PEAK_FITS)
    s2n_method = _check_choice(s2n_method, "s2n_method", S2N_METHODS)
    if isinstance(interpolation_order, bool) or interpolation_order not in (1, 2, 3, 4, 5):
        raise ValueError(f"interpolation_order must be 1..5, got {interpolation_order!r}")
    if not (0.0 < float(min_fluid_fraction) <= 1.0):
        raise ValueError(f"min_fluid_fraction must lie in (0, 1], got {min_fluid_fraction!r}")
    if median_threshold <= 0 or median_epsilon < 0:
        raise ValueError("median_threshold must be > 0 and median_epsilon ≥ 0, got "
                         f"{median_threshold!r}, {median_epsilon!r}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != shape:
            raise ValueError(f"mask has shape {mask.shape}, the images have {shape}")
        if not mask.any():
            raise ValueError("mask excludes every pixel: nothing left to correlate")
    weights_img = None if mask is None else mask.astype(np.float64)

    h, w = shape
    rows_all = np.arange(h, dtype=np.float64)
    cols_all = np.arange(w, dtype=np.float64)
    order = int(interpolation_order)
    coef1 = coef2 = None
    passes: list[dict] = []
    warn: list[str] = []
    prev = None  # (xc, yc, u, v) of the previous pass
    midpoint = False
    for k, (n, ov) in enumerate(zip(ws_list, ov_list, strict=True)):
        tp = time.perf_counter()
        r0, c0 = window_grid(shape, n, ov, center=center)
        yc = r0 + 0.5 * (n - 1)
        xc = c0 + 0.5 * (n - 1)
        ny, nx = len(r0), len(c0)
        up = np.zeros((ny, nx))
        vp = np.zeros((ny, nx))
        if prev is None:
            wa = extract_windows(im1, r0, c0, n)
            wb = extract_windows(im2, r0, c0, n)
            wts = None if weights_img is None else extract_windows(weights_img, r0, c0, n)
            midpoint = False
        elif deformation:
            if coef1 is None:
                coef1 = ndimage.spline_filter(im1, order=order, mode="nearest") \
                    if order > 1 else im1
                coef2 = ndimage.spline_filter(im2, order=order, mode="nearest") \
                    if order > 1 else im2
            pu = grid_to_pixels(prev[0], prev[1], prev[2], cols_all, rows_all)
            pv = grid_to_pixels(prev[0], prev[1], prev[3], cols_all, rows_all)
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
            a_def = _sample(coef1, yy - 0.5 * pv, xx - 0.5 * pu, order)
            b_def = _sample(coef2, yy + 0.5 * pv, xx + 0.5 * pu, order)
            up = grid_to_pixels(prev[0], prev[1], prev[2], xc, yc)
            vp = grid_to_pixels(prev[0], prev[1], prev[3], xc, yc)
            wa = extract_windows(a_def, r0, c0, n)
            wb = extract_windows(b_def, r0, c0, n)
            wts = None if weights_img is None else extract_windows(weights_img, r0, c0, n)
            midpoint = True
        else:  # discrete window offset of the frame-2 window
            pu = grid_to_pixels(prev[0], prev[1], prev[2], xc, yc)
            pv = grid_to_pixels(prev[0], prev[1], prev[3], xc, yc)
            R0 = np.broadcast_to(r0[:, None], (ny, nx))
            C0 = np.broadcast_to(c0[None, :], (ny, nx))
            rb = np.clip(R0 + np.rint(pv).astype(np.intp), 0, h - n)
            cb = np.clip(C0 + np.rint(pu).astype(np.intp), 0, w - n)
            up = (cb - C0).astype(np.float64)
            vp = (rb - R0).astype(np.float64)
            wa = extract_windows(im1, r0, c0, n)
            wb = extract_windows(im2, rb, cb, n)
            wts = None
            if weights_img is not None:
                wts = extract_windows(weights_img, r0, c0, n) * extract_windows(
                    weights_img, rb, cb, n)
            midpoint = False
        corr, textured = correlate_windows(wa, wb, weights=wts, workers=workers)
        dy, dx, s2n, _peak = find_peaks(corr, peak_fit=peak_fit, s2n_method=s2n_method,
                                        s2n_width=s2n_width)
        u = up + dx
        v = vp + dy
        masked = np.zeros((ny, nx), bool)
        if wts is not None:
            masked = wts.mean(axis=(-2, -1)) < min_fluid_fraction
        bad = ~textured | masked
        if s2n_threshold is not None:
            bad |= s2n < s2n_threshold
        outlier = np.zeros((ny, nx), bool)
        if validation:
            outlier = normalized_median_test(np.where(bad, np.nan, u), np.where(bad, np.nan, v),
                                             threshold=median_threshold, epsilon=median_epsilon)
        invalid = bad | outlier
        if invalid.all():
            raise ValueError(
                f"pass {k + 1} (window {n} px): no valid vector — every window is untextured, "
                "masked or an outlier; check the images (empty/constant regions?), the mask "
                "and the window sizes")
        if invalid.any():
            u, v = replace_outliers(u, v, invalid)
        n_untextured = int((~textured & ~masked).sum())
        if n_untextured:
            warn.append(f"pass {k + 1}: {n_untextured} windows without texture were replaced")
        passes.append(dict(window=n, overlap=ov, grid=(ny, nx), n_vectors=ny * nx,
                           n_outliers=int(outlier.sum()), n_untextured=n_untextured,
                           n_masked=int(masked.sum()), n_replaced=int(invalid.sum()),
                           time=time.perf_counter() - tp))
        log.debug("pass %d: window %d, %dx%d vectors, %d replaced", k + 1, n, ny, nx,
                  int(invalid.sum()))
        prev = (xc, yc, u, v)
    xc, yc, u, v = prev
    frac = passes[-1]["n_replaced"] / passes[-1]["n_vectors"]
    if frac > 0.2:
        warn.append(f"{100 * frac:.0f} % of the final vectors were replaced; the result is "
                    "mostly interpolated (larger windows or more passes may help)")

    ud = grid_to_pixels(xc, yc, u, cols_all, rows_all)
    vd = grid_to_pixels(xc, yc, v, cols_all, rows_all)
    if midpoint:
        ud, vd = midpoint_to_frame1(ud, vd)
    # the same confidence map and plausibility figures as the variational methods; a
    # window resolves shifts up to about half its size
    conf = confidence_map(im1, im2, ud, vd, mask=mask)
    qual, qwarn = quality(ud, vd, conf, mask=mask, reach=0.5 * max(ws_list))
    warn.extend(qwarn)
    for msg in warn:
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    s2n_d = grid_to_pixels(xc, yc, s2n, cols_all, rows_all, order=1)
    X, Y = np.meshgrid(xc, yc)
    vectors = dict(x=X, y=Y, u=u, v=v, s2n=s2n, valid=~invalid, masked=masked,
                   time_reference="midpoint" if midpoint else "frame1")
    options = dict(window_sizes=ws_list, overlaps=ov_list, deformation=bool(deformation),
                   peak_fit=peak_fit, validation=bool(validation),
                   median_threshold=float(median_threshold),
                   median_epsilon=float(median_epsilon), s2n_method=s2n_method,
                   s2n_threshold=s2n_threshold, s2n_width=int(s2n_width),
                   min_fluid_fraction=float(min_fluid_fraction), interpolation_order=order,
                   center=bool(center))
    info = dict(method="cross-correlation", options=options, vectors=vectors, passes=passes,
                warnings=warn, converged=True, quality=qual,
                timings={"correlation": time.perf_counter() - t_start})
    return Flow(u=ud, v=vd, fields={"s2n": s2n_d, "confidence": conf}, info=info, mask=mask)
