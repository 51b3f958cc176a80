"""Image warping and the mask of undefined pixels Ω₀ (thesis §4.1.2–4.1.3).

``warp(I, dx, dy)[r, c] = I(y = r + dy, x = c + dx)`` sampled with a spline
of order 2 by default (the thesis' second-order interpolation;
:func:`scipy.ndimage.map_coordinates` with spline prefilter).  Samples that
fall outside the image rectangle ``[0, W-1] × [0, H-1]`` are *undefined*;
they form Ω₀ and are returned as ``valid = False`` (their values are the
nearest-border extrapolation and must not enter a data term).

Symmetric warping for image pairs (§4.1.2): with the current estimate u,
``I1w = I1(x − u/2)`` and ``I2w = I2(x + u/2)``; the data term is then
linearised around the midpoint.  ``valid = Ω ∖ Ω₀`` where both samples exist.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from .._validate import as_image

__all__ = ["warp", "symmetric_warp", "SplineWarper"]

_EPS = 1e-9


def _as_field(d, shape, name):
    a = np.asarray(d, dtype=np.float64)
    if a.ndim == 0:
        return a
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must be a scalar or have the image shape {tuple(shape)}, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN/inf; replace them before warping")
    return a


def warp(image, dx, dy, *, order: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``image`` at displaced positions.

    Parameters
    ----------
    image : (H, W) array
        Gray values I.
    dx, dy : float or (H, W) array
        Displacement along x (columns) and y (rows, down) in px.
    order : int, keyword-only
        Spline order 0–5 (default 2, as in the thesis).

    Returns
    -------
    warped : (H, W) float64
        ``warped[r, c] = I(r + dy[r, c], c + dx[r, c])``.
    valid : (H, W) bool
        False where the sample point lies outside ``[0, W-1] × [0, H-1]`` (Ω₀).
    """
    a = as_image(image, allow_constant=True)
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 0 <= order <= 5:
        raise ValueError(f"order must be an integer spline order 0..5, got {order!r}")
    H, W = a.shape
    dx = _as_field(dx, a.shape, "dx")
    dy = _as_field(dy, a.shape, "dy")
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    y = rows + dy
    x = cols + dx
    out = ndimage.map_coordinates(a, [y.ravel(), x.ravel()], order=int(order), mode="nearest",
                                  prefilter=order > 1).reshape(a.shape)
    valid = (x >= -_EPS) & (x <= W - 1 + _EPS) & (y >= -_EPS) & (y <= H - 1 + _EPS)
    valid = np.broadcast_to(valid, a.shape).copy()
    return out, valid


def symmetric_warp(im1, im2, u, v, *, order: int = 2
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp a pair symmetrically towards the midpoint (thesis §4.1.2).

    Parameters
    ----------
    im1, im2 : (H, W) arrays
        Frames I₁ (t − ½) and I₂ (t + ½).
    u, v : float or (H, W) arrays
        Current displacement estimate (px/frame).
    order : int, keyword-only
        Spline order (default 2).

    Returns
    -------
    I1w : (H, W) float64
        ``I₁(x − u/2)``.
    I2w : (H, W) float64
        ``I₂(x + u/2)``.
    valid : (H, W) bool
        ``Ω ∖ Ω₀``: both samples inside their image.
    """
    a = as_image(im1, name="im1", allow_constant=True)
    b = as_image(im2, name="im2", allow_constant=True)
    if a.shape != b.shape:
        raise ValueError(f"frames differ in shape: im1 {a.shape} vs im2 {b.shape}")
    u = _as_field(u, a.shape, "u")
    v = _as_field(v, a.shape, "v")
    w1, ok1 = warp(a, -0.5 * u, -0.5 * v, order=order)
    w2, ok2 = warp(b, 0.5 * u, 0.5 * v, order=order)
    return w1, w2, ok1 & ok2


class SplineWarper:
    """Warp several same-shape images repeatedly by one displacement per call.

    The spline coefficients of every image are computed once (the spline
    prefilter is the costly half of :func:`warp`), so a coarse-to-fine loop
    that re-warps a frame and its derivatives many times pays for it once.
    ``SplineWarper([I]).warp(dx, dy)`` equals ``warp(I, dx, dy)``.

    Parameters
    ----------
    images : sequence of (H, W) arrays
        E.g. a frame and its two derivatives.
    order : int
        Spline order 0–5.
    margin : int
        The images extend ``margin`` px beyond the grid on every side (the
        border content a filter needs, e.g. :func:`femflow.estimators.
        coarse_to_fine.extend_pair`): ``shape`` is the inner grid, pixel
        ``(r, c)`` of it is ``(r + margin, c + margin)`` of the images, and
        ``valid`` still means inside the inner grid.
    """

    def __init__(self, images, *, order: int = 3, margin: int = 0) -> None:
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) \
                or not 0 <= order <= 5:
            raise ValueError(f"order must be an integer spline order 0..5, got {order!r}")
        arrays = [as_image(a, allow_constant=True) for a in images]
        if not arrays or any(a.shape != arrays[0].shape for a in arrays):
            raise ValueError("SplineWarper needs one or more images of equal shape")
        self.order = int(order)
        m = int(margin)
        if m < 0 or 2 * m >= min(arrays[0].shape):
            raise ValueError(f"margin must be ≥ 0 and leave an inner grid, got {margin!r} for "
                             f"images of shape {arrays[0].shape}")
        self.margin = m
        self.shape = (arrays[0].shape[0] - 2 * m, arrays[0].shape[1] - 2 * m)
        self._coeffs = [ndimage.spline_filter(a, order=self.order, mode="nearest")
                        if self.order > 1 else a for a in arrays]
        H, W = self.shape
        # pixel coordinates as broadcast row / column vectors (no two full grids per warper)
        self._rows = np.arange(H, dtype=np.float64)[:, None]
        self._cols = np.arange(W, dtype=np.float64)[None, :]

    def warp(self, dx, dy) -> tuple[list[np.ndarray], np.ndarray]:
        """Return ``([I_k(x + dx, y + dy) for each image], valid)``."""
        H, W = self.shape
        dx = _as_field(dx, self.shape, "dx")
        dy = _as_field(dy, self.shape, "dy")
        y = self._rows + dy
        x = self._cols + dx
        m = self.margin
        coords = np.array([np.broadcast_to(y + m, self.shape).ravel(),
                           np.broadcast_to(x + m, self.shape).ravel()])
        out = [ndimage.map_coordinates(c, coords, order=self.order, mode="nearest",
                                       prefilter=False).reshape(self.shape)
               for c in self._coeffs]
        valid = (x >= -_EPS) & (x <= W - 1 + _EPS) & (y >= -_EPS) & (y <= H - 1 + _EPS)
        return out, np.broadcast_to(valid, self.shape).copy()
