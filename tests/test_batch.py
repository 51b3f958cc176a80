"""femflow.batch: pairing, natural sort, resume after SIGKILL, failures, Dask, time series."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import femflow as ff
from femflow import cli, io
from femflow.batch import frame_pairs, natural_sort
from femflow.imaging import synthetic, write_image

SHAPE = (48, 48)
STEP = np.array([1.2, -0.6])  # px/frame along (x, y)
OPTS = {"max_displacement": 2.0}
ROOT = Path(__file__).resolve().parents[1]


def _frames(folder: Path, n: int, seed: int = 7) -> list[Path]:
    """n frames of one particle set moving rigidly by STEP per frame (f0.tif … f{n-1}.tif)."""
    rng = np.random.default_rng(seed)
    h, w = SHAPE
    x0, y0 = rng.uniform(-4, w + 4, 200), rng.uniform(-4, h + 4, 200)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n):
        im = synthetic.render_particles(SHAPE, x0 + k * STEP[0], y0 + k * STEP[1], diameter=3.0)
        p = folder / f"f{k}.tif"
        write_image(p, np.clip(im, 0, 1), bits=16)
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def seven(tmp_path_factory):
    return _frames(tmp_path_factory.mktemp("rec"), 7)


@pytest.fixture(scope="module")
def reference(seven, tmp_path_factory):
    """The uninterrupted serial run of the 6 pairs."""
    out = tmp_path_factory.mktemp("ref")
    res = ff.batch(str(seven[0].parent / "f*.tif"), out, **OPTS)
    assert res.ok and len(res.done) == 6
    return out


def _same_flow(a, b):
    assert np.array_equal(a.u, b.u) and np.array_equal(a.v, b.v)
    assert sorted(a.fields) == sorted(b.fields)
    for k in a.fields:
        assert np.array_equal(a.fields[k], b.fields[k])


def _digest(p: Path) -> tuple[int, str]:
    return p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()


def test_natural_sort_and_pairing():
    assert natural_sort(["f10.tif", "f2.tif", "F1.tif", "f1b.tif"]) == [
        "F1.tif", "f1b.tif", "f2.tif", "f10.tif"]
    assert frame_pairs(range(5)) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    assert frame_pairs(range(6), "pairs") == [(0, 1), (2, 3), (4, 5)]
    with pytest.raises(ValueError, match="even number"):
        frame_pairs(range(5), "pairs")
    with pytest.raises(ValueError, match="pairing"):
        frame_pairs(range(5), "triples")
    with pytest.raises(ValueError, match="at least 2"):
        frame_pairs(["a"])


def test_reference_results_are_the_motion(reference):
    man = json.loads((reference / "manifest.json").read_text())
    assert [man["pairs"][f"f{k}"]["status"] for k in range(6)] == ["done"] * 6
    for k in range(6):
        flow = io.load_flow(reference / f"f{k}.nc")
        inner = (slice(6, -6), slice(6, -6))
        assert abs(np.median(flow.u[inner]) - STEP[0]) < 0.05
        assert abs(np.median(flow.v[inner]) - STEP[1]) < 0.05
        assert man["pairs"][f"f{k}"]["frame2"].endswith(f"f{k + 1}.tif")


def test_sigkill_then_resume_loses_nothing(seven, reference, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "femflow.cli", "batch", str(seven[0].parent / "f*.tif"),
           "-o", str(out), "--max-displacement", "2", "-q"]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    finished: list[Path] = []
    while time.monotonic() < deadline and proc.poll() is None:
        finished = sorted(out.glob("f*.nc"))
        if len(finished) >= 2:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()
    finished = sorted(out.glob("f*.nc"))
    assert 2 <= len(finished) < 6
    for p in finished:  # every visible result is complete
        io.load_flow(p)
    before = {p.name: _digest(p) for p in finished}

    assert cli.main(["batch", str(seven[0].parent / "f*.tif"), "-o", str(out),
                     "--max-displacement", "2", "-q"]) == 0
    results = sorted(p.name for p in out.glob("f*.nc"))
    assert results == [f"f{k}.nc" for k in range(6)]
    for name, dig in before.items():  # the finished ones were not rewritten
        assert _digest(out / name) == dig
    expected = {*results, "manifest.json", "timeseries.nc", "timeseries.xdmf", "timeseries.h5"}
    assert {p.name for p in out.iterdir()} == expected  # no stray or temporary files
    for name in results:
        _same_flow(io.load_flow(out / name), io.load_flow(reference / name))
    man = json.loads((out / "manifest.json").read_text())
    assert all(e["status"] == "done" for e in man["pairs"].values())


def test_dask_scheduler_by_address_gives_identical_fields(seven, reference, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        res = ff.batch(str(seven[0].parent / "f*.tif"), tmp_path,
                       scheduler=cluster.scheduler_address, **OPTS)
        mask = np.ones(SHAPE, bool)
        mask[30:, :] = False  # a mask array, sent to the workers once
        frames = [str(p) for p in seven[:3]]
        masked = ff.batch(frames, tmp_path / "m", mask=mask,
                          scheduler=cluster.scheduler_address, **OPTS)
    assert res.ok and sorted(res.done) == [f"f{k}" for k in range(6)]
    for k in range(6):
        _same_flow(io.load_flow(tmp_path / f"f{k}.nc"), io.load_flow(reference / f"f{k}.nc"))
    serial = ff.batch(frames, tmp_path / "s", mask=mask, **OPTS)
    assert masked.ok and serial.ok
    for name in serial.done:
        a = io.load_flow(tmp_path / "s" / f"{name}.nc")
        b = io.load_flow(tmp_path / "m" / f"{name}.nc")
        _same_flow(a, b)
        assert np.array_equal(b.mask, mask)


def test_local_workers_failing_pair_and_retry(tmp_path, capsys):
    pytest.importorskip("dask.distributed")
    frames = _frames(tmp_path / "rec", 4)
    (tmp_path / "rec" / "f2.tif").write_bytes(b"not a tiff at all")  # pairs f1 and f2 fail
    out = tmp_path / "out"
    code = cli.main(["batch", str(tmp_path / "rec" / "f*.tif"), "-o", str(out), "--workers",
                     "2", "--format", "npz", "--max-displacement", "2", "-q"])
    assert code == 1
    err = capsys.readouterr().err
    assert "failed f1" in err and "Traceback" not in err
    man = json.loads((out / "manifest.json").read_text())
    st = {k: e["status"] for k, e in man["pairs"].items()}
    assert st == {"f0": "done", "f1": "failed", "f2": "failed"}
    assert "cannot read image" in man["pairs"]["f1"]["error"]
    assert sorted(p.name for p in out.glob("f*.npz")) == ["f0.npz"]
    # repair the frame and rerun serially: only the failed pairs are computed
    assert _frames(tmp_path / "rec", 4) == frames
    res = ff.batch(str(tmp_path / "rec" / "f*.tif"), out, format="npz", **OPTS)
    assert res.skipped == ["f0"] and sorted(res.done) == ["f1", "f2"] and res.ok


def test_other_settings_are_refused(reference, seven):
    with pytest.raises(ValueError, match="other settings"):
        ff.batch(str(seven[0].parent / "f*.tif"), reference, smoothness=0.1, **OPTS)
    with pytest.raises(FileNotFoundError, match="no files match"):
        ff.batch(str(seven[0].parent / "nothing*.tif"), reference)
    with pytest.raises(ValueError, match="unknown method"):
        ff.batch(str(seven[0].parent / "f*.tif"), reference, method="magic")
    with pytest.raises(ValueError, match="format"):
        ff.batch(str(seven[0].parent / "f*.tif"), reference, format="csv")


def test_time_series_in_physical_units_read_back(seven, reference, tmp_path):
    xr = pytest.importorskip("xarray")
    import meshio

    scale, dt = 2e-5, 1e-3
    res = ff.batch([str(p) for p in seven[:6]], tmp_path, pairing="pairs", format="vtu",
                   scale=scale, dt=dt, y_up=True, **OPTS)
    assert sorted(res.done) == ["f0", "f2", "f4"]
    with xr.open_dataset(tmp_path / "timeseries.nc", engine="h5netcdf") as ds:
        assert ds["u"].dims == ("y", "x", "t") and ds.sizes["t"] == 3
        assert np.allclose(ds["t"].values, np.array([0, 2, 4]) * dt)
        assert ds["u"].attrs["units"] == "m/s" and ds["x"].attrs["units"] == "m"
        assert ds["y"].values[0] == pytest.approx((SHAPE[0] - 1) * scale)  # row 0 at the top
        for j, k in enumerate((0, 2, 4)):
            ref = io.load_flow(reference / f"f{k}.nc")
            assert np.allclose(ds["u"].isel(t=j).values, ref.u * scale / dt)
            assert np.allclose(ds["v"].isel(t=j).values, -ref.v * scale / dt)  # y up
    with meshio.xdmf.TimeSeriesReader(tmp_path / "timeseries.xdmf") as r:
        points, _ = r.read_points_cells()
        assert r.num_steps == 3
        t, pd, _ = r.read_data(1)
        assert t == pytest.approx(2 * dt)
        ref = io.load_flow(reference / "f2.nc")
        assert np.allclose(pd["u"], ref.u.ravel() * scale / dt)
        assert np.allclose(points[:SHAPE[1], 1], (SHAPE[0] - 1) * scale)
    for k in (0, 2, 4):  # the per-pair .vtu files read back in px/frame, image axes
        a, b = io.load_flow(tmp_path / f"f{k}.vtu"), io.load_flow(reference / f"f{k}.nc")
        assert np.allclose(a.u, b.u, rtol=1e-12, atol=1e-12)
        assert np.allclose(a.v, b.v, rtol=1e-12, atol=1e-12)


def test_one_mask_for_every_pair(seven, tmp_path):
    mask = np.ones(SHAPE, bool)
    mask[:, :12] = False
    write_image(tmp_path / "mask.png", mask.astype(float))
    frames = [str(p) for p in seven[:3]]
    res = ff.batch(frames, tmp_path / "out", mask=str(tmp_path / "mask.png"), **OPTS)
    assert res.ok and len(res.done) == 2
    for name in res.done:
        flow = io.load_flow(tmp_path / "out" / f"{name}.nc")
        assert flow.mask is not None and np.array_equal(flow.mask, mask)
        inner = (slice(6, -6), slice(18, -6))
        assert abs(np.median(flow.u[inner]) - STEP[0]) < 0.05
    with pytest.raises(ValueError, match="other settings"):  # another mask: not mixed
        ff.batch(frames, tmp_path / "out", mask=~mask, **OPTS)

