"""studies/stokes_diagnose.py: error location and J at the truth on a small Poiseuille pair."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))

import stokes_diagnose  # noqa: E402

import femflow as ff  # noqa: E402


@pytest.fixture(scope="module")
def small():
    pair, flow, omega0, fluid = stokes_diagnose.sa.poiseuille_case(0.25, seed=5)
    return pair, flow, omega0, fluid


def test_energy_at_truth_the_minimiser_is_below_the_truth(small):
    pair, _, omega0, _ = small
    e = stokes_diagnose.energy_at_truth(pair, omega0)
    # f = 0 and the true boundary trace reproduce the Poiseuille field (Q2 is exact)
    assert e["truth_reproduced"] < 1e-3
    # the exact minimiser of the same J cannot lie above the truth; on rendered
    # particles it lies well below (the data term's own error at the truth)
    assert e["estimate"]["J"] < e["truth"]["J"]
    assert e["estimate"]["data"] < e["truth"]["data"]
    assert e["truth"]["columns"].shape == (pair.im1.shape[1],)


def test_error_location_partitions_the_error(small):
    pair, flow, omega0, fluid = small
    est = ff.estimate(pair.im1, pair.im2, method="horn-schunck")
    loc = stokes_diagnose.error_location("poiseuille", flow, pair, est, fluid, strip=4)
    assert len(loc) == 3
    assert sum(r["share"] for r in loc) == pytest.approx(1.0)
    assert sum(r["area"] for r in loc) == pytest.approx(1.0)
    e2 = (est.u - pair.u) ** 2 + (est.v - pair.v) ** 2
    assert loc[0]["rms"] == pytest.approx(np.sqrt(e2[:, np.r_[0:4, -4:0]].mean()))


def test_thesis_style_pair_is_frame_one_moved_by_the_truth():
    im1, im2, pair, _, _, _ = stokes_diagnose.thesis_style_pair("poiseuille", 0.25, 5)
    assert im1.shape == im2.shape == pair.im1.shape
    # a centre row moves by its (constant) displacement: im2(x) = im1(x − u)
    r = im1.shape[0] // 2
    s = pair.u[r, 0]
    x = np.arange(20, im1.shape[1] - 20, dtype=float)
    moved = np.interp(x - s, np.arange(im1.shape[1]), im1[r])
    assert np.abs(moved - im2[r, 20:-20]).mean() < 0.1 * np.abs(im2[r]).mean()


def test_vorticity_spectrum_bands_partition_the_error():
    import stokes_turbulence

    r = stokes_turbulence.vorticity_spectrum(seed=3, n=64)
    assert sum(r["truth"]) == pytest.approx(1.0)
    for name in ("hs", "stokes"):
        assert sum(r[name]["bands"]) == pytest.approx(1.0)
        assert r[name]["rms"] > 0 and np.isfinite(r[name]["slope"])
        assert all(0.0 <= c <= 1.0 + 1e-12 for c in r[name]["coherence"])
        # the oracle gains include 1 (the estimate itself), so they cannot do worse
        assert r[name]["oracle_filter_rms"] <= r[name]["rms"] * (1 + 1e-9)
        # the large scales are resolved: gain near 1 and coherent
        assert r[name]["gain"][0] > 0.8 and r[name]["coherence"][0] > 0.9
    # the true vorticity of the turbulence pair is large-scale (most power below 0.1 cycles/px)
    assert r["truth"][0] + r["truth"][1] > 0.5
    assert "seed 3, 64²" in stokes_turbulence._spectrum_table([r])


def test_analytic_study_rms_without_the_border():
    """Poiseuille: the inflow/outflow columns carry most of the error, so the RMS without
    the image border is well below the whole-image RMS (H&S and Stokes)."""
    r = stokes_diagnose.sa.run("poiseuille", scale=0.25, seed=5, with_penalised=False)
    for rec in (r["hs"], r["omega0"]):
        assert rec["rms_inner"] < 0.7 * rec["rms"], rec
    assert f"without the {stokes_diagnose.sa.BORDER} px border" in stokes_diagnose.sa._table([r])
