"""Filters: derivative-of-Gaussian gradients, border rules (thesis §4.1.4), scale space."""

import math

import numpy as np
import pytest

from femflow.imaging import filters
from femflow.imaging.filters import (
    derivative_taps,
    gradient,
    prefilter,
    prefilter_taps,
    scale_space_cutoffs,
    sigma_for_cutoff,
    smooth,
)


def _grid(H=37, W=45):
    y, x = np.mgrid[0:H, 0:W].astype(float)
    return x, y


def test_derivative_taps_are_five_antisymmetric_and_normalised():
    d = derivative_taps()
    j = np.arange(-2, 3)
    assert d.size == 5
    np.testing.assert_allclose(d, -d[::-1], atol=0)
    assert np.sum(j * d) == pytest.approx(1.0, abs=1e-15)


def test_gradient_of_linear_ramp_exact_everywhere_including_borders():
    x, y = _grid()
    ix, iy = gradient(0.3 * x - 0.7 * y + 2.0)
    np.testing.assert_allclose(ix, 0.3, atol=1e-13)
    np.testing.assert_allclose(iy, -0.7, atol=1e-13)


def test_gradient_axes_follow_image_convention():
    x, y = _grid()
    ix, iy = gradient(x)  # x = column index
    np.testing.assert_allclose(ix, 1.0, atol=1e-13)
    np.testing.assert_allclose(iy, 0.0, atol=1e-13)
    ix, iy = gradient(y)  # y = row index, pointing down
    np.testing.assert_allclose(iy, 1.0, atol=1e-13)


def test_derivative_of_constant_is_zero_at_borders():
    ix, iy = gradient(np.full((9, 11), 0.37))
    assert np.abs(ix).max() < 1e-15 and np.abs(iy).max() < 1e-15


def test_derivative_border_is_point_reflection_through_edge_pixel():
    rng = np.random.default_rng(3)
    im = rng.random((12, 20))
    # extend by the rule "reflect and invert": I(-k) = 2 I(0) - I(k)
    ext = np.concatenate([2 * im[:, :1] - im[:, :0:-1], im], axis=1)
    ix_ext, _ = gradient(ext)
    ix, _ = gradient(im)
    np.testing.assert_allclose(ix, ix_ext[:, im.shape[1] - 1:], atol=1e-13)


def test_smoothing_preserves_constants_and_mirrors_at_edge_pixel():
    np.testing.assert_allclose(smooth(np.full((10, 13), 0.6), 1.5), 0.6, atol=1e-14)
    np.testing.assert_allclose(prefilter(np.full((10, 13), 0.6), math.pi / 2), 0.6, atol=1e-14)
    rng = np.random.default_rng(4)
    im = rng.random((15, 30))
    # mirror at the edge pixel (edge not duplicated): ... c b | a b c ...
    ext = np.concatenate([im[:, :0:-1], im], axis=1)
    np.testing.assert_allclose(smooth(im, 1.0), smooth(ext, 1.0)[:, im.shape[1] - 1:],
                               atol=1e-12)
    np.testing.assert_allclose(prefilter(im, 0.6 * math.pi),
                               prefilter(ext, 0.6 * math.pi)[:, im.shape[1] - 1:], atol=1e-12)


def test_derivative_filter_accurate_at_low_frequency():
    x, _ = _grid(8, 200)
    for k, tol in [(0.1, 0.005), (0.2, 0.02)]:
        ix, _ = gradient(np.sin(k * x))
        ref = k * np.cos(k * x)
        assert np.abs(ix - ref)[:, 5:-5].max() < tol * k


def test_scale_space_cutoffs():
    np.testing.assert_allclose(scale_space_cutoffs(5) / math.pi, [0.5, 0.625, 0.75, 0.875, 1.0])
    c9 = scale_space_cutoffs()
    assert c9.size == 9
    np.testing.assert_allclose(np.diff(c9), math.pi / 16)
    assert c9[0] == pytest.approx(math.pi / 2) and c9[-1] == pytest.approx(math.pi)
    np.testing.assert_allclose(scale_space_cutoffs(1), [math.pi])
    with pytest.raises(ValueError, match="positive integer"):
        scale_space_cutoffs(0)


@pytest.mark.parametrize("frac", [0.5, 0.625, 0.75, 0.875])
def test_prefilter_response_is_one_half_at_cutoff(frac):
    c = frac * math.pi
    x, _ = _grid(6, 256)
    out = prefilter(np.cos(c * x), c)
    amp = np.abs(out[:, 40:-40]).max()
    assert amp == pytest.approx(0.5, abs=0.012)
    # and passes low frequencies almost unchanged
    low = prefilter(np.cos(0.1 * x), c)
    np.testing.assert_allclose(low[:, 20:-20], np.cos(0.1 * x)[:, 20:-20], atol=0.01)


def test_prefilter_at_pi_is_a_copy_and_sigma_mapping():
    im = np.random.default_rng(0).random((8, 9))
    out = prefilter(im, math.pi)
    np.testing.assert_array_equal(out, im)
    assert out is not im
    assert sigma_for_cutoff(math.pi / 2) == pytest.approx(math.sqrt(2 * math.log(2)) * 2 / math.pi)
    assert sigma_for_cutoff(4.0) == 0.0
    assert prefilter_taps(math.pi).tolist() == [1.0]
    assert prefilter_taps(0.6 * math.pi).sum() == pytest.approx(1.0)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="RGB"):
        gradient(np.zeros((5, 5, 3)))
    with pytest.raises(ValueError, match="sigma"):
        smooth(np.zeros((5, 5)), -1.0)
    with pytest.raises(ValueError, match="cutoff"):
        prefilter(np.zeros((5, 5)), 0.0)
    with pytest.raises(ValueError, match="at least"):
        filters.gradient(np.zeros((2, 9)))
