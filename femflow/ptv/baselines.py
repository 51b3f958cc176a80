"""PTV baselines measured beside the variational method (thesis §4.2.3).

* :func:`nearest_neighbour` — every frame-1 particle takes its nearest
  frame-2 particle (the λ = 0 limit of (4.9)).
* :func:`relaxation` — the probabilistic relaxation of Baek & Lee (1996),
  the thesis' NRX: match probabilities P_ij for every candidate pair within
  the search radius plus a "no match" probability P_i*, reinforced by
  neighbours k of i that have a candidate l moving quasi-rigidly
  (|d_ij − d_kl| < tolerance):  P̃_ij = P_ij (A + B Q_ij),
  Q_ij = Σ_k Σ_l P_kl, then normalised with P_i*.
* :func:`trackpy_link` — trackpy's linking (peer tool), imported lazily.

All return :class:`femflow.ptv.TrackResult`.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .._validate import as_points, check_positive
from .variational import TrackResult, _resolve_conflicts

__all__ = ["nearest_neighbour", "relaxation", "trackpy_link"]


def _pair_inputs(points1, points2):
    p1 = as_points(points1, name="points1")
    p2 = as_points(points2, name="points2", dim=p1.shape[1])
    return p1, p2


def _result(p1, p2, target, method, t0, **info) -> TrackResult:
    target = np.asarray(target, dtype=np.int64)
    ok = target >= 0
    disp = np.full(p1.shape, np.nan)
    disp[ok] = p2[target[ok]] - p1[ok]
    info = dict(method=method, iterations=info.pop("iterations", 1), converged=True,
                timings={"total": time.perf_counter() - t0}, warnings=[], **info)
    return TrackResult(displacement=disp, target=target, inlier=ok, energy=[], info=info)


def nearest_neighbour(points1, points2, *, max_distance: float | None = None,
                      unique: bool = False) -> TrackResult:
    """Nearest-neighbour matching (cKDTree).

    Parameters
    ----------
    points1, points2 : (M, d), (N, d) arrays
    max_distance : float, optional
        report no match beyond this distance (input units).
    unique : bool
        at most one frame-1 particle per frame-2 particle (the closest).
    """
    t0 = time.perf_counter()
    p1, p2 = _pair_inputs(points1, points2)
    ub = np.inf if max_distance is None else check_positive(max_distance, "max_distance")
    dist, nn = cKDTree(p2).query(p1, k=1, distance_upper_bound=ub)
    tgt = np.where(np.isfinite(dist), nn, -1)
    if unique:
        tgt = _resolve_conflicts(tgt, dist)
    return _result(p1, p2, tgt, "nearest-neighbour", t0)


def relaxation(points1, points2, *, max_displacement: float, neighbour_radius: float | None = None,
               tolerance: float | None = None, A: float = 0.3, B: float = 3.0,
               iterations: int = 20, min_probability: float = 0.5,
               unique: bool = True, max_pairs: int = 20_000_000) -> TrackResult:
    """Relaxation matching of Baek & Lee (1996) (the thesis' NRX).

    Parameters
    ----------
    points1, points2 : (M, d), (N, d) arrays
    max_displacement : float
        search radius R_m: candidates j of i satisfy |T_j − S_i| < R_m.
    neighbour_radius : float, optional
        R_n: frame-1 neighbours k of i with |S_k − S_i| < R_n reinforce
        (default 2 R_m, or the median distance to the 6th neighbour if larger).
    tolerance : float, optional
        quasi-rigidity tolerance E: |d_ij − d_kl| < E (default 0.2 R_m,
        at least 1 unit).
    A, B : float
        relaxation constants (Baek & Lee: 0.3, 3.0).
    iterations : int
        relaxation sweeps.
    min_probability : float
        report the most probable candidate only if its probability exceeds
        this and the no-match probability.
    unique : bool
        resolve conflicts (one frame-2 particle per frame-1 particle) by
        probability.
    max_pairs : int
        cap on the number of (candidate, neighbour-candidate) combinations
        examined — a dense set with a large R_m raises a clear error
        instead of exhausting memory.
    """
    t0 = time.perf_counter()
    p1, p2 = _pair_inputs(points1, points2)
    Rm = check_positive(max_displacement, "max_displacement")
    if neighbour_radius is None:
        # 2 R_m, widened in sparse sets so a particle has ~6 neighbours
        k = min(7, len(p1))
        d6 = cKDTree(p1).query(p1, k=k)[0][:, -1] if k > 1 else np.array([0.0])
        Rn = max(2.0 * Rm, float(np.median(d6)))
    else:
        Rn = check_positive(neighbour_radius, "neighbour_radius")
    E = max(0.2 * Rm, 1.0) if tolerance is None else check_positive(tolerance, "tolerance")
    M = len(p1)
    # candidate pairs (i, j)
    cand = cKDTree(p2).query_ball_point(p1, Rm)
    ci = np.repeat(np.arange(M), [len(c) for c in cand])
    cj = np.concatenate([np.asarray(c, dtype=np.int64) for c in cand]) if len(ci) else \
        np.zeros(0, np.int64)
    npair = ci.size
    if npair == 0:
        return _result(p1, p2, np.full(M, -1), "relaxation", t0, iterations=0)
    dvec = p2[cj] - p1[ci]
    start = np.searchsorted(ci, np.arange(M + 1))
    ncand = np.diff(start)
    # neighbour pairs (i, k), k != i
    nbr = cKDTree(p1).query_pairs(Rn, output_type="ndarray")
    nbr = np.concatenate([nbr, nbr[:, ::-1]]) if nbr.size else np.zeros((0, 2), np.int64)
    work = int(np.sum(ncand[nbr[:, 0]] * ncand[nbr[:, 1]])) if nbr.size else 0
    if work > max_pairs:
        raise ValueError(f"relaxation would examine {work:,} candidate combinations "
                         f"(> max_pairs={max_pairs:,}); lower max_displacement or "
                         "neighbour_radius, or raise max_pairs")
    # compatibility matrix C[(ij), (kl)] = 1 if k ~ i and |d_ij - d_kl| < E
    rows, cols = [], []
    chunk = max(1, 2_000_000 // max(1, int(ncand.mean() ** 2) + 1))
    for s0 in range(0, len(nbr), chunk):
        i, k = nbr[s0:s0 + chunk, 0], nbr[s0:s0 + chunk, 1]
        ni, nk = ncand[i], ncand[k]
        cnt = ni * nk
        tot = int(cnt.sum())
        if tot == 0:
            continue
        rep = np.repeat(np.arange(i.size), cnt)
        local = np.arange(tot) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        a = start[i][rep] + local // nk[rep]
        b = start[k][rep] + local % nk[rep]
        ok = np.sum((dvec[a] - dvec[b]) ** 2, axis=1) < E * E
        rows.append(a[ok])
        cols.append(b[ok])
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    C = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(npair, npair))
    P = 1.0 / (ncand[ci] + 1.0)
    Pstar = 1.0 / (ncand + 1.0)
    for _ in range(int(iterations)):
        Q = C @ P
        Pt = P * (A + B * Q)
        denom = np.bincount(ci, weights=Pt, minlength=M) + Pstar
        P = Pt / denom[ci]
        Pstar = Pstar / denom
    # most probable candidate per particle
    order = np.lexsort((-P, ci))
    first = np.ones(npair, bool)
    first[1:] = ci[order][1:] != ci[order][:-1]
    best = order[first]
    tgt = np.full(M, -1, dtype=np.int64)
    ok = (P[best] > min_probability) & (P[best] > Pstar[ci[best]])
    tgt[ci[best][ok]] = cj[best][ok]
    if unique:
        score = np.full(M, np.inf)
        score[ci[best]] = -P[best]
        tgt = _resolve_conflicts(tgt, score)
    return _result(p1, p2, tgt, "relaxation", t0, iterations=int(iterations),
                   candidates=int(npair), compatibilities=int(C.nnz))


def trackpy_link(points1, points2, *, search_range: float, adaptive_stop: float | None = None,
                 adaptive_step: float = 0.95, link_strategy: str = "auto") -> TrackResult:
    """Link two frames with trackpy (peer tool; ``pip install trackpy``).

    Parameters
    ----------
    points1, points2 : (M, d), (N, d) arrays
    search_range : float
        trackpy's maximum displacement.
    adaptive_stop, adaptive_step : float
        trackpy's adaptive search for oversize subnetworks (default
        ``adaptive_stop = 0.1 search_range``).
    link_strategy : str
        trackpy ``link_strategy``.
    """
    try:
        import pandas as pd
        import trackpy as tp
    except ImportError as exc:  # pragma: no cover - environment dependent
        raise ImportError("trackpy_link needs trackpy and pandas: pip install trackpy") from exc
    t0 = time.perf_counter()
    p1, p2 = _pair_inputs(points1, points2)
    d = p1.shape[1]
    cols = ["x", "y", "z"][:d]
    df = pd.DataFrame(np.vstack([p1, p2]), columns=cols)
    df["frame"] = np.r_[np.zeros(len(p1), int), np.ones(len(p2), int)]
    df["idx"] = np.r_[np.arange(len(p1)), np.arange(len(p2))]
    tp.quiet()
    stop = 0.1 * search_range if adaptive_stop is None else adaptive_stop
    linked = tp.link_df(df, search_range=search_range, pos_columns=cols, memory=0,
                        adaptive_stop=stop, adaptive_step=adaptive_step,
                        link_strategy=link_strategy)
    f0 = linked[linked.frame == 0].set_index("particle")["idx"]
    f1 = linked[linked.frame == 1].set_index("particle")["idx"]
    common = f0.index.intersection(f1.index)
    tgt = np.full(len(p1), -1, dtype=np.int64)
    tgt[f0.loc[common].to_numpy()] = f1.loc[common].to_numpy()
    return _result(p1, p2, tgt, "trackpy", t0)
