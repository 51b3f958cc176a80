"""Wall time and peak memory of femflow's cross-correlation PIV vs OpenPIV windef.

Identical settings on synthetic particle pairs of 256², 512² and 1024²
(ppp 0.04, d = 3 px, uniform shift + rotation): 64→32→16 px windows, 50 %
overlap, normalised circular correlation, Gaussian fit, symmetric cubic
deformation, normalised median test with replacement, peak-to-peak s2n.
Both run in the same process one after the other; the best of ``repeat``
runs is reported, with the ratio femflow/OpenPIV and the scaling exponent
``t ∝ N^p`` (N = pixels) fitted by ``np.polyfit(log N, log t, 1)``.  Peak
memory is measured with :mod:`tracemalloc` in a separate run (numpy
allocations are traced).  femflow uses ``scipy.fft`` with ``workers=-1``
(and, in a second column, ``workers=1``); OpenPIV 0.26 calls scipy.fft
single-threaded.
"""

from __future__ import annotations

import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

import femflow as ff

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import correlation_openpiv as peer  # noqa: E402  (the OpenPIV runner of the study)

MARK = "bench_correlation"


def _pair(n: int, seed: int = 0):
    from femflow.imaging.synthetic import make_pair

    c = (n - 1) / 2
    rot = ff.flows.Rotation(center=(c, c), rate=4.0 / n)

    def disp(x, y):
        dx, dy = rot.displacement(x, y)
        return dx + 2.3, dy - 1.4

    return make_pair((n, n), disp, ppp=0.04, diameter=3.0, noise=2.0, seed=seed)


def _best(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _peak_mib(fn):
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def run(*, sizes=(256, 512, 1024), repeat: int = 3, window_sizes=(64, 32, 16),
        memory: bool = True) -> dict:
    """Time per pair for both codes; returns per-size rows and fitted exponents."""
    rows = []
    for n in sizes:
        p = _pair(n)

        def f_fn(a=p.im1, b=p.im2, workers=-1):
            return ff.estimate(a, b, method="cross-correlation", window_sizes=window_sizes,
                               center=False, median_epsilon=0.2, workers=workers)

        def f1_fn(a=p.im1, b=p.im2):
            return f_fn(a, b, workers=1)

        def o_fn(a=p.im1, b=p.im2):
            return peer.openpiv_windef(a, b, window_sizes=window_sizes)

        f_fn()  # warm-up (imports, FFT plans)
        o_fn()
        tf, to = _best(f_fn, repeat), _best(o_fn, repeat)
        t1 = _best(f1_fn, repeat)
        row = dict(size=n, t_femflow=tf, t_openpiv=to, ratio=tf / to, t_femflow_1=t1,
                   ratio_1=t1 / to)
        if memory:
            row["mem_femflow"] = _peak_mib(f_fn)
            row["mem_openpiv"] = _peak_mib(o_fn)
        rows.append(row)
    npx = np.array([r["size"] ** 2 for r in rows], float)
    out = dict(rows=rows)
    if len(rows) > 1:
        for key in ("femflow", "openpiv"):
            t = np.array([r[f"t_{key}"] for r in rows])
            out[f"exponent_{key}"] = float(np.polyfit(np.log(npx), np.log(t), 1)[0])
    return out


def to_markdown(res: dict) -> str:
    mem = "mem_femflow" in res["rows"][0]
    head = ("| size | femflow s | OpenPIV s | ratio femflow/OpenPIV | femflow 1 FFT thread s | "
            "ratio (1 thread) |")
    sep = "|---|---|---|---|---|---|"
    if mem:
        head += " peak MiB femflow | peak MiB OpenPIV |"
        sep += "---|---|"
    lines = ["### Time per pair (64→32→16 px, 50 %, identical settings; best of 3)", "",
             head, sep]
    for r in res["rows"]:
        line = (f"| {r['size']}² | {r['t_femflow']:.3f} | {r['t_openpiv']:.3f} | "
                f"{r['ratio']:.2f} | {r['t_femflow_1']:.3f} | {r['ratio_1']:.2f} |")
        if mem:
            line += f" {r['mem_femflow']:.0f} | {r['mem_openpiv']:.0f} |"
        lines.append(line)
    if "exponent_femflow" in res:
        lines += ["", f"Scaling t ∝ N^p (N = pixels): femflow p = {res['exponent_femflow']:.2f}, "
                  f"OpenPIV p = {res['exponent_openpiv']:.2f}."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    result = run()
    doc = Path(__file__).resolve().parents[2] / "docs" / "correlation.md"
    peer.write_section(doc, MARK, to_markdown(result))
    print(to_markdown(result))
