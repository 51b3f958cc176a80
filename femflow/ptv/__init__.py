"""Particle tracking velocimetry: detection, variational matching, sequences, baselines.

Public API::

    pts = ff.ptv.detect(image, method="mask-correlation")          # (N, 2) centres
    m = ff.ptv.track(points1, points2)                               # TrackResult
    seq = ff.ptv.track_sequence([p0, p1, p2, ...], temporal=10.0)    # SequenceResult
    m = ff.ptv.track_files("a.csv", "b.csv")                         # point files or images
    st = ff.ptv.smooth_tracks(frames, seq.tracks)                    # velocity, acceleration
    ff.ptv.save_track_series("tracks.pvd", st)                       # ParaView time series

Baselines (same TrackResult): :func:`nearest_neighbour`, :func:`relaxation`
(Baek & Lee 1996, the thesis' NRX) and :func:`trackpy_link` (peer tool,
imported lazily).  Ground-truth particle sets: :mod:`femflow.ptv.synthetic`.
"""

from __future__ import annotations

from . import synthetic
from .baselines import nearest_neighbour, relaxation, trackpy_link
from .detection import detect
from .files import load_points_file, save_tracks, track_files
from .predictor import consensus_predictor, correlation_predictor
from .sequence import SequenceResult, track_sequence
from .tracks import SmoothedTracks, save_track_series, smooth_tracks
from .variational import TrackResult, scores, track

__all__ = [
    "detect",
    "track",
    "track_sequence",
    "track_files",
    "TrackResult",
    "SequenceResult",
    "nearest_neighbour",
    "relaxation",
    "trackpy_link",
    "scores",
    "load_points_file",
    "save_tracks",
    "synthetic",
    "correlation_predictor",
    "consensus_predictor",
    "smooth_tracks",
    "save_track_series",
    "SmoothedTracks",
]
