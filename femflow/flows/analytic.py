"""Analytic ground-truth flows in image axes (x = column, y = row pointing down).

Every flow is a small frozen dataclass with

* ``velocity(x, y) -> (u, v)`` in px per frame interval,
* ``displacement(x, y) -> (dx, dy)``: where the material point at (x, y)
  is one frame interval later — exact where the trajectories are known in
  closed form (uniform, circular and parallel flows), otherwise RK4
  integration with ``substeps`` steps,
* ``vorticity(x, y) = ∂v/∂x − ∂u/∂y`` and ``divergence(x, y)`` (exact, per
  frame interval; with y down a *positive* vorticity turns *clockwise* on
  screen),
* ``displacement_field(shape)`` / ``velocity_field(shape)``: the same at the
  pixel centres of an (H, W) image, and ``mask(shape)`` (True = fluid).

Circular flows use the orientation ``(u, v) = Ω(r) · (−(y − c_y), x − c_x)``,
so a positive rate / circulation / ω turns clockwise on screen and has
positive vorticity in image axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["AnalyticFlow", "Uniform", "Rotation", "LambOseen", "Sinusoidal", "Poiseuille",
           "AnnularGap"]


def _xy(x, y):
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    return np.broadcast_arrays(x, y)


def _grid(shape):
    try:
        H, W = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise TypeError(f"shape must be (H, W), got {shape!r}") from None
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return x, y


class AnalyticFlow:
    """Mixin with the generic parts (RK4 trajectories, grids, default mask)."""

    #: RK4 steps per frame interval for flows without closed-form trajectories.
    substeps: int = 8

    def velocity(self, x, y):  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    def displacement(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Displacement over one frame interval by RK4 integration of ``velocity``."""
        x0, y0 = _xy(x, y)
        px, py = x0.copy(), y0.copy()
        n = int(self.substeps)
        h = 1.0 / n
        for _ in range(n):
            k1 = self.velocity(px, py)
            k2 = self.velocity(px + 0.5 * h * k1[0], py + 0.5 * h * k1[1])
            k3 = self.velocity(px + 0.5 * h * k2[0], py + 0.5 * h * k2[1])
            k4 = self.velocity(px + h * k3[0], py + h * k3[1])
            px = px + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            py = py + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return px - x0, py - y0

    def velocity_field(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """``velocity`` at the pixel centres of an (H, W) image -> two (H, W) arrays."""
        return self.velocity(*_grid(shape))

    def displacement_field(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """``displacement`` at the pixel centres of an (H, W) image -> two (H, W) arrays."""
        return self.displacement(*_grid(shape))

    def mask(self, shape) -> np.ndarray:
        """Fluid region on an (H, W) grid (True = fluid); everywhere unless overridden."""
        x, _ = _grid(shape)
        return np.ones(x.shape, dtype=bool)


def _rotate(x, y, cx, cy, angle):
    """Rotate points about (cx, cy) by ``angle`` (positive = clockwise on screen)."""
    c, s = np.cos(angle), np.sin(angle)
    rx, ry = x - cx, y - cy
    return cx + c * rx - s * ry - x, cy + s * rx + c * ry - y


@dataclass(frozen=True)
class Uniform(AnalyticFlow):
    """Uniform translation ``(u, v) = (dx, dy)`` px/frame."""

    dx: float = 0.0
    dy: float = 0.0

    def velocity(self, x, y):
        x, y = _xy(x, y)
        return np.full(x.shape, float(self.dx)), np.full(x.shape, float(self.dy))

    def displacement(self, x, y):
        return self.velocity(x, y)

    def vorticity(self, x, y):
        x, _ = _xy(x, y)
        return np.zeros(x.shape)

    def divergence(self, x, y):
        return self.vorticity(x, y)


@dataclass(frozen=True)
class Rotation(AnalyticFlow):
    """Solid-body rotation ``(u, v) = rate · (−(y − c_y), x − c_x)`` about ``center = (x, y)``.

    ``rate`` in rad/frame, positive = clockwise on screen (vorticity
    ``2 rate``).  The displacement is the exact rotation by ``rate`` unless
    ``linear=True``, in which case the linear field itself is used as the
    displacement (the thesis' case A construction, §4.1.4).
    """

    center: tuple[float, float] = (0.0, 0.0)
    rate: float = 0.0
    linear: bool = False

    def velocity(self, x, y):
        x, y = _xy(x, y)
        cx, cy = self.center
        return -self.rate * (y - cy), self.rate * (x - cx)

    def displacement(self, x, y):
        if self.linear:
            return self.velocity(x, y)
        x, y = _xy(x, y)
        return _rotate(x, y, self.center[0], self.center[1], self.rate)

    def vorticity(self, x, y):
        x, _ = _xy(x, y)
        return np.full(x.shape, 2.0 * self.rate)

    def divergence(self, x, y):
        x, _ = _xy(x, y)
        return np.zeros(x.shape)

    @classmethod
    def thesis_case_a(cls) -> Rotation:
        """Thesis rotation case A (§4.1.4, Fig. 4.8): 257 × 257 image, max 14.14 px at the corners.

        The thesis writes ``u1 = x2, u2 = −x1`` about the image centre with
        x1 to the right and x2 *up*; in image axes (y down) that is
        ``u = −(y − 128) · rate``, ``v = (x − 128) · rate``: clockwise on
        screen.  ``rate = 10/128`` gives |d| = 10·√2 = 14.14 px at the
        corners (128, 128 px from the centre).  The linear field is the
        displacement, as in the thesis.  Use a (257, 257) image.
        """
        return cls(center=(128.0, 128.0), rate=10.0 / 128.0, linear=True)


@dataclass(frozen=True)
class LambOseen(AnalyticFlow):
    """Lamb–Oseen vortex: ``u_θ(r) = Γ / (2π r) · (1 − exp(−r²/r_c²))``.

    ``circulation`` Γ in px²/frame (positive = clockwise on screen),
    ``core_radius`` r_c in px; vorticity ``Γ/(π r_c²) exp(−r²/r_c²)``.
    Trajectories are circles, so the displacement is the exact rotation by
    ``u_θ(r)/r``.
    """

    center: tuple[float, float] = (0.0, 0.0)
    circulation: float = 1000.0
    core_radius: float = 10.0

    def _rate(self, r2):
        rc2 = self.core_radius**2
        with np.errstate(invalid="ignore", divide="ignore"):
            w = self.circulation / (2 * math.pi * r2) * -np.expm1(-r2 / rc2)
        # r -> 0 limit: Γ / (2π r_c²)
        return np.where(r2 > 1e-12 * rc2, w, self.circulation / (2 * math.pi * rc2))

    def velocity(self, x, y):
        x, y = _xy(x, y)
        rx, ry = x - self.center[0], y - self.center[1]
        w = self._rate(rx**2 + ry**2)
        return -w * ry, w * rx

    def displacement(self, x, y):
        x, y = _xy(x, y)
        rx, ry = x - self.center[0], y - self.center[1]
        return _rotate(x, y, self.center[0], self.center[1], self._rate(rx**2 + ry**2))

    def vorticity(self, x, y):
        x, y = _xy(x, y)
        r2 = (x - self.center[0]) ** 2 + (y - self.center[1]) ** 2
        rc2 = self.core_radius**2
        return self.circulation / (math.pi * rc2) * np.exp(-r2 / rc2)

    def divergence(self, x, y):
        x, _ = _xy(x, y)
        return np.zeros(x.shape)


@dataclass(frozen=True)
class Sinusoidal(AnalyticFlow):
    """Divergence-free cellular flow (thesis "synthetic combustion" case, ±2 px).

    Stream function ``ψ = (A/k) sin(kx) sin(ky)``, ``k = 2π/wavelength``:
    ``u = A sin(kx) cos(ky)``, ``v = −A cos(kx) sin(ky)``; |velocity| ≤ A.
    Vorticity ``2 A k sin(kx) sin(ky)``.  Displacement by RK4 along the
    trajectories, or — with ``linear=True`` — the velocity field itself is
    the displacement (how a synthetic pair is usually built from a field).
    """

    amplitude: float = 2.0
    wavelength: float = 64.0
    linear: bool = False

    @property
    def k(self) -> float:
        return 2.0 * math.pi / self.wavelength

    def velocity(self, x, y):
        x, y = _xy(x, y)
        k, a = self.k, self.amplitude
        return a * np.sin(k * x) * np.cos(k * y), -a * np.cos(k * x) * np.sin(k * y)

    def displacement(self, x, y):
        if self.linear:
            return self.velocity(x, y)
        return AnalyticFlow.displacement(self, x, y)

    def vorticity(self, x, y):
        x, y = _xy(x, y)
        k = self.k
        return 2.0 * self.amplitude * k * np.sin(k * x) * np.sin(k * y)

    def divergence(self, x, y):
        x, _ = _xy(x, y)
        return np.zeros(x.shape)


@dataclass(frozen=True)
class Poiseuille(AnalyticFlow):
    """Plane Poiseuille flow between walls at ``y = y0`` and ``y = y0 + height`` (thesis §5.3.3).

    ``u(y) = −(dp/dx)/(2μ) · (y − y0)(y0 + h − y)``, ``v = 0``; pressure
    ``p = (dp/dx) · x`` (Stokes: ``μ Δu = ∇p``).  Defaults are the thesis
    case: h = 257 px, dp/dx = −10⁻³, μ = 1, walls at the outer pixel edges of
    a 257-row image (``y0 = −0.5``) → max 8.256 px/frame at row 128.
    The flow is parallel, so the displacement equals the velocity (exact).
    Outside the channel the velocity is 0.
    """

    height: float = 257.0
    dpdx: float = -1e-3
    mu: float = 1.0
    y0: float = -0.5

    def velocity(self, x, y):
        x, y = _xy(x, y)
        s = y - self.y0
        inside = (s >= 0) & (s <= self.height)
        u = np.where(inside, -self.dpdx / (2 * self.mu) * s * (self.height - s), 0.0)
        return u, np.zeros(x.shape)

    def displacement(self, x, y):
        return self.velocity(x, y)

    def vorticity(self, x, y):
        x, y = _xy(x, y)
        s = y - self.y0
        inside = (s >= 0) & (s <= self.height)
        dudy = -self.dpdx / (2 * self.mu) * (self.height - 2 * s)
        return np.where(inside, -dudy, 0.0)

    def divergence(self, x, y):
        x, _ = _xy(x, y)
        return np.zeros(x.shape)

    def pressure(self, x, y):
        """Stokes pressure ``p = (dp/dx) · x`` (gauge: p = 0 at x = 0)."""
        x, _ = _xy(x, y)
        return self.dpdx * x

    def mask(self, shape):
        _, y = _grid(shape)
        s = y - self.y0
        return (s >= 0) & (s <= self.height)


@dataclass(frozen=True)
class AnnularGap(AnalyticFlow):
    """Circular Couette flow: inner cylinder (R1) rotating with ω, outer (R2) fixed (§5.3.3).

    ``u_θ(r) = ω R1² / (R2² − R1²) · (R2²/r − r)`` for R1 ≤ r ≤ R2, solid
    rotation ``ω r`` inside R1 (the cylinder), 0 outside R2.  Max ω R1 =
    10 px/frame for the thesis values (R1 = 100, R2 = 220, ω = 0.1, μ = 1).
    This field solves the Stokes equation with constant pressure (its
    vector Laplacian vanishes), so :meth:`pressure` is 0 as in the thesis;
    the radial pressure gradient ρ u_θ²/r of the Navier–Stokes solution is
    an inertial term that Stokes neglects.  Vorticity in the gap
    ``−2 ω R1²/(R2² − R1²)``.  Trajectories are circles (exact displacement).
    """

    center: tuple[float, float] = (220.0, 220.0)
    r_inner: float = 100.0
    r_outer: float = 220.0
    omega: float = 0.1
    mu: float = 1.0

    @property
    def _a(self) -> float:
        r1, r2 = self.r_inner, self.r_outer
        return self.omega * r1**2 / (r2**2 - r1**2)

    def _rate(self, r2):
        """Angular velocity u_θ/r as a function of r²."""
        R1, R2 = self.r_inner**2, self.r_outer**2
        with np.errstate(divide="ignore", invalid="ignore"):
            gap = self._a * (R2 / r2 - 1.0)
        return np.where(r2 < R1, self.omega, np.where(r2 > R2, 0.0, gap))

    def _r2(self, x, y):
        return (x - self.center[0]) ** 2 + (y - self.center[1]) ** 2

    def velocity(self, x, y):
        x, y = _xy(x, y)
        w = self._rate(self._r2(x, y))
        return -w * (y - self.center[1]), w * (x - self.center[0])

    def displacement(self, x, y):
        x, y = _xy(x, y)
        return _rotate(x, y, self.center[0], self.center[1], self._rate(self._r2(x, y)))

    def vorticity(self, x, y):
        x, y = _xy(x, y)
        r2 = self._r2(x, y)
        return np.where(r2 < self.r_inner**2, 2 * self.omega,
                        np.where(r2 > self.r_outer**2, 0.0, -2.0 * self._a))

    def divergence(self, x, y):
        x, _ = _xy(x, y)
        return np.zeros(x.shape)

    def pressure(self, x, y):
        """Stokes pressure: constant (0) in the gap."""
        x, _ = _xy(x, y)
        return np.zeros(x.shape)

    def mask(self, shape):
        x, y = _grid(shape)
        r2 = self._r2(x, y)
        return (r2 >= self.r_inner**2) & (r2 <= self.r_outer**2)
