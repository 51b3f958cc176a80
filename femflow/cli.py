"""The ``femflow`` command: estimate, batch, track, synth, demo.

Examples::

    femflow demo                                   # built-in pair -> result.vtu, result.png
    femflow estimate A.tif B.tif -o out.vtu --plot out.png
    femflow estimate A.tif B.tif --method cross-correlation --window 64,32,16 --overlap 32,16,8
    femflow synth --flow rotation --size 257 --out pair/
    femflow track p1.csv p2.csv -o tracks.vtu
    femflow batch "rec/*.tif" -o out/ --format nc --scale 1e-5 --dt 1e-3 --workers 4
    femflow estimate-sequence "frames/*.tif" --method vorticity-transport -o out/

Every bad input is answered with one line on stderr and exit status 2; the
traceback is shown only with ``-v``.

Axes: x = column, y = row pointing down; u along x, v along y, px/frame at
the frame-1 pixel centres (stated in every file written).
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main"]

log = logging.getLogger("femflow")

_FLOWS = ("rotation", "uniform", "lamb-oseen", "sinusoidal", "poiseuille")


def _smoothness(text: str):
    """``--smoothness``: a number, or ``auto`` (chosen per pair by Horn–Schunck)."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'auto', got {text!r}") from None


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from exc


def _number_or_word(flag: str, word: str, kind=int):
    """argparse type of ``flag``: ``word``, or a positive number of type ``kind``
    (an integer ≥ 1, or a finite float > 0)."""
    what = "a positive integer" if kind is int else "a positive number"

    def parse(text: str) -> int | float | str:
        if text.lower() == word:
            return word
        try:
            x = kind(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(
                f"{flag} takes {what} or '{word}', got {text!r}") from exc
        if not x > 0 or x == float("inf"):
            raise argparse.ArgumentTypeError(f"{flag} takes {what} or '{word}', got {text!r}")
        return x
    return parse


_warps = _number_or_word("--warps", "auto")
_tikhonov_steps = _number_or_word("--tikhonov-steps", "auto")
_coarse_robust = _number_or_word("--coarse-robust", "none", float)
_robust_data = _number_or_word("--robust-data", "none", float)
_integration = _number_or_word("--integration", "none", float)


def _progress_bar(quiet: bool):
    """A tqdm bar as ``progress(done, total)`` callback (None when quiet)."""
    if quiet:
        return None, lambda: None
    from tqdm import tqdm

    state: dict = {}

    def progress(done: int, total: int) -> None:
        if "bar" not in state:
            state["bar"] = tqdm(total=total, desc="estimating", unit="step", file=sys.stderr,
                                leave=False)
        bar = state["bar"]
        grew = total != bar.total  # more work appeared (extra finest levels, Tikhonov steps)
        bar.total = total
        bar.update(done - bar.n)
        if grew:
            bar.refresh()  # tqdm redraws at most every 0.1 s: show the new total now

    def close() -> None:
        if "bar" in state:
            state["bar"].close()

    return progress, close


#: the dense methods with a wall condition at the bodies of --mask (``boundary=``)
WALL_METHODS = ("horn-schunck", "second-order", "div-curl", "stokes")
#: the dense methods with the local repair of unreliable regions (``repair=``)
REPAIR_METHODS = ("horn-schunck", "second-order", "div-curl")
#: options of ``estimate`` that only the dense methods take
DENSE_FLAGS = ("smoothness", "brightness", "levels", "scale_space", "max_displacement", "warps",
               "coarse_robust", "robust_data", "tikhonov_steps", "no_repair", "integration")


def _method_options(args) -> dict:
    opts: dict = {}
    if args.method == "cross-correlation":
        if args.boundary is not None:
            raise ValueError(f"--boundary applies only to --method {', '.join(WALL_METHODS)}")
        given = [name for name in DENSE_FLAGS if getattr(args, name, None) not in (None, False)]
        if given:  # refused, not ignored
            flags = ", ".join("--" + name.replace("_", "-") for name in given)
            raise ValueError(f"{flags} appl{'ies' if len(given) == 1 else 'y'} only to the "
                             "dense methods, not to --method cross-correlation")
        if args.window:
            opts["window_sizes"] = args.window
        if args.overlap:
            opts["overlaps"] = args.overlap
        if args.peak_fit:
            opts["peak_fit"] = args.peak_fit
        if args.no_deformation:
            opts["deformation"] = False
        if args.no_validation:
            opts["validation"] = False
        if args.median_threshold is not None:
            opts["median_threshold"] = args.median_threshold
        if args.s2n_threshold is not None:
            opts["s2n_threshold"] = args.s2n_threshold
        return opts
    for name in ("smoothness", "levels", "scale_space", "max_displacement", "warps"):
        val = getattr(args, name)
        if val is not None:
            opts[name] = val
    if args.brightness is not None:
        opts["brightness"] = None if args.brightness <= 0 else args.brightness
    if args.coarse_robust is not None:
        if args.method != "horn-schunck":
            raise ValueError("--coarse-robust applies only to --method horn-schunck")
        opts["coarse_robust"] = None if args.coarse_robust == "none" else args.coarse_robust
    if args.integration is not None:
        if args.method != "horn-schunck":
            raise ValueError("--integration applies only to --method horn-schunck")
        opts["integration"] = None if args.integration == "none" else args.integration
    if args.robust_data is not None:
        if args.method not in WALL_METHODS:  # the dense methods on the shared driver
            raise ValueError(f"--robust-data applies only to --method {', '.join(WALL_METHODS)}")
        opts["robust_data"] = None if args.robust_data == "none" else args.robust_data
    if args.tikhonov_steps is not None:
        if args.method not in ("horn-schunck", "stokes"):
            raise ValueError("--tikhonov-steps applies only to --method horn-schunck or stokes")
        if args.method == "stokes" and args.tikhonov_steps == "auto":
            raise ValueError("--tikhonov-steps auto applies only to --method horn-schunck "
                             "(stokes takes an integer)")
        opts["tikhonov_steps"] = args.tikhonov_steps
    if args.boundary is not None:
        if args.method not in WALL_METHODS:
            raise ValueError(f"--boundary applies only to --method {', '.join(WALL_METHODS)}")
        opts["boundary"] = args.boundary
    if getattr(args, "no_repair", False):
        if args.method not in REPAIR_METHODS:
            raise ValueError(f"--no-repair applies only to --method {', '.join(REPAIR_METHODS)}")
        opts["repair"] = False
    cc_only = (args.window, args.overlap, args.peak_fit, args.no_deformation, args.no_validation,
               args.median_threshold, args.s2n_threshold)
    if any(a not in (None, False) for a in cc_only):
        raise ValueError("--window/--overlap/--peak-fit/--no-deformation/--no-validation/"
                         "--median-threshold/--s2n-threshold apply only to "
                         "--method cross-correlation")
    return opts


def _run_estimate(im1, im2, method: str, opts: dict, *, mask=None, quiet=False):
    import femflow as ff
    from femflow.estimators import METHODS, _resolve

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {sorted(METHODS)}")
    fn = _resolve(METHODS, method)
    progress, close = _progress_bar(quiet)
    if "progress" in inspect.signature(fn).parameters and progress is not None:
        opts = dict(opts, progress=progress)
    try:
        return ff.estimate(im1, im2, method=method, mask=mask, **opts)
    finally:
        close()


def _export(args) -> dict:
    return {"scale": getattr(args, "scale", None), "dt": getattr(args, "dt", None),
            "y_up": bool(getattr(args, "y_up", False))}


def _write_outputs(flow, out: Path | None, plot: Path | None, export=None) -> list[Path]:
    written = []
    if out is not None:
        written.append(flow.save(out, **(export or {})))
    if plot is not None:
        from femflow import plot as fplot

        if fplot.offscreen_rendering_available():
            if "pressure" in flow.fields:  # Optical Stokes Flow: pressure + velocity glyphs
                written.append(fplot.pressure_figure(flow, plot))
            else:
                written.append(fplot.speed_figure(flow, plot))
        else:  # no OpenGL: fall back to matplotlib rather than fail
            log.warning("off-screen VTK rendering unavailable; writing a matplotlib quiver plot")
            fplot.quiver_plot(flow, plot)
            written.append(Path(plot))
        if "confidence" in flow.fields:  # the panel that says where the field can be trusted
            cpath = Path(plot).with_name(Path(plot).stem + "_confidence.png")
            fplot.confidence_figure(flow, cpath)
            written.append(cpath)
    return written


def _check_outputs(args) -> None:
    """Refuse a bad output path or unit before any work (not after a long estimate)."""
    from femflow import io

    io.Export(**{k: v for k, v in _export(args).items()})
    for path, allowed in ((args.output, io.FLOW_SUFFIXES), (args.plot, (".png",))):
        if path is None:
            continue
        if path.suffix.lower() not in allowed:
            raise ValueError(f"cannot write {path.name!r}: unknown suffix {path.suffix!r}; "
                             f"supported: {', '.join(allowed)}")
        if not path.parent.exists():
            raise ValueError(f"directory {str(path.parent)!r} does not exist; create it first")


def cmd_estimate(args) -> int:
    from femflow.imaging import read_image

    _check_outputs(args)

    im1 = read_image(args.frame1, as_gray=args.gray)
    im2 = read_image(args.frame2, as_gray=args.gray)
    mask = None
    if args.mask:
        mask = read_image(args.mask, as_gray=True) > 0.5
    t0 = time.perf_counter()
    flow = _run_estimate(im1, im2, args.method, _method_options(args), mask=mask,
                         quiet=args.quiet)
    dt = time.perf_counter() - t0
    written = _write_outputs(flow, args.output, args.plot, _export(args))
    print(f"{args.method}: {flow.shape[1]}x{flow.shape[0]} px in {dt:.2f} s, "
          f"mean |u| = {flow.magnitude.mean():.4f} px/frame, "
          f"converged = {flow.info.get('converged', True)}")
    q = flow.info.get("quality")
    if q:  # where the field can be trusted, in one line (the details: flow.info["quality"])
        regions = q.get("unreliable_regions", [])
        print(f"confidence: mean {q['mean_confidence']:.2f}, "
              f"{100 * q['low_confidence_fraction']:.0f} % of the pixels below 0.5, "
              f"{len(regions)} unreliable region(s)"
              + (f" ({100 * q['unreliable_fraction']:.1f} % of the image)" if regions else ""))
    for p in written:
        print(f"wrote {p}")
    return 0


def cmd_batch(args) -> int:
    import femflow as ff

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        state = {"failed": 0}

        def progress(done, total, name, record):
            nonlocal bar
            if bar is None:
                bar = tqdm(total=total, desc="pairs", unit="pair", file=sys.stderr)
            state["failed"] += record["status"] != "done"
            bar.set_postfix(failed=state["failed"], last=name, refresh=False)
            bar.update(done - bar.n)
    else:
        progress = None
    try:
        res = ff.batch(args.pattern, args.output, method=args.method, pairing=args.pairing,
                       format=args.format, workers=args.workers, scheduler=args.scheduler,
                       as_gray=args.gray, mask=args.mask, time_series=not args.no_series,
                       progress=progress,
                       **_export(args), **_method_options(args))
    finally:
        if bar is not None:
            bar.close()
    pairs = res.manifest["pairs"]
    print(f"batch {args.method}: {len(pairs)} pairs: {len(res.done)} computed, "
          f"{len(res.skipped)} finished earlier, {len(res.failed)} failed; "
          f"manifest {res.outdir / 'manifest.json'}")
    for name in res.failed:
        print(f"  failed {name}: {pairs[name].get('error')}", file=sys.stderr)
    for p in res.series:
        print(f"wrote {p}")
    return 0 if not res.failed else 1


def _synthetic_flow(name: str, size: int):
    from femflow import flows

    c = (size - 1) / 2.0
    if name == "rotation":
        # thesis case A scaled to this size: 14.14 px at the corners of 257²
        return flows.Rotation(center=(c, c), rate=10.0 / c, linear=True)
    if name == "uniform":
        return flows.Uniform(2.3, -1.4)
    if name == "lamb-oseen":
        return flows.LambOseen(center=(c, c), circulation=400.0, core_radius=size / 8.0)
    if name == "sinusoidal":
        return flows.Sinusoidal(amplitude=2.0, wavelength=size / 4.0)
    if name == "poiseuille":
        return flows.Poiseuille(height=size, dpdx=-1e-3 * (257.0 / size) ** 2, mu=1.0)
    raise ValueError(f"unknown flow {name!r}; choose one of {_FLOWS}")


def cmd_synth(args) -> int:
    from femflow.imaging import synthetic, write_image

    field = _synthetic_flow(args.flow, args.size)
    pair = synthetic.make_pair((args.size, args.size), field, ppp=args.ppp,
                               diameter=args.diameter, noise=args.noise, seed=args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_image(out / "frame1.tif", pair.im1, bits=args.bits)
    write_image(out / "frame2.tif", pair.im2, bits=args.bits)
    from femflow.flow import CONVENTIONS

    np.savez(out / "truth.npz", u=pair.u, v=pair.v, conventions=CONVENTIONS, flow=repr(field))
    print(f"wrote {out / 'frame1.tif'}, {out / 'frame2.tif'}, {out / 'truth.npz'} "
          f"(max |u| = {np.hypot(pair.u, pair.v).max():.3f} px)")
    return 0


def demo_pair(size: int = 257, seed: int = 2006):
    """The built-in demo pair: thesis rotation case A (257², 14.14 px at the corners)."""
    from femflow import flows
    from femflow.imaging import synthetic

    field = flows.Rotation.thesis_case_a() if size == 257 else _synthetic_flow("rotation", size)
    return synthetic.make_pair((size, size), field, ppp=0.05, diameter=3.0, seed=seed)


def cmd_demo(args) -> int:
    from femflow import metrics

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pair = demo_pair(args.size)
    print(f"demo: synthetic particle pair {args.size}x{args.size}, rotation "
          f"(max {np.hypot(pair.u, pair.v).max():.2f} px), method {args.method}")
    t0 = time.perf_counter()
    flow = _run_estimate(pair.im1, pair.im2, args.method, {}, quiet=args.quiet)
    dt = time.perf_counter() - t0
    written = _write_outputs(flow, out / "result.vtu", out / "result.png")
    b = 8  # a border strip where particles leave the image is reported separately
    inner = np.zeros(flow.shape, bool)
    inner[b:-b, b:-b] = True
    s_all = metrics.summary(flow.u, flow.v, pair.u, pair.v)
    s_in = metrics.summary(flow.u, flow.v, pair.u, pair.v, mask=inner)
    print(f"estimated in {dt:.2f} s; error against the known truth:")
    print(f"  mean endpoint error {s_all['endpoint_mean']:.4f} px "
          f"(interior {s_in['endpoint_mean']:.4f} px), RMS {s_all['rms']:.4f} px, "
          f"angular {s_all['angular_mean']:.3f} deg")
    for p in written:
        print(f"wrote {p}")
    (out / "demo_error.json").write_text(json.dumps({"all": s_all, "interior": s_in,
                                                     "seconds": dt}, indent=2))
    return 0


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}") from exc


def cmd_track(args) -> int:
    from femflow import ptv

    opts = {k: getattr(args, k) for k in ("smoothness", "alpha", "initial_outliers",
                                          "inlier_step", "max_distance", "max_iter")
            if getattr(args, k) is not None}
    if args.initial_displacement is not None:
        opts["initial_displacement"] = np.asarray(args.initial_displacement)
    if args.no_unique:
        opts["unique"] = False
    if args.no_predictor:
        opts["predictor"] = None
    detect = {k: v for k, v in (("method", args.detect), ("diameter", args.diameter),
                                ("mask_size", args.mask_size), ("threshold", args.threshold))
              if v is not None}
    if len(args.points) < 2:
        raise ValueError("femflow track needs at least two point files or images")
    if len(args.points) == 2:
        res = ptv.track_files(args.points[0], args.points[1], **detect, **opts)
        p1 = res.info["points1"]
        n = len(p1)
        matched = int(np.count_nonzero(res.target >= 0))
        print(f"tracked {n} particles: {matched} matched ({100.0 * matched / max(n, 1):.1f} %), "
              f"{res.info.get('iterations', '?')} iterations, "
              f"converged = {res.info.get('converged', True)}")
        if args.output:
            print(f"wrote {ptv.save_tracks(args.output, p1, res, points2=res.info['points2'])}")
        return 0
    frames = [ptv.load_points_file(p, detect_options=detect) for p in args.points]
    if args.temporal is not None:
        opts["temporal"] = args.temporal
    seq = ptv.track_sequence(frames, **opts)
    full = int(np.count_nonzero((seq.tracks >= 0).all(axis=1)))
    print(f"tracked {len(frames)} frames: {seq.tracks.shape[0]} tracks, {full} through every frame")
    if args.output:
        print(f"wrote {ptv.save_tracks(args.output, frames, seq)}")
    return 0


def _add_method_options(e) -> None:
    """Tuning options shared by estimate and batch."""
    e.add_argument("--smoothness", type=_smoothness,
                   help="λ (default 5e-3), or 'auto' (horn-schunck: GCV per pair)")
    e.add_argument("--brightness", type=float, help="μ of the brightness field b (0 = off)")
    e.add_argument("--levels", type=int, help="pyramid levels (default automatic)")
    e.add_argument("--scale-space", type=int, dest="scale_space", help="scale-space steps")
    e.add_argument("--max-displacement", type=float, dest="max_displacement",
                   help="upper bound of the displacement in px (sets the pyramid depth)")
    e.add_argument("--warps", type=_warps,
                   help="warps per scale-space step: an integer, or 'auto' (the default of the "
                        "dense methods but vorticity: re-warp the coarser levels while the "
                        "field moves)")
    e.add_argument("--coarse-robust", type=_coarse_robust, dest="coarse_robust",
                   help="horn-schunck: ε of the coarse levels' robust regulariser relative to "
                        "the field's RMS gradient (default 2.0), or 'none' (quadratic "
                        "everywhere, the thesis)")
    e.add_argument("--integration", type=_integration,
                   help="horn-schunck: σ (px) of the integrated data term, each pixel's "
                        "constraint a local least-squares fit (default 2; pointwise with "
                        "--smoothness auto), or 'none' (the pointwise term, the thesis)")
    e.add_argument("--robust-data", type=_robust_data, dest="robust_data",
                   help="ε² (px²) of the finest level's robust data term, which discounts "
                        "particles without a partner (horn-schunck, div-curl, second-order, "
                        "stokes: default 0.3), or 'none' (the quadratic data term, the "
                        "thesis)")
    e.add_argument("--no-repair", dest="no_repair", action="store_true",
                   help="horn-schunck, div-curl, second-order: skip the local repair of "
                        "unreliable regions (the plain coarse-to-fine estimate; faster where "
                        "regions are flagged)")
    e.add_argument("--tikhonov-steps", type=_tikhonov_steps, dest="tikhonov_steps",
                   help="horn-schunck: 'auto' (the default: a second step of iterated Tikhonov "
                        "on the finest level, kept where it moved the field coherently against "
                        "the image noise) or an integer number of steps (1 = the plain "
                        "estimate); stokes: an integer (default 2)")
    e.add_argument("--boundary", choices=("auto", "natural", "no-slip"),
                   help="horn-schunck, second-order, div-curl, stokes: wall condition at the "
                        "bodies of --mask: a free (natural) or an at-rest (no-slip) wall, or auto "
                        "(the frames choose per body; the default for horn-schunck and "
                        "second-order, natural for the others)")
    e.add_argument("--window", type=_ints, help="cross-correlation windows, e.g. 64,32,16")
    e.add_argument("--overlap", type=_ints, help="cross-correlation overlaps, e.g. 32,16,8")
    e.add_argument("--peak-fit", dest="peak_fit", choices=("gaussian", "parabolic", "centroid"),
                   help="cross-correlation sub-pixel peak fit (default gaussian)")
    e.add_argument("--no-deformation", dest="no_deformation", action="store_true",
                   help="cross-correlation: window offset only, no window deformation")
    e.add_argument("--no-validation", dest="no_validation", action="store_true",
                   help="cross-correlation: no normalised median test")
    e.add_argument("--median-threshold", dest="median_threshold", type=float,
                   help="cross-correlation: normalised median test threshold (default 2)")
    e.add_argument("--s2n-threshold", dest="s2n_threshold", type=float,
                   help="cross-correlation: reject vectors below this peak ratio")


def _add_export_options(e) -> None:
    e.add_argument("--scale", type=float, help="m per px: coordinates in m, velocity in m/s "
                   "with --dt")
    e.add_argument("--dt", type=float, help="s per frame interval: velocities per second")
    e.add_argument("--y-up", dest="y_up", action="store_true",
                   help="physical axes with y up (ParaView's default view shows the image)")


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``femflow: error: …``) instead of usage + message."""

    def error(self, message: str):
        self.exit(2, f"femflow: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _sequence_files(patterns: list[str]) -> list[Path]:
    """Frame files from shell-expanded names or quoted glob patterns, in sorted order."""
    import glob

    files: list[Path] = []
    for pat in patterns:
        if any(c in pat for c in "*?["):
            hits = sorted(glob.glob(pat))
            if not hits:
                raise FileNotFoundError(f"no file matches {pat!r}")
            files.extend(Path(h) for h in hits)
        else:
            files.append(Path(pat))
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise FileNotFoundError(f"frame file(s) not found: {missing[:5]}")
    return files


def cmd_estimate_sequence(args) -> int:
    import femflow as ff
    from femflow.io import save_series

    files = _sequence_files(args.frames)
    opts: dict = {}
    if args.method == "vorticity-transport":
        for name in ("mode", "initial", "viscosity", "divergence"):
            val = getattr(args, name)
            if val is not None:
                opts[name] = val
    elif any(getattr(args, n) is not None for n in ("mode", "initial", "viscosity",
                                                      "divergence")):
        raise ValueError("--mode/--initial/--viscosity/--divergence apply only to "
                         "--method vorticity-transport")
    for name in ("smoothness", "levels", "scale_space", "max_displacement"):
        val = getattr(args, name)
        if val is not None:
            opts[name] = val
    out = args.output
    out.mkdir(parents=True, exist_ok=True)
    names = [str(f) for f in files]
    flows = ff.estimate_sequence(names, method=args.method, **opts)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=max(len(files) - 1, 0), desc="pairs", unit="pair", file=sys.stderr,
                   leave=False)
    written = 0
    t0 = time.perf_counter()
    def saved():  # each pair's own file as it comes, then on into the series (streamed)
        nonlocal written
        for k, flow in enumerate(flows):
            flow.save(out / f"{files[k].stem}.{args.format}")
            written += 1
            if bar is not None:
                bar.update(1)
            yield flow

    save_series(saved(), out / "sequence.xdmf", times=np.arange(len(files) - 1, dtype=float),
                time_units="frame")
    if bar is not None:
        bar.close()
    print(f"{args.method}: {written} pairs in {time.perf_counter() - t0:.1f} s -> "
          f"{out}/ (*.{args.format}, sequence.xdmf)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from femflow.flow import CONVENTIONS

    p = _Parser(prog="femflow", description=__doc__.split("\n")[0],
                                epilog="Conventions: " + CONVENTIONS)
    p.add_argument("-v", "--verbose", action="store_true",
                   help="log solver progress; show the traceback of an error")
    common = _Parser(add_help=False)
    common.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                        help="log solver progress; show the traceback of an error")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("estimate", help="dense displacement field of an image pair",
                       parents=[common])
    e.add_argument("frame1", type=Path)
    e.add_argument("frame2", type=Path)
    e.add_argument("--method", default="horn-schunck")
    e.add_argument("-o", "--output", type=Path, help="result file (.vtu .xdmf .nc .npz)")
    e.add_argument("--plot", type=Path, help="PNG figure (speed + glyphs)")
    e.add_argument("--mask", help="mask image (white = fluid)")
    e.add_argument("--gray", action="store_true", help="convert RGB files to gray values")
    _add_method_options(e)
    _add_export_options(e)
    e.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_estimate)

    bt = sub.add_parser("batch", help="every frame pair of a recording (resumable, Dask)",
                        parents=[common])
    bt.add_argument("pattern", help='glob of the frames in quotes, e.g. "rec/*.tif" '
                    "(natural sort)")
    bt.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    bt.add_argument("--pairing", choices=("consecutive", "pairs"), default="consecutive",
                    help="(k, k+1) or (0,1),(2,3)… for double-frame cameras")
    bt.add_argument("--method", default="horn-schunck")
    bt.add_argument("--format", choices=("nc", "vtu", "xdmf", "npz"), default="nc")
    bt.add_argument("--workers", type=int, help="local Dask cluster with N worker processes")
    bt.add_argument("--scheduler", help="address of a running Dask scheduler "
                    "(tcp://host:8786)")
    bt.add_argument("--gray", action="store_true", help="convert RGB files to gray values")
    bt.add_argument("--mask", help="one mask image for every pair (white = fluid)")
    bt.add_argument("--no-series", dest="no_series", action="store_true",
                    help="do not write timeseries.nc / timeseries.xdmf")
    _add_method_options(bt)
    _add_export_options(bt)
    bt.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    bt.set_defaults(func=cmd_batch)

    d = sub.add_parser("demo", help="estimate a built-in synthetic pair and write results",
                       parents=[common])
    d.add_argument("--out", default=".", help="output folder (default: current)")
    d.add_argument("--size", type=int, default=257)
    d.add_argument("--method", default="horn-schunck")
    d.add_argument("-q", "--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("synth", help="write a synthetic particle image pair and its truth",
                       parents=[common])
    s.add_argument("--flow", choices=_FLOWS, default="rotation")
    s.add_argument("--size", type=int, default=257)
    s.add_argument("--ppp", type=float, default=0.05, help="particles per pixel")
    s.add_argument("--diameter", type=float, default=3.0, help="particle diameter (px)")
    s.add_argument("--noise", type=float, default=0.0, help="noise std in %% of the peak")
    s.add_argument("--bits", type=int, choices=(8, 16), default=8)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default="synthetic-pair")
    s.set_defaults(func=cmd_synth)

    t = sub.add_parser("track", help="particle tracking over point files (csv/npz) or images",
                       parents=[common])
    t.add_argument("points", nargs="+", help="two files (a pair) or more (a sequence)")
    t.add_argument("-o", "--output", type=Path, help="VTK file of vectors/tracks (.vtp/.vtu)")
    t.add_argument("--smoothness", type=float, help="λ of the P1 smoothness prior (0.1)")
    t.add_argument("--alpha", type=float, help="α of the local deformation step (0.8)")
    t.add_argument("--initial-outliers", dest="initial_outliers", type=float,
                   help="outlier fraction at the start of the schedule (0.5; 0.75 with "
                        "--no-predictor)")
    t.add_argument("--inlier-step", dest="inlier_step", type=float,
                   help="inlier fraction admitted per iteration (0.05; 0.001 with "
                        "--no-predictor)")
    t.add_argument("--max-distance", dest="max_distance", type=float,
                   help="cap of the matching cut-off (same units as the points)")
    t.add_argument("--initial-displacement", dest="initial_displacement", type=_floats,
                   help="initial guess DX,DY[,DZ] (needed when frames are far apart)")
    t.add_argument("--max-iter", dest="max_iter", type=int)
    t.add_argument("--no-unique", dest="no_unique", action="store_true",
                   help="allow several particles to claim one frame-2 particle")
    t.add_argument("--no-predictor", dest="no_predictor", action="store_true",
                   help="skip the large-displacement correlation predictor (thesis algorithm)")
    t.add_argument("--temporal", type=float, help="λ_t of a sequence (10)")
    t.add_argument("--detect", choices=("mask-correlation", "region-growing"),
                   help="detection method when the files are images")
    t.add_argument("--diameter", type=float, help="particle diameter for detection (px)")
    t.add_argument("--mask-size", dest="mask_size", type=int, choices=(3, 5, 7))
    t.add_argument("--threshold", type=float, help="detection threshold")
    t.set_defaults(func=cmd_track)

    q = sub.add_parser("estimate-sequence",
                       help="one result per consecutive frame pair + an XDMF time series")
    q.add_argument("frames", nargs="+", help='frame files or a quoted pattern "frames/*.tif"')
    q.add_argument("--method", default="vorticity-transport",
                   help="vorticity-transport (default) or any pair method")
    q.add_argument("-o", "--output", type=Path, default=Path("."), help="output folder")
    q.add_argument("--format", choices=("npz", "vtu", "nc", "xdmf"), default="npz",
                   help="format of the per-pair results (default npz)")
    q.add_argument("--mode", choices=("online", "smoothing"),
                   help="vorticity transport: on-line (default) or forward-backward")
    q.add_argument("--initial", choices=("horn-schunck", "zero"), help="ω of the first pair")
    q.add_argument("--viscosity", type=float, help="ν of the transport, px²/frame (1)")
    q.add_argument("--divergence", choices=("exact", "relaxed"), help="∇·u = 0 or penalised")
    q.add_argument("--smoothness", type=float, help="λ (5e-3)")
    q.add_argument("--levels", type=int, help="pyramid levels (default automatic)")
    q.add_argument("--scale-space", type=int, dest="scale_space", help="scale-space steps")
    q.add_argument("--max-displacement", type=float, dest="max_displacement")
    q.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    q.set_defaults(func=cmd_estimate_sequence)
    return p


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, (ValueError, TypeError, OSError)):
        return text
    return f"{type(exc).__name__}: {text}"


def main(argv=None) -> int:
    """Run the command; every error is one line on stderr (exit 2), a traceback only with -v."""
    parser = build_parser()
    args = parser.parse_args(argv)
    verbose = getattr(args, "verbose", False)
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("femflow: interrupted", file=sys.stderr)
        return 130
    except SystemExit:
        raise
    except Exception as exc:  # noqa: BLE001 - the CLI never shows a traceback without -v
        if verbose:
            import traceback

            traceback.print_exc()
        print(f"femflow: error: {_one_line(exc)}" + ("" if verbose else " (-v for details)"),
              file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
