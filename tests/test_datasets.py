"""Benchmark formats and loaders.

Format round trips run everywhere; the loader tests need the benchmark data
and skip with "set FEMFLOW_DATA to the benchmark data folder" without it.
Conventions are checked by warping frame 2 back onto frame 1 with the truth.
"""

import numpy as np
import pytest

from femflow import datasets as ds
from femflow.imaging.warp import warp


@pytest.fixture
def data():
    try:
        return ds.data_root()
    except ds.DataUnavailable as exc:
        pytest.skip(str(exc))


def _warp_ratio(pair, u=None, v=None):
    """Mean |I2(x + d) - I1| / mean |I2 - I1| inside the mask (where the sample exists)."""
    u = pair.u if u is None else u
    v = pair.v if v is None else v
    w, ok = warp(pair.im2, u, v)
    m = ok & pair.mask
    return np.abs(w - pair.im1)[m].mean() / np.abs(pair.im2 - pair.im1)[m].mean()


# ------------------------------------------------------------------ without data

def test_data_root_missing_raises_with_instruction(monkeypatch, tmp_path):
    monkeypatch.delenv("FEMFLOW_DATA", raising=False)
    with pytest.raises(ds.DataUnavailable, match="set FEMFLOW_DATA to the benchmark data folder"):
        ds.data_root()
    assert ds.data_root(required=False) is None
    assert issubclass(ds.DataUnavailable, FileNotFoundError)
    with pytest.raises(ds.DataUnavailable, match="FEMFLOW_DATA"):
        ds.quenot_cylinders()
    monkeypatch.setenv("FEMFLOW_DATA", str(tmp_path))  # a folder without the files
    with pytest.raises(ds.DataUnavailable, match="quenot-cylinders"):
        ds.quenot_cylinders()


def test_uwo_round_trip_and_convention(tmp_path):
    rng = np.random.default_rng(0)
    u, v = rng.normal(size=(6, 9)), rng.normal(size=(6, 9))
    mask = np.ones((6, 9), bool)
    mask[2:4, 3:5] = False
    ds.write_uwo(tmp_path / "a.uwo", u, v, mask=mask)
    U, V = ds.read_uwo(tmp_path / "a.uwo", raw=True)
    # file: 10 px^-1 units and y up; obstacles = (100, 100)
    np.testing.assert_allclose(U[mask], 10 * u[mask], rtol=1e-6)
    np.testing.assert_allclose(V[mask], -10 * v[mask], rtol=1e-6)
    assert np.all(U[~mask] == 100) and np.all(V[~mask] == 100)
    uu, vv, mm = ds.read_uwo(tmp_path / "a.uwo", return_mask=True)
    np.testing.assert_array_equal(mm, mask)
    np.testing.assert_allclose(uu[mask], u[mask], rtol=1e-6)
    np.testing.assert_allclose(vv[mask], v[mask], rtol=1e-6)
    assert np.all(uu[~mask] == 0)
    raw = np.fromfile(tmp_path / "a.uwo", dtype=">f4")
    np.testing.assert_array_equal(raw[:6], [9, 6, 9, 6, 0, 0])


def test_flo_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    u, v = rng.normal(size=(5, 7)), rng.normal(size=(5, 7))
    ds.write_flo(tmp_path / "a.flo", u, v)
    uu, vv = ds.read_flo(tmp_path / "a.flo")
    np.testing.assert_allclose(uu, u, rtol=1e-6)
    np.testing.assert_allclose(vv, v, rtol=1e-6)
    (tmp_path / "bad.flo").write_bytes(b"PIEH" + b"\0" * 20)
    with pytest.raises(ValueError, match="flo"):
        ds.read_flo(tmp_path / "bad.flo")


def test_inr_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    a = rng.normal(size=(2, 5, 7))
    ds.write_inr(tmp_path / "a.inr", a)
    raw = (tmp_path / "a.inr").read_bytes()
    assert raw.startswith(b"#INRIMAGE-4#{") and raw.index(b"##}\n") + 4 == 256
    np.testing.assert_allclose(ds.read_inr(tmp_path / "a.inr"), a, rtol=1e-6)
    np.testing.assert_allclose(ds.read_inr(tmp_path / "a.inr")[0], a[0], rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="missing.inr"):
        ds.read_inr(tmp_path / "missing.inr")


def test_loader_argument_checks_and_listing():
    with pytest.raises(ValueError, match="variant"):
        ds.quenot_cylinders("nice")
    with pytest.raises(ValueError, match="96..128"):
        ds.uniform_shift(200)
    with pytest.raises(ValueError, match="case"):
        ds.cai2019("channel")
    with pytest.raises(ValueError, match="real dataset"):
        ds.real("moon")
    names = ds.list_datasets()
    assert {"quenot_cylinders", "fluid_dns_pair", "cai2019", "uniform_shift", "real"} <= set(names)


# ------------------------------------------------------------------ with data

@pytest.mark.data
def test_quenot_convention_by_warping(data):
    p = ds.quenot_cylinders("perfect")
    assert p.im1.shape == (400, 800) and p.u.shape == (400, 800)
    assert 1 - p.mask.mean() == pytest.approx(0.196, abs=0.002)
    mag = np.hypot(p.u, p.v)[p.mask]
    assert mag.mean() == pytest.approx(7.58, abs=0.01)  # the thesis' figure
    flipped = _warp_ratio(p)  # (0.1 U, -0.1 V): measured 0.32 (frames 1->2: 0.15)
    unflipped = _warp_ratio(p, p.u, -p.v)  # (0.1 U, +0.1 V): measured 0.85
    assert flipped < 0.4 < unflipped
    # the truth is for one frame interval: frames 1 -> 2 match as well
    assert _warp_ratio(ds.quenot_cylinders("perfect", frames=(1, 2))) < 0.4
    assert ds.quenot_cylinders("perfect", frames=(0, 2)).u is None


@pytest.mark.data
@pytest.mark.parametrize("variant", ds.QUENOT_VARIANTS)
def test_quenot_variants_load(data, variant):
    p = ds.quenot_cylinders(variant)
    assert p.im1.shape == (400, 800) and p.im1.min() >= 0 and p.im1.max() <= 1
    assert "Quénot" in p.meta["source"]


@pytest.mark.data
def test_fluid_dns_convention_by_warping(data):
    p = ds.fluid_dns_pair()
    assert p.im1.shape == (256, 256) and p.u.shape == (256, 256)
    assert _warp_ratio(p) < 0.3  # measured 0.18
    assert _warp_ratio(p, p.u, -p.v) > 0.9  # measured 1.05


@pytest.mark.data
@pytest.mark.parametrize("case", list(ds.CAI2019_CASES))
def test_cai2019_convention_by_warping(data, case):
    p = ds.cai2019(case)
    assert p.im1.shape == (256, 256) and p.mask.all()
    r = _warp_ratio(p)
    assert r < 0.45  # measured 0.08 (uniform) to 0.29 (backstep)
    # flipping either component is clearly worse (backstep has small v: 0.36 vs 0.29)
    assert r < _warp_ratio(p, p.u, -p.v) - 0.05
    assert r < _warp_ratio(p, -p.u, p.v) - 0.05


@pytest.mark.data
@pytest.mark.parametrize("n", [96, 112, 128])
def test_uniform_shift_convention_by_warping(data, n):
    p = ds.uniform_shift(n)
    assert p.u[0, 0] == p.v[0, 0] == n / 32
    assert _warp_ratio(p) < 0.3  # measured 0.02 (integer shifts) to 0.27 (half pixel)
    assert _warp_ratio(p, -p.u, -p.v) > 0.9


@pytest.mark.data
def test_uniform_shift_files_present(data):
    for n in ds.UNIFORM_SHIFTS:
        assert (data / "uniform-shift" / f"disp_{n:03d}a.bmp").is_file()
        assert (data / "uniform-shift" / f"disp_{n:03d}b.bmp").is_file()


@pytest.mark.data
@pytest.mark.parametrize("name", list(ds.REAL_DATASETS))
def test_real_recordings_load(data, name):
    for k in range(len(ds.REAL_DATASETS[name])):
        p = ds.real(name, pair=k)
        assert p.u is None and p.v is None
        assert p.im1.shape == p.im2.shape and p.im1.ndim == 2
        assert 0 <= p.im1.min() and p.im1.max() <= 1 and np.ptp(p.im1) > 0.2
