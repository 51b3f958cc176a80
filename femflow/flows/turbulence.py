"""Simulated 2-D turbulence: a pseudo-spectral vorticity-transport solver and
particle-image sequences advected through its time-resolved velocity.

Thesis §5.1.4, §5.3.3, §5.4.3 (METHODS.md §4, §6) evaluate every physical prior
on highly non-rigid 2-D turbulence: the "Cemagref" DNS pair (256², maximum
displacement ≈ 3.5 px, computed by a pseudo-spectral vorticity-transport code)
and a 100-frame DNS sequence.  This module makes such ground truth itself,
deterministically from a seed.

Model (periodic box ``[0, 2π)²``, ``N × N`` collocation points)::

    ∂ω/∂t + u·∇ω = ν Δω − ν_h (−Δ)^p ω − α ω + F(x),
    Δψ = −ω,   u = ∂ψ/∂y,   v = −∂ψ/∂x          (so ω = ∂v/∂x − ∂u/∂y, div u = 0)

* nonlinear term evaluated in physical space, 2/3-rule dealiasing (all modes
  with ``|k_x|`` or ``|k_y| > N/3`` are zero, so the quadratic product is
  alias-free and the semi-discrete system conserves energy and enstrophy when
  ``ν = ν_h = α = F = 0``);
* classical RK4 in time, either with an integrating factor for the linear
  (viscous, hyperviscous, drag) terms (``scheme="ifrk4"``, default; exact for
  the linear part) or fully explicit (``scheme="rk4"``);
* optional hyperviscosity ``ν_h (−Δ)^p`` and linear drag ``α`` (large-scale
  sink for the inverse cascade), optional steady large-scale forcing ``F``
  in a wavenumber band (random phases from the seed).

Array axes follow femflow: ``[row, col]`` = ``[y, x]``, y pointing down.  The
formulae above hold in these axes unchanged (ω = ∂v/∂x − ∂u/∂y is the femflow
vorticity).  The solver works in non-dimensional units; image sequences map
the box to ``N`` pixels and choose the frame interval so that the maximal
displacement equals a target (e.g. 3.5 px).

Particle images: particles are seeded uniformly (also in a margin around the
view, so particles stream in), advected with RK4 through the time-resolved
velocity (velocity snapshots at the RK4 stage times, periodic cubic-spline
interpolation in space) and rendered with
:func:`femflow.imaging.synthetic.render_particles`.  The truth of each pair is
the Lagrangian displacement of the frame-1 pixel centres over the frame
interval, integrated the same way; the Eulerian velocity at mid-interval is
kept too.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy import fft as sfft
from scipy import ndimage

from .._validate import check_positive

__all__ = [
    "VorticitySolver",
    "TurbulentPair",
    "TurbulentSequence",
    "taylor_green",
    "random_vorticity",
    "band_forcing",
    "velocity_spectrum",
    "power_law_slope",
    "turbulent_sequence",
    "cemagref_like_pair",
    "cemagref_like_sequence",
]

logger = logging.getLogger(__name__)

_WORKERS = -1  # scipy.fft threads


def _wavenumbers(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Integer wavenumbers of an ``rfft2`` array of an ``n × n`` field.

    Returns ``ky`` (n, 1) and ``kx`` (1, n//2 + 1).
    """
    ky = np.fft.fftfreq(n, 1.0 / n)[:, None]
    kx = np.fft.rfftfreq(n, 1.0 / n)[None, :]
    return ky, kx


class VorticitySolver:
    """Pseudo-spectral solver of 2-D incompressible vorticity transport.

    Parameters
    ----------
    n : int
        Collocation points per direction (even), box ``[0, 2π)²``, grid
        spacing ``2π/n``.
    omega0 : (n, n) ndarray
        Initial vorticity ω(x, 0) (``[row, col]`` = ``[y, x]``).  Its mean is
        removed (a periodic field has zero circulation).
    nu : float
        Kinematic viscosity ν (≥ 0).
    hyperviscosity : float
        ν_h ≥ 0 of the term ``−ν_h (−Δ)^p ω``.
    hyper_order : int
        p ≥ 2 of the hyperviscous term.
    drag : float
        Linear (Ekman) drag α ≥ 0.
    forcing : (n, n) ndarray, optional
        Steady vorticity forcing F(x) (e.g. :func:`band_forcing`).
    dealias : bool
        2/3-rule truncation (default True).
    scheme : {"ifrk4", "rk4"}
        Integrating-factor RK4 (linear terms exact) or fully explicit RK4.
    """

    def __init__(self, n: int, omega0: np.ndarray, *, nu: float = 0.0,
                 hyperviscosity: float = 0.0, hyper_order: int = 4, drag: float = 0.0,
                 forcing: np.ndarray | None = None, dealias: bool = True,
                 scheme: str = "ifrk4"):
        if not isinstance(n, (int, np.integer)) or n < 8 or n % 2:
            raise ValueError(f"n must be an even integer >= 8, got {n!r}")
        omega0 = np.asarray(omega0, dtype=np.float64)
        if omega0.shape != (n, n):
            raise ValueError(f"omega0 must have shape {(n, n)}, got {omega0.shape}")
        if not np.all(np.isfinite(omega0)):
            raise ValueError("omega0 contains NaN or inf")
        for name, val in (("nu", nu), ("hyperviscosity", hyperviscosity), ("drag", drag)):
            check_positive(val, name, allow_zero=True)
        if int(hyper_order) < 2:
            raise ValueError(f"hyper_order must be an integer >= 2, got {hyper_order!r}")
        if scheme not in ("ifrk4", "rk4"):
            raise ValueError(f"scheme must be 'ifrk4' or 'rk4', got {scheme!r}")
        self.n = int(n)
        self.nu, self.hyperviscosity, self.drag = float(nu), float(hyperviscosity), float(drag)
        self.hyper_order = int(hyper_order)
        self.scheme = scheme
        self.dealias = bool(dealias)
        ky, kx = _wavenumbers(self.n)
        self.kx, self.ky = kx, ky
        self.k2 = kx**2 + ky**2
        self._inv_k2 = np.where(self.k2 > 0, 1.0 / np.where(self.k2 > 0, self.k2, 1.0), 0.0)
        kcut = self.n / 3.0 if self.dealias else self.n / 2.0
        keep = (np.abs(kx) < kcut) & (np.abs(ky) < kcut)
        if not self.dealias:  # still drop the Nyquist modes (no real derivative there)
            keep &= (np.abs(kx) < self.n / 2) & (np.abs(ky) < self.n / 2)
        self._keep = keep
        #: linear operator L (multiplier of ω̂): −ν k² − ν_h k^{2p} − α
        self.linear = -(self.nu * self.k2 + self.hyperviscosity * self.k2**self.hyper_order
                        + self.drag)
        self._fhat = None
        if forcing is not None:
            forcing = np.asarray(forcing, dtype=np.float64)
            if forcing.shape != (n, n):
                raise ValueError(f"forcing must have shape {(n, n)}, got {forcing.shape}")
            self._fhat = self._fwd(forcing) * keep
            self._fhat[0, 0] = 0.0
        self.what = self._fwd(omega0) * keep
        self.what[0, 0] = 0.0
        self.t = 0.0
        self.steps = 0

    # -- transforms ---------------------------------------------------------------------------
    def _fwd(self, f: np.ndarray) -> np.ndarray:
        return sfft.rfft2(f, workers=_WORKERS)

    def _inv(self, fh: np.ndarray) -> np.ndarray:
        return sfft.irfft2(fh, s=(self.n, self.n), workers=_WORKERS)

    # -- fields -------------------------------------------------------------------------------
    def velocity_hat(self, what: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Spectral velocity ``(û, v̂)`` from ω̂: ψ̂ = ω̂/k², û = i k_y ψ̂, v̂ = −i k_x ψ̂."""
        what = self.what if what is None else what
        psih = what * self._inv_k2
        return 1j * self.ky * psih, -1j * self.kx * psih

    @property
    def omega(self) -> np.ndarray:
        """(n, n) vorticity ω at the current time."""
        return self._inv(self.what)

    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, n) velocity components ``(u, v)`` (along x = columns, y = rows)."""
        uh, vh = self.velocity_hat()
        return self._inv(uh), self._inv(vh)

    def divergence(self) -> np.ndarray:
        """(n, n) spectral divergence ``∂u/∂x + ∂v/∂y`` of the current velocity (round-off)."""
        uh, vh = self.velocity_hat()
        return self._inv(1j * self.kx * uh + 1j * self.ky * vh)

    def energy(self) -> float:
        """Kinetic energy ``E = ½ ⟨|u|²⟩`` (box average)."""
        u, v = self.velocity()
        return 0.5 * float(np.mean(u**2 + v**2))

    def enstrophy(self) -> float:
        """Enstrophy ``Z = ½ ⟨ω²⟩`` (box average)."""
        return 0.5 * float(np.mean(self.omega**2))

    def max_speed(self) -> float:
        u, v = self.velocity()
        return float(np.sqrt(np.max(u**2 + v**2)))

    def cfl_dt(self, cfl: float = 0.5) -> float:
        """Advective time step ``cfl · Δx / max|u|`` (Δx = 2π/n)."""
        return cfl * (2.0 * np.pi / self.n) / max(self.max_speed(), 1e-12)

    # -- right-hand side ----------------------------------------------------------------------
    def _nonlinear(self, what: np.ndarray) -> np.ndarray:
        """Dealiased ``−(u·∇ω)^`` (+ forcing)."""
        uh, vh = self.velocity_hat(what)
        u, v = self._inv(uh), self._inv(vh)
        wx, wy = self._inv(1j * self.kx * what), self._inv(1j * self.ky * what)
        nl = -self._fwd(u * wx + v * wy) * self._keep
        if self._fhat is not None:
            nl = nl + self._fhat
        return nl

    def _rhs(self, what: np.ndarray) -> np.ndarray:
        return self._nonlinear(what) + self.linear * what

    def step(self, dt: float, nsteps: int = 1) -> None:
        """Advance ``nsteps`` RK4 steps of size ``dt``."""
        check_positive(dt, "dt")
        w = self.what
        if self.scheme == "rk4":
            for _ in range(int(nsteps)):
                k1 = self._rhs(w)
                k2 = self._rhs(w + 0.5 * dt * k1)
                k3 = self._rhs(w + 0.5 * dt * k2)
                k4 = self._rhs(w + dt * k3)
                w = w + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:  # integrating factor: d/dt (e^{-Lt} ω̂) = e^{-Lt} N(ω̂)
            e1 = np.exp(0.5 * dt * self.linear)
            e2 = e1 * e1
            for _ in range(int(nsteps)):
                k1 = self._nonlinear(w)
                k2 = self._nonlinear(e1 * (w + 0.5 * dt * k1))
                k3 = self._nonlinear(e1 * w + 0.5 * dt * k2)
                k4 = self._nonlinear(e2 * w + dt * e1 * k3)
                w = e2 * w + dt / 6.0 * (e2 * k1 + 2 * e1 * (k2 + k3) + k4)
        w[0, 0] = 0.0
        self.what = w
        self.t += dt * int(nsteps)
        self.steps += int(nsteps)

    def advance(self, duration: float, *, cfl: float = 0.5) -> None:
        """Advance by ``duration`` with equal CFL-limited steps."""
        check_positive(duration, "duration", allow_zero=True)
        if duration == 0:
            return
        nsteps = max(1, math.ceil(duration / self.cfl_dt(cfl)))
        self.step(duration / nsteps, nsteps)


# ---------------------------------------------------------------------------------------------
# initial conditions, forcing, spectra
# ---------------------------------------------------------------------------------------------
def taylor_green(n: int, *, k: int = 1, amplitude: float = 1.0) -> np.ndarray:
    """Taylor–Green vorticity ``ω = 2 A k² sin(kx) sin(ky)`` on the ``n × n`` grid of ``[0, 2π)²``.

    ψ = A sin(kx) sin(ky) is an eigenfunction of Δ, so ``u·∇ω = 0`` and the
    field decays as ``exp(−2 ν k² t)`` (energy as ``exp(−4 ν k² t)``).
    """
    x = 2.0 * np.pi * np.arange(n) / n
    return 2.0 * amplitude * k**2 * np.sin(k * x)[None, :] * np.sin(k * x)[:, None]


def _spectral_field(n: int, k0: float, rng: np.random.Generator, *, band: bool = False,
                    width: float = 1.0) -> np.ndarray:
    ky, kx = np.fft.fftfreq(n, 1.0 / n)[:, None], np.fft.fftfreq(n, 1.0 / n)[None, :]
    k = np.hypot(kx, ky)
    if band:
        amp = np.exp(-0.5 * ((k - k0) / width) ** 2)
    else:  # vorticity spectrum k·E(k) with E(k) ∝ k⁴ exp(−2 (k/k0)²): |ω̂|² ∝ k² E(k)/k
        amp = np.sqrt(k**4 * np.exp(-2.0 * (k / k0) ** 2))
    amp[0, 0] = 0.0
    amp[k > n / 3] = 0.0
    phase = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
    return np.real(np.fft.ifft2(amp * phase))


def random_vorticity(n: int, *, k0: float = 8.0, urms: float = 1.0,
                     seed: int | np.random.Generator = 0) -> np.ndarray:
    """Random vorticity with energy spectrum ``E(k) ∝ k⁴ exp(−2 (k/k₀)²)``, rms speed ``urms``.

    The classic initial condition for decaying 2-D turbulence; phases from ``seed``.
    """
    check_positive(k0, "k0")
    check_positive(urms, "urms")
    rng = np.random.default_rng(seed)
    w = _spectral_field(n, k0, rng)
    s = VorticitySolver(n, w, dealias=True)
    u, v = s.velocity()
    return w * (urms / np.sqrt(np.mean(u**2 + v**2)))


def band_forcing(n: int, *, kf: float = 4.0, width: float = 1.0, amplitude: float = 1.0,
                 seed: int | np.random.Generator = 1) -> np.ndarray:
    """Steady large-scale vorticity forcing, a random field with spectrum in a band around ``kf``.

    Normalised to rms ``amplitude``.
    """
    check_positive(kf, "kf")
    rng = np.random.default_rng(seed)
    f = _spectral_field(n, kf, rng, band=True, width=width)
    return f * (amplitude / max(np.sqrt(np.mean(f**2)), 1e-300))


def velocity_spectrum(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shell-summed kinetic-energy spectrum of a periodic ``(n, n)`` velocity field.

    Returns ``k`` (integer shells 1 … n/2) and ``E(k)`` with ``Σ E(k) ≈ ½⟨|u|²⟩``.
    """
    n = u.shape[0]
    uh, vh = np.fft.fft2(u) / u.size, np.fft.fft2(v) / v.size
    ky, kx = np.fft.fftfreq(n, 1.0 / n)[:, None], np.fft.fftfreq(u.shape[1], 1.0 / u.shape[1])
    shell = np.rint(np.hypot(kx[None, :], ky)).astype(int)
    e = 0.5 * (np.abs(uh) ** 2 + np.abs(vh) ** 2)
    kmax = n // 2
    spec = np.bincount(shell.ravel(), weights=e.ravel(), minlength=kmax + 1)[: kmax + 1]
    return np.arange(1, kmax + 1), spec[1:]


def power_law_slope(k: np.ndarray, e: np.ndarray, kmin: float, kmax: float) -> float:
    """Least-squares slope of ``log E`` vs ``log k`` over ``kmin ≤ k ≤ kmax``."""
    sel = (k >= kmin) & (k <= kmax) & (e > 0)
    if sel.sum() < 3:
        raise ValueError(f"need >= 3 positive shells in [{kmin}, {kmax}], got {int(sel.sum())}")
    return float(np.polyfit(np.log(k[sel]), np.log(e[sel]), 1)[0])


# ---------------------------------------------------------------------------------------------
# particle image sequences
# ---------------------------------------------------------------------------------------------
@dataclass
class TurbulentSequence:
    """A particle-image sequence with per-pair truth.

    Attributes
    ----------
    frames : (T, H, W) float64
        Particle images in [0, 1].
    u, v : (T-1, H, W) float64
        Truth displacement of pair ``t → t+1`` at the pixel centres of frame
        ``t`` (Lagrangian, px/frame).
    u_euler, v_euler : (T-1, H, W) float64
        Eulerian velocity at mid-interval (px/frame).
    vorticity : (T-1, H, W) float64
        Eulerian vorticity ``∂v/∂x − ∂u/∂y`` at mid-interval (1/frame, spectral).
    info : dict
        Parameters, seed, frame interval, energy/enstrophy history, spectrum slope.
    """

    frames: np.ndarray
    u: np.ndarray
    v: np.ndarray
    u_euler: np.ndarray
    v_euler: np.ndarray
    vorticity: np.ndarray
    info: dict = field(default_factory=dict)

    def pair(self, t: int = 0) -> TurbulentPair:
        """Frames ``t, t+1`` and their truth as a :class:`TurbulentPair`."""
        if not 0 <= t < self.frames.shape[0] - 1:
            raise ValueError(f"pair index must be in [0, {self.frames.shape[0] - 2}], got {t}")
        return TurbulentPair(self.frames[t], self.frames[t + 1], self.u[t], self.v[t],
                             self.vorticity[t], dict(self.info, pair=t))


@dataclass
class TurbulentPair:
    """One image pair with truth (displacement px/frame and vorticity 1/frame)."""

    im1: np.ndarray
    im2: np.ndarray
    u: np.ndarray
    v: np.ndarray
    vorticity: np.ndarray
    info: dict = field(default_factory=dict)
    mask: np.ndarray | None = None


class _PeriodicSampler:
    """Periodic cubic-spline interpolation of a velocity snapshot at arbitrary pixel positions."""

    def __init__(self, u: np.ndarray, v: np.ndarray):
        self.cu = ndimage.spline_filter(u, order=3, mode="grid-wrap")
        self.cv = ndimage.spline_filter(v, order=3, mode="grid-wrap")

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        coords = np.vstack([y.ravel(), x.ravel()])
        kw = dict(order=3, mode="grid-wrap", prefilter=False)
        return (ndimage.map_coordinates(self.cu, coords, **kw).reshape(x.shape),
                ndimage.map_coordinates(self.cv, coords, **kw).reshape(x.shape))


def _rk4_positions(x, y, s0, sh, s1, h):
    """One RK4 step of ``dx/dt = u(x, t)`` with snapshots at t, t+h/2, t+h."""
    k1 = s0(x, y)
    k2 = sh(x + 0.5 * h * k1[0], y + 0.5 * h * k1[1])
    k3 = sh(x + 0.5 * h * k2[0], y + 0.5 * h * k2[1])
    k4 = s1(x + h * k3[0], y + h * k3[1])
    return (x + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
            y + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))


def turbulent_sequence(n_frames: int = 2, *, n: int = 256, seed: int = 0,
                       max_displacement: float = 3.5, k0: float = 6.0, nu: float = 0.0,
                       hyperviscosity: float | None = None, hyper_order: int = 4,
                       drag: float = 0.0, forcing: float = 0.0, kf: float = 4.0,
                       spinup: float = 1.0, particle_density: float = 0.1,
                       particle_diameter: float = 3.0, diameter_std: float = 0.6,
                       margin: int = 16, rk_steps_per_frame: int = 2, cfl: float = 0.5,
                       noise: float = 0.0) -> TurbulentSequence:
    """Particle images of decaying (or forced) 2-D turbulence, deterministic from ``seed``.

    Parameters
    ----------
    n_frames : int
        Number of frames T ≥ 2 (T − 1 pairs).
    n : int
        Image (and simulation box) size, px; the periodic box is the image.
    seed : int
        Seeds the initial vorticity, forcing phases, particle positions and noise.
    max_displacement : float
        Target maximum displacement of the first pair, px (sets the frame interval).
    k0 : float
        Peak wavenumber of the initial energy spectrum (box wavenumbers).
    nu, hyperviscosity, hyper_order, drag : float
        Dissipation (non-dimensional); ``hyperviscosity=None`` chooses ν_h so
        that the hyperviscous damping rate at the dealiasing cut-off is 20
        (per non-dimensional time unit, rms speed ≈ 1).
    forcing, kf : float
        rms amplitude and wavenumber of a steady band forcing (0 = decaying).
    spinup : float
        Non-dimensional time integrated before the first frame (the rms speed
        starts at 1, so ``spinup · k0`` is about the number of eddy turnovers).
    particle_density : float
        Particles per px².
    particle_diameter, diameter_std : float
        Mean and standard deviation of the particle image diameters, px.
    margin : int
        Particles are seeded in a margin of this many px around the view too.
    rk_steps_per_frame : int
        RK4 steps of the particle/truth advection per frame interval.
    cfl : float
        Courant number of the flow solver.
    noise : float
        Standard deviation of additive Gaussian noise (gray values in [0, 1]).

    Returns
    -------
    TurbulentSequence
    """
    if int(n_frames) < 2:
        raise ValueError(f"n_frames must be >= 2, got {n_frames!r}")
    check_positive(max_displacement, "max_displacement")
    check_positive(particle_density, "particle_density")
    check_positive(particle_diameter, "particle_diameter")
    check_positive(noise, "noise", allow_zero=True)
    from ..imaging.synthetic import render_particles

    n_frames, n = int(n_frames), int(n)
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**63 - 1, size=4)
    omega0 = random_vorticity(n, k0=k0, urms=1.0, seed=int(seeds[0]))
    if hyperviscosity is None:
        hyperviscosity = 20.0 / (n / 3.0) ** (2 * hyper_order)
    f = band_forcing(n, kf=kf, amplitude=forcing, seed=int(seeds[1])) if forcing > 0 else None
    solver = VorticitySolver(n, omega0, nu=nu, hyperviscosity=hyperviscosity,
                             hyper_order=hyper_order, drag=drag, forcing=f)
    solver.advance(spinup, cfl=cfl)
    # frame interval from the target maximum displacement; px per box unit = n / 2π
    scale = n / (2.0 * np.pi)
    dt_frame = max_displacement / (solver.max_speed() * scale)
    h = dt_frame / int(rk_steps_per_frame)  # particle RK4 step (in box time)
    sub = max(1, math.ceil(0.5 * h / solver.cfl_dt(cfl)))  # solver steps per half RK4 step
    k_solver = 0.5 * h / sub

    def snapshot():
        uu, vv = solver.velocity()
        return _PeriodicSampler(uu * scale * dt_frame, vv * scale * dt_frame)  # px per frame

    # particles in the view plus a margin (periodic velocity lookup, so they stream in)
    side = n + 2 * margin
    npart = int(round(particle_density * side * side))
    px = rng.uniform(-margin - 0.5, n + margin - 0.5, npart)
    py = rng.uniform(-margin - 0.5, n + margin - 0.5, npart)
    diam = np.clip(particle_diameter + diameter_std * rng.standard_normal(npart),
                   0.5 * particle_diameter, None)
    inten = rng.uniform(0.6, 1.0, npart)
    noise_rng = np.random.default_rng(int(seeds[2]))

    def render(xp, yp):
        vis = (xp > -margin) & (xp < n + margin - 1) & (yp > -margin) & (yp < n + margin - 1)
        im = render_particles((n, n), xp[vis], yp[vis], diameter=diam[vis],
                              intensity=inten[vis])
        im = np.asarray(im, dtype=np.float64)
        if noise > 0:
            im = im + noise * noise_rng.standard_normal(im.shape)
        return np.clip(im, 0.0, 1.0)

    def _euler(t):  # Eulerian truth at mid-interval
        uu, vv = solver.velocity()
        eu[t], ev[t] = uu * scale * dt_frame, vv * scale * dt_frame
        ew[t] = solver.omega * dt_frame

    gy, gx = np.mgrid[0:n, 0:n].astype(np.float64)
    hstep = 1.0 / int(rk_steps_per_frame)  # RK4 step in frame units (velocities are px/frame)
    frames = np.empty((n_frames, n, n))
    shp = (n_frames - 1, n, n)
    tu, tv, eu, ev, ew = (np.empty(shp) for _ in range(5))
    energy, enstrophy = [solver.energy()], [solver.enstrophy()]
    frames[0] = render(px, py)
    s0 = snapshot()
    for t in range(n_frames - 1):
        qx, qy = gx.copy(), gy.copy()
        nrk = int(rk_steps_per_frame)
        for r in range(nrk):
            solver.step(k_solver, sub)
            sh = snapshot()
            if 2 * r + 1 == nrk:  # snapshot index 2r+1 of 2·nrk is mid-interval
                _euler(t)
            solver.step(k_solver, sub)
            s1 = snapshot()
            if 2 * r + 2 == nrk:
                _euler(t)
            px, py = _rk4_positions(px, py, s0, sh, s1, hstep)
            qx, qy = _rk4_positions(qx, qy, s0, sh, s1, hstep)
            s0 = s1
        tu[t], tv[t] = qx - gx, qy - gy
        frames[t + 1] = render(px, py)
        energy.append(solver.energy())
        enstrophy.append(solver.enstrophy())
    uu, vv = solver.velocity()
    ks, es = velocity_spectrum(uu, vv)
    try:
        slope = power_law_slope(ks, es, 2.0 * k0, n / 6.0)
    except ValueError:
        slope = float("nan")
    info = dict(seed=seed, n=n, n_frames=n_frames, dt_frame=dt_frame, k0=k0, nu=nu,
                hyperviscosity=hyperviscosity, hyper_order=hyper_order, drag=drag,
                forcing=forcing, spinup=spinup, particles=npart,
                particle_density=particle_density, particle_diameter=particle_diameter,
                energy=np.array(energy), enstrophy=np.array(enstrophy),
                spectrum_slope=slope, spectrum_range=(2.0 * k0, n / 6.0),
                max_truth=float(np.max(np.hypot(tu[0], tv[0]))),
                solver_steps=solver.steps)
    logger.info("turbulent sequence: %d frames, %d px, dt_frame=%.4g, slope %.2f",
                n_frames, n, dt_frame, slope)
    return TurbulentSequence(frames, tu, tv, eu, ev, ew, info)


def cemagref_like_pair(*, seed: int = 2006, n: int = 256, **options) -> TurbulentPair:
    """A "Cemagref-like" turbulent pair: 256², maximum displacement ≈ 3.5 px.

    Decaying 2-D turbulence (initial spectral peak k₀ = 6, rms speed 1, spun
    up for one time unit ≈ 6 eddy turnovers, hyperviscosity), dense particle
    images (0.1 particles/px², diameter 3 ± 0.6 px, like the DNS pair), truth
    = Lagrangian displacement of the frame-1 pixel centres.  Deterministic
    from ``seed``; ``options`` are passed to :func:`turbulent_sequence`.
    """
    return turbulent_sequence(2, n=n, seed=seed, **options).pair(0)


def cemagref_like_sequence(n_frames: int = 100, *, seed: int = 2006, n: int = 256,
                           **options) -> TurbulentSequence:
    """A 100-frame turbulent particle-image sequence (flow family of :func:`cemagref_like_pair`)."""
    return turbulent_sequence(n_frames, n=n, seed=seed, **options)
