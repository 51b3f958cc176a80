"""Temporally smoothed tracks: position, velocity and acceleration per particle and frame.

Beyond the thesis (§6.2 names a Lagrangian prior over sequences as open):
the tracks found by :func:`femflow.ptv.track_sequence` are regularised in
time by a moving least-squares polynomial along every track (a
Savitzky–Golay filter that tolerates track ends): at frame t the positions
x(t + τ), |τ| ≤ h, of the same particle are fitted by
``x̂(τ) = c₀ + c₁ τ + c₂ τ²`` (``order = 2``), and

    position x̂(0) = c₀,   velocity x̂'(0) = c₁ (px/frame),
    acceleration x̂''(0) = 2 c₂ (px/frame²).

Near the ends of a track the window is one-sided (the fit uses the frames
that exist); frames with fewer than ``order + 1`` points in the window get
the highest order that can be fitted and NaN for the derivatives that
cannot.  A quadratic motion is reproduced exactly; for independent
position noise σ the fitted velocity has standard deviation
σ·(Σ τ²)^(-1/2) (h = 2: 0.32 σ) instead of 0.71 σ for central differences.
Tracks are written as a VTK poly-data time series (one ``.vtp`` per frame
plus a ParaView ``.pvd`` collection) by :func:`save_track_series`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._validate import as_points

__all__ = ["SmoothedTracks", "smooth_tracks", "save_track_series"]


@dataclass(frozen=True)
class SmoothedTracks:
    """Per-track, per-frame smoothed kinematics (NaN where a track is absent).

    Attributes
    ----------
    position, velocity, acceleration : (n_tracks, n_frames, d) float arrays
        x̂, dx̂/dt (px/frame) and d²x̂/dt² (px/frame²).
    present : (n_tracks, n_frames) bool
        the track has a particle in that frame.
    info : dict
        half_window, order.
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    present: np.ndarray
    info: dict = field(default_factory=dict)


def _raw_positions(frames, tracks) -> np.ndarray:
    tracks = np.asarray(tracks)
    if tracks.ndim != 2 or not np.issubdtype(tracks.dtype, np.integer):
        raise ValueError(f"tracks must be an (n_tracks, n_frames) integer array, got "
                         f"{tracks.dtype} {tracks.shape}")
    if tracks.shape[1] != len(frames):
        raise ValueError(f"tracks cover {tracks.shape[1]} frames but {len(frames)} frames "
                         "were given")
    pts = [as_points(f, name=f"frames[{k}]") for k, f in enumerate(frames)]
    d = pts[0].shape[1]
    X = np.full(tracks.shape + (d,), np.nan)
    for k, p in enumerate(pts):
        if p.shape[1] != d:
            raise ValueError(f"frames[{k}] is {p.shape[1]}-D, frames[0] {d}-D")
        col = tracks[:, k]
        if col.size and col.max() >= len(p):
            raise ValueError(f"tracks index particle {col.max()} of frame {k}, which has "
                             f"{len(p)}")
        ok = col >= 0
        X[ok, k] = p[col[ok]]
    return X


def smooth_tracks(frames, tracks, *, half_window: int = 2, order: int = 2) -> SmoothedTracks:
    """Moving least-squares polynomial fit along every track.

    Parameters
    ----------
    frames : sequence of (N_k, d) arrays
        particle positions per frame (the frames given to ``track_sequence``).
    tracks : (n_tracks, n_frames) int array
        particle index per frame, -1 where absent (``SequenceResult.tracks``).
    half_window : int
        h: the fit at frame t uses frames t − h … t + h (≥ 1).
    order : int
        polynomial order 1 or 2 (2 gives the acceleration).

    Returns
    -------
    SmoothedTracks
    """
    if int(half_window) != half_window or half_window < 1:
        raise ValueError(f"half_window must be an integer >= 1, got {half_window!r}")
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    X = _raw_positions(list(frames), tracks)
    nt, nf, d = X.shape
    present = np.isfinite(X[..., 0])
    h = int(half_window)
    pos, vel, acc = (np.full_like(X, np.nan) for _ in range(3))
    Xz = np.where(present[..., None], X, 0.0)
    for t in range(nf):
        lo, hi = max(0, t - h), min(nf, t + h + 1)
        tau = np.arange(lo, hi) - t
        w = present[:, lo:hi].astype(float)                       # (nt, m)
        sel = present[:, t]
        for q in (order, 1, 0):
            phi = np.vander(tau, q + 1, increasing=True).astype(float)   # (m, q+1)
            A = np.einsum("im,mj,mk->ijk", w, phi, phi)
            npts = w.sum(axis=1)
            use = sel & (npts >= q + 1) & ~np.isfinite(pos[:, t, 0])
            if q and use.any():
                # a window with q + 1 points must span q + 1 distinct times (it does: one
                # point per frame), so A is regular for these tracks
                use &= np.abs(np.linalg.det(A)) > 1e-9
            if not use.any():
                continue
            B = np.einsum("im,mj,imc->ijc", w[use], phi, Xz[use, lo:hi])
            C = np.linalg.solve(A[use], B)                          # (n, q+1, d)
            pos[use, t] = C[:, 0]
            if q >= 1:
                vel[use, t] = C[:, 1]
            if q >= 2:
                acc[use, t] = 2.0 * C[:, 2]
    return SmoothedTracks(position=pos, velocity=vel, acceleration=acc, present=present,
                          info=dict(half_window=h, order=order))


def save_track_series(path, smoothed: SmoothedTracks, *, info: dict | None = None) -> Path:
    """Write smoothed tracks as a VTK poly-data time series for ParaView.

    Parameters
    ----------
    path : str or Path
        ``name.pvd``: the collection file; frame k goes to ``name_kkkk.vtp``
        beside it (points = smoothed positions of the tracks present in frame
        k, vectors = velocity, point data ``acceleration``, ``speed`` and
        ``track``).
    smoothed : SmoothedTracks
    info : dict, optional
        metadata stored in every frame file.

    Returns
    -------
    Path of the ``.pvd`` file.
    """
    from ..io import save_points

    path = Path(path)
    if path.suffix.lower() != ".pvd":
        raise ValueError(f"save_track_series writes a ParaView collection: give a .pvd path, "
                         f"got {path.name!r}")
    nt, nf, d = smoothed.position.shape
    entries = []
    for k in range(nf):
        sel = smoothed.present[:, k] & np.isfinite(smoothed.position[:, k, 0])
        p = smoothed.position[sel, k]
        v = np.nan_to_num(smoothed.velocity[sel, k])
        a = np.zeros((int(sel.sum()), 3))
        a[:, :d] = np.nan_to_num(smoothed.acceleration[sel, k])
        name = f"{path.stem}_{k:04d}.vtp"
        if len(p):
            save_points(path.with_name(name), p, v,
                        point_data={"acceleration": a,
                                    "speed": np.linalg.norm(v, axis=1),
                                    "track": np.flatnonzero(sel)},
                        info=dict(info or {}, frame=k, kind="smoothed-tracks"))
            entries.append(f'    <DataSet timestep="{k}" part="0" file="{name}"/>')
    xml = ('<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
           "  <Collection>\n" + "\n".join(entries) + "\n  </Collection>\n</VTKFile>\n")
    path.write_text(xml)
    return path
