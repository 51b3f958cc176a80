"""Tests of femflow.fem.meshes: image grids, Delaunay meshes, fitted domain meshes."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from femflow.fem import meshes


def _detj(mesh):
    """det J at an interior reference point of every cell -> (nelems,)."""
    X = np.full((mesh.dim(), 1), 0.2)
    return mesh.mapping().detDF(X)[:, 0]


@pytest.mark.parametrize("kind", ["quad", "tri"])
def test_image_grid_node_ordering_and_orientation(kind):
    H, W, s = 4, 6, 0.5
    m = meshes.image_grid((H, W), kind=kind, spacing=s)
    assert m.p.shape == (2, H * W)
    rows, cols = np.divmod(np.arange(H * W), W)
    np.testing.assert_array_equal(m.p[0], cols * s)
    np.testing.assert_array_equal(m.p[1], rows * s)
    assert m.nelements == (H - 1) * (W - 1) * (1 if kind == "quad" else 2)
    assert np.all(_detj(m) > 0)
    # the cells tile the rectangle exactly
    area = np.abs(_detj(m)).sum() * (1.0 if kind == "quad" else 0.5)
    assert area == pytest.approx((H - 1) * (W - 1) * s**2)


def test_image_grid_large_is_fast_enough():
    m = meshes.image_grid((1024, 1024))
    assert m.nvertices == 1024**2
    assert m.t[:, -1].tolist() == [1022 * 1024 + 1022, 1022 * 1024 + 1023,
                                   1023 * 1024 + 1023, 1023 * 1024 + 1022]


@pytest.mark.parametrize("bad, err", [
    ((1, 5), ValueError),
    ((5, 5, 5), TypeError),
    ("ab", TypeError),
])
def test_image_grid_bad_shape(bad, err):
    with pytest.raises(err):
        meshes.image_grid(bad)


def test_image_grid_bad_kind_and_spacing():
    with pytest.raises(ValueError, match="kind"):
        meshes.image_grid((3, 3), kind="hex")
    with pytest.raises(ValueError, match="spacing"):
        meshes.image_grid((3, 3), spacing=0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_delaunay_keeps_node_order(dim):
    rng = np.random.default_rng(1)
    pts = rng.random((60, dim))
    m = meshes.delaunay(pts)
    assert type(m).__name__ == ("MeshTri1" if dim == 2 else "MeshTet1")
    np.testing.assert_array_equal(m.p, pts.T)
    assert np.all(_detj(m) > 0)
    # Delaunay of random points covers the convex hull: total volume equals hull volume
    from scipy.spatial import ConvexHull

    vol = _detj(m).sum() / (2 if dim == 2 else 6)
    assert vol == pytest.approx(ConvexHull(pts).volume, rel=1e-10)


def test_delaunay_error_cases():
    with pytest.raises(ValueError, match="at least 3 points"):
        meshes.delaunay(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="at least 4 points"):
        meshes.delaunay(np.eye(3))
    with pytest.raises(ValueError, match=r"shape \(N, 2\) or \(N, 3\)"):
        meshes.delaunay(np.zeros((5, 4)))
    pts = np.random.default_rng(0).random((10, 2))
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN/inf at indices \[3\]"):
        meshes.delaunay(bad)
    bad = pts.copy()
    bad[7] = bad[2]
    with pytest.raises(ValueError, match=r"duplicate.*\[\[2, 7\]\]"):
        meshes.delaunay(bad)
    t = np.linspace(0, 1, 8)
    with pytest.raises(ValueError, match="collinear"):
        meshes.delaunay(np.column_stack((t, 2 * t + 1)))
    rng = np.random.default_rng(2)
    planar = np.column_stack((rng.random((20, 2)), np.zeros(20)))
    with pytest.raises(ValueError, match="coplanar"):
        meshes.delaunay(planar)
    with pytest.raises(TypeError):
        meshes.delaunay(np.array([["a", "b"]] * 4))


def test_delaunay_removes_zero_volume_slivers(caplog):
    # a cubic lattice is co-spherical: qhull's triangulated output contains flat tets
    g = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    # nearly collinear hull points in 2-D give flat triangles too
    x = np.linspace(0.0, 1.0, 6)
    bottom = np.column_stack((x, 1e-15 * np.array([0, 1, -1, 1, -1, 0])))
    flat2d = np.vstack((bottom, [[0.0, 1.0], [1.0, 1.0], [0.5, 0.6]]))
    for pts, volume in ((g, 27.0), (flat2d, 1.0)):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="femflow.fem.meshes"):
            m = meshes.delaunay(pts)
        assert "zero-volume sliver" in caplog.text
        vol = _detj(m) / (2 if pts.shape[1] == 2 else 6)
        assert vol.min() > 1e-10 * vol.mean()
        assert vol.sum() == pytest.approx(volume, rel=1e-9)
        assert np.unique(m.t).size == pts.shape[0]  # every point still in a simplex


def test_delaunay_reports_points_in_no_simplex():
    rng = np.random.default_rng(0)
    pts = rng.random((20, 2))
    pts = np.vstack([pts, pts[5] + 1e-14])  # distinct, but below qhull's precision
    with pytest.warns(RuntimeWarning, match=r"in no simplex \(indices \[20\]\)"):
        m = meshes.delaunay(pts)
    assert m.p.shape[1] == 21 and 20 not in m.t  # node order kept, point unused


@pytest.mark.parametrize("name", ["annulus", "channel_cylinders"])
def test_load_fitted_meshes(name):
    m = meshes.load_mesh(name)
    assert m.nelements > 1000
    assert np.all(_detj(m) != 0)
    bf = np.concatenate(list(m.boundaries.values()))
    assert np.array_equal(np.sort(bf), np.sort(m.boundary_facets()))  # all tagged, once
    area = np.abs(_detj(m)).sum() / 2
    if name == "annulus":
        assert set(m.boundaries) == {"inner", "outer"}
        r = np.hypot(*m.p)
        assert r.min() == pytest.approx(100.0) and r.max() == pytest.approx(220.0)
        assert area == pytest.approx(np.pi * (220**2 - 100**2), rel=5e-3)  # polygonal
    else:
        assert set(m.boundaries) == {"inlet", "outlet", "walls", "cylinders"}
        assert area == pytest.approx(800 * 300 - 2 * np.pi * 40**2, rel=5e-3)


def test_load_mesh_regenerates_when_file_missing(monkeypatch, tmp_path):
    import shutil

    from_file = meshes.load_mesh("annulus")
    shutil.copy(meshes.MESH_DIR / "make_meshes.py", tmp_path)  # script only, no .msh
    monkeypatch.setattr(meshes, "MESH_DIR", tmp_path)
    regenerated = meshes.load_mesh("annulus")
    np.testing.assert_allclose(regenerated.p, from_file.p, atol=1e-9)
    np.testing.assert_array_equal(regenerated.t, from_file.t)
    assert {k: len(v) for k, v in regenerated.boundaries.items()} == \
        {k: len(v) for k, v in from_file.boundaries.items()}
    monkeypatch.setattr(meshes, "MESH_DIR", tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="source checkout"):
        meshes.load_mesh("annulus")
    with pytest.raises(ValueError, match="unknown mesh"):
        meshes.load_mesh("sphere")
