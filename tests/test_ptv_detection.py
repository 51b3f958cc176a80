"""Particle detection: sub-pixel accuracy on isolated particles, both methods, bad input."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from femflow.imaging.synthetic import render_particles
from femflow.ptv import detect
from femflow.ptv.detection import gaussian_mask


def _grid_particles(seed=1, size=128, pitch=12.0):
    rng = np.random.default_rng(seed)
    g = np.arange(10, size - 10, pitch)
    X, Y = np.meshgrid(g, g)
    x = X.ravel() + rng.uniform(-0.5, 0.5, X.size)
    y = Y.ravel() + rng.uniform(-0.5, 0.5, X.size)
    return x, y


@pytest.mark.parametrize("method,mask_size,limit", [("mask-correlation", 5, 0.1),
                                                    ("mask-correlation", 3, 0.1),
                                                    ("region-growing", 5, 0.1)])
def test_isolated_3px_particles_rms_below_0p1(method, mask_size, limit):
    x, y = _grid_particles()
    im = render_particles((128, 128), x, y, diameter=3.0, intensity=1.0)
    pts = detect(im, method=method, mask_size=mask_size)
    assert len(pts) == x.size
    d, _ = cKDTree(np.c_[x, y]).query(pts)
    rms = float(np.sqrt(np.mean(d**2)))
    assert rms < limit


def test_mask_correlation_is_subpixel_accurate_with_noise():
    x, y = _grid_particles(seed=2)
    rng = np.random.default_rng(3)
    im = render_particles((128, 128), x, y, diameter=3.0, intensity=0.8, background=0.1)
    im = im + rng.normal(0, 0.01, im.shape)
    pts = detect(im, method="mask-correlation")
    d, _ = cKDTree(np.c_[x, y]).query(pts)
    assert len(pts) == x.size
    assert np.sqrt(np.mean(d**2)) < 0.1


def test_convention_x_is_column():
    im = render_particles((40, 60), [45.3], [12.7], diameter=3.0)
    p = detect(im)
    assert p.shape == (1, 2)
    np.testing.assert_allclose(p[0], [45.3, 12.7], atol=0.05)


def test_region_growing_splits_touching_particles():
    im = render_particles((40, 40), [18.0, 22.5], [20.0, 20.0], diameter=3.0)
    p = detect(im, method="region-growing", threshold=0.05)
    assert len(p) == 2


def test_mask_is_normalised():
    m = gaussian_mask(5, diameter=3.0)
    assert m.shape == (5, 5) and np.isclose(m.sum(), 1.0)
    with pytest.raises(ValueError, match="mask_size"):
        gaussian_mask(4)


def test_bad_input():
    with pytest.raises(ValueError, match="unknown detection method"):
        detect(np.random.default_rng(0).random((20, 20)), method="blob")
    with pytest.raises(ValueError, match="constant"):
        detect(np.zeros((20, 20)))
    with pytest.raises(ValueError, match="2-D"):
        detect(np.zeros((3, 20, 20)))
