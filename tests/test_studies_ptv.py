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
    # small view = steep jet gradients, fast schedule: a smoke check (measured 97.9 / 98.9;
    # 86.8 / 96.1 on the Delaunay mesh)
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


def test_ptv_large_displacement_small():
    m = _load("ptv_large_displacement")
    res = m.run(factors2=(1.25,), factors3=(), seeds=(21,), n2=1200)
    (row,) = res["rows"]
    assert row["max_disp_spacings"] > 1.1
    assert row["var"][0] >= 95 and row["var"][1] >= 95
    assert row["var"][0] > row["nn"][0] and row["var"][0] > row["trackpy"][0]
    assert row["var"][0] > row["var_nopred"][0]
    assert "| 2-D vortex-jet |" in m.to_markdown(res)


def test_ptv_dns_small():
    m = _load("ptv_dns")
    # the full study's scales shrunk 4x: vortices (box / k0 = 85 px) ≈ 10 spacings
    res = m.run(n_frames=3, box=128, view=112, particle_density=0.015, max_displacement=8.0,
                k0=1.5, seed=4)
    rows = {(r["pair"], r["source"], r["method"]): r for r in res["rows"] if "error" not in r}
    for src in ("detected", "true positions"):
        var = rows[("0→1", src, "VAR")]
        for other in ("NN", "trackpy"):
            assert var["yield"] > rows[("0→1", src, other)]["yield"]
    assert rows[("0→1", "true positions", "VAR")]["yield"] > 90
    assert ("1→2", "detected", "VAR sequence") in rows
    assert "DNS" in m.to_markdown(res)
