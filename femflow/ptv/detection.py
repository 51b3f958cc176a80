"""Individual-particle detection (thesis §2.2.2, §4.2.3).

Two detectors, both returning particle centres as an (N, 2) array in
(x, y) = (column, row) order, pixel centres at integer coordinates:

* ``"mask-correlation"`` (particle mask correlation, [ET99, SSKH00]): the
  image is correlated (normalised, zero-mean) with a Gaussian particle
  mask of 3 × 3 or 5 × 5 pixels; local maxima of the correlation plane
  above ``threshold`` are particle candidates, and the centre is refined
  by the three-point Gaussian sub-pixel fit (as for PIV correlation
  peaks, §2.2.1 iv) on the intensity in x and y.
* ``"region-growing"`` ([Maa92]): local intensity maxima above the
  threshold are germ points; every pixel above the threshold joins the
  region of the maximum it reaches by steepest ascent (this splits
  touching particles at the intensity saddle — the "discontinuity" rule),
  and the centre is the intensity-weighted centroid of the region.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from .._validate import as_image, check_positive

__all__ = ["detect", "gaussian_mask"]

logger = logging.getLogger(__name__)

METHODS = ("mask-correlation", "region-growing")


def gaussian_mask(size: int = 5, *, diameter: float = 3.0) -> np.ndarray:
    """Gaussian particle mask of ``size × size`` px (σ = diameter / 4)."""
    if size not in (3, 5, 7):
        raise ValueError(f"mask_size must be 3, 5 or 7, got {size}")
    check_positive(diameter, "diameter")
    r = np.arange(size) - size // 2
    s = diameter / 4.0
    g = np.exp(-(r[:, None] ** 2 + r[None, :] ** 2) / (2 * s * s))
    return g / g.sum()


def _ncc(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation of image with mask, in [-1, 1]."""
    m = mask - mask.mean()
    mnorm = np.sqrt((m * m).sum())
    n = mask.size
    num = ndimage.correlate(image, m, mode="nearest")
    mean = ndimage.uniform_filter(image, mask.shape[0], mode="nearest")
    mean2 = ndimage.uniform_filter(image * image, mask.shape[0], mode="nearest")
    var = np.clip(mean2 - mean * mean, 0.0, None) * n
    with np.errstate(invalid="ignore", divide="ignore"):
        c = num / (mnorm * np.sqrt(var))
    return np.where(var > 1e-12 * max(float(image.var()), 1e-300) * n, c, 0.0)


def _local_maxima(a: np.ndarray, floor: float) -> np.ndarray:
    """Boolean map of strict-ish 3×3 local maxima above ``floor`` (ties broken by raster order)."""
    mx = ndimage.maximum_filter(a, size=3, mode="constant", cval=-np.inf)
    peak = (a >= mx) & (a > floor)
    # plateau ties: keep the first pixel of each connected plateau
    lab, n = ndimage.label(peak, structure=np.ones((3, 3)))
    if n and n < peak.sum():
        idx = ndimage.minimum_position(np.arange(a.size).reshape(a.shape), lab,
                                       index=np.arange(1, n + 1))
        peak = np.zeros_like(peak)
        r, c = np.array(idx).T
        peak[r, c] = True
    return peak


def _gauss3(im: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Three-point Gaussian sub-pixel offsets (dx, dy) at integer peaks (r, c)."""
    H, W = im.shape
    eps = 1e-12 * max(float(im.max()), 1e-300)
    pad = np.pad(np.clip(im, eps, None), 1, mode="edge")
    rr, cc = r + 1, c + 1
    lc = np.log(pad[rr, cc])
    out = np.zeros((r.size, 2))
    for k, (dr, dc) in enumerate(((0, 1), (1, 0))):
        lm = np.log(pad[rr - dr, cc - dc])
        lp = np.log(pad[rr + dr, cc + dc])
        den = 2.0 * (lm - 2.0 * lc + lp)
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(den < 0, (lm - lp) / den, 0.0)
        out[:, k] = np.clip(off, -0.5, 0.5)
    return out


def _background(im: np.ndarray) -> float:
    return float(np.median(im))


def detect(image, *, method: str = "mask-correlation", diameter: float = 3.0,
           mask_size: int = 5, threshold: float | None = None,
           min_intensity: float | None = None, border: int = 1) -> np.ndarray:
    """Detect particle centres in a particle image.

    Parameters
    ----------
    image : (H, W) array
        gray-value image (any real dtype; scaled to [0, 1] internally).
    method : {"mask-correlation", "region-growing"}
    diameter : float
        expected particle image diameter (e⁻², px); sets the Gaussian mask
        (σ = diameter / 4).
    mask_size : {3, 5, 7}
        mask width for mask correlation (thesis: 3 × 3 or 5 × 5).
    threshold : float, optional
        mask correlation: minimum normalised correlation of a peak (default
        0.5); region growing: intensity threshold above the background, as
        a fraction of the image range (default 0.1).
    min_intensity : float, optional
        mask correlation: minimum peak intensity above the background as a
        fraction of the image range (default 0.05, raised to 5 σ of the
        background noise estimated from the pixels below the median) —
        rejects correlation peaks in pure noise.
    border : int
        drop particles whose integer peak lies closer than this to the
        edge (their sub-pixel fit lacks a neighbour).

    Returns
    -------
    (N, 2) float array
        particle centres (x, y).
    """
    if method not in METHODS:
        raise ValueError(f"unknown detection method {method!r}; choose one of {METHODS}")
    im = as_image(image, name="image")
    lo, hi = float(im.min()), float(im.max())
    im = (im - lo) / (hi - lo)
    bg = _background(im)
    if method == "mask-correlation":
        thr = 0.5 if threshold is None else float(threshold)
        if not -1.0 < thr < 1.0:
            raise ValueError(f"threshold (correlation) must lie in (-1, 1), got {thr}")
        mint = 0.05 if min_intensity is None else check_positive(min_intensity,
                                                                 "min_intensity")
        corr = _ncc(im, gaussian_mask(mask_size, diameter=diameter))
        # robust noise level of the background (MAD of pixels below the median)
        low = im[im <= bg]
        noise = 1.4826 * float(np.median(bg - low)) if low.size else 0.0
        peak = _local_maxima(corr, thr) & (im - bg > max(mint, 5.0 * noise))
        r, c = np.nonzero(peak)
        keep = _inside(r, c, im.shape, border)
        r, c = r[keep], c[keep]
        off = _gauss3(im - bg, r, c)
        pts = _merge_close(np.stack([c + off[:, 0], r + off[:, 1]], axis=1), corr[r, c])
    else:
        thr = 0.1 if threshold is None else check_positive(threshold, "threshold")
        pts = _region_growing(im, bg + thr, border)
    logger.debug("detect(%s): %d particles", method, len(pts))
    return pts


def _merge_close(pts: np.ndarray, score: np.ndarray, radius: float = 1.0) -> np.ndarray:
    """Drop the weaker of two detections closer than ``radius`` px (noise splits a peak)."""
    from scipy.spatial import cKDTree

    if len(pts) < 2:
        return pts
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    if pairs.size == 0:
        return pts
    weak = np.where(score[pairs[:, 0]] < score[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
    keep = np.ones(len(pts), bool)
    keep[weak] = False
    return pts[keep]


def _inside(r, c, shape, border):
    H, W = shape
    b = max(int(border), 0)
    return (r >= b) & (r < H - b) & (c >= b) & (c < W - b)


def _region_growing(im: np.ndarray, level: float, border: int) -> np.ndarray:
    """Germ points = maxima above ``level``; regions by steepest ascent; weighted centroids."""
    H, W = im.shape
    above = im > level
    if not above.any():
        return np.zeros((0, 2))
    # pointer of every pixel to its brightest 3x3 neighbour (itself at a maximum)
    pad = np.pad(im, 1, mode="constant", constant_values=-np.inf)
    best = np.arange(H * W).reshape(H, W)
    bestval = im.copy()
    rr, cc = np.mgrid[0:H, 0:W]
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            v = pad[1 + dr:1 + dr + H, 1 + dc:1 + dc + W]
            better = v > bestval
            bestval = np.where(better, v, bestval)
            nb = np.clip(rr + dr, 0, H - 1) * W + np.clip(cc + dc, 0, W - 1)
            best = np.where(better, nb, best)
    ptr = best.ravel()
    # pointer jumping until every pixel points at its maximum
    for _ in range(64):
        nxt = ptr[ptr]
        if np.array_equal(nxt, ptr):
            break
        ptr = nxt
    lab = np.where(above.ravel(), ptr, -1)
    seeds = np.unique(lab[lab >= 0])
    seeds = seeds[above.ravel()[seeds]]
    sr, sc = np.divmod(seeds, W)
    keep = _inside(sr, sc, im.shape, border)
    seeds = seeds[keep]
    if seeds.size == 0:
        return np.zeros((0, 2))
    idx = np.searchsorted(seeds, lab)
    idx = np.clip(idx, 0, seeds.size - 1)
    valid = (lab >= 0) & (seeds[idx] == lab)
    w = np.where(valid, im.ravel() - level, 0.0)
    g = np.where(valid, idx, 0)
    wsum = np.bincount(g, weights=w, minlength=seeds.size)
    xs = np.bincount(g, weights=w * cc.ravel(), minlength=seeds.size)
    ys = np.bincount(g, weights=w * rr.ravel(), minlength=seeds.size)
    ok = wsum > 0
    return np.stack([xs[ok] / wsum[ok], ys[ok] / wsum[ok]], axis=1)
