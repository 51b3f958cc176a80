"""Baselines: nearest neighbour, relaxation (NRX), trackpy wrapper."""

import numpy as np
import pytest

import femflow as ff
from femflow.ptv import synthetic as s


@pytest.fixture(scope="module")
def jet3d():
    ps = s.jet_shear_3d(n_frames=2, n_particles=800, size=160)
    return ps.pair(0, 1)


def test_nearest_neighbour_small_shift_is_exact():
    p = np.random.default_rng(0).uniform(0, 100, (300, 2))
    m = ff.ptv.nearest_neighbour(p, p + 0.01)
    np.testing.assert_array_equal(m.target, np.arange(300))
    np.testing.assert_allclose(m.displacement, 0.01)


def test_nearest_neighbour_cutoff_and_uniqueness():
    p1 = np.array([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0]])
    p2 = np.array([[0.05, 0.0]])
    m = ff.ptv.nearest_neighbour(p1, p2, max_distance=1.0, unique=True)
    np.testing.assert_array_equal(m.target, [0, -1, -1])


def test_relaxation_on_3d_jet(jet3d):
    p1, p2, truth = jet3d
    sc = ff.ptv.scores(ff.ptv.relaxation(p1, p2, max_displacement=8.0).target, truth)
    nn = ff.ptv.scores(ff.ptv.nearest_neighbour(p1, p2).target, truth)
    assert sc["reliability"] > 0.99 and sc["yield"] > 0.95
    assert sc["reliability"] > nn["reliability"]


def test_relaxation_refuses_oversized_problems():
    p = np.random.default_rng(1).uniform(0, 50, (500, 2))
    with pytest.raises(ValueError, match="max_pairs"):
        ff.ptv.relaxation(p, p + 0.5, max_displacement=20.0, max_pairs=10_000)


def test_trackpy_link_on_3d_jet(jet3d):
    p1, p2, truth = jet3d
    m = ff.ptv.trackpy_link(p1, p2, search_range=8.0)
    sc = ff.ptv.scores(m.target, truth)
    assert sc["yield"] > 0.95 and m.info["method"] == "trackpy"


def test_scores_definitions():
    sc = ff.ptv.scores(np.array([0, 1, -1, 2]), np.array([0, 2, 1, -1]))
    assert sc["n_correct"] == 1 and sc["n_true"] == 3 and sc["n_reported"] == 3
    assert np.isclose(sc["yield"], 1 / 3) and np.isclose(sc["reliability"], 1 / 3)
