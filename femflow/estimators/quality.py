"""Confidence map and plausibility figures of a dense estimate (thesis §6.2, open problem).

A smooth variational field can hide a failed estimate: the regulariser fills
in wherever the data term gives up, and the solver reports convergence.  The
evidence of failure is in the images: after warping frame 2 back by the
estimate, a right field makes both frames agree *locally*, a wrong one
leaves them apart — but a flexible field can also match two *unrelated*
frames pixel by pixel, so agreement alone proves nothing.  The confidence
of pixel x therefore asks whether the frames agree at the estimate *and
better than at nearby wrong displacements*, like the peak ratio of
correlation PIV:

    c(x) = τ(x) · max(0, (ρ(x) − ρ_b(x)) / (1 − ρ_b(x))) · h(r(x)) · h(s(x)),

* ρ — the normalised cross-correlation of ``I₁`` and ``I₂(x + ū(x))`` in a
  Gaussian window (σ = :data:`CONFIDENCE_SIGMA` px), on locally
  contrast-normalised frames (uneven illumination is no mismatch), with ū
  the estimate smoothed over :data:`FIELD_SIGMA` px (what the frames can
  confirm; a field fitted to noise loses its match);
* ρ_b — the largest of the same correlations with the warped frame 2
  shifted by ± 2 texture correlation lengths (8 directions, ≥ 1 px):
  the background level a wrong displacement reaches (clipped at 0);
* τ — the local texture ``G/(G + κ² Ḡ)`` (G the local mean |∇I|², Ḡ its
  image mean, κ = :data:`TEXTURE_FLOOR`): without texture (seeding holes,
  bodies) the data say nothing, whatever the correlation;
* h(r), h(s) — relative evidence within the image, ``h(x) = min(1, 2/(1 + x/x̃))``
  with x̃ the median over the valid pixels (1 up to the median, ½ at three
  times it): r the residual after warping in px of displacement,
  ``sqrt(G_σ*(I₂(x+ū) − I₁)² / G_σ*|∇I₁|²)``, and s the estimate's own fine
  structure ``|∇ω|`` (smoothed over :data:`STRUCTURE_SIGMA` px), where the
  regulariser's smoothing bias sits.  Both only reorder pixels within one
  image (a uniform r or s leaves c unchanged up to the median's spread).

c is 0 where ``x + u`` leaves the image or the pixel is outside the fluid
mask.  It lies in [0, 1]; high = trustworthy.  Measured (docs/robustness.md):
mean 0.79 on a clean synthetic rotation pair, 0.06 for two unrelated particle
frames, 0.2–0.8 on real recordings (noisy, out-of-plane losses); the 20 %
least-confident pixels carry ≈ 57× the mean error of the 50 % most confident
around a seeding hole, but only ≈ 2.0–2.4× on ordinary turbulence pairs, whose
errors (smoothed small eddies, ≈ 0.1 px) are spread over the whole field:
even ranking by the *true* vorticity gradient gives only 2.4× there.
:func:`quality` condenses the map with the displacement range into
``flow.info["quality"]`` and the warnings an implausible estimate raises.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..imaging import filters
from ..imaging.warp import symmetric_warp, warp

__all__ = ["confidence_map", "misfit_map", "quality", "CONFIDENCE_SIGMA", "FIELD_SIGMA",
           "TEXTURE_FLOOR", "LOW_CONFIDENCE", "WARN_MEAN_CONFIDENCE", "REGION_CONFIDENCE",
           "REGION_AREA", "unreliable_mask", "unreliable_regions"]

#: Gaussian window σ (px) of the local correlation and texture
CONFIDENCE_SIGMA = 4.0
#: σ (px) of the smoothing of the field before it is tested against the frames
FIELD_SIGMA = 4.0
#: the background shifts are this many texture correlation lengths
SHIFT_FACTOR = 2.0
#: local contrast normalisation σ (px) applied to both frames before correlating
NORMALISE_SIGMA = 8.0
#: σ (px) of the smoothing of the field's vorticity gradient in the structure factor
STRUCTURE_SIGMA = 2.0
#: κ of the texture factor, a fraction of the image's global contrast
TEXTURE_FLOOR = 0.3
#: pixels below this confidence count as low-confidence in ``info["quality"]``
LOW_CONFIDENCE = 0.5
#: a mean confidence below this raises a RuntimeWarning (good pairs: 0.7–0.95)
WARN_MEAN_CONFIDENCE = 0.15
#: a connected region below this confidence ...
REGION_CONFIDENCE = 0.05
#: ... of at least this many pixels (a 16 × 16 correlation window) is reported as unreliable
REGION_AREA = 256
#: at most this many unreliable regions are listed in ``info["quality"]``
REGION_LIST = 5


def _normalised(im1, im2, u, v):
    """``(a, b, u, v, s)``: both frames locally contrast-normalised with their common
    contrast scale ``s`` (0 for featureless frames: ``a, b`` are then the frames), and the
    field as float arrays (NaN → 0), after checking that all four share one shape."""
    im1 = np.asarray(im1, dtype=np.float64)
    im2 = np.asarray(im2, dtype=np.float64)
    if im1.shape != im2.shape or np.shape(u) != im1.shape or np.shape(v) != im1.shape:
        raise ValueError(f"frames and field must share one shape, got {im1.shape}, "
                         f"{im2.shape}, {np.shape(u)}, {np.shape(v)}")
    u = np.nan_to_num(np.asarray(u, dtype=np.float64))
    v = np.nan_to_num(np.asarray(v, dtype=np.float64))
    s = filters.contrast_scale(im1, im2, sigma=NORMALISE_SIGMA)
    if not s > 0:
        return im1, im2, u, v, s
    return (filters.local_contrast(im1, NORMALISE_SIGMA, scale=s),
            filters.local_contrast(im2, NORMALISE_SIGMA, scale=s), u, v, s)


def _compared(a, b, u, v, midpoint: bool):
    """``(a', b', ok)``: the frames as the field puts them on one grid — frame 2 warped by
    ``u`` (or, for a midpoint field, both by half of it) — and where the samples stay
    inside the image."""
    if midpoint:
        return symmetric_warp(a, b, u, v, order=3)
    bw, ok = warp(b, u, v, order=3)
    return a, bw, ok


def misfit_map(im1: np.ndarray, im2: np.ndarray, u: np.ndarray, v: np.ndarray, *,
               midpoint: bool = False) -> np.ndarray:
    """Squared pixel misfit of the frames warped by the field, ``(Ĩ₂(x + u) − Ĩ₁(x))² / s²``.

    ``Ĩ`` are the locally contrast-normalised frames of :func:`confidence_map` and
    ``s`` their contrast scale, so the misfit is dimensionless (≈ 2 for two
    unrelated frames).  Unlike the confidence, the field is *not* smoothed
    first: the misfit sees pixel-scale structure such as a thin boundary layer,
    which is what ``boundary="auto"`` compares (the mean over a body's band,
    :func:`~femflow.estimators.horn_schunck.choose_boundary`).  NaN where
    ``x + u`` leaves the image; zeros for featureless frames.  ``midpoint``: as
    in :func:`confidence_map`.
    """
    a, b, u, v, s = _normalised(im1, im2, u, v)
    if not s > 0:
        return np.zeros(a.shape)
    a, bw, ok = _compared(a, b, u, v, midpoint)
    out = np.square((bw - a) / s)
    out[~ok] = np.nan
    return out


def confidence_map(im1: np.ndarray, im2: np.ndarray, u: np.ndarray, v: np.ndarray, *,
                   mask: np.ndarray | None = None, sigma: float = CONFIDENCE_SIGMA,
                   midpoint: bool = False) -> np.ndarray:
    """Confidence of a displacement field from the warped frames' local agreement.

    Parameters
    ----------
    im1, im2 : (H, W) float
        The frames the field was estimated from.
    u, v : (H, W) float
        Displacement (px/frame) on the frame-1 grid.
    mask : (H, W) bool, optional
        Fluid mask; confidence 0 outside.
    sigma : float
        Window σ (px) of the local correlation.
    midpoint : bool
        ``u, v`` is a midpoint field (symmetric data term without back-warp):
        compare ``I₁(x − u/2)`` with ``I₂(x + u/2)`` instead.

    Returns
    -------
    (H, W) float in [0, 1]
    """
    a, b, u, v, s = _normalised(im1, im2, u, v)
    if not s > 0:
        return np.zeros(a.shape)
    # the field as the frames can confirm it: smoothed over the correlation window, so
    # that a field fitted to noise (which matches any two frames pixel by pixel) cannot
    u0, v0 = u, v
    u = ndimage.gaussian_filter(u, FIELD_SIGMA, mode="nearest")
    v = ndimage.gaussian_filter(v, FIELD_SIGMA, mode="nearest")
    a, bw, ok = _compared(a, b, u, v, midpoint)

    def g(x):
        return ndimage.gaussian_filter(x, sigma, mode="mirror")

    ax, ay = filters.gradient(a)
    grad2 = g(ax * ax + ay * ay)
    ell = float(np.sqrt(np.var(a) / max(np.mean(ax * ax + ay * ay), 1e-300)))
    shift = max(1, int(round(SHIFT_FACTOR * ell)))  # beyond the width of a correlation peak
    ma = g(a)
    va = np.maximum(g(a * a) - ma * ma, 0.0)

    def ncc(bb):
        mb = g(bb)
        vb = np.maximum(g(bb * bb) - mb * mb, 0.0)
        return (g(a * bb) - ma * mb) / np.sqrt(np.maximum(va * vb, 1e-300))

    rho = ncc(bw)
    background = np.zeros(a.shape)
    for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1)):
        background = np.maximum(background, ncc(np.roll(bw, (shift * dy, shift * dx), (0, 1))))
    tex = grad2 / (grad2 + TEXTURE_FLOOR ** 2 * grad2.mean())
    conf = np.clip((rho - background) / np.maximum(1.0 - background, 1e-12), 0.0, 1.0) * tex
    del background, rho, tex
    valid = ok if mask is None else ok & np.asarray(mask, bool)
    # relative evidence within the image: the residual left after warping, in px of
    # displacement (|I₂(x+ū) − I₁| over the local |∇I₁|), and the field's own fine
    # structure |∇ω| (where the regulariser's bias sits), each against its median
    bw -= a
    np.square(bw, out=bw)
    resid = g(bw)
    del bw
    resid /= np.maximum(grad2, 1e-300)
    np.sqrt(resid, out=resid)
    conf *= _relative_penalty(resid, valid)
    del resid
    # the unsmoothed field's vorticity ω = ∂v/∂x − ∂u/∂y and its gradient magnitude
    w = np.gradient(v0, axis=1)
    w -= np.gradient(u0, axis=0)
    s = np.square(np.gradient(w, axis=0))
    s += np.square(np.gradient(w, axis=1))
    del w
    np.sqrt(s, out=s)
    conf *= _relative_penalty(ndimage.gaussian_filter(s, STRUCTURE_SIGMA, mode="nearest"),
                              valid)
    conf[~valid] = 0.0
    return conf


def _relative_penalty(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``min(1, 2 / (1 + x / median(x)))``: 1 up to the median, 1/2 at three times it."""
    m = float(np.median(x[valid])) if valid.any() else 0.0
    if not m > 0:
        return np.ones(x.shape)
    return np.minimum(1.0, 2.0 / (1.0 + x / m))


def unreliable_mask(confidence: np.ndarray, u: np.ndarray, v: np.ndarray, *,
                    mask: np.ndarray | None = None) -> np.ndarray:
    """Pixels of the regions where the warped frames do not match: a local failure.

    A region is a connected set of pixels with confidence below
    :data:`REGION_CONFIDENCE` and an area of at least :data:`REGION_AREA`
    px, inside the fluid ``mask`` and away from the image border.  The border
    strip (half the largest displacement plus 2 σ of the confidence window)
    is left out: particles enter and leave the image there on every pair.

    Measured (docs/robustness.md, "Local failures"): on the large-motion pairs
    whose vortex cores turn by ≈ 1 rad between the frames, the flagged region
    carries a mean error of 5–6 px against 0.3 px over the image; on the
    turbulence, noisy held-out and illumination-patch pairs nothing is
    flagged.
    """
    c = np.asarray(confidence, float)
    low = c < REGION_CONFIDENCE
    if mask is not None:
        low &= np.asarray(mask, bool)
    mag = np.hypot(u, v)
    dmax = float(np.nanmax(mag)) if np.isfinite(mag).any() else 0.0
    b = int(np.ceil(0.5 * dmax + 2 * CONFIDENCE_SIGMA))
    if 2 * b >= min(c.shape):
        return np.zeros(c.shape, bool)
    low[:b] = low[-b:] = False
    low[:, :b] = low[:, -b:] = False
    lab, n = ndimage.label(low)
    if n == 0:
        return low
    area = np.bincount(lab.ravel(), minlength=n + 1)
    big = area >= REGION_AREA
    big[0] = False
    return big[lab]


def unreliable_regions(confidence: np.ndarray, u: np.ndarray, v: np.ndarray, *,
                       mask: np.ndarray | None = None) -> list[dict]:
    """The regions of :func:`unreliable_mask`, largest first.

    Returns
    -------
    list of dict
        ``area`` (px), ``center`` (x, y) in px (the centroid), ``mean_confidence``.
    """
    bad = unreliable_mask(confidence, u, v, mask=mask)
    lab, n = ndimage.label(bad)
    if n == 0:
        return []
    idx = np.arange(1, n + 1)
    area = ndimage.sum(bad, lab, idx)
    centres = ndimage.center_of_mass(bad, lab, idx)
    means = ndimage.mean(np.asarray(confidence, float), lab, idx)
    out = [{"area": int(a), "center": (float(cx), float(cy)), "mean_confidence": float(m)}
           for a, (cy, cx), m in zip(area, centres, means, strict=True)]
    return sorted(out, key=lambda r: -r["area"])


def quality(u: np.ndarray, v: np.ndarray, confidence: np.ndarray, *,
            mask: np.ndarray | None = None, reach: float | None = None
            ) -> tuple[dict, list[str]]:
    """Plausibility figures of an estimate and the warnings they call for.

    Parameters
    ----------
    u, v : (H, W) float
        Displacement (px/frame).
    confidence : (H, W) float
        :func:`confidence_map`.
    mask : (H, W) bool, optional
        Fluid mask: figures are taken over it.
    reach : float, optional
        Largest displacement (px) the method's pyramid resolves, e.g.
        ``2**levels``; larger estimates are reported as implausible.

    Returns
    -------
    quality : dict
        ``mean_confidence``, ``low_confidence_fraction`` (c < 0.5),
        ``max_displacement`` (px), ``max_displacement_fraction`` (of the
        shorter image side), ``reach`` (px or None), ``plausible`` (bool:
        the estimate as a whole), ``unreliable_regions`` (the
        :data:`REGION_LIST` largest of :func:`unreliable_regions`) and
        ``unreliable_fraction`` (their total area over the image's).
    warnings : list of str
        One sentence per failed check (empty when plausible and without
        unreliable regions).
    """
    sel = np.ones(np.shape(u), bool) if mask is None else np.asarray(mask, bool)
    if not sel.any():
        sel = np.ones(np.shape(u), bool)
    c = np.asarray(confidence)[sel]
    mag = np.hypot(u, v)[sel]
    mag = mag[np.isfinite(mag)]
    dmax = float(mag.max()) if mag.size else float("nan")
    side = min(np.shape(u))
    q = {
        "mean_confidence": float(c.mean()),
        "low_confidence_fraction": float(np.mean(c < LOW_CONFIDENCE)),
        "max_displacement": dmax,
        "max_displacement_fraction": dmax / side,
        "reach": None if reach is None else float(reach),
    }
    warns = []
    if q["mean_confidence"] < WARN_MEAN_CONFIDENCE:
        warns.append(f"implausible estimate: mean confidence {q['mean_confidence']:.2f} "
                     "(good pairs give 0.2–0.95, unrelated frames < 0.1): the warped frames "
                     "do not match — check that the frames belong together, the pyramid depth "
                     "(levels, max_displacement) and the seeding")
    if reach is not None and dmax > reach:
        warns.append(f"implausible estimate: displacements up to {dmax:.1f} px exceed the "
                     f"≈ {reach:.0f} px the pyramid resolves; pass max_displacement= or levels= "
                     "if the motion really is that large")
    elif dmax > 0.5 * side:
        warns.append(f"implausible estimate: displacements up to {dmax:.1f} px on a {side} px "
                     "image")
    q["plausible"] = not warns
    regions = unreliable_regions(confidence, u, v, mask=mask)
    q["unreliable_regions"] = regions[:REGION_LIST]
    q["unreliable_fraction"] = float(sum(r["area"] for r in regions) / np.size(u))
    if regions and q["plausible"]:
        big, share = regions[0], 100 * q["unreliable_fraction"]
        warns.append(
            f"unreliable estimate in {len(regions)} region(s), {share:.1f} % "
            f"of the image (largest {big['area']} px around x = {big['center'][0]:.0f}, "
            f"y = {big['center'][1]:.0f}): the warped frames do not match there "
            f"(confidence < {REGION_CONFIDENCE:g}).  Causes seen: a displacement gradient "
            "beyond ≈ 1 px/px (a vortex core turning ≳ 1 rad between the frames: shorten the "
            "pulse separation), no particles, bodies or reflections (pass mask=), "
            "out-of-plane loss; see flow.fields['confidence'] and "
            "flow.info['quality']['unreliable_regions']")
    return q, warns
