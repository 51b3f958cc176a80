"""Large-displacement predictor for PTV: multi-pass point-cloud correlation (2-D and 3-D).

The variational matching (thesis §4.2) converges when the initial
displacement error is below about half a particle spacing; beyond it the
inlier front of the annealed cut-off cannot out-run the motion (docs/ptv.md,
"Limits").  This module supplies the initial displacement the thesis asks
for ("initialised with a good guess", VSJ 331 every third frame) without
images and in any dimension:

1. both point sets are deposited on a grid (cloud-in-cell weights, 16 cells
   per block side; mean spacing ``s = (V / N)^(1/d)`` of the bounding box)
   and blurred with a Gaussian of one cell — a particle *density image*;
2. block-wise FFT cross-correlation: a frame-1 block of ``w`` spacings
   against the frame-2 block enlarged by the search range r on every side
   (zero-padded, so the correlation is linear and unbiased for lags up to
   r = w/2 in the first pass, w/4 in later ones), correlation peak with the
   three-point Gaussian sub-cell fit of the PIV code
   (:mod:`femflow.estimators.correlation`);
3. normalised median test on the block grid (Westerweel & Scarano 2005, in
   d dimensions: the 3^d − 1 neighbours) and replacement of outliers and of
   blocks with too few particles by the median of their valid neighbours;
4. the block field is interpolated (multi-linear) to the frame-1 particles
   and the particles are *moved* by it, so the next pass, with smaller
   blocks, measures only the residual — the point-set analogue of window
   deformation, exact because points move without resampling.

Cost: O(N) binning plus FFTs of a grid with a few cells per particle;
no loop over particles.
"""

from __future__ import annotations

import itertools
import logging
import time

import numpy as np
import scipy.fft as sfft
from scipy import ndimage
from scipy.interpolate import RegularGridInterpolator

from .._validate import as_points, check_positive

__all__ = ["correlation_predictor", "consensus_predictor", "mean_spacing", "MAX_GRID_CELLS"]

#: the largest density grid a pass may use (outliers far from the cloud would need more)
MAX_GRID_CELLS = 2 ** 25

logger = logging.getLogger(__name__)


def mean_spacing(points: np.ndarray) -> float:
    """Mean particle spacing ``s = (V / N)^(1/d)``, V the volume of the bounding box.

    This is the spacing the large-displacement criteria are stated in
    (4,000 particles on 512² px: s ≈ 8 px).  Degenerate (flat) boxes use the
    extent of the non-flat axes.
    """
    p = np.asarray(points, float)
    ext = p.max(axis=0) - p.min(axis=0)
    ext = ext[ext > 0]
    if ext.size == 0 or len(p) < 2:
        raise ValueError("mean_spacing needs at least two distinct points")
    return float((np.prod(ext) / len(p)) ** (1.0 / ext.size))


def _density(points: np.ndarray, origin: np.ndarray, h: float, shape: tuple) -> np.ndarray:
    """Cloud-in-cell deposit of the points on cells of side h, blurred by one cell (float32).

    The multi-linear (CIC) weights keep every particle's sub-cell position in
    the grid's first moments, so the correlation peak is not locked to whole
    cells (nearest-cell binning measured ≈ 0.2-cell errors on a uniform shift).
    """
    q = (points - origin) / h - 0.5            # cell centres at integer q
    base = np.floor(q).astype(np.int64)
    frac = q - base
    dims = np.array(shape)
    g = np.zeros(int(np.prod(shape)))
    for corner in itertools.product((0, 1), repeat=points.shape[1]):
        c = np.array(corner)
        idx = base + c
        w = np.prod(np.where(c == 1, frac, 1.0 - frac), axis=1)
        ok = np.all((idx >= 0) & (idx < dims), axis=1)
        g += np.bincount(np.ravel_multi_index(tuple(idx[ok].T), shape), weights=w[ok],
                         minlength=g.size)
    return ndimage.gaussian_filter(g.reshape(shape).astype(np.float32), 1.0, mode="constant",
                                   truncate=3.0)


def _cic_weights(points: np.ndarray, origin: np.ndarray, h: float, shape: tuple
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Multi-linear (cloud-in-cell) node indices and weights, each (2^d, n), of a node grid.

    Node ``k`` of axis a sits at ``origin[a] + k h``; points are clamped into the grid.
    """
    d = points.shape[1]
    dims = np.array(shape)
    q = (points - origin) / h
    base = np.clip(np.floor(q).astype(np.int64), 0, dims - 2)
    frac = np.clip(q - base, 0.0, 1.0)
    idx, wts = [], []
    for corner in itertools.product((0, 1), repeat=d):
        c = np.array(corner)
        idx.append(np.ravel_multi_index(tuple((base + c).T), shape))
        wts.append(np.prod(np.where(c == 1, frac, 1.0 - frac), axis=1))
    return np.stack(idx), np.stack(wts)


def node_grid(lo: np.ndarray, hi: np.ndarray, h: float, max_nodes: int
              ) -> tuple[tuple[int, ...], float]:
    """Node counts per axis of a grid of spacing ≥ h over the box [lo, hi], and that spacing.

    The spacing grows where the grid would exceed ``max_nodes`` nodes (a nearly flat
    point set has a tiny mean spacing but a large extent).
    """
    ext = np.asarray(hi, float) - np.asarray(lo, float)
    h = float(h)
    for _ in range(64):
        shape = tuple(int(n) for n in np.maximum(np.ceil(ext / h) + 1, 2))
        total = float(np.prod(shape))
        if total <= max_nodes:
            break
        h *= max(1.01, (total / max_nodes) ** (1.0 / len(shape)))
    return shape, h


def _grid_average(points: np.ndarray, values: np.ndarray, weights: np.ndarray, h: float
                  ) -> np.ndarray:
    """Multi-linear (cloud-in-cell) local weighted mean of ``values`` (n, c) at the points.

    Deposited on a node grid of spacing ≥ h over the points and interpolated back.
    """
    lo = points.min(axis=0)
    shape, h = node_grid(lo, points.max(axis=0), h, 4 * len(points) + 64)
    idx, wts = _cic_weights(points, lo, h, shape)
    size = int(np.prod(shape))
    den = np.zeros(size)
    for j in range(idx.shape[0]):
        den += np.bincount(idx[j], weights=wts[j] * weights, minlength=size)
    den_p = np.einsum("jn,jn->n", wts, den[idx])
    out = np.zeros(values.shape)
    for c in range(values.shape[1]):
        num = np.zeros(size)
        for j in range(idx.shape[0]):
            num += np.bincount(idx[j], weights=wts[j] * weights * values[:, c], minlength=size)
        out[:, c] = np.divide(np.einsum("jn,jn->n", wts, num[idx]), den_p,
                              out=np.zeros(len(points)), where=den_p > 0)
    return out


def consensus_predictor(points1, points2, *, cell: float = 2.0, tolerance: float = 0.25,
                        tree=None) -> tuple[np.ndarray, dict]:
    """Nearest-neighbour displacements averaged locally, and how far they agree.

    Every frame-1 particle takes the displacement to its nearest frame-2
    particle; these are averaged on a node grid of ``cell`` mean spacings
    (multi-linear weights, as in cloud-in-cell) and interpolated back, twice:
    the second average uses only the particles whose displacement is within
    ``tolerance`` spacings of the first (a trimmed mean).  Where the motion is
    small compared with the spacing nearly every nearest neighbour is the true
    partner and the trimmed average is the motion; where it is not, the
    nearest neighbours disagree with their neighbourhood.  The agreement is
    reported globally and *locally*: the fraction of agreeing particles
    averaged over neighbourhoods of 2 ``cell`` spacings, whose 1 % quantile
    over the particles exposes a fast region (a jet) that a global fraction
    hides, while random losses lower it evenly.

    Parameters
    ----------
    points1, points2 : (M, d), (N, d) arrays
    cell : float
        node spacing of the averaging grid, in mean spacings (2-D: ≈ 4, 3-D:
        ≈ 8 particles per cell).
    tolerance : float
        agreement radius, in mean spacings.
    tree : scipy.spatial.cKDTree, optional
        a tree of ``points2`` (reused if given).

    Returns
    -------
    displacement : (M, d) array
        the trimmed local average of the nearest-neighbour displacements.
    info : dict
        ``agreement``: fraction of particles whose nearest-neighbour
        displacement lies within ``tolerance`` spacings of the average;
        ``local_agreement``: 1 % quantile over the particles of that
        fraction averaged over neighbourhoods of 2 ``cell`` spacings.
    """
    from scipy.spatial import cKDTree

    p1 = as_points(points1, name="points1")
    d = p1.shape[1]
    p2 = as_points(points2, name="points2", dim=d)
    s = mean_spacing(p1)
    tree = cKDTree(p2) if tree is None else tree
    _, nn = tree.query(p1, k=1)
    disp = p2[nn] - p1
    h = float(cell) * s
    keep = np.ones(len(p1))
    for _ in range(2):
        avg = _grid_average(p1, disp, keep, h)
        close = np.linalg.norm(disp - avg, axis=1) <= tolerance * s
        keep = close.astype(float)
    local = _grid_average(p1, keep[:, None], np.ones(len(p1)), 2.0 * h)[:, 0]
    info = dict(method="nn-consensus", spacing=s, cell=h, agreement=float(close.mean()),
                local_agreement=float(np.quantile(local, 0.01)))
    return avg, info


def _neighbour_stack(f: np.ndarray) -> np.ndarray:
    """(..., 3^d − 1) stack of the grid neighbours of every block (NaN beyond the border)."""
    d = f.ndim
    p = np.pad(f, 1, constant_values=np.nan)
    out = []
    for off in itertools.product((-1, 0, 1), repeat=d):
        if not any(off):
            continue
        sl = tuple(slice(1 + o, 1 + o + n) for o, n in zip(off, f.shape, strict=True))
        out.append(p[sl])
    return np.stack(out, axis=-1)


def _median_validate(field: np.ndarray, valid: np.ndarray, *, threshold: float,
                     epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised median test in d dimensions and neighbour-median replacement.

    ``field`` (*grid, d); returns the filled field and the final validity mask.
    """
    d = field.shape[-1]
    f = np.where(valid[..., None], field, np.nan)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods
        r2 = np.zeros(valid.shape)
        for c in range(d):
            nb = _neighbour_stack(f[..., c])
            med = np.nanmedian(nb, axis=-1)
            rm = np.nanmedian(np.abs(nb - med[..., None]), axis=-1)
            r2 += ((f[..., c] - med) / (rm + epsilon)) ** 2
        ok = valid & ~(np.isfinite(r2) & (np.sqrt(r2) > threshold))
        if not ok.any():
            return np.zeros_like(field), ok
        f = np.where(ok[..., None], field, np.nan)
        todo = ~ok
        for _ in range(max(field.shape[:-1]) + 1):
            if not todo.any():
                break
            filled = np.empty_like(f)
            for c in range(d):
                filled[..., c] = np.nanmedian(_neighbour_stack(f[..., c]), axis=-1)
            can = todo & np.isfinite(filled[..., 0])
            f[can] = filled[can]
            todo &= ~can
    f[todo] = 0.0
    return f, ok


def _block_pass(s: np.ndarray, t: np.ndarray, *, h: float, w: int, r: int, step: int,
                min_particles: float, threshold: float, epsilon: float, chunk: int
                ) -> tuple[list, np.ndarray, dict]:
    """One correlation pass: block centres (per axis) and block displacements (*grid, d).

    Frame-1 blocks of w cells, frame-2 blocks of w + 2r cells around them: the
    zero-padded (linear) correlation is exact for lags |δ| ≤ r cells.
    """
    d = s.shape[1]
    lo = np.minimum(s.min(axis=0), t.min(axis=0))
    hi = np.maximum(s.max(axis=0), t.max(axis=0))
    ncell = np.maximum(np.ceil((hi - lo) / h).astype(int) + 1, 1)
    # block centres (in cells) spaced by `step`, covering the box
    centres = []
    for n in ncell:
        nb = max(1, int(np.ceil(n / step)))
        first = 0.5 * (n - (nb - 1) * step)
        centres.append(np.round(first + step * np.arange(nb)).astype(int))
    pad = w // 2 + r
    shape = tuple(int(n + 2 * pad) for n in ncell)
    origin = lo - pad * h
    g1 = _density(s, origin, h, shape)
    g2 = _density(t, origin, h, shape)
    cnt1 = np.zeros(shape, np.float32)
    idx = np.floor((s - origin) / h).astype(np.int64)
    np.add.at(cnt1, tuple(idx.T), 1.0)
    grid = np.stack(np.meshgrid(*centres, indexing="ij"), axis=-1).reshape(-1, d) + pad
    nblk = len(grid)
    disp = np.zeros((nblk, d))
    peak_ok = np.zeros(nblk, bool)
    n_in = np.zeros(nblk)
    big = w + 2 * r
    half = w // 2
    # frame-1 block zero-padded at the end: a displacement δ peaks at index δ + r (no wrap
    # for |δ| < r since big > 2r); lags outside the search range are masked
    idx1 = np.arange(big)
    lag1 = idx1 - r
    allowed = np.ones((big,) * d, bool)
    for ax in range(d):
        shp = [1] * d
        shp[ax] = big
        allowed &= (np.abs(lag1) < r).reshape(shp)
    axes = tuple(range(1, d + 1))
    from ..estimators.correlation import _subpixel

    win1 = np.lib.stride_tricks.sliding_window_view(g1, (w,) * d)
    win2 = np.lib.stride_tricks.sliding_window_view(g2, (big,) * d)
    wcnt = np.lib.stride_tricks.sliding_window_view(cnt1, (w,) * d)
    for c0 in range(0, nblk, chunk):
        cen = grid[c0:c0 + chunk]
        k = len(cen)
        a = win1[tuple((cen - half).T)]
        b = win2[tuple((cen - half - r).T)]
        n_in[c0:c0 + k] = wcnt[tuple((cen - half).T)].reshape(k, -1).sum(axis=1)
        a = a - a.mean(axis=axes, keepdims=True)
        b = b - b.mean(axis=axes, keepdims=True)
        fa = sfft.rfftn(a, s=(big,) * d, axes=axes)
        fb = sfft.rfftn(b, axes=axes)
        fb *= np.conj(fa)
        corr = sfft.irfftn(fb, s=(big,) * d, axes=axes)
        corr[:, ~allowed] = -np.inf
        flat = corr.reshape(k, -1).argmax(axis=1)
        pk = np.stack(np.unravel_index(flat, (big,) * d), axis=1)
        rows = np.arange(k)
        c_0 = corr[(rows,) + tuple(pk.T)]
        peak_ok[c0:c0 + k] = np.isfinite(c_0) & (c_0 > 0)
        for ax in range(d):
            pm, pp = pk.copy(), pk.copy()
            pm[:, ax] -= 1
            pp[:, ax] += 1
            cm = corr[(rows,) + tuple(pm.T)]
            cp = corr[(rows,) + tuple(pp.T)]
            fin = np.isfinite(cm) & np.isfinite(cp)
            off = _subpixel(np.where(fin, cm, 0.0), c_0, np.where(fin, cp, 0.0), "gaussian")
            # cell indices are (x, y[, z]) axes of the points: lag along axis ax
            disp[c0:c0 + k, ax] = (pk[:, ax] - r + np.where(fin, off, 0.0)) * h
    gshape = tuple(len(c) for c in centres)
    valid = (peak_ok & (n_in >= min_particles)).reshape(gshape)
    field, ok = _median_validate(disp.reshape(gshape + (d,)), valid, threshold=threshold,
                                 epsilon=epsilon * h)
    coords = [origin[ax] + (np.asarray(centres[ax]) + pad) * h for ax in range(d)]
    info = dict(blocks=int(nblk), valid=int(valid.sum()), passed=int(ok.sum()))
    return coords, field, info


def _interpolate(coords: list, field: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Multi-linear interpolation of a block field, clamped to the outermost centres."""
    d = points.shape[1]
    keep = [ax for ax in range(d) if len(coords[ax]) > 1]
    if not keep:
        return np.broadcast_to(field.reshape(-1, d)[0], points.shape).copy()
    sub = field[tuple(slice(None) if ax in keep else 0 for ax in range(d))]
    q = np.stack([np.clip(points[:, ax], coords[ax][0], coords[ax][-1]) for ax in keep], axis=1)
    out = np.empty(points.shape)
    for c in range(d):
        f = RegularGridInterpolator([coords[ax] for ax in keep], sub[..., c], method="linear")
        out[:, c] = f(q)
    return out


def correlation_predictor(points1, points2, *, windows=None, cells: int = 16,
                          overlap: float = 0.5, min_particles: float = 4.0,
                          threshold: float = 2.0, epsilon: float = 0.2,
                          small: float = 0.25, consensus: float | None = 0.7,
                          initial_displacement=None, tree=None) -> tuple[np.ndarray, dict]:
    """Predict per-particle displacements by multi-pass point-cloud correlation.

    Parameters
    ----------
    points1 : (M, d) array
        frame-1 particles S, (x, y[, z]), d = 2 or 3.
    points2 : (N, d) array
        frame-2 particles T.
    windows : sequence of float, optional
        frame-1 block side per pass, in mean particle spacings s (see
        :func:`mean_spacing`); the frame-2 block is twice as large, so a pass
        measures displacements up to half its block side (the default first
        pass: 4 s); later passes measure residuals up to a quarter of theirs.
        Decreasing sizes refine.  Default (6, 3) (2-D: 36 and 9 particles per
        block, 3-D: 216 and 27).  Measured on the tuning sets (impinging jet,
        jet shear, ABC seed 1, DNS turbulence seed 5): (8, 4) left 1.7× larger
        predictor errors in the ABC flow (median 0.06 vs 0.035 s) and 3 %
        less yield in the DNS turbulence, and was not better anywhere.
    cells : int
        cells per block side (even); the cell side of a pass is its block
        side / ``cells``.
    overlap : float
        block overlap fraction in [0, 1).
    min_particles : float
        a block with fewer frame-1 particles is invalid (replaced).
    threshold, epsilon : float
        normalised median test threshold and noise level ε (in cells).
    small : float
        if the first pass finds 99 % of the displacements below ``small``
        spacings (and no initial guess is given), the finer passes are
        skipped: the variational matching converges from there on its own
        (docs/ptv.md, "Limits": it holds up to ≈ 0.5 spacing).
    consensus : float or None
        small-motion shortcut, tried first when no initial guess is given:
        if the local agreement of the nearest-neighbour displacements with
        their trimmed local average (:func:`consensus_predictor`: the 1 %
        quantile of the agreeing fraction over neighbourhoods of 4 spacings)
        is at least this, that average is the prediction and no correlation
        runs.  Measured on the tuning sets (impinging jet, jet shear, vortex +
        jet seed 1, ABC seed 1, kinematic turbulence seed 5; peaks 0.25–1.7
        spacings, 0–10 % lost): local agreement ≥ 0.72 only at peaks ≤ 0.5
        spacings, where tracking from the average gave ≥ 99.96 % yield; the
        cases where it would have failed (the impinging jet at 0.87 spacings:
        89.5 % instead of 100 %, global agreement 0.86) had ≤ 0.54.  ``None``
        disables it.
    initial_displacement : (d,) or (M, d) array, optional
        start from this guess (input units): only the residual is measured.
    tree : scipy.spatial.cKDTree, optional
        a tree of ``points2`` for the shortcut (reused if given).

    Returns
    -------
    displacement : (M, d) float array
        predicted displacement of every frame-1 particle, input units.
    info : dict
        spacing, cell size, per-pass block counts and validity, time.
    """
    t0 = time.perf_counter()
    p1 = as_points(points1, name="points1")
    d = p1.shape[1]
    p2 = as_points(points2, name="points2", dim=d)
    if windows is None:
        windows = (6.0, 3.0)
    windows = [float(check_positive(w, "windows")) for w in np.atleast_1d(windows)]
    if int(cells) != cells or cells < 4:
        raise ValueError(f"cells must be an integer >= 4, got {cells!r}")
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    s = mean_spacing(p1)
    if initial_displacement is None:
        u = np.zeros_like(p1)
    else:
        u = np.array(np.broadcast_to(np.asarray(initial_displacement, float), p1.shape))
        if not np.isfinite(u).all():
            raise ValueError("initial_displacement contains NaN/inf")
    passes = []
    cinfo = None
    if consensus is not None and initial_displacement is None:
        check_positive(consensus, "consensus")
        u_c, cinfo = consensus_predictor(p1, p2, tree=tree)
        if cinfo["local_agreement"] >= consensus:
            logger.debug("small motion: nearest-neighbour consensus %.3f",
                         cinfo["local_agreement"])
            return u_c, dict(method="nn-consensus", spacing=s, passes=passes, consensus=cinfo,
                             time=time.perf_counter() - t0)
    w = 2 * int(round(0.5 * cells))
    for k, wsp in enumerate(windows):
        h = wsp * s / w
        # the first pass searches half a block, later passes (residuals) a quarter
        r = w // 2 if k == 0 else max(2, w // 4)
        step = max(1, int(round(w * (1.0 - overlap))))
        chunk = max(1, int(2_000_000 // (w + 2 * r) ** d))
        both = np.concatenate([p1 + u, p2])
        with np.errstate(over="ignore", invalid="ignore"):
            ncell = (np.ptp(both, axis=0) / h + 2 * (w // 2 + r) + 1).astype(float)
        if not np.all(np.isfinite(ncell)) or np.prod(ncell) > MAX_GRID_CELLS:
            # outliers or a degenerate box would need an absurd grid: predict nothing more
            passes.append(dict(window_spacings=wsp, cell=h, skipped="grid of "
                               f"{np.prod(ncell):.3g} cells exceeds {MAX_GRID_CELLS:.3g}"))
            logger.info("correlation pass %d skipped: %s", k, passes[-1]["skipped"])
            break
        coords, field, inf = _block_pass(p1 + u, p2, h=h, w=w, r=r, step=step,
                                         min_particles=min_particles, threshold=threshold,
                                         epsilon=epsilon, chunk=chunk)
        # block displacement is measured at the moved frame-1 positions p1 + u
        u = u + _interpolate(coords, field, p1 + u)
        inf.update(window_spacings=wsp, cell=h, search=r * h)
        passes.append(inf)
        logger.debug("correlation pass %d: %s", k, inf)
        if k == 0 and initial_displacement is None and \
                np.quantile(np.linalg.norm(u, axis=1), 0.99) < small * s:
            # small motion everywhere: the variational matching needs no finer prediction
            break
    info = dict(method="point-correlation", spacing=s, passes=passes, consensus=cinfo,
                time=time.perf_counter() - t0)
    return u, info
