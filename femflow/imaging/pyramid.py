"""Dyadic image pyramid and prolongation (thesis §4.1.3).

Reduction: separable low-pass [1/4 1/2 1/4] followed by bilinear decimation
such that every coarse vertex lies midway between two fine vertices; both
together are the mask [1/8 3/8 3/8 1/8].  Geometry (per axis)::

    coarse pixel i sits at fine coordinate  x_f = 2 i + 0.5
    coarse[i] = (f[2i-1] + 3 f[2i] + 3 f[2i+1] + f[2i+2]) / 8

so a fine field of length n gives ``n // 2`` coarse samples.  Borders are
mirrored at the edge pixel (as for every smoothing operation, §4.1.4), so a
linear ramp is reduced exactly except in the first/last coarse sample.
Displacements scale by 2 from one level to the next.
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import as_image, check_positive

__all__ = ["reduce", "build_pyramid", "prolong", "prolong_flow", "levels_for", "MIN_COARSE_SIZE"]

#: The coarsest level keeps at least this many pixels per side (levels_for).
MIN_COARSE_SIZE = 16

_MASK = np.array([1.0, 3.0, 3.0, 1.0]) / 8.0


def _reduce_axis(a: np.ndarray, axis: int) -> np.ndarray:
    n = a.shape[axis]
    m = n // 2
    pad = [(1, 2) if ax == axis else (0, 0) for ax in range(a.ndim)]
    p = np.pad(a, pad, mode="reflect")  # numpy 'reflect' = mirror at the edge pixel
    out = np.zeros([m if ax == axis else s for ax, s in enumerate(a.shape)])
    for j, w in enumerate(_MASK):
        # p[k] = f[k - 1]  ->  f[2i - 1 + j] = p[2i + j]
        out += w * np.take(p, np.arange(j, j + 2 * m, 2), axis=axis)
    return out


def reduce(image) -> np.ndarray:
    """One pyramid reduction with the [1/8 3/8 3/8 1/8] mask.

    Parameters
    ----------
    image : (H, W) array, H, W ≥ 4

    Returns
    -------
    (H // 2, W // 2) float64
        Coarse pixel (i, j) sits at fine coordinates (y, x) = (2i + 0.5, 2j + 0.5).
    """
    a = as_image(image, allow_constant=True)
    if min(a.shape) < 4:
        raise ValueError(f"cannot reduce an image of shape {a.shape}: need at least 4 pixels "
                         "per side; use fewer pyramid levels")
    return _reduce_axis(_reduce_axis(a, 0), 1)


def build_pyramid(image, levels: int) -> list[np.ndarray]:
    """Image pyramid ``[finest, …, coarsest]`` of length ``levels``.

    Parameters
    ----------
    image : (H, W) array
    levels : int ≥ 1
        ``levels = 1`` returns ``[image]`` (as float64).

    Returns
    -------
    list of (H_l, W_l) float64 with ``H_{l+1} = H_l // 2``.
    """
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)) or levels < 1:
        raise ValueError(f"levels must be a positive integer, got {levels!r}")
    a = as_image(image, allow_constant=True)
    if min(a.shape) // 2 ** (levels - 1) < 2:
        raise ValueError(f"{levels} levels are too many for an image of shape {a.shape}: "
                         "the coarsest level would have fewer than 2 pixels per side; use "
                         "levels_for(shape, max_displacement)")
    out = [a]
    for _ in range(levels - 1):
        out.append(reduce(out[-1]))
    return out


def _interp_axis(a: np.ndarray, n_fine: int, axis: int) -> np.ndarray:
    """Linear interpolation along ``axis`` from coarse to ``n_fine`` samples, x_c = (x_f-0.5)/2."""
    n_c = a.shape[axis]
    xc = (np.arange(n_fine, dtype=np.float64) - 0.5) / 2.0
    xc = np.clip(xc, 0.0, n_c - 1.0)  # constant extrapolation at the borders
    i0 = np.minimum(np.floor(xc).astype(np.intp), max(n_c - 2, 0))
    i1 = np.minimum(i0 + 1, n_c - 1)
    t = xc - i0
    shape = [1] * a.ndim
    shape[axis] = n_fine
    t = t.reshape(shape)
    return (1.0 - t) * np.take(a, i0, axis=axis) + t * np.take(a, i1, axis=axis)


def prolong(field, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear prolongation of a coarse field to the finer grid ``shape``.

    Uses the pyramid geometry: fine coordinate ``x_f = 2 x_c + 0.5``, i.e.
    ``x_c = (x_f - 0.5) / 2``; beyond the outermost coarse samples the field
    is extended as a constant.

    Parameters
    ----------
    field : (h, w) array
    shape : (H, W)
        Fine shape, normally with ``H // 2 == h`` and ``W // 2 == w``.

    Returns
    -------
    (H, W) float64  (values are not rescaled; see :func:`prolong_flow`).
    """
    a = as_image(field, name="field", allow_constant=True)
    try:
        H, W = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise TypeError(f"shape must be a pair of ints (H, W), got {shape!r}") from None
    if H < a.shape[0] or W < a.shape[1]:
        raise ValueError(f"prolong target shape {(H, W)} is smaller than the field {a.shape}")
    return _interp_axis(_interp_axis(a, H, 0), W, 1)


def prolong_flow(u, v, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Prolong a displacement field to the finer level and scale it by 2.

    Parameters
    ----------
    u, v : (h, w) arrays
        Displacement (px of the coarse level).
    shape : (H, W)

    Returns
    -------
    u_f, v_f : (H, W) float64, px of the fine level.
    """
    return 2.0 * prolong(u, shape), 2.0 * prolong(v, shape)


def levels_for(shape: tuple[int, int], max_displacement: float) -> int:
    """Automatic pyramid depth.

    Rule: the smallest ``L`` with ``max_displacement / 2**(L-1) ≤ 1`` px (the
    linearised data term is reliable for displacements up to about a pixel),
    i.e. ``L = 1 + ceil(log2(max_displacement))``, capped so that the
    coarsest level keeps at least :data:`MIN_COARSE_SIZE` (16) pixels per
    side, and at least 1.

    Parameters
    ----------
    shape : (H, W)
    max_displacement : float ≥ 0
        Upper bound of |u| in px at the finest level.

    Returns
    -------
    int ≥ 1
    """
    d = check_positive(max_displacement, "max_displacement", allow_zero=True)
    H, W = (int(s) for s in shape)
    need = 1 if d <= 1.0 else 1 + math.ceil(math.log2(d) - 1e-12)
    side = min(H, W)
    cap = 1
    # with integer halving the coarsest side is side // 2**(L-1)
    while side // 2 ** cap >= MIN_COARSE_SIZE:
        cap += 1
    while cap > 1 and side // 2 ** (cap - 1) < MIN_COARSE_SIZE:
        cap -= 1
    return max(1, min(need, cap))
