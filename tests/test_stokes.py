"""Optical Stokes Flow (thesis §5.3, App. B): adjoint gradients, duality, optimisers, estimator."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import femflow as ff
from femflow.estimators.coarse_to_fine import Linearisation
from femflow.estimators.stokes import (
    StokesControlSolver,
    StokesLevel,
    reduced_functional,
    reduced_gradient,
)


def _level(shape, beta=None, *, alpha=1e-3, gamma=2e-3, rtol=1e-13, kappa=None):
    npm = np.zeros(shape, dtype=bool)
    npm[:2] = True  # a band without force penalty (Ω₀)
    return StokesLevel(shape, viscosity=1.3, force_penalty=alpha, boundary_smoothness=gamma,
                       divergence_penalty=beta, no_penalty=npm, rtol=rtol, maxiter=5000,
                       no_penalty_smoothness=kappa)


def _random_lin(shape, rng, *, valid_fraction=0.9):
    return Linearisation(Ix=rng.normal(size=shape), Iy=rng.normal(size=shape),
                         It=rng.normal(size=shape), valid=rng.random(shape) < valid_fraction,
                         u0=rng.normal(size=shape), v0=rng.normal(size=shape), level=0,
                         cutoff=np.pi)


def _random_controls(lev, rng):
    x = lev.zero_controls()
    x.f = rng.normal(size=lev.nu)
    x.g = rng.normal(size=lev.D.size)
    if x.d is not None:
        x.d = rng.normal(size=lev.np_)
    return x


def _rest_disc(shape):
    """A disc of pixels held at rest (the no-slip pull of ``boundary="no-slip"``)."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    return np.hypot(yy - shape[0] / 2, xx - shape[1] / 2) < 3.5


@pytest.mark.parametrize("shape, beta, kappa, rest", [
    ((13, 17), None, 0.0, False), ((12, 16), 0.05, 0.0, False), ((13, 17), None, 2.0, False),
    ((12, 16), 0.05, 2.0, False), ((13, 17), None, 0.0, True), ((12, 16), 0.05, 2.0, True)])
def test_taylor_reduced_gradient(shape, beta, kappa, rest):
    """Taylor test of the reduced gradient in f, g (flux projection, tangential smoothness)
    and d, perturbed separately; odd and (padded) even image sizes; with the force's
    smoothness κ in Ω₀; with a body held at rest (the no-slip pull in the data term)."""
    rng = np.random.default_rng(3)
    lev = _level(shape, beta, kappa=kappa)
    assert (lev.band.size > 0) == bool(kappa)
    lin = _random_lin(shape, rng)
    x = _random_controls(lev, rng)
    held = _rest_disc(shape) if rest else None
    J0 = reduced_functional(lev, lin, x, held)
    G = reduced_gradient(lev, lin, x, held)
    hs = 1e-3 * 0.5 ** np.arange(4)
    for block in ["f", "g"] + ([] if beta is None else ["d"]):
        dx = lev.zero_controls()
        setattr(dx, block, getattr(_random_controls(lev, rng), block))
        slope = float(getattr(G, block) @ getattr(dx, block))
        J = np.array([reduced_functional(lev, lin, x.axpy(h, dx), held) for h in hs])
        r1 = np.abs(J - J0)
        r2 = np.abs(J - J0 - hs * slope)
        rate0 = np.polyfit(np.log(hs), np.log(r1), 1)[0]
        rate = np.polyfit(np.log(hs), np.log(r2), 1)[0]
        assert abs(rate0 - 1.0) < 0.1, (block, rate0)  # the first-order term is resolved
        assert rate >= 1.9, (block, rate)


def test_state_adjoint_duality():
    """⟨e, S δx⟩ = ⟨Sᵀ e, δx⟩: the adjoint solve and the transposed control map agree with
    the state solve for random data loads e and random control directions δx."""
    rng = np.random.default_rng(5)
    lev = _level((15, 19), beta=0.1, alpha=0.0, gamma=0.0)
    for _ in range(3):
        e = rng.normal(size=lev.nu)
        dx = lev.project(_random_controls(lev, rng))
        du, _ = lev.state(dx)
        lu, lp = lev.adjoint(e)
        st = lev.gradient(lev.zero_controls(), lu, lp)
        lhs = float(e @ du)
        rhs = float(st.f @ dx.f + st.g @ dx.g + st.d @ dx.d)
        assert abs(lhs - rhs) <= 1e-9 * (abs(lhs) + np.linalg.norm(e) * np.linalg.norm(du))


def test_stokes_operator_symmetric_on_random_fields():
    """⟨K x, y⟩ = ⟨x, K y⟩ for the assembled Taylor–Hood operator shared by state and adjoint."""
    rng = np.random.default_rng(6)
    K = _level((11, 13)).solver.operator
    x, y = rng.normal(size=(2, K.shape[0]))
    assert abs(float((K @ x) @ y) - float(x @ (K @ y))) < 1e-12 * np.abs(K).sum()


def test_controls_stay_admissible():
    """Projected g is flux-free and projected d mean-free; the state then has ∇·u = −d."""
    rng = np.random.default_rng(7)
    lev = _level((13, 13), beta=0.1)
    x = lev.project(_random_controls(lev, rng))
    assert abs(lev.flux @ x.g) < 1e-10 * np.abs(lev.flux).sum() * np.abs(x.g).max()
    assert abs(lev.m_p @ x.d) < 1e-12 * lev.m_p.sum() * np.abs(x.d).max()
    u, _ = lev.state(x)
    # −∫ q div u = ∫ q d for every pressure test function q
    assert np.allclose(lev.B @ u, lev.Mp @ x.d, atol=1e-8 * np.abs(lev.Mp @ x.d).max())


def _manufactured(shape, rng):
    """A Stokes flow with smooth f and flux-free g, and an exact linearised data term
    (random gradients, so one constraint per pixel: the Stokes prior supplies the rest)."""
    lev = _level(shape, rtol=1e-10)
    H, W = lev.padded
    yy, xx = np.mgrid[0:H, 0:W] / (H - 1)
    x = lev.zero_controls()
    x.f = lev.to_dofs(0.02 * np.sin(3 * xx) * np.cos(2 * yy), 0.02 * np.cos(2 * xx + yy))
    bx = lev.to_dofs(0.5 + 0.3 * yy, 0.2 * np.sin(2 * xx))
    x.g = lev.project_g(bx[lev.D])
    u_true, _ = lev.state(x)
    ut, vt = (lev.crop(a) for a in lev.to_pixels(u_true))
    Ix, Iy = rng.normal(size=(2,) + shape)
    zeros = np.zeros(shape)
    lin = Linearisation(Ix=Ix, Iy=Iy, It=-(Ix * ut + Iy * vt), valid=np.ones(shape, bool),
                        u0=zeros, v0=zeros, level=0, cutoff=np.pi)
    return lev, lin, x, ut, vt


def _optimise(lev, lin, optimizer, max_iterations, tol):
    x0 = lev.zero_controls()
    u0, p0 = lev.state(x0)
    cache = {"level": lev, "x": x0, "u": u0, "p": p0, "memory": [], "tau": None}
    solver = StokesControlSolver(optimizer=optimizer, max_iterations=max_iterations, tol=tol)
    out, rec = solver(lin, {"u": np.zeros(lin.shape), "v": np.zeros(lin.shape)}, cache)
    return out, rec, cache["x"]


@pytest.mark.parametrize("optimizer, iterations, limit", [("direct", 1, 0.02),
                                                          ("lbfgs", 200, 0.04)])
def test_manufactured_flow_recovered(optimizer, iterations, limit):
    """Clean data of a Stokes flow with known f and g (thesis penalties α, γ): from zero
    controls the optimiser recovers the flow and the boundary control g to ~1–3 %.
    (The body force itself is not identifiable pointwise from one pair — α picks the
    smallest force that explains the data — so it is checked through the flow it drives.)
    Measured: direct 1.6 % / 1.4 % (the exact minimiser); L-BFGS after 200 iterations
    3.4 % / 3.4 % at a 30 % higher J."""
    rng = np.random.default_rng(11)
    lev, lin, x_true, ut, vt = _manufactured((17, 21), rng)
    out, rec, x = _optimise(lev, lin, optimizer, iterations, 1e-12)
    assert rec["energy"] < 1e-5 * rec["energy_start"]
    err = np.hypot(out["u"] - ut, out["v"] - vt).max() / np.hypot(ut, vt).max()
    assert err < limit, err
    g_err = np.abs(x.g - x_true.g).max() / np.abs(x_true.g).max()
    assert g_err < limit, g_err


def test_lbfgs_and_gradient_reach_the_same_energy():
    """Algorithm 1 (two adaptive step sizes) and L-BFGS minimise the same reduced J (on a
    well-conditioned problem, where the gradient method converges in a few hundred steps)."""
    rng = np.random.default_rng(12)
    shape = (9, 11)
    lin = _random_lin(shape, rng)
    lev = StokesLevel(shape, viscosity=30.0, force_penalty=0.3, boundary_smoothness=0.3,
                      divergence_penalty=None, no_penalty=None, rtol=1e-10)
    e_lbfgs = _optimise(lev, lin, "lbfgs", 300, 1e-13)[1]["energy"]
    e_grad = _optimise(lev, lin, "gradient", 400, 1e-11)[1]["energy"]
    assert e_grad == pytest.approx(e_lbfgs, rel=1e-5)


# ---------------------------------------------------------------- the estimator


def _poiseuille_pair(seed, height=65):
    flow = ff.flows.Poiseuille(height=float(height), dpdx=-8.0 * 2.0 / height**2)  # max 1 px
    return flow, ff.imaging.synthetic.make_pair((height, 64), flow, ppp=0.08, diameter=3.0,
                                                seed=seed)


@pytest.fixture(scope="module")
def poiseuille_result():
    flow, pair = _poiseuille_pair(21)
    npm = np.zeros(pair.im1.shape, dtype=bool)
    npm[:2] = npm[-2:] = True
    res = ff.estimate(pair.im1, pair.im2, method="stokes", no_penalty_mask=npm)
    return flow, pair, res


def test_estimate_poiseuille_small(poiseuille_result):
    """Small Poiseuille pair (thesis §5.3.3 geometry scaled down): the Stokes estimate beats
    H&S, its pressure falls linearly along the channel with dp/dx near the truth."""
    flow, pair, res = poiseuille_result
    hs = ff.estimate(pair.im1, pair.im2, method="horn-schunck")
    rms = np.sqrt(np.mean((res.u - pair.u) ** 2 + (res.v - pair.v) ** 2))
    rms_hs = np.sqrt(np.mean((hs.u - pair.u) ** 2 + (hs.v - pair.v) ** 2))
    # measured: default (direct, α = 3·10⁻²) 0.039 px vs H&S 0.077 px (ratio 0.50; with
    # the frames mirrored at their borders 0.083 vs 0.128); the thesis α with the exact
    # minimiser over-fits (0.157 px with mirrored borders)
    assert rms < 0.7 * rms_hs, (rms, rms_hs)
    p = res.fields["pressure"]
    assert abs(p.mean()) < 1e-12
    x = np.arange(p.shape[1], dtype=float)
    dpdx = np.polyfit(x[8:-8], p[16:48].mean(axis=0)[8:-8], 1)[0]
    # measured −22 % on this 65-px, 1-px pair (−15 % with mirrored frame borders): the
    # optimiser's split of the momentum balance between a small bulk force and the pressure
    # gradient, not the velocity (docs/stokes.md; −9 % / −7 % on the 257² pairs)
    assert dpdx == pytest.approx(flow.dpdx, rel=0.3), (dpdx, flow.dpdx)
    for k in ("force_x", "force_y", "boundary_u", "boundary_v"):
        assert res.fields[k].shape == pair.im1.shape
    assert np.isnan(res.fields["boundary_u"][5, 5]) and np.isfinite(res.fields["boundary_u"][0, 5])
    st = res.info["stokes"]
    assert st["direct_solves"] > 0 and st["direct_fill"] > 0
    assert st["optimizer_iterations"] > 0
    walls = res.info["wall_forces"]
    assert [w["bbox"][1] for w in walls] == [0, pair.im1.shape[0] - 2]


@pytest.mark.parametrize("suffix", [".vtu", ".xdmf"])
def test_save_and_save_fem_round_trip(poiseuille_result, tmp_path, suffix):
    """Pixel-grid files carry pressure and forces; the Taylor–Hood file has quad9 cells whose
    nodes are the pixel centres, read back through meshio."""
    import meshio

    _, _, res = poiseuille_result
    back = ff.io.load_flow(res.save(tmp_path / ("grid" + suffix)))
    for k in ("pressure", "force_x", "force_y"):
        np.testing.assert_allclose(back.fields[k], res.fields[k])
    path = res.save_fem(tmp_path / ("th" + suffix))
    mesh = meshio.read(path)
    (block,) = mesh.cells
    assert block.type == "quad9"
    h, w = res.shape
    hh, ww = h - 1 + h % 2, w - 1 + w % 2
    assert block.data.shape[0] == (hh - 1) // 2 * ((ww - 1) // 2)
    pts = mesh.points
    rows, cols = np.rint(pts[:, 1]).astype(int), np.rint(pts[:, 0]).astype(int)
    np.testing.assert_allclose(mesh.point_data["u"], res.u[rows, cols])
    np.testing.assert_allclose(mesh.point_data["pressure"], res.fields["pressure"][rows, cols])
    # the centre node of every cell sits at the centre of its four corners
    c = pts[block.data]
    np.testing.assert_allclose(c[:, 8], c[:, :4].mean(axis=1))


def test_save_fem_needs_a_stokes_result(tmp_path):
    f = ff.Flow(np.zeros((5, 5)), np.zeros((5, 5)))
    with pytest.raises(ValueError, match="method='stokes'"):
        f.save_fem(tmp_path / "x.vtu")


def test_pressure_figure(poiseuille_result, tmp_path):
    from femflow import plot

    if not plot.offscreen_rendering_available():
        pytest.fail("off-screen rendering unavailable: install the GL libraries (see .ci/run)")
    _, _, res = poiseuille_result
    path = plot.pressure_figure(res, tmp_path / "p.png", window_size=(320, 320))
    from matplotlib.image import imread

    img = imread(path)
    assert img.shape[:2] == (320, 320)
    # the coolwarm map is red where the pressure is high, blue where it is low: compare
    # the left and right thirds of the image with the field's own left/right means
    p = res.fields["pressure"]
    w = p.shape[1]
    high_left = p[:, : w // 3].mean() > p[:, -w // 3:].mean()
    mid = img[100:220, :, :3].mean(axis=0)
    left, right = mid[30:70].mean(axis=0), mid[190:230].mean(axis=0)
    redder_left = (left[0] - left[2]) > (right[0] - right[2])
    assert redder_left == high_left


def test_cli_estimate_stokes(tmp_path, capsys):
    from femflow import cli

    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "48", "--out", str(pair)]) == 0
    out, png = tmp_path / "out.vtu", tmp_path / "out.png"
    assert cli.main(["estimate", str(pair / "frame1.tif"), str(pair / "frame2.tif"),
                     "--method", "stokes", "-o", str(out), "--plot", str(png), "-q"]) == 0
    back = ff.io.load_flow(out)
    assert "pressure" in back.fields and png.exists()
    truth = np.load(pair / "truth.npz")
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(back.u[inner] - truth["u"][inner]).mean() < 0.1
    assert "stokes" in capsys.readouterr().out


def test_bad_options_name_the_fix():
    rng = np.random.default_rng(0)
    a, b = rng.random((2, 24, 24))
    with pytest.raises(ValueError, match="viscosity"):
        ff.estimate(a, b, method="stokes", viscosity=-1.0)
    with pytest.raises(ValueError, match="force_penalty"):
        ff.estimate(a, b, method="stokes", force_penalty=0.0)
    with pytest.raises(ValueError, match="'auto'"):
        ff.estimate(a, b, method="stokes", force_penalty="gcv")
    with pytest.raises(ValueError, match="boundary_smoothness"):
        ff.estimate(a, b, method="stokes", boundary_smoothness=-1.0)
    with pytest.raises(ValueError, match="no_penalty_mask"):
        ff.estimate(a, b, method="stokes", no_penalty_mask=np.ones((10, 10), bool))
    with pytest.raises(ValueError, match="thin bands"):
        ff.estimate(a, b, method="stokes", no_penalty_mask=np.ones((24, 24), bool))
    with pytest.raises(ValueError, match="mask"):
        ff.estimate(a, b, method="stokes", mask=np.ones((5, 24), bool))
    with pytest.raises(ValueError, match="optimizer"):
        ff.estimate(a, b, method="stokes", optimizer="newton")
    with pytest.raises(ValueError, match="max_iterations"):
        ff.estimate(a, b, method="stokes", max_iterations=0)
    with pytest.raises(ValueError, match="tikhonov_steps"):
        ff.estimate(a, b, method="stokes", tikhonov_steps=0)
    with pytest.raises(ValueError, match="exact minimiser"):
        ff.estimate(a, b, method="stokes", optimizer="lbfgs", tikhonov_steps=2)
    with pytest.raises(ValueError, match="robust_data"):
        ff.estimate(a, b, method="stokes", robust_data=-0.3)


def test_robust_data_option_ignores_particles_without_a_partner():
    """The driver's robust data term, Stokes' default: 10 % of the particles replaced
    (96², seed 63003; measured 0.411 → 0.274 px against ``robust_data=None``)."""
    from femflow.imaging import synthetic

    def disp(x, y):  # a vortex (peak 3 px) on a 1.5-px drift
        r2 = (np.asarray(x) - 48.0) ** 2 + (np.asarray(y) - 48.0) ** 2
        g = 3.0 * np.exp(-r2 / (2 * 16.0 ** 2)) / 16.0 * np.e ** 0.5
        return 1.5 - g * (np.asarray(y) - 48.0), g * (np.asarray(x) - 48.0)

    p = synthetic.make_pair((96, 96), disp, ppp=0.05, diameter=3.0, diameter_std=0.5,
                            noise=2.0, add_remove=10.0, seed=63003)
    sel = (slice(10, -10), slice(10, -10))
    err = {}
    for rd in (None, 0.3):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            f = ff.estimate(p.im1, p.im2, method="stokes", robust_data=rd)
        err[rd] = float(np.hypot(f.u - p.u, f.v - p.v)[sel].mean())
        assert f.info["options"]["robust_data"] == rd
    assert err[0.3] < 0.75 * err[None], err


def test_iterated_tikhonov_step_fits_the_residual():
    """Two steps of iterated Tikhonov with one factorisation: the second step is the
    minimiser of J for the residual data, started from the first (so the two-step controls
    minus the first step's minimise J with the first step's residual as data), and the
    data residual falls from the first step to the second."""
    from femflow.estimators.stokes import _Data

    lin = _random_lin((21, 25), np.random.default_rng(3))
    lev = _level((21, 25), alpha=0.1, gamma=0.2)
    data = _Data.from_lin(lin, lev)
    lu = lev.factorise(data)
    lev.tikhonov_steps = 1
    z1 = lev.solve_iterated(lu, data)
    lev.tikhonov_steps = 2
    z2 = lev.solve_iterated(lu, data)
    u1, u2 = z1[:lev.nu], z2[:lev.nu]
    res1 = data.energy(data.rho(lev, u1))
    res2 = data.energy(data.rho(lev, u2))
    assert res2 < res1
    # the increment is the J-minimiser for the residual data r0 + G u1
    shifted = _Data(data.ix, data.iy, data.rho(lev, u1), data.w, data.dx, data.dy)
    lev.tikhonov_steps = 1
    dz = lev.solve_iterated(lu, shifted)
    np.testing.assert_allclose(u2 - u1, dz[:lev.nu], rtol=1e-8, atol=1e-10)


def test_default_tikhonov_steps():
    """Two steps for the incompressible model with the direct optimiser, one for the
    relaxed model and for L-BFGS; the steps used are in info["options"]."""
    _, pair = _poiseuille_pair(5, height=33)
    kw = dict(levels=1, scale_space=0, force_penalty=0.1)
    assert ff.estimate(pair.im1, pair.im2, method="stokes",
                       **kw).info["options"]["tikhonov_steps"] == 2
    assert ff.estimate(pair.im1, pair.im2, method="stokes", divergence_penalty=1e-2,
                       **kw).info["options"]["tikhonov_steps"] == 1
    assert ff.estimate(pair.im1, pair.im2, method="stokes", optimizer="lbfgs", max_iterations=2,
                       **kw).info["options"]["tikhonov_steps"] == 1


def test_non_convergence_is_reported():
    _, pair = _poiseuille_pair(4, height=33)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        res = ff.estimate(pair.im1, pair.im2, method="stokes", optimizer="lbfgs",
                          max_iterations=1, tol=1e-14,
                          levels=1, scale_space=0)
    assert res.info["converged"] is False
    assert any("did not converge" in w for w in res.info["warnings"])


def test_relaxed_model_outputs_divergence_control():
    """β given: d is a control, its field is returned and its mean vanishes (∫ d = 0 with
    flux-free g)."""
    _, pair = _poiseuille_pair(5, height=33)
    res = ff.estimate(pair.im1, pair.im2, method="stokes", divergence_penalty=1e-2,
                      max_iterations=3, tol=1e-3, levels=1, scale_space=0)
    d = res.fields["divergence_control"]
    assert d.shape == pair.im1.shape and np.isfinite(d).all()
    assert abs(d.mean()) < 0.05 * np.abs(d).max() + 1e-12
    assert res.info["options"]["divergence_penalty"] == 1e-2


# ---------------------------------------------------------------- the exact minimiser


@pytest.mark.parametrize("shape, beta, omega0, kappa, rest",
                         [((13, 17), None, False, None, False), ((12, 16), None, True, 0.0, False),
                          ((13, 16), 0.05, True, 0.0, False), ((13, 17), None, True, 4.0, False),
                          ((12, 16), 0.05, True, 4.0, False),
                          ((13, 17), None, True, "tangential", False),
                          ((13, 17), None, False, None, True), ((12, 16), 0.05, True, 4.0, True)])
def test_direct_minimiser_is_the_stationary_point(shape, beta, omega0, kappa, rest):
    """The optimality system solved at once (``optimizer="direct"``): its controls reproduce
    its velocity through a state solve, the adjoint-based reduced gradient vanishes there,
    and every perturbation of the controls raises J (odd and padded sizes, Ω₀, β, the
    force's smoothness κ in Ω₀ with the band forces as extra unknowns, a body held at
    rest by the no-slip pull)."""
    rng = np.random.default_rng(31)
    npm = None
    if omega0:
        npm = np.zeros(shape, dtype=bool)
        npm[:2] = True
        npm[:, -3:] = True
    deriv = "tangential" if kappa == "tangential" else "gradient"
    kappa = 4.0 if kappa == "tangential" else kappa
    lev = StokesLevel(shape, viscosity=1.3, force_penalty=0.02, boundary_smoothness=0.04,
                      divergence_penalty=beta, no_penalty=npm, rtol=1e-13, maxiter=5000,
                      no_penalty_smoothness=kappa, no_penalty_derivative=deriv)
    assert (lev.band.size > 0) == bool(omega0 and kappa)
    lin = _random_lin(shape, rng)
    from femflow.estimators.stokes import _Data

    held = _rest_disc(shape) if rest else None
    data = _Data.from_lin(lin, lev, held)
    x, u, p = lev.minimise(data)
    us, ps = lev.state(x)
    assert np.abs(us - u).max() < 1e-7 * np.abs(u).max()
    assert np.abs(ps - p).max() < 1e-6 * np.abs(p).max()
    G = reduced_gradient(lev, lin, x, held)
    G0 = reduced_gradient(lev, lin, lev.zero_controls(), held)
    for block in ["f", "g"] + ([] if beta is None else ["d"]):
        assert (np.abs(getattr(G, block)).max()
                < 1e-6 * np.abs(getattr(G0, block)).max()), block
    J = reduced_functional(lev, lin, x, held)
    for _ in range(3):
        dx = _random_controls(lev, rng)
        assert reduced_functional(lev, lin, x.axpy(1e-3, dx), held) > J


@pytest.mark.parametrize("omega0", [False, True])
def test_direct_and_lbfgs_reach_the_same_minimum(omega0):
    """L-BFGS run to convergence and the direct solve find the same minimiser (also with
    Ω₀ and the force's smoothness there: both minimise the same discrete J)."""
    rng = np.random.default_rng(12)
    shape = (9, 11)
    lin = _random_lin(shape, rng)
    npm = None
    if omega0:
        npm = np.zeros(shape, dtype=bool)
        npm[:3] = True
    lev = StokesLevel(shape, viscosity=30.0, force_penalty=0.3, boundary_smoothness=0.3,
                      divergence_penalty=None, no_penalty=npm, rtol=1e-11,
                      no_penalty_smoothness=4.0)
    assert (lev.band.size > 0) == omega0
    out_l, rec_l, _ = _optimise(lev, lin, "lbfgs", 400, 1e-14)
    out_d, rec_d, _ = _optimise(lev, lin, "direct", 1, 1e-4)
    assert rec_d["optimizer"] == "direct" and rec_l["optimizer"] == "lbfgs"
    assert rec_d["energy"] <= rec_l["energy"] * (1 + 1e-9)
    assert rec_d["energy"] == pytest.approx(rec_l["energy"], rel=1e-6)
    assert np.abs(out_d["u"] - out_l["u"]).max() < 1e-3 * np.abs(out_d["u"]).max()


def test_nested_dissection_separates_the_grid():
    """The geometric order is a permutation, and no stiffness entry couples the two halves
    of the first split (they only meet through the separator, ordered after both)."""
    from femflow.fem import grid as fgrid

    lev = StokesLevel((21, 25), viscosity=1.0, force_penalty=1e-2, boundary_smoothness=2e-2,
                      divergence_penalty=None, no_penalty=None)
    hp, wp = lev.padded
    x, y = fgrid.velocity_dof_coordinates(lev.dof_x, lev.dof_y, lev.padded)
    pr, pc = np.divmod(np.arange(hp * wp), wp)
    assert np.array_equal(x[lev.dof_x], pc) and np.array_equal(y[lev.dof_y], pr)
    perm = fgrid.nested_dissection(x, np.zeros_like(x), np.arange(0, wp, 2), [], leaf=8)
    assert np.array_equal(np.sort(perm), np.arange(lev.nu))
    s = x[perm[-1]]  # the first separator is a column of element edges
    assert s % 2 == 0 and 0 < s < wp - 1
    A = lev.A.tocoo()
    left, right = x[A.row] < s, x[A.col] > s
    assert not np.any(left & right)


def test_quasidefinite_lu_solves_in_the_given_order():
    import scipy.sparse as sp

    from femflow.fem.solvers import QuasiDefiniteLU

    rng = np.random.default_rng(2)
    n, m = 40, 15
    H = sp.random(n, n, density=0.1, random_state=1)
    H = H @ H.T + sp.eye(n)
    G = sp.random(m, n, density=0.2, random_state=2)
    K = sp.bmat([[H, G.T], [G, -sp.eye(m)]]).tocsr()
    b = rng.normal(size=n + m)
    perm = rng.permutation(n + m)
    lu = QuasiDefiniteLU(K, perm=perm)
    x = lu.solve(b)
    assert np.linalg.norm(K @ x - b) < 1e-10 * np.linalg.norm(b)
    assert lu.residual < 1e-10
    with pytest.raises(ValueError, match="permutation"):
        QuasiDefiniteLU(K, perm=np.zeros(n + m, dtype=int))


def test_smooth_force_in_omega0_helps_in_the_annular_gap(monkeypatch):
    """Ground truth (annular gap between rotating cylinders, 89², seed 21): with the force
    in Ω₀ penalised for its roughness (κ|∇f|², the default) the Ω₀ bands at the walls lower
    the error below that of a force penalised everywhere, while the earlier pointwise,
    nearly free force in Ω₀ (κ = 0) makes it much worse."""
    import femflow.estimators.stokes as stokes

    r1, r2 = 20.0, 44.0
    n = int(2 * r2) + 1
    c = (n - 1) / 2.0
    flow = ff.flows.AnnularGap(center=(c, c), r_inner=r1, r_outer=r2, omega=10.0 / r1)
    pair = ff.imaging.synthetic.make_pair((n, n), flow, n_particles=int(10000 * (n / 257) ** 2),
                                          diameter=3.0, diameter_std=1.0, seed=21)
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - c, yy - c)
    omega0 = (np.abs(r - r1) <= 1.5) | (np.abs(r - r2) <= 1.5)
    gap = (r >= r1) & (r <= r2)

    def rms(mask):
        # the force models compared at one α (with force_penalty="auto" the models' gap
        # nearly closes: 0.219 smooth vs 0.221 pointwise, measured with the rule's first
        # version, one crop and γ_GCV = 1.5)
        est = ff.estimate(pair.im1, pair.im2, method="stokes", no_penalty_mask=mask,
                          force_penalty=stokes.DEFAULT_FORCE_PENALTY)
        return float(np.sqrt(np.mean(((est.u - pair.u) ** 2 + (est.v - pair.v) ** 2)[gap])))

    penalised, smooth = rms(None), rms(omega0)
    monkeypatch.setattr(stokes, "NO_PENALTY_SMOOTHNESS", 0.0)
    pointwise = rms(omega0)
    assert smooth < 0.97 * penalised, (smooth, penalised)  # measured 0.243 vs 0.261
    assert smooth < 0.6 * pointwise, (smooth, pointwise)   # measured 0.482


def test_lbfgs_rejects_steps_of_inexact_solves():
    """With a state/adjoint tolerance far too loose for the grid, an "exact" line-search
    step can raise J (seen on the 441² annular gap at the default 10⁻⁵).  L-BFGS rejects
    such a step, tightens the solves and goes on to the exact minimiser; before, it stopped
    after 3–5 iterations 7–17 % above the minimum and called that converged."""
    rng = np.random.default_rng(12)
    shape = (17, 19)
    lin = _random_lin(shape, rng)

    def level(rtol):
        return StokesLevel(shape, viscosity=30.0, force_penalty=0.3, boundary_smoothness=0.3,
                           divergence_penalty=None, no_penalty=None, rtol=rtol)

    _, rec_d, _ = _optimise(level(1e-11), lin, "direct", 1, 1e-4)
    lev = level(1e-1)
    _, rec_l, _ = _optimise(lev, lin, "lbfgs", 200, 1e-12)
    assert rec_l["rejected_steps"] >= 1
    assert rec_l["solve_rtol"] < 1e-1 and lev.solver.rtol == rec_l["solve_rtol"]
    assert rec_l["energy"] <= rec_l["energy_start"]
    assert rec_l["energy"] == pytest.approx(rec_d["energy"], rel=1e-5)


def test_auto_optimizer_is_direct_then_tiled():
    """``optimizer="auto"``: the exact minimiser up to 320², tiles of it above."""
    from femflow.estimators.stokes import auto_optimizer, direct_peak_bytes, tile_starts

    assert auto_optimizer(320 * 320) == "direct"
    assert auto_optimizer(321 * 321) == "tiled"
    assert 10e9 < direct_peak_bytes(441 * 441) < 13e9  # measured 11.3 GB (docs/stokes.md)
    for n in (256, 300, 441, 1000):
        starts = tile_starts(n, 256, 64)
        assert starts[0] == 0 and starts[-1] + 256 == max(n, 256)
        assert all(b - a <= 256 - 64 for a, b in zip(starts, starts[1:], strict=False))


def test_tiled_optimizer_is_near_the_exact_minimiser(monkeypatch, caplog):
    """Exact minimisers on overlapping tiles, blended, stay close to the global exact
    minimiser (Poiseuille 129×193, 6 tiles of 96 px with 32 px overlap): the same error
    against the truth within 10 %, velocity differences small against the error, the
    pressure gradient within 10 %, and no step at the seams.  Measured: RMS 0.0580
    tiled against 0.0597 direct, velocity difference RMS 0.005 px."""
    from femflow.estimators import stokes as S

    monkeypatch.setattr(S, "TILE_SIZE", 96)
    monkeypatch.setattr(S, "TILE_OVERLAP", 32)
    n = 129
    flow = ff.flows.Poiseuille(height=float(n), dpdx=-48.0 / n**2)
    pair = ff.imaging.synthetic.make_pair((n, 193), flow, ppp=0.08, diameter=3.0, seed=3)
    npm = np.zeros(pair.im1.shape, dtype=bool)
    npm[:2] = npm[-2:] = True
    out = {}
    caplog.set_level("INFO", logger="femflow.estimators.stokes")
    for opt in ("direct", "tiled"):
        f = ff.estimate(pair.im1, pair.im2, method="stokes", no_penalty_mask=npm,
                        optimizer=opt)
        p = f.fields["pressure"]
        prof = p[n // 4: 3 * n // 4].mean(axis=0)
        x = np.arange(p.shape[1], dtype=float)
        out[opt] = (f, float(np.sqrt(np.mean((f.u - pair.u) ** 2 + (f.v - pair.v) ** 2))),
                    float(np.polyfit(x[8:-8], prof[8:-8], 1)[0]))
    (fd, ed, gd), (ft, et, gt) = out["direct"], out["tiled"]
    last = ft.info["steps"][-1]
    assert last["optimizer"] == "tiled" and last["tiles"] == 6
    assert sum("tile 6/6" in m for m in caplog.messages) == 1  # progress per tile
    assert ft.info["stokes"]["direct_solves"] == 6
    assert et < 1.1 * ed
    assert np.sqrt(np.mean((ft.u - fd.u) ** 2 + (ft.v - fd.v) ** 2)) < 0.2 * ed
    assert gt == pytest.approx(gd, rel=0.1)
    for k in ("pressure", "force_x", "force_y"):
        assert np.isfinite(ft.fields[k]).all()
    # no seam: away from the image border (16 px, where both are noisiest) the largest
    # pixel-to-pixel jump of either component is not larger than the direct one's
    # (measured 0.028 / 0.038 against 0.028 / 0.037 across the columns)
    for comp in ("u", "v"):
        for axis in (0, 1):
            jt = np.abs(np.diff(getattr(ft, comp), axis=axis))[16:-16, 16:-16].max()
            jd = np.abs(np.diff(getattr(fd, comp), axis=axis))[16:-16, 16:-16].max()
            assert jt < 1.3 * jd, (comp, axis, jt, jd)


def test_pressure_from_momentum_converges_and_recovers_poiseuille():
    """The tiled optimiser's global pressure: the least-squares pressure of the momentum
    balance converges at second order to a manufactured potential (f = ∇φ, u = 0;
    measured rate 2.08) and gives Poiseuille's dp/dx from the velocity alone (f = 0)."""
    from femflow.estimators.stokes import pressure_from_momentum

    ns = np.array([17, 33, 65])
    errs = []
    for n in ns:
        h = 1.0 / (n - 1)
        y, x = np.mgrid[0:n, 0:n] * h
        phi = np.cos(np.pi * x) * np.cos(2 * np.pi * y) + 0.3 * np.sin(np.pi * x * y)
        fx = -np.pi * np.sin(np.pi * x) * np.cos(2 * np.pi * y) + 0.3 * np.pi * y * np.cos(
            np.pi * x * y)
        fy = -2 * np.pi * np.cos(np.pi * x) * np.sin(2 * np.pi * y) + 0.3 * np.pi * x * np.cos(
            np.pi * x * y)
        z = np.zeros((n, n))
        p = pressure_from_momentum(z, z, fx * h, fy * h, 1.0)  # per-pixel gradients
        assert abs(p.mean()) < 1e-12
        errs.append(np.sqrt(np.mean((p - (phi - phi.mean())) ** 2)))
    rate = -np.polyfit(np.log(ns), np.log(errs), 1)[0]
    assert rate > 1.9, (errs, rate)
    n, height, dpdx = 65, 64.0, -1e-3
    y, x = np.mgrid[0:n, 0:97].astype(float)
    u = -dpdx / 2 * y * (height - y)
    p = pressure_from_momentum(u, np.zeros_like(u), np.zeros_like(u), np.zeros_like(u), 1.0)
    assert np.polyfit(x[n // 2], p[n // 2], 1)[0] == pytest.approx(dpdx, rel=1e-3)


def test_noise_weight_helps_stokes():
    """25 % noise on a 97² Poiseuille pair (seed 33): the driver's noise weight, on by
    default for Stokes too, cuts the error (the weighted linearisation is the Stokes
    step); a clean pair is bit-identical without it."""
    n = 97
    flow = ff.flows.Poiseuille(height=float(n), dpdx=-1e-3 * (257.0 / n) ** 2)
    kw = dict(n_particles=int(10000 * (n / 257) ** 2), diameter=3.0, diameter_std=1.0)
    p = ff.imaging.synthetic.make_pair((n, n), flow, noise=25.0, seed=33, **kw)
    # the weight's own effect at one α (with force_penalty="auto" GCV raises α on the
    # unweighted pair and the gain shrinks: 0.459 / 0.492, measured)
    fixed = dict(method="stokes", force_penalty=3e-2)
    f0 = ff.estimate(p.im1, p.im2, noise_weight=False, **fixed)
    f = ff.estimate(p.im1, p.im2, **fixed)
    e0 = np.sqrt(np.mean((f0.u - p.u) ** 2 + (f0.v - p.v) ** 2))
    e = np.sqrt(np.mean((f.u - p.u) ** 2 + (f.v - p.v) ** 2))
    assert e < 0.85 * e0, (e, e0)  # measured 0.459 / 0.567
    assert f.info["options"]["noise_weight"] is True and 0 < f.info["noise"]["weight"] < 0.5
    q = ff.imaging.synthetic.make_pair((n, n), flow, seed=34, **kw)
    g0 = ff.estimate(q.im1, q.im2, method="stokes", noise_weight=False)
    g = ff.estimate(q.im1, q.im2, method="stokes")
    assert g.info["noise"]["weight"] == 1.0
    np.testing.assert_array_equal(g.u, g0.u)
    np.testing.assert_array_equal(g.fields["pressure"], g0.fields["pressure"])


# ---------------------------------------------------------------- force_penalty="auto"


def test_gcv_trace_is_the_influence_trace():
    """The influence trace of ``force_penalty="auto"`` (one solve per probe with the
    candidate's factorisation) equals the trace of the data-to-fit map by finite
    differences: each datum perturbed alone, the exact minimiser solved again."""
    from femflow.estimators.stokes import _Data, influence_terms

    rng = np.random.default_rng(5)
    shape = (9, 11)
    lev = _level(shape, alpha=3e-2, gamma=6e-2, kappa=2.0)
    data = _Data.from_lin(_random_lin(shape, rng), lev)
    on = np.flatnonzero(data.w > 0)
    unit = np.zeros((on.size, data.w.size))
    unit[np.arange(on.size), on] = 1.0
    rss, n, tr = influence_terms(lev, data, unit)  # the mean over unit probes: tr H / rows
    frac = tr * on.size / n
    fit0 = data.rho(lev, lev.minimise(data)[1]) - data.r0
    eps, fd = 1e-3, 0.0
    for i in on:
        r0 = data.r0.copy()
        r0[i] -= eps  # the datum y = −r0 raised by ε
        d = _Data(data.ix, data.iy, r0, data.w, data.dx, data.dy)
        fit = d.rho(lev, lev.minimise(d)[1]) - r0
        fd += (fit[i] - fit0[i]) / eps
    assert n == pytest.approx(data.w.sum())
    assert rss == pytest.approx(np.sum(data.w * (fit0 + data.r0) ** 2))
    assert 0.05 < frac < 0.95, frac
    assert frac == pytest.approx(fd / n, rel=1e-6), (frac, fd / n)


def test_auto_force_penalty_raises_alpha_for_creeping_flow():
    """``force_penalty="auto"`` (the default) on a 99² Poiseuille pair (the thesis case
    scaled by 0.38, seed 33): GCV raises α above the fixed default and the error falls;
    on a turbulence crop it keeps the default (bit-identical to it)."""
    from femflow.estimators import stokes
    from femflow.flows import turbulence as T

    n = 99
    flow = ff.flows.Poiseuille(height=float(n), dpdx=-1e-3 * (257.0 / n) ** 2)
    pair = ff.imaging.synthetic.make_pair((n, n), flow, n_particles=int(10000 * (n / 257) ** 2),
                                          diameter=3.0, diameter_std=1.0, seed=33)
    npm = np.zeros((n, n), dtype=bool)
    npm[:3] = npm[-3:] = True
    res = ff.estimate(pair.im1, pair.im2, method="stokes", no_penalty_mask=npm)
    auto = res.info["stokes"]["auto"]
    assert auto["force_penalty"] > 2 * stokes.DEFAULT_FORCE_PENALTY, auto  # measured 0.093
    assert auto["candidates"][0] == pytest.approx(stokes.DEFAULT_FORCE_PENALTY)
    assert res.info["options"]["force_penalty"] == auto["force_penalty"]
    assert res.info["options"]["boundary_smoothness"] == pytest.approx(2 * auto["force_penalty"])
    fixed = ff.estimate(pair.im1, pair.im2, method="stokes", no_penalty_mask=npm,
                        force_penalty=stokes.DEFAULT_FORCE_PENALTY)
    def rms(f, b=0):
        e2 = (f.u - pair.u) ** 2 + (f.v - pair.v) ** 2
        return np.sqrt(np.mean(e2[b:n - b, b:n - b]))

    # measured: α 0.174; RMS 0.0927 vs 0.0978 over the image, 0.0409 vs 0.0615 without the
    # 8 px border (on so small a pair the inflow/outflow columns carry most of the error)
    assert rms(res) < rms(fixed), (rms(res), rms(fixed))
    assert rms(res, 8) < 0.8 * rms(fixed, 8), (rms(res, 8), rms(fixed, 8))
    assert "auto" not in fixed.info["stokes"]
    t = T.cemagref_like_pair(seed=7, n=256)
    sl = (slice(96, 160), slice(96, 160))
    a = ff.estimate(t.im1[sl], t.im2[sl], method="stokes")
    # the chosen α, passed as a number, reproduces the automatic estimate bit for bit
    chosen = a.info["stokes"]["auto"]["force_penalty"]
    b = ff.estimate(t.im1[sl], t.im2[sl], method="stokes", force_penalty=chosen)
    assert a.info["options"]["force_penalty"] == chosen
    np.testing.assert_array_equal(a.u, b.u)
