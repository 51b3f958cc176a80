"""File front end of PTV: read point files or images, track, export VTK for ParaView.

Point files: ``.csv`` (columns x, y[, z]; an optional header row naming
them; comma, semicolon or whitespace separated) and ``.npz`` (array
``points`` or the only array).  Anything else is read as an image with
:func:`femflow.imaging.read_image` and particles are detected first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._validate import as_points
from .detection import detect
from .variational import TrackResult, track

__all__ = ["load_points_file", "track_files", "save_tracks", "POINT_SUFFIXES"]

POINT_SUFFIXES = (".csv", ".txt", ".npz")

_DETECT_KEYS = ("method", "diameter", "mask_size", "threshold", "min_intensity", "border")


def load_points_file(path, *, detect_options: dict | None = None) -> np.ndarray:
    """Read particle positions (N, d) from a csv/npz file, or detect them in an image."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such file: {p}")
    suf = p.suffix.lower()
    if suf in (".csv", ".txt"):
        text = p.read_text().strip().splitlines()
        if not text:
            raise ValueError(f"{p} is empty")
        delim = "," if "," in text[0] else (";" if ";" in text[0] else None)
        first = text[0].split(delim)
        skip = 0
        try:
            [float(v) for v in first]
        except ValueError:
            skip = 1
            names = [v.strip().lower() for v in first]
        a = np.loadtxt(p, delimiter=delim, skiprows=skip, ndmin=2)
        if skip and all(k in names for k in ("x", "y")):
            cols = [names.index(k) for k in ("x", "y", "z") if k in names]
            a = a[:, cols]
        return as_points(a, name=str(p.name))
    if suf == ".npz":
        with np.load(p) as z:
            keys = list(z.keys())
            if "points" in keys:
                a = z["points"]
            elif len(keys) == 1:
                a = z[keys[0]]
            else:
                raise ValueError(f"{p} holds arrays {keys}; store the positions as 'points'")
        return as_points(a, name=str(p.name))
    from ..imaging import read_image

    im = read_image(p, as_gray=True)
    return detect(im, **(detect_options or {}))


def track_files(path1, path2, **options) -> TrackResult:
    """Track particles between two files (csv/npz points, or images → :func:`detect`).

    Parameters
    ----------
    path1, path2 : str or Path
    **options
        detection options (``method`` = "mask-correlation"/"region-growing",
        ``diameter``, ``mask_size``, ``threshold``, ``min_intensity``,
        ``border``) are used when a file is an image; everything else goes to
        :func:`femflow.ptv.track`.

    Returns
    -------
    TrackResult
        ``info["points1"]``, ``info["points2"]`` hold the positions used.
    """
    det = {k: options.pop(k) for k in list(options) if k in _DETECT_KEYS}
    p1 = load_points_file(path1, detect_options=det)
    p2 = load_points_file(path2, detect_options=det)
    res = track(p1, p2, **options)
    res.info["points1"] = p1
    res.info["points2"] = p2
    return res


def save_tracks(path, points1, result, *, points2=None) -> Path:
    """Export a pair result (or a sequence's tracks) as VTK poly data for ParaView.

    Parameters
    ----------
    path : str or Path
        ``.vtp`` or ``.vtu``.
    points1 : (N, d) array, or list of frames for a SequenceResult
    result : TrackResult or SequenceResult
    points2 : (N2, d) array, optional
        with a TrackResult: also write the frame-2 particles and a line
        segment per match (particle 1 → particle 2).
    """
    from ..io import save_points
    from .sequence import SequenceResult

    if isinstance(result, SequenceResult):
        frames = [np.asarray(f, float) for f in points1]
        offs = np.concatenate([[0], np.cumsum([len(f) for f in frames])])
        pts = np.concatenate(frames)
        frame_id = np.repeat(np.arange(len(frames)), [len(f) for f in frames])
        vec = np.zeros_like(pts)
        for k, r in enumerate(result.pairs):
            vec[offs[k]:offs[k + 1]] = np.nan_to_num(r.displacement)
        track_id = np.full(len(pts), -1, dtype=np.int64)
        lines = []
        for t, row in enumerate(result.tracks):
            ks = np.flatnonzero(row >= 0)
            g = offs[ks] + row[ks]
            track_id[g] = t
            lines.append(g)
        return save_points(path, pts, vec, point_data={"frame": frame_id, "track": track_id},
                           lines=lines, info={"kind": "ptv-tracks",
                                              "n_tracks": int(len(result.tracks))})
    p1 = np.asarray(points1, float)
    vec = np.nan_to_num(result.displacement)
    pdata = {"target": result.target, "inlier": result.inlier}
    if points2 is None:
        return save_points(path, p1, vec, point_data=pdata, info={"kind": "ptv-pair"})
    p2 = np.asarray(points2, float)
    pts = np.concatenate([p1, p2])
    n1 = len(p1)
    ok = result.target >= 0
    segs = np.stack([np.flatnonzero(ok), n1 + result.target[ok]], axis=1)
    pdata = {"target": np.r_[result.target, np.full(len(p2), -1)],
             "inlier": np.r_[result.inlier, np.zeros(len(p2), bool)],
             "frame": np.r_[np.zeros(n1, int), np.ones(len(p2), int)]}
    return save_points(path, pts, np.concatenate([vec, np.zeros_like(p2)]), point_data=pdata,
                       lines=segs, info={"kind": "ptv-pair"})
