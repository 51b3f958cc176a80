"""Tests of femflow.fem.forms against exact integrals of polynomial fields."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from skfem import asm

import femflow.fem.forms as F
from femflow.fem import meshes, spaces

OWN_FORMS = ["laplace", "mass", "source", "weighted_mass", "weighted_laplace", "advection",
             "vector_laplace", "vector_mass", "divergence", "vector_source", "viscous",
             "convection"]


@pytest.fixture(scope="module", params=["quad", "tri"])
def mesh(request):
    # domain [0, 3] x [0, 2]
    return meshes.image_grid((5, 7), kind=request.param, spacing=0.5)


def test_forms_are_documented_with_their_term():
    for name in OWN_FORMS:
        form = getattr(F, name)
        doc = form.form.__doc__ or ""
        assert "∫" in doc, f"{name} docstring must state its integral"


def test_scalar_forms_exact(mesh):
    b = spaces.scalar(mesh, 2)
    x, y = b.doflocs
    u = x**2 + x * y  # in Q2/P2 exactly
    M = asm(F.mass, b)
    K = asm(F.laplace, b)
    one = np.ones(b.N)
    assert one @ M @ one == pytest.approx(6.0)
    assert one @ M @ u == pytest.approx(18.0 + 9.0)  # ∫ x² + ∫ xy = 2*9 + 9/2*2
    # ∫ |∇u|² = ∫ (2x + y)² + x² = ∫ 4x² + 4xy + y² + x²
    exact = 5 * 18.0 + 4 * 9.0 + 3 * 8.0 / 3.0
    assert u @ K @ u == pytest.approx(exact)
    c = 2.0 + 0.0 * x
    np.testing.assert_allclose((asm(F.weighted_mass, b, c=c) - 2 * M).toarray(), 0, atol=1e-12)
    np.testing.assert_allclose((asm(F.weighted_laplace, b, k=c) - 2 * K).toarray(), 0,
                               atol=1e-12)
    load = asm(F.source, b, f=spaces.at_quadrature(b, lambda x, y: x * y))
    assert load @ one == pytest.approx(9.0)  # ∫ xy
    assert asm(F.source, b, f=u) @ one == pytest.approx(27.0)  # dof vector interpolated


def test_vector_forms_exact(mesh):
    bu, bp = spaces.taylor_hood(mesh)
    ix, iy = bu.split_indices()
    A = asm(F.vector_laplace, bu)
    K = asm(F.laplace, spaces.scalar(mesh, 2))
    # components decouple: A restricted to each component equals the scalar Laplacian
    assert abs(A[ix][:, ix] - K).max() < 1e-12
    assert abs(A[ix][:, iy]).max() < 1e-12
    x, y = bu.doflocs
    u = np.where(np.isin(np.arange(bu.N), ix), x * y, -0.5 * y**2)  # div u = 0
    B = asm(F.divergence, bu, bp)
    np.testing.assert_allclose(B @ u, 0.0, atol=1e-12)
    w = np.where(np.isin(np.arange(bu.N), ix), x, y)  # div w = 2
    q = np.ones(bp.N)
    assert q @ B @ w == pytest.approx(12.0)
    shear = np.where(np.isin(np.arange(bu.N), ix), y, 0.0)  # ε = [[0, .5], [.5, 0]]
    assert shear @ asm(F.viscous, bu) @ shear == pytest.approx(6.0)
    assert shear @ A @ shear == pytest.approx(6.0)
    Mv = asm(F.vector_mass, bu)
    assert w @ Mv @ w == pytest.approx(18.0 + 8.0)  # ∫ x² + y²
    f = spaces.at_quadrature(bu, lambda x, y: np.array([np.ones_like(x), y]))
    assert asm(F.vector_source, bu, f=f) @ w == pytest.approx(4.5 * 2 + 8.0 / 3.0 * 3)
    assert sp.issparse(A)


def test_advection_and_convection_exact_and_skew(mesh):
    bs = spaces.scalar(mesh, 2)
    bv = spaces.vector(mesh, 2)
    ix, iy = bv.split_indices()
    x, y = bs.doflocs
    # rigid rotation about the domain centre (1.5, 1): divergence free, in P2/Q2
    bx, by = -(y - 1.0), x - 1.5
    b = np.empty(bv.N)
    b[ix], b[iy] = bx, by
    one = np.ones(bs.N)
    const = np.zeros(bv.N)
    const[ix] = 1.0  # b = (1, 0)
    C = asm(F.advection, bs, b=bv.interpolate(const))  # same quadrature as bs
    assert one @ C @ x**2 == pytest.approx(18.0)  # ∫ ∂x(x²) = ∫ 2x
    Cv = asm(F.convection, bv, b=const)
    u = np.zeros(bv.N)
    u[ix] = x**2
    assert np.ones(bv.N) @ Cv @ u == pytest.approx(18.0)
    # ∫ (b·∇u) v = −∫ (b·∇v) u when div b = 0 and u, v vanish on ∂Ω
    for basis, form, coef in ((bs, F.advection, bv.interpolate(b)), (bv, F.convection, b)):
        A = asm(form, basis, b=coef)
        keep = basis.complement_dofs(basis.get_dofs())
        S = (A + A.T)[keep][:, keep]
        assert abs(S).max() < 1e-12 * abs(A).max()
