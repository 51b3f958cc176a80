"""Synthetic particle images and scalar textures with known motion."""

import math

import numpy as np
import pytest

from femflow.flows import Rotation, Sinusoidal, Uniform
from femflow.imaging.synthetic import (
    SyntheticPair,
    gaussian_patch,
    make_pair,
    render_particles,
    scalar_texture_pair,
)
from femflow.imaging.warp import symmetric_warp, warp


def _moments(im):
    Y, X = np.mgrid[0:im.shape[0], 0:im.shape[1]].astype(float)
    s = im.sum()
    cx, cy = (im * X).sum() / s, (im * Y).sum() / s
    return cx, cy, (im * (X - cx) ** 2).sum() / s, (im * (Y - cy) ** 2).sum() / s


def test_isolated_particle_centroid_within_001_px():
    rng = np.random.default_rng(0)
    px = 15 + rng.random(40)
    py = 14 + rng.random(40)
    err = 0.0
    for x, y in zip(px, py, strict=True):
        for d in (2.0, 3.0):
            cx, cy, _, _ = _moments(render_particles((31, 31), [x], [y], diameter=d))
            err = max(err, abs(cx - x), abs(cy - y))
    assert err < 0.01


@pytest.mark.parametrize("d,rel", [(2.0, 0.02), (2.5, 2e-3), (3.0, 2e-4), (5.0, 1e-4)])
def test_particle_diameter_from_second_moment(d, rel):
    # pixel-integrated Gaussian: variance sigma^2 + 1/12 per axis, d = 4 sigma; below
    # d ~ 2.5 px the unit-spacing sampling aliases the moment by up to ~1.6 %
    for x0, y0 in [(20.3, 19.7), (20.0, 20.5), (19.85, 20.1)]:
        im = render_particles((41, 41), [x0], [y0], diameter=d)
        _, _, mxx, myy = _moments(im)
        assert 4 * math.sqrt(mxx - 1 / 12) == pytest.approx(d, rel=rel)
        assert 4 * math.sqrt(myy - 1 / 12) == pytest.approx(d, rel=rel)


def test_particle_mass_and_peak():
    d, i0 = 4.0, 0.8
    sigma = d / 4
    im = render_particles((31, 31), [15.0], [15.0], diameter=d, intensity=i0, background=0.1)
    assert (im - 0.1).sum() == pytest.approx(i0 * 2 * math.pi * sigma**2, rel=1e-6)
    peak = i0 * 2 * math.pi * sigma**2 * math.erf(0.5 / (math.sqrt(2) * sigma)) ** 2
    assert im.max() - 0.1 == pytest.approx(peak, rel=1e-12)


def test_per_particle_diameters_and_intensities():
    im = render_particles((40, 80), [20.0, 60.0], [20.0, 20.0], diameter=[3.0, 6.0],
                          intensity=[1.0, 0.5])
    _, _, mxx1, _ = _moments(im[:, :40])
    _, _, mxx2, _ = _moments(im[:, 40:])
    assert 4 * math.sqrt(mxx1 - 1 / 12) == pytest.approx(3.0, rel=1e-3)
    assert 4 * math.sqrt(mxx2 - 1 / 12) == pytest.approx(6.0, rel=1e-3)
    assert im[:, 40:].sum() == pytest.approx(0.5 * 2 * math.pi * 1.5**2, rel=1e-5)


def test_particles_outside_contribute_only_their_tails():
    im = render_particles((20, 20), [-1.0], [10.0], diameter=3.0)
    assert im[:, 0].max() > 0.1 and im[:, 4:].max() < 1e-6


def test_render_many_particles_vectorised():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 512, 20000), rng.uniform(0, 512, 20000)
    im = render_particles((512, 512), x, y, diameter=3.0)
    sigma = 0.75
    # particles near the border lose part of their mass; the total stays within that bound
    total = 20000 * 2 * math.pi * sigma**2
    assert 0.99 * total < im.sum() <= total


def test_particle_count_and_density():
    p = make_pair((100, 120), Uniform(0.5, 0.5), n_particles=600, seed=2)
    assert p.meta["n_inside"] == 600
    inside = p.meta["inside1"]
    assert inside.sum() == 600 and p.particles1.shape[0] > 600  # margin seeded too
    q = make_pair((200, 200), Uniform(0.0, 0.0), ppp=0.02, seed=3)
    expected = 0.02 * 200 * 200
    assert abs(q.meta["n_inside"] - expected) < 4 * math.sqrt(expected)
    # the margin has the same density
    m = q.meta["margin"]
    ring = (200 + 2 * m) ** 2 - 200**2
    n_ring = q.particles1.shape[0] - q.meta["n_inside"]
    assert abs(n_ring - 0.02 * ring) < 4 * math.sqrt(0.02 * ring)


def test_truth_and_frame2_positions():
    flow = Rotation(center=(32.0, 30.0), rate=0.05)
    p = make_pair((64, 70), flow, seed=4)
    assert isinstance(p, SyntheticPair)
    y, x = np.mgrid[0:64, 0:70].astype(float)
    du, dv = flow.displacement(x, y)
    np.testing.assert_allclose(p.u, du)
    np.testing.assert_allclose(p.v, dv)
    d = np.column_stack(flow.displacement(p.particles1[:, 0], p.particles1[:, 1]))
    np.testing.assert_allclose(p.particles2, p.particles1 + d)
    # a plain callable works as well
    q = make_pair((64, 70), lambda xx, yy: (0.5 + 0 * xx, -0.25 + 0 * yy), seed=4)
    np.testing.assert_allclose(q.u, 0.5)


def test_uniform_subpixel_shift_is_matched_by_symmetric_warp():
    p = make_pair((96, 96), Uniform(0.4, -0.3), ppp=0.05, diameter=3.0, seed=5)
    w1, w2, valid = symmetric_warp(p.im1, p.im2, p.u, p.v)
    before = np.abs(p.im2 - p.im1)[valid].mean()
    after = np.abs(w2 - w1)[valid].mean()
    assert after < 0.3 * before  # measured 0.23 (d = 3 px, order-2 spline)
    # and frame 2 sampled at x + d with a cubic spline reproduces frame 1
    w, ok = warp(p.im2, p.u, p.v, order=3)
    assert np.abs(w - p.im1)[ok].mean() < 0.25 * before


def test_fixed_seed_reproducible():
    a = make_pair((48, 48), Uniform(1.0, 0.0), noise=5, add_remove=10, seed=7)
    b = make_pair((48, 48), Uniform(1.0, 0.0), noise=5, add_remove=10, seed=7)
    c = make_pair((48, 48), Uniform(1.0, 0.0), noise=5, add_remove=10, seed=8)
    np.testing.assert_array_equal(a.im1, b.im1)
    np.testing.assert_array_equal(a.im2, b.im2)
    assert not np.array_equal(a.im1, c.im1)


def test_noise_level_in_percent_of_peak():
    kw = dict(ppp=0.03, clip=False, seed=9)
    clean = make_pair((128, 128), Uniform(0.3, 0.2), **kw)
    noisy = make_pair((128, 128), Uniform(0.3, 0.2), noise=5.0, **kw)
    peak = 1.0  # background 0 + particle intensity 1 (not the max of overlapping particles)
    assert np.std(noisy.im1 - clean.im1) == pytest.approx(0.05 * peak, rel=0.03)


def test_add_remove_changes_that_many_particles():
    p = make_pair((80, 80), Uniform(0.0, 0.0), ppp=0.04, add_remove=20, clip=False, seed=10)
    n = p.particles1.shape[0]
    k = round(0.2 * n)
    assert (~p.meta["visible2"]).sum() == k and p.meta["added2"].shape == (k, 2)
    # with zero motion the frames differ only through the exchanged particles
    q = make_pair((80, 80), Uniform(0.0, 0.0), ppp=0.04, clip=False, seed=10)
    np.testing.assert_allclose(q.im1, q.im2)
    assert np.abs(p.im2 - p.im1).max() > 0.1


def test_light_sheet_and_out_of_plane_motion():
    p = make_pair((64, 64), Uniform(0.0, 0.0), ppp=0.05, sheet_thickness=4.0,
                  out_of_plane=1.0, clip=False, seed=11)
    z1, z2 = p.meta["z1"], p.meta["z2"]
    np.testing.assert_allclose(z2 - z1, 1.0)
    np.testing.assert_allclose(p.meta["intensities1"], np.exp(-8 * z1**2 / 16.0))
    assert p.meta["intensities1"].max() <= 1.0
    # out-of-plane motion changes particle brightness: frames differ despite zero in-plane motion
    assert np.abs(p.im2 - p.im1).max() > 0.05


def test_illumination_patch_added_to_frame2():
    ill = dict(amplitude=0.3, center=(20.0, 25.0), sigma=8.0)
    a = make_pair((50, 60), Uniform(0.0, 0.0), clip=False, seed=12)
    b = make_pair((50, 60), Uniform(0.0, 0.0), clip=False, illumination=ill, seed=12)
    patch = gaussian_patch((50, 60), **ill)
    np.testing.assert_allclose(b.im2 - a.im2, patch, atol=1e-12)
    np.testing.assert_array_equal(a.im1, b.im1)
    assert patch[25, 20] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="unknown illumination"):
        make_pair((20, 20), Uniform(), illumination=dict(amplitude=1, width=3))


def test_clip_and_diameter_spread():
    p = make_pair((64, 64), Uniform(), ppp=0.2, intensity=1.0, seed=13)
    assert p.im1.max() <= 1.0 and p.im1.min() >= 0.0
    q = make_pair((64, 64), Uniform(), ppp=0.05, diameter=5.0, diameter_std=1.4, seed=13)
    dia = q.meta["diameters"]
    assert dia.mean() == pytest.approx(5.0, abs=0.2) and dia.std() == pytest.approx(1.4, abs=0.2)


def test_scalar_texture_advected_exactly():
    flow = Sinusoidal(amplitude=2.0, wavelength=32.0)
    p = scalar_texture_pair((48, 48), flow, correlation_length=4.0, seed=14)
    assert p.particles1 is None and p.particles2 is None
    assert p.meta["inverse_residual"] < 1e-8
    assert p.im1.min() == pytest.approx(0.0) and p.im1.max() == pytest.approx(1.0)
    w, ok = warp(p.im2, p.u, p.v, order=3)
    before = np.abs(p.im2 - p.im1)[ok].mean()
    assert np.abs(w - p.im1)[ok].mean() < 0.05 * before
    # an integer shift: frame 2 is frame 1 moved by exactly that
    q = scalar_texture_pair((30, 40), Uniform(2.0, 1.0), seed=15)
    np.testing.assert_allclose(q.im2[1:, 2:], q.im1[:-1, :-2], atol=1e-10)


def test_scalar_texture_options():
    a = scalar_texture_pair((32, 32), Uniform(0.5, 0.0), seed=16)
    b = scalar_texture_pair((32, 32), Uniform(0.5, 0.0), seed=16,
                            illumination=dict(amplitude=0.2))
    np.testing.assert_allclose(b.im2 - a.im2, gaussian_patch((32, 32), amplitude=0.2))
    c = scalar_texture_pair((32, 32), Uniform(0.5, 0.0), seed=16, noise=2.0)
    assert 0.0 < np.std(c.im1 - a.im1) < 0.05


def test_bad_inputs():
    with pytest.raises(TypeError, match="displacement"):
        make_pair((20, 20), 3.0)
    with pytest.raises(ValueError, match="ppp"):
        make_pair((20, 20), Uniform(), ppp=-1)
    with pytest.raises(ValueError, match="diameter"):
        render_particles((10, 10), [1.0], [1.0], diameter=0.0)
    with pytest.raises(ValueError, match="same length"):
        render_particles((10, 10), [1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="NaN"):
        make_pair((20, 20), lambda x, y: (np.nan * x, 0 * y))


def test_scalar_texture_correlation_length():
    # Gaussian covariance exp(-r^2 / (2 l^2)): correlation exp(-1/2) at lag l
    p = scalar_texture_pair((192, 192), Uniform(0.0, 0.0), correlation_length=4.0, seed=0)
    t = p.im1 - p.im1.mean()
    c = [(t[:, 4:] * t[:, :-4]).mean() / t.var(), (t[4:] * t[:-4]).mean() / t.var()]
    np.testing.assert_allclose(c, math.exp(-0.5), atol=0.06)  # 256 random modes


def test_chunked_rendering_equals_sum_of_single_particles():
    rng = np.random.default_rng(17)
    n = 300
    x, y = rng.uniform(-5, 69, n), rng.uniform(-5, 69, n)
    d = np.maximum(rng.normal(10.0, 4.0, n), 2.5)  # VSJ case 07: 10 +- 4 px
    im = render_particles((64, 64), x, y, diameter=d, intensity=0.5)
    ref = sum(render_particles((64, 64), [a], [b], diameter=c, intensity=0.5)
              for a, b, c in zip(x, y, d, strict=True))
    # equal up to the stamp truncation (> 5 sigma; a chunk uses the radius of its largest)
    np.testing.assert_allclose(im, ref, rtol=0, atol=1e-5 * im.max())


def test_no_empty_borders_in_frame2_for_rotation_case_a():
    # rotation is area preserving: frame 2 must hold the same density, also at the corners
    p = make_pair((257, 257), Rotation.thesis_case_a(), ppp=0.05, seed=18)
    x2, y2 = p.particles2[:, 0], p.particles2[:, 1]
    corner = (x2 < 40) & (y2 < 40) & (x2 >= -0.5) & (y2 >= -0.5)
    expected = 0.05 * 40.5**2
    assert abs(corner.sum() - expected) < 4 * math.sqrt(expected)
    inside = (x2 >= -0.5) & (x2 < 256.5) & (y2 >= -0.5) & (y2 < 256.5)
    assert abs(inside.sum() - 0.05 * 257**2) < 4 * math.sqrt(0.05 * 257**2)
