"""Memory and cost per frame of on-line vorticity-transport estimation over a long sequence.

The on-line mode is a receding horizon: at any time it holds two frames, the
previous pair's midpoint fields and one level's operators, so the memory per
frame must stay flat however long the sequence is.  This benchmark writes a
turbulent particle sequence (:func:`femflow.flows.turbulence.turbulent_sequence`)
to image files, streams the file paths through
``ff.estimate_sequence(..., method="vorticity-transport")``, drops every
yielded flow, and records after each pair

* the resident set size of the process (``/proc/self/statm``, Linux; includes
  the SuperLU factors and pyamg, which tracemalloc does not see),
* the traced Python/numpy heap (tracemalloc, current and peak),
* the wall time of the pair, next to a Horn–Schunck estimate of the same pair.

It reports the least-squares slope of RSS over the frames after a warm-up
(MB per 100 frames) and the spread.

``python studies/benchmarks/bench_vorticity.py [n] [frames]`` prints the table
and writes it into docs/vorticity_benchmark.md.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.flows.turbulence import turbulent_sequence
from femflow.imaging import read_image, write_image


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def run(*, n: int = 64, n_frames: int = 101, seed: int = 77, warmup: int = 5) -> dict:
    """RSS / heap / time per pair of the on-line estimator over ``n_frames`` frames."""
    with tempfile.TemporaryDirectory() as tmp:
        seq = turbulent_sequence(n_frames, n=n, seed=seed)
        paths = []
        for k, fr in enumerate(seq.frames):
            p = Path(tmp) / f"frame{k:04d}.tif"
            write_image(p, fr, bits=16)
            paths.append(str(p))
        del seq
        tracemalloc.start()
        rss, heap, t_vt, t_hs = [], [], [], []
        t0 = time.perf_counter()
        for k, flow in enumerate(ff.estimate_sequence(iter(paths), method="vorticity-transport")):
            t_vt.append(time.perf_counter() - t0)
            del flow
            rss.append(_rss_mb())
            heap.append(tracemalloc.get_traced_memory()[0] / 2**20)
            if k % 10 == 0:  # H&S on the same pair, outside the sequence timing
                tracemalloc.stop()
                a, b = read_image(paths[k]), read_image(paths[k + 1])
                th = time.perf_counter()
                ff.estimate(a, b)
                t_hs.append(time.perf_counter() - th)
                tracemalloc.start()
            t0 = time.perf_counter()
        tracemalloc.stop()
    rss, heap = np.array(rss), np.array(heap)
    k = np.arange(rss.size)
    sel = k >= warmup
    slope = float(np.polyfit(k[sel], rss[sel], 1)[0]) * 100 if sel.sum() > 2 else float("nan")
    hslope = float(np.polyfit(k[sel], heap[sel], 1)[0]) * 100 if sel.sum() > 2 else float("nan")
    return dict(n=n, pairs=int(rss.size), rss=rss, heap=heap, warmup=int(warmup),
                rss_slope_mb_per_100=slope, heap_slope_mb_per_100=hslope,
                rss_spread_mb=float(rss[sel].max() - rss[sel].min()),
                heap_max_mb=float(heap.max()),
                seconds_per_pair=float(np.median(t_vt)), hs_seconds=float(np.median(t_hs)))


def table(r: dict) -> str:
    return "\n".join([
        "| quantity | value |", "|---|---|",
        f"| image size, pairs | {r['n']}², {r['pairs']} |",
        f"| RSS after warm-up: first / last / spread | {r['rss'][r['warmup']]:.1f} / "
        f"{r['rss'][-1]:.1f} / "
        f"{r['rss_spread_mb']:.1f} MB |",
        f"| RSS slope (fit over pairs ≥ {r['warmup']}) | "
        f"{r['rss_slope_mb_per_100']:+.2f} MB per 100 frames |",
        f"| traced heap between pairs: max, slope | {r['heap_max_mb']:.2f} MB, "
        f"{r['heap_slope_mb_per_100']:+.3f} MB per 100 frames |",
        f"| median time per pair, vorticity transport / H&S | {r['seconds_per_pair']:.2f} s / "
        f"{r['hs_seconds']:.2f} s (ratio {r['seconds_per_pair'] / r['hs_seconds']:.1f}) |",
    ])


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 64
    nf = int(sys.argv[2]) if len(sys.argv) > 2 else 101
    res = run(n=n, n_frames=nf)
    text = ("# Vorticity transport: memory per frame (benchmark)\n\n"
            "Written by `studies/benchmarks/bench_vorticity.py`; frames streamed from "
            "files, each flow dropped after it is yielded.\n\n" + table(res) + "\n")
    print(text)
    out = Path(__file__).resolve().parents[2] / "docs" / "vorticity_benchmark.md"
    out.write_text(text)
