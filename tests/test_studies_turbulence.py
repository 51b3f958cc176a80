"""Small versions of the turbulence studies (thesis §5.1.4) and the second-order benchmark."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
sys.path.insert(0, str(ROOT / "studies" / "benchmarks"))

import bench_second_order  # noqa: E402
import second_order_vsj  # noqa: E402
import turbulence_dns  # noqa: E402

needs_data = pytest.mark.skipif(not os.environ.get("FEMFLOW_DATA"),
                                reason="set FEMFLOW_DATA to the benchmark data folder")

_SMALL = dict(scale_space=1, levels=2, max_displacement=4.0)


def _methods():
    return {"cross-correlation": dict(window_sizes=(16, 8)),
            "horn-schunck": dict(smoothness=5e-3, **_SMALL),
            "div-curl": dict(**_SMALL), "second-order": dict(**_SMALL)}


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_turbulence_study_small(tmp_path):
    res = turbulence_dns.run(n=64, seed=3, dns=False, methods=_methods(), border=4,
                             pair_options=dict(k0=3.0, spinup=0.3, max_displacement=3.0))
    v = res["verification"]
    assert v["taylor_green"]["ifrk4"]["rel_error"][0] < 1e-12
    assert 3.7 < v["taylor_green"]["rk4"]["order"] < 4.5
    assert v["divergence_max_over_speed"] < 1e-13
    assert v["conservation"]["energy_order"] > 3.8
    assert -6 < v["spectrum_slope_solver"] < -2.5  # 2-D enstrophy-cascade range is ≈ −3 … −4
    (case,) = res["cases"].values()
    assert abs(case["truth"]["max_displacement"] - 3.0) < 0.5
    for m in ("cross-correlation", "horn-schunck", "div-curl", "second-order"):
        assert case[m]["endpoint_mean"] < 0.5 * case["truth"]["max_displacement"]
    # dense variational methods beat window correlation on non-rigid turbulence
    assert case["second-order"]["endpoint_mean"] < case["cross-correlation"]["endpoint_mean"]
    text = turbulence_dns.to_markdown(res)
    assert "coupled CG" in text and "0.0525" in text
    turbulence_dns.figures(res, tmp_path)
    assert (tmp_path / "turbulence_spectra.png").exists()
    doc = tmp_path / "t.md"
    turbulence_dns.write_section(doc, "a", "one")
    turbulence_dns.write_section(doc, "b", "two")
    turbulence_dns.write_section(doc, "a", "three")
    assert doc.read_text().count("three") == 1 and "one" not in doc.read_text()


@needs_data
@pytest.mark.data
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_turbulence_study_dns_pair_second_order_beats_hs():
    m = {"horn-schunck": dict(smoothness=5e-3, scale_space=1, max_displacement=4.0),
         "second-order": dict(scale_space=1, max_displacement=4.0)}
    res = turbulence_dns.run(dns=True, own=False, methods=m, do_verification=False)
    case = res["cases"]["FLUID DNS pair"]
    assert case["second-order"]["endpoint_mean"] < case["horn-schunck"]["endpoint_mean"]
    assert case["second-order"]["endpoint_mean"] < 0.12  # thesis 0.0525 px


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_second_order_vsj_small():
    m = {"horn-schunck": dict(smoothness=5e-3, brightness=10.0, scale_space=1),
         "second-order": dict(scale_space=1)}
    res = second_order_vsj.run(cases=("03",), size=96, methods=m)
    r = res["03"]
    assert 1.5 < r["mean_displacement"] < 3.5
    for k in m:
        assert np.isfinite(r[k]["relative_l1"]) and r[k]["relative_l1"] < 0.5
    assert "| 03 |" in second_order_vsj.to_markdown(res)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_bench_second_order_small():
    res = bench_second_order.run(sizes=(48, 64), scale_space=0)
    for r in res["results"].values():
        assert r["second-order"]["iterations"] > r["horn-schunck"]["iterations"]
    assert "2nd / H&S" in bench_second_order.to_markdown(res)
