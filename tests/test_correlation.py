"""Tests of the cross-correlation PIV baseline (femflow.estimators.correlation).

Ground truth comes from a small private particle-image generator (Gaussian
particles integrated over the pixel area with erf, so sub-pixel positions
are rendered exactly) with fixed seeds; the OpenPIV agreement test uses
OpenPIV's bundled real image pair.
"""

from __future__ import annotations

import contextlib
import io
from importlib import resources

import numpy as np
import pytest
from scipy.special import erf

import femflow as ff
from femflow.estimators import correlation as cc


def _render(shape, px, py, intensity, sigma):
    h, w = shape
    img = np.zeros(shape)
    r = int(np.ceil(3 * sigma)) + 1
    ix, iy = np.floor(px).astype(int), np.floor(py).astype(int)
    s2 = np.sqrt(2.0) * sigma
    for oy in range(-r, r + 2):
        for ox in range(-r, r + 2):
            cx, cy = ix + ox, iy + oy
            ok = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
            ex = erf((cx[ok] + 0.5 - px[ok]) / s2) - erf((cx[ok] - 0.5 - px[ok]) / s2)
            ey = erf((cy[ok] + 0.5 - py[ok]) / s2) - erf((cy[ok] - 0.5 - py[ok]) / s2)
            np.add.at(img, (cy[ok], cx[ok]), 0.25 * intensity[ok] * ex * ey)
    return img


def particle_pair(shape, displacement, *, ppp=0.04, diameter=3.0, seed=0, noise=0.0):
    """Frames of particles at p (frame 1) and p + displacement(p) (frame 2)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    n = int(ppp * (h + 40) * (w + 40))
    x = rng.uniform(-20, w + 20, n)
    y = rng.uniform(-20, h + 20, n)
    amp = rng.uniform(0.5, 1.0, n)
    dx, dy = displacement(x, y)
    sigma = diameter / 4.0
    a = _render(shape, x, y, amp, sigma)
    b = _render(shape, x + dx, y + dy, amp, sigma)
    if noise:
        a = a + noise * rng.standard_normal(shape)
        b = b + noise * rng.standard_normal(shape)
    return a, b


def uniform(dx, dy):
    return lambda x, y: (np.full_like(x, dx), np.full_like(y, dy))


def test_sign_convention_with_rolled_image():
    """im2 = im1 moved 3 px right, 2 px down -> u = +3, v = +2 (y down)."""
    a, _ = particle_pair((128, 128), uniform(0, 0), seed=3)
    b = np.roll(a, (2, 3), axis=(0, 1))
    interior = (slice(1, -1), slice(1, -1))  # edge windows see the wrapped border
    single = ff.estimate(a, b, method="cross-correlation", window_sizes=(32,))
    vec = single.info["vectors"]
    # one pass: the integer peak is right; loss of pairs at the window edges biases the fit
    assert np.array_equal(np.rint(vec["u"][interior]), np.full((5, 5), 3.0))
    assert np.array_equal(np.rint(vec["v"][interior]), np.full((5, 5), 2.0))
    multi = ff.estimate(a, b, method="cross-correlation", window_sizes=(32, 32, 16))
    vec = multi.info["vectors"]
    interior = (slice(3, -3), slice(3, -3))  # 16-px windows: ~10 particles, random error ~0.01
    for comp, val in (("u", 3.0), ("v", 2.0)):
        err = np.abs(vec[comp][interior] - val)
        assert np.median(err) < 0.01 and err.max() < 0.08, (comp, np.median(err), err.max())
    assert multi.u.shape == a.shape and np.isfinite(multi.u).all()


@pytest.mark.parametrize("shift", [(4.0, -3.0), (0.3, 0.8), (-2.45, 1.2), (5.5, -0.5)])
def test_uniform_shift_gaussian_bias(shift):
    """Integer and sub-pixel shifts: multi-pass Gaussian fit bias < 0.02 px (ppp 0.04, d = 3)."""
    a, b = particle_pair((192, 192), uniform(*shift), seed=11)
    flow = ff.estimate(a, b, method="cross-correlation", window_sizes=(64, 32, 16))
    vec = flow.info["vectors"]
    assert abs(np.mean(vec["u"]) - shift[0]) < 0.02
    assert abs(np.mean(vec["v"]) - shift[1]) < 0.02
    assert np.sqrt(np.mean((vec["u"] - shift[0]) ** 2)) < 0.1
    assert vec["valid"].mean() > 0.95
    # the dense field on the frame-1 grid carries the same displacement
    assert abs(np.median(flow.u) - shift[0]) < 0.02 and abs(np.median(flow.v) - shift[1]) < 0.02


def test_peak_fits_on_exact_gaussian_peak():
    """A sampled Gaussian correlation peak: the Gaussian fit is exact, the others are biased."""
    n = 16
    yy, xx = np.mgrid[0:n, 0:n] - n // 2
    true = np.array([[0.31, -0.27], [1.45, 2.2], [-3.1, 0.05]])  # (dy, dx) per map
    corr = np.stack([np.exp(-((yy - dy) ** 2 + (xx - dx) ** 2) / 2.0) for dy, dx in true])
    for fit, tol in (("gaussian", 1e-9), ("parabolic", 0.1), ("centroid", 0.25)):
        dy, dx, s2n, peak = cc.find_peaks(corr, peak_fit=fit)
        err = np.abs(np.column_stack([dy, dx]) - true).max()
        assert err < tol, (fit, err)
        if fit != "gaussian":
            assert err > 1e-3, "the three-point fits must differ from the exact Gaussian one"
    # s2n of a single Gaussian peak is huge (second peak ~ tail), peak height ≤ 1
    assert np.all(s2n > 5) and np.all(peak <= 1.0)


def test_peak_to_peak_ratio_of_two_peaks():
    corr = np.zeros((1, 16, 16))
    corr[0, 8, 8] = 0.9
    corr[0, 3, 12] = 0.3
    _, _, s2n, _ = cc.find_peaks(corr, s2n_method="peak2peak")
    assert s2n[0] == pytest.approx(3.0)


def test_normalised_correlation_is_a_coefficient():
    rng = np.random.default_rng(0)
    a = rng.random((5, 32, 32))
    corr, textured = cc.correlate_windows(a, a)
    assert textured.all()
    assert np.allclose(corr[:, 16, 16], 1.0) and corr.max() <= 1.0 + 1e-6  # float32 FFT
    corr2, _ = cc.correlate_windows(a, 3.0 * a + 7.0)  # invariant to gain and offset
    assert np.allclose(corr, corr2, atol=1e-6)


def test_multipass_deformation_beats_single_pass_on_rotation():
    """Solid-body rotation (max 5.7 px): 64→32→16 with deformation beats single passes."""
    rot = ff.flows.Rotation(center=(95.5, 95.5), rate=0.06)
    a, b = particle_pair((192, 192), rot.displacement, seed=5)
    ut, vt = rot.displacement_field((192, 192))
    inner = np.zeros((192, 192), bool)
    inner[24:-24, 24:-24] = True
    err = {}
    for key, kw in {"single32": dict(window_sizes=(32,)),
                    "offset": dict(window_sizes=(64, 32, 16), deformation=False),
                    "deform": dict(window_sizes=(64, 32, 16), deformation=True)}.items():
        flow = ff.estimate(a, b, method="cross-correlation", **kw)
        err[key] = ff.metrics.summary(flow.u, flow.v, ut, vt, mask=inner)["rms"]
    assert err["deform"] < 0.5 * err["single32"], err
    assert err["deform"] < err["offset"], err
    assert err["deform"] < 0.15, err


def test_normalised_median_test_finds_and_replaces_planted_outliers():
    yy, xx = np.mgrid[0:20, 0:24].astype(float)
    u = 0.08 * xx - 0.05 * yy + 0.05 * np.sin(0.5 * yy)  # gradients ≤ 0.1 px per vector
    v = 2.0 + 0.06 * yy
    rng = np.random.default_rng(1)
    planted = np.zeros(u.shape, bool)
    idx = rng.choice(u.size, 12, replace=False)
    planted.flat[idx] = True
    uo, vo = u.copy(), v.copy()
    uo[planted] += rng.choice([-1, 1], 12) * rng.uniform(3, 6, 12)
    vo[planted] -= rng.uniform(2, 5, 12)
    found = cc.normalized_median_test(uo, vo, threshold=2.0, epsilon=0.1)
    assert np.array_equal(found, planted)
    ur, vr = cc.replace_outliers(uo, vo, found)
    assert np.abs(ur - u)[planted].max() < 0.5 and np.abs(vr - v)[planted].max() < 0.5
    assert np.array_equal(ur[~planted], u[~planted])


def test_estimator_flags_and_replaces_outlier_windows():
    """Windows of pure noise in frame 2 give outliers that the median test replaces."""
    a, b = particle_pair((192, 192), uniform(3.2, -1.4), seed=7)
    rng = np.random.default_rng(2)
    b = b.copy()
    b[64:96, 96:128] = rng.random((32, 32)) * b.max()  # destroyed patch
    flow = ff.estimate(a, b, method="cross-correlation", window_sizes=(32,), overlaps=(16,))
    vec = flow.info["vectors"]
    assert flow.info["passes"][-1]["n_outliers"] >= 1
    assert not vec["valid"].all()
    assert np.abs(vec["u"] - 3.2).max() < 0.3 and np.abs(vec["v"] + 1.4).max() < 0.3


def test_non_power_of_two_windows_work():
    a, b = particle_pair((150, 170), uniform(1.7, -2.3), seed=9)
    flow = ff.estimate(a, b, method="cross-correlation", window_sizes=(48, 24), overlaps=(24, 12))
    vec = flow.info["vectors"]
    assert abs(vec["u"].mean() - 1.7) < 0.03 and abs(vec["v"].mean() + 2.3) < 0.03


def test_masked_region_gives_flagged_vectors_not_nan():
    a, b = particle_pair((128, 128), uniform(2.0, 1.0), seed=4)
    mask = np.ones(a.shape, bool)
    mask[:, :48] = False
    a[:, :48] = 0.0  # e.g. a solid body with no particles
    b[:, :48] = 0.0
    flow = ff.estimate(a, b, method="cross-correlation", mask=mask, window_sizes=(32, 16))
    vec = flow.info["vectors"]
    assert vec["masked"].any() and not vec["valid"][vec["masked"]].any()
    assert np.isfinite(flow.u).all() and np.isfinite(flow.v).all()
    fluid = (vec["x"] > 60) & vec["valid"]
    assert np.median(np.abs(vec["u"][fluid] - 2.0)) < 0.03
    assert np.abs(vec["u"][fluid] - 2.0).max() < 0.25


def test_untextured_region_is_flagged_with_warning():
    a, b = particle_pair((128, 128), uniform(1.0, 1.0), seed=6)
    a[:64, :64] = 0.0
    b[:64, :64] = 0.0
    with pytest.warns(RuntimeWarning, match="without texture"):
        flow = ff.estimate(a, b, method="cross-correlation", window_sizes=(32,), overlaps=(0,))
    vec = flow.info["vectors"]
    assert not vec["valid"][:2, :2].any() and vec["valid"][2:, 2:].all()
    assert np.isfinite(flow.u).all()


def test_no_valid_window_raises():
    a = np.zeros((64, 64))
    b = np.zeros((64, 64))
    a[0, 0] = b[0, 0] = 1.0  # only one window has texture … with a 32-px grid none is valid
    a[40:, :] = 0.0
    mask = np.zeros((64, 64), bool)
    mask[:8, :8] = True
    with pytest.raises(ValueError, match="no valid vector"):
        ff.estimate(a, b, method="cross-correlation", mask=mask, window_sizes=(32,))


@pytest.mark.parametrize("kw, exc, text", [
    (dict(window_sizes=(128,)), ValueError, "larger than the image"),
    (dict(window_sizes=(32,), overlaps=(32,)), ValueError, "overlap"),
    (dict(window_sizes=(32, 16), overlaps=(16, 8, 4)), ValueError, "one entry per window"),
    (dict(window_sizes=(2,)), ValueError, "too small"),
    (dict(window_sizes=(32.5,)), TypeError, "integers"),
    (dict(peak_fit="quadratic"), ValueError, "peak_fit"),
    (dict(s2n_method="snr"), ValueError, "s2n_method"),
    (dict(window_sizes=()), ValueError, "empty"),
])
def test_bad_options_are_refused(kw, exc, text):
    a, b = particle_pair((64, 96), uniform(1, 1), seed=1)
    with pytest.raises(exc, match=text):
        ff.estimate(a, b, method="cross-correlation", **kw)


def test_empty_and_constant_images_are_refused():
    with pytest.raises(ValueError):
        ff.estimate(np.zeros((64, 64)), np.zeros((64, 64)), method="cross-correlation")
    with pytest.raises(ValueError):
        ff.estimate(np.zeros((0, 64)), np.zeros((0, 64)), method="cross-correlation")


def test_agreement_with_openpiv_on_bundled_pair():
    """OpenPIV windef with identical settings on its test1 pair: within the docs' figures.

    docs/correlation.md reports a median of 0.011 px and a 95th percentile
    of 0.040 px endpoint difference on this pair (64→32→16, 50 %); the
    bounds here are 2x those figures.
    """
    pytest.importorskip("openpiv", reason="OpenPIV is the peer tool of this test")
    from openpiv import windef
    from openpiv.settings import PIVSettings

    folder = resources.files("openpiv") / "data" / "test1"
    a = ff.imaging.read_image(folder / "exp1_001_a.bmp", as_gray=True)
    b = ff.imaging.read_image(folder / "exp1_001_b.bmp", as_gray=True)
    s = PIVSettings()
    s.windowsizes, s.overlap, s.num_iterations = (64, 32, 16), (32, 16, 8), 3
    s.normalized_correlation, s.sig2noise_method, s.sig2noise_validate = True, "peak2peak", False
    s.median_normalized, s.median_threshold, s.std_threshold = True, 2.0, 1e9
    s.min_max_u_disp = s.min_max_v_disp = (-1e9, 1e9)
    with contextlib.redirect_stdout(io.StringIO()):
        _, _, uo, vo, _ = windef.simple_multipass(a, b, s)
    vo = -vo  # OpenPIV returns v with y up; femflow's y points down
    flow = ff.estimate(a, b, method="cross-correlation", window_sizes=(64, 32, 16), center=False,
                       median_epsilon=0.2)
    vec = flow.info["vectors"]
    assert vec["u"].shape == uo.shape
    d = np.hypot(vec["u"] - uo, vec["v"] - vo)  # same windows, index by index
    assert np.median(d) < 0.022 and np.percentile(d, 95) < 0.08, (np.median(d),
                                                                  np.percentile(d, 95))
