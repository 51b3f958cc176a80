"""Result export: exact read-back round trips, metadata in every file, foreign readers."""

import json

import numpy as np
import pytest

import femflow as ff
from femflow import io
from femflow.flow import CONVENTIONS

SUFFIXES = [".vtu", ".xdmf", ".nc", ".npz"]


def _flow(mask=True, seed=0, shape=(9, 13)):
    rng = np.random.default_rng(seed)
    h, w = shape
    fields = {"brightness": rng.normal(size=shape), "pressure": rng.normal(size=shape)}
    info = {"method": "horn-schunck", "options": {"smoothness": 0.1, "levels": [1, 2]},
            "iterations": 17, "converged": True, "residuals": [1.0, 0.5, 0.25],
            "timings": {"total": 0.125}, "warnings": []}
    m = (rng.random(shape) > 0.2) if mask else None
    return ff.Flow(rng.normal(size=shape), rng.normal(size=shape), fields=fields, info=info,
                   mask=m)


def _assert_same(a: ff.Flow, b: ff.Flow):
    assert a.shape == b.shape
    assert np.array_equal(a.u, b.u) and np.array_equal(a.v, b.v)
    assert sorted(a.fields) == sorted(b.fields)
    for k in a.fields:
        assert np.array_equal(a.fields[k], b.fields[k]), k
    if a.mask is None:
        assert b.mask is None
    else:
        assert b.mask is not None and b.mask.dtype == bool and np.array_equal(a.mask, b.mask)
    assert b.info == json.loads(json.dumps(a.info))


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("mask", [True, False])
def test_round_trip_every_array_equal(tmp_path, suffix, mask):
    f = _flow(mask=mask)
    p = f.save(tmp_path / f"r{suffix}")
    assert p == tmp_path / f"r{suffix}" and p.stat().st_size > 0
    _assert_same(f, io.load_flow(p))


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_round_trip_uncompressed_and_numpy_info(tmp_path, suffix):
    f = _flow(seed=1)
    f.info["residuals"] = np.array([3.0, 2.0])  # numpy values become JSON lists/numbers
    f.info["tol"] = np.float64(1e-8)
    p = io.save_flow(f, tmp_path / f"u{suffix}", compress=False)
    g = io.load_flow(p)
    assert np.array_equal(g.u, f.u) and np.array_equal(g.v, f.v)
    assert g.info["residuals"] == [3.0, 2.0] and g.info["tol"] == 1e-8


def test_conventions_and_units_in_every_file(tmp_path):
    import h5py
    import meshio
    import xarray as xr

    f = _flow()
    paths = {s: f.save(tmp_path / f"c{s}") for s in SUFFIXES}
    # XML formats: human-readable comment at the top of the file
    for s in (".vtu", ".xdmf"):
        head = paths[s].read_text(encoding="utf-8")[:2000]
        assert CONVENTIONS in head and "px/frame" in head and "horn-schunck" in head
    # VTU field data, read by meshio
    fd = meshio.read(paths[".vtu"]).field_data
    assert bytes(fd["conventions"]).decode() == CONVENTIONS
    assert bytes(fd["units"]).decode() == "px/frame"
    assert bytes(fd["method"]).decode() == "horn-schunck"
    # XDMF: attributes of the HDF5 file beside it
    with h5py.File(paths[".xdmf"].with_suffix(".h5"), "r") as h5:
        assert h5.attrs["conventions"] == CONVENTIONS and h5.attrs["units"] == "px/frame"
    # NetCDF global attributes
    with xr.open_dataset(paths[".nc"], engine="h5netcdf") as ds:
        assert ds.attrs["conventions"] == CONVENTIONS and ds.attrs["method"] == "horn-schunck"
        assert ds.attrs["units"] == "px/frame"
    # npz entries
    with np.load(paths[".npz"], allow_pickle=False) as z:
        assert str(z["conventions"]) == CONVENTIONS and str(z["units"]) == "px/frame"
        assert json.loads(str(z["info"]))["method"] == "horn-schunck"


def test_vtu_mesh_layout_for_paraview(tmp_path):
    import meshio

    f = _flow(shape=(4, 6))
    m = meshio.read(f.save(tmp_path / "m.vtu"))
    h, w = f.shape
    # one point per pixel at (x=col, y=row, 0), row-major
    assert m.points.shape == (h * w, 3)
    assert np.array_equal(m.points[:, 0].reshape(h, w), np.tile(np.arange(w), (h, 1)))
    assert np.array_equal(m.points[:, 1].reshape(h, w), np.repeat(np.arange(h), w).reshape(h, w))
    assert np.all(m.points[:, 2] == 0)
    quads = m.cells_dict["quad"]
    assert quads.shape == ((h - 1) * (w - 1), 4)
    pd = m.point_data
    assert np.array_equal(pd["displacement"][:, 0], f.u.ravel())
    assert np.array_equal(pd["displacement"][:, 1], f.v.ravel())
    assert np.all(pd["displacement"][:, 2] == 0)
    assert np.allclose(pd["magnitude"], f.magnitude.ravel())
    assert np.allclose(pd["vorticity"], f.vorticity().ravel())
    assert np.allclose(pd["divergence"], f.divergence().ravel())
    assert np.array_equal(pd["brightness"], f.fields["brightness"].ravel())
    assert np.array_equal(pd["mask"].astype(bool), f.mask.ravel())


def test_vtk_itself_reads_vtu_and_xdmf(tmp_path):
    """ParaView uses VTK's readers: the files must load there with all arrays."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXdmf2 import vtkXdmfReader
    from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridReader

    f = _flow()
    for reader, suffix in ((vtkXMLUnstructuredGridReader(), ".vtu"), (vtkXdmfReader(), ".xdmf")):
        reader.SetFileName(str(f.save(tmp_path / f"k{suffix}")))
        reader.Update()
        grid = reader.GetOutputDataObject(0)
        assert grid.GetNumberOfPoints() == f.u.size
        u = vtk_to_numpy(grid.GetPointData().GetArray("u"))
        assert np.array_equal(u, f.u.ravel())
        assert grid.GetPointData().GetArray("brightness") is not None
    r = vtkXMLUnstructuredGridReader()
    r.SetFileName(str(tmp_path / "k.vtu"))
    r.Update()
    conv = vtk_to_numpy(r.GetOutput().GetFieldData().GetArray("conventions"))
    assert conv.astype(np.uint8).tobytes().decode() == CONVENTIONS


def test_derived_vorticity_does_not_clobber_an_estimated_one(tmp_path):
    import meshio

    f = _flow(seed=2)
    f.fields["vorticity"] = np.full(f.shape, 7.0)  # e.g. the vorticity-transport estimate
    p = f.save(tmp_path / "w.vtu")
    pd = meshio.read(p).point_data
    assert np.all(pd["vorticity"] == 7.0)
    assert np.allclose(pd["vorticity_fd"], f.vorticity().ravel())
    g = io.load_flow(p)
    assert "vorticity_fd" not in g.fields and np.all(g.fields["vorticity"] == 7.0)


def test_netcdf_has_the_pivpy_layout(tmp_path):
    """pivpy's schema: dims (y, x, t); u, v, chc over exactly those dims; units attributes."""
    import xarray as xr

    f = _flow(shape=(5, 7))
    with xr.open_dataset(f.save(tmp_path / "p.nc"), engine="h5netcdf") as ds:
        for name in ("u", "v", "chc", "brightness", "pressure"):
            assert ds[name].dims == ("y", "x", "t")
        assert np.array_equal(ds["x"].values, np.arange(7))
        assert np.array_equal(ds["y"].values, np.arange(5))
        assert ds["t"].values.tolist() == [0]
        assert ds["x"].attrs["units"] == "pix" and ds["y"].attrs["units"] == "pix"
        assert ds["u"].attrs["units"] == "pix/dt" and ds["v"].attrs["units"] == "pix/dt"
        assert ds["t"].attrs["units"] == "frame"
        assert "delta_t" in ds.attrs
        chc = ds["chc"].isel(t=0).values
        assert np.array_equal(chc == 1, f.mask) and set(np.unique(chc)) <= {0.0, 1.0}
        # pivpy-style access: ds.u at (x, y) is the displacement of pixel (row=y, col=x)
        assert ds["u"].sel(x=3, y=2, t=0).item() == f.u[2, 3]
    g = _flow(mask=False)
    with xr.open_dataset(g.save(tmp_path / "q.nc"), engine="h5netcdf") as ds:
        assert np.all(ds["chc"].values == 1)


def test_load_foreign_pivpy_like_netcdf(tmp_path):
    import xarray as xr

    u = np.arange(12.0).reshape(3, 4, 1)
    ds = xr.Dataset({"u": (("y", "x", "t"), u), "v": (("y", "x", "t"), -u),
                     "chc": (("y", "x", "t"), np.ones_like(u))},
                    coords={"x": np.arange(4.0), "y": np.arange(3.0), "t": [0]})
    ds.to_netcdf(tmp_path / "f.nc", engine="h5netcdf")
    g = io.load_flow(tmp_path / "f.nc")
    assert np.array_equal(g.u, u[:, :, 0]) and g.mask is None and g.fields == {}
    ds2 = xr.concat([ds, ds.assign_coords(t=[1])], dim="t")
    ds2.to_netcdf(tmp_path / "f2.nc", engine="h5netcdf")
    with pytest.raises(ValueError, match="time steps"):
        io.load_flow(tmp_path / "f2.nc")


def test_unknown_suffix_and_bad_input(tmp_path):
    f = _flow()
    with pytest.raises(ValueError, match=r"supported: \.vtu, \.xdmf, \.nc, \.npz"):
        f.save(tmp_path / "x.csv")
    with pytest.raises(ValueError, match="unknown suffix"):
        io.load_flow(tmp_path / "x.mat")
    with pytest.raises(TypeError, match="femflow.Flow"):
        io.save_flow(np.zeros((3, 3)), tmp_path / "x.npz")
    with pytest.raises(ValueError, match="does not exist"):
        f.save(tmp_path / "nodir" / "x.npz")
    with pytest.raises(FileNotFoundError):
        io.load_flow(tmp_path / "missing.vtu")
    with pytest.raises(ValueError, match="2 x 2"):
        ff.Flow(np.zeros((1, 5)), np.zeros((1, 5))).save(tmp_path / "line.vtu")
    bad = ff.Flow(f.u, f.v, fields={"chc": f.u})
    with pytest.raises(ValueError, match="reserved"):
        bad.save(tmp_path / "b.nc")
    bad = ff.Flow(f.u, f.v, fields={"displacement": f.u})
    with pytest.raises(ValueError, match="reserved"):
        bad.save(tmp_path / "b.vtu")


# --------------------------------------------------------------------------- particles
@pytest.mark.parametrize("suffix", [".vtu", ".vtp"])
@pytest.mark.parametrize("dim", [2, 3])
def test_points_round_trip(tmp_path, suffix, dim):
    rng = np.random.default_rng(5)
    n = 50
    pts = rng.random((n, dim)) * 100
    vec = rng.normal(size=(n, dim))
    inlier = rng.random(n) > 0.3
    target = rng.integers(-1, n, n)
    tracks = [np.array([0, 1, 2, 3]), np.array([10, 11])]
    p = io.save_points(tmp_path / f"p{suffix}", pts, vec,
                       point_data={"inlier": inlier, "target": target, "err": rng.random(n)},
                       lines=tracks, info={"method": "variational", "alpha": 0.8})
    r = io.load_points(p)
    assert np.array_equal(r.points, pts) and np.array_equal(r.vectors, vec)
    assert r.point_data["inlier"].dtype == bool
    assert np.array_equal(r.point_data["inlier"], inlier)
    assert np.array_equal(r.point_data["target"], target)
    assert np.array_equal(r.lines, np.array([[0, 1], [1, 2], [2, 3], [10, 11]]))
    assert r.info["method"] == "variational" and r.info["alpha"] == 0.8
    assert r.info["conventions"].startswith(CONVENTIONS)
    if suffix == ".vtu":  # readable XML comment (the .vtp keeps it as a VTK string array)
        assert CONVENTIONS in p.read_text(encoding="utf-8")[:2000]


def test_points_vtu_cells_and_vtk_reads_vtp(tmp_path):
    import meshio
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    pts = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 1.0]])
    m = meshio.read(io.save_points(tmp_path / "a.vtu", pts, lines=np.array([[0, 1]])))
    assert m.cells_dict["vertex"].ravel().tolist() == [0, 1, 2]
    assert m.cells_dict["line"].tolist() == [[0, 1]]
    r = vtkXMLPolyDataReader()
    r.SetFileName(str(io.save_points(tmp_path / "a.vtp", pts, pts * 0.5)))
    r.Update()
    out = r.GetOutput()
    assert out.GetNumberOfPoints() == 3 and out.GetNumberOfVerts() == 3
    assert out.GetPointData().GetArray("displacement").GetNumberOfComponents() == 3
    assert out.GetFieldData().GetAbstractArray("conventions").GetValue(0).startswith(CONVENTIONS)
    assert io.load_points(tmp_path / "a.vtu").vectors is None


def test_points_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 2\) or \(N, 3\)"):
        io.save_points(tmp_path / "a.vtu", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="one vector per point"):
        io.save_points(tmp_path / "a.vtu", np.zeros((4, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        io.save_points(tmp_path / "a.vtu", np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="line indices"):
        io.save_points(tmp_path / "a.vtu", np.zeros((4, 2)), lines=np.array([[0, 9]]))
    with pytest.raises(ValueError, match="supported: .vtu, .vtp"):
        io.save_points(tmp_path / "a.csv", np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"need \(4,\)"):
        io.save_points(tmp_path / "a.vtu", np.zeros((4, 2)), point_data={"q": np.zeros(3)})


# --------------------------------------------------------------------------- units, series
@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("scale,dt,y_up", [(2e-5, 1e-3, True), (1e-4, None, False),
                                           (None, 0.25, True)])
def test_physical_units_round_trip(tmp_path, suffix, scale, dt, y_up):
    f = _flow()
    p = io.save_flow(f, tmp_path / f"p{suffix}", scale=scale, dt=dt, y_up=y_up)
    g = io.load_flow(p)
    assert np.allclose(g.u, f.u, rtol=1e-12, atol=0) and np.allclose(g.v, f.v, rtol=1e-12, atol=0)
    for k in f.fields:  # other fields keep their own units
        assert np.array_equal(g.fields[k], f.fields[k])
    assert np.array_equal(g.mask, f.mask)
    unit = {(True, True): "m/s", (True, False): "m/frame", (False, True): "px/s"}
    expect = unit[(scale is not None, dt is not None)]
    if suffix == ".nc":
        xr = pytest.importorskip("xarray")
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            assert ds["u"].attrs["units"] == expect and ds.attrs["units"] == expect
            assert ds.attrs["delta_t"] == (dt or 0.0)


def test_y_up_export_matches_the_camera_view(tmp_path):
    """A downward image motion points down on a y-up screen; clockwise stays clockwise."""
    h, w = 9, 11
    r, c = np.mgrid[0:h, 0:w]
    omega = 0.05  # clockwise on the image (y down): vorticity 2Ω > 0 in image axes
    f = ff.Flow(u=-omega * (r - 4) + 0.0, v=omega * (c - 5) + 1.0)
    scale, dt = 1e-3, 0.5
    meshio = pytest.importorskip("meshio")
    mesh = meshio.read(io.save_flow(f, tmp_path / "y.vtu", scale=scale, dt=dt, y_up=True))
    pts = mesh.points.reshape(h, w, 3)
    assert np.allclose(pts[0, :, 1], (h - 1) * scale) and np.allclose(pts[-1, :, 1], 0.0)
    assert np.allclose(pts[:, 0, 0], 0.0) and np.allclose(pts[:, -1, 0], (w - 1) * scale)
    disp = mesh.point_data["displacement"].reshape(h, w, 3)
    assert np.allclose(disp[..., 1], -(f.v * scale / dt))  # v > 0 (down) -> negative y velocity
    vort = mesh.point_data["vorticity"].reshape(h, w)
    assert np.allclose(vort[4, 5], -2 * omega / dt)  # clockwise = negative with y up
    # the quads stay counter-clockwise (positive area) in the y-up axes
    q = mesh.cells_dict["quad"][0]
    x, y = mesh.points[q, 0], mesh.points[q, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0


def test_export_bad_input(tmp_path):
    f = _flow()
    for bad in (0.0, -1.0, np.nan):
        with pytest.raises(ValueError, match="positive finite"):
            io.save_flow(f, tmp_path / "b.nc", scale=bad)
    with pytest.raises(TypeError, match="positive number"):
        io.save_flow(f, tmp_path / "b.nc", dt="1ms")
    with pytest.raises(ValueError, match="not both"):
        io.save_flow(f, tmp_path / "b.nc", export=io.Export(scale=1.0), dt=2.0)


@pytest.mark.parametrize("suffix", [".nc", ".xdmf"])
def test_series_read_back_by_xarray_meshio_and_vtk(tmp_path, suffix):
    flows = [_flow(seed=s) for s in range(3)]
    p = io.save_series(iter(flows), tmp_path / f"s{suffix}", times=[0, 1, 2], dt=0.1, scale=1e-3)
    if suffix == ".nc":
        xr = pytest.importorskip("xarray")
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            assert ds["u"].dims == ("y", "x", "t") and ds.sizes["t"] == 3
            for k, f in enumerate(flows):
                assert np.allclose(ds["u"].isel(t=k).values, f.u * 1e-2)
                assert np.allclose(ds["brightness"].isel(t=k).values, f.fields["brightness"])
                assert np.array_equal(ds["chc"].isel(t=k).values == 1, f.mask)
        return
    import meshio
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline
    from vtkmodules.vtkIOXdmf2 import vtkXdmfReader

    with meshio.xdmf.TimeSeriesReader(p) as r:
        r.read_points_cells()
        assert r.num_steps == 3
        for k, f in enumerate(flows):
            _, pd, _ = r.read_data(k)
            assert np.allclose(pd["v"], f.v.ravel() * 1e-2)
    vr = vtkXdmfReader()  # what ParaView uses: one dataset with 3 time steps
    vr.SetFileName(str(p))
    vr.UpdateInformation()
    steps = vr.GetOutputInformation(0).Get(vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    assert list(steps) == [0.0, 1.0, 2.0]


def test_series_bad_input(tmp_path):
    with pytest.raises(ValueError, match="one pixel grid"):
        io.save_series([_flow(), _flow(shape=(5, 5))], tmp_path / "s.nc", times=[0, 1])
    with pytest.raises(ValueError, match="one time per flow"):
        io.save_series([_flow()], tmp_path / "s.nc", times=[0, 1])
    with pytest.raises(ValueError, match="suffix"):
        io.save_series([_flow()], tmp_path / "s.vtu", times=[0])
    with pytest.raises(TypeError, match="femflow.Flow"):
        io.save_series([np.zeros((3, 3))], tmp_path / "s.nc", times=[0])


def test_dependency_points_one_way_io_to_flow():
    """femflow.flow never imports femflow.io (io imports flow); Flow.save still writes."""
    import ast
    import inspect

    import femflow.flow as fl

    tree = ast.parse(inspect.getsource(fl))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            names = {a.name for a in node.names}
            assert not (node.module in ("io", "femflow.io") or (node.level and "io" in names))
        if isinstance(node, ast.Import):
            assert all(a.name != "femflow.io" for a in node.names)
