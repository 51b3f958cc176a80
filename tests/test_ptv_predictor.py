"""Large-displacement predictor (point-cloud correlation) and the tracker that uses it."""

import warnings

import numpy as np
import pytest

import femflow as ff
from femflow.ptv import synthetic as s
from femflow.ptv.predictor import consensus_predictor, correlation_predictor, mean_spacing


def test_mean_spacing_of_a_regular_lattice():
    g = np.stack(np.meshgrid(np.arange(0, 80, 4.0), np.arange(0, 40, 4.0)), -1).reshape(-1, 2)
    # bounding box 76 x 36 holds 20 x 10 points: (76*36/200)^(1/2)
    assert mean_spacing(g) == pytest.approx(np.sqrt(76 * 36 / 200))


@pytest.mark.parametrize("d, n, extent", [(2, 2500, 400.0), (3, 4000, 160.0)])
def test_uniform_shift_of_two_spacings_is_predicted(d, n, extent):
    rng = np.random.default_rng(d)
    p1 = rng.uniform(0, extent, (n, d))
    sp = mean_spacing(p1)
    shift = np.array([1.6, -1.1, 0.5][:d]) * sp            # |shift| ≈ 2 spacings
    p2 = p1 + shift
    keep = rng.random(n) >= 0.1                              # 10 % lost in frame 2
    u, info = correlation_predictor(p1, p2[keep])
    err = np.linalg.norm(u - shift, axis=1) / sp
    assert np.median(err) < 0.05 and np.quantile(err, 0.99) < 0.25
    assert info["passes"][0]["valid"] > 0


def test_predictor_follows_a_solid_body_rotation():
    rng = np.random.default_rng(3)
    p1 = rng.uniform(0, 300, (2500, 2))
    p2 = s.rigid_motion(p1, angle=0.06, center=[150.0, 150.0])   # up to 12.7 px ≈ 2.1 s
    u, _ = correlation_predictor(p1, p2)
    sp = mean_spacing(p1)
    err = np.linalg.norm(u - (p2 - p1), axis=1) / sp
    assert np.quantile(err, 0.95) < 0.25


@pytest.mark.parametrize("d", [2, 3])
def test_small_motion_takes_the_nearest_neighbour_consensus(d):
    rng = np.random.default_rng(10 + d)
    p1 = rng.uniform(0, 200, (3000, d))
    sp = mean_spacing(p1)
    p2 = s.rigid_motion(p1, angle=0.2 * sp / 100.0, center=np.full(d, 100.0))   # ≤ 0.3 s
    u, info = correlation_predictor(p1, p2)
    assert info["method"] == "nn-consensus" and info["consensus"]["agreement"] > 0.95
    err = np.linalg.norm(u - (p2 - p1), axis=1) / sp
    assert np.median(err) < 0.02 and np.quantile(err, 0.99) < 0.1
    # two spacings: the nearest neighbours disagree, the correlation runs
    shift = np.array([1.6, -1.1, 0.5][:d]) * sp
    _, cinfo = consensus_predictor(p1, p1 + shift)
    assert cinfo["agreement"] < 0.5
    _, info = correlation_predictor(p1, p1 + shift)
    assert info["method"] == "point-correlation"
    _, info = correlation_predictor(p1, p2, consensus=None)
    assert info["method"] == "point-correlation" and info["consensus"] is None


def test_consensus_is_refused_where_a_fast_jet_hides_in_a_slow_field():
    # impinging jet 00→01 (peak 0.87 spacings in the jet core): globally most nearest
    # neighbours agree, locally the core does not; tracking from the consensus would give
    # 89.5 % (measured), so the correlation must run
    p1, p2, _ = s.impinging_jet_2d(n_frames=2).pair(0, 1)
    _, info = consensus_predictor(p1, p2)
    assert info["agreement"] > 0.8 and info["local_agreement"] < 0.5   # measured 0.86, 0.25
    _, info = correlation_predictor(p1, p2)
    assert info["method"] == "point-correlation"


def test_consensus_is_taken_for_small_motion_with_lost_particles():
    rng = np.random.default_rng(13)
    p1 = rng.uniform(0, 200, (4000, 3))
    sp = mean_spacing(p1)
    p2 = s.rigid_motion(p1, angle=0.2 * sp / 100.0, center=np.full(3, 100.0))
    keep = rng.random(len(p1)) >= 0.10                  # 10 % of the partners lost
    truth = np.where(keep, np.cumsum(keep) - 1, -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = ff.ptv.track(p1, p2[keep])
    assert m.info["predictor"]["method"] == "nn-consensus"
    sc = ff.ptv.scores(m.target, truth)
    assert sc["yield"] >= 0.99 and sc["reliability"] >= 0.99


def test_initial_displacement_is_refined_not_replaced():
    rng = np.random.default_rng(4)
    p1 = rng.uniform(0, 200, (1500, 2))
    shift = np.array([30.0, -20.0])             # beyond the first pass' search range
    u_no, _ = correlation_predictor(p1, p1 + shift)
    u, _ = correlation_predictor(p1, p1 + shift, initial_displacement=[28.0, -21.0])
    assert np.median(np.linalg.norm(u - shift, axis=1)) < 0.3
    assert np.median(np.linalg.norm(u_no - shift, axis=1)) > 5.0


def test_large_displacement_2d_held_out_flow():
    # vortex + jet, peak 1.4 mean spacings, 5 % lost per frame (a flow no default was tuned on)
    ps = s.vortex_jet_2d(size=320, n_particles=1600, max_displacement=11.0, loss=0.05, seed=5)
    p1, p2, truth = ps.pair(0, 1)
    ok = truth >= 0
    assert np.max(np.linalg.norm(p2[truth[ok]] - p1[ok], axis=1)) / mean_spacing(p1) > 1.3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        var = ff.ptv.scores(ff.ptv.track(p1, p2).target, truth)
        plain = ff.ptv.scores(ff.ptv.track(p1, p2, predictor=None, inlier_step=0.01).target,
                              truth)
    nn = ff.ptv.scores(ff.ptv.nearest_neighbour(p1, p2).target, truth)
    assert var["yield"] >= 0.95 and var["reliability"] >= 0.95
    assert var["yield"] > nn["yield"] + 0.3
    assert var["yield"] > plain["yield"]


def test_large_displacement_3d_held_out_flow():
    ps = s.abc_flow_3d(size=128, n_particles=2500, max_displacement=7.0, loss=0.10, seed=6)
    p1, p2, truth = ps.pair(0, 1)
    ok = truth >= 0
    assert np.max(np.linalg.norm(p2[truth[ok]] - p1[ok], axis=1)) / mean_spacing(p1) > 0.7
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        var = ff.ptv.scores(ff.ptv.track(p1, p2).target, truth)
    nn = ff.ptv.scores(ff.ptv.nearest_neighbour(p1, p2).target, truth)
    assert var["yield"] >= 0.97 and var["reliability"] >= 0.97
    assert var["yield"] > nn["yield"]


def test_predictor_errors_are_named():
    p = np.random.default_rng(0).uniform(0, 10, (50, 2))
    with pytest.raises(ValueError, match="predictor must be"):
        ff.ptv.track(p, p, predictor="fft")
    with pytest.raises(ValueError, match="unknown predictor_options"):
        ff.ptv.track(p, p, predictor_options={"window": 4})
    with pytest.raises(ValueError, match="overlap"):
        correlation_predictor(p, p, overlap=1.0)
    with pytest.raises(ValueError, match="windows"):
        correlation_predictor(p, p, windows=(8, -1))


def test_sequence_predicts_every_pair_at_large_displacement():
    ps = s.vortex_jet_2d(size=320, n_particles=1600, max_displacement=10.0, loss=0.05,
                         n_frames=3, seed=7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        seq = ff.ptv.track_sequence(ps.frames)
    for k, r in enumerate(seq.pairs):
        sc = ff.ptv.scores(r.target, s.true_targets(ps.ids[k], ps.ids[k + 1]))
        assert sc["yield"] >= 0.95 and sc["reliability"] >= 0.95
    assert seq.info["options"]["predictor"] == "correlation"
