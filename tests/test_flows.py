"""Analytic ground-truth flows: exact vorticity/divergence, trajectories, thesis maxima."""

import dataclasses
import math

import numpy as np
import pytest

from femflow.flows import (
    AnalyticFlow,
    AnnularGap,
    LambOseen,
    Poiseuille,
    Rotation,
    Sinusoidal,
    Uniform,
)

FLOWS = [
    Uniform(1.5, -0.5),
    Rotation(center=(30.0, 20.0), rate=0.07),
    LambOseen(center=(30.0, 25.0), circulation=800.0, core_radius=8.0),
    Sinusoidal(amplitude=2.0, wavelength=64.0),
    Poiseuille(),
    AnnularGap(center=(0.0, 0.0)),
]


def _sample_points(flow, n=200, seed=0):
    rng = np.random.default_rng(seed)
    if isinstance(flow, AnnularGap):  # inside the gap, away from the walls
        r = rng.uniform(110, 210, n)
        t = rng.uniform(0, 2 * np.pi, n)
        return r * np.cos(t), r * np.sin(t)
    if isinstance(flow, Poiseuille):
        return rng.uniform(0, 300, n), rng.uniform(5, 250, n)
    return rng.uniform(0, 64, n), rng.uniform(0, 64, n)


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: type(f).__name__)
def test_vorticity_and_divergence_match_finite_differences(flow):
    x, y = _sample_points(flow)
    h = 1e-4
    up = lambda dx, dy: flow.velocity(x + dx, y + dy)  # noqa: E731
    dudx = (up(h, 0)[0] - up(-h, 0)[0]) / (2 * h)
    dvdx = (up(h, 0)[1] - up(-h, 0)[1]) / (2 * h)
    dudy = (up(0, h)[0] - up(0, -h)[0]) / (2 * h)
    dvdy = (up(0, h)[1] - up(0, -h)[1]) / (2 * h)
    np.testing.assert_allclose(flow.vorticity(x, y), dvdx - dudy, atol=1e-6)
    np.testing.assert_allclose(flow.divergence(x, y), dudx + dvdy, atol=1e-6)


@pytest.mark.parametrize("flow", FLOWS, ids=lambda f: type(f).__name__)
def test_displacement_is_the_trajectory_over_one_frame(flow):
    x, y = _sample_points(flow, n=50, seed=1)
    exact = flow.displacement(x, y)
    # generic RK4 integration of the velocity with many substeps
    ref_flow = dataclasses.replace(flow)
    object.__setattr__(ref_flow, "substeps", 64)
    ref = AnalyticFlow.displacement(ref_flow, x, y)
    np.testing.assert_allclose(exact[0], ref[0], atol=1e-7)
    np.testing.assert_allclose(exact[1], ref[1], atol=1e-7)


def test_rotation_case_a_thesis_numbers_and_orientation():
    flow = Rotation.thesis_case_a()
    u, v = flow.displacement_field((257, 257))
    mag = np.hypot(u, v)
    assert mag.max() == pytest.approx(14.14, abs=0.005)
    assert {tuple(ix) for ix in np.argwhere(mag == mag.max())} == {(0, 0), (0, 256), (256, 0),
                                                                   (256, 256)}
    # linear field as displacement, clockwise on screen (y down): right of centre moves down
    assert v[128, 200] > 0 and u[128, 200] == 0 and u[60, 128] > 0
    np.testing.assert_allclose(flow.vorticity(0.0, 0.0), 2 * 10 / 128)
    assert u[128, 128] == 0 and v[128, 128] == 0


def test_exact_rotation_keeps_radius():
    flow = Rotation(center=(10.0, 10.0), rate=0.3)
    x, y = np.array([20.0, 10.0]), np.array([10.0, 25.0])
    dx, dy = flow.displacement(x, y)
    np.testing.assert_allclose(np.hypot(x + dx - 10, y + dy - 10), [10.0, 15.0])
    np.testing.assert_allclose(dx[0], 10 * (math.cos(0.3) - 1))
    np.testing.assert_allclose(dy[0], 10 * math.sin(0.3))


def test_poiseuille_thesis_case():
    flow = Poiseuille()  # h = 257, dp/dx = -1e-3, mu = 1
    u, v = flow.displacement_field((257, 300))
    assert u.max() == pytest.approx(8.256, abs=5e-4)
    assert np.argmax(u[:, 0]) == 128
    assert np.all(v == 0) and flow.mask((257, 300)).all()
    # Stokes: mu * u'' = dp/dx, and the pressure gradient is dp/dx
    y = np.linspace(10, 240, 7)
    h = 0.5
    upp = (flow.velocity(0 * y, y + h)[0] - 2 * flow.velocity(0 * y, y)[0]
           + flow.velocity(0 * y, y - h)[0]) / h**2
    np.testing.assert_allclose(flow.mu * upp, flow.dpdx, rtol=1e-6)
    assert flow.pressure(10.0, 3.0) - flow.pressure(0.0, 3.0) == pytest.approx(10 * flow.dpdx)
    # no slip at the walls
    np.testing.assert_allclose(flow.velocity([0.0, 0.0], [-0.5, 256.5])[0], 0.0, atol=1e-12)


def test_annular_gap_thesis_case():
    flow = AnnularGap(center=(220.0, 220.0))
    u, v = flow.velocity_field((441, 441))
    m = flow.mask((441, 441))
    assert np.hypot(u, v)[m].max() == pytest.approx(10.0, abs=0.02)
    # walls: omega R1 at R1, 0 at R2
    ur, vr = flow.velocity(np.array([320.0, 440.0]), np.array([220.0, 220.0]))
    np.testing.assert_allclose(np.hypot(ur, vr), [10.0, 0.0], atol=1e-12)
    # Stokes with constant pressure: the vector Laplacian vanishes in the gap
    x, y = _sample_points(flow, n=40, seed=2)
    x, y = x + 220, y + 220
    h = 0.5
    for comp in (0, 1):
        lap = (flow.velocity(x + h, y)[comp] + flow.velocity(x - h, y)[comp]
               + flow.velocity(x, y + h)[comp] + flow.velocity(x, y - h)[comp]
               - 4 * flow.velocity(x, y)[comp]) / h**2
        assert np.abs(lap).max() < 1e-4
    np.testing.assert_array_equal(flow.pressure(x, y), 0.0)
    assert m[220, 340] and not m[220, 220] and not m[0, 0]


def test_lamb_oseen_vorticity_integrates_to_circulation_and_is_finite_at_centre():
    flow = LambOseen(center=(0.0, 0.0), circulation=500.0, core_radius=5.0)
    r = np.linspace(0, 60, 6001)
    total = np.trapezoid(flow.vorticity(r, 0 * r) * 2 * np.pi * r, r)
    assert total == pytest.approx(500.0, rel=1e-4)
    u, v = flow.velocity(0.0, 0.0)
    assert u == 0 and v == 0
    dx, dy = flow.displacement(0.0, 0.0)
    assert np.isfinite(dx) and np.isfinite(dy)


def test_sinusoidal_max_two_pixels():
    u, v = Sinusoidal().velocity_field((128, 128))
    assert np.hypot(u, v).max() == pytest.approx(2.0, abs=1e-9)
    du, dv = Sinusoidal().displacement_field((128, 128))
    assert 1.95 < np.hypot(du, dv).max() < 2.0
    lu, lv = Sinusoidal(linear=True).displacement_field((128, 128))
    np.testing.assert_array_equal(lu, u)
    np.testing.assert_array_equal(lv, v)


def test_flows_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Poiseuille().height = 3.0
