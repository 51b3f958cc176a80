"""Variational particle tracking of sequences: 2-D+t and 3-D+t (thesis §4.2.1, Table 4.4).

The pairs k → k+1 of a sequence are solved *jointly*: the energy is the
sum of the pair energies (4.9) plus a temporal smoothness term

    λ_t Σ_k ∫ |u^{k+1} − u^k|² ds   (∂u/∂t with Δt = 1 frame),

discretised as P1 in space × finite differences in time: u^{k+1} is
interpolated (P1, on the Delaunay mesh of frame k+1) at the frame-k
particles and compared with u^k there, weighted by the lumped P1 mass of
the frame-k mesh (so it is a quadrature of the space integral).  The
thesis meshes space-time with one Delaunay mesh of (x, t) points; this
slab-wise discretisation has the same continuous limit and needs no 4-D
mesh for 3-D+t.  Spatial coordinates are normalised to [0, 1] with one
scale for all frames and t counts frames, so λ_t = 10 is the thesis value.
The matches are linked into tracks over the frames.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .._validate import as_points, check_positive
from .variational import (
    TrackResult,
    _check_frame1,
    _check_mesh,
    _check_params,
    _default_max_distance,
    _initial,
    _normaliser,
    _predict,
    _result,
    _run,
    _Schedule,
)

__all__ = ["SequenceResult", "track_sequence", "link_tracks"]


@dataclass(frozen=True)
class SequenceResult:
    """Matches of every consecutive pair and the tracks they form.

    Attributes
    ----------
    pairs : list of TrackResult
        ``pairs[k]`` matches frame ``k`` to frame ``k + 1`` (indices into
        the frames given).
    tracks : (n_tracks, n_frames) int array
        particle index in each frame, -1 where the track is absent; tracks of
        length 1 (unmatched particles) are omitted.
    energy : list of float
        total energy per iteration.
    info : dict
        iterations, converged, timings, warnings, options.
    """

    pairs: list
    tracks: np.ndarray
    energy: list = field(default_factory=list)
    info: dict = field(default_factory=dict)


def link_tracks(targets: Sequence[np.ndarray], sizes: Sequence[int]) -> np.ndarray:
    """Chain pair matchings into tracks.

    Parameters
    ----------
    targets : list of (N_k,) int arrays
        ``targets[k][i]`` = index in frame k+1 of particle i of frame k, or -1.
    sizes : list of int
        number of particles per frame (len(targets) + 1 entries).

    Returns
    -------
    (n_tracks, n_frames) int array, tracks with at least two frames.
    """
    nf = len(sizes)
    if len(targets) != nf - 1:
        raise ValueError("need one target array per consecutive pair")
    tracks = []
    has_pred = [np.zeros(s, bool) for s in sizes]
    for k, t in enumerate(targets):
        ok = t >= 0
        has_pred[k + 1][t[ok]] = True
    for k0 in range(nf - 1):
        starts = np.flatnonzero(~has_pred[k0] & (targets[k0] >= 0))
        if starts.size == 0:
            continue
        tr = np.full((starts.size, nf), -1, dtype=np.int64)
        tr[:, k0] = starts
        cur = starts
        alive = np.ones(starts.size, bool)
        for k in range(k0, nf - 1):
            nxt = np.where(alive, targets[k][np.where(alive, cur, 0)], -1)
            alive &= nxt >= 0
            tr[alive, k + 1] = nxt[alive]
            cur = np.where(alive, nxt, 0)
            if not alive.any():
                break
        tracks.append(tr)
    return np.concatenate(tracks) if tracks else np.zeros((0, nf), dtype=np.int64)


def track_sequence(frames, *, temporal: float = 10.0, smoothness: float = 0.1,
                   alpha: float = 0.8, initial_outliers: float | None = None,
                   inlier_step: float | None = None, max_inlier_fraction: float = 1.0,
                   max_distance: float | None = None, initial_displacement=None,
                   max_iter: int = 2000, min_iter: int = 6, tol: float = 1e-7,
                   patience: int | None = None, unique: bool = True, preconditioner: str = "jacobi",
                   rebuild_fraction: float = 0.02, rtol: float = 1e-3,
                   predictor: str | None = "correlation", predictor_options: dict | None = None,
                   prior_weight: float = 1.0, mesh: str = "grid", grid_spacing: float = 2.0,
                   callback: Callable | None = None) -> SequenceResult:
    """Track particles through a sequence with spatio-temporal smoothness.

    Parameters
    ----------
    frames : sequence of (N_k, d) arrays
        particle positions of at least two frames, all 2-D or all 3-D.
    temporal : float
        λ_t of the temporal smoothness term (thesis: 10; 0 = independent pairs
        solved in one system).
    smoothness, alpha, initial_outliers, inlier_step, max_inlier_fraction,
    max_distance, max_iter, min_iter, tol, patience, unique, preconditioner,
    rebuild_fraction, rtol, predictor_options, prior_weight, callback
        as in :func:`femflow.ptv.track` (the schedule runs on every pair).
    mesh, grid_spacing
        as in :func:`femflow.ptv.track`; with ``"grid"`` all pairs share one
        grid, so the temporal term is the lumped-mass weighted difference of
        the node values of consecutive pairs.
    predictor : {"correlation", None}
        large-displacement predictor per pair; from the second pair on it
        starts from the previous pair's prediction carried to the new frame
        (each frame-k particle takes the prediction of the frame-(k−1)
        particle predicted to land nearest to it), so only the change of the
        motion is measured.
    initial_displacement : (d,) array or list of (N_k, d) arrays, optional
        initial guess per pair, input units.

    Returns
    -------
    SequenceResult
    """
    if isinstance(frames, np.ndarray) and frames.ndim == 2:
        raise TypeError("frames must be a sequence of (N_k, d) arrays, one per frame")
    frames = list(frames)
    if len(frames) < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got {len(frames)}")
    pts = [as_points(frames[0], name="frames[0]")]
    d = pts[0].shape[1]
    for k in range(1, len(frames)):
        pts.append(as_points(frames[k], name=f"frames[{k}]", dim=d))
    for k, p in enumerate(pts[:-1]):
        if len(p) < d + 1:
            raise ValueError(f"frames[{k}] has {len(p)} particles; a {d}-D Delaunay simplex "
                             f"needs at least {d + 1}")
    check_positive(temporal, "temporal", allow_zero=True)
    if initial_outliers is None:
        initial_outliers = 0.75 if predictor is None else 0.5
    if inlier_step is None:
        inlier_step = 0.001 if predictor is None else 0.1
    if patience is None:
        patience = 5 if predictor is None else 2
    _check_params(smoothness, alpha, initial_outliers, inlier_step, max_inlier_fraction,
                  max_iter)
    _check_mesh(mesh, grid_spacing)
    if mesh == "grid":
        for k, p in enumerate(pts[:-1]):
            _check_frame1(p, f"frames[{k}]")
    lo, scale = _normaliser(pts)
    pts_n = [(p - lo) / scale for p in pts]
    pairs = [(k, k + 1) for k in range(len(pts) - 1)]
    if initial_displacement is None or np.ndim(initial_displacement) == 1:
        u0 = [_initial(initial_displacement, len(pts[a]), d, scale, "initial_displacement")
              for a, _ in pairs]
    else:
        if len(initial_displacement) != len(pairs):
            raise ValueError(f"initial_displacement needs {len(pairs)} arrays (one per pair)")
        u0 = [_initial(g, len(pts[a]), d, scale, f"initial_displacement[{a}]")
              for g, (a, _) in zip(initial_displacement, pairs, strict=True)]
    trees = [cKDTree(pts_n[b]) for _, b in pairs]
    ref = None
    if predictor is not None:
        ref = []
        for k, (a, b) in enumerate(pairs):
            guess = u0[k]
            if k and initial_displacement is None:
                # carry the previous prediction to frame a: nearest predicted landing point
                _, j = cKDTree(pts_n[a - 1] + ref[-1]).query(pts_n[a])
                guess = ref[-1][j]
            if initial_displacement is None and k == 0:
                guess = None
            u_k, _, _ = _predict(predictor, predictor_options, pts_n[a], pts_n[b],
                                 np.zeros_like(pts_n[a]) if guess is None else guess,
                                 guessed=guess is not None, tree=trees[k])
            ref.append(u_k)
        u0 = [r.copy() for r in ref]
    if max_distance is None:
        tau_max = min(_default_max_distance(pts_n[b], trees[k])
                      for k, (_, b) in enumerate(pairs))
    else:
        tau_max = check_positive(max_distance, "max_distance") / scale
    out = _run(pts_n, pairs=pairs, smoothness=smoothness, temporal=float(temporal), alpha=alpha,
               schedule=_Schedule(initial_outliers, inlier_step, max_inlier_fraction),
               max_distance_n=tau_max, u0=u0, max_iter=int(max_iter), min_iter=int(min_iter),
               tol=tol, patience=int(patience), unique=unique, preconditioner=preconditioner,
               rebuild_fraction=rebuild_fraction, rtol=rtol, callback=callback,
               reference=ref, prior_weight=prior_weight, mesh=mesh,
               grid_spacing=float(grid_spacing), trees=trees)
    params = dict(smoothness=smoothness, temporal=temporal, alpha=alpha,
                  initial_outliers=initial_outliers, inlier_step=inlier_step,
                  max_distance=tau_max * scale, unique=unique, predictor=predictor,
                  mesh=mesh, grid_spacing=grid_spacing)
    results: list[TrackResult] = [_result(out, k, scale, params) for k in range(len(pairs))]
    tracks = link_tracks([r.target for r in results], [len(p) for p in pts])
    info = dict(method="variational-sequence", iterations=out["iterations"],
                converged=out["converged"], timings=out["timings"],
                warnings=sorted({w for r in results for w in r.info["warnings"]}),
                options=params, n_tracks=int(len(tracks)))
    return SequenceResult(pairs=results, tracks=tracks, energy=list(out["energy"]), info=info)
