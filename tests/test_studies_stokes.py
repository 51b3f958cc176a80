"""Small versions of the Optical Stokes Flow studies (docs/stokes.md).

They assert what the full studies show, not their numbers: on a Poiseuille pair the
Stokes estimate beats default H&S and the integrated force in the Ω₀ bands at the
plates acts against the flow (friction); the benchmark script runs and reports its
solve counts (timings are measured, never asserted).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

STUDIES = Path(__file__).resolve().parents[1] / "studies"
sys.path.insert(0, str(STUDIES))
sys.path.insert(0, str(STUDIES / "benchmarks"))

import bench_stokes  # noqa: E402
import stokes_analytic  # noqa: E402


def test_poiseuille_study_small():
    r = stokes_analytic.run("poiseuille", scale=0.25, seed=3, with_penalised=False)
    om = r["omega0"]
    assert om["rms"] < r["hs"]["rms"], (om["rms"], r["hs"]["rms"])
    assert len(om["friction_per_length"]) == 2
    assert all(f < 0 for f in om["friction_per_length"])  # against the flow (+x)
    assert r["shape"] == (65, 65)


def test_benchmark_runs_small():
    res = bench_stokes.run(sizes=(48,))
    s = res["results"][48]["stokes"]
    assert s["direct_solves"] > 0 and s["optimizer"] == ["direct"]
    lb = res["results"][48]["stokes-lbfgs"]
    assert lb["state_solves"] > 0 and lb["adjoint_solves"] > 0 and lb["direct_solves"] == 0
    table = bench_stokes.to_markdown(res)
    assert "| 48² | stokes (direct) |" in table and "| 48² | stokes-lbfgs (lbfgs) |" in table


def test_robustness_study_small():
    """Noise and out-of-plane studies run small; every method gives a finite error below
    the motion's size, and the tables name every row."""
    import stokes_robustness

    # 77²: a 51² image caps the pyramid at two levels, short of its 8-px motion (H&S 1.2 px
    # RMS with the finest level's λ on the coarse level, 2.2 px with 0.4 λ)
    rows = stokes_robustness.noise_study(scale=0.3, levels=(0.0, 25.0))
    assert [r["noise"] for r in rows] == [0.0, 25.0]
    assert all(0 < r["stokes"] < 2.0 and 0 < r["hs"] < 2.0 for r in rows)
    assert "| 25 |" in stokes_robustness._noise_table(rows)
    res = stokes_robustness.out_of_plane_study(n=72, betas=(1e-1,))
    assert set(res["rows"]) == {"cross-correlation", "horn-schunck", "stokes", "stokes β=0.1"}
    assert all(0 < v < 1.5 for v in res["rows"].values()), res
    assert "| stokes β=0.1 |" in stokes_robustness._oop_table(res)


def test_turbulence_study_small():
    """The turbulence comparison runs small (96² crop): every method's EPE is finite and
    below the motion's size, and the table carries the thesis row and the optimiser."""
    import stokes_turbulence

    r = stokes_turbulence.run(seed=3, n=96)
    assert set(r) >= {"hs", "hs1", "stokes", "cc", "second", "epe_ratio", "vorticity_ratio",
                      "epe_ratio_1"}
    assert all(0 < r[k]["epe"] < 3.0 for k in ("hs", "hs1", "stokes", "cc", "second"))
    assert r["epe_ratio_1"] == pytest.approx(r["stokes"]["epe"] / r["hs1"]["epe"])
    table = stokes_turbulence._table([r])
    assert "*thesis, Cemagref pair*" in table and "Cemagref-like seed 3, 96²" in table
    assert "(direct)" in table


def test_passive_scalar_study_small():
    """A passive-scalar pair (96² crop, ℓ = 4 px): the truth is the particle pair's, the
    texture carries no particles, and the ranking of the full study holds — Stokes below
    H&S, both below cross-correlation (thesis Fig. 5.25: correlation fails on dye images)."""
    import numpy as np
    import stokes_turbulence

    pair = stokes_turbulence.scalar_pair(seed=3, correlation_length=4.0)
    truth = stokes_turbulence.T.cemagref_like_pair(seed=3)
    assert np.array_equal(pair.u, truth.u) and np.array_equal(pair.v, truth.v)
    assert not np.allclose(pair.im1, truth.im1)
    r = stokes_turbulence.run(seed=3, n=96, pair=pair, label="scalar",
                              extra={"hs_small": ("horn-schunck", {"smoothness": 1e-3})})
    r["correlation_length"] = 4.0
    assert r["stokes"]["epe"] < r["hs"]["epe"] < r["cc"]["epe"], r
    table = stokes_turbulence._scalar_table([r])
    assert "| scalar | 4 |" in table and f"{r['hs_small']['epe']:.4f}" in table


def test_tikhonov_study_small():
    """The iterated-Tikhonov study on a 64² crop: every step count runs, GCV chooses an α
    within its range for each, and the table has one row per pair."""
    import stokes_turbulence

    from femflow.estimators import stokes

    rows = stokes_turbulence.tikhonov_study(seeds=(3,), n=64, steps=(1, 2), dns=False)
    r = rows[0]
    for k in (1, 2):
        rec = r[f"steps {k}"]
        assert 0 < rec["epe"] < r["hs"]["epe"]
        assert stokes.AUTO_RANGE[0] <= rec["alpha"] <= stokes.AUTO_RANGE[1]
    table = stokes_turbulence._tikhonov_table(rows, steps=(1, 2))
    assert table.count("\n") == 3 and "2 steps" in table
