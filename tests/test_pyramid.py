"""Pyramid geometry (thesis §4.1.3): [1/8 3/8 3/8 1/8] reduction, x_f = 2 x_c + 0.5."""

import numpy as np
import pytest

from femflow.imaging.pyramid import (
    MIN_COARSE_SIZE,
    build_pyramid,
    levels_for,
    prolong,
    prolong_flow,
    reduce,
)


@pytest.mark.parametrize("shape", [(32, 48), (33, 47), (64, 64)])
def test_reduce_shape(shape):
    assert reduce(np.zeros(shape)).shape == (shape[0] // 2, shape[1] // 2)


@pytest.mark.parametrize("shape", [(30, 40), (31, 41)])
def test_reduce_of_linear_ramp_sits_at_2i_plus_half(shape):
    y, x = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    cx = reduce(x)
    cy = reduce(y)
    j = 2 * np.arange(cx.shape[1]) + 0.5
    i = 2 * np.arange(cx.shape[0]) + 0.5
    # exact wherever the 4-tap mask lies inside the image (all but the first/last sample)
    np.testing.assert_allclose(cx[:, 1:-1], np.broadcast_to(j[1:-1], cx[:, 1:-1].shape),
                               atol=1e-12)
    np.testing.assert_allclose(cy[1:-1, :], np.broadcast_to(i[1:-1, None], cy[1:-1].shape),
                               atol=1e-12)
    # mirrored borders: first sample (f[1] + 3 f[0] + 3 f[1] + f[2]) / 8 = 0.75
    np.testing.assert_allclose(cx[:, 0], 0.75, atol=1e-12)


def test_reduce_mask_weights_and_constants():
    f = np.zeros((16, 16))
    f[:, 8] = 1.0  # a delta column at x = 8 lands in coarse columns 3 and 4 with 1/8 and 3/8
    c = reduce(f)
    np.testing.assert_allclose(c[4, 3:5], [1 / 8, 3 / 8])
    assert c[4].sum() == pytest.approx(0.5)  # decimation by 2 keeps the mean
    np.testing.assert_allclose(reduce(np.full((20, 22), 0.4)), 0.4, atol=1e-15)


def test_build_pyramid_levels():
    im = np.random.default_rng(0).random((64, 80))
    pyr = build_pyramid(im, 4)
    assert [p.shape for p in pyr] == [(64, 80), (32, 40), (16, 20), (8, 10)]
    one = build_pyramid(im, 1)
    assert len(one) == 1
    np.testing.assert_array_equal(one[0], im)
    with pytest.raises(ValueError, match="too many"):
        build_pyramid(im, 7)
    with pytest.raises(ValueError, match="positive integer"):
        build_pyramid(im, 0)


def test_prolong_inverts_the_geometry_of_reduce():
    # coarse ramp x_c prolonged: (x_f - 0.5) / 2 in the interior, constant at the borders
    xc = np.tile(np.arange(10.0), (6, 1))
    xf = prolong(xc, (12, 20))
    ref = (np.arange(20) - 0.5) / 2
    np.testing.assert_allclose(xf[:, 1:-1], np.broadcast_to(ref[1:-1], (12, 18)), atol=1e-12)
    assert xf[0, 0] == 0.0 and xf[0, -1] == 9.0  # constant extrapolation
    # reduce then prolong returns a linear ramp exactly away from the borders
    y, x = np.mgrid[0:40, 0:48].astype(float)
    f = 0.2 * x - 0.1 * y
    back = prolong(reduce(f), f.shape)
    np.testing.assert_allclose(back[3:-3, 3:-3], f[3:-3, 3:-3], atol=1e-12)


def test_prolong_of_reduce_second_order_for_smooth_fields():
    errs, hs = [], []
    y, x = np.mgrid[0:128, 0:128].astype(float)
    for wavelength in [16.0, 32.0, 64.0]:
        k = 2 * np.pi / wavelength
        f = np.sin(k * x) * np.cos(k * y)
        e = np.abs(prolong(reduce(f), f.shape) - f)[8:-8, 8:-8].max()
        errs.append(e)
        hs.append(1.0 / wavelength)  # pixel size relative to the feature size
    rate = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert 1.8 < rate < 2.3
    assert errs[-1] < 0.02


def test_prolong_flow_doubles_displacements():
    u, v = prolong_flow(np.full((8, 9), 1.25), np.full((8, 9), -0.5), (16, 18))
    np.testing.assert_allclose(u, 2.5)
    np.testing.assert_allclose(v, -1.0)


def test_levels_for_rule_and_cap():
    assert levels_for((512, 512), 0.5) == 1
    assert levels_for((512, 512), 1.0) == 1
    assert levels_for((512, 512), 1.5) == 2
    assert levels_for((512, 512), 14.0) == 5  # 14 / 2**4 < 1
    assert levels_for((512, 512), 16.0) == 5
    assert levels_for((512, 512), 16.5) == 6
    # cap: the coarsest level keeps >= 16 px per side
    assert levels_for((64, 100), 1000.0) == 3
    assert levels_for((31, 500), 1000.0) == 1
    for shape in [(100, 77), (257, 257), (400, 800)]:
        L = levels_for(shape, 1e6)
        assert min(shape) // 2 ** (L - 1) >= MIN_COARSE_SIZE
        assert min(shape) // 2 ** L < MIN_COARSE_SIZE
    with pytest.raises(ValueError):
        levels_for((64, 64), -1.0)


def test_reduce_refuses_tiny_images():
    with pytest.raises(ValueError, match="at least 4"):
        reduce(np.zeros((3, 10)))
