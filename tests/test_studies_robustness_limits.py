"""Small version of the robustness-limits study (docs/robustness.md, "What limits the targets").

Asserts what the study's argument rests on, not its numbers: the midpoint
field it starts the energy floors from is exact, an estimate started at the
truth stays near it, and the error oracles lose ranking power as they blur.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))

import robustness  # noqa: E402
import robustness_limits as rl  # noqa: E402


def test_frame1_to_midpoint_is_exact_on_a_linear_field():
    # d(x) = a x + c: the midpoint m = x + d/2 carries d_m(m) = (a m + c) / (1 + a/2)
    h, w = 40, 60
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    a, c = 0.3, 2.0
    um, vm = rl.frame1_to_midpoint(a * xx + c, np.zeros((h, w)))
    inner = (slice(5, -5), slice(5, -12))
    assert np.allclose(um[inner], ((a * xx + c) / (1 + a / 2))[inner], atol=1e-6)
    assert np.allclose(vm, 0.0)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_energy_floor_small():
    p = robustness.vortex_pair(128, 6, 77)
    sel = robustness.interior(p.u.shape, 14)
    res = rl.energy_floors({"drift": (p.im1, p.im2, p.u, p.v, sel)}, start_levels=(1,),
                           robust=(0.5,))
    row = res["drift"]
    # a moderate motion: the coarse-to-fine estimate reaches the energy's floor
    assert row["default"] < 0.15 and row["from truth, 1 level"] < 0.15, row
    assert abs(row["default"] - row["from truth, 1 level"]) < 0.3 * row["default"], row
    assert 0.1 < row["gradient"][0] <= row["gradient"][1]
    patches = rl.patch_effect(seeds=(1110,), amplitudes=(0.35,), robust=(0.5,), size=128)
    # at 128² the σ = 30 px patch covers much of the image (robustness' own small test):
    # measured 0.0195 against 0.0065 px without it (3.0x); with the frames mirrored at
    # their borders 0.0219 against 0.0090 (2.4x): the pair without the patch gained more
    assert patches["default (2)", 0.35]["mean"] < 3.5 * patches["no patch"], patches
    assert patches["coarse_robust=0.5", 0.35]["n"] == 1
    text = rl.floors_markdown({"pairs": res, "patches": patches})
    assert "from truth, 1 level" in text and "| drift |" in text
    assert "| coarse_robust=0.5 | 35% |" in text


def test_confidence_oracle_small():
    res = rl.confidence_oracle(seeds=(41,), size=128, sigmas=(1.0, 4.0, 8.0))
    (row,) = res.values()
    # knowing the error ranks best; blurring that knowledge loses ranking power
    assert row["error itself"] > row["error, σ = 1 px"] > row["error, σ = 4 px"] \
        > row["error, σ = 8 px"] > 1.0, row
    assert 1.0 < row["map"] < row["error itself"], row
    assert "error, σ = 4 px" in rl.oracle_markdown(res)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_local_failures_small():
    # a seeding hole (a flagged region with a large error) beside a clean pair (nothing)
    from femflow.imaging import synthetic as syn

    p = syn.make_pair((128, 128), robustness.vortex_drift(128, 3.0), ppp=0.05, diameter=3.0,
                      diameter_std=0.5, noise=2.0, seed=78)
    yy, xx = np.mgrid[:128, :128]
    hole = np.hypot(xx - 64, yy - 60) < 18
    a, b = p.im1.copy(), p.im2.copy()
    a[hole] = b[hole] = 0.0
    res = rl.local_failures({"clean": (p.im1, p.im2, p.u, p.v), "hole": (a, b, p.u, p.v),
                             "no truth": (a, b, None, None)})
    assert res["clean"]["regions"] == 0 and res["clean"]["plain"]["inside"] is None, res
    assert res["clean"]["repair"] is None and res["clean"]["default"] == res["clean"]["plain"]
    hole_row = res["hole"]
    assert hole_row["regions"] == 1 and hole_row["truth"], res
    assert hole_row["plain"]["inside"] > 5 * hole_row["plain"]["outside"], res
    # the flagged region is the hole's textureless core: 0.26 of the hole's area (0.53 with
    # the quadratic data term, which fits the hole's rim worse)
    assert 0.15 * hole.mean() < hole_row["fraction"] < 1.5 * hole.mean(), res
    # nothing can be more confident in a hole without particles: the default leaves it
    assert hole_row["repair"]["chosen"] == [None] and hole_row["regions_after"] == 1
    assert hole_row["default"] == hole_row["plain"]
    assert not res["no truth"]["truth"] and res["no truth"]["regions"] == 1
    text = rl.regions_markdown(res)
    assert "| hole |" in text and " * |" in text


def test_gradient_sweep_small():
    # the drift is added, not scaled: the gradient is the vortex part's
    d0 = rl.drift_plus_vortices(96, 0.0, 4.0)
    d1 = rl.drift_plus_vortices(96, 20.0, 4.0)
    yy, xx = np.mgrid[0:96, 0:96].astype(float)
    (u0, v0), (u1, v1) = d0(xx, yy), d1(xx, yy)
    assert np.allclose(u1 - u0, 20.0) and np.allclose(v1, v0)
    assert np.hypot(u0, v0).max() == pytest.approx(4.0)
    res = rl.gradient_sweep(size=96, drifts=(0.0, 12.0), peaks=(3.0,), peers=False)
    assert len(res) == 2
    assert all(0 < r["gradient"][0] <= r["gradient"][1] for r in res.values())
    for r in res.values():  # a moderate gradient: the large drift is followed
        assert r["femflow default"]["epe"] < 0.15 and r["second order"]["epe"] < 0.15, r
    assert "| drift 12 px + vortices 3 px |" in rl.gradient_markdown(res)


def test_border_effect_small():
    """The border section runs both ways, restores the driver's default and writes a row."""
    import femflow as ff
    from femflow.estimators import coarse_to_fine as C

    flow = ff.flows.Poiseuille(height=97.0, dpdx=-8 * 3.0 / 97.0 ** 2)
    p = ff.imaging.synthetic.make_pair((97, 96), flow, ppp=0.05, diameter=3.0, seed=12)
    default = C.BORDER_REACH
    res = rl.border_effect({"channel": (p.im1, p.im2, p.u, p.v,
                                        [("H&S", "horn-schunck", {})])}, strip=12)
    assert C.BORDER_REACH == default
    row = res["channel", "H&S"]
    # the strip gains, the interior does not lose (test_horn_schunck measures the same pair)
    assert row["extended"]["strip"] < 0.8 * row["mirror"]["strip"], row
    assert row["extended"]["interior"] < 1.05 * row["mirror"]["interior"] + 1e-3, row
    assert "| channel | H&S |" in rl.border_markdown(res)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_iterated_tikhonov_small():
    from femflow.flows import turbulence

    t = turbulence.cemagref_like_pair(seed=8021, n=128)
    sel = robustness.interior(t.u.shape, 8)
    rows = rl.iterated_tikhonov({"turbulence": (t.im1, t.im2, t.u, t.v, sel)},
                                variants=(2, "auto"))
    r = rows["turbulence"]
    assert set(r) == {1, 2, "auto", "ratio"} and r["ratio"] is not None
    # a clean turbulent pair is limited by the regulariser: the second step lowers the error
    assert r[2]["epe"] < r[1]["epe"] and r[2]["steps"] == 2, r
    # "auto" returns one of the two estimates, and records which
    took = r["auto"]["steps"]
    assert took in (1, 2) and r["auto"]["epe"] == pytest.approx(r[took]["epe"], rel=1e-6), r
    text = rl.tikhonov_markdown(rows)
    assert "| turbulence |" in text and "2 steps against 1 step: lower on 1" in text


def test_smoothness_section_small():
    """The smoothness section runs small: a smooth rotation (where a larger λ takes out
    more of the particle pattern's noise) and the table with its tally."""
    from femflow import flows
    from femflow.estimators.horn_schunck import DEFAULT_SMOOTHNESS
    from femflow.imaging import synthetic

    c = 95 / 2
    p = synthetic.make_pair((96, 96), flows.Rotation(center=(c, c), rate=0.05), ppp=0.05,
                            noise=3.0, seed=36100)
    pairs = {"rotation": (p.im1, p.im2, p.u, p.v, robustness.interior(p.u.shape, 12))}
    rows = rl.smoothness_compare(pairs, values=(2e-2,))
    r = rows["rotation"]
    assert set(r) == {DEFAULT_SMOOTHNESS, 2e-2}
    assert r[2e-2]["epe"] < r[DEFAULT_SMOOTHNESS]["epe"], r
    text = rl.smoothness_tables({"chosen on": rows, "held out": {}})
    assert "| rotation |" in text and "λ = 0.02 against 0.005: lower on 1" in text
    assert "Held out (seeds" not in text  # empty sets are left out
    assert rl.smoothness_heldout_pairs.__doc__
