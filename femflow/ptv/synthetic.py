"""Ground-truth particle sets for PTV: a 2-D impinging jet and a 3-D jet shear flow.

The thesis (§4.2.3) evaluates variational PTV on the VSJ standard images
301 (2-D impinging jet, ≈ 4,150 particles, ≤ 10 px/frame, 10 frames) and
331 (3-D jet shear flow, ≈ 3,500 particles).  Those files are not
redistributable, so this module builds *analogous* sets from analytic,
divergence-free flows with known particle identities:

* :func:`impinging_jet_2d` — a Gaussian jet falling onto a wall at the
  bottom of a 256 × 256 px view and spreading sideways (stream function
  ``ψ = F(x) G(y)``), recorded in a light sheet: particles carry an
  out-of-plane coordinate z, an out-of-plane velocity makes some of them
  leave or enter the sheet between frames, and the in-plane velocity varies
  slightly across the sheet thickness, so the 2-D projection is *not*
  exactly a smooth 2-D field — the two error sources the thesis names
  (lost particles and "crossing" particles, Fig. 4.27).
* :func:`jet_shear_3d` — a round swirling jet along x with a transverse
  shear layer, in a 256³ voxel volume.

Both integrate particle paths with RK4 through the steady field (so
displacements are true Lagrangian displacements, not ``u Δt``), return
the visible particles of each frame with their identity numbers, and
:func:`true_targets` turns identities into the ground-truth matching.
:func:`remove_random` deletes a fraction of the particles of a frame, as
in Table 4.5.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf

__all__ = [
    "ParticleSet",
    "impinging_jet_2d",
    "jet_shear_3d",
    "true_targets",
    "remove_random",
    "rigid_motion",
    "advect",
    "vortex_jet_2d",
    "abc_flow_3d",
    "turbulence_2d",
    "kinematic_turbulence_3d",
]


@dataclass(frozen=True)
class ParticleSet:
    """Particle positions of a sequence with known identities.

    Attributes
    ----------
    frames : list of (N_k, d) float arrays
        visible particle positions (x, y[, z]) of frame k.
    ids : list of (N_k,) int arrays
        identity of each particle; the same id in two frames is the same
        physical particle.
    velocity : callable
        ``velocity(p) -> (n, d)`` steady Eulerian velocity (px/frame) at
        positions ``p`` (n, d) (in 2-D: the in-plane velocity at z = 0).
    shape : tuple
        extent of the view (2-D: (H, W) in pixels; 3-D: (X, Y, Z) voxels).
    info : dict
        generation parameters.
    """

    frames: list
    ids: list
    velocity: Callable
    shape: tuple
    info: dict = field(default_factory=dict)

    def pair(self, k1: int, k2: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(points1, points2, true_target)`` for frames k1 → k2."""
        return self.frames[k1], self.frames[k2], true_targets(self.ids[k1], self.ids[k2])


def true_targets(ids1: np.ndarray, ids2: np.ndarray) -> np.ndarray:
    """Ground-truth matching from particle identities.

    Returns
    -------
    (N1,) int array: index into frame 2 of the same particle, or -1 if it
    is not visible in frame 2.
    """
    ids1 = np.asarray(ids1)
    ids2 = np.asarray(ids2)
    order = np.argsort(ids2, kind="stable")
    pos = np.searchsorted(ids2[order], ids1)
    pos = np.clip(pos, 0, max(len(ids2) - 1, 0))
    out = np.full(len(ids1), -1, dtype=np.int64)
    if len(ids2):
        hit = ids2[order][pos] == ids1
        out[hit] = order[pos[hit]]
    return out


def remove_random(points: np.ndarray, ids: np.ndarray, fraction: float, *,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Delete a random ``fraction`` of the particles of one frame (Table 4.5)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"fraction must be in [0, 1), got {fraction}")
    keep = rng.random(len(points)) >= fraction
    return points[keep], ids[keep]


def _rk4(vel: Callable, p: np.ndarray, dt: float, nsub: int) -> np.ndarray:
    h = dt / nsub
    for _ in range(nsub):
        k1 = vel(p)
        k2 = vel(p + 0.5 * h * k1)
        k3 = vel(p + 0.5 * h * k2)
        k4 = vel(p + h * k3)
        p = p + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return p


# --------------------------------------------------------------------------- 2-D jet

def _jet2d_velocity(*, width: float, wall: float, x0: float, sigma: float, delta: float,
                    umax: float) -> Callable:
    """Impinging jet from ψ = F(x) G(y): u = F G', v = -F' G (image axes, y down)."""
    # v_jet = U exp(-(x-x0)^2 / 2σ^2) far from the wall; peak of |u| ≈ U σ √(π/2) / δ
    c = sigma * np.sqrt(np.pi / 2.0)
    peak_u = c / delta
    U = umax / max(1.0, peak_u)

    def vel(p: np.ndarray) -> np.ndarray:
        x, y = p[:, 0], p[:, 1]
        s = np.clip(wall - y, 0.0, None)
        g = 1.0 - np.exp(-s / delta)
        dg = -np.exp(-s / delta) / delta            # dG/dy
        F = -U * c * erf((x - x0) / (np.sqrt(2.0) * sigma))
        dF = -U * np.exp(-((x - x0) ** 2) / (2.0 * sigma**2))
        return np.stack([F * dg, -dF * g], axis=1)

    return vel


def impinging_jet_2d(*, n_particles: int = 4150, n_frames: int = 10, size: int = 768,
                     max_displacement: float = 10.0, sheet_loss: float = 0.025,
                     depth_shear: float = 0.04, x_jet: float = 0.75, sigma_jet: float = 0.08,
                     seed: int = 0) -> ParticleSet:
    """2-D impinging jet in a light sheet (analogue of VSJ 301).

    Parameters
    ----------
    n_particles : int
        mean number of visible particles per frame in the ``size``² view.
    n_frames : int
        number of frames (the thesis: 10).
    size : int
        view is ``size × size`` px; the wall is at the bottom row.
    max_displacement : float
        peak in-plane speed, px/frame (the thesis: ≤ 10).
    sheet_loss : float
        approximate fraction of particles that leave the light sheet per
        frame (out-of-plane motion); the same number enter.
    depth_shear : float
        relative change of the in-plane velocity across the sheet
        (u(z) = u₀ (1 + depth_shear · z), z ∈ [-1, 1]) — the 3-D
        projection effect that lets particles "cross" in 2-D.
    seed : int
        random seed.
    """
    rng = np.random.default_rng(seed)
    W = H = float(size)
    vel2 = _jet2d_velocity(width=W, wall=H - 0.5, x0=x_jet * W, sigma=sigma_jet * W,
                           delta=0.18 * H, umax=max_displacement)
    # scale to the requested peak speed (the analytic peak estimate is only approximate)
    gx, gy = np.meshgrid(np.linspace(0, W - 1, 129), np.linspace(0, H - 1, 129))
    g = np.stack([gx.ravel(), gy.ravel()], axis=1)
    peak = np.max(np.linalg.norm(vel2(g), axis=1))
    scale = max_displacement / peak

    def velocity(p: np.ndarray) -> np.ndarray:
        return scale * vel2(p[:, :2])

    # out-of-plane velocity: smooth, |w| ~ 2 sheet_loss half-thicknesses per frame
    kx, ky = 2 * np.pi / W * 1.5, 2 * np.pi / H * 1.0

    def vel3(p: np.ndarray) -> np.ndarray:
        uv = velocity(p) * (1.0 + depth_shear * p[:, 2:3])
        w = 4.0 * sheet_loss * np.sin(kx * p[:, 0] + 0.3) * np.cos(ky * p[:, 1] - 0.2)
        return np.concatenate([uv, w[:, None]], axis=1)

    # the seeding pool covers 10 frames of travel, so sets with n_frames <= 10 share frames
    nt = max(n_frames, 10)
    travel = max_displacement * (nt - 1) + 5.0
    lo = np.array([-travel, -travel, -1.0 - 4 * sheet_loss * nt])
    hi = np.array([W + travel, H, 1.0 + 4 * sheet_loss * nt])
    vol_view = W * H * 2.0
    n_pool = int(round(n_particles * np.prod(hi - lo) / vol_view))
    p = lo + (hi - lo) * rng.random((n_pool, 3))
    ids = np.arange(n_pool)
    frames, idl = [], []
    for k in range(n_frames):
        if k:
            p = _rk4(vel3, p, 1.0, 8)
        vis = ((p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)
               & (np.abs(p[:, 2]) <= 1.0))
        frames.append(np.ascontiguousarray(p[vis, :2]))
        idl.append(ids[vis].copy())
    info = dict(kind="impinging-jet-2d", n_particles=n_particles, size=size,
                max_displacement=max_displacement, sheet_loss=sheet_loss,
                depth_shear=depth_shear, seed=seed)
    return ParticleSet(frames=frames, ids=idl, velocity=velocity, shape=(size, size), info=info)


# --------------------------------------------------------------------------- 3-D jet shear

def jet_shear_3d(*, n_particles: int = 3500, n_frames: int = 4, size: int = 256,
                 max_displacement: float = 6.0, seed: int = 0) -> ParticleSet:
    """Swirling round jet along x with a transverse shear layer (analogue of VSJ 331).

    Velocity (voxels/frame), with r the distance from the jet axis (y, z) =
    (c, c), σ = 0.18·size:

    ``u = U_j exp(-r²/2σ²) + U_s tanh((y - c)/ℓ)``,
    ``(v, w) = Ω exp(-r²/2σ²) (-(z - c), y - c)``.

    u depends on (y, z) only and the swirl on r only, so div u = 0.  The
    peak speed is scaled to ``max_displacement``.
    """
    rng = np.random.default_rng(seed)
    L = float(size)
    c = 0.5 * (L - 1)
    sig = 0.18 * L
    ell = 0.12 * L
    Uj, Us, Om = 1.0, 0.45, 1.2 / sig

    def raw(p: np.ndarray) -> np.ndarray:
        y, z = p[:, 1] - c, p[:, 2] - c
        gauss = np.exp(-(y**2 + z**2) / (2 * sig**2))
        u = Uj * gauss + Us * np.tanh(y / ell)
        return np.stack([u, -Om * gauss * z, Om * gauss * y], axis=1)

    g = np.linspace(0, L - 1, 33)
    G = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    scale = max_displacement / np.max(np.linalg.norm(raw(G), axis=1))

    def velocity(p: np.ndarray) -> np.ndarray:
        return scale * raw(p)

    nt = max(n_frames, 4)       # pool covers 4 frames of travel: sets share frames
    travel = max_displacement * (nt - 1) + 5.0
    lo = np.array([-travel, -travel, -travel])
    hi = np.array([L + travel, L + travel, L + travel])
    n_pool = int(round(n_particles * np.prod(hi - lo) / L**3))
    p = lo + (hi - lo) * rng.random((n_pool, 3))
    ids = np.arange(n_pool)
    frames, idl = [], []
    for k in range(n_frames):
        if k:
            p = _rk4(velocity, p, 1.0, 8)
        vis = np.all((p >= 0) & (p <= L - 1), axis=1)
        frames.append(np.ascontiguousarray(p[vis]))
        idl.append(ids[vis].copy())
    info = dict(kind="jet-shear-3d", n_particles=n_particles, size=size,
                max_displacement=max_displacement, seed=seed)
    return ParticleSet(frames=frames, ids=idl, velocity=velocity, shape=(size,) * 3, info=info)


def rigid_motion(points: np.ndarray, *, shift=None, angle: float = 0.0,
                 center=None) -> np.ndarray:
    """Translate and (2-D: rotate by ``angle`` rad; 3-D: about z) a point set."""
    p = np.asarray(points, dtype=float)
    d = p.shape[1]
    cen = p.mean(axis=0) if center is None else np.asarray(center, float)
    R = np.eye(d)
    ca, sa = np.cos(angle), np.sin(angle)
    R[:2, :2] = [[ca, -sa], [sa, ca]]
    out = (p - cen) @ R.T + cen
    if shift is not None:
        out = out + np.asarray(shift, float)
    return out


# --------------------------------------------------------------------------- generic advection

def advect(velocity: Callable, *, shape: tuple, n_particles: int, n_frames: int = 2,
           loss: float = 0.0, margin: float | None = None, substeps: int = 8,
           seed: int = 0, info: dict | None = None) -> ParticleSet:
    """Particles advected by a steady velocity field through a 2-D or 3-D view.

    Particles are seeded uniformly in the view enlarged by ``margin`` on every
    side (so particles stream in and out across the borders), integrated with
    RK4 (``substeps`` per frame) and, in every frame independently, a random
    fraction ``loss`` of the particles is invisible (dropped detections,
    out-of-plane or out-of-volume loss; they reappear later, as unmatched
    newcomers do).

    Parameters
    ----------
    velocity : callable
        ``velocity(p) -> (n, d)`` in view units per frame at positions (n, d).
    shape : tuple of float
        extent of the view along (x, y[, z]); the view is [0, shape_j − 1].
    n_particles : int
        mean number of visible particles per frame before losses.
    n_frames : int
        number of frames.
    loss : float
        fraction of particles invisible per frame, in [0, 1).
    margin : float, optional
        seeding margin (default: the largest speed on a coarse grid times
        ``n_frames`` plus 2).
    seed : int
        random seed.
    """
    if not 0.0 <= loss < 1.0:
        raise ValueError(f"loss must be in [0, 1), got {loss}")
    ext = np.asarray(shape, float) - 1.0
    d = ext.size
    if d not in (2, 3):
        raise ValueError(f"shape must have 2 or 3 entries, got {shape}")
    rng = np.random.default_rng(seed)
    if margin is None:
        g = np.stack(np.meshgrid(*[np.linspace(0, e, 17) for e in ext], indexing="ij"),
                     axis=-1).reshape(-1, d)
        margin = float(np.max(np.linalg.norm(velocity(g), axis=1))) * max(n_frames, 2) + 2.0
    lo, hi = -margin * np.ones(d), ext + margin
    n_pool = int(round(n_particles * np.prod(hi - lo) / np.prod(ext)))
    p = lo + (hi - lo) * rng.random((n_pool, d))
    ids = np.arange(n_pool)
    frames, idl = [], []
    for k in range(n_frames):
        if k:
            p = _rk4(velocity, p, 1.0, substeps)
        vis = np.all((p >= 0) & (p <= ext), axis=1) & (rng.random(n_pool) >= loss)
        frames.append(np.ascontiguousarray(p[vis]))
        idl.append(ids[vis].copy())
    meta = dict(kind="advected", n_particles=n_particles, loss=loss, seed=seed)
    meta.update(info or {})
    return ParticleSet(frames=frames, ids=idl, velocity=velocity, shape=tuple(shape), info=meta)


def _advect_scaled(raw: Callable, shape: tuple, max_displacement: float, kind: str,
                   **options) -> ParticleSet:
    """:func:`advect` through ``raw`` scaled so that its peak speed over ``shape`` is
    ``max_displacement`` (sampled on a 65² / 25³ grid)."""
    n = 65 if len(shape) == 2 else 25
    g = np.stack(np.meshgrid(*[np.linspace(0, s - 1, n) for s in shape], indexing="ij"),
                 axis=-1).reshape(-1, len(shape))
    scale = max_displacement / np.max(np.linalg.norm(raw(g), axis=1))

    def velocity(p):
        return scale * raw(p)

    return advect(velocity, shape=shape, info=dict(kind=kind, max_displacement=max_displacement),
                  **options)


def vortex_jet_2d(*, size: int = 512, max_displacement: float = 8.0, n_particles: int = 4000,
                  n_frames: int = 2, loss: float = 0.05, seed: int = 0) -> ParticleSet:
    """A Lamb–Oseen vortex plus a sinusoidal jet in a ``size²`` px view.

    ``u = U_j cos(2π y / L) + u_vortex``, ``v = u_vortex`` with the vortex
    (core radius 0.12 L) at (0.4 L, 0.55 L); both parts are divergence-free.
    The peak speed is scaled to ``max_displacement`` px/frame.  This flow is
    not used to tune any default (a held-out flow for the large-displacement
    criteria).
    """
    L = float(size)
    xc, yc, rc = 0.4 * L, 0.55 * L, 0.12 * L

    def raw(p):
        x, y = p[:, 0] - xc, p[:, 1] - yc
        r2 = x * x + y * y + 1e-12
        ut = (1.0 - np.exp(-r2 / rc**2)) / r2       # Lamb–Oseen: u_θ / r
        jet = 0.6 * np.cos(2 * np.pi * p[:, 1] / L)
        return np.stack([jet - 2.5 * rc * ut * y, 2.5 * rc * ut * x], axis=1)

    return _advect_scaled(raw, (size, size), max_displacement, "vortex-jet-2d",
                          n_particles=n_particles, n_frames=n_frames, loss=loss, seed=seed)


def abc_flow_3d(*, size: int = 256, max_displacement: float = 8.0, n_particles: int = 10000,
                n_frames: int = 2, loss: float = 0.10, seed: int = 0) -> ParticleSet:
    """Arnold–Beltrami–Childress flow (A, B, C) = (1, 0.8, 0.6), one period per view.

    ``u = A sin kz + C cos ky, v = B sin kx + A cos kz, w = C sin ky + B cos kx``
    (k = 2π / size): divergence-free, chaotic streamlines, a Beltrami field
    (curl u = k u).  Peak speed scaled to ``max_displacement`` voxels/frame.
    A held-out 3-D flow for the large-displacement criteria.
    """
    k = 2 * np.pi / float(size)
    A, B, C = 1.0, 0.8, 0.6

    def raw(p):
        x, y, z = p[:, 0] * k, p[:, 1] * k, p[:, 2] * k
        return np.stack([A * np.sin(z) + C * np.cos(y), B * np.sin(x) + A * np.cos(z),
                         C * np.sin(y) + B * np.cos(x)], axis=1)

    return _advect_scaled(raw, (size,) * 3, max_displacement, "abc-flow-3d",
                          n_particles=n_particles, n_frames=n_frames, loss=loss, seed=seed)


# --------------------------------------------------------------------------- DNS turbulence

def turbulence_2d(*, n_frames: int = 5, box: int = 512, view: int = 384,
                  particle_density: float = 0.015, max_displacement: float = 8.0,
                  loss: float = 0.03, k0: float = 6.0, spinup: float = 1.0,
                  rk_steps_per_frame: int = 4, seed: int = 0) -> ParticleSet:
    """Particles advected through femflow's 2-D turbulence DNS (time-resolved).

    Decaying 2-D turbulence (:class:`femflow.flows.turbulence.VorticitySolver`,
    pseudo-spectral, hyperviscosity, spectral peak ``k0``, spun up for
    ``spinup`` time units) on a periodic ``box²`` px domain; the frame
    interval makes the peak speed of the first frame ``max_displacement``
    px/frame.  Particles are seeded uniformly over the whole box and advected
    with RK4 through the *time-resolved* velocity (snapshots at the RK4 stage
    times, periodic cubic-spline interpolation), so the flow evolves between
    frames.  The camera sees the central ``view²`` px: particles stream in
    and out across its borders, and in every frame a random fraction
    ``loss`` is invisible (out-of-plane loss / missed detections).

    Returns
    -------
    ParticleSet
        frames (x, y) in view pixels, identities, ``velocity`` = the
        Eulerian velocity of the last snapshot (px/frame), ``info`` with the
        frame interval and the DNS parameters.
    """
    from ..flows import turbulence as tb

    if not 0 < view < box:
        raise ValueError(f"view must be in (0, box) (particles wrap around the periodic box "
                         f"outside the view), got view={view}, box={box}")
    if not 0.0 <= loss < 1.0:
        raise ValueError(f"loss must be in [0, 1), got {loss}")
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**63 - 1, size=2)
    omega0 = tb.random_vorticity(box, k0=k0, urms=1.0, seed=int(seeds[0]))
    solver = tb.VorticitySolver(box, omega0, hyperviscosity=20.0 / (box / 3.0) ** 8,
                                hyper_order=4)
    solver.advance(spinup, cfl=0.5)
    scale = box / (2.0 * np.pi)
    dt_frame = max_displacement / (solver.max_speed() * scale)
    h = dt_frame / int(rk_steps_per_frame)
    sub = max(1, int(np.ceil(0.5 * h / solver.cfl_dt(0.5))))
    k_solver = 0.5 * h / sub

    def snapshot():
        uu, vv = solver.velocity()
        return tb._PeriodicSampler(uu * scale * dt_frame, vv * scale * dt_frame)

    npart = int(round(particle_density * box * box))
    px = rng.uniform(-0.5, box - 0.5, npart)
    py = rng.uniform(-0.5, box - 0.5, npart)
    off = 0.5 * (box - view)
    ids = np.arange(npart)
    frames, idl = [], []

    def record():
        x = np.mod(px + 0.5, box) - 0.5 - off
        y = np.mod(py + 0.5, box) - 0.5 - off
        vis = ((x >= 0) & (x <= view - 1) & (y >= 0) & (y <= view - 1)
               & (rng.random(npart) >= loss))
        frames.append(np.ascontiguousarray(np.stack([x[vis], y[vis]], axis=1)))
        idl.append(ids[vis].copy())

    record()
    s0 = snapshot()
    hstep = 1.0 / int(rk_steps_per_frame)
    for _ in range(int(n_frames) - 1):
        for _r in range(int(rk_steps_per_frame)):
            solver.step(k_solver, sub)
            sh = snapshot()
            solver.step(k_solver, sub)
            s1 = snapshot()
            px, py = tb._rk4_positions(px, py, s0, sh, s1, hstep)
            s0 = s1
        record()
    last = s0

    def velocity(p: np.ndarray) -> np.ndarray:
        u, v = last(p[:, 0] + off, p[:, 1] + off)
        return np.stack([u, v], axis=1)

    info = dict(kind="turbulence-2d", box=box, view=view, particle_density=particle_density,
                max_displacement=max_displacement, loss=loss, k0=k0, spinup=spinup,
                dt_frame=dt_frame, seed=seed)
    return ParticleSet(frames=frames, ids=idl, velocity=velocity, shape=(view, view),
                       info=info)


def kinematic_turbulence_3d(*, size: int = 256, max_displacement: float = 8.0,
                            n_particles: int = 10000, n_frames: int = 2, loss: float = 0.10,
                            n_modes: int = 64, k_range: tuple = (1.0, 4.0), seed: int = 0
                            ) -> ParticleSet:
    """Kinematic-simulation turbulence: random divergence-free Fourier modes, E(k) ∝ k^(-5/3).

    ``u(x) = Σ_m a_m cos(k_m·x) + b_m sin(k_m·x)`` with random directions of
    k_m, |k_m| log-spaced over ``k_range`` periods per view, and a_m, b_m
    random vectors orthogonal to k_m (so div u = 0 mode by mode) with
    amplitudes √(E(k) Δk), E ∝ k^(-5/3) (Fung et al. 1992).  Steady and
    frozen, but with a broadband multi-scale structure; peak speed scaled to
    ``max_displacement``.  A held-out 3-D flow for the PTV criteria.
    """
    rng = np.random.default_rng(seed)
    km = np.geomspace(k_range[0], k_range[1], n_modes)
    dk = np.gradient(km)
    amp = np.sqrt(km ** (-5.0 / 3.0) * dk)
    dirs = rng.normal(size=(n_modes, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    kvec = dirs * (2 * np.pi * km / float(size))[:, None]

    def ortho(v):
        v = v - np.sum(v * dirs, axis=1, keepdims=True) * dirs
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    a = ortho(rng.normal(size=(n_modes, 3))) * amp[:, None]
    b = ortho(rng.normal(size=(n_modes, 3))) * amp[:, None]

    def raw(p):
        ph = p @ kvec.T
        return np.cos(ph) @ a + np.sin(ph) @ b

    return _advect_scaled(raw, (size,) * 3, max_displacement, "kinematic-turbulence-3d",
                          n_particles=n_particles, n_frames=n_frames, loss=loss, seed=seed)
