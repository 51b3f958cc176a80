"""Error measures for dense flows and particle tracking, and energy spectra.

Dense measures (thesis §4.1.4) compare an estimate ``(u, v)`` with the
truth ``(u_true, v_true)``, all (H, W) arrays in px/frame:

* angular error (Barron, Fleet & Beauchemin 1994): the angle between the
  space–time direction vectors ``(u, v, 1)`` and ``(u_true, v_true, 1)``,
  in degrees;
* endpoint error ``|Δu| = sqrt((u − u_true)² + (v − v_true)²)`` in px; its
  mean is what the thesis calls the "L1" (mean absolute displacement)
  error, e.g. Table 4.2;
* relative L1 = mean endpoint error / mean true in-plane speed;
* RMS = sqrt(mean |Δu|²).

Every dense function takes ``mask`` ((H, W) bool, True = evaluate, e.g.
fluid pixels away from solid bodies and borders). NaN or inf inside the
evaluated region raise ``ValueError``; nothing is dropped silently. Values
outside the mask may be anything (the solid-body marker of a data set, NaN);
per-pixel maps are NaN there.

PTV measures (thesis §4.2): yield ``E_Y = n_correct / n_true_pairs`` and
reliability ``E_R = n_correct / n_reported``.
"""

from __future__ import annotations

import logging
import numbers
import warnings

import numpy as np

from ._validate import as_mask

__all__ = [
    "angular_error",
    "endpoint_error",
    "summary",
    "yield_reliability",
    "ptv_scores",
    "energy_spectrum",
    "spectrum_slope",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- helpers
def _as_field(a, name: str) -> np.ndarray:
    if isinstance(a, (str, bytes)) or a is None:
        raise TypeError(f"{name} must be a 2-D numeric array (H, W), got {type(a).__name__}")
    arr = np.asarray(a)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer)
                                 or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"{name} must be a real float or integer array, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D array (H, W), got shape {arr.shape}")
    return arr.astype(np.float64, copy=False)


def _prepare(u, v, u_true, v_true, mask):
    """Validate four fields and a mask; return the arrays and the evaluated-pixel mask."""
    names = ("u", "v", "u_true", "v_true")
    arrs = [_as_field(a, n) for a, n in zip((u, v, u_true, v_true), names, strict=True)]
    shape = arrs[0].shape
    for a, n in zip(arrs[1:], names[1:], strict=True):
        if a.shape != shape:
            raise ValueError(f"{n} has shape {a.shape} but u has {shape}; all four fields must "
                             "be on the same grid")
    m = as_mask(mask, shape)
    sel = np.ones(shape, dtype=bool) if m is None else m
    for a, n in zip(arrs, names, strict=True):
        bad = ~np.isfinite(a) & sel
        if bad.any():
            raise ValueError(
                f"{n} contains {int(bad.sum())} NaN/inf values in the evaluated region; "
                "exclude those pixels with mask= (True = evaluate) or fill them first")
    return (*arrs, sel)


def _masked(values: np.ndarray, sel: np.ndarray) -> np.ndarray:
    out = np.full(values.shape, np.nan)
    out[sel] = values[sel]
    return out


# --------------------------------------------------------------------------- dense errors
def angular_error(u, v, u_true, v_true, *, mask=None) -> np.ndarray:
    """Barron–Fleet–Beauchemin angular error, per pixel.

    The angle between the space–time vectors ``(u, v, 1)`` and
    ``(u_true, v_true, 1)``, computed as ``atan2(|a × b|, a · b)``, which is
    accurate for tiny and large angles alike (no ``arccos`` of a rounded
    cosine, whose error near 0 is ~1e-6 degrees).

    Parameters
    ----------
    u, v : (H, W) array
        Estimated displacement along x (columns) and y (rows), px/frame.
    u_true, v_true : (H, W) array
        True displacement, px/frame.
    mask : (H, W) bool, optional
        True = evaluate. Default: every pixel.

    Returns
    -------
    (H, W) float64
        Angle in degrees, in [0, 180); NaN where ``mask`` is False.
    """
    u, v, ut, vt, sel = _prepare(u, v, u_true, v_true, mask)
    with np.errstate(invalid="ignore", over="ignore"):
        # a = (u, v, 1), b = (ut, vt, 1)
        cx = v - vt
        cy = ut - u
        cz = u * vt - v * ut
        cross = np.sqrt(cx * cx + cy * cy + cz * cz)
        dot = u * ut + v * vt + 1.0
        ang = np.degrees(np.arctan2(cross, dot))
    return _masked(ang, sel)


def endpoint_error(u, v, u_true, v_true, *, mask=None) -> np.ndarray:
    """Endpoint error ``|Δu| = sqrt((u − u_true)² + (v − v_true)²)`` per pixel.

    Parameters
    ----------
    u, v, u_true, v_true : (H, W) array
        Estimate and truth, px/frame.
    mask : (H, W) bool, optional
        True = evaluate.

    Returns
    -------
    (H, W) float64
        Error in px; NaN where ``mask`` is False.
    """
    u, v, ut, vt, sel = _prepare(u, v, u_true, v_true, mask)
    with np.errstate(invalid="ignore", over="ignore"):
        e = np.hypot(u - ut, v - vt)
    return _masked(e, sel)


def summary(u, v, u_true, v_true, *, mask=None) -> dict:
    """All dense error measures of thesis §4.1.4 over the evaluated pixels.

    Parameters
    ----------
    u, v, u_true, v_true : (H, W) array
        Estimate and truth, px/frame.
    mask : (H, W) bool, optional
        True = evaluate (exclude solid bodies and borders, as the thesis does).

    Returns
    -------
    dict
        ``angular_mean``, ``angular_std``
            Mean and standard deviation (ddof = 0) of the angular error, degrees.
        ``endpoint_mean``, ``endpoint_std``
            Mean and std of the endpoint error ``|Δu|`` (Euclidean), px.
        ``l1_mean``
            The thesis' "L1" error: mean absolute displacement error ``|Δu|``
            (Euclidean), identical to ``endpoint_mean``; px.
        ``l1_componentwise_mean``
            Mean of ``|Δu_x| + |Δu_y|`` (component-wise L1 norm), px.
        ``relative_l1``
            ``endpoint_mean`` / mean true in-plane speed ``|u_true|`` (a
            fraction, not percent). NaN with a warning if the truth is zero.
        ``rms``
            ``sqrt(mean |Δu|²)``, px.
        ``n``
            Number of pixels evaluated.
    """
    u, v, ut, vt, sel = _prepare(u, v, u_true, v_true, mask)
    du = (u - ut)[sel]
    dv = (v - vt)[sel]
    ep = np.hypot(du, dv)
    ang = angular_error(u, v, ut, vt, mask=sel)[sel]
    speed = np.hypot(ut[sel], vt[sel]).mean()
    mean_ep = float(ep.mean())
    if speed > 0:
        rel = mean_ep / float(speed)
    else:
        rel = float("nan")
        warnings.warn("relative_l1 is undefined: the true in-plane speed is zero on every "
                      "evaluated pixel; use endpoint_mean instead", RuntimeWarning, stacklevel=2)
    return {
        "angular_mean": float(ang.mean()),
        "angular_std": float(ang.std()),
        "endpoint_mean": mean_ep,
        "endpoint_std": float(ep.std()),
        "l1_mean": mean_ep,
        "l1_componentwise_mean": float((np.abs(du) + np.abs(dv)).mean()),
        "relative_l1": rel,
        "rms": float(np.sqrt(np.mean(ep * ep))),
        "n": int(sel.sum()),
    }


# --------------------------------------------------------------------------- PTV
def _count(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer count, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be ≥ 0, got {value}")
    return int(value)


def yield_reliability(n_correct: int, n_true_pairs: int, n_reported: int) -> tuple[float, float]:
    """PTV yield and reliability (thesis §4.2).

    Parameters
    ----------
    n_correct : int
        Reported matches that agree with the truth.
    n_true_pairs : int
        Particles of frame 1 that have a true partner in frame 2.
    n_reported : int
        Matches the tracker reported.

    Returns
    -------
    E_Y, E_R : float
        Yield ``n_correct / n_true_pairs`` and reliability
        ``n_correct / n_reported`` (fractions). ``E_R`` is NaN, with a
        warning, if nothing was reported.
    """
    nc = _count(n_correct, "n_correct")
    nt = _count(n_true_pairs, "n_true_pairs")
    nr = _count(n_reported, "n_reported")
    if nt == 0:
        raise ValueError("n_true_pairs is 0: yield is undefined without any true pair; "
                         "check the ground-truth correspondences")
    if nc > nt or nc > nr:
        raise ValueError(f"n_correct ({nc}) cannot exceed n_true_pairs ({nt}) or "
                         f"n_reported ({nr})")
    e_y = nc / nt
    if nr == 0:
        warnings.warn("no match reported: reliability is undefined (NaN)", RuntimeWarning,
                      stacklevel=2)
        e_r = float("nan")
    else:
        e_r = nc / nr
    return e_y, e_r


def _as_targets(a, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array (N,) of indices into frame 2 (-1 = none), "
                         f"got shape {arr.shape}")
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name} must hold integer indices (-1 = no partner), got dtype "
                        f"{arr.dtype}")
    if arr.size and arr.min() < -1:
        raise ValueError(f"{name} contains {int(arr.min())}; use -1 for 'no partner' and "
                         "indices ≥ 0 otherwise")
    return arr.astype(np.int64, copy=False)


def ptv_scores(pred_target, true_target, *, reported_mask=None) -> dict:
    """Score particle matches against the true correspondences.

    Parameters
    ----------
    pred_target : (N,) int
        For every frame-1 particle, the index of its matched frame-2 particle,
        or -1 if the tracker reported no match (``ff.ptv.track(...).target``).
    true_target : (N,) int
        The true partner index, or -1 if the particle has none (it left the
        light sheet or the image).
    reported_mask : (N,) bool, optional
        Restrict the reported matches further, e.g. to ``m.inlier``.

    Returns
    -------
    dict
        ``yield`` (E_Y), ``reliability`` (E_R), ``n_correct``, ``n_reported``,
        ``n_true``.
    """
    pred = _as_targets(pred_target, "pred_target")
    true = _as_targets(true_target, "true_target")
    if pred.shape != true.shape:
        raise ValueError(f"pred_target has {pred.size} entries but true_target {true.size}; "
                         "both index the frame-1 particles")
    reported = pred >= 0
    if reported_mask is not None:
        rm = np.asarray(reported_mask)
        if rm.shape != pred.shape or rm.dtype != bool:
            raise ValueError(f"reported_mask must be a bool array of shape {pred.shape}, got "
                             f"{rm.dtype} {rm.shape}")
        reported &= rm
    n_reported = int(reported.sum())
    n_true = int((true >= 0).sum())
    n_correct = int((reported & (true >= 0) & (pred == true)).sum())
    e_y, e_r = yield_reliability(n_correct, n_true, n_reported)
    return {"yield": e_y, "reliability": e_r, "n_correct": n_correct,
            "n_reported": n_reported, "n_true": n_true}


# --------------------------------------------------------------------------- spectra
def energy_spectrum(field, *, spacing: float = 1.0,
                    window: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Radially averaged (shell-summed) power spectrum of a 2-D field.

    With ``F̂`` the 2-D DFT of ``field`` and angular wavenumber
    ``k = 2π f`` (rad per unit of ``spacing``), the shell of integer index
    ``i`` collects the Fourier modes with ``round(|k| / Δk) = i`` and

    ``E(k_i) = Σ_shell |F̂|² / (H W)² / Δk``,  ``Δk = 2π / (spacing · max(H, W))``,

    so that ``Σ_i E(k_i) Δk`` equals the mean square ``mean(field²)`` minus
    the mean (k = 0) and the corner modes beyond the inscribed Nyquist
    circle (Parseval). For a vorticity field this is the enstrophy spectrum
    compared in thesis Fig. 5.24.

    Parameters
    ----------
    field : (H, W) array
        Finite values (e.g. ``flow.vorticity()``).
    spacing : float
        Grid spacing (px by default).
    window : {None, "hann"}
        Taper for non-periodic fields (reduces leakage that flattens steep
        spectra); the spectrum is divided by ``mean(w²)`` to keep the energy.

    Returns
    -------
    k : (K,) float64
        Shell wavenumbers ``i Δk``, i = 1 … max(H, W) // 2.
    E : (K,) float64
        Spectral energy density per unit wavenumber.
    """
    f = _as_field(field, "field")
    if not np.all(np.isfinite(f)):
        raise ValueError(f"field contains {int((~np.isfinite(f)).sum())} NaN/inf values; fill "
                         "them (e.g. with 0 inside solid bodies) before taking a spectrum")
    if min(f.shape) < 4:
        raise ValueError(f"field shape {f.shape} too small for a spectrum; need at least 4x4")
    if isinstance(spacing, bool) or not isinstance(spacing, numbers.Real) or not spacing > 0 \
            or not np.isfinite(spacing):
        raise ValueError(f"spacing must be a finite number > 0, got {spacing!r}")
    h, w = f.shape
    norm = 1.0
    if window is not None:
        if window != "hann":
            raise ValueError(f"window must be None or 'hann', got {window!r}")
        win = np.outer(np.hanning(h), np.hanning(w))
        norm = float(np.mean(win * win))
        f = (f - f.mean()) * win
    power = np.abs(np.fft.fft2(f)) ** 2 / (h * w) ** 2 / norm
    ky = 2 * np.pi * np.fft.fftfreq(h, d=spacing)
    kx = 2 * np.pi * np.fft.fftfreq(w, d=spacing)
    kmag = np.hypot(ky[:, None], kx[None, :])
    dk = 2 * np.pi / (spacing * max(h, w))
    shell = np.rint(kmag / dk).astype(np.int64).ravel()
    nshell = max(h, w) // 2
    e = np.bincount(shell, weights=power.ravel(), minlength=nshell + 1)[1:nshell + 1] / dk
    k = dk * np.arange(1, nshell + 1)
    return k, e


def spectrum_slope(k, E, kmin: float, kmax: float) -> float:
    """Least-squares slope of ``log E`` against ``log k`` on ``kmin ≤ k ≤ kmax``.

    Parameters
    ----------
    k, E : (K,) array
        Output of :func:`energy_spectrum`.
    kmin, kmax : float
        Fit range (same units as ``k``), e.g. the inertial range.

    Returns
    -------
    float
        The exponent α of ``E ∝ k^α`` (e.g. −3 for the 2-D enstrophy cascade
        of the energy spectrum).
    """
    k = np.asarray(k, dtype=np.float64)
    e = np.asarray(E, dtype=np.float64)
    if k.shape != e.shape or k.ndim != 1:
        raise ValueError(f"k and E must be 1-D of equal length, got {k.shape} and {e.shape}")
    if not (np.isfinite(kmin) and np.isfinite(kmax) and 0 < kmin < kmax):
        raise ValueError(f"need 0 < kmin < kmax, got kmin={kmin!r}, kmax={kmax!r}")
    sel = (k >= kmin) & (k <= kmax)
    if sel.sum() < 2:
        raise ValueError(f"only {int(sel.sum())} wavenumbers in [{kmin}, {kmax}]; widen the "
                         f"range (k spans {k.min():.4g} … {k.max():.4g})")
    if not np.all(np.isfinite(e[sel])) or np.any(e[sel] <= 0):
        raise ValueError("E must be finite and > 0 in the fit range to take logarithms")
    slope, _ = np.polyfit(np.log(k[sel]), np.log(e[sel]), 1)
    return float(slope)
