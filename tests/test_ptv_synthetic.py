"""Ground-truth particle sets: sizes, speeds, identities, incompressibility."""

import numpy as np
import pytest

from femflow.ptv import synthetic as s


def test_jet_2d_matches_the_vsj301_analogue():
    ps = s.impinging_jet_2d(n_frames=3)
    n = [len(f) for f in ps.frames]
    assert all(3900 < k < 4400 for k in n)
    p1, p2, t = ps.pair(0, 1)
    ok = t >= 0
    assert 0.95 < ok.mean() < 0.995          # a few % leave the light sheet
    speed = np.linalg.norm(p2[t[ok]] - p1[ok], axis=1)
    assert 9.0 < speed.max() <= 10.6


def test_jet_shear_3d_counts_and_speed():
    ps = s.jet_shear_3d(n_frames=2)
    assert 3300 < len(ps.frames[0]) < 3700
    p1, p2, t = ps.pair(0, 1)
    ok = t >= 0
    speed = np.linalg.norm(p2[t[ok]] - p1[ok], axis=1)
    assert 5.0 < speed.max() <= 6.05


@pytest.mark.parametrize("maker,d", [(s.impinging_jet_2d, 2), (s.jet_shear_3d, 3)])
def test_fields_are_divergence_free(maker, d):
    ps = maker(n_frames=2, n_particles=200)
    rng = np.random.default_rng(0)
    p = 40 + 150 * rng.random((50, d))
    h = 1e-4
    div = np.zeros(50)
    for c in range(d):
        e = np.zeros(d)
        e[c] = h
        div += (ps.velocity(p + e)[:, c] - ps.velocity(p - e)[:, c]) / (2 * h)
    assert np.abs(div).max() < 1e-6


def test_true_targets_and_removal():
    t = s.true_targets(np.array([5, 7, 9]), np.array([9, 1, 5]))
    np.testing.assert_array_equal(t, [2, -1, 0])
    rng = np.random.default_rng(0)
    p = rng.random((1000, 2))
    q, ids = s.remove_random(p, np.arange(1000), 0.2, rng=rng)
    assert 750 < len(q) < 850 and np.array_equal(p[ids], q)
    with pytest.raises(ValueError):
        s.remove_random(p, np.arange(1000), 1.5, rng=rng)
