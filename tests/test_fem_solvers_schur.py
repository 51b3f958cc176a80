"""Tests of the saddle-point layer of femflow.fem.solvers: Schur-complement CG
(thesis eq. 5.40) and the inner solves."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from femflow.fem import solvers


def _saddle(rng, n=80, m=25):
    G = sp.random(n, n, density=0.08, random_state=7)
    A = (G @ G.T + sp.eye(n) * 2.0).tocsr()
    B = sp.random(m, n, density=0.15, random_state=8).tocsr() + sp.eye(m, n)
    f, g = rng.standard_normal(n), rng.standard_normal(m)
    K = sp.bmat([[A, B.T], [B, None]], format="csc")
    z = sp.linalg.spsolve(K, np.concatenate([f, g]))
    return A, B.tocsr(), f, g, z[:n], z[n:]


@pytest.mark.parametrize("method", ["direct", "amg"])
def test_schur_cg_matches_direct_kkt_solve(rng, method):
    A, B, f, g, x_ref, y_ref = _saddle(rng)
    inner = solvers.InnerSolve(A, method=method, rtol=1e-12)
    x, y, info = solvers.solve_schur_cg(inner, B, f, g, rtol=1e-11, maxiter=500)
    assert info.converged
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-7 * np.abs(x_ref).max())
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-7 * np.abs(y_ref).max())
    assert inner.calls <= info.iterations + 3  # one per CG iteration + rhs, start, final


def test_schur_cg_warm_start_and_nonconvergence_warning(rng):
    A, B, f, g, x_ref, y_ref = _saddle(rng)
    inner = solvers.InnerSolve(A, method="direct")
    _, _, info = solvers.solve_schur_cg(inner, B, f, g, y0=y_ref, rtol=1e-8)
    assert info.iterations <= 1
    with pytest.warns(RuntimeWarning, match="did not converge"):
        _, _, info = solvers.solve_schur_cg(inner, B, f, g, rtol=1e-14, maxiter=2)
    assert not info.converged


def test_schur_cg_bad_shapes():
    A = sp.eye(4).tocsr()
    B = sp.eye(2, 4).tocsr()
    inner = solvers.InnerSolve(A, method="direct")
    with pytest.raises(ValueError, match="f must have shape"):
        solvers.solve_schur_cg(inner, B, np.zeros(3))
    with pytest.raises(ValueError, match="g must have shape"):
        solvers.solve_schur_cg(inner, B, np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="method"):
        solvers.InnerSolve(A, method="lu")
