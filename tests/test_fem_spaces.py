"""Tests of femflow.fem.spaces: element choice, dof layout, Taylor–Hood pairs."""

from __future__ import annotations

import numpy as np
import pytest
from skfem import asm

from femflow.fem import forms, meshes, spaces


@pytest.fixture(scope="module")
def all_meshes():
    rng = np.random.default_rng(0)
    return {
        "quad": meshes.image_grid((4, 5), kind="quad"),
        "tri": meshes.image_grid((4, 5), kind="tri"),
        "tet": meshes.delaunay(rng.random((30, 3))),
    }


@pytest.mark.parametrize("kind, order, name", [
    ("quad", 1, "ElementQuad1"), ("quad", 2, "ElementQuad2"),
    ("tri", 1, "ElementTriP1"), ("tri", 2, "ElementTriP2"),
    ("tet", 1, "ElementTetP1"), ("tet", 2, "ElementTetP2"),
])
def test_scalar_element_choice(all_meshes, kind, order, name):
    b = spaces.scalar(all_meshes[kind], order)
    assert type(b.elem).__name__ == name
    if order == 1:  # one dof per node, dof i = node i (pixel row*W + col)
        assert b.N == all_meshes[kind].nvertices
        np.testing.assert_array_equal(b.doflocs, all_meshes[kind].p)


def test_vector_basis_interleaved(all_meshes):
    m = all_meshes["tri"]
    b = spaces.vector(m, 1)
    assert b.N == 2 * m.nvertices
    ix, iy = b.split_indices()
    np.testing.assert_array_equal(ix, 2 * np.arange(m.nvertices))
    np.testing.assert_array_equal(iy, 2 * np.arange(m.nvertices) + 1)


@pytest.mark.parametrize("kind", ["quad", "tri", "tet"])
def test_taylor_hood_shares_quadrature(all_meshes, kind):
    bu, bp = spaces.taylor_hood(all_meshes[kind])
    np.testing.assert_array_equal(bu.X, bp.X)
    B = asm(forms.divergence, bu, bp)
    assert B.shape == (bp.N, bu.N)
    dim = all_meshes[kind].dim()
    assert bu.N == dim * spaces.scalar(all_meshes[kind], 2).N


def test_at_quadrature_and_bad_input(all_meshes):
    b = spaces.scalar(all_meshes["quad"], 1)
    vals = spaces.at_quadrature(b, lambda x, y: x + y)
    assert vals.shape == (b.nelems, b.X.shape[1])
    assert asm(forms.source, b, f=vals).sum() == pytest.approx(3 * 4 * (1.5 + 2.0))
    with pytest.raises(ValueError, match="order"):
        spaces.scalar(all_meshes["quad"], 3)
    with pytest.raises(TypeError):
        spaces.element(object(), 1)
