"""Tests of femflow.flows.transport: the Fromm–van Leer / Crank–Nicolson vorticity
predictor (thesis App. D, METHODS.md §6)."""

from __future__ import annotations

import numpy as np
import pytest

from femflow.flows import transport as TR


def _grid(n):
    h = 1.0 / n
    x = (np.arange(n) + 0.5) * h
    X, Y = np.meshgrid(x, x)  # X = column coordinate, Y = row coordinate
    return h, X, Y


def _periodic_wave_error(n, *, nu, t_end=0.25, a=(1.0, 0.5)):
    """Constant advection + diffusion of a Fourier mode on the unit periodic box (exact)."""
    h, X, Y = _grid(n)
    k = 2 * np.pi

    def exact(t):
        return np.exp(-2 * nu * k * k * t) * np.sin(k * (X - a[0] * t)) * np.cos(k * (Y - a[1] * t))

    w = TR.transport(exact(0), np.full((n, n), a[0]), np.full((n, n), a[1]), nu=nu, dt=t_end,
                     spacing=h, boundary="periodic")
    return np.sqrt(np.mean((w - exact(t_end)) ** 2))


def _rate(ns, errs):
    return np.polyfit(np.log(1.0 / np.asarray(ns)), np.log(errs), 1)[0]


def test_second_order_advection_diffusion_periodic():
    # Δt ∝ Δx through the CFL sub-steps: space-time refinement
    ns = [16, 32, 64, 128]
    errs = [_periodic_wave_error(n, nu=0.01) for n in ns]
    assert _rate(ns, errs) >= 1.9, errs
    assert errs[-1] < 3e-4


def test_pure_advection_close_to_second_order():
    # the limiter clips the slope at the extrema of the wave (first order on a set of
    # measure ~Δx), so the L² rate is slightly below 2
    ns = [16, 32, 64, 128]
    errs = [_periodic_wave_error(n, nu=0.0) for n in ns]
    assert _rate(ns, errs) >= 1.8, errs


def test_second_order_solid_body_rotation_neumann():
    # variable (divergence-free) velocity: a Gaussian blob in solid-body rotation spreads
    # as σ² + 2νt and its centre turns with the flow; Neumann box (blob far from walls)
    nu, om, t_end, s2 = 2e-3, np.pi / 2, 1.0, 0.06**2
    errs, ns = [], [32, 64, 128]
    for n in ns:
        h, X, Y = _grid(n)

        def exact(t, X=X, Y=Y):
            cx, cy = 0.5 + 0.2 * np.cos(om * t), 0.5 + 0.2 * np.sin(om * t)
            s = s2 + 2 * nu * t
            return s2 / s * np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * s))

        w = TR.transport(exact(0), -om * (Y - 0.5), om * (X - 0.5), nu=nu, dt=t_end, spacing=h)
        errs.append(np.sqrt(np.mean((w - exact(t_end)) ** 2)))
    assert _rate(ns, errs) >= 1.9, errs


@pytest.mark.parametrize("vel,boundary", [((0.7, 0.0), "periodic"), ((-0.35, 0.0), "periodic"),
                                          ((0.0, 0.6), "neumann")])
def test_step_no_new_extrema(vel, boundary):
    # TVD: a 1-D step advected over 10 frames (many sub-steps) stays within [0, 1]
    w0 = np.zeros((64, 64))
    if vel[0]:
        w0[:, 20:40] = 1.0
    else:
        w0[20:40] = 1.0
    w = TR.transport(w0, np.full(w0.shape, vel[0]), np.full(w0.shape, vel[1]), nu=0.0, dt=10.0,
                     boundary=boundary)
    assert w.min() >= -1e-14 and w.max() <= 1 + 1e-14
    # the step moved: its centre of mass travelled ≈ 10 × the velocity
    axis = 1 if vel[0] else 0
    prof = w.mean(axis=1 - axis)
    centre = np.sum(prof * np.arange(64)) / prof.sum()
    assert abs(centre - (29.5 + 10 * (vel[0] or vel[1]))) < 0.05


def test_van_leer_slope_definition():
    w = np.array([0.0, 1.0, 1.5, 4.0, 3.0, 3.0])
    s = TR.van_leer_slope(w, axis=0)
    # interior cells 1..4: min(2|Δ−|, |Δc|, 2|Δ+|) with the central sign; 0 at extrema/plateaus
    np.testing.assert_allclose(s, [min(2 * 1.0, 0.75, 2 * 0.5), min(2 * 0.5, 1.5, 2 * 2.5), 0.0,
                                   0.0])


def test_exact_conservation_periodic(rng):
    n = 48
    w0 = rng.standard_normal((n, n))
    # a divergence-free, non-uniform velocity from a stream function
    x = 2 * np.pi * np.arange(n) / n
    u = 1.5 * np.cos(x)[:, None] * np.ones((1, n))
    v = 1.2 * np.sin(x)[None, :] * np.ones((n, 1))
    w = TR.transport(w0, u, v, nu=0.7, dt=3.0, boundary="periodic")
    assert abs(w.sum() - w0.sum()) < 1e-10 * np.abs(w0).sum()
    assert not np.allclose(w, w0)


def test_substeps_respect_cfl():
    u = np.full((4, 4), 2.0)
    v = np.full((4, 4), -1.0)
    assert TR.substeps(u, v, dt=1.0, cfl=0.8) == 4
    assert TR.substeps(0 * u, 0 * v) == 1


def test_bad_input_messages():
    w = np.zeros((8, 8))
    with pytest.raises(ValueError, match="shape"):
        TR.transport(w, np.zeros((8, 7)), np.zeros((8, 8)))
    with pytest.raises(ValueError, match="NaN"):
        TR.transport(w + np.nan, w, w)
    with pytest.raises(ValueError, match="boundary"):
        TR.transport(w, w, w, boundary="wall")
    with pytest.raises(ValueError, match="cfl"):
        TR.transport(w, w, w, cfl=1.5)
