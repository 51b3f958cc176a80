"""Time, peak memory and accuracy of femflow's Horn–Schunck against correlation PIV and TV-L1.

A full *default* estimate ``ff.estimate(im1, im2, method="horn-schunck")``
(R+S, 5 scale-space steps, automatic pyramid depth, λ = 5·10⁻³, back-warp)
on two kinds of synthetic particle pairs (ppp 0.04, d = 3 px), 256² … 1024²
(and 2048² with ``--large``):

* ``vortices`` — the pair users meet: two counter-rotating Lamb–Oseen
  vortices (core radius n/12, peak swirl 3.4 px) plus a drift (1.5, 1.0) px,
  max |u| ≈ 6.3 px, clean images;
* ``gentle`` — a slow rotation (max ≈ 2.8 px) plus a uniform shift
  (2.3, −1.4) px, 2 % noise.

Peers on the same pairs in the same run: OpenPIV windef (3 passes 64/32/16
px, 50 % overlap, window deformation; ``correlation_openpiv.openpiv_windef``),
femflow's own cross-correlation (``method="cross-correlation"``, defaults)
and scikit-image TV-L1 (defaults).

Every (pair, tool, size) runs in its own subprocess with OPENBLAS_NUM_THREADS
= OMP_NUM_THREADS = 1.  The subprocess imports its tool first, builds the
pair, and then reports for the estimate alone the wall time, the CPU time
(``time.process_time``: on a shared machine the fairer of the two), the peak
resident set size of the estimate (the kernel's peak counter is reset once the
pair is built, ``/proc/self/clear_refs``, so the figure includes what is
resident then — interpreter, libraries, frames and truth — but not the pair's
generation) and its increase during the estimate, and the mean endpoint error
against the truth (4-px border excluded).  Scaling exponent p of ``t ∝ N^p``
(N = pixels, CPU time) by ``np.polyfit(log N, log t, 1)``.

``python studies/benchmarks/bench_horn_schunck.py [--large]`` writes its
section of docs/horn_schunck.md.  A subset (``--sizes 256,512 --tools
femflow,openpiv --pairs vortices``) only prints its table.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
MARK = "bench_horn_schunck"
TOOLS = ("femflow", "openpiv", "femflow-cc", "tvl1")
PAIRS = ("vortices", "gentle")
#: smallest size OpenPIV windef 64/32/16 runs on (it fails with 3 × 3 first-pass windows)
OPENPIV_MIN = 256
LABELS = {"femflow": "femflow H&S R+S (default)", "openpiv": "OpenPIV windef 64/32/16",
          "femflow-cc": "femflow cross-correlation", "tvl1": "skimage TV-L1"}


def vortex_pair_displacement(n: int):
    """Two counter-rotating Lamb–Oseen vortices plus drift on an n × n image (max ≈ 6.3 px)."""
    import femflow as ff

    rc = n / 12.0
    gamma = 3.4 * 2 * math.pi * rc / 0.6382  # peak swirl 3.4 px (u_θ max = 0.638 Γ / 2π r_c)
    a = ff.flows.LambOseen(center=(0.35 * n, 0.45 * n), circulation=gamma, core_radius=rc)
    b = ff.flows.LambOseen(center=(0.65 * n, 0.55 * n), circulation=-gamma, core_radius=rc)

    def disp(x, y):
        ax, ay = a.displacement(x, y)
        bx, by = b.displacement(x, y)
        return ax + bx + 1.5, ay + by + 1.0

    return disp


def _pair(n: int, kind: str = "gentle", seed: int = 0):
    import femflow as ff
    from femflow.imaging.synthetic import make_pair

    if kind == "vortices":
        return make_pair((n, n), vortex_pair_displacement(n), ppp=0.04, diameter=3.0,
                         noise=0.0, seed=seed)
    if kind != "gentle":
        raise ValueError(f"unknown pair {kind!r}; choose one of {PAIRS}")
    c = (n - 1) / 2
    rot = ff.flows.Rotation(center=(c, c), rate=2.0 / n)

    def disp(x, y):
        dx, dy = rot.displacement(x, y)
        return dx + 2.3, dy - 1.4

    return make_pair((n, n), disp, ppp=0.04, diameter=3.0, noise=2.0, seed=seed)


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter of this process (Linux ≥ 4.0); False if unavailable."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _peak_rss_kib(reset: bool) -> int:
    """Peak resident set size (KiB): VmHWM since the reset, else ``ru_maxrss`` of the process."""
    import resource

    if reset:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _worker(tool: str, n: int, kind: str = "gentle") -> dict:
    """Run one estimate in this process; return time, memory and accuracy."""
    import time

    import femflow as ff

    sys.path.insert(0, str(HERE.parents[1]))
    if tool == "femflow":
        from femflow.estimators import horn_schunck  # noqa: F401  (imports outside the timing)
    elif tool == "femflow-cc":
        from femflow.estimators import correlation  # noqa: F401
    elif tool == "tvl1":
        from hs_common import tvl1
    elif tool == "openpiv":
        import correlation_openpiv as peer
    else:
        raise ValueError(f"unknown tool {tool!r}; choose one of {TOOLS}")
    pair = _pair(n, kind)
    im1, im2, tu, tv = pair.im1, pair.im2, pair.u, pair.v
    del pair
    reset = _reset_peak_rss()  # the pair's generation must not count as the estimate's peak
    before = _peak_rss_kib(reset)
    t0, c0 = time.perf_counter(), time.process_time()
    if tool == "femflow":
        f = ff.estimate(im1, im2, method="horn-schunck")
        u, v = f.u, f.v
    elif tool == "femflow-cc":
        f = ff.estimate(im1, im2, method="cross-correlation")
        u, v = f.u, f.v
    elif tool == "tvl1":
        u, v, _ = tvl1(im1, im2)
    else:
        res = peer.openpiv_windef(im1, im2, window_sizes=(64, 32, 16))
        u, v = peer.dense(res, im1.shape)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = _peak_rss_kib(reset)
    sel = np.zeros(im1.shape, bool)
    sel[4:-4, 4:-4] = True
    err = np.hypot(u - tu, v - tv)[sel]
    return {"tool": tool, "n": n, "pair": kind, "seconds": seconds, "cpu": cpu,
            "peak_mib": peak / 1024.0, "delta_mib": (peak - before) / 1024.0,
            "endpoint_mean": float(np.nanmean(err))}


def _spawn(tool: str, n: int, kind: str, timeout: float) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(HERE), "--worker", tool, str(n), kind], env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{tool} at {n}² ({kind}) failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def fit_exponent(ns, seconds) -> float:
    """p of ``t ∝ N^p`` with N = n² pixels (``np.polyfit(log N, log t, 1)``)."""
    npx = np.asarray(ns, dtype=np.float64) ** 2
    return float(np.polyfit(np.log(npx), np.log(np.asarray(seconds, dtype=np.float64)), 1)[0])


def run(*, sizes: tuple = (256, 512, 1024), tools: tuple = TOOLS, pairs: tuple = PAIRS,
        large: bool = False, timeout: float = 3600.0) -> dict:
    """Time and memory of every tool at every size on every pair (one subprocess each).

    ``large`` adds 2048² on the first pair (not for TV-L1).

    Returns
    -------
    dict
        ``{"rows": {pair: {tool: {n: record}}}, "exponent": {pair: {tool: p}},
        "sizes": [...]}``; p is fitted to the CPU times.
    """
    rows: dict = {k: {t: {} for t in tools} for k in pairs}
    for kind in pairs:
        # 2048² (``large``) on the first pair only: minutes per run, the scaling is the point
        kind_sizes = tuple(sizes) + ((2048,) if large and kind == pairs[0]
                                     and 2048 not in sizes else ())
        for n in kind_sizes:
            for tool in tools:
                if tool == "openpiv" and n < OPENPIV_MIN:
                    continue  # windef's spline predictor needs > 3 first-pass windows per axis
                if tool == "tvl1" and n > 1024:
                    continue  # minutes per pair at 2048², no new information
                rows[kind][tool][n] = _spawn(tool, n, kind, timeout)
    exps = {k: {t: fit_exponent(list(r), [x["cpu"] for x in r.values()])
                for t, r in rk.items() if len(r) >= 2} for k, rk in rows.items()}
    all_sizes = sorted({n for rk in rows.values() for r in rk.values() for n in r})
    return {"rows": rows, "exponent": exps, "sizes": all_sizes}


def to_markdown(res: dict) -> str:
    out = ["One subprocess per run, OPENBLAS_NUM_THREADS = 1, on a shared 2-core machine "
           "under load from other jobs (absolute times pessimistic and noisy; the ratios "
           "between tools measured in the same run are the point).  Cells: CPU time (s) / "
           "wall time (s) / peak RSS (MiB, whole process; +increase during the estimate) / "
           "mean endpoint error (px).", ""]
    for kind, rows in res["rows"].items():
        tools = [t for t in rows if rows[t]]
        peers = [t for t in tools if t != "femflow"]
        out += [f"**Pair `{kind}`**", "",
                "| size | " + " | ".join(LABELS[t] for t in tools)
                + "".join(f" | femflow / {t} (CPU)" for t in peers if "femflow" in tools) + " |",
                "|---|" + "---|" * (len(tools) + (len(peers) if "femflow" in tools else 0))]
        for n in res["sizes"]:
            cells = []
            for t in tools:
                r = rows[t].get(n)
                cells.append("—" if r is None else
                             f"{r['cpu']:.2f} / {r['seconds']:.2f} / {r['peak_mib']:.0f} "
                             f"(+{r['delta_mib']:.0f}) / {r['endpoint_mean']:.3f}")
            if "femflow" in tools:
                for t in peers:
                    a, b = rows["femflow"].get(n), rows[t].get(n)
                    cells.append("—" if a is None or b is None else
                                 f"{a['cpu'] / b['cpu']:.1f}×")
            out.append(f"| {n}² | " + " | ".join(cells) + " |")
        out += ["", "Fitted scaling exponent p (CPU t ∝ N^p, N = pixels): "
                + ", ".join(f"{LABELS[t]} {p:.2f}" for t, p in res["exponent"][kind].items())
                + ".", ""]
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    if len(sys.argv) >= 5 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(sys.argv[2], int(sys.argv[3]), sys.argv[4])))
        sys.exit(0)
    import argparse

    sys.path.insert(0, str(HERE.parents[1]))
    from hs_common import DOCS, write_section

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--large", action="store_true", help="add 2048² on the first pair")
    ap.add_argument("--sizes", default="256,512,1024", help="comma-separated image sizes")
    ap.add_argument("--tools", default=",".join(TOOLS), help=f"subset of {TOOLS}")
    ap.add_argument("--pairs", default=",".join(PAIRS), help=f"subset of {PAIRS}")
    args = ap.parse_args()
    sizes = tuple(int(x) for x in args.sizes.split(","))
    tools, pairs = tuple(args.tools.split(",")), tuple(args.pairs.split(","))
    for name, got, allowed in (("tools", tools, TOOLS), ("pairs", pairs, PAIRS)):
        if not set(got) <= set(allowed):
            ap.error(f"--{name} must be a subset of {allowed}, got {got}")
    result = run(sizes=sizes, tools=tools, pairs=pairs, large=args.large)
    text = to_markdown(result)
    if (sizes, tools, pairs) == ((256, 512, 1024), TOOLS, PAIRS):
        write_section(DOCS, MARK, text)  # only the full run replaces the docs' section
    print(text)
