"""Whole recordings: one dense estimate per frame pair, resumable, serial or on Dask.

::

    import femflow as ff
    res = ff.batch("rec/*.tif", "out/", method="horn-schunck", format="nc",
                   scale=1e-5, dt=1e-3)                  # serial, in this process
    res = ff.batch("rec/*.tif", "out/", workers=4)        # a local Dask cluster
    res = ff.batch("rec/*.tif", "out/", scheduler="tcp://host:8786")   # an existing one

Frames are the files matched by a glob, in natural order (``f2`` before
``f10``).  Pairs are ``(k, k+1)`` (``pairing="consecutive"``) or
``(0, 1), (2, 3), …`` (``"pairs"``, double-frame cameras).  Each pair gives
one result file in ``outdir`` named after its first frame's stem
(``f0007.tif`` → ``f0007.nc``), and ``outdir/manifest.json`` records each
pair's status (``done``/``failed``), time, convergence, quality figures
(``flow.info["quality"]`` where a method reports them), warnings and error
message.

Resume and atomicity: a result is written under a temporary name in
``outdir/.femflow-tmp/`` and renamed into place (``os.replace``) once
complete, so a file in ``outdir`` is always a finished result; the manifest
is replaced the same way.  A rerun with the same settings skips every pair
whose result exists and removes what a killed run left in the temporary
folder, so a run killed at any moment (SIGKILL included) loses at most the
pairs in progress and leaves no partial file.  A failing pair is recorded
and the batch goes on; a rerun retries it.  A rerun with *different*
settings (method, options, pairing, format, units) into the same folder is
refused rather than mixing results.

Engines: serial in this process, or Dask distributed (``pip install
femflow[dask]``) when ``workers`` or ``scheduler`` is given.  The workers
read the frames and estimate; this process receives each flow and writes
it, so results are identical to a serial run and only one process writes
to ``outdir``.  With ``scheduler=`` the workers must see the frames under
the same paths (a shared file system).

After the pairs, the finished results are gathered into one time series
(``timeseries.nc``, pivpy layout with dims ``(y, x, t)``, and
``timeseries.xdmf`` + ``.h5``, which ParaView opens as one animated
dataset); ``t`` is the index of each pair's first frame (times ``dt`` in s
when ``dt`` is given).
"""

from __future__ import annotations

import glob as _glob
import json
import logging
import os
import re
import shutil
import time
import traceback
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["batch", "BatchResult", "natural_sort", "frame_pairs", "FORMATS"]

log = logging.getLogger(__name__)

#: result formats of a batch (suffixes of :func:`femflow.io.save_flow`)
FORMATS = ("nc", "vtu", "xdmf", "npz")
PAIRINGS = ("consecutive", "pairs")
MANIFEST = "manifest.json"
TMPDIR = ".femflow-tmp"
SERIES_STEM = "timeseries"
_RESERVED_STEMS = {"manifest", SERIES_STEM}


def natural_sort(names) -> list[str]:
    """Sort file names so that embedded numbers compare as numbers (``f2`` < ``f10``)."""
    def key(s: str):
        return [(0, int(t), "") if t.isdigit() else (1, 0, t.lower())
                for t in re.split(r"(\d+)", str(s)) if t]
    return sorted((str(n) for n in names), key=key)


def frame_pairs(frames, pairing: str = "consecutive") -> list[tuple[int, int]]:
    """Index pairs of a frame list: ``(k, k+1)`` or ``(0, 1), (2, 3), …``.

    Raises
    ------
    ValueError
        unknown ``pairing``, fewer than two frames, or an odd number of
        frames with ``pairing="pairs"``.
    """
    if pairing not in PAIRINGS:
        raise ValueError(f"pairing must be one of {PAIRINGS}, got {pairing!r}")
    n = len(frames)
    if n < 2:
        raise ValueError(f"a batch needs at least 2 frames, found {n}")
    if pairing == "consecutive":
        return [(k, k + 1) for k in range(n - 1)]
    if n % 2:
        raise ValueError(f"pairing='pairs' needs an even number of frames (A, B, A, B, …), "
                         f"found {n}; remove the unpaired last frame or use "
                         "pairing='consecutive'")
    return [(k, k + 1) for k in range(0, n, 2)]


@dataclass
class BatchResult:
    """What a batch did.

    Attributes
    ----------
    outdir : Path
    manifest : dict
        The content of ``outdir/manifest.json``.
    done, failed, skipped : list of str
        Result names (first-frame stems) computed now, failed now, and
        found finished from an earlier run.
    series : list of Path
        The time-series files written.
    """

    outdir: Path
    manifest: dict
    done: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    series: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(p["status"] == "done" for p in self.manifest["pairs"].values())


# --------------------------------------------------------------------------- worker side
def _estimate_pair(frame1: str, frame2: str, method: str, options: dict, as_gray: bool,
                   mask=None):
    """Read two frames and estimate (runs in this process or on a Dask worker).

    Returns ``(flow or None, record)``; never raises for a bad pair.
    """
    import numpy as np

    from .estimators import estimate
    from .imaging import read_image

    t0 = time.perf_counter()
    record: dict = {}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            im1 = read_image(frame1, as_gray=as_gray)
            im2 = read_image(frame2, as_gray=as_gray)
            flow = estimate(im1, im2, method=method, mask=mask, **options)
        if not (np.all(np.isfinite(flow.u)) and np.all(np.isfinite(flow.v))):
            raise FloatingPointError("the estimate contains NaN/inf values")
        record["warnings"] = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
    except Exception as exc:  # noqa: BLE001 - a failing pair is recorded, the batch goes on
        record.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc(limit=6),
                      seconds=time.perf_counter() - t0)
        return None, record
    record.update(status="done", seconds=time.perf_counter() - t0,
                  converged=bool(flow.info.get("converged", True)))
    if "quality" in flow.info:
        record["quality"] = flow.info["quality"]
    return flow, record


# --------------------------------------------------------------------------- files
def _json_safe(obj):
    from .io import _to_json

    return json.loads(_to_json(obj))


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, allow_nan=True), encoding="utf-8")
    os.replace(tmp, path)


def _companions(name: str, fmt: str) -> list[str]:
    """Files of one result; the main file last (its presence marks completion)."""
    return [name + ".h5", name + ".xdmf"] if fmt == "xdmf" else [f"{name}.{fmt}"]


def _save_atomic(writer, outdir: Path, name: str, fmt: str) -> None:
    """Write through ``writer(tmp_path)`` into a private temp folder, then rename into place."""
    tmpdir = outdir / TMPDIR / uuid.uuid4().hex
    tmpdir.mkdir(parents=True)
    try:
        writer(tmpdir / f"{name}.{fmt}")
        for fn in _companions(name, fmt):
            if (tmpdir / fn).exists():
                os.replace(tmpdir / fn, outdir / fn)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def _result_exists(outdir: Path, name: str, fmt: str) -> bool:
    return all((outdir / fn).is_file() for fn in _companions(name, fmt))


# --------------------------------------------------------------------------- engines
def _serial(tasks, run):
    for name, args in tasks:
        yield name, run(*args)


def _dask(tasks, run, *, workers, scheduler):
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ImportError("workers=/scheduler= need Dask distributed: "
                          "pip install 'femflow[dask]'") from exc
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures, shared = {}, {}
        for name, args in tasks:
            # an array shared by every pair (the mask) goes to the workers once, not per task
            args = tuple(shared.setdefault(id(a), client.scatter(a, broadcast=True))
                         if hasattr(a, "nbytes") else a for a in args)
            fut = client.submit(run, *args, pure=False, key=f"femflow-pair-{name}-"
                                + uuid.uuid4().hex[:8])
            futures[fut] = name
        for fut in as_completed(futures):
            name = futures.pop(fut)
            try:
                out = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker fails one pair only
                out = (None, {"status": "failed", "error": f"{type(exc).__name__}: {exc}",
                              "seconds": None})
            fut.release()
            yield name, out
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------- batch
def _check_options(method: str, options: dict) -> None:
    from .estimators import METHODS

    if not isinstance(method, str) or method.lower() not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {sorted(METHODS)}")
    if "progress" in options:
        raise ValueError("option 'progress' is not supported in a batch; pass "
                         "progress=callable(done, total, name, record) to batch itself")


def _mask_of(mask):
    """(mask array or None, its identity for the manifest: None or a SHA-256)."""
    import hashlib

    import numpy as np

    if mask is None:
        return None, None
    if isinstance(mask, (str, os.PathLike)):
        from .imaging import read_image

        mask = read_image(mask, as_gray=True) > 0.5
    m = np.asarray(mask)
    if m.ndim != 2 or m.dtype.kind not in "biuf":
        raise ValueError(f"mask must be a 2-D boolean array or a mask image, got shape "
                         f"{m.shape} dtype {m.dtype}")
    if m.dtype != bool:
        if not np.all(np.isin(m, (0, 1))):
            raise ValueError("mask must be boolean (True = fluid) or 0/1")
        m = m.astype(bool)
    return m, "sha256:" + hashlib.sha256(np.packbits(m).tobytes()
                                         + str(m.shape).encode()).hexdigest()


def _frames_of(pattern) -> list[str]:
    if isinstance(pattern, (list, tuple)):
        frames = [str(p) for p in pattern]
        missing = [p for p in frames if not Path(p).is_file()]
        if missing:
            raise FileNotFoundError(f"frame file(s) not found: {', '.join(missing[:3])}")
        return frames
    if not isinstance(pattern, (str, os.PathLike)):
        raise TypeError(f"pattern must be a glob string or a list of files, got "
                        f"{type(pattern).__name__}")
    frames = natural_sort(p for p in _glob.glob(os.fspath(pattern)) if Path(p).is_file())
    if not frames:
        raise FileNotFoundError(f"no files match {os.fspath(pattern)!r}; quote the pattern so "
                                "the shell does not expand it, e.g. \"rec/*.tif\"")
    return frames


def batch(pattern, outdir, *, method: str = "horn-schunck", pairing: str = "consecutive",
          format: str = "nc", workers: int | None = None, scheduler: str | None = None,
          scale: float | None = None, dt: float | None = None, y_up: bool = False,
          as_gray: bool = False, mask=None, time_series: bool = True, progress=None,
          **options) -> BatchResult:
    """Estimate every frame pair of a recording into ``outdir`` (resumable).

    Parameters
    ----------
    pattern : str or list of paths
        Glob of the frames (natural sort), e.g. ``"rec/B*.tif"``, or the
        frame files in order.
    outdir : str or Path
        Output folder (created).  Holds one result per pair, named after the
        first frame's stem, ``manifest.json`` and the time series.
    method : str
        Any method of :data:`femflow.METHODS`.
    pairing : {"consecutive", "pairs"}
        ``(k, k+1)`` for a time-resolved recording; ``(0, 1), (2, 3), …`` for
        a double-frame camera.
    format : {"nc", "vtu", "xdmf", "npz"}
        Result file format (see :func:`femflow.io.save_flow`).
    workers : int, optional
        Start a local Dask cluster with this many single-threaded worker
        processes (``workers=1`` or ``None`` without ``scheduler``: serial).
    scheduler : str, optional
        Address of a running Dask scheduler, e.g. ``"tcp://host:8786"``.
    scale, dt, y_up
        Units and orientation of the written files (m/px, s/frame, y up;
        see :class:`femflow.io.Export`).
    as_gray : bool
        Convert colour frames to gray values.
    mask : (H, W) bool array or path of a mask image, optional
        One mask for every pair (True / white = fluid), as in
        :func:`femflow.estimate`.
    time_series : bool
        Also write ``timeseries.nc`` and ``timeseries.xdmf`` of every
        finished pair.
    progress : callable, optional
        ``progress(done, total, name, record)`` after each pair (the CLI
        draws its progress bar with it); the numerics stay silent.
    **options
        Keyword options of the method (as for :func:`femflow.estimate`).

    Returns
    -------
    BatchResult
    """
    from . import io

    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if scheduler is not None and workers not in (None, 1):
        raise ValueError("give either workers= (a local cluster) or scheduler= (an existing "
                         "one), not both")
    if scheduler is not None and not isinstance(scheduler, str):
        raise TypeError(f"scheduler must be an address string, got {type(scheduler).__name__}")
    if progress is not None and not callable(progress):
        raise TypeError("progress must be a callable progress(done, total, name, record)")
    method = str(method).lower() if isinstance(method, str) else method
    _check_options(method, options)
    export = io.Export(scale=scale, dt=dt, y_up=y_up)
    mask, mask_id = _mask_of(mask)
    frames = _frames_of(pattern)
    pairs = frame_pairs(frames, pairing)
    names = [Path(frames[i]).stem for i, _ in pairs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"first frames share the stem(s) {dup[:3]}; result files are named "
                         "after it: match frames of one folder, with distinct names")
    clash = sorted(set(names) & _RESERVED_STEMS)
    if clash:
        raise ValueError(f"a frame named {clash[0]!r} would overwrite the batch's own file; "
                         "rename the frame")

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    config = _json_safe({"method": method, "options": options, "pairing": pairing,
                         "format": format, "as_gray": bool(as_gray), "mask": mask_id,
                         "export": json.loads(export.to_json())})
    mpath = outdir / MANIFEST
    old = {}
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ValueError(f"{mpath} is unreadable ({exc}); move it away to start over") from exc
        if old.get("config") != config:
            raise ValueError(f"{outdir} holds a batch with other settings ({old.get('config')}); "
                             "use a new output folder or delete the old results")
    shutil.rmtree(outdir / TMPDIR, ignore_errors=True)  # what a killed run left behind
    for stale in outdir.glob(f".{MANIFEST}.*.tmp"):
        stale.unlink(missing_ok=True)

    from . import __version__

    manifest = {"femflow_version": __version__, "config": config,
                "pattern": os.fspath(pattern) if not isinstance(pattern, (list, tuple))
                else None, "frames": len(frames), "pairs": {}}
    old_pairs = old.get("pairs", {})
    result = BatchResult(outdir=outdir, manifest=manifest)
    tasks = []
    for (i, j), name in zip(pairs, names, strict=True):
        entry = {"frame1": frames[i], "frame2": frames[j], "index": i,
                 "output": _companions(name, format)[-1]}
        if _result_exists(outdir, name, format):
            prev = old_pairs.get(name, {})
            entry.update({k: v for k, v in prev.items() if k not in entry} if
                         prev.get("status") == "done" else {"status": "done", "seconds": None,
                                                             "note": "result found on resume"})
            entry["status"] = "done"
            result.skipped.append(name)
        else:
            entry["status"] = "pending"
            tasks.append((name, (frames[i], frames[j], method, dict(options), bool(as_gray),
                                 mask)))
        manifest["pairs"][name] = entry
    _write_json_atomic(mpath, manifest)
    log.info("batch: %d pairs, %d finished earlier, %d to do", len(pairs), len(result.skipped),
             len(tasks))

    if workers in (None, 1) and scheduler is None:
        results = _serial(tasks, _estimate_pair)
    else:
        results = _dask(tasks, _estimate_pair, workers=workers, scheduler=scheduler)
    total, count = len(tasks), 0
    for name, (flow, record) in results:
        entry = manifest["pairs"][name]
        if flow is not None:
            try:
                _save_atomic(lambda p, f=flow: io.save_flow(f, p, export=export), outdir, name,
                             format)
            except Exception as exc:  # noqa: BLE001 - an unwritable result fails its pair
                record = dict(record, status="failed", error=f"{type(exc).__name__}: {exc}")
        entry.update(_json_safe(record))
        (result.done if entry["status"] == "done" else result.failed).append(name)
        _write_json_atomic(mpath, manifest)
        count += 1
        if progress is not None:
            progress(count, total, name, entry)

    if time_series:
        result.series = _write_series(outdir, manifest, format, export)
        manifest["series"] = [p.name for p in result.series]
        _write_json_atomic(mpath, manifest)
    try:
        (outdir / TMPDIR).rmdir()
    except OSError:  # not empty (another process) or already gone
        pass
    return result


def _write_series(outdir: Path, manifest: dict, fmt: str, export) -> list:
    """Gather the finished results into timeseries.nc and timeseries.xdmf."""
    from . import io

    done = sorted(((e["index"], name) for name, e in manifest["pairs"].items()
                   if e["status"] == "done"))
    if not done:
        return []
    idx = [i for i, _ in done]
    times = [i * export.dt for i in idx] if export.dt is not None else idx
    files = [manifest["pairs"][n]["output"] for _, n in done]
    written = []
    for suffix in (".nc", ".xdmf"):
        def flows():
            for _, n in done:
                yield io.load_flow(outdir / manifest["pairs"][n]["output"])

        def writer(p, suffix=suffix):
            io.save_series(flows(), p, times=times, names=files, export=export)

        try:
            _save_atomic(writer, outdir, SERIES_STEM, suffix[1:])
        except ValueError as exc:  # e.g. frames of different sizes
            log.warning("no %s time series: %s", suffix, exc)
            manifest.setdefault("series_errors", {})[suffix] = str(exc)
            continue
        written.append(outdir / (SERIES_STEM + suffix))
    return written
