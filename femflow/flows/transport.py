"""Vorticity-transport predictor: Fromm–van Leer advection + Crank–Nicolson diffusion.

Thesis §5.4.2 and App. D (METHODS.md §6).  Over one frame interval the 2-D
vorticity transport equation::

    ∂ω/∂t + ∇·(u ω) = ν Δω          (∇·u = 0, so ∇·(uω) = u·∇ω)

is advanced from the current estimate ω to the *predicted* vorticity ω_T
with a fixed velocity field u (the current estimate, px/frame).  One step
of size Δt (eq. D.3)::

    (1 − ½ Δt ν L) ω^{n+1} = ω^n − Δt ∇_h·(u ω)^{n+½} + ½ Δt ν L ω^n

* ω lives at cell (pixel) centres; the normal velocity at the cell faces is
  the average of the two adjacent cell-centre velocities;
* the face fluxes ``u_f ω_f^{n+½}`` use the unsplit Fromm scheme of eqs.
  D.5–D.7: each side extrapolates its cell value to the face and half a step
  ahead in time — slope term ``½(1 ∓ u_f Δt/Δx) Δω``, compression term
  ``−½ Δt ω ∂u/∂x``, transverse term ``−½ Δt ∂(vω)/∂y`` with first-order
  upwind transverse fluxes, and (a small addition to D.6 so that the scheme
  stays second order in time when ν > 0) the diffusion source
  ``+½ Δt ν L ω``; the face value is the upwind one of the two;
* the slope Δω is the van Leer (monotonised central) slope of eq. D.8,
  ``sign(ω_{i+1} − ω_{i−1}) min(2|ω_i − ω_{i−1}|, ½|ω_{i+1} − ω_{i−1}|,
  2|ω_{i+1} − ω_i|)`` where ω_i is a strict local non-extremum, else 0;
* ``L`` is the 5-point Laplacian; the implicit Crank–Nicolson system is
  diagonalised exactly by the FFT (periodic box) or the type-II DCT
  (``boundary="neumann"``: mirrored ghost cells, ∂ω/∂n = 0, as the thesis'
  Neumann condition) and solved in O(N log N);
* the interval is split into equal sub-steps with Courant number
  ``(max|u| + max|v|) Δt/Δx ≤ cfl``.

Properties (checked in the tests): second-order convergence on smooth
advection–diffusion, no new extrema on a step (1-D, ν = 0), and on a
periodic box ∫ω is conserved to round-off (the flux differences telescope
and the k = 0 mode of the CN solve is the identity).

Array axes follow femflow: ``[row, col]`` = ``[y, x]``; ``u`` is along x
(columns), ``v`` along y (rows).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import fft as sfft

from .._validate import check_positive

__all__ = ["van_leer_slope", "substeps", "transport_step", "transport", "DEFAULT_CFL"]

#: Courant number ``(max|u| + max|v|) Δt/Δx`` of the sub-steps
DEFAULT_CFL = 0.8

_BOUNDARIES = ("neumann", "periodic")


def van_leer_slope(w: np.ndarray, axis: int) -> np.ndarray:
    """Van Leer (monotonised central) slope of eq. D.8 along ``axis``.

    ``w`` carries one ghost layer on both sides of ``axis``; the result has
    the interior length there (two cells fewer).
    """
    n = w.shape[axis]
    lo = np.take(w, range(0, n - 2), axis=axis)
    mid = np.take(w, range(1, n - 1), axis=axis)
    hi = np.take(w, range(2, n), axis=axis)
    dl, dr, dc = mid - lo, hi - mid, 0.5 * (hi - lo)
    slope = np.sign(dc) * np.minimum(np.minimum(2.0 * np.abs(dl), np.abs(dc)), 2.0 * np.abs(dr))
    return np.where(dl * dr > 0.0, slope, 0.0)


def _pad(a: np.ndarray, width: int, boundary: str) -> np.ndarray:
    return np.pad(a, width, mode="wrap" if boundary == "periodic" else "symmetric")


def _ring_faces(u: np.ndarray, v: np.ndarray, boundary: str):
    """Face velocities of the interior cells and one ghost ring (averages of cell values).

    Returns ``(uw, ue, vn, vs)``, each ``(H+2, W+2)``: the normal velocity at
    the west/east (x) and north/south (y, row ∓ ½) face of every ring cell.
    """
    up = _pad(u, 2, boundary)[1:-1]                    # (H+2, W+4)
    vp = _pad(v, 2, boundary)[:, 1:-1]                 # (H+4, W+2)
    ufr = 0.5 * (up[:, :-1] + up[:, 1:])               # (H+2, W+3)
    vfr = 0.5 * (vp[:-1] + vp[1:])                     # (H+3, W+2)
    return ufr[:, :-1], ufr[:, 1:], vfr[:-1], vfr[1:]


def _laplacian(w: np.ndarray, boundary: str, h: float) -> np.ndarray:
    p = _pad(w, 1, boundary)
    return (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4.0 * w) / h**2


def _laplace_symbol(shape, boundary: str, h: float) -> np.ndarray:
    """Eigenvalues of the 5-point Laplacian in the FFT / DCT-II basis, shape ``shape``."""
    H, W = shape
    if boundary == "periodic":
        ky = 2.0 * np.pi * np.fft.fftfreq(H)[:, None]
        kx = 2.0 * np.pi * np.fft.fftfreq(W)[None, :]
    else:
        ky = np.pi * np.arange(H)[:, None] / H
        kx = np.pi * np.arange(W)[None, :] / W
    return -(4.0 - 2.0 * np.cos(ky) - 2.0 * np.cos(kx)) / h**2


def _solve_helmholtz(rhs: np.ndarray, c: float, boundary: str, h: float) -> np.ndarray:
    """Solve ``(1 − c L) x = rhs`` exactly (c ≥ 0)."""
    sym = 1.0 - c * _laplace_symbol(rhs.shape, boundary, h)
    if boundary == "periodic":
        return np.real(sfft.ifft2(sfft.fft2(rhs) / sym))
    return sfft.idctn(sfft.dctn(rhs, type=2, norm="ortho") / sym, type=2, norm="ortho")


def substeps(u: np.ndarray, v: np.ndarray, *, dt: float = 1.0, spacing: float = 1.0,
             cfl: float = DEFAULT_CFL) -> int:
    """Number of equal sub-steps of ``dt`` with ``(max|u| + max|v|) Δt/Δx ≤ cfl``."""
    speed = float(np.max(np.abs(u), initial=0.0) + np.max(np.abs(v), initial=0.0))
    return max(1, math.ceil(speed * dt / (cfl * spacing) - 1e-12))


def transport_step(w: np.ndarray, u: np.ndarray, v: np.ndarray, *, dt: float, nu: float,
                   spacing: float = 1.0, boundary: str = "neumann") -> np.ndarray:
    """One Fromm–van Leer / Crank–Nicolson step (eq. D.3).

    Parameters
    ----------
    w : (H, W) float
        ω^n at the cell centres.
    u, v : (H, W) float
        Cell-centre velocity (x, y components); face velocities are averages.
    dt, nu, spacing : float
        Step Δt (Courant number ``(max|u| + max|v|) Δt/Δx ≤ 1``), viscosity ν,
        grid spacing Δx.
    boundary : {"neumann", "periodic"}

    Returns
    -------
    (H, W) float
        ω^{n+1}.
    """
    return _step(w, _ring_faces(u, v, boundary), dt, nu, spacing, boundary)


def _step(w, faces, dt, nu, h, boundary):
    lam = dt / h
    uw, ue, vn, vs = faces
    wp = _pad(w, 2, boundary)                          # (H+4, W+4)
    c = wp[1:-1, 1:-1]                                 # interior + one ghost ring
    w_n, w_s = wp[:-2, 1:-1], wp[2:, 1:-1]
    w_w, w_e = wp[1:-1, :-2], wp[1:-1, 2:]
    sx = van_leer_slope(wp[1:-1], axis=1)              # (H+2, W+2)
    sy = van_leer_slope(wp[:, 1:-1], axis=0)
    # first-order upwind transverse fluxes through each ring cell's faces (D.7)
    gx = ue * np.where(ue > 0, c, w_e) - uw * np.where(uw > 0, w_w, c)
    gy = vs * np.where(vs > 0, c, w_s) - vn * np.where(vn > 0, w_n, c)
    base = c + (0.5 * dt * nu / h**2) * (w_n + w_s + w_w + w_e - 4.0 * c) if nu > 0 else c
    base_x = base - 0.5 * lam * (c * (ue - uw) + gy)   # compression + transverse terms
    base_y = base - 0.5 * lam * (c * (vs - vn) + gx)
    # x-face j (between columns j−1 and j) joins ring cells j and j+1
    uf = ue[1:-1, :-1]                                 # (H, W+1)
    left = (base_x + 0.5 * (1.0 - lam * ue) * sx)[1:-1, :-1]
    right = (base_x - 0.5 * (1.0 + lam * uw) * sx)[1:-1, 1:]
    fx = uf * np.where(uf > 0, left, np.where(uf < 0, right, 0.5 * (left + right)))
    vf = vs[:-1, 1:-1]                                 # (H+1, W)
    top = (base_y + 0.5 * (1.0 - lam * vs) * sy)[:-1, 1:-1]
    bot = (base_y - 0.5 * (1.0 + lam * vn) * sy)[1:, 1:-1]
    fy = vf * np.where(vf > 0, top, np.where(vf < 0, bot, 0.5 * (top + bot)))
    if boundary == "periodic":  # one flux per face: the two copies of the boundary face
        fx[:, -1] = fx[:, 0]
        fy[-1] = fy[0]
    star = w - lam * (fx[:, 1:] - fx[:, :-1]) - lam * (fy[1:] - fy[:-1])
    if nu <= 0:
        return star
    rhs = star + 0.5 * dt * nu * _laplacian(w, boundary, h)
    return _solve_helmholtz(rhs, 0.5 * dt * nu, boundary, h)


def transport(omega: np.ndarray, u: np.ndarray, v: np.ndarray, *, nu: float = 1.0,
              dt: float = 1.0, spacing: float = 1.0, cfl: float = DEFAULT_CFL,
              boundary: str = "neumann") -> np.ndarray:
    """Predict ω_T: transport ``omega`` by the steady velocity ``(u, v)`` over ``dt``.

    Parameters
    ----------
    omega : (H, W) float
        Current vorticity ω (1/frame), pixel centres.
    u, v : (H, W) float
        Velocity along x (columns) and y (rows), px/frame (units of
        ``spacing / dt``), pixel centres; held fixed over the interval.
    nu : float, keyword-only
        Viscosity ν ≥ 0 (px²/frame; thesis value 1).
    dt : float
        Interval length (1 = one frame).
    spacing : float
        Grid spacing Δx (1 = pixel units).
    cfl : float
        Courant limit ``(max|u| + max|v|) Δt/Δx`` of the sub-steps, in (0, 1].
    boundary : {"neumann", "periodic"}
        ``"neumann"`` (default, images): mirrored ghost cells, ∂ω/∂n = 0 and
        zero-gradient inflow; ``"periodic"``: periodic box.

    Returns
    -------
    (H, W) float
        ω_T, the vorticity transported over ``dt``.
    """
    w = np.asarray(omega, dtype=np.float64)
    if w.ndim != 2 or min(w.shape) < 2:
        raise ValueError(f"omega must be a 2-D (H, W) array with H, W >= 2, got shape {w.shape}")
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if u.shape != w.shape or v.shape != w.shape:
        raise ValueError(f"u {u.shape} and v {v.shape} must have omega's shape {w.shape}")
    for name, a in (("omega", w), ("u", u), ("v", v)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} contains NaN/inf; the transport needs finite fields")
    check_positive(nu, "nu", allow_zero=True)
    check_positive(dt, "dt")
    check_positive(spacing, "spacing")
    check_positive(cfl, "cfl")
    if cfl > 1:
        raise ValueError(f"cfl must be in (0, 1] for a stable Fromm scheme, got {cfl}")
    if boundary not in _BOUNDARIES:
        raise ValueError(f"boundary must be one of {_BOUNDARIES}, got {boundary!r}")
    faces = _ring_faces(u, v, boundary)
    n = substeps(u, v, dt=dt, spacing=spacing, cfl=cfl)
    for _ in range(n):
        w = _step(w, faces, dt / n, float(nu), float(spacing), boundary)
    return w
