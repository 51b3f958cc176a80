"""Benchmark: variational PTV vs trackpy linking — wall time, cost growth, peak memory.

Two families of frame pairs, both tools on the same points in the same
process, one after the other:

* **small motion** — the 3-D jet-shear set (:func:`femflow.ptv.synthetic.jet_shear_3d`,
  ≤ 0.36 mean spacings per frame, the view grows with N so the spacing stays
  that of the 3,500-particle study set), N = 2,000 … 100,000: the issue's
  "20,000 3-D particles" case and the cost exponent p of t ∝ N^p
  (``np.polyfit(log N, log t, 1)``); and the 20,000-particle pair with 10 %
  of the particles lost in each frame (partners missing);
* **large motion** — the held-out 3-D ABC flow at 0.75 mean spacings with
  10 % of the particles lost per frame, and the 2-D vortex + jet at 1.25
  spacings with 5 % lost (trackpy's search range: 1.2 × the true peak
  displacement, an oracle setting).

Reported per row: wall time of VAR (``ff.ptv.track`` defaults: predictor +
variational matching) split into predictor / mesh / nearest neighbours /
FEM solve, trackpy's wall time, the ratio, the same for the CPU time of the
process (less sensitive to other jobs), yield / reliability of both, and
the peak resident memory of one call of each tool in a fresh process
(the high-water mark VmHWM, reset just before the call, minus the resident
size then, and the whole process' peak; a warm process reuses freed pages
and its high-water mark remembers earlier calls).  Times are the minimum
over ``repeat`` calls of each tool, alternating, so a burst of load from
other jobs does not decide a ratio; no tracing is active while timing
(measured: tracemalloc slowed trackpy's Python-level allocations 3.7×, VAR
1.25×, on 20,000 3-D particles).  Timings are never asserted in tests.
"""

from __future__ import annotations

import os

# single-threaded BLAS for both tools (shared 2-core machine)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

import femflow as ff  # noqa: E402
from femflow.ptv import synthetic  # noqa: E402
from femflow.ptv.predictor import mean_spacing  # noqa: E402


def _small(n: int, seed: int, loss: float = 0.0):
    size = int(round(256 * (n / 3500) ** (1 / 3)))
    ps = synthetic.jet_shear_3d(n_particles=n, n_frames=2, size=size, seed=seed)
    if not loss:
        return ps.pair(0, 1), 7.0
    rng = np.random.default_rng(seed + 1)
    a, ia = synthetic.remove_random(ps.frames[0], ps.ids[0], loss, rng=rng)
    b, ib = synthetic.remove_random(ps.frames[1], ps.ids[1], loss, rng=rng)
    return (a, b, synthetic.true_targets(ia, ib)), 7.0


def _large(d: int, n: int, seed: int):
    if d == 2:
        size = int(round(512 * np.sqrt(n / 4000)))
        s = size / np.sqrt(0.95 * n)
        ps = synthetic.vortex_jet_2d(size=size, n_particles=n, max_displacement=1.25 * s,
                                     loss=0.05, seed=seed)
    else:
        size = int(round(256 * (n / 10000) ** (1 / 3)))
        s = size / (0.9 * n) ** (1 / 3)
        ps = synthetic.abc_flow_3d(size=size, n_particles=n, max_displacement=0.75 * s,
                                   loss=0.10, seed=seed)
    p1, p2, truth = ps.pair(0, 1)
    ok = truth >= 0
    dmax = float(np.max(np.linalg.norm(p2[truth[ok]] - p1[ok], axis=1)))
    return (p1, p2, truth), 1.2 * dmax


def _rss() -> int:
    """Resident set size of this process in bytes (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _hwm() -> int:
    """Peak resident set size (VmHWM) of this process in bytes (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def _child_peak(tool: str, p1, p2, sr, conn) -> None:
    """Run one call in this (fresh) process; send its peak RSS above the start, bytes."""
    # first-call costs (lazy imports, caches) before the baseline, as in the timed runs
    (w1, w2, _), wsr = _small(500, 0)
    if tool == "var":
        ff.ptv.track(w1, w2)
    else:
        ff.ptv.trackpy_link(w1, w2, search_range=wsr)
    import gc

    gc.collect()
    try:                # reset the high-water mark to the current RSS (Linux >= 4.0)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    base = _rss()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if tool == "var":
            ff.ptv.track(p1, p2)
        else:
            ff.ptv.trackpy_link(p1, p2, search_range=sr)
    peak = _hwm()
    conn.send((max(peak - base, 0), peak))
    conn.close()


def _peak_rss(tool: str, p1, p2, sr) -> tuple[float, float]:
    """Peak resident memory of one call in a fresh process: (above its start, total), MiB.

    A fresh (spawned) process per call, because a warm process reuses freed pages and
    its high-water mark remembers earlier calls.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_peak, args=(tool, p1, p2, sr, b))
    proc.start()
    extra, total = a.recv()
    proc.join()
    return extra / 2**20, total / 2**20


def _timed(fn):
    """(result, wall time, CPU time of this process) of one call."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        return out, time.perf_counter() - t0, time.process_time() - c0


def _row(kind, d, p1, p2, truth, sr, repeat):
    var = lambda: ff.ptv.track(p1, p2)  # noqa: E731
    tpk = lambda: ff.ptv.trackpy_link(p1, p2, search_range=sr)  # noqa: E731
    t_var = t_tp = c_var = c_tp = np.inf
    for _ in range(repeat):             # alternate the tools; keep each one's fastest call
        m, t, c = _timed(var)
        t_var, c_var = min(t_var, t), min(c_var, c)
        if t == t_var:
            tm = dict(m.info["timings"])
        tp, t, c = _timed(tpk)
        t_tp, c_tp = min(t_tp, t), min(c_tp, c)
    mem_var, rss_var = _peak_rss("var", p1, p2, sr)
    mem_tp, rss_tp = _peak_rss("trackpy", p1, p2, sr)
    sv, st = ff.ptv.scores(m.target, truth), ff.ptv.scores(tp.target, truth)
    ok = truth >= 0
    peak = np.max(np.linalg.norm(p2[truth[ok]] - p1[ok], axis=1)) / mean_spacing(p1)
    return {"kind": kind, "d": d, "n": len(p1), "peak_spacings": float(peak),
            "var_s": t_var, "trackpy_s": t_tp, "ratio": t_var / t_tp,
            "var_cpu_s": c_var, "trackpy_cpu_s": c_tp, "cpu_ratio": c_var / c_tp,
            "iterations": m.info["iterations"], "predictor": m.info["predictor"]["method"],
            "predictor_s": tm.get("predictor", 0.0),
            "mesh_s": tm["mesh_assembly"], "nn_s": tm["nn_query"], "solve_s": tm["solve"],
            "var": (100 * sv["yield"], 100 * sv["reliability"]),
            "trackpy": (100 * st["yield"], 100 * st["reliability"]),
            "var_mb": mem_var, "trackpy_mb": mem_tp, "var_rss_mb": rss_var,
            "trackpy_rss_mb": rss_tp}


def run(*, counts=(2000, 5000, 10000, 20000, 50000, 100000), lossy=(20000,),
        large=((2, 4000), (3, 10000)), seed: int = 0, repeat: int = 3) -> dict:
    import trackpy  # noqa: F401 - import outside the timed region (it takes seconds)

    (w1, w2, _), wsr = _small(500, seed)       # warm-up: first-call costs of both tools
    ff.ptv.track(w1, w2)
    ff.ptv.trackpy_link(w1, w2, search_range=wsr)
    rows = []
    for n in counts:
        (p1, p2, truth), sr = _small(n, seed)
        rows.append(_row("small motion, jet shear", 3, p1, p2, truth, sr, repeat))
    for n in lossy:
        (p1, p2, truth), sr = _small(n, seed, loss=0.10)
        rows.append(_row("small motion, jet shear, 10 % lost", 3, p1, p2, truth, sr, repeat))
    for d, n in large:
        (p1, p2, truth), sr = _large(d, n, seed)
        rows.append(_row("large motion, " + ("vortex+jet" if d == 2 else "ABC"), d, p1, p2,
                         truth, sr, repeat))
    small = [r for r in rows if r["kind"] == "small motion, jet shear"]
    fits = {}
    if len(small) >= 2:
        n = np.array([r["n"] for r in small], float)
        for key in ("var_s", "trackpy_s", "var_cpu_s", "trackpy_cpu_s"):
            t = np.array([r[key] for r in small])
            fits[key] = float(np.polyfit(np.log(n), np.log(t), 1)[0])
    return {"rows": rows, "exponents": fits}


def to_markdown(res: dict) -> str:
    lines = ["# Benchmark: variational PTV vs trackpy", "",
             "One frame pair per row, both tools in the same process; VAR = `ff.ptv.track` "
             "defaults (predictor + variational matching on the Q1 grid). Times in s: the "
             "fastest of 3 alternating calls of each tool, single-threaded BLAS, no tracing "
             "while timing, on a shared 2-core machine under load from other jobs (absolute "
             "times vary by 2× with the load; the ratio of the two tools in the same row is "
             "the meaningful number). CPU: the same calls' CPU time of the (single-threaded) "
             "process, less sensitive to other jobs than wall time. Memory: peak resident "
             "memory of one call in a fresh process above its resident size before the call "
             "(in brackets: the whole "
             "process' peak RSS, Python and libraries included), MiB. Predictor: "
             "`nn-consensus` = the small-motion shortcut, `point-correlation` = the "
             "correlation passes.", "",
             "| case | d | N | peak disp / s | VAR s | trackpy s | VAR / trackpy "
             "| CPU: VAR / trackpy | predictor "
             "| predictor s | mesh s | NN s | solve s | VAR E_Y / E_R | trackpy E_Y / E_R "
             "| VAR MiB | trackpy MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['kind']} | {r['d']} | {r['n']} | {r['peak_spacings']:.2f} | "
                     f"{r['var_s']:.2f} | {r['trackpy_s']:.2f} | {r['ratio']:.2f} | "
                     f"{r['var_cpu_s']:.2f} / {r['trackpy_cpu_s']:.2f} = {r['cpu_ratio']:.2f} | "
                     f"{r['predictor']} | "
                     f"{r['predictor_s']:.2f} | {r['mesh_s']:.2f} | {r['nn_s']:.2f} | "
                     f"{r['solve_s']:.2f} | {r['var'][0]:.2f} / {r['var'][1]:.2f} | "
                     f"{r['trackpy'][0]:.2f} / {r['trackpy'][1]:.2f} | {r['var_mb']:.0f} "
                     f"({r['var_rss_mb']:.0f}) | {r['trackpy_mb']:.0f} "
                     f"({r['trackpy_rss_mb']:.0f}) |")
    if res["exponents"]:
        small = [r["n"] for r in res["rows"] if r["kind"] == "small motion, jet shear"]
        lines += ["", f"Fitted cost exponents p (t ∝ N^p, small-motion rows, N = {min(small):,}"
                  f" … {max(small):,}, `np.polyfit(log N, log t, 1)`):", ""]
        names = {"var_s": "VAR, wall", "trackpy_s": "trackpy, wall",
                 "var_cpu_s": "VAR, CPU", "trackpy_cpu_s": "trackpy, CPU"}
        for key, p in res["exponents"].items():
            lines.append(f"- {names[key]}: p = {p:.2f}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[2] / "docs" / "bench_ptv.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
