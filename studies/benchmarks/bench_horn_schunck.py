"""Wall time and peak memory of femflow's Horn–Schunck vs OpenPIV windef and scikit-image TV-L1.

A full *default* estimate ``ff.estimate(im1, im2, method="horn-schunck")``
(R+S, 5 scale-space steps, automatic pyramid depth, λ = 5·10⁻³, back-warp)
on synthetic particle pairs of 128², 256², 512², 1024² (and 2048² with
``--large``): ppp 0.04, d = 3 px, 2 % noise, a rotation (max ≈ 2.8 px) plus a
uniform shift (2.3, −1.4) px.  Peers on the same pairs in the same run:
OpenPIV windef (3 passes 64/32/16 px, 50 % overlap, window deformation;
``correlation_openpiv.openpiv_windef``; from 256² on: at 128² its
spline predictor fails on the 3 × 3 first-pass grid) and scikit-image TV-L1 (defaults).

Every (tool, size) runs in its own subprocess with OPENBLAS_NUM_THREADS =
OMP_NUM_THREADS = 1; the subprocess reports the wall time of the estimate
alone (pair generation excluded), the peak resident set size
(``resource.getrusage(...).ru_maxrss``) and its increase over the RSS peak
just before the estimate (interpreter, imports and the images).  Also the
mean endpoint error against the truth (4-px border excluded) so that the
speed is read next to the accuracy.  Scaling exponent p of ``t ∝ N^p``
(N = pixels) by ``np.polyfit(log N, log t, 1)``.

``python studies/benchmarks/bench_horn_schunck.py [--large]`` writes its
section of docs/horn_schunck.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
MARK = "bench_horn_schunck"
TOOLS = ("femflow", "openpiv", "tvl1")
#: smallest size OpenPIV windef 64/32/16 runs on (it fails with 3 × 3 first-pass windows)
OPENPIV_MIN = 256
LABELS = {"femflow": "femflow H&S R+S (default)", "openpiv": "OpenPIV windef 64/32/16",
          "tvl1": "skimage TV-L1"}


def _pair(n: int, seed: int = 0):
    import femflow as ff
    from femflow.imaging.synthetic import make_pair

    c = (n - 1) / 2
    rot = ff.flows.Rotation(center=(c, c), rate=2.0 / n)

    def disp(x, y):
        dx, dy = rot.displacement(x, y)
        return dx + 2.3, dy - 1.4

    return make_pair((n, n), disp, ppp=0.04, diameter=3.0, noise=2.0, seed=seed)


def _worker(tool: str, n: int) -> dict:
    """Run one estimate in this process; return time, memory and accuracy."""
    import resource
    import time

    import femflow as ff

    sys.path.insert(0, str(HERE.parents[1]))
    pair = _pair(n)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    if tool == "femflow":
        f = ff.estimate(pair.im1, pair.im2, method="horn-schunck")
        u, v = f.u, f.v
    elif tool == "tvl1":
        from hs_common import tvl1

        u, v, _ = tvl1(pair.im1, pair.im2)
    elif tool == "openpiv":
        import correlation_openpiv as peer

        res = peer.openpiv_windef(pair.im1, pair.im2, window_sizes=(64, 32, 16))
        u, v = peer.dense(res, pair.im1.shape)
    else:
        raise ValueError(f"unknown tool {tool!r}; choose one of {TOOLS}")
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    sel = np.zeros(pair.im1.shape, bool)
    sel[4:-4, 4:-4] = True
    err = float(np.hypot(u - pair.u, v - pair.v)[sel].mean())
    return {"tool": tool, "n": n, "seconds": seconds, "peak_mib": peak / 1024.0,
            "delta_mib": (peak - before) / 1024.0, "endpoint_mean": err}


def _spawn(tool: str, n: int, timeout: float) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, str(HERE), "--worker", tool, str(n)], env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{tool} at {n}² failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def fit_exponent(ns, seconds) -> float:
    """p of ``t ∝ N^p`` with N = n² pixels (``np.polyfit(log N, log t, 1)``)."""
    npx = np.asarray(ns, dtype=np.float64) ** 2
    return float(np.polyfit(np.log(npx), np.log(np.asarray(seconds, dtype=np.float64)), 1)[0])


def run(*, sizes: tuple = (128, 256, 512, 1024), tools: tuple = TOOLS, large: bool = False,
        timeout: float = 3600.0) -> dict:
    """Time and memory of every tool at every size (one subprocess each).

    Returns
    -------
    dict
        ``{"rows": {tool: {n: record}}, "exponent": {tool: p}, "sizes": [...]}``.
    """
    sizes = tuple(sizes) + ((2048,) if large and 2048 not in sizes else ())
    rows: dict = {t: {} for t in tools}
    for n in sizes:
        for tool in tools:
            if tool == "openpiv" and n < OPENPIV_MIN:
                continue  # windef's spline predictor needs > 3 first-pass windows per axis
            rows[tool][n] = _spawn(tool, n, timeout)
    exps = {t: fit_exponent(list(r), [x["seconds"] for x in r.values()])
            for t, r in rows.items() if len(r) >= 2}
    return {"rows": rows, "exponent": exps, "sizes": list(sizes)}


def to_markdown(res: dict) -> str:
    rows = res["rows"]
    tools = list(rows)
    out = ["One subprocess per run, OPENBLAS_NUM_THREADS = 1, shared 2-core machine under "
           "load (absolute times pessimistic; the ratios are the point).", "",
           "| size | " + " | ".join(f"{LABELS[t]} time (s) / peak RSS (MiB) / endpoint (px)"
                                     for t in tools)
           + "".join(f" | femflow / {t}" for t in tools if t != "femflow") + " |",
           "|---|" + "---|" * (len(tools) + sum(t != "femflow" for t in tools))]
    for n in res["sizes"]:
        cells = []
        for t in tools:
            r = rows[t].get(n)
            cells.append("—" if r is None else
                         f"{r['seconds']:.2f} / {r['peak_mib']:.0f} (+{r['delta_mib']:.0f}) / "
                         f"{r['endpoint_mean']:.3f}")
        if "femflow" in rows:
            for t in tools:
                if t == "femflow":
                    continue
                a, b = rows["femflow"].get(n), rows[t].get(n)
                cells.append("—" if a is None or b is None else
                             f"{a['seconds'] / b['seconds']:.1f}×")
        out.append(f"| {n}² | " + " | ".join(cells) + " |")
    out += ["", "Peak RSS: whole process; (+x): increase during the estimate. Fitted scaling "
            "exponent p (t ∝ N^p, N = pixels): "
            + ", ".join(f"{LABELS[t]} {p:.2f}" for t, p in res["exponent"].items()) + ".", ""]
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "--worker":
        print(json.dumps(_worker(sys.argv[2], int(sys.argv[3]))))
        sys.exit(0)
    sys.path.insert(0, str(HERE.parents[1]))
    from hs_common import DOCS, write_section

    result = run(large="--large" in sys.argv)
    text = to_markdown(result)
    write_section(DOCS, MARK, text)
    print(text)
