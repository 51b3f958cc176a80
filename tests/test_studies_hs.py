"""Small versions of the Horn–Schunck studies (rotation, combustion, VSJ-like, λ, Quénot, bench).

They assert the physics the full studies show (docs/horn_schunck.md), not
their numbers: the back-warp and the brightness term each cut the error by
a large factor, b reproduces the illumination patch, B helps on the texture
pair, the error is flat in λ around the thesis value, and the benchmark
script runs and reports a fitted scaling exponent (never asserted: timings
are measured, not tested).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
sys.path.insert(0, str(ROOT / "studies" / "benchmarks"))

import bench_horn_schunck  # noqa: E402
import hs_combustion  # noqa: E402
import hs_common  # noqa: E402
import hs_lambda  # noqa: E402
import hs_quenot  # noqa: E402
import hs_rotation  # noqa: E402
import hs_vsj_like  # noqa: E402

needs_data = pytest.mark.skipif(not os.environ.get("FEMFLOW_DATA"),
                                reason="set FEMFLOW_DATA to the benchmark data folder")


def test_rotation_backwarp_and_brightness_small():
    res = hs_rotation.run(size=129, scale_space=2, border=6, sigma=20.0)
    a, b = res["case_a"], res["case_b"]
    # thesis: 0.2795 -> 0.0146 px; full study 0.281 -> 0.012 px
    assert a["no_backwarp"]["endpoint_mean"] > 5 * a["backwarp"]["endpoint_mean"], a
    # thesis RMS 0.254 -> 0.017 px
    assert b["hs"]["rms"] > 5 * b["hsb"]["rms"], b
    assert b["b_corr"] > 0.95 and b["b_rms"] < 0.2 * b["b_peak"], b
    text = hs_rotation.to_markdown(res)
    assert "Case A" in text and "0.2795" in text


def test_combustion_brightness_helps_small():
    res = hs_combustion.run(size=96, scale_space=2, border=6)
    p = res["patch"]
    assert p["H&S R+S+B"]["endpoint_mean"] < 0.5 * p["H&S R+S"]["endpoint_mean"], p
    # without an illumination change both variants are comparable and accurate
    n = res["no_patch"]
    assert n["H&S R+S+B"]["endpoint_mean"] < 1.5 * n["H&S R+S"]["endpoint_mean"] + 0.02, n
    assert "0.585" in hs_combustion.to_markdown(res)


def test_vsj_like_jet_small():
    jet = hs_vsj_like.jet_for(7.4, 256)
    u, v = jet.field((256, 256))
    assert np.isclose(np.hypot(u, v).mean(), 7.4)
    # divergence-free by construction (central differences, interior)
    div = np.gradient(u, axis=1) + np.gradient(v, axis=0)
    assert np.abs(div[4:-4, 4:-4]).max() < 0.02 * np.abs(u).max()
    res = hs_vsj_like.run(cases=("03",), size=96, scale_space=2, with_rs=False, border=6)
    row = res["cases"]["03"]
    assert row["H&S R+S+B"]["relative_l1"] < 0.05, row  # full study (256²): 1.4 %
    assert "| 03 |" in hs_vsj_like.to_markdown(res)


def test_lambda_flat_around_default_small():
    # full study: rotation A 0.016 / 0.012 / 0.013 px at λ = 1e-3 / 5e-3 / 1e-2.  Here the
    # corners move 14 px on 129²: a 12-px border leaves out where their samples leave the
    # frames (measured 0.0168 / 0.0129 / 0.0138 px; with 6 px 0.031 / 0.036 / 0.046, the
    # extrapolated corners, where λ matters; both lower than with mirrored frame borders,
    # 0.021 / 0.016 / 0.015 and 0.058 / 0.049 / 0.053)
    res = hs_lambda.run(lambdas=(1e-3, 5e-3, 1e-2), size=129, quenot=False, scale_space=2,
                        border=12)
    e = [r["endpoint_mean"] for r in res["rotation"]]
    speed = 10.0 * np.sqrt(2.0)
    assert max(e) < 0.01 * speed and max(e) < 1.5 * min(e), e
    assert "**0.005**" in hs_lambda.to_markdown(res)


def test_tvl1_convention():
    c = hs_common.tvl1_convention(size=64)
    assert abs(c["u"] - c["true"][0]) < 0.1 and abs(c["v"] - c["true"][1]) < 0.1, c


def test_benchmark_runs_and_reports():
    res = bench_horn_schunck.run(sizes=(64, 96), tools=("femflow",))
    for kind in bench_horn_schunck.PAIRS:
        rows = res["rows"][kind]["femflow"]
        assert set(rows) == {64, 96}
        # timings and fitted exponents are measured in the benchmark, never asserted here
        assert all(r["endpoint_mean"] < 0.3 for r in rows.values()), rows
    assert "femflow H&S" in bench_horn_schunck.to_markdown(res)
    # the non-gentle pair is what it says: max |u| ≈ 6 px
    pair = bench_horn_schunck._pair(128, "vortices")
    assert 5.5 < np.hypot(pair.u, pair.v).max() < 7.0


@needs_data
def test_quenot_crop_rs_beats_r():
    import femflow as ff

    q = ff.datasets.quenot_cylinders("perfect", frames=(1, 2))
    s = (slice(60, 188), slice(250, 442))  # between the cylinders, up to 10 px/frame
    sel = q.mask[s].copy()
    sel[:16] = sel[-16:] = False  # inflow strips of the crop have no data
    sel[:, :16] = sel[:, -16:] = False
    pair = SimpleNamespace(im1=q.im1[s], im2=q.im2[s], u=q.u[s], v=q.v[s], mask=sel,
                           name="quenot crop")
    hs = {k: v for k, v in hs_common.variants(3, max_displacement=14.0).items()
          if k in ("H&S R", "H&S R+S")}
    res = hs_quenot.evaluate_pair(pair, hs=hs, peers=False)
    assert res["H&S R+S"]["endpoint_mean"] < 0.5 * res["H&S R"]["endpoint_mean"], res
    # the Eulerian truth matches the midpoint field of the symmetric data term
    assert res["H&S R+S"]["endpoint_mean"] < res["H&S R+S frame-1"]["endpoint_mean"], res
