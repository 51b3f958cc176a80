"""Ground-truth tests of the Horn–Schunck estimator (thesis §3.4, §4.1), fixed seeds."""

import numpy as np
import pytest
from scipy import ndimage

import femflow as ff
from femflow import flows, metrics
from femflow.estimators.coarse_to_fine import AUTO_WARP_TOL
from femflow.estimators.horn_schunck import THESIS_COARSE_LEVELS
from femflow.imaging import synthetic


def _interior(shape, b):
    m = np.zeros(shape, bool)
    m[b:-b, b:-b] = True
    return m


@pytest.mark.parametrize("shift", [0.1, 0.45, 1.3, 3.0])
def test_uniform_subpixel_shift_recovered(shift):
    d = flows.Uniform(shift, -0.6 * shift)
    # clip=False: a saturated camera breaks brightness constancy (≈ 0.012 px then)
    p = synthetic.make_pair((96, 96), d, ppp=0.06, diameter=3.0, seed=3, clip=False)
    f = ff.estimate(p.im1, p.im2, method="horn-schunck", max_displacement=4)
    m = _interior(f.shape, 8)
    err = np.hypot(f.u - shift, f.v + 0.6 * shift)[m].mean()
    assert err < 0.01, err


def test_plus_x_shift_gives_positive_u_and_down_shift_positive_v():
    p = synthetic.make_pair((64, 64), flows.Uniform(1.0, 0.0), ppp=0.06, seed=1)
    f = ff.estimate(p.im1, p.im2)
    assert f.u[8:-8, 8:-8].mean() > 0.9 and abs(f.v[8:-8, 8:-8].mean()) < 0.05
    p = synthetic.make_pair((64, 64), flows.Uniform(0.0, 1.0), ppp=0.06, seed=1)
    f = ff.estimate(p.im1, p.im2)
    assert f.v[8:-8, 8:-8].mean() > 0.9 and abs(f.u[8:-8, 8:-8].mean()) < 0.05


@pytest.fixture(scope="module")
def rotation_pair():
    return synthetic.make_pair((257, 257), flows.Rotation.thesis_case_a(), ppp=0.05,
                               diameter=3.0, seed=1)


def test_rotation_case_a_backwarped(rotation_pair):
    """Thesis case A: 0.2795 px without back-warp, 0.0146 px with (Fig. 4.9)."""
    p = rotation_pair
    f = ff.estimate(p.im1, p.im2)
    m = _interior(f.shape, 8)  # particles leave the image in the border strip
    err = metrics.summary(f.u, f.v, p.u, p.v, mask=m)["endpoint_mean"]
    assert err <= 0.03, err
    assert f.info["converged"]


def test_backwarp_matters_on_rotation(rotation_pair):
    p = rotation_pair
    kw = dict(scale_space=2)
    f_mid = ff.estimate(p.im1, p.im2, backwarp=False, **kw)
    f_bw = ff.estimate(p.im1, p.im2, backwarp=True, **kw)
    m = _interior(p.u.shape, 8)
    e_mid = np.hypot(f_mid.u - p.u, f_mid.v - p.v)[m].mean()
    e_bw = np.hypot(f_bw.u - p.u, f_bw.v - p.v)[m].mean()
    assert e_mid > 5 * e_bw, (e_mid, e_bw)


def test_large_displacement_through_pyramid():
    """14 px displacements are resolved only because of the pyramid."""
    p = synthetic.make_pair((128, 128), flows.Uniform(14.0, -5.0), ppp=0.05, seed=4)
    f = ff.estimate(p.im1, p.im2, max_displacement=16)
    m = _interior(f.shape, 20)
    assert np.hypot(f.u - 14.0, f.v + 5.0)[m].mean() < 0.02
    f1 = ff.estimate(p.im1, p.im2, levels=1, scale_space=0, repair=False)
    assert np.hypot(f1.u - 14.0, f1.v + 5.0)[m].mean() > 5.0
    # the default repairs what the one level loses from candidates with the automatic depth
    f2 = ff.estimate(p.im1, p.im2, levels=1, scale_space=0)
    assert f2.info["repair"]["kept"] and np.hypot(f2.u - 14.0, f2.v + 5.0)[m].mean() < 0.5


def test_swapping_frames_negates_the_field():
    lo = flows.LambOseen(center=(47.5, 47.5), circulation=150.0, core_radius=12.0)
    p = synthetic.make_pair((96, 96), lo, ppp=0.06, seed=5)
    f12 = ff.estimate(p.im1, p.im2, backwarp=False)
    f21 = ff.estimate(p.im2, p.im1, backwarp=False)
    # the symmetric data term: the midpoint fields are exact negatives
    assert np.abs(f12.u + f21.u).max() < 1e-6 * max(1.0, np.abs(f12.u).max()) + 1e-6
    assert np.abs(f12.v + f21.v).max() < 1e-6 * max(1.0, np.abs(f12.v).max()) + 1e-6


def test_brightness_term_cuts_illumination_error():
    """Case B: a Gaussian illumination patch in frame 2 (thesis 0.254 → 0.017 px RMS)."""
    rot = flows.Rotation(center=(63.5, 63.5), rate=3.0 / 63.5, linear=True)
    patch = dict(amplitude=0.35, center=(70.0, 55.0), sigma=14.0)
    p = synthetic.make_pair((128, 128), rot, ppp=0.06, seed=6, illumination=patch)
    m = _interior(p.u.shape, 8)
    # the thesis' setting: raw gray values (normalise=None), no b on any level
    f0 = ff.estimate(p.im1, p.im2, normalise=None, coarse_brightness=None)
    fb = ff.estimate(p.im1, p.im2, brightness=10.0, normalise=None)
    r0 = metrics.summary(f0.u, f0.v, p.u, p.v, mask=m)["rms"]
    rb = metrics.summary(fb.u, fb.v, p.u, p.v, mask=m)["rms"]
    assert rb * 5 <= r0, (r0, rb)
    # femflow's default (local contrast normalisation) needs no b for this patch
    fd = ff.estimate(p.im1, p.im2)
    assert metrics.summary(fd.u, fd.v, p.u, p.v, mask=m)["rms"] < 0.2 * r0
    b = fb.fields["brightness"]
    true_b = synthetic.gaussian_patch(p.u.shape, **patch)
    assert np.corrcoef(b[m], true_b[m])[0, 1] > 0.8


def test_mask_excludes_data_and_flow_keeps_it():
    p = synthetic.make_pair((64, 64), flows.Uniform(1.0, 0.5), ppp=0.06, seed=7, clip=False)
    mask = np.ones((64, 64), bool)
    mask[20:40, 20:40] = False
    im2 = p.im2.copy()
    im2[20:40, 20:40] = np.random.default_rng(0).random((20, 20))  # garbage inside the body
    f = ff.estimate(p.im1, im2, mask=mask)
    assert f.mask is not None and not f.mask[30, 30]
    away = np.ones((64, 64), bool)
    away[16:44, 16:44] = False  # 4 px off the body
    assert np.hypot(f.u - 1.0, f.v - 0.5)[away & _interior(mask.shape, 6)].mean() < 0.02
    # inside the body the regulariser fills in: no garbage from the random pixels
    assert np.hypot(f.u - 1.0, f.v - 0.5)[~mask].mean() < 0.2


def test_info_records_solver_and_options():
    p = synthetic.make_pair((48, 48), flows.Uniform(0.5, 0.0), ppp=0.06, seed=8)
    f = ff.estimate(p.im1, p.im2, scale_space=3)
    assert f.info["method"] == "horn-schunck"
    assert f.info["options"]["scale_space"] == 3
    # warps="auto" (default): every (level, scale-space step) once, re-warped while it moves
    assert len({(s["level"], s["cutoff"]) for s in f.info["steps"]}) == f.info["levels"] * 3
    assert f.info["warps"] == "auto" and len(f.info["steps"]) <= f.info["levels"] * 3 * 5
    assert all(s["iterations"] >= 0 and "residual" in s for s in f.info["steps"])
    assert f.info["converged"] and not f.info["warnings"]


def test_nonconvergence_is_reported():
    p = synthetic.make_pair((48, 48), flows.Uniform(0.5, 0.0), ppp=0.06, seed=8)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        f = ff.estimate(p.im1, p.im2, maxiter=1, rtol=1e-12)
    assert f.info["converged"] is False and f.info["warnings"]


@pytest.mark.parametrize("bad, match", [
    (dict(smoothness=-1.0), "smoothness"),
    (dict(smoothness=float("nan")), "smoothness"),
    (dict(brightness=0.0), "brightness"),
    (dict(levels=0), "levels"),
    (dict(levels=12), "too deep"),
    (dict(scale_space=-2), "scale_space"),
    (dict(warps=0), "warps"),
    (dict(max_displacement=-3), "max_displacement"),
    (dict(derivative_sigma=0.0), "derivative_sigma"),
    (dict(derivative_sigma=float("nan")), "derivative_sigma"),
    (dict(derivative_sigma="fine"), "derivative_sigma"),
    (dict(robust_data=0.0), "robust_data"),
    (dict(robust_data=float("inf")), "robust_data"),
])
def test_absurd_parameters_rejected(bad, match):
    p = synthetic.make_pair((48, 48), flows.Uniform(0.5, 0.0), ppp=0.06, seed=8)
    with pytest.raises(ValueError, match=match):
        ff.estimate(p.im1, p.im2, **bad)


def test_bad_images_rejected():
    a = np.random.default_rng(0).random((32, 32))
    with pytest.raises(ValueError, match="shape"):
        ff.estimate(a, a[:30])
    b = a.copy()
    b[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ff.estimate(a, b)
    with pytest.raises(ValueError, match="constant"):
        ff.estimate(np.ones((32, 32)), a)
    with pytest.raises(ValueError, match="RGB"):
        ff.estimate(np.stack([a] * 3, -1), np.stack([a] * 3, -1))
    with pytest.raises(ValueError, match="unknown method"):
        ff.estimate(a, a, method="magic")
    with pytest.raises(TypeError):
        ff.estimate("a.tif", a)


def test_integer_and_16_bit_frames_equal_float():
    p = synthetic.make_pair((48, 48), flows.Uniform(0.7, 0.2), ppp=0.06, seed=9, clip=True)
    f = ff.estimate(p.im1, p.im2, scale_space=2)
    g = ff.estimate((p.im1 * 65535).round().astype(np.uint16),
                    (p.im2 * 65535).round().astype(np.uint16), scale_space=2)
    assert np.abs(f.u - g.u).max() < 1e-3


def test_auto_warps_settle_the_linearisation():
    """Without scale space one linearisation per level leaves the vortex core under-resolved."""
    lo = flows.LambOseen(center=(63.5, 63.5), circulation=700.0, core_radius=10.0)
    p = synthetic.make_pair((128, 128), lo, ppp=0.06, seed=2)
    m = _interior(p.u.shape, 8)
    # the thesis' coarse levels (the robust coarse levels and the coarse levels' smaller λ,
    # tested below, also fix this pair with one warp: 0.101 -> 0.088 px)
    # (repair=False: the region the one-warp estimate loses in the core would be repaired)
    # (tikhonov_steps=1: the second step re-warps the finest level until it settles itself)
    kw = dict(scale_space=0, max_displacement=14, repair=False, tikhonov_steps=1,
              **THESIS_COARSE_LEVELS)
    f1 = ff.estimate(p.im1, p.im2, warps=1, **kw)
    fa = ff.estimate(p.im1, p.im2, warps="auto", **kw)
    e1 = np.hypot(f1.u - p.u, f1.v - p.v)[m].mean()
    ea = np.hypot(fa.u - p.u, fa.v - p.v)[m].mean()
    assert ea < 0.9 * e1, (e1, ea)  # measured 0.101 -> 0.085 px
    last = [s for s in fa.info["steps"] if s["level"] == 0][-1]
    assert last["change"] < AUTO_WARP_TOL and len(fa.info["steps"]) > fa.info["levels"]
    with pytest.raises(ValueError, match="auto"):
        ff.estimate(p.im1, p.im2, warps="many")


def test_quenot_variant_r_needs_auto_warps():
    """Quénot cylinders (thesis Table 4.2), H&S R: 2.1 px with one warp per level."""
    from femflow import datasets

    try:
        pair = datasets.quenot_cylinders("perfect", frames=(1, 2))
    except datasets.DataUnavailable as exc:
        pytest.skip(str(exc))
    # variant R: no scale space, the thesis' quadratic regulariser on every level
    # (repair=False: this tests the warps; the repair alone takes e1 below 1 px)
    kw = dict(scale_space=0, max_displacement=14, backwarp=False, mask=None, repair=False,
              **THESIS_COARSE_LEVELS)
    f1 = ff.estimate(pair.im1, pair.im2, normalise=None, warps=1, **kw)  # thesis' gray values
    fa = ff.estimate(pair.im1, pair.im2, warps="auto", normalise=None, **kw)
    fn = ff.estimate(pair.im1, pair.im2, warps=1, **kw)  # femflow's contrast normalisation
    e1 = metrics.summary(f1.u, f1.v, pair.u, pair.v, mask=pair.mask)["endpoint_mean"]
    ea = metrics.summary(fa.u, fa.v, pair.u, pair.v, mask=pair.mask)["endpoint_mean"]
    en = metrics.summary(fn.u, fn.v, pair.u, pair.v, mask=pair.mask)["endpoint_mean"]
    assert e1 > 1.0 and ea < 0.15, (e1, ea)  # measured 2.11 -> 0.079 px (thesis R+S 0.06)
    assert en < 0.15, en  # measured 0.094 px with one warp: normalisation alone fixes R


def test_estimate_sequence_pairs():
    rng = np.random.default_rng(11)
    x, y = rng.uniform(-6, 54, 200), rng.uniform(-6, 54, 200)
    frames = [synthetic.render_particles((48, 48), x + 0.8 * k, y) for k in range(3)]
    flows_ = list(ff.estimate_sequence(frames, scale_space=2))
    assert len(flows_) == 2
    for f in flows_:  # the same particles move 0.8 px to the right per frame
        assert abs(f.u[8:-8, 8:-8].mean() - 0.8) < 0.02 and abs(f.v[8:-8, 8:-8].mean()) < 0.02
    with pytest.raises(ValueError, match="at least 2"):
        list(ff.estimate_sequence(frames[:1]))


def test_local_integration_helps_on_noisy_images():
    """Combined local–global data term (integration=ρ): robust to strong image noise."""
    lo = flows.LambOseen(center=(63.5, 63.5), circulation=300.0, core_radius=14.0)
    p = synthetic.make_pair((128, 128), lo, ppp=0.05, noise=20.0, seed=21)
    m = _interior(p.u.shape, 10)
    # against the pointwise term at the same λ (the noise weight raises λ by itself)
    f0 = ff.estimate(p.im1, p.im2, noise_weight=False)
    e0 = np.hypot(f0.u - p.u, f0.v - p.v)[m].mean()
    f = ff.estimate(p.im1, p.im2, integration=3.0, noise_weight=False)
    e3 = np.hypot(f.u - p.u, f.v - p.v)[m].mean()
    assert e3 < e0, (e3, e0)
    assert f.info["options"]["integration"] == 3.0


def test_integrated_data_term_acts_on_the_increment():
    """With integration=ρ the window averages ``∇I·(u − u0) + It``, not ``u0`` over the
    window: the data blocks alone recover u0 + (a constant increment) exactly, for a
    linearisation point u0 that varies across the window."""
    from femflow.estimators.coarse_to_fine import Linearisation
    from femflow.estimators.horn_schunck import pointwise_data_blocks
    rng = np.random.default_rng(3)
    h, w = 40, 48
    ix = ndimage.gaussian_filter(rng.normal(size=(h, w)), 1.0)
    iy = ndimage.gaussian_filter(rng.normal(size=(h, w)), 1.0)
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    u0, v0 = 0.3 * xx - 0.1 * yy + 2.0, 0.05 * yy * yy - 0.2 * xx  # varies within a window
    du, dv = 0.4, -0.25
    it = -(ix * du + iy * dv)  # the warped frames' difference the increment explains
    lin = Linearisation(Ix=ix, Iy=iy, It=it, valid=np.ones((h, w), bool), u0=u0, v0=v0,
                        level=0, cutoff=np.pi)
    blocks, rhs = pointwise_data_blocks(lin, np.ones(h * w), False, 2.0)
    x = np.linalg.solve(blocks, rhs[:, :, None])[:, :, 0]  # the window makes each block regular
    np.testing.assert_allclose(x[:, 0], (u0 + du).ravel(), atol=1e-8)
    np.testing.assert_allclose(x[:, 1], (v0 + dv).ravel(), atol=1e-8)


def test_integration_default_and_bad_values():
    """The default integrates the data term over σ = DEFAULT_INTEGRATION px, pointwise with
    smoothness="auto" (GCV needs it); bad values are refused with the fix named."""
    from femflow.estimators.horn_schunck import DEFAULT_INTEGRATION
    p = _rotation_pair(2.0, 5)
    kw = dict(levels=1, scale_space=0, tikhonov_steps=1)
    assert ff.estimate(p.im1, p.im2, **kw).info["options"]["integration"] == DEFAULT_INTEGRATION
    auto = ff.estimate(p.im1, p.im2, smoothness="auto", **kw)
    assert auto.info["options"]["integration"] is None
    for bad, err in (("gaussian", ValueError), (-1.0, ValueError), (True, TypeError)):
        with pytest.raises(err, match="integration"):
            ff.estimate(p.im1, p.im2, integration=bad, **kw)


def test_local_integration_does_not_bias_a_clean_rotation():
    """On a clean pair the integrated data term is as accurate as the pointwise one (it
    was 3.6× worse when the window averaged the linearisation point u0 itself)."""
    p = _rotation_pair(0.0, 31)
    m = _interior(p.u.shape, 10)
    e = {rho: np.hypot(*(np.subtract(a, b) for a, b in zip(
        (lambda f: (f.u, f.v))(ff.estimate(p.im1, p.im2, integration=rho)),
        (p.u, p.v), strict=True)))[m].mean() for rho in (None, 2.0)}
    assert e[2.0] < 1.25 * e[None] and e[2.0] < 0.02, e


def _rotation_pair(noise, seed):
    rot = flows.Rotation(center=(63.5, 63.5), rate=4.0 / (63.5 * np.sqrt(2)))
    return synthetic.make_pair((128, 128), rot, ppp=0.05, diameter=3.0, diameter_std=0.5,
                               noise=noise, seed=seed)


def test_noise_weight_averages_image_noise():
    """Noisy pair of a smooth flow: the noise weight cuts the error (ground truth, seed 31).

    Measured: 10 % noise, 128² rotation (4 px): 0.168 px without the weight, 0.081 px with
    it (ν ≈ 0.14 px, weight ≈ 0.08); a weight that did nothing would fail the 0.75 bound.
    """
    p = _rotation_pair(10.0, 31)
    m = _interior(p.u.shape, 12)
    f0 = ff.estimate(p.im1, p.im2, noise_weight=False)
    f = ff.estimate(p.im1, p.im2)
    e0 = np.hypot(f0.u - p.u, f0.v - p.v)[m].mean()
    e = np.hypot(f.u - p.u, f.v - p.v)[m].mean()
    assert e < 0.75 * e0, (e, e0)
    n = f.info["noise"]
    assert 0.07 < n["nu"] < 0.25 and 0 < n["weight"] < 0.5, n
    assert f.info["options"]["noise_weight"] is True and f0.info["noise"] is None


def test_noise_weight_leaves_clean_pairs_alone():
    """Clean pair: ν small, weight exactly 1, the estimate bit-identical to noise_weight=False
    (one Tikhonov step: without the noise weight ``"auto"`` has no ν and makes one)."""
    p = _rotation_pair(0.0, 32)
    f0 = ff.estimate(p.im1, p.im2, noise_weight=False)
    f = ff.estimate(p.im1, p.im2, tikhonov_steps=1)
    assert f.info["noise"]["nu"] < 0.02 and f.info["noise"]["weight"] == 1.0
    np.testing.assert_array_equal(f.u, f0.u)
    np.testing.assert_array_equal(f.v, f0.v)


def test_warp_tol_must_be_positive():
    from femflow.estimators.coarse_to_fine import coarse_to_fine

    im = np.random.default_rng(0).random((32, 32))
    with pytest.raises(ValueError, match="warp_tol"):
        coarse_to_fine(im, im, lambda lin, state, cache: (state, {}), warps="auto", warp_tol=0.0)


def test_adaptive_warps_keep_the_memory_of_one_warp():
    """warps="auto" does not re-warp the finest level, so its splines are freed before the
    solve as with warps=1 (measured with tracemalloc at 256²: 25.4 MiB both; 28 MiB when
    they were kept, +200 MiB of peak RSS at 2048²)."""
    import tracemalloc

    p = synthetic.make_pair((192, 192), flows.Uniform(2.3, -1.4), ppp=0.05, seed=3)
    kw = dict(scale_space=3, tikhonov_steps=1)  # the warps alone
    ff.estimate(p.im1, p.im2, **kw)  # warm-up: caches filled outside the measurement
    peaks = {}
    for w in (1, "auto"):
        tracemalloc.start()
        ff.estimate(p.im1, p.im2, warps=w, **kw)
        peaks[w] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peaks["auto"] <= 1.02 * peaks[1], peaks


@pytest.mark.parametrize("warps, per_step", [("auto", 1), (2, 2)])
def test_progress_counts_steps_or_warps(warps, per_step):
    """``progress(done, total)``: one call per scale-space step with warps="auto" (however
    many warps it took), one per warp with a fixed count; monotone, ending at total."""
    p = synthetic.make_pair((64, 64), flows.Uniform(1.2, -0.4), ppp=0.06, seed=4)
    calls = []
    f = ff.estimate(p.im1, p.im2, scale_space=3, warps=warps, tikhonov_steps=1,
                    progress=lambda d, t: calls.append((d, t)))
    total = f.info["levels"] * 3 * per_step
    assert [d for d, _ in calls] == list(range(1, total + 1))
    assert {t for _, t in calls} == {total}


@pytest.mark.parametrize("steps", ["auto", 3])
def test_progress_ticks_through_the_tikhonov_steps(steps):
    """The iterated-Tikhonov steps after the pyramid tick the same bar on: one more
    scale-space step (a re-warped finest level) per step, the total growing as each starts."""
    p = synthetic.make_pair((64, 64), flows.Uniform(1.2, -0.4), ppp=0.06, noise=3.0, seed=4)
    calls = []
    f = ff.estimate(p.im1, p.im2, scale_space=3, tikhonov_steps=steps,
                    progress=lambda d, t: calls.append((d, t)))
    pyramid = f.info["levels"] * 3
    tried = 2 if steps == "auto" else steps
    assert [d for d, _ in calls] == list(range(1, pyramid + tried))
    assert calls[-1][1] == pyramid + tried - 1 and calls[pyramid - 1] == (pyramid, pyramid)


def test_robust_cell_weights():
    from femflow.estimators.horn_schunck import robust_cell_weights
    assert robust_cell_weights(np.full((6, 7), 2.0), np.zeros((6, 7)), 1.0) is None  # uniform
    u = np.zeros((8, 9))
    u[:, 5:] = 10.0  # a motion edge between columns 4 and 5
    w = robust_cell_weights(u, np.zeros_like(u), 1.0)
    assert w.shape == (7, 8)
    assert np.all(w[:, 4] < 0.5) and np.allclose(np.delete(w, 4, axis=1), 1.0)
    # scale-free: ε follows the RMS gradient, so units (px of a level) do not matter
    assert np.allclose(robust_cell_weights(0.1 * u, np.zeros_like(u), 1.0), w)
    # exact value: |∇u|² = 100 on the edge cells, mean 100/8, ε² = 12.5
    assert np.allclose(w[:, 4], 1.0 / np.sqrt(1.0 + 100.0 / 12.5))
    cells = np.ones((7, 8))
    cells[0] = 0.0  # a solid row: weight 0 there, the mean over the fluid cells only
    wc = robust_cell_weights(u, np.zeros_like(u), 1.0, cells)
    assert np.all(wc[0] == 0) and np.allclose(wc[1:], w[1:])


def _patch_pair(amplitude: float):
    """The robustness study's illumination pair (rotation, max 8 px, σ = 30 px patch)."""
    c = 127.5
    rot = flows.Rotation(center=(c, c), rate=8.0 / (c * np.sqrt(2)))
    ill = dict(amplitude=amplitude, center=(153.6, 102.4), sigma=30.0)
    return synthetic.make_pair((256, 256), rot, ppp=0.05, diameter=3.0, diameter_std=0.5,
                               illumination=ill, seed=1100)


def _mean_epe(p, m, **options):
    """The default estimate with ``options``: its mean endpoint error over ``m``, and it."""
    f = ff.estimate(p.im1, p.im2, **options)
    return float(np.hypot(f.u - p.u, f.v - p.v)[m].mean()), f


def _strong_vortex():
    """A Lamb–Oseen vortex of Γ = 2500 on 144² (core flow up to ≈ 16 px)."""
    lo = flows.LambOseen(center=(72.0, 72.0), circulation=2500.0, core_radius=15.0)
    return synthetic.make_pair((144, 144), lo, ppp=0.04, diameter=3, diameter_std=0.7,
                               noise=3, seed=22)


def test_robust_coarse_levels_catch_a_strong_vortex():
    """Quadratic coarse levels drag a strong vortex's core flow (0.98 px mean error with
    today's coarse λ, 1.68 px with the finest level's); the robust coarse levels of the
    default resolve it (0.70 px); the finest level is the quadratic one either way (one
    level: identical results)."""
    p = _strong_vortex()
    m = _interior(p.u.shape, 16)
    # repair=False: the coarse levels' own effect (the repair of the core takes both to
    # 0.33 px; test_quality)
    er, fr = _mean_epe(p, m, repair=False)
    eq, fq = _mean_epe(p, m, coarse_robust=None, repair=False)
    assert er < 0.8 * eq, (er, eq)  # measured 0.70 against 0.98 px
    assert fr.info["options"]["coarse_robust"] == 2.0
    assert fq.info["options"]["coarse_robust"] is None
    small = synthetic.make_pair((48, 48), flows.Uniform(0.6, -0.3), ppp=0.06, seed=5)
    a = ff.estimate(small.im1, small.im2, levels=1, scale_space=2, coarse_robust=1.0)
    b = ff.estimate(small.im1, small.im2, levels=1, scale_space=2, coarse_robust=None)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.v, b.v)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="coarse_robust"):
            ff.estimate(small.im1, small.im2, coarse_robust=bad)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_robust_coarse_levels_keep_a_strong_illumination_patch_right():
    """A 50 % brightness patch (the robustness study's pair, seed 1100): with ε = 1.0 the
    robust coarse levels kept a spurious coarse feature there (0.277 px against 0.013 px);
    the default ε = 2.0 does not."""
    p = _patch_pair(0.5)
    m = _interior(p.u.shape, 8)
    e, _ = _mean_epe(p, m)
    eg, _ = _mean_epe(p, m, coarse_robust=None)
    assert e < 1.1 * eg and e < 0.02, (e, eg)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_coarse_levels_smooth_less_and_carry_a_brightness_field():
    """The coarse levels use 0.4 λ and a brightness field b (μ = 10): the strong vortex
    comes out better than with the finest level's λ and no b (measured 0.70 against
    1.01 px); less smoothing alone lets a 60 % illumination patch be matched as motion
    (measured 0.56 px against 0.0145 px with b); one level: identical results."""
    p = _strong_vortex()
    m = _interior(p.u.shape, 16)
    ef, f = _mean_epe(p, m, repair=False)  # the coarse levels' own effect, as above
    eg, _ = _mean_epe(p, m, coarse_smoothness=None, coarse_brightness=None, repair=False)
    assert ef < 0.8 * eg, (ef, eg)
    assert f.info["options"]["coarse_smoothness"] == 0.4  # "auto" on normalised frames
    raw = ff.estimate(p.im1, p.im2, normalise=None, levels=1)
    assert raw.info["options"]["coarse_smoothness"] is None  # raw gray values: λ everywhere
    assert f.info["options"]["coarse_brightness"] == 10.0
    assert "brightness" not in f.fields  # b lives on the coarse levels only
    q = _patch_pair(0.6)
    mq = _interior(q.u.shape, 8)
    ea, _ = _mean_epe(q, mq, repair=False)
    eb, _ = _mean_epe(q, mq, coarse_brightness=None, repair=False)
    assert ea < 0.02 and eb > 5 * ea, (ea, eb)
    # the patch matched as motion is an unreliable region, and the repair mends it too
    ec, fc = _mean_epe(q, mq, coarse_brightness=None)
    assert ec < 2 * ea and fc.info["repair"]["kept"], (ec, ea)
    small = synthetic.make_pair((48, 48), flows.Uniform(0.6, -0.3), ppp=0.06, seed=5)
    x = ff.estimate(small.im1, small.im2, levels=1, scale_space=2)
    y = ff.estimate(small.im1, small.im2, levels=1, scale_space=2, coarse_smoothness=None,
                    coarse_brightness=None)
    assert np.array_equal(x.u, y.u) and np.array_equal(x.v, y.v)
    with pytest.raises(ValueError, match="coarse_smoothness"):
        ff.estimate(small.im1, small.im2, coarse_smoothness="less")
    for name in ("coarse_smoothness", "coarse_brightness"):
        for bad in (0.0, -1.0, float("nan")):
            with pytest.raises(ValueError, match=name):
                ff.estimate(small.im1, small.im2, **{name: bad})


def test_extend_pair_moves_the_extension_with_the_field_and_is_symmetric():
    """Outside the image frame 2's extension is frame 1's moved by the field (an integer
    shift: exact), frame 1's inflow side is what frame 2 shows, and swapping the frames
    (and the field's sign) swaps the extensions."""
    from femflow.estimators.coarse_to_fine import extend_pair

    rng = np.random.default_rng(5)
    canvas = rng.random((60, 80))
    d = 3  # frame 2 = frame 1 moved 3 px to the right
    f1 = canvas[10:50, 10:70]
    f2 = canvas[10:50, 7:67]
    u = np.full(f1.shape, float(d))
    v = np.zeros(f1.shape)
    m = 8
    e1, e2 = extend_pair(f1, f2, u, v, m)
    assert e1.shape == e2.shape == (40 + 2 * m, 60 + 2 * m)
    np.testing.assert_array_equal(e1[m:-m, m:-m], f1)
    np.testing.assert_array_equal(e2[m:-m, m:-m], f2)
    # left of the image (inflow) frame 1 holds the true content that frame 2 shows
    np.testing.assert_allclose(e1[m:-m, m - d:m], canvas[10:50, 10 - d:10], atol=1e-9)
    # everywhere in the ring frame 2's extension is frame 1's moved by d
    ring = np.ones(e1.shape, bool)
    ring[m:-m, m:-m] = False
    ring[:, :d] = False  # moved in from beyond the extension
    r, c = np.nonzero(ring)
    np.testing.assert_allclose(e2[r, c], e1[r, c - d], atol=1e-9)
    s2, s1 = extend_pair(f2, f1, -u, -v, m)
    np.testing.assert_allclose(s1, e1, atol=1e-12)
    np.testing.assert_allclose(s2, e2, atol=1e-12)
    assert extend_pair(f1, f2, u, v, 0) == (f1, f2)


def test_extend_pair_survives_a_diverged_field():
    """A field that moves the ring far beyond the frame (a diverged coarse field, a repair
    candidate's crop) takes the nearest edge's values instead of failing on an empty crop
    (it raised "can't extend empty axis" from scipy)."""
    from femflow.estimators.coarse_to_fine import extend_pair

    rng = np.random.default_rng(6)
    f1, f2 = rng.random((30, 20)), rng.random((30, 20))
    for shift in (500.0, -500.0):
        u = np.full(f1.shape, shift)
        v = np.full(f1.shape, -0.5 * shift)
        e1, e2 = extend_pair(f1, f2, u, v, 6)
        assert e1.shape == e2.shape == (42, 32)
        assert np.isfinite(e1).all() and np.isfinite(e2).all()
        np.testing.assert_array_equal(e1[6:-6, 6:-6], f1)
        # every ring value is a gray value of the frames (edges, no overshoot)
        assert e1.min() >= min(f1.min(), f2.min()) - 1e-9
        assert e1.max() <= max(f1.max(), f2.max()) + 1e-9


def test_extended_borders_lower_the_border_error():
    """A shear-free channel flow through the left and right edges (Poiseuille, max 3 px):
    mirrored frame borders bias the data there; the extension takes the border strip's
    error down (measured 0.099 → 0.045 px) and leaves the interior (0.040 px)."""
    import femflow as ff
    from femflow.estimators import coarse_to_fine as C

    flow = ff.flows.Poiseuille(height=97.0, dpdx=-8 * 3.0 / 97.0 ** 2)
    pair = ff.imaging.synthetic.make_pair((97, 96), flow, ppp=0.05, diameter=3.0, seed=12)
    core = np.zeros(pair.u.shape, bool)
    core[:, 12:-12] = True

    def errors():
        f = ff.estimate(pair.im1, pair.im2)
        e = np.hypot(f.u - pair.u, f.v - pair.v)
        return e[~core].mean(), e[core].mean()

    strip, inner = errors()
    default = C.BORDER_REACH
    C.BORDER_REACH = 0.0
    try:
        strip0, inner0 = errors()
    finally:
        C.BORDER_REACH = default
    assert strip < 0.8 * strip0, (strip, strip0)
    assert inner < 1.05 * inner0 + 1e-3, (inner, inner0)


@pytest.mark.parametrize("method, gain", [("horn-schunck", 0.97), ("stokes", 0.92)])
def test_finer_derivative_filters_resolve_turbulence(method, gain):
    """The default derivative filters of the finest level (σ = 0.85 px for H&S, 0.6 for
    Stokes) beat the thesis' σ = 1 on a turbulence crop of a tuning seed (docs/horn_schunck.md
    "Derivative filters"; measured 0.130 vs 0.140 px for H&S, 0.068 vs 0.080 for Stokes)."""
    from femflow.estimators.coarse_to_fine import DERIVATIVE_SIGMA
    from femflow.estimators.horn_schunck import THESIS_DERIVATIVES
    from femflow.estimators.stokes import STOKES_DERIVATIVE_SIGMA
    from femflow.flows import turbulence

    t = turbulence.cemagref_like_pair(seed=8002, n=256)
    sl = (slice(64, 192), slice(64, 192))
    im1, im2, u, v = t.im1[sl], t.im2[sl], t.u[sl], t.v[sl]
    inner = (slice(8, -8), slice(8, -8))
    default = ff.estimate(im1, im2, method=method)
    thesis = ff.estimate(im1, im2, method=method, **THESIS_DERIVATIVES)
    sigma = STOKES_DERIVATIVE_SIGMA if method == "stokes" else DERIVATIVE_SIGMA
    assert default.info["options"]["derivative_sigma"] == sigma
    assert thesis.info["options"]["derivative_sigma"] == 1.0
    e = np.hypot(default.u - u, default.v - v)[inner].mean()
    e1 = np.hypot(thesis.u - u, thesis.v - v)[inner].mean()
    assert e < gain * e1, (e, e1)


def test_iterated_tikhonov_resolves_more_of_a_turbulent_flow():
    """``tikhonov_steps=2`` re-solves the finest level penalising only the change from the
    smoothed first step: on a turbulence crop (a seed no default was chosen on) it lowers
    the error well below the plain estimate's (measured 0.122 → 0.101 px, 256² pairs
    0.103 → 0.085; three steps 0.099), a third step changes less than the second, and
    info records it."""
    from femflow.flows import turbulence

    t = turbulence.cemagref_like_pair(seed=8013, n=256)
    sl = (slice(64, 192), slice(64, 192))
    im1, im2, u, v = t.im1[sl], t.im2[sl], t.u[sl], t.v[sl]
    inner = (slice(8, -8), slice(8, -8))
    err = {}
    for k in (1, 2, 3):
        f = ff.estimate(im1, im2, tikhonov_steps=k)
        err[k] = np.hypot(f.u - u, f.v - v)[inner].mean()
        assert f.info["options"]["tikhonov_steps"] == k
        if k > 1:
            rec = f.info["tikhonov"]
            assert rec["steps"] == k and len(rec["change"]) == k - 1
            assert np.all(np.isfinite(f.fields["confidence"]))
    assert "tikhonov" not in ff.estimate(im1, im2, tikhonov_steps=1).info
    assert err[2] < 0.92 * err[1], err
    assert rec["change"][1] < rec["change"][0], rec
    assert err[3] < 1.05 * err[2], err
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ValueError, match="tikhonov_steps"):
            ff.estimate(im1, im2, tikhonov_steps=bad)
    # without the noise weight there is no ν: the default "auto" makes one step, and says so
    plain = ff.estimate(im1, im2, noise_weight=False)
    assert plain.info["tikhonov"]["steps"] == 1 and "noise_weight" in plain.info["tikhonov"][
        "skipped"]
    assert np.array_equal(plain.u, ff.estimate(im1, im2, noise_weight=False,
                                               tikhonov_steps=1).u)
    auto = ff.estimate(im1, im2)  # the default
    assert auto.info["options"]["tikhonov_steps"] == "auto"
    rec = auto.info["tikhonov"]
    want = (rec["change_over_nu"] >= rec["thresholds"]["change_over_nu"]
            and rec["smooth_fraction"] >= rec["thresholds"]["smooth_fraction"])
    assert rec["auto"] and rec["kept"] == want and rec["steps"] == (2 if want else 1)
    # a clean turbulent crop: the step recovers structure, and auto keeps it
    assert rec["kept"], rec
    assert np.hypot(auto.u - u, auto.v - v)[inner].mean() == pytest.approx(err[2], rel=1e-6)


def test_tikhonov_prior_enters_the_regulariser():
    """The prior of a Tikhonov step: a constant prior changes nothing (K annihilates
    constants), and with a very large λ the field follows the prior's shape, the data
    fixing only its mean — on the plain and on the mask-cut regulariser."""
    from functools import partial

    from femflow.estimators.coarse_to_fine import coarse_to_fine
    from femflow.estimators.horn_schunck import HornSchunckSolver

    p = synthetic.make_pair((64, 64), flows.Uniform(1.2, -0.4), ppp=0.08, seed=11)
    im1, im2 = p.im1 / p.im1.max(), p.im2 / p.im1.max()
    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    fluid = np.ones((64, 64), bool)
    fluid[20:30, 36:50] = False
    for mask in (None, fluid):
        run = partial(coarse_to_fine, im1, im2, levels=1, scale_space=0, warps=1, mask=mask,
                      initial={"u": np.full((64, 64), 1.2), "v": np.full((64, 64), -0.4)})
        plain = run(HornSchunckSolver(smoothness=5e-3))
        const = run(HornSchunckSolver(smoothness=5e-3,
                                      prior={"u": np.full((64, 64), 3.0),
                                             "v": np.full((64, 64), -2.0)}))
        np.testing.assert_allclose(const.state["u"], plain.state["u"], atol=1e-6)
        ramp = {"u": 0.02 * xx, "v": -0.01 * yy}
        stiff = run(HornSchunckSolver(smoothness=1e3, prior=ramp))
        keep = fluid if mask is not None else np.ones_like(fluid)
        for k, truth in (("u", 1.2), ("v", -0.4)):
            d = (stiff.state[k] - ramp[k])[keep]
            assert d.std() < 0.01 * ramp[k][keep].std(), (k, d.std())
            assert abs(np.mean(stiff.state[k][keep]) - truth) < 0.1, k


def _drift_pair(size, seed, **kw):
    c = size / 2
    a = flows.LambOseen(center=(c - size / 5, c), circulation=260.0, core_radius=size / 10)
    b = flows.LambOseen(center=(c + size / 5, c), circulation=-260.0, core_radius=size / 10)

    def disp(x, y):
        ua, va = a.displacement(x, y)
        ub, vb = b.displacement(x, y)
        return ua + ub + 2.5, va + vb

    return synthetic.make_pair((size, size), disp, ppp=0.05, diameter=3.0, diameter_std=0.5,
                               noise=2.0, seed=seed, **kw)


def test_robust_data_term_ignores_particles_without_a_partner():
    """10 % of the particles replaced in frame 2 (seed 63001, 160²): the default's robust
    data term (``robust_data=0.3``) cuts the error against the quadratic term
    (``robust_data=None``; measured 0.342 → 0.145 px; the quadratic term makes a ≈ 5-px
    blob of > 0.5 px error around each unpaired particle), and a pair where every particle
    is kept changes by < 5 % (0.0453 → 0.0452)."""
    m = _interior((160, 160), 14)
    for frac, bound in ((10.0, 0.7), (0.0, 1.05)):
        p = _drift_pair(160, 63001, add_remove=frac)
        f0 = ff.estimate(p.im1, p.im2, robust_data=None)
        f = ff.estimate(p.im1, p.im2)
        e0 = np.hypot(f0.u - p.u, f0.v - p.v)[m].mean()
        e = np.hypot(f.u - p.u, f.v - p.v)[m].mean()
        assert e < bound * e0, (frac, e, e0)
        if frac == 0.0:
            assert e > 0.95 * e0, (e, e0)
    assert f.info["options"]["robust_data"] == 0.3 and f0.info["options"]["robust_data"] is None


def test_outlier_weight_marks_particle_sized_misfits_only():
    """An unpaired particle (It without a matching gradient) loses its weight; a region of
    misfit larger than ROBUST_DATA_EXTENT keeps it, and so does a matched pair."""
    from femflow.estimators import coarse_to_fine as ctf

    n = 96
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    rng = np.random.default_rng(4)
    ix, iy = rng.normal(size=(2, n, n))
    it = 0.01 * rng.normal(size=(n, n))
    blob = np.exp(-((xx - 30) ** 2 + (yy - 30) ** 2) / 2.0)  # a particle of 3 px
    it += 3.0 * blob
    wide = (np.abs(xx - 70) < 14) & (np.abs(yy - 60) < 14)  # 28 × 28 px of misfit
    it[wide] += 3.0 * rng.normal(size=wide.sum())
    lin = ctf.Linearisation(Ix=ix, Iy=iy, It=it, valid=np.ones((n, n), bool),
                            u0=np.zeros((n, n)), v0=np.zeros((n, n)), level=0, cutoff=np.pi)
    w = ctf.outlier_weight(lin, ctf.ROBUST_DATA_EPS2)
    assert w.shape == (n, n) and np.all((w > 0) & (w <= 1))
    assert w[30, 30] < 0.2, w[30, 30]
    assert w[wide].min() == 1.0
    far = (np.hypot(xx - 30, yy - 30) > 8) & ~ndimage.binary_dilation(wide, iterations=10)
    assert np.median(w[far]) > 0.95, np.median(w[far])
    # a noisy pair: misfit everywhere (median m ≈ 0.1–0.2 px², as at 20 % image noise) is
    # the pair's typical misfit, not outliers — ε² follows ROBUST_DATA_SCALE × its 10th percentile
    noisy = ctf.Linearisation(Ix=ix, Iy=iy, It=it + 0.6 * rng.normal(size=(n, n)),
                              valid=lin.valid, u0=lin.u0, v0=lin.v0, level=0, cutoff=np.pi)
    misfit, tr, _ = ctf._local_misfit(noisy, noisy.valid, ctf.ROBUST_DATA_WINDOW, np.float32)
    m = misfit / (tr + 0.1 * tr.mean())
    assert np.median(m) > ctf.ROBUST_DATA_EPS2 / 3, np.median(m)  # measured 0.16
    wn = ctf.outlier_weight(noisy, ctf.ROBUST_DATA_EPS2)
    fixed = 1 / (1 + m / ctf.ROBUST_DATA_EPS2) ** 2  # the weight without the scale
    assert np.median(wn[far]) > 0.8 > 0.6 > np.median(fixed[far]), (np.median(wn[far]),
                                                                     np.median(fixed[far]))


def _particle_linearisation(n: int, seed: int, *, gone: float, offset: float,
                            noise: float = 0.0):
    """A linearisation of two particle frames (3-px Gaussian particles): frame 2 has the
    particles ``offset`` px further along x (a field still that far off) and lacks a fraction
    ``gone`` of them (particles without a partner); ``noise`` is the standard deviation of a
    noise added to ``It`` (the particles' peak is 1).
    Returns ``(lin, centres kept, centres gone)``."""
    from femflow.estimators import coarse_to_fine as ctf

    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    pts = rng.uniform(4, n - 4, size=(int(0.02 * n * n), 2))
    lost = rng.random(len(pts)) < gone

    def frame(shift, keep):
        im, gx, gy = (np.zeros((n, n)) for _ in range(3))
        for x, y in pts[keep]:
            dx, dy = xx - x - shift, yy - y
            g = np.exp(-(dx * dx + dy * dy) / 2.0)
            im += g
            gx -= dx * g
            gy -= dy * g
        return im, gx, gy

    a, ax, ay = frame(-offset / 2, np.ones(len(pts), bool))
    b, bx, by = frame(offset / 2, ~lost)
    it = b - a + noise * rng.normal(size=(n, n))
    lin = ctf.Linearisation(Ix=0.5 * (ax + bx), Iy=0.5 * (ay + by), It=it,
                            valid=np.ones((n, n), bool), u0=np.zeros((n, n)),
                            v0=np.zeros((n, n)), level=0, cutoff=np.pi)
    idx = np.clip(np.round(pts).astype(int), 0, n - 1)
    return lin, idx[~lost], idx[lost]


def test_outlier_weight_light_change_flags_what_the_misfit_misses(monkeypatch):
    """A particle without a partner removes light; a field 0.3 px off only moves it.  With the
    light test (ROBUST_LIGHT_SCALE) the unpaired particles (disks of 2 px around their centres)
    keep less than 0.6 of the weight the misfit alone leaves them (measured 0.030 against
    0.067), while the paired ones keep theirs (0.88 / 0.91)."""
    from femflow.estimators import coarse_to_fine as ctf

    n = 128
    lin, kept, gone = _particle_linearisation(n, 7, gone=0.1, offset=0.3, noise=0.01)

    def disks(c):
        hit = np.zeros((n, n), bool)
        hit[c[:, 1], c[:, 0]] = True
        return ndimage.binary_dilation(hit, iterations=2)

    lost, paired = disks(gone), disks(kept) & ~disks(gone)
    w = ctf.outlier_weight(lin, ctf.ROBUST_DATA_EPS2)
    monkeypatch.setattr(ctf, "ROBUST_LIGHT_SCALE", 0.0)
    w0 = ctf.outlier_weight(lin, ctf.ROBUST_DATA_EPS2)
    assert w[lost].mean() < 0.6 * w0[lost].mean(), (w[lost].mean(), w0[lost].mean())
    assert w[paired].mean() > 0.85 and w0[paired].mean() > 0.85, (w[paired].mean(),
                                                                   w0[paired].mean())
    assert np.all(w <= w0 + 1e-12)  # the light test only adds outliers
