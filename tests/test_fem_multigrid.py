"""Tests of femflow.fem.multigrid: exact operator, symmetric V-cycle, grid-independent CG."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from skfem import asm

from femflow.fem import forms, grid, meshes, multigrid, spaces


def _data_blocks(shape, c, seed, fraction=1.0):
    """Random rank-one data blocks g gᵀ (as the lumped data term), on a fraction of pixels."""
    rng = np.random.default_rng(seed)
    n = shape[0] * shape[1]
    g = rng.normal(size=(n, c)) * 0.3
    if c == 3:
        g[:, 2] = -1.0
    keep = rng.random(n) < fraction
    m = grid.lumped_mass(shape) * keep
    return (g[:, :, None] * g[:, None, :]) * m[:, None, None]


@pytest.mark.parametrize("shape, c", [((5, 8), 2), ((7, 4), 3), ((6, 6), 1), ((2, 5), 2)])
def test_operator_equals_skfem_assembly_plus_blocks(shape, c):
    w = [5e-3, 7e-3, 10.0][:c]
    D = _data_blocks(shape, c, seed=1)
    mg = multigrid.GridMultigrid(shape, w)
    mg.update(D)
    K = asm(forms.laplace, spaces.scalar(meshes.image_grid(shape, kind="quad")))
    n = shape[0] * shape[1]
    ref = sp.kron(K, sp.diags(w)) + sp.block_diag(list(D))
    ref = ref.toarray()
    assert np.abs(mg.to_sparse().toarray() - ref).max() <= 1e-14 * np.abs(ref).max()
    X = np.random.default_rng(2).normal(size=(n, c))
    np.testing.assert_allclose(mg.apply(X).ravel(), ref @ X.ravel(), rtol=1e-12, atol=1e-14)


def test_galerkin_coarse_operators_are_exact_triple_products():
    shape = (9, 6)  # odd sizes: aggregates of 1 or 2 pixels at the far border
    hier = multigrid.grid_hierarchy(shape, max_coarse=4)
    assert len(hier.K) >= 3
    X0 = np.random.default_rng(9).normal(size=(shape[0] * shape[1], 2))
    Kref = grid.grid_stiffness(shape)
    np.testing.assert_allclose(hier.K[0] @ X0, Kref @ X0, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(hier.K[0] @ X0[:, 0], Kref @ X0[:, 0], rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(hier.K[0].diagonal(), Kref.diagonal())
    for lvl in range(len(hier.K) - 1):
        P = hier.prolongation(lvl)
        ref = (P.T @ hier.stiffness(lvl) @ P).toarray()
        X = np.random.default_rng(lvl).normal(size=(P.shape[0], 3))
        np.testing.assert_allclose(hier.restrict(lvl, X), P.T @ X, rtol=1e-14, atol=1e-14)
        E = X[:P.shape[1]]
        np.testing.assert_array_equal(hier.prolong(lvl, E), P @ E)
        assert np.abs(hier.K[lvl + 1].toarray() - ref).max() <= 1e-13
        # M-matrix with zero row sums at every level (the smoother's spectral bound rests on it)
        Kc = hier.K[lvl + 1].toarray()
        assert np.abs(Kc.sum(axis=1)).max() <= 1e-13
        off = Kc - np.diag(np.diag(Kc))
        assert off.max() <= 1e-15


def test_vcycle_is_symmetric_positive_definite():
    shape, c = (12, 10), 2
    mg = multigrid.GridMultigrid(shape, [5e-3, 5e-3], max_coarse=4)
    mg.update(_data_blocks(shape, c, seed=3, fraction=0.6))
    n = c * shape[0] * shape[1]
    B = np.column_stack([mg.preconditioner.matvec(e) for e in np.eye(n)])
    assert np.abs(B - B.T).max() <= 1e-10 * np.abs(B).max()
    assert np.linalg.eigvalsh(0.5 * (B + B.T)).min() > 0


def test_smoother_spectral_bound_holds():
    """Block-Jacobi-scaled operator has its spectrum in (0, 2] (the Chebyshev interval)."""
    shape, c = (10, 9), 2
    mg = multigrid.GridMultigrid(shape, [5e-3, 5e-3])
    mg.update(_data_blocks(shape, c, seed=4, fraction=0.5))
    A = mg.to_sparse().toarray()
    Binv = mg._Binv[0].toarray()
    ev = np.linalg.eigvals(Binv @ A).real
    assert ev.max() <= 2.0 + 1e-12 and ev.min() > 0


@pytest.mark.parametrize("fraction", [1.0, 0.05])
def test_cg_iterations_do_not_grow_with_the_grid(fraction):
    """Multigrid-preconditioned CG: iterations bounded as h → 0 (data everywhere or sparse)."""
    its = []
    for n in (32, 64, 128):
        shape = (n, n)
        mg = multigrid.GridMultigrid(shape, [5e-3, 5e-3])
        mg.update(_data_blocks(shape, 2, seed=5, fraction=fraction))
        rng = np.random.default_rng(6)
        x_true = rng.normal(size=(n * n, 2))
        b = mg.apply(x_true)
        x, info = mg.solve(b, rtol=1e-8, maxiter=200)
        assert info.converged
        A = mg.to_sparse()
        ref = spla.spsolve(A.tocsc(), b.ravel()).reshape(-1, 2)
        assert np.abs(x - ref).max() <= 1e-5 * np.abs(ref).max()
        its.append(info.iterations)
    assert its[-1] <= its[0] + 6, its
    # far fewer than unpreconditioned CG
    mg0 = multigrid.GridMultigrid((64, 64), [5e-3, 5e-3])
    mg0.update(_data_blocks((64, 64), 2, seed=5, fraction=fraction))
    b = mg0.apply(np.random.default_rng(6).normal(size=(64 * 64, 2))).ravel()
    it_plain = []
    spla.cg(mg0.operator, b, rtol=1e-8, maxiter=2000, callback=lambda _x: it_plain.append(1))
    assert len(it_plain) > 5 * its[1]


def test_scalar_poisson_with_mass_shift():
    """c = 1: (μ K + M_L) u = M_L f, as a Stokes velocity component or Helmholtz step uses it."""
    shape = (40, 50)
    m = grid.lumped_mass(shape)
    mg = multigrid.GridMultigrid(shape, [2.0])
    mg.update(m[:, None, None])
    f = np.random.default_rng(7).normal(size=m.size)
    x, info = mg.solve((m * f)[:, None], rtol=1e-10, maxiter=100)
    A = 2.0 * grid.grid_operators(shape).K + sp.diags(m)
    np.testing.assert_allclose(x[:, 0], spla.spsolve(A.tocsc(), m * f), rtol=1e-7, atol=1e-9)
    assert info.iterations < 30


def test_bad_input():
    with pytest.raises(ValueError, match="weights"):
        multigrid.GridMultigrid((8, 8), [-1.0, 1.0])
    with pytest.raises(ValueError, match="degree"):
        multigrid.GridMultigrid((8, 8), [1.0], degree=0)
    mg = multigrid.GridMultigrid((8, 8), [1.0, 1.0])
    with pytest.raises(RuntimeError, match="update"):
        mg.solve(np.zeros((64, 2)))
    with pytest.raises(ValueError, match="blocks must have shape"):
        mg.update(np.zeros((64, 3, 3)))
    mg.update(None)
    with pytest.raises(ValueError, match="rhs must have"):
        mg.solve(np.zeros(10))
    with pytest.raises(ValueError, match="image grid needs at least 2x2"):
        multigrid.GridMultigrid((1, 8), [1.0])


@pytest.mark.parametrize("shape", [(7, 9), (8, 8), (13, 6), (2, 5), (3, 2), (40, 33)])
def test_masked_hierarchy_stencil_galerkin_equals_the_triple_product(shape):
    """The masked hierarchy's coarse operators come from the 9-point stencils; they equal
    the sparse triple products ``Pᵀ K P`` of the 2×2 aggregation, and the active sets
    the aggregated ones, on even, odd and narrow grids with zero-weight cells."""
    import scipy.sparse as sp

    from femflow.fem import multigrid as fmg
    rng = np.random.default_rng(sum(shape))
    wc = rng.random((shape[0] - 1, shape[1] - 1))
    wc[wc < 0.2] = 0.0
    hier = fmg.masked_grid_hierarchy(wc, max_coarse=4)
    K, act = fmg.cell_stiffness(wc).tocsr(), fmg.cell_stiffness(wc).diagonal() > 0
    h, w = shape
    for lvl in range(len(hier.K)):
        assert hier.shapes[lvl] == (h, w)
        assert abs(hier.K[lvl].tocsr() - K).max() < 1e-13 * abs(K).max()
        assert np.array_equal(hier.active[lvl], act)
        P = sp.kron(fmg._aggregation_1d(h), fmg._aggregation_1d(w), format="csr")
        K, act = (P.T @ K @ P).tocsr(), (P.T @ act.astype(float)) > 0
        h, w = (h + 1) // 2, (w + 1) // 2
