"""Small versions of the vorticity-transport study and its memory benchmark."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
sys.path.insert(0, str(ROOT / "studies" / "benchmarks"))

import bench_vorticity  # noqa: E402
import vorticity_sequence  # noqa: E402


def test_vorticity_study_small():
    online = "vorticity (on-line, ω₀ = H&S)"
    res = vorticity_sequence.run(n=48, n_frames=4, seed=3, methods=("horn-schunck",),
                                 variants=(online,), border=6)
    assert set(res["epe"]) == {"horn-schunck", online}
    assert all(len(e) == 3 for e in res["epe"].values())
    # measured (48², seed 3): H&S 0.89/0.86/0.78, on-line 0.64/0.62/0.60 px
    assert res["epe"][online].mean() < 0.85 * res["epe"]["horn-schunck"].mean()
    assert res["vort_rms"][online].mean() < res["vort_rms"]["horn-schunck"].mean()
    assert "| cost per pair / H&S |" in vorticity_sequence._table(res)


def test_memory_benchmark_small():
    r = bench_vorticity.run(n=24, n_frames=6, warmup=2)
    assert r["pairs"] == 5 and r["rss"].shape == (5,)
    assert np.all(np.isfinite(r["rss"])) and "MB per 100 frames" in bench_vorticity.table(r)
