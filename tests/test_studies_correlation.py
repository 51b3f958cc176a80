"""Small versions of the cross-correlation studies (OpenPIV comparison, peak locking, benchmark)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
sys.path.insert(0, str(ROOT / "studies" / "benchmarks"))

pytest.importorskip("openpiv", reason="OpenPIV is the peer tool of these studies")

import bench_correlation  # noqa: E402
import correlation_openpiv  # noqa: E402
import peak_locking  # noqa: E402

needs_data = pytest.mark.skipif(not os.environ.get("FEMFLOW_DATA"),
                                reason="set FEMFLOW_DATA to the benchmark data folder")


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_openpiv_study_small(tmp_path):
    res = correlation_openpiv.run(size=192, real=("test1",), quenot=(), vsj=("03",))
    agree = res["agreement"]["test1"]
    # docs/correlation.md: median 0.011 px, 95th percentile 0.040 px on test1
    assert agree["median"] < 0.022 and agree["p95"] < 0.08, agree
    uni = res["truth"]["uniform (3.3, -1.6)"]
    assert uni["femflow"]["rms"] < 0.1 and uni["femflow"]["rms"] < 1.3 * uni["OpenPIV"]["rms"]
    cols = res["vsj"]["03"]
    assert set(cols) == {"DPIV 32", "DPIV 48", "femflow multi-pass", "OpenPIV windef"}
    assert cols["femflow multi-pass"]["endpoint_mean"] < cols["DPIV 32"]["endpoint_mean"]
    text = correlation_openpiv.to_markdown(res)
    assert "| test1 |" in text and "DPIV 48" in text
    doc = tmp_path / "x.md"
    correlation_openpiv.write_section(doc, "m", "one\n")
    correlation_openpiv.write_section(doc, "m", "two\n")
    assert doc.read_text().count("BEGIN m") == 1 and "two" in doc.read_text()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_peak_locking_study_small():
    res = peak_locking.run(size=256, diameters=(2.0,), real=False, multipass=False)
    off = res["synthetic"][(2.0, "offset 32-32")]
    # centroid fits lock hardest on small particles; the Gaussian fit least (docs table)
    assert off["centroid"]["C"] > off["gaussian"]["C"]
    assert off["gaussian"]["rms"] < off["centroid"]["rms"]
    assert abs(off["gaussian"]["bias"]) < 0.03
    assert sum(off["gaussian"]["hist"]) == off["gaussian"]["n"]
    assert "histogram" in peak_locking.to_markdown(res)


def test_benchmark_small():
    res = bench_correlation.run(sizes=(192, 256), repeat=1, memory=False)
    # speed is measured by the benchmark itself, never asserted here (CI machines are loaded)
    assert [r["size"] for r in res["rows"]] == [192, 256]
    text = bench_correlation.to_markdown(res)
    assert "192" in text and "256" in text


@needs_data
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_quenot_dpiv_columns():
    """Quénot perfect pair: thesis Table 4.2 DPIV 32 |Δu| = 0.55 px, DPIV 48 0.87 px."""
    import femflow as ff

    cols = correlation_openpiv.dpiv_columns(ff.datasets.quenot_cylinders("perfect"))
    d32 = cols["DPIV 32"]["endpoint_mean"]
    assert 0.3 < d32 < 0.9
    assert cols["femflow multi-pass"]["endpoint_mean"] < d32 < cols["DPIV 48"]["endpoint_mean"]
    ratio = cols["femflow multi-pass"]["endpoint_mean"] / cols["OpenPIV windef"]["endpoint_mean"]
    assert ratio < 1.1


@needs_data
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_uniform_shift_series_small():
    res = peak_locking.uniform_series(shifts=(96, 112), horn_schunck=False)
    assert set(res["summary"]) == {"CC gaussian", "CC parabolic", "CC centroid"}
    assert abs(res["summary"]["CC gaussian"]["bias"]) < 0.05
