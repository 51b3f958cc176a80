"""Sequences: joint 2-D+t / 3-D+t tracking with temporal smoothness, track linking."""

import numpy as np
import pytest

import femflow as ff
from femflow.ptv import synthetic as s
from femflow.ptv.sequence import link_tracks


def test_link_tracks_chains_matches():
    t = link_tracks([np.array([1, -1, 0]), np.array([2, 0])], [3, 2, 3])
    rows = {tuple(r) for r in t.tolist()}
    assert rows == {(0, 1, 0), (2, 0, 2)}


@pytest.mark.parametrize("mesh", ["grid", "delaunay"])
@pytest.mark.parametrize("maker,kw,limit", [
    (s.jet_shear_3d, dict(n_particles=700, size=150), 0.99),
    (s.impinging_jet_2d, dict(n_particles=900, size=360), 0.93),  # measured 0.942 (Delaunay)
])
def test_sequence_at_least_as_good_as_pairs(maker, kw, limit, mesh):
    ps = maker(n_frames=3, **kw)
    seq = ff.ptv.track_sequence(ps.frames, temporal=10.0, inlier_step=0.01, mesh=mesh)
    assert seq.info["options"]["mesh"] == mesh
    assert len(seq.pairs) == 2
    ys = []
    for k, r in enumerate(seq.pairs):
        truth = s.true_targets(ps.ids[k], ps.ids[k + 1])
        sc = ff.ptv.scores(r.target, truth)
        assert sc["yield"] >= limit and sc["reliability"] >= limit
        ys.append(sc["yield"])
    # tracks follow the true particle identities
    good = 0
    for row in seq.tracks:
        ks = np.flatnonzero(row >= 0)
        idn = {int(ps.ids[k][row[k]]) for k in ks}
        good += len(idn) == 1
    assert good / len(seq.tracks) >= limit
    assert seq.info["n_tracks"] == len(seq.tracks) and seq.energy


@pytest.mark.parametrize("mesh", ["grid", "delaunay"])
def test_temporal_coupling_changes_the_solution(mesh):
    ps = s.impinging_jet_2d(n_frames=3, n_particles=300, size=220)
    a = ff.ptv.track_sequence(ps.frames, temporal=0.0, inlier_step=0.05, mesh=mesh)
    b = ff.ptv.track_sequence(ps.frames, temporal=1000.0, inlier_step=0.05, mesh=mesh)
    fa, fb = a.pairs[0].info["field"], b.pairs[0].info["field"]
    assert np.abs(fa - fb).max() > 1e-6


def test_strong_temporal_coupling_makes_the_grid_fields_of_consecutive_pairs_equal():
    # two uniform shifts a, b: uncoupled, the pair fields are a and b; on the shared grid
    # λ_t → ∞ forces U^1 = U^0, one constant field between them for both pairs
    rng = np.random.default_rng(5)
    p0 = rng.uniform(0, 100, (500, 2))
    a, b = np.array([0.8, -0.4]), np.array([1.2, 0.2])       # ≈ 0.2 / 0.3 mean spacings
    frames = [p0, p0 + a, p0 + a + b]
    free = ff.ptv.track_sequence(frames, temporal=0.0)
    np.testing.assert_allclose(free.pairs[0].info["field"], np.broadcast_to(a, p0.shape),
                               atol=0.05)   # px; spacing 4.5 px
    np.testing.assert_allclose(free.pairs[1].info["field"], np.broadcast_to(b, p0.shape),
                               atol=0.05)   # px; spacing 4.5 px
    tied = ff.ptv.track_sequence(frames, temporal=1e6)
    u0, u1 = tied.pairs[0].info["field"], tied.pairs[1].info["field"]
    gap = np.linalg.norm(a - b)
    assert np.abs(u0 - u1).max() < 0.05 * gap                  # measured 0.036 |a − b|
    for u in (u0, u1):                                          # both halfway
        assert np.linalg.norm(u.mean(0) - 0.5 * (a + b)) < 0.05 * gap


def test_sequence_bad_input():
    p = np.random.default_rng(0).uniform(0, 10, (20, 2))
    with pytest.raises(ValueError, match="at least 2 frames"):
        ff.ptv.track_sequence([p])
    with pytest.raises(ValueError, match="dimension"):
        ff.ptv.track_sequence([p, np.c_[p, p[:, 0]]])
    with pytest.raises(TypeError):
        ff.ptv.track_sequence(p)
    with pytest.raises(ValueError, match="one per pair"):
        ff.ptv.track_sequence([p, p, p], initial_displacement=[np.zeros((20, 2))])
