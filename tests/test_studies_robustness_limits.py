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
    # at 128² the σ = 30 px patch covers much of the image (robustness' own small test)
    assert patches["default (2)", 0.35]["mean"] < 3.0 * patches["no patch"], patches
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
