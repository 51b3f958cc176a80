"""Small versions of the PTV studies (the full ones write docs/ptv_*.md)."""

import importlib.util
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "studies"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ptv_2d_small():
    m = _load("ptv_2d")
    res = m.run(n_particles=300, n_frames=3, size=230, inlier_step=0.01, lambdas=(1.0,),
                sizes=(230,))
    assert len(res["pairs"]) == 2 and "sequence" in res["pairs"][0]
    y, r = res["pairs"][0]["var"]
    # small view = steep jet gradients, fast schedule: a smoke check (measured 86.8 / 96.1)
    assert y > 80 and r > 93
    assert r > res["pairs"][0]["nn"][1]
    assert res["curve"] and res["curve"][-1][0] == len(res["curve"])
    assert "| λ |" in m.to_markdown(res)


def test_ptv_3d_small():
    m = _load("ptv_3d")
    res = m.run(n_particles=400, removals=(0, 20), steps=(1,), inlier_step=0.04,
                third_frame=True)
    for row in res["rows"]:
        assert row[1]["yield"] > 97 and row[1]["reliability"] > 97
    assert "Table 4.5" in m.to_markdown(res)


@pytest.mark.parametrize("gaps", [(1,)])
def test_ptv_detected_small(gaps):
    m = _load("ptv_detected")
    res = m.run(n_particles=300, size=200, gaps=gaps, inlier_step=0.02)
    assert res["detection_rms_px"] < 0.3
    var = [r for r in res["rows"] if r["method"] == "VAR"][0]
    assert var["reliability"] > 90
    assert "VAR" in m.to_markdown(res)
