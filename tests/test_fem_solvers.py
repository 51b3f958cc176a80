"""Tests of femflow.fem.solvers: AMG-preconditioned CG and the reusable Stokes solver."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from skfem import asm, condense

from femflow.fem import forms, grid, meshes, solvers, spaces


@pytest.fixture(scope="module")
def grid_system():
    ops = grid.grid_operators((48, 48))
    A = (ops.M + 1e2 * ops.K).tocsr()  # H&S-like: data (mass) + λ smoothness
    b = np.random.default_rng(3).standard_normal(A.shape[0])
    return A, b


def test_solve_spd_converges_to_direct_solution(grid_system):
    A, b = grid_system
    x, info = solvers.solve_spd(A, b, rtol=1e-10)
    assert info.converged and info.method == "cg+amg"
    assert info.residual <= 1e-9
    np.testing.assert_allclose(np.linalg.norm(b - A @ x) / np.linalg.norm(b), info.residual,
                               rtol=1e-6)
    xd = spla.spsolve(A.tocsc(), b)
    assert np.linalg.norm(x - xd) <= 1e-7 * np.linalg.norm(xd)


def test_solve_spd_reports_non_convergence(grid_system):
    A, b = grid_system
    with pytest.warns(RuntimeWarning, match="did not converge"):
        x, info = solvers.solve_spd(A, b, M=False, maxiter=1)
    assert info.converged is False
    assert info.iterations == 1
    assert info.residual > 1e-3


def test_amg_cuts_cg_iterations(grid_system):
    A, b = grid_system
    P = solvers.amg(A)
    _, plain = solvers.solve_spd(A, b, M=False, rtol=1e-8)
    _, pre = solvers.solve_spd(A, b, M=P, rtol=1e-8)
    assert plain.converged and pre.converged
    assert pre.iterations * 4 < plain.iterations, (pre.iterations, plain.iterations)
    # the preconditioner is symmetric positive definite (valid for CG)
    rng = np.random.default_rng(0)
    u, v = rng.standard_normal((2, A.shape[0]))
    assert u @ P.matvec(v) == pytest.approx(v @ P.matvec(u), rel=1e-10)
    assert u @ P.matvec(u) > 0


def test_amg_vector_system_with_block_size():
    m = meshes.image_grid((33, 33), kind="tri", spacing=1 / 32)
    b = spaces.vector(m, 2)
    A = asm(forms.vector_laplace, b)
    rhs = asm(forms.vector_source, b, f=np.ones(b.N))
    AII, bI, _, _ = condense(A, rhs, D=b.get_dofs().all())
    _, info = solvers.solve_spd(AII, bI, M=solvers.amg(AII, block_size=2), rtol=1e-8)
    assert info.converged and info.iterations < 30
    with pytest.raises(ValueError, match="block_size"):
        solvers.amg(sp.eye(5, format="csr"), block_size=2)


def test_solve_spd_edge_cases(grid_system):
    A, b = grid_system
    x, info = solvers.solve_spd(A, np.zeros_like(b))
    assert info.converged and info.iterations == 0 and not x.any()
    with pytest.raises(ValueError, match="shape"):
        solvers.solve_spd(A, b[:-1])
    bad = b.copy()
    bad[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        solvers.solve_spd(A, bad)
    with pytest.raises(ValueError, match="LinearOperator"):
        solvers.solve_spd(spla.aslinearoperator(A), b)


# ------------------------------------------------------------------ Stokes

def _channel(n_rows=9, n_cols=17, length=2.0):
    h = length / (n_cols - 1)
    m = meshes.image_grid((n_rows, n_cols), kind="quad", spacing=h)
    L, H = length, (n_rows - 1) * h
    tol = 1e-9
    m = m.with_boundaries({
        "inlet": lambda x: np.abs(x[0]) < tol,
        "outlet": lambda x: np.abs(x[0] - L) < tol,
        "walls": lambda x: (np.abs(x[1]) < tol) | (np.abs(x[1] - H) < tol),
    })
    return m, L, H


def test_stokes_poiseuille_with_outflow_is_exact():
    """Q2–Q1 reproduces plane Poiseuille flow (quadratic u, linear p) to solver accuracy,
    with a do-nothing outlet (pressure unique, p = 0 at the outlet)."""
    m, L, H = _channel()
    mu, G = 0.7, 3.0  # pressure gradient -G

    def u_exact(x, y):
        return np.array([G / (2 * mu) * y * (H - y), 0 * x])

    S = solvers.StokesSolver(m, mu=mu, dirichlet=["inlet", "walls"])
    assert not S.pressure_nullspace
    u, p, info = S.solve(g=u_exact)
    assert info.converged
    np.testing.assert_allclose(u, S.interpolate(u_exact), atol=1e-7)
    np.testing.assert_allclose(p, G * (L - S.basis_p.doflocs[0]), atol=1e-6)
    # the same Dirichlet set given as dofs, data given as values on those dofs
    bu = S.basis_u
    S2 = solvers.StokesSolver(m, mu=mu, dirichlet=bu.get_dofs(["inlet", "walls"]))
    np.testing.assert_array_equal(S2.dirichlet_dofs, S.dirichlet_dofs)
    u2, p2, _ = S2.solve(g=S.interpolate(u_exact)[S.dirichlet_dofs])
    np.testing.assert_allclose(u2, S.interpolate(u_exact), atol=1e-7)  # solver tolerance
    np.testing.assert_allclose(p2, p, atol=1e-6)


def test_stokes_reuse_identical_and_rhs_equivalence():
    m = meshes.delaunay(np.random.default_rng(5).random((150, 2)))
    S = solvers.StokesSolver(m, mu=2.0)

    def f(x, y):
        return np.array([np.sin(3 * y), np.cos(2 * x)])

    u1, p1, i1 = S.solve(f=f)
    u2, p2, i2 = S.solve(f=f)
    np.testing.assert_array_equal(u1, u2)
    np.testing.assert_array_equal(p1, p2)
    assert i1.iterations == i2.iterations and i1.converged
    # an assembled right-hand side (adjoint use) gives the same solution
    rhs = asm(forms.vector_source, S.basis_u, f=spaces.at_quadrature(S.basis_u, f))
    u3, p3, _ = S.solve(rhs=rhs)
    np.testing.assert_allclose(u3, u1, atol=1e-12 + 1e-9 * np.abs(u1).max())
    # zero mean pressure (Dirichlet on all of ∂Ω)
    mp = asm(forms.mass, S.basis_p) @ np.ones(S.basis_p.N)
    assert abs(mp @ p1) < 1e-10 * np.abs(p1).max()
    # the discrete velocity is weakly divergence free
    B = asm(forms.divergence, S.basis_u, S.basis_p)
    assert np.abs(B @ u1).max() < 1e-7 * np.abs(u1).max()


def test_stokes_couette_on_fitted_annulus():
    """Rotating inner cylinder, fixed outer: u_θ = A r + B/r (Stokes: p constant)."""
    m = meshes.load_mesh("annulus", h=25.0)
    r1, r2, omega = 100.0, 220.0, 0.01
    S = solvers.StokesSolver(m, mu=1.0)

    def g(x, y):
        inner = np.hypot(x, y) < 0.5 * (r1 + r2)
        return omega * np.where(inner, 1.0, 0.0) * np.array([-y, x])

    u, p, info = S.solve(g=g)
    assert info.converged
    ix, iy = S.basis_u.split_indices()
    x, y = S.basis_u.doflocs[:, ix]
    r = np.hypot(x, y)
    ut = (-y * u[ix] + x * u[iy]) / r
    A = -omega * r1**2 / (r2**2 - r1**2)
    B = omega * r1**2 * r2**2 / (r2**2 - r1**2)
    err = np.abs(ut - (A * r + B / r)).max() / (omega * r1)
    assert err < 0.02  # polygonal boundary (h = 25) limits the accuracy
    assert np.abs(p).max() < 0.02 * omega * r1


def test_stokes_non_convergence_warns_and_bad_input():
    m, _, _ = _channel()
    S = solvers.StokesSolver(m)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        _, _, info = S.solve(f=lambda x, y: np.array([np.ones_like(x), x]), maxiter=2)
    assert not info.converged and info.iterations == 2
    assert any("did not converge" in str(w.message) for w in rec)
    with pytest.raises(ValueError, match="viscosity"):
        solvers.StokesSolver(m, mu=0.0)
    with pytest.raises(ValueError, match="unknown boundary"):
        solvers.StokesSolver(m, dirichlet="lid")
    with pytest.raises(ValueError, match="dof indices"):
        solvers.StokesSolver(m, dirichlet=[-1])
    with pytest.raises(ValueError, match="shape"):
        S.solve(f=np.ones(3))


def test_stokes_3d_delaunay_tets():
    """P2–P1 on a Delaunay tet mesh: converges, weakly divergence free, zero-mean p."""
    g = np.linspace(0.0, 1.0, 5)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    inner = np.all((pts > 0) & (pts < 1), axis=1)
    pts[inner] += np.random.default_rng(1).uniform(-0.05, 0.05, (inner.sum(), 3))
    S = solvers.StokesSolver(meshes.delaunay(pts))
    u, p, info = S.solve(f=lambda x, y, z: np.array([np.sin(3 * y), np.cos(2 * z), x * y]))
    assert info.converged and S.dim == 3
    B = asm(forms.divergence, S.basis_u, S.basis_p)
    assert np.abs(B @ u).max() < 1e-7 * np.abs(u).max()
    mp = asm(forms.mass, S.basis_p) @ np.ones(S.basis_p.N)
    assert abs(mp @ p) < 1e-10 * np.abs(p).max()


def test_cg_columns_solves_every_column_of_one_spd_matrix():
    # the 2-D Laplacian plus a varying diagonal, three right-hand sides of different scale
    n = 24
    lap = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    A = (sp.kronsum(lap, lap) + sp.diags(np.linspace(0.1, 2.0, n * n))).tocsr()
    rng = np.random.default_rng(3)
    B = rng.standard_normal((n * n, 3)) * np.array([1.0, 1e-3, 1e3])
    X, its, ok = solvers.cg_columns(A, B, np.zeros_like(B), 1.0 / A.diagonal(), rtol=1e-10,
                                    maxiter=2000)
    assert ok.all() and 0 < its < 2000
    ref = spla.spsolve(A.tocsc(), B)
    rel = np.linalg.norm(X - ref, axis=0) / np.linalg.norm(ref, axis=0)
    assert np.all(rel < 1e-7), rel
    # a zero column stays zero and counts as converged
    B[:, 1] = 0.0
    X, _, ok = solvers.cg_columns(A, B, np.zeros_like(B), 1.0 / A.diagonal(), rtol=1e-10,
                                  maxiter=2000)
    assert ok.all() and not X[:, 1].any()
    # a capped run reports the columns that did not converge
    _, its, ok = solvers.cg_columns(A, B, np.zeros_like(B), 1.0 / A.diagonal(), rtol=1e-12,
                                    maxiter=3)
    assert its == 3 and not ok[0] and not ok[2]
