"""Tests of femflow.flows.turbulence: the pseudo-spectral vorticity-transport solver
and the turbulent particle-image sequences (thesis §5.1.4, §5.4.3 ground truth)."""

from __future__ import annotations

import numpy as np
import pytest

from femflow.flows import turbulence as T


def _decay_rate_error(scheme: str, dt: float, *, n=32, nu=0.05, k=2, t_end=1.0) -> float:
    s = T.VorticitySolver(n, T.taylor_green(n, k=k), nu=nu, scheme=scheme)
    w0 = np.max(np.abs(s.omega))
    s.step(dt, int(round(t_end / dt)))
    rate = -np.log(np.max(np.abs(s.omega)) / w0) / s.t
    return abs(rate - 2 * nu * k * k) / (2 * nu * k * k)


def test_taylor_green_decays_at_viscous_rate_integrating_factor():
    # ψ = sin kx sin ky is steady for the nonlinear term, so only exp(−2νk²t) remains;
    # the integrating factor treats the viscous term exactly -> round-off error.
    assert _decay_rate_error("ifrk4", 0.1) < 1e-12
    # the velocity field is the analytic one: u = ψ_y, v = −ψ_x
    n, k = 32, 2
    s = T.VorticitySolver(n, T.taylor_green(n, k=k))
    x = 2 * np.pi * np.arange(n) / n
    u, v = s.velocity()
    np.testing.assert_allclose(u, np.sin(k * x)[None, :] * k * np.cos(k * x)[:, None], atol=1e-12)
    np.testing.assert_allclose(v, -k * np.cos(k * x)[None, :] * np.sin(k * x)[:, None], atol=1e-12)


def test_taylor_green_explicit_rk4_fourth_order():
    dts = np.array([0.04, 0.02, 0.01])
    errs = np.array([_decay_rate_error("rk4", dt) for dt in dts])
    rate = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert 3.7 < rate < 4.5, (errs, rate)


def test_incompressible_to_roundoff():
    w = T.random_vorticity(64, k0=6, seed=3)
    s = T.VorticitySolver(64, w, hyperviscosity=1e-12)
    s.advance(0.2)
    u, v = s.velocity()
    assert np.max(np.abs(s.divergence())) < 1e-13 * np.max(np.abs(u))
    # and the vorticity of the velocity is ω (spectrally)
    uh, vh = np.fft.rfft2(u), np.fft.rfft2(v)
    curl = np.fft.irfft2(1j * s.kx * vh - 1j * s.ky * uh, s=u.shape)
    np.testing.assert_allclose(curl, s.omega, atol=1e-12 * np.max(np.abs(s.omega)))


def test_inviscid_energy_enstrophy_conservation_order():
    # Galerkin-truncated (2/3 rule) dynamics conserve E and Z exactly; RK4 drift
    # must shrink at least at the scheme's order 4 (measured ≈ 5.3 and 5.0).
    w = T.random_vorticity(64, k0=6, seed=3)
    dts = np.array([0.016, 0.008, 0.004])
    eE, eZ = [], []
    for dt in dts:
        s = T.VorticitySolver(64, w)
        e0, z0 = s.energy(), s.enstrophy()
        s.step(dt, int(round(1.0 / dt)))
        eE.append(abs(s.energy() - e0) / e0)
        eZ.append(abs(s.enstrophy() - z0) / z0)
    rE = np.polyfit(np.log(dts), np.log(eE), 1)[0]
    rZ = np.polyfit(np.log(dts), np.log(eZ), 1)[0]
    assert rE > 3.8 and rZ > 3.8, (eE, eZ, rE, rZ)
    assert max(eE[-1], eZ[-1]) < 1e-7


def test_viscous_runs_dissipate_and_drag_forcing_balance():
    w = T.random_vorticity(64, k0=6, seed=1)
    s = T.VorticitySolver(64, w, nu=1e-3)
    e0, z0 = s.energy(), s.enstrophy()
    s.advance(0.5)
    assert s.energy() < e0 and s.enstrophy() < z0
    # forced + drag: energy stays bounded and non-zero from rest
    f = T.band_forcing(32, kf=3, amplitude=1.0, seed=0)
    s = T.VorticitySolver(32, np.zeros((32, 32)), nu=1e-2, drag=0.1, forcing=f)
    s.step(0.05, 200)
    assert 0 < s.energy() < 1e3


def test_spectrum_and_slope():
    # synthetic power law E(k) ∝ k^-3 is recovered by energy_spectrum + spectrum_slope
    n = 128
    rng = np.random.default_rng(0)
    ky, kx = np.fft.fftfreq(n, 1 / n)[:, None], np.fft.fftfreq(n, 1 / n)[None, :]
    k = np.hypot(kx, ky)
    # |ω̂| ∝ k⁻¹  ->  |ψ̂| ∝ k⁻³  ->  E(k) ∝ k · k² |ψ̂|² ∝ k⁻³
    amp = np.where(k > 0, 1.0 / np.where(k > 0, k, 1.0), 0.0)
    w = np.real(np.fft.ifft2(amp * np.exp(2j * np.pi * rng.random((n, n)))))
    s = T.VorticitySolver(n, w, dealias=False)
    u, v = s.velocity()
    ks, es = T.velocity_spectrum(u, v)
    assert abs(es.sum() - 0.5 * np.mean(u**2 + v**2)) < 0.05 * es.sum()
    assert abs(T.power_law_slope(ks, es, 4, 40) + 3.0) < 0.3
    with pytest.raises(ValueError, match="shells"):
        T.power_law_slope(ks, es, 10, 10.5)


def test_bad_input():
    with pytest.raises(ValueError, match="even"):
        T.VorticitySolver(31, np.zeros((31, 31)))
    with pytest.raises(ValueError, match="shape"):
        T.VorticitySolver(32, np.zeros((16, 16)))
    with pytest.raises(ValueError, match="scheme"):
        T.VorticitySolver(32, np.zeros((32, 32)), scheme="euler")
    with pytest.raises(ValueError, match="n_frames"):
        T.turbulent_sequence(1, n=32)


def test_sequence_truth_warps_frames_and_is_deterministic():
    kw = dict(n=64, k0=4.0, spinup=0.3, max_displacement=2.0, particle_density=0.06)
    seq = T.turbulent_sequence(3, seed=5, **kw)
    assert seq.frames.shape == (3, 64, 64) and seq.u.shape == (2, 64, 64)
    assert abs(seq.info["max_truth"] - 2.0) < 0.3  # Lagrangian max ≈ Eulerian target
    # Lagrangian displacement d(x) ≈ Eulerian mid-interval velocity at x + d/2
    # (mid-point rule: differ at third order in the frame interval)
    from scipy import ndimage
    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    at = [yy + 0.5 * seq.v[0], xx + 0.5 * seq.u[0]]
    ue = ndimage.map_coordinates(seq.u_euler[0], at, order=3, mode="grid-wrap")
    ve = ndimage.map_coordinates(seq.v_euler[0], at, order=3, mode="grid-wrap")
    d = np.hypot(seq.u[0] - ue, seq.v[0] - ve)
    d0 = np.hypot(seq.u[0] - seq.u_euler[0], seq.v[0] - seq.v_euler[0])
    assert d.mean() < 0.2 * d0.mean() and d.mean() < 0.02, (d.mean(), d0.mean())
    # frame 2 sampled at the moved positions matches frame 1 (truth is consistent)
    for t in range(2):
        im1, im2 = seq.frames[t], seq.frames[t + 1]
        back = ndimage.map_coordinates(im2, [yy + seq.v[t], xx + seq.u[t]], order=3)
        zero = ndimage.map_coordinates(im2, [yy, xx], order=3)
        inner = (slice(8, -8), slice(8, -8))
        r_truth = np.mean((back - im1)[inner] ** 2)
        r_zero = np.mean((zero - im1)[inner] ** 2)
        assert r_truth < 0.1 * r_zero, (r_truth, r_zero)
    seq2 = T.turbulent_sequence(3, seed=5, **kw)
    np.testing.assert_array_equal(seq.frames, seq2.frames)
    np.testing.assert_array_equal(seq.u, seq2.u)
    p = seq.pair(1)
    assert p.im1 is seq.frames[1] or np.shares_memory(p.im1, seq.frames)
