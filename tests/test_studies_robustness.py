"""Small version of the robustness study (docs/robustness.md).

Asserts what the full study shows, not its numbers: the default estimate
survives a strong illumination patch where the thesis' raw-gray-value H&S
fails, it stays accurate across displacements, and the confidence map ranks
errors and collapses for unrelated frames.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))

import robustness  # noqa: E402


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_illumination_and_displacement_small():
    ill = robustness.illumination_sweep(size=128, amplitudes=(0.0, 0.35), peers=False)
    d, r = ill["35 %"]["femflow default"]["epe"], ill["35 %"]["H&S raw (thesis)"]["epe"]
    # at 128² the σ = 30 px patch covers much of the image: measured 0.0198 px against
    # 0.0062 without the patch (3.2x; 1.5x at 256²); with the frames mirrored at their
    # borders (before extend_pair) 0.0214 against 0.0082 (2.6x; 1.4x at 256²)
    assert d < 0.2 * r and d < 3.5 * ill["0 %"]["femflow default"]["epe"] + 1e-3, ill
    disp = robustness.displacement_sweep(size=128, displacements=(2, 10), peers=False)
    for k, row in disp.items():
        assert row["femflow default"]["epe"] < 0.05 * float(k.split()[0]) + 0.02, disp
    text = robustness.to_markdown({"illumination": ill, "displacement": disp,
                                   "confidence": robustness.confidence_checks(size=128)})
    assert "Illumination sweep" in text and "least / 50 % most" in text


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_real_recording_small_with_the_confident_pixels():
    from femflow import datasets
    if datasets.data_root(required=False) is None:
        pytest.skip("FEMFLOW_DATA is not set")
    res = robustness.real_recordings(["vsj-standard-01"], crop=128)
    (row,) = res.values()
    c = row["femflow default"]["confident"]
    assert 0 < c["share"] <= 1 and c["median"] <= row["femflow default"]["p90"], row
    text = robustness.to_markdown({"real": res})
    assert "Where the map is sure" in text and "vsj-standard-01" in text


def test_confidence_checks_small():
    c = robustness.confidence_checks(size=128)
    assert c["unrelated frames"]["ratio"] <= 0.25 and c["unrelated frames"]["warned"], c
    assert c["seeding hole"]["rank"] >= 10, c
    assert c["large motion, 3 levels"]["rank"] >= 3, c
    assert np.isfinite(c["turbulence pair"]["rank"])


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_noise_heldout_small():
    """Held-out noisy flows (seeds 9000+): the noise weight helps the smooth ones at 10 % noise.

    (At 128² the cellular flow has a 32-px wavelength and 3 px amplitude: every estimate
    fails there, 0.67 px without and 0.51 px with the weight — not asserted; at 256² with a
    64-px wavelength the weight is neutral, docs/robustness.md.)
    """
    rows = robustness.noise_heldout(size=128, noises=(10.0,), peers=False)
    assert len(rows) == 3
    def pair(k):
        return rows[k]["femflow default"]["epe"], rows[k]["default, noise_weight=False"]["epe"]

    # measured 0.158 vs 0.196 px (0.81×; with the quadratic data term 0.163 vs 0.207, 0.79×:
    # the robust data term takes a little of the noise off the data term itself)
    on, off = pair("shear layer, 10 % noise")
    assert on < 0.85 * off, (on, off)
    on, off = pair("vortex pair, 10 % noise")  # measured 0.260 vs 0.311 px (faster at 128²)
    assert on <= 1.02 * off, (on, off)
    assert "Held-out noisy pairs" in robustness.noise_markdown(rows)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_adaptive_warps_default_catches_a_coarse_level_miss():
    """The displacement sweep's 16-px pair (seed 1004): one warp per step left a coarse level
    unconverged (0.153 px); the default warps="auto" re-warps it (0.107 px), at a few extra
    coarse-level warps on a small-motion pair and none on its finest level."""
    import femflow as ff

    p = robustness.vortex_pair(256, 16, 1004)
    sel = robustness.interior(p.u.shape, 24)
    from femflow.estimators.horn_schunck import THESIS_COARSE_LEVELS

    # the warps alone: the thesis' coarse levels and data term, no repair (the robust coarse
    # levels of the default also catch this pair with one warp, and so do the repair and
    # the integrated data term)
    thesis = dict(repair=False, integration=None, **THESIS_COARSE_LEVELS)
    auto = ff.estimate(p.im1, p.im2, **thesis)
    one = ff.estimate(p.im1, p.im2, warps=1, **thesis)
    e_auto = robustness._epe(auto.u, auto.v, p.u, p.v, sel)
    e_one = robustness._epe(one.u, one.v, p.u, p.v, sel)
    assert e_auto < 0.8 * e_one and e_auto < 0.13, (e_auto, e_one)
    assert auto.info["warps"] == "auto" and one.info["warps"] == 1
    small = robustness.vortex_pair(128, 2, 1001)
    f = ff.estimate(small.im1, small.im2, tikhonov_steps=1)  # the warps, not the step
    steps = f.info["steps"]
    fine = [s for s in steps if s["level"] == 0]
    # the extra warps sit on the coarse levels: one warp per scale-space step on the finest
    assert len(fine) == 5 and len(steps) <= 1.4 * f.info["levels"] * 5, [
        (s["level"], s["warp"], s["change"]) for s in steps]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_warps_comparison_small():
    rows = robustness.warps_comparison(size=96, data=False, methods=("horn-schunck",))
    assert len(rows) == 10
    for r in rows.values():
        a, b = r['horn-schunck, warps="auto" (default)'], r["horn-schunck, warps=1"]
        assert b["steps"] <= a["steps"] <= 5 * b["steps"], r
        assert np.isfinite(a["epe"]) and np.isfinite(b["epe"]), r
    text = robustness.warps_markdown(rows)
    assert "CPU ratio" in text and text.count("\n| ") == 11


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_coarse_comparison_small():
    """The coarse-levels section runs small: default against the previous default, a
    patch pair, and its table (at 96² both pyramids are capped at three levels)."""
    p = robustness.vortex_pair(96, 4, 1002)
    pairs = {"vortex drift 4 px": (p.im1, p.im2, p.u, p.v, robustness.interior(p.u.shape, 12))}
    res = robustness.coarse_comparison(size=96, data=False, peers=False, pairs=pairs,
                                       patch_seeds=(1110,), amplitudes=(0.0, 0.2))
    row = res["pairs"]["vortex drift 4 px"]
    assert row["previous"]["levels"] == row["default"]["levels"] == 3, row
    assert row["default"]["epe"] < 0.2 and row["default"]["epe"] < 1.2 * row["previous"]["epe"]
    assert set(res["patches"]) == {(1110, 0.0), (1110, 0.2)}
    # a σ = 30 px patch covers much of a 96² image: 3x at 35 %
    assert res["patches"][1110, 0.2]["default"] < 2.5 * res["patches"][1110, 0.0]["default"]
    text = robustness.coarse_markdown(res)
    assert "| vortex drift 4 px |" in text and "| 20 % |" in text


def test_quenot_motion_check():
    """Frames 2 → 3 of the Quénot sequence follow the straight-line model (each particle
    keeps its displacement), not a second interval of pathline (measured 0.046 / 0.30 px)."""
    from femflow import datasets

    try:
        datasets.quenot_cylinders("perfect", frames=(1, 2))
    except datasets.DataUnavailable as exc:
        pytest.skip(str(exc))
    res = robustness.quenot_motion_check(("perfect",))
    r = res["perfect"]["femflow default"]
    assert r["2→3 vs straight lines"] < 1.5 * r["1→2 vs one interval"] + 0.01, r
    assert r["2→3 vs pathline"] > 3 * r["2→3 vs straight lines"], r
    assert "| perfect | femflow default |" in robustness.motion_markdown(res)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_tvl1_comparison_small():
    """The TV-L1 section on a pair the test makes (the shared pairs need the data)."""
    from femflow import flows
    from femflow.imaging import synthetic as syn

    p = syn.make_pair((96, 96), flows.Uniform(2.3, -1.4), ppp=0.05, diameter=3.0, seed=5)
    rows = robustness.tvl1_comparison({"uniform": (p.im1, p.im2, p.u, p.v,
                                                   robustness.interior(p.u.shape, 12))})
    row = rows["uniform"]
    assert set(row) == {"femflow default", *robustness.TVL1_RUNS}
    # a uniform shift of particles: the dense default is far below TV-L1's error
    best = min(row[k]["epe"] for k in robustness.TVL1_RUNS)
    assert row["femflow default"]["epe"] < 0.5 * best, row
    text = robustness.tvl1_markdown(rows)
    assert "| uniform |" in text and "≤ 0.65 on 1 of 1 pairs" in text


def test_partners_comparison_small():
    """The ``partners`` section on one small pair with replaced particles (seed 63002)."""
    from femflow.imaging import synthetic as syn

    p = syn.make_pair((128, 128), robustness.vortex_drift(128, 4.0), ppp=0.05, diameter=3.0,
                      diameter_std=0.5, noise=2.0, add_remove=10.0, seed=63002)
    rows = robustness.partners_comparison(
        {"replaced": (p.im1, p.im2, p.u, p.v, robustness.interior(p.u.shape, 12))},
        peers=False)
    row = rows["replaced"]
    assert set(row) == set(robustness.PARTNER_METHODS)
    assert row["femflow default"]["epe"] < 0.8 * row["default, robust_data=None"]["epe"], row
    text = robustness.partners_markdown(rows)
    assert "| replaced |" in text and "lower on 1 of 1 pairs" in text
    # the other dense methods on the driver: measured 0.278 → 0.181 (div-curl), 0.420 → 0.242
    rows = robustness.partners_comparison(
        {"replaced": (p.im1, p.im2, p.u, p.v, robustness.interior(p.u.shape, 12))},
        peers=False, methods=robustness.PARTNER_DENSE_METHODS)
    row = rows["replaced"]
    for m in ("div-curl", "second order"):
        assert row[m]["epe"] < 0.8 * row[f"{m}, robust_data=None"]["epe"], row
    text = robustness.partners_dense_markdown(rows)
    assert text.count("lower on 1 of 1 pairs") == 2 and "| replaced |" in text
