"""Tests of femflow.fem.grid: node ordering helpers and cached Q1 operators."""

from __future__ import annotations

import numpy as np
import pytest
from skfem import asm

from femflow.fem import forms, grid, meshes, spaces


def test_to_nodes_to_grid_roundtrip_and_ordering():
    H, W = 3, 5
    field = np.arange(H * W, dtype=float).reshape(H, W)
    x = grid.to_nodes(field)
    assert x.shape == (H * W,)
    m = meshes.image_grid((H, W))
    # node value equals pixel at (row=y, col=x)
    np.testing.assert_array_equal(x, field[m.p[1].astype(int), m.p[0].astype(int)])
    np.testing.assert_array_equal(grid.to_grid(x, (H, W)), field)
    vec = np.stack([field, -field], axis=-1)
    assert grid.to_nodes(vec).shape == (H * W, 2)
    with pytest.raises(ValueError, match="does not match grid"):
        grid.to_grid(x, (4, 4))
    with pytest.raises(ValueError):
        grid.to_nodes(np.zeros(5))


@pytest.mark.parametrize("shape, spacing", [((4, 7), 1.0), ((6, 3), 0.25)])
def test_grid_operators_equal_skfem_assembly(shape, spacing):
    ops = grid.grid_operators(shape, spacing=spacing)
    basis = spaces.scalar(meshes.image_grid(shape, kind="quad", spacing=spacing))
    K = asm(forms.laplace, basis)
    M = asm(forms.mass, basis)
    scale = max(abs(K).max(), abs(M).max())
    assert abs(ops.K - K).max() <= 1e-14 * scale
    assert abs(ops.M - M).max() <= 1e-14 * scale
    np.testing.assert_allclose(ops.m_lumped, np.asarray(M.sum(axis=1)).ravel(), rtol=1e-14)
    assert ops.m_lumped.sum() == pytest.approx((shape[0] - 1) * (shape[1] - 1) * spacing**2)


def test_grid_operators_cached_and_read_only():
    a = grid.grid_operators((16, 16))
    b = grid.grid_operators([16, 16], spacing=1)
    assert a is b
    assert grid.grid_operators((16, 16), spacing=0.5) is not a
    with pytest.raises(ValueError):
        a.K.data[0] = 3.0
    with pytest.raises(ValueError):
        a.m_lumped[0] = 1.0
    S = a.M + 2.0 * a.K  # arithmetic creates new writable matrices
    S.data[0] += 1.0


def test_grid_operators_properties():
    ops = grid.grid_operators((9, 11), spacing=0.5)
    one = np.ones(99)
    np.testing.assert_allclose(ops.K @ one, 0.0, atol=1e-13)  # constants in the kernel
    xy = meshes.image_grid((9, 11), spacing=0.5).p
    # ∫ |∇(x + 2y)|² = 5 |Ω|
    u = xy[0] + 2 * xy[1]
    assert u @ ops.K @ u == pytest.approx(5 * 4.0 * 5.0)


def test_grid_operators_bad_input():
    with pytest.raises(ValueError):
        grid.grid_operators((1, 4))
    with pytest.raises(ValueError):
        grid.grid_operators((4, 4), spacing=-1.0)
    with pytest.raises(TypeError):
        grid.grid_operators(4)


def test_taylor_hood_pixel_layout():
    """Q2 dofs are the pixels (each once); Q1 -> pixel interpolation is exact for bilinear."""
    from femflow.fem import grid as fg
    from femflow.fem import meshes, spaces

    assert fg.odd_shape((8, 9)) == (9, 9)
    shape = fg.odd_shape((10, 7))
    mesh = meshes.image_grid(((shape[0] + 1) // 2, (shape[1] + 1) // 2), spacing=2.0)
    bu, bp = spaces.taylor_hood(mesh)
    iu, iv = fg.taylor_hood_pixel_dofs(bu, shape)
    assert np.array_equal(np.sort(np.concatenate([iu, iv])), np.arange(bu.N))
    rr, cc = np.mgrid[0:shape[0], 0:shape[1]]
    np.testing.assert_allclose(bu.doflocs[0, iu], cc.ravel())
    np.testing.assert_allclose(bu.doflocs[1, iv], rr.ravel())
    x, y = bp.doflocs
    f = lambda c, r: 1.0 + 0.3 * c - 0.2 * r + 0.05 * c * r  # noqa: E731 - bilinear
    np.testing.assert_allclose(fg.q1_to_pixels_matrix(shape) @ f(x, y), f(cc, rr).ravel(),
                               atol=1e-12)
    a = np.arange(6.0).reshape(2, 3)
    assert fg.pad_to(a, (3, 3)).tolist() == [[0, 1, 2], [3, 4, 5], [3, 4, 5]]
