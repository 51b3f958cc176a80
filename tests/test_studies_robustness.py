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
    # at 128² the σ = 30 px patch covers much of the image: 2.3x here, 1.4x at 256²
    assert d < 0.2 * r and d < 3.0 * ill["0 %"]["femflow default"]["epe"] + 1e-3, ill
    disp = robustness.displacement_sweep(size=128, displacements=(2, 10), peers=False)
    for k, row in disp.items():
        assert row["femflow default"]["epe"] < 0.05 * float(k.split()[0]) + 0.02, disp
    text = robustness.to_markdown({"illumination": ill, "displacement": disp,
                                   "confidence": robustness.confidence_checks(size=128)})
    assert "Illumination sweep" in text and "least / 50 % most" in text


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
    fails there, 0.73 px without and 0.81 px with the weight — not asserted; at 256² with a
    64-px wavelength the weight is neutral, docs/robustness.md.)
    """
    rows = robustness.noise_heldout(size=128, noises=(10.0,), peers=False)
    assert len(rows) == 3
    def pair(k):
        return rows[k]["femflow default"]["epe"], rows[k]["default, noise_weight=False"]["epe"]

    on, off = pair("shear layer, 10 % noise")  # measured 0.163 vs 0.207 px
    assert on < 0.9 * off, (on, off)
    on, off = pair("vortex pair, 10 % noise")  # measured 0.303 vs 0.308 px (faster at 128²)
    assert on <= 1.02 * off, (on, off)
    assert rows["shear layer, 10 % noise"]["femflow default"]["epe"] < 0.8 * \
        rows["shear layer, 10 % noise"]["default, noise_weight=False"]["epe"], rows
    assert "Held-out noisy pairs" in robustness.noise_markdown(rows)
