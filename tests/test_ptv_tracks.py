"""Temporally smoothed tracks (moving least squares along tracks) and their VTK time series."""

import numpy as np
import pytest

import femflow as ff


def _quadratic_tracks(n=50, nf=7, d=3, seed=0, noise=0.0):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(0, 100, (n, d))
    v0 = rng.normal(0, 2, (n, d))
    a0 = rng.normal(0, 0.3, (n, d))
    t = np.arange(nf)
    X = x0[:, None] + v0[:, None] * t[None, :, None] + 0.5 * a0[:, None] * t[None, :, None] ** 2
    Xn = X + noise * rng.standard_normal(X.shape)
    # each frame lists the particles in a different order; two tracks start late / end early
    tracks = np.full((n, nf), -1, dtype=np.int64)
    frames = []
    for k in range(nf):
        alive = np.ones(n, bool)
        if k < 2:
            alive[0] = False
        if k > 4:
            alive[1] = False
        idx = np.flatnonzero(alive)
        perm = rng.permutation(idx.size)
        frames.append(Xn[idx[perm], k])
        tracks[idx[perm], k] = np.arange(idx.size)
    return frames, tracks, X, v0, a0, t


def test_quadratic_motion_is_reproduced_exactly():
    frames, tracks, X, v0, a0, t = _quadratic_tracks()
    st = ff.ptv.smooth_tracks(frames, tracks, half_window=2, order=2)
    pres = st.present
    np.testing.assert_allclose(st.position[pres], X[pres], atol=1e-9)
    vel_true = v0[:, None] + a0[:, None] * t[None, :, None]
    np.testing.assert_allclose(st.velocity[pres], vel_true[pres], atol=1e-9)
    acc_true = np.broadcast_to(a0[:, None], X.shape)
    np.testing.assert_allclose(st.acceleration[pres], acc_true[pres], atol=1e-9)
    assert not pres[0, :2].any() and not pres[1, 5:].any()
    assert np.isnan(st.position[0, :2]).all()


def test_smoothing_reduces_velocity_noise_below_central_differences():
    sigma = 0.1
    frames, tracks, X, v0, a0, t = _quadratic_tracks(n=2000, nf=9, d=2, noise=sigma, seed=1)
    st = ff.ptv.smooth_tracks(frames, tracks, half_window=2, order=1)
    k = 4                                              # interior frame, full window
    vel_true = v0 + a0 * t[k]
    err = st.velocity[2:, k] - vel_true[2:]
    # linear fit over 5 frames: σ_v = σ / sqrt(Σ τ²) = σ / sqrt(10) (quadratic bias: a0 terms
    # cancel for a symmetric window)
    assert np.std(err) == pytest.approx(sigma / np.sqrt(10), rel=0.1)
    Xn = np.stack([frames[j][tracks[2:, j]] for j in (k - 1, k + 1)], axis=1)
    central = 0.5 * (Xn[:, 1] - Xn[:, 0])
    assert np.std(err) < 0.6 * np.std(central - vel_true[2:])


def test_track_series_round_trip(tmp_path):
    frames, tracks, X, v0, a0, t = _quadratic_tracks(n=20, nf=4)
    st = ff.ptv.smooth_tracks(frames, tracks)
    pvd = ff.ptv.save_track_series(tmp_path / "tr.pvd", st)
    text = pvd.read_text()
    assert text.count("<DataSet") == 4 and "tr_0003.vtp" in text
    back = ff.io.load_points(tmp_path / "tr_0002.vtp")
    sel = st.present[:, 2]
    np.testing.assert_allclose(back.points, st.position[sel, 2], atol=1e-6)
    np.testing.assert_allclose(back.vectors, st.velocity[sel, 2], atol=1e-6)
    np.testing.assert_array_equal(back.point_data["track"], np.flatnonzero(sel))


def test_smooth_tracks_bad_input():
    frames, tracks, *_ = _quadratic_tracks(n=5, nf=3)
    with pytest.raises(ValueError, match="half_window"):
        ff.ptv.smooth_tracks(frames, tracks, half_window=0)
    with pytest.raises(ValueError, match="order"):
        ff.ptv.smooth_tracks(frames, tracks, order=3)
    with pytest.raises(ValueError, match="frames"):
        ff.ptv.smooth_tracks(frames[:2], tracks)
    with pytest.raises(ValueError, match=".pvd"):
        ff.ptv.save_track_series("x.vtp", ff.ptv.smooth_tracks(frames, tracks))
