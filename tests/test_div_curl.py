"""Tests of the div-curl forms (femflow.fem.forms.divcurl) and the first/second-order
div-curl estimators (femflow.estimators.div_curl), thesis §5.1."""

from __future__ import annotations

import numpy as np
import pytest
from skfem import asm

import femflow as ff
from femflow.estimators import div_curl as dcest
from femflow.fem import spaces
from femflow.fem.forms import divcurl as dc
from femflow.fem.meshes import image_grid
from femflow.imaging.synthetic import make_pair


# --------------------------------------------------------------------------------------------
# forms and grid matrices
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("spacing", [1.0, 0.5])
def test_grid_matrices_equal_skfem_assembly(spacing):
    mesh = image_grid((5, 7), spacing=spacing)
    vb, sb = spaces.vector(mesh), spaces.scalar(mesh)
    perm = np.concatenate([vb.nodal_dofs[0], vb.nodal_dofs[1]])  # -> component-blocked
    ops = dc.grid_divcurl_operators((5, 7), spacing=spacing)
    for form, A in ((dc.div_div, ops.D), (dc.curl_curl, ops.C)):
        S = asm(form, vb)[perm][:, perm]
        assert abs(S - A).max() < 1e-13
    for form, A in ((dc.div_scalar, ops.Bd), (dc.curl_scalar, ops.Bc)):
        S = asm(form, vb, sb)[:, perm]
        assert abs(S - A).max() < 1e-13


def test_div_curl_of_linear_fields_and_kernel():
    H, W = 9, 11
    ops = dc.grid_divcurl_operators((H, W))
    y, x = np.mgrid[0:H, 0:W].astype(float)
    # u = (x, y): div 2, curl 0; u = (−y, x): div 0, curl 2 (exact for Q1)
    for (u, v), (d_ex, c_ex) in (((x, y), (2, 0)), ((-y, x), (0, 2))):
        d, c = dcest.nodal_div_curl(u, v)
        np.testing.assert_allclose(d, d_ex, atol=1e-12)
        np.testing.assert_allclose(c, c_ex, atol=1e-12)
        z = np.concatenate([u.ravel(), v.ravel()])
        area = (H - 1) * (W - 1)
        assert abs(z @ ops.D @ z - d_ex**2 * area) < 1e-9
        assert abs(z @ ops.C @ z - c_ex**2 * area) < 1e-9
    # kernel of D + C on Q1: translations, (x, −y) and (y, x): 4-dimensional
    import scipy.linalg as sla
    ev = sla.eigvalsh((ops.D + ops.C).toarray())
    assert np.sum(ev < 1e-10) == 4 and ev[4] > 1e-4


def test_divergence_plus_curl_close_to_laplace_for_interior_fields():
    # (div u)² + (curl u)² = |∇u|² − 2 det ∇u; the det term is a boundary integral,
    # so for fields vanishing near the border D + C equals the vector Laplacian.
    from femflow.fem import grid as fgrid
    H = W = 24
    y, x = np.mgrid[0:H, 0:W].astype(float)
    bump = np.exp(-((x - 11.5) ** 2 + (y - 11.5) ** 2) / 10)
    z = np.concatenate([(bump * np.sin(x / 3)).ravel(), (bump * np.cos(y / 2)).ravel()])
    ops = dc.grid_divcurl_operators((H, W))
    K = fgrid.grid_operators((H, W)).K
    n = H * W
    lap = z[:n] @ K @ z[:n] + z[n:] @ K @ z[n:]
    assert abs(z @ (ops.D + ops.C) @ z - lap) < 1e-6 * lap


def test_bad_shape():
    with pytest.raises(ValueError, match="2x2"):
        dc.grid_divcurl_operators((1, 5))
    with pytest.raises(TypeError, match="shape"):
        dc.grid_divcurl_operators("ab")


# --------------------------------------------------------------------------------------------
# estimators
# --------------------------------------------------------------------------------------------
def _vortex_pair(shape, *, gamma=60.0, r0=5.0, sep=14.0):
    """Two counter-rotating Lamb–Oseen-like vortices: divergence-free displacement (px)."""
    H, W = shape
    cy, cx = (H - 1) / 2, (W - 1) / 2

    def disp(x, y):
        u = np.zeros_like(x, dtype=float)
        v = np.zeros_like(x, dtype=float)
        for s, xc in ((1.0, cx - sep / 2), (-1.0, cx + sep / 2)):
            dx, dy = x - xc, y - cy
            r2 = dx**2 + dy**2 + 1e-12
            ut = s * gamma / (2 * np.pi * r2) * (1 - np.exp(-r2 / r0**2))
            u += -ut * dy
            v += ut * dx
        return u, v

    return disp


def _vort(u, v):
    return np.gradient(v, axis=1) - np.gradient(u, axis=0)


@pytest.mark.parametrize("preconditioner", ["auto", "grid"])  # auto: AMG at α/β = 100
def test_div_curl_alpha_much_larger_than_beta_recovers_curl_better_than_hs(preconditioner):
    shape = (64, 64)
    disp = _vortex_pair(shape)
    pair = make_pair(shape, disp, ppp=0.08, diameter=3.0, seed=4)
    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    ut, vt = disp(xx, yy)
    wt = _vort(ut, vt)
    sel = (slice(6, -6), slice(6, -6))
    kw = dict(levels=2, scale_space=2, max_displacement=4)
    lam = 5e-3
    # the same pointwise data term as div-curl's: the regularisers are compared
    hs = ff.estimate(pair.im1, pair.im2, method="horn-schunck", smoothness=lam,
                     integration=None, **kw)
    # same curl weight as H&S' λ, but a 100× stronger divergence penalty
    dcf = ff.estimate(pair.im1, pair.im2, method="div-curl", alpha=100 * lam, beta=lam,
                      preconditioner=preconditioner, **kw)
    assert dcf.info["preconditioner"] == ("amg" if preconditioner == "auto" else "grid")
    e_hs = np.sqrt(np.mean((_vort(hs.u, hs.v) - wt)[sel] ** 2))
    e_dc = np.sqrt(np.mean((_vort(dcf.u, dcf.v) - wt)[sel] ** 2))
    assert e_dc < 0.9 * e_hs, (e_dc, e_hs)
    # and it is closer to divergence-free
    assert np.abs(dcf.divergence()[sel]).mean() < 0.5 * np.abs(hs.divergence()[sel]).mean()
    assert set(dcf.fields) == {"vorticity", "divergence", "confidence"}
    assert dcf.info["method"] == "div-curl" and dcf.info["converged"]


def test_div_curl_with_equal_weights_is_close_to_horn_schunck():
    shape = (48, 48)
    disp = _vortex_pair(shape, gamma=30.0, sep=12.0)
    pair = make_pair(shape, disp, ppp=0.08, diameter=3.0, seed=2)
    kw = dict(levels=1, scale_space=0)
    hs = ff.estimate(pair.im1, pair.im2, method="horn-schunck", smoothness=5e-3,
                     tikhonov_steps=1, integration=None, **kw)  # the same functional: one
    # Tikhonov step of the pointwise data term
    dcf = ff.estimate(pair.im1, pair.im2, method="div-curl", alpha=5e-3, beta=5e-3, **kw)
    assert dcf.info["preconditioner"] == "grid"  # auto at α = β
    d = np.hypot(hs.u - dcf.u, hs.v - dcf.v)[4:-4, 4:-4].mean()
    assert d < 0.05 * np.hypot(hs.u, hs.v)[4:-4, 4:-4].mean(), d


def test_second_order_energy_decreases_monotonically():
    shape = (48, 48)
    disp = _vortex_pair(shape, gamma=30.0, sep=12.0)
    pair = make_pair(shape, disp, ppp=0.08, diameter=3.0, seed=3)
    f = ff.estimate(pair.im1, pair.im2, method="second-order", levels=2, scale_space=1,
                    scheme="alternating", alternations=4)
    assert f.info["method"] == "second-order"
    for step in f.info["steps"]:
        e = np.array(step["energy"])
        assert len(e) == 1 + 2 * 4
        assert np.all(np.diff(e) <= 1e-10 * np.abs(e[:-1])), e
    # the auxiliaries are returned on the frame-1 grid, ω tracks curl u
    w = f.fields["vorticity"]
    assert w.shape == shape
    c = np.corrcoef(w[4:-4, 4:-4].ravel(), f.vorticity()[4:-4, 4:-4].ravel())[0, 1]
    assert c > 0.8


def test_coupled_scheme_is_the_limit_of_the_alternations():
    # one linearisation (1 level, no scale space, 1 warp): the coupled CG gives the joint
    # minimiser of E, the alternating energies decrease towards it
    shape = (40, 40)
    pair = make_pair(shape, _vortex_pair(shape, gamma=25.0, sep=10.0), ppp=0.08, seed=5)
    kw = dict(levels=1, scale_space=0, rtol=1e-9, maxiter=2000)
    ec = ff.estimate(pair.im1, pair.im2, method="second-order", scheme="coupled",
                     **kw).info["steps"][0]["energy"]
    assert ec[-1] < ec[0]
    finals = []
    for alt in (1, 4, 40):
        e = ff.estimate(pair.im1, pair.im2, method="second-order", scheme="alternating",
                        alternations=alt, **kw).info["steps"][0]["energy"]
        finals.append(e[-1])
    assert finals[0] > finals[1] > finals[2] >= ec[-1] * (1 - 1e-9)
    assert finals[2] - ec[-1] < 0.02 * (ec[0] - ec[-1])


def test_second_order_vorticity_better_than_hs_on_small_turbulence_pair():
    from femflow.flows.turbulence import turbulent_sequence
    p = turbulent_sequence(2, n=64, seed=11, k0=3.0, spinup=0.3, max_displacement=3.0).pair(0)
    sel = (slice(6, -6), slice(6, -6))
    kw = dict(levels=2, scale_space=2, max_displacement=4)
    hs = ff.estimate(p.im1, p.im2, method="horn-schunck", **kw)
    so = ff.estimate(p.im1, p.im2, method="second-order", **kw)
    e_hs = np.sqrt(np.mean((_vort(hs.u, hs.v) - p.vorticity)[sel] ** 2))
    e_so = np.sqrt(np.mean((so.fields["vorticity"] - p.vorticity)[sel] ** 2))
    assert e_so < e_hs, (e_so, e_hs)


def test_bad_options():
    im = np.random.default_rng(0).random((16, 16))
    with pytest.raises(ValueError, match="alpha"):
        ff.estimate(im, im, method="div-curl", alpha=-1.0)
    with pytest.raises(ValueError, match="alternations"):
        ff.estimate(im, im, method="second-order", alternations=0)
    with pytest.raises(ValueError, match="scheme"):
        ff.estimate(im, im, method="second-order", scheme="joint")
    with pytest.raises(ValueError, match="coupling"):
        ff.estimate(im, im, method="second-order", coupling=0.0)
    with pytest.raises(ValueError, match="preconditioner"):
        ff.estimate(im, im, method="second-order", preconditioner="ilu")
    with pytest.raises(ValueError, match="coarse_rtol"):
        ff.estimate(im, im, method="second-order", coarse_rtol=-1.0)
    for method in ("div-curl", "second-order"):  # checked once, in the shared driver
        with pytest.raises(ValueError, match="robust_data"):
            ff.estimate(im, im, method=method, robust_data=-0.3)


def test_interleave_roundtrip():
    import scipy.sparse as sp
    n = 5
    A = sp.random(2 * n, 2 * n, density=0.3, random_state=0, format="csr")
    Ai = dcest.interleave(A, n).toarray()
    Ab = A.toarray()
    for k in range(n):
        for c in range(2):
            assert np.allclose(Ai[2 * k + c, 1::2][:n], Ab[c * n + k, n:])


# --------------------------------------------------------------------------------------------
# second order: the grid-preconditioned coupled solver
# --------------------------------------------------------------------------------------------
def _linearisation(shape, seed):
    from scipy import ndimage

    from femflow.estimators.coarse_to_fine import Linearisation
    rng = np.random.default_rng(seed)
    smooth = lambda a: ndimage.gaussian_filter(a, 1.0)  # noqa: E731
    Ix, Iy, It = (0.3 * smooth(rng.standard_normal(shape)) for _ in range(3))
    valid = np.ones(shape, bool)
    valid[:3, :5] = False  # a patch without data term
    u0, v0 = rng.normal(0, 0.5, shape), rng.normal(0, 0.5, shape)
    return Linearisation(Ix, Iy, It, valid, u0, v0, 0, np.pi)


def test_second_order_matrices_equal_the_divcurl_forms():
    import scipy.sparse as sp
    for shape in ((5, 7), (6, 4)):
        old = dcest._level_ops(shape, {})
        for eps in (0.0, 0.05):
            new = dcest._second_order_ops(shape, {}, 0.3, 0.02, eps)
            Ru = 0.3 * (old["D"] + old["C"]) + eps * old["Kv"]
            B = -0.3 * sp.vstack([old["Bd"], old["Bc"]])
            assert abs(dcest._ru_matrix(new) - Ru).max() < 1e-15
            x = np.random.default_rng(1).standard_normal(Ru.shape[0])
            assert np.abs(dcest._ru_apply(new, x) - Ru @ x).max() < 1e-13
            Bn, BTn = dcest._b_matrices(new)
            assert abs(Bn - B).max() < 1e-15
            assert abs(BTn - B.T).max() < 1e-15
            assert Bn.has_sorted_indices and BTn.has_sorted_indices
            # the matrix-free products through the scalar gx, gy
            assert np.abs(dcest._b_apply(new, x) - B @ x).max() < 1e-13
            s = np.random.default_rng(2).standard_normal(B.shape[0])
            assert np.abs(dcest._bt_apply(new, s) - B.T @ s).max() < 1e-13
            S2 = sp.block_diag([new["S"], new["S"]])
            assert np.abs(dcest._s_apply(new, s) - S2 @ s).max() < 1e-13


@pytest.mark.parametrize("stabilisation, lam, mu", [(0.0, 0.1, 1e-2), (1e-3, 0.1, 1e-2),
                                                   (0.0, 0.5, 5e-3)])  # last: Chebyshev S⁻¹
def test_grid_preconditioned_coupled_solve_is_the_assembled_minimiser(stabilisation, lam, mu,
                                                                     monkeypatch):
    # one linearisation: the grid-preconditioned CG, the AMG-preconditioned CG, the solver's
    # own sparse LU of small levels (DIRECT_LEVEL_PIXELS) and a direct solve of the joint
    # system assembled from the scikit-fem-verified div/curl matrices agree
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from femflow.fem import grid as fgrid
    from femflow.fem.forms.divcurl import grid_divcurl_operators
    shape = (23, 30)
    lin = _linearisation(shape, 3)
    n = shape[0] * shape[1]
    state = {"u": np.zeros(shape), "v": np.zeros(shape)}
    ops = grid_divcurl_operators(shape)
    g = fgrid.grid_operators(shape)
    perm = np.arange(2 * n).reshape(2, n).T.ravel()  # interleaved <- blocked
    Dd, rhs, _ = dcest._data(lin, g.m_lumped)
    Dd = Dd.toarray()[np.ix_(np.argsort(perm), np.argsort(perm))]  # back to blocked order
    S = lam * g.M + mu * g.K
    A = Dd + lam * (ops.D + ops.C) + stabilisation * sp.block_diag([g.K, g.K])
    full = sp.bmat([[A, -lam * ops.Bd.T, -lam * ops.Bc.T], [-lam * ops.Bd, S, None],
                    [-lam * ops.Bc, None, S]], format="csc")
    b = np.concatenate([rhs[perm.argsort()], np.zeros(2 * n)])
    z = spla.spsolve(full, b)
    u_ref, v_ref = z[:n].reshape(shape), z[n:2 * n].reshape(shape)
    xi_ref = z[2 * n:3 * n].reshape(shape)
    scale = np.abs(z[:2 * n]).max()
    assert n <= dcest.DIRECT_LEVEL_PIXELS  # this level is solved by the LU by default
    for pc, direct in (("grid", 0), ("grid", dcest.DIRECT_LEVEL_PIXELS), ("amg", 0)):
        monkeypatch.setattr(dcest, "DIRECT_LEVEL_PIXELS", direct)
        solver = dcest.SecondOrderSolver(coupling=lam, smoothness=mu, scheme="coupled",
                                         preconditioner=pc, rtol=1e-11, maxiter=2000,
                                         stabilisation=stabilisation)
        out, rec = solver(lin, state, {})
        assert rec["converged"], rec
        assert (rec["iterations"] == 0) == (direct > 0)
        assert np.abs(out["u"] - u_ref).max() < 1e-7 * scale
        assert np.abs(out["v"] - v_ref).max() < 1e-7 * scale
        assert np.abs(out["divergence"] - xi_ref).max() < 1e-7 * scale
        assert rec["energy"][-1] < rec["energy"][0]
        # the grid path's energies come from the CG residual: equal to the terms of E
        ops = dcest._second_order_ops(shape, {}, lam, mu, stabilisation)
        _, _, data_energy = dcest._data_blocks(lin, ops["m"])
        x = np.stack([out["u"].ravel(), out["v"].ravel()], axis=1).ravel()
        e = solver.energy_parts(x, out["divergence"].ravel(), out["vorticity"].ravel(), ops,
                                data_energy)["total"]
        assert abs(rec["energy"][-1] - e) < 1e-9 * abs(e)


def test_small_level_reuses_its_factor_as_the_cg_preconditioner(monkeypatch):
    # a small level's later linearisations run CG preconditioned by the first one's LU
    # (a few iterations) and reach the minimiser of their own system; a CG that needs more
    # than DIRECT_REUSE_ITERATIONS iterations falls back to a fresh factorisation
    from dataclasses import replace

    shape = (15, 18)
    lam, mu = 0.1, 1e-2
    first = _linearisation(shape, 3)
    rng = np.random.default_rng(4)  # the next step's data: the blocks change by ≈ 10 %
    second = replace(first, Ix=first.Ix * (1 + 0.1 * rng.random(shape)),
                     It=first.It * (1 + 0.1 * rng.random(shape)))
    state = {"u": np.zeros(shape), "v": np.zeros(shape)}
    solver = dcest.SecondOrderSolver(coupling=lam, smoothness=mu, scheme="coupled", rtol=1e-6)
    cache = {}
    _, rec = solver(first, state, cache)
    assert rec["iterations"] == 0 and "lu" in cache  # factorised
    factor = cache["lu"]
    out, rec = solver(second, state, cache)
    assert 0 < rec["iterations"] <= dcest.DIRECT_REUSE_ITERATIONS
    assert cache["lu"] is factor and rec["converged"] and rec["residual"] <= 1e-6
    ref, rec_ref = solver(second, state, {})  # the second system factorised on its own
    assert rec_ref["iterations"] == 0
    scale = np.abs(ref["u"]).max()
    for k in ("u", "v", "divergence", "vorticity"):
        assert np.abs(out[k] - ref[k]).max() < 1e-4 * scale
    monkeypatch.setattr(dcest, "DIRECT_REUSE_ITERATIONS", 1)
    _, rec = solver(second, state, cache)
    assert rec["iterations"] == 0 and cache["lu"] is not factor  # refactorised
    assert rec["residual"] < 1e-10


def test_helmholtz_jacobi_interval_contains_the_spectrum():
    import scipy.linalg as sla

    from femflow.fem import grid as fgrid
    g = fgrid.grid_operators((12, 9))
    for lam, mu in ((0.1, 1e-2), (0.5, 5e-3), (0.1, 1.0)):
        S = (lam * g.M + mu * g.K).toarray()
        d = 1 / np.sqrt(np.diag(S))
        ev = sla.eigvalsh(d[:, None] * S * d[None, :])
        a, b = dcest._helmholtz_jacobi_interval(lam, mu)
        assert a <= ev.min() and ev.max() <= b * 1.0001, (lam, mu, a, b, ev.min(), ev.max())


def test_schur_weight():
    assert dcest.schur_weight(0.1, 1e-2, 1e-2) == pytest.approx(2e-2)
    assert dcest.schur_weight(0.1, 1e-2, 10.0) == 0.1  # never above λ
    assert dcest.schur_weight(0.1, 1e-2, 0.0) == pytest.approx(1e-4)  # no data: floor


def test_second_order_default_tolerances_keep_the_accuracy():
    # ground truth: two vortices; the default (loose, coarse-level looser) CG tolerances give
    # the endpoint error of a tight solve, and both are accurate
    shape = (64, 64)
    disp = _vortex_pair(shape, gamma=40.0, sep=16.0)
    pair = make_pair(shape, disp, ppp=0.08, diameter=3.0, seed=21)
    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    ut, vt = disp(xx, yy)
    kw = dict(levels=2, scale_space=2, max_displacement=4)
    sel = (slice(6, -6), slice(6, -6))
    errs = {}
    for name, opts in (("default", {}), ("tight", dict(rtol=1e-9, coarse_rtol=None,
                                                       maxiter=3000))):
        f = ff.estimate(pair.im1, pair.im2, method="second-order", **kw, **opts)
        errs[name] = np.hypot(f.u - ut, f.v - vt)[sel].mean()
        assert f.info["converged"]
    assert errs["tight"] < 0.05, errs  # measured 0.038 px (H&S 0.052) at a mean speed 0.34 px
    assert errs["default"] < 1.03 * errs["tight"], errs
    # where the tolerances apply: coarse_rtol on every linearisation but the finest level's
    # unfiltered one, rtol there
    f = ff.estimate(pair.im1, pair.im2, method="second-order", **kw, rtol=1e-4,
                    coarse_rtol=0.05)
    last = f.info["steps"][-1]
    assert last["level"] == 0 and last["cutoff"] == pytest.approx(np.pi)
    assert last["residual"] <= 1e-4
    assert all(s["residual"] <= 0.05 for s in f.info["steps"])
    filtered = [s for s in f.info["steps"] if s["level"] == 0 and s["cutoff"] < np.pi - 1e-9]
    assert filtered and all(s["residual"] > 1e-3 for s in filtered), filtered  # measured 0.050


@pytest.mark.parametrize("alpha, beta, eps", [(0.5, 2e-3, 0.0), (5e-3, 5e-3, 0.0),
                                              (2e-2, 2e-3, 1e-3)])
def test_div_curl_grid_solve_is_the_assembled_minimiser(alpha, beta, eps):
    # one linearisation: CG with the pixel-grid multigrid, CG with AMG and a direct solve of
    # the assembled system (scikit-fem-verified div/curl matrices) give the same field
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from femflow.fem import grid as fgrid
    from femflow.fem.forms.divcurl import grid_divcurl_operators
    shape = (21, 26)
    lin = _linearisation(shape, 5)
    n = shape[0] * shape[1]
    ops = grid_divcurl_operators(shape)
    g = fgrid.grid_operators(shape)
    R = alpha * ops.D + beta * ops.C + eps * sp.block_diag([g.K, g.K])
    Dd, rhs, _ = dcest._data(lin, g.m_lumped)
    A = (dcest.interleave(R, n) + Dd).tocsc()
    x_ref = spla.spsolve(A, rhs).reshape(-1, 2)
    scale = np.abs(x_ref).max()
    state = {"u": np.zeros(shape), "v": np.zeros(shape)}
    for pc in ("grid", "amg"):
        solver = dcest.DivCurlSolver(alpha=alpha, beta=beta, stabilisation=eps, rtol=1e-11,
                                     maxiter=3000, preconditioner=pc)
        out, rec = solver(lin, state, {})
        assert rec["converged"], (pc, rec)
        assert np.abs(out["u"].ravel() - x_ref[:, 0]).max() < 1e-7 * scale, pc
        assert np.abs(out["v"].ravel() - x_ref[:, 1]).max() < 1e-7 * scale, pc


def test_div_curl_auto_preconditioner():
    assert dcest.DivCurlSolver().resolved_preconditioner() == "amg"  # α/β = 250
    assert dcest.DivCurlSolver(alpha=5e-3, beta=5e-3).resolved_preconditioner() == "grid"
    assert dcest.DivCurlSolver(alpha=0.5, beta=2e-3,
                               preconditioner="grid").resolved_preconditioner() == "grid"
    im = np.random.default_rng(0).random((16, 16))
    with pytest.raises(ValueError, match="preconditioner"):
        ff.estimate(im, im, method="div-curl", preconditioner="ilu")


@pytest.mark.parametrize("method", ["div-curl", "second-order"])
def test_noise_weight_helps_div_curl_and_second_order(method):
    """Noisy smooth flow (10 % noise, 128² rotation of 4 px, seed 31): the driver's noise
    weight, on by default, cuts the error; a clean pair is bit-identical without it."""
    from femflow import flows

    rot = flows.Rotation(center=(63.5, 63.5), rate=4.0 / (63.5 * np.sqrt(2)))
    m = np.zeros((128, 128), bool)
    m[12:-12, 12:-12] = True
    p = make_pair((128, 128), rot, ppp=0.05, diameter=3.0, diameter_std=0.5, noise=10.0,
                  seed=31)
    f0 = ff.estimate(p.im1, p.im2, method=method, noise_weight=False)
    f = ff.estimate(p.im1, p.im2, method=method)
    e0 = np.hypot(f0.u - p.u, f0.v - p.v)[m].mean()
    e = np.hypot(f.u - p.u, f.v - p.v)[m].mean()
    assert e < 0.8 * e0, (e, e0)
    assert f.info["options"]["noise_weight"] is True and 0 < f.info["noise"]["weight"] < 0.5
    q = make_pair((128, 128), rot, ppp=0.05, diameter=3.0, diameter_std=0.5, seed=32)
    g0 = ff.estimate(q.im1, q.im2, method=method, noise_weight=False)
    g = ff.estimate(q.im1, q.im2, method=method)
    assert g.info["noise"]["weight"] == 1.0
    np.testing.assert_array_equal(g.u, g0.u)
