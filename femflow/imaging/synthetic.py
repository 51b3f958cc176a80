"""Synthetic particle images and passive-scalar textures with known motion.

Particle model: a particle at (x_p, y_p) is the Gaussian
``I0 · exp(−|x − p|² / (2σ²))`` with ``σ = d/4``, where ``d`` (``diameter``)
is the usual PIV e⁻² diameter (the intensity drops to e⁻² I0 at radius
d/2).  A pixel records the *mean of that Gaussian over its unit square*
(pixel-integrated, computed exactly by differences of ``erf``), so sub-pixel
positions and small particles are rendered without bias: the intensity
centroid of an isolated particle is its true centre, and its second moment
is ``σ² + 1/12`` per axis (Gaussian ⊗ unit box).

Axes: x = column, y = row pointing down, pixel centres at integer
coordinates (pixel (r, c) covers ``[c − ½, c + ½] × [r − ½, r + ½]``).

:func:`make_pair` seeds particles uniformly at random (also in a margin
around the image, so that nothing is missing near the borders after the
motion), moves them by a displacement ``d`` (frame-2 position
``p + d(p)``) and renders both frames; :func:`scalar_texture_pair` advects
a smooth random texture instead (the thesis' synthetic combustion case,
§4.1.4).  Fixed ``seed`` → identical output.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import erf

from .._validate import check_positive, check_range

__all__ = ["SyntheticPair", "render_particles", "make_pair", "scalar_texture_pair",
           "gaussian_patch"]

_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class SyntheticPair:
    """A synthetic image pair with its ground truth.

    Attributes
    ----------
    im1, im2 : (H, W) float64
        Frames I₁, I₂.
    u, v : (H, W) float64
        True displacement (px/frame) at the frame-1 pixel centres.
    particles1 : (N, 2) float64 or None
        Frame-1 particle positions (x, y), including those in the margin
        outside the image.
    particles2 : (N, 2) float64 or None
        Where each frame-1 particle is in frame 2 (``p + d(p)``), also for
        particles removed from frame 2 (see ``meta["visible2"]``).
    meta : dict
        Generation parameters and extras: ``visible2`` (N,) bool,
        ``added2`` (k, 2) positions of particles that appear only in frame 2,
        ``inside1`` (N,) bool, ``z1``/``z2`` (light sheet), ``diameters``,
        ``intensities``, ``illumination`` ((H, W) field added to frame 2 or
        None), ``seed``.
    """

    im1: np.ndarray
    im2: np.ndarray
    u: np.ndarray
    v: np.ndarray
    particles1: np.ndarray | None = None
    particles2: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


def _shape(shape) -> tuple[int, int]:
    try:
        H, W = (int(s) for s in shape)
    except (TypeError, ValueError):
        raise TypeError(f"shape must be a pair of ints (H, W), got {shape!r}") from None
    if H < 2 or W < 2:
        raise ValueError(f"shape must be at least (2, 2), got {(H, W)}")
    return H, W


def _displacement_fn(displacement) -> Callable:
    if hasattr(displacement, "displacement") and callable(displacement.displacement):
        return displacement.displacement
    if callable(displacement):
        return displacement
    raise TypeError("displacement must be a callable (x, y) -> (dx, dy) or a flow with a "
                    ".displacement(x, y) method (femflow.flows), "
                    f"got {type(displacement).__name__}")


def _eval_displacement(fn, x, y):
    dx, dy = fn(x, y)
    dx = np.broadcast_to(np.asarray(dx, dtype=np.float64), np.shape(x)).copy()
    dy = np.broadcast_to(np.asarray(dy, dtype=np.float64), np.shape(x)).copy()
    if not (np.all(np.isfinite(dx)) and np.all(np.isfinite(dy))):
        raise ValueError("the displacement returned NaN/inf values")
    return dx, dy


def _pixel_weights(centres: np.ndarray, pos: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Mass of N(pos, σ²) in the unit intervals around integer ``centres`` (N, K)."""
    s = (_SQRT2 * sigma)[:, None]
    d = centres - pos[:, None]
    return 0.5 * (erf((d + 0.5) / s) - erf((d - 0.5) / s))


def render_particles(shape, x, y, *, diameter=3.0, intensity=1.0,
                     background: float = 0.0) -> np.ndarray:
    """Render pixel-integrated Gaussian particles.

    Parameters
    ----------
    shape : (H, W)
    x, y : (N,) arrays
        Particle centres (x = column, y = row), sub-pixel, may lie outside.
    diameter : float or (N,) array, keyword-only
        e⁻² diameter d in px (σ = d/4).
    intensity : float or (N,) array, keyword-only
        Peak value I0 of each particle's continuous Gaussian.
    background : float, keyword-only
        Constant added to every pixel.

    Returns
    -------
    (H, W) float64
        ``background + Σ_p I0_p · 2πσ_p² · Px_p(c) · Py_p(r)`` with Px, Py the
        Gaussian mass in the pixel's column/row interval (i.e. the pixel mean
        of the Gaussians).  No clipping.
    """
    H, W = _shape(shape)
    x = np.atleast_1d(np.asarray(x, dtype=np.float64)).ravel()
    y = np.atleast_1d(np.asarray(y, dtype=np.float64)).ravel()
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same length, got {x.size} and {y.size}")
    n = x.size
    d = np.broadcast_to(np.asarray(diameter, dtype=np.float64), (n,))
    i0 = np.broadcast_to(np.asarray(intensity, dtype=np.float64), (n,))
    if n and (not np.all(np.isfinite(d)) or d.min() <= 0):
        raise ValueError("diameter must be finite and > 0")
    out = np.full(H * W, float(background))
    if n == 0:
        return out.reshape(H, W)
    sigma = d / 4.0
    # particles sorted by size and rendered in chunks: stamps of (2R+1)² pixels around the
    # nearest pixel with R = ceil(5 σ) of the chunk's largest particle, so every omitted pixel
    # lies > 5 σ from its particle (value < exp(-12.5) ≈ 4e-6 of the peak); a chunk holds at
    # most ~2²¹ stamp pixels, so memory stays bounded for large or very different diameters
    order = np.argsort(sigma, kind="stable")
    x, y, sigma, i0 = x[order], y[order], sigma[order], i0[order]
    radius = np.maximum(1, np.ceil(5.0 * sigma)).astype(np.intp)  # non-decreasing
    budget = 1 << 21
    start = 0
    while start < x.size:
        cost = np.arange(1, x.size - start + 1) * (2 * radius[start:] + 1) ** 2
        stop = start + max(1, int(np.searchsorted(cost, budget, side="right")))
        sl = slice(start, stop)
        out += _render_chunk(H, W, x[sl], y[sl], sigma[sl], i0[sl], int(radius[stop - 1]))
        start = stop
    return out.reshape(H, W)


def _render_chunk(H, W, x, y, sigma, i0, R):
    """Flattened (H·W,) sum of the pixel-integrated stamps of radius R of these particles."""
    off = np.arange(-R, R + 1)
    keep = (x > -R - 1) & (x < W + R) & (y > -R - 1) & (y < H + R)  # stamp touches the image
    x, y, sigma, i0 = x[keep], y[keep], sigma[keep], i0[keep]
    cols = np.rint(x).astype(np.intp)[:, None] + off
    rows = np.rint(y).astype(np.intp)[:, None] + off
    wx = _pixel_weights(cols, x, sigma)  # (n, K)
    wy = _pixel_weights(rows, y, sigma)
    amp = i0 * 2.0 * math.pi * sigma**2
    inside_c = (cols >= 0) & (cols < W)
    inside_r = (rows >= 0) & (rows < H)
    stamp = amp[:, None, None] * wy[:, :, None] * wx[:, None, :]
    ok = inside_r[:, :, None] & inside_c[:, None, :]
    flat = rows[:, :, None] * W + cols[:, None, :]
    return np.bincount(flat[ok], weights=stamp[ok], minlength=H * W)


def gaussian_patch(shape, *, amplitude: float, center=None, sigma=None) -> np.ndarray:
    """Additive Gaussian illumination patch ``amplitude · exp(−|x − c|²/(2σ²))`` (thesis case B).

    ``center`` (x, y) defaults to the image centre, ``sigma`` to min(H, W)/6.
    """
    H, W = _shape(shape)
    cx, cy = ((W - 1) / 2.0, (H - 1) / 2.0) if center is None else (float(center[0]),
                                                                     float(center[1]))
    s = min(H, W) / 6.0 if sigma is None else check_positive(sigma, "illumination sigma")
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    return float(amplitude) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2.0 * s * s))


def _illumination(shape, illumination):
    if illumination is None:
        return None
    if not isinstance(illumination, dict) or "amplitude" not in illumination:
        raise TypeError("illumination must be a dict(amplitude=..., center=(x, y), sigma=...)")
    extra = set(illumination) - {"amplitude", "center", "sigma"}
    if extra:
        raise ValueError(f"unknown illumination keys {sorted(extra)}; use amplitude, center, sigma")
    return gaussian_patch(shape, **illumination)


def make_pair(shape, displacement, *, ppp: float = 0.05, n_particles: int | None = None,
              diameter: float = 3.0, diameter_std: float = 0.0, intensity: float = 1.0,
              sheet_thickness: float | None = None, out_of_plane: float = 0.0,
              noise: float = 0.0, add_remove: float = 0.0, illumination: dict | None = None,
              background: float = 0.0, clip: bool = True, seed: int = 0) -> SyntheticPair:
    """Synthetic PIV image pair with known displacement.

    Parameters
    ----------
    shape : (H, W)
    displacement : callable (x, y) -> (dx, dy), or a flow with ``.displacement``
        True motion over one frame interval (e.g. :mod:`femflow.flows`).
    ppp : float, keyword-only
        Seeding density in particles per pixel (ignored if ``n_particles``).
        The same density is used in the margin, so the image holds
        ≈ ``ppp · H · W`` particles.
    n_particles : int, keyword-only
        Number of particles *inside* the image (overrides ``ppp``).
    diameter, diameter_std : float, keyword-only
        Mean and standard deviation of the e⁻² diameter (px); diameters are
        drawn from a normal distribution and clipped at ``0.25 · diameter``.
    intensity : float, keyword-only
        Peak intensity I0 of a particle in the centre of the light sheet.
    sheet_thickness : float or None, keyword-only
        e⁻² thickness Δz (px) of a Gaussian light sheet,
        ``I0 · exp(−8 z²/Δz²)``; ``None`` = all particles fully lit, no z.
        Particles are seeded in ``|z| ≤ Δz + |out_of_plane|``.
    out_of_plane : float, keyword-only
        z motion (px, same units as ``sheet_thickness``) between the frames.
    noise : float, keyword-only
        Std of additive Gaussian noise in % of the nominal peak gray value
        ``background + intensity`` (an isolated particle at the sheet centre;
        the image maximum would count particle overlaps), independent per frame.
    add_remove : float, keyword-only
        Percentage of particles removed from frame 2; as many new random
        particles appear in frame 2.
    illumination : dict or None, keyword-only
        ``dict(amplitude, center=(x, y), sigma)``: Gaussian patch added to
        frame 2 (thesis rotation case B).
    background : float, keyword-only
        Constant gray value of both frames.
    clip : bool, keyword-only
        Clip both frames to [0, 1] (default True, like a saturating camera;
        pass False for strictly linear images).
    seed : int, keyword-only
        Seed of :func:`numpy.random.default_rng`.

    Returns
    -------
    SyntheticPair
        ``u, v`` = displacement evaluated at the frame-1 pixel centres.
    """
    H, W = _shape(shape)
    fn = _displacement_fn(displacement)
    check_positive(ppp, "ppp")
    dmean = check_positive(diameter, "diameter")
    dstd = check_positive(diameter_std, "diameter_std", allow_zero=True)
    i0 = check_positive(intensity, "intensity")
    check_range(noise, "noise", 0.0, 1000.0)
    check_range(add_remove, "add_remove", 0.0, 100.0)
    check_positive(sheet_thickness, "sheet_thickness", allow_none=True)
    if not np.isfinite(out_of_plane):
        raise ValueError("out_of_plane must be finite")
    rng = np.random.default_rng(seed)

    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = _eval_displacement(fn, xx, yy)
    dmax = float(np.max(np.hypot(u, v)))
    buffer = 2.0 * (dmean + 3.0 * dstd) + 1.0  # particle radius with room to spare
    margin = math.ceil(dmax + buffer)
    # fields that grow outwards (rotation): make sure particles from beyond the margin
    # cannot reach the image either (check the displacement on the margin's outer edge)
    for _ in range(3):
        ex = np.concatenate([np.linspace(-margin, W - 1 + margin, 64), np.full(64, -margin),
                             np.linspace(-margin, W - 1 + margin, 64), np.full(64, W - 1 + margin)])
        ey = np.concatenate([np.full(64, -margin), np.linspace(-margin, H - 1 + margin, 64),
                             np.full(64, H - 1 + margin), np.linspace(-margin, H - 1 + margin, 64)])
        edge = float(np.max(np.hypot(*_eval_displacement(fn, ex, ey))))
        if edge <= margin - buffer:
            break
        margin = math.ceil(edge + buffer)
    if n_particles is not None and (isinstance(n_particles, bool) or int(n_particles) < 0):
        raise ValueError(f"n_particles must be an integer ≥ 0, got {n_particles!r}")
    area_in = H * W
    area_ring = (H + 2 * margin) * (W + 2 * margin) - area_in
    density = ppp if n_particles is None else int(n_particles) / area_in
    n_in = int(rng.poisson(ppp * area_in)) if n_particles is None else int(n_particles)
    n_ring = int(rng.poisson(density * area_ring))

    def draw_diameters(k):
        if dstd == 0:
            return np.full(k, dmean)
        return np.maximum(rng.normal(dmean, dstd, k), 0.25 * dmean)

    def draw_z(k):
        if sheet_thickness is None:
            return np.zeros(k)
        zmax = sheet_thickness + abs(out_of_plane)
        return rng.uniform(-zmax, zmax, k) - 0.5 * out_of_plane

    def draw_ring(k):
        """k uniform points in the margin ring around the image (rejection sampling)."""
        xs, ys, got = [np.empty(0)], [np.empty(0)], 0
        while got < k:
            m = 2 * (k - got) + 16
            px = rng.uniform(-0.5 - margin, W - 0.5 + margin, m)
            py = rng.uniform(-0.5 - margin, H - 0.5 + margin, m)
            out = ~((px >= -0.5) & (px < W - 0.5) & (py >= -0.5) & (py < H - 0.5))
            xs.append(px[out])
            ys.append(py[out])
            got += int(out.sum())
        return np.concatenate(xs)[:k], np.concatenate(ys)[:k]

    def seed_particles(k_in, k_ring):
        rx, ry = draw_ring(k_ring)
        px = np.concatenate([rng.uniform(-0.5, W - 0.5, k_in), rx])
        py = np.concatenate([rng.uniform(-0.5, H - 0.5, k_in), ry])
        k = k_in + k_ring
        return px, py, draw_diameters(k), draw_z(k)

    x1, y1, dia, z1 = seed_particles(n_in, n_ring)
    n = x1.size
    ddx, ddy = _eval_displacement(fn, x1, y1)
    x2, y2 = x1 + ddx, y1 + ddy
    z2 = z1 + (out_of_plane if sheet_thickness is not None else 0.0)

    def lit(z):
        if sheet_thickness is None:
            return np.full(z.shape, i0)
        return i0 * np.exp(-8.0 * z**2 / sheet_thickness**2)

    visible2 = np.ones(n, dtype=bool)
    k = int(round(add_remove / 100.0 * n))
    if k:
        visible2[rng.choice(n, k, replace=False)] = False
    # new particles of frame 2: same density everywhere (inside + margin)
    k_in = int(rng.binomial(k, area_in / (area_in + area_ring))) if k else 0
    ax, ay, adia, az = seed_particles(k_in, k - k_in)
    if sheet_thickness is not None:
        az = az + out_of_plane  # seeded like frame-1 particles, then at their frame-2 depth

    im1 = render_particles((H, W), x1, y1, diameter=dia, intensity=lit(z1), background=background)
    im2 = render_particles((H, W), np.concatenate([x2[visible2], ax]),
                           np.concatenate([y2[visible2], ay]),
                           diameter=np.concatenate([dia[visible2], adia]),
                           intensity=np.concatenate([lit(z2)[visible2], lit(az)]),
                           background=background)
    patch = _illumination((H, W), illumination)
    if patch is not None:
        im2 = im2 + patch
    if noise:
        # relative to the gray value of an isolated particle at the sheet centre, not to the
        # image maximum (overlapping particles sum to several times that at ppp ≈ 0.05)
        peak = float(background) + float(intensity)
        s = noise / 100.0 * peak
        im1 = im1 + rng.normal(0.0, s, im1.shape)
        im2 = im2 + rng.normal(0.0, s, im2.shape)
    if clip:
        im1 = np.clip(im1, 0.0, 1.0)
        im2 = np.clip(im2, 0.0, 1.0)
    inside1 = (x1 >= -0.5) & (x1 < W - 0.5) & (y1 >= -0.5) & (y1 < H - 0.5)
    meta = dict(kind="particles", shape=(H, W), ppp=ppp, n_particles=n_particles,
                n_inside=int(inside1.sum()), diameter=dmean, diameter_std=dstd,
                intensity=i0, sheet_thickness=sheet_thickness, out_of_plane=out_of_plane,
                noise=noise, add_remove=add_remove, clip=clip, seed=seed, margin=margin,
                inside1=inside1, visible2=visible2, added2=np.column_stack([ax, ay]),
                diameters=dia, intensities1=lit(z1), intensities2=lit(z2),
                z1=z1 if sheet_thickness is not None else None,
                z2=z2 if sheet_thickness is not None else None,
                illumination=patch)
    return SyntheticPair(im1=im1, im2=im2, u=u, v=v, particles1=np.column_stack([x1, y1]),
                         particles2=np.column_stack([x2, y2]), meta=meta)


class _Texture:
    """Gaussian random field ``T(x) = Σ_m a cos(k_m·x + φ_m)`` evaluated analytically.

    Wave vectors ``k_m ~ N(0, I/ℓ²)`` give the covariance ``exp(−r²/(2ℓ²))``
    (ℓ = correlation length); many modes make it close to Gaussian.
    """

    def __init__(self, rng, correlation_length: float, n_modes: int = 256):
        self.k = rng.normal(0.0, 1.0 / correlation_length, (n_modes, 2))
        self.phi = rng.uniform(0.0, 2 * math.pi, n_modes)
        self.a = math.sqrt(2.0 / n_modes)  # unit variance

    def __call__(self, x, y):
        shape = np.shape(x)
        x = np.ravel(x)
        y = np.ravel(y)
        out = np.empty(x.size)
        step = 4096
        for s in range(0, x.size, step):  # chunks bound the (points × modes) temporary
            ph = np.outer(x[s:s + step], self.k[:, 0]) + np.outer(y[s:s + step], self.k[:, 1])
            out[s:s + step] = self.a * np.cos(ph + self.phi).sum(axis=1)
        return out.reshape(shape)

    def grid(self, H: int, W: int) -> np.ndarray:
        """T at the pixel centres of an (H, W) grid (separable phasors: one matrix product)."""
        ex = np.exp(1j * np.outer(np.arange(W), self.k[:, 0]))  # (W, M)
        ey = np.exp(1j * (np.outer(np.arange(H), self.k[:, 1]) + self.phi))  # (H, M)
        return self.a * (ey @ ex.T).real


def scalar_texture_pair(shape, displacement, *, correlation_length: float = 4.0,
                        illumination: dict | None = None, noise: float = 0.0,
                        seed: int = 0, iterations: int = 50) -> SyntheticPair:
    """Advected smooth random passive-scalar texture (thesis "synthetic combustion", §4.1.4).

    ``im1(x) = T(x)`` for a random field T with Gaussian covariance of
    correlation length ℓ, evaluated *analytically* (sum of random Fourier
    modes), so frame 2 needs no interpolation: ``im2(x) = T(X)`` with
    ``X + d(X) = x`` (the material point that arrives at x), solved by the
    fixed-point iteration ``X ← x − d(X)``.  Gray values are mapped
    affinely (same map for both frames) so that frame 1 spans [0, 1].

    Parameters
    ----------
    shape : (H, W)
    displacement : callable or flow with ``.displacement``
    correlation_length : float, keyword-only
        ℓ in px.
    illumination : dict or None, keyword-only
        Gaussian patch added to frame 2, as in :func:`make_pair`.
    noise : float, keyword-only
        Gaussian noise std in % of the maximum intensity.
    seed : int, keyword-only
    iterations : int, keyword-only
        Maximum fixed-point iterations (stops when an update moves X by < 1e-9 px);
        the final residual is ``meta["inverse_residual"]``.

    Returns
    -------
    SyntheticPair with ``particles1 = particles2 = None``.
    """
    H, W = _shape(shape)
    fn = _displacement_fn(displacement)
    ell = check_positive(correlation_length, "correlation_length")
    check_range(noise, "noise", 0.0, 1000.0)
    rng = np.random.default_rng(seed)
    tex = _Texture(rng, ell)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = _eval_displacement(fn, xx, yy)
    X, Y = xx - u, yy - v
    res = np.inf
    for _ in range(int(iterations)):
        dx, dy = _eval_displacement(fn, X, Y)
        Xn, Yn = xx - dx, yy - dy
        res = float(np.max(np.hypot(Xn - X, Yn - Y)))
        X, Y = Xn, Yn
        if res < 1e-9:
            break
    dx, dy = _eval_displacement(fn, X, Y)
    inv_res = float(np.max(np.hypot(X + dx - xx, Y + dy - yy)))
    t1 = tex.grid(H, W)
    t2 = tex(X, Y)
    lo, hi = float(t1.min()), float(t1.max())
    im1 = (t1 - lo) / (hi - lo)
    im2 = (t2 - lo) / (hi - lo)
    patch = _illumination((H, W), illumination)
    if patch is not None:
        im2 = im2 + patch
    if noise:
        s = noise / 100.0 * max(float(im1.max()), float(im2.max()))
        im1 = im1 + rng.normal(0.0, s, im1.shape)
        im2 = im2 + rng.normal(0.0, s, im2.shape)
    meta = dict(kind="scalar-texture", shape=(H, W), correlation_length=ell, noise=noise,
                seed=seed, inverse_residual=inv_res, illumination=patch)
    return SyntheticPair(im1=im1, im2=im2, u=u, v=v, particles1=None, particles2=None, meta=meta)
