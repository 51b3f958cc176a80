"""Warping (thesis §4.1.2-4.1.3): spline sampling, Ω₀ mask, symmetric warping."""

import numpy as np
import pytest
from scipy import ndimage

from femflow.imaging.warp import symmetric_warp, warp


def _smooth_image(H=40, W=50):
    y, x = np.mgrid[0:H, 0:W].astype(float)
    return np.sin(0.3 * x) * np.cos(0.2 * y) + 0.1 * x


def test_zero_warp_is_identity():
    im = np.random.default_rng(0).random((20, 25))
    out, valid = warp(im, 0.0, 0.0)
    np.testing.assert_allclose(out, im, atol=1e-12)
    assert valid.all()


def test_integer_shift_matches_roll_and_marks_omega0():
    im = np.random.default_rng(1).random((20, 25))
    out, valid = warp(im, 2.0, -1.0)  # sample at (r - 1, c + 2)
    np.testing.assert_allclose(out[1:, :-2], im[:-1, 2:], atol=1e-12)
    assert not valid[:, -2:].any() and not valid[0].any()
    assert valid[1:, :-2].all()


def test_sign_convention_sample_at_x_plus_d():
    y, x = np.mgrid[0:10, 0:12].astype(float)
    out, _ = warp(x + 100 * y, 0.25, 0.5, order=1)
    np.testing.assert_allclose(out[:-1, :-1], (x + 0.25 + 100 * (y + 0.5))[:-1, :-1], atol=1e-9)


@pytest.mark.parametrize("order,tol", [(1, 2e-2), (2, 5e-3), (3, 2e-3)])
def test_subpixel_accuracy_improves_with_order(order, tol):
    im = _smooth_image()
    y, x = np.mgrid[0:40, 0:50].astype(float)
    dx, dy = 0.37, -0.61
    ref = np.sin(0.3 * (x + dx)) * np.cos(0.2 * (y + dy)) + 0.1 * (x + dx)
    out, valid = warp(im, dx, dy, order=order)
    inner = np.zeros_like(valid)
    inner[4:-4, 4:-4] = True
    assert np.abs(out - ref)[valid & inner].max() < tol


def test_field_displacements_and_valid_mask():
    im = _smooth_image()
    dx = np.zeros(im.shape)
    dx[:, -1] = 0.5  # the last column samples outside
    dx[:, 0] = -0.5
    out, valid = warp(im, dx, 0.0)
    assert not valid[:, 0].any() and not valid[:, -1].any() and valid[:, 1:-1].all()


def test_symmetric_warp_meets_in_the_middle():
    y, x = np.mgrid[0:30, 0:40].astype(float)

    def f(xx, yy):
        return np.sin(0.25 * xx) + np.cos(0.15 * yy)

    u, v = 1.2, -0.8
    im1 = f(x, y)
    im2 = f(x - u, y - v)  # im2(x + u) = im1(x)
    w1, w2, valid = symmetric_warp(im1, im2, u, v, order=3)
    inner = np.zeros_like(valid)
    inner[4:-4, 4:-4] = True
    assert np.abs(w1 - w2)[valid & inner].max() < 2e-3
    np.testing.assert_allclose(w1[inner & valid], f(x - u / 2, y - v / 2)[inner & valid],
                               atol=2e-3)
    _, ok1 = warp(im1, -u / 2, -v / 2)
    _, ok2 = warp(im2, u / 2, v / 2)
    np.testing.assert_array_equal(valid, ok1 & ok2)


def test_bad_inputs():
    im = np.zeros((10, 10))
    with pytest.raises(ValueError, match="image shape"):
        warp(im, np.zeros((5, 5)), 0.0)
    with pytest.raises(ValueError, match="order"):
        warp(im, 0.0, 0.0, order=7)
    with pytest.raises(ValueError, match="NaN"):
        warp(im, np.full((10, 10), np.nan), 0.0)
    with pytest.raises(ValueError, match="differ in shape"):
        symmetric_warp(im, np.zeros((10, 11)), 0.0, 0.0)


def test_spline_warper_margin_is_an_offset_and_keeps_the_inner_valid_mask():
    from femflow.imaging.warp import SplineWarper

    rng = np.random.default_rng(3)
    big = rng.random((40, 44))
    m = 6
    dx = rng.uniform(-3, 3, (28, 32))
    dy = rng.uniform(-3, 3, (28, 32))
    (a,), ok = SplineWarper([big], order=3, margin=m).warp(dx, dy)
    rows, cols = np.mgrid[0:28, 0:32].astype(float)
    ref = ndimage.map_coordinates(ndimage.spline_filter(big, order=3, mode="nearest"),
                                  [rows + dy + m, cols + dx + m], order=3, mode="nearest",
                                  prefilter=False)
    np.testing.assert_allclose(a, ref, atol=1e-12)
    x, y = cols + dx, rows + dy
    np.testing.assert_array_equal(ok, (x >= 0) & (x <= 31) & (y >= 0) & (y <= 27))
    with pytest.raises(ValueError, match="margin"):
        SplineWarper([big], margin=20)
