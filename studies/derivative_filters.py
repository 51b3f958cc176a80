"""The finest level's derivative filters: how much should they smooth?

Problem
-------
Every dense method linearises the data term with 5-tap derivative-of-Gaussian
filters and smooths the frames' difference with the matching Gaussian (thesis
§4.1.4, σ = 1 px).  Smoothing the images smooths the motion they measure: a
vorticity study of Optical Stokes Flow found its error at wavelengths of 5–20 px,
and a first probe on one turbulence crop found less error with σ = 0.6–0.8 on the
finest level.  This study chooses σ of the finest pyramid level
(``derivative_sigma``; the coarse levels keep 1.0) by measurement.

Set-up
------
* **Tuning pairs** (seeds 8000+, no table of the project uses them): two
  Cemagref-like turbulence pairs, vortex drifts of 8 / 16 px (2 % noise) and 5 px
  (5 % noise), a 6-px rotation at 2 % and at 0 % noise, a Lamb–Oseen vortex
  (Γ = 1800), a uniform shift (3.3, −1.2) px of small particles and a cellular
  flow.  Default H&S at each σ of :data:`SIGMAS`; the σ with the lowest geometric
  mean error becomes the default.
* **Check pairs** (after the choice): every third-party pair with truth in
  ``$FEMFLOW_DATA`` (as in docs/robustness.md), the thesis' rotation case A
  (back-warp) and the large-motion pairs of docs/robustness.md, at σ = 1 (the
  thesis) and at the chosen σ.

Errors: mean endpoint error (px) over each pair's interior (as in the tables they
come from).  ``python studies/derivative_filters.py [tune|check|all]`` writes
its sections of docs/horn_schunck.md; ``... stokes`` runs the tuning sweep with
Optical Stokes Flow (docs/stokes.md).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

import femflow as ff
from femflow import flows
from femflow.estimators.coarse_to_fine import DERIVATIVE_SIGMA
from femflow.flows import turbulence as T
from femflow.imaging import synthetic as syn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import robustness as rb  # noqa: E402
from correlation_openpiv import write_section  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs" / "horn_schunck.md"
#: σ values of the tuning sweep (px; 1.0 = the thesis' filters)
SIGMAS = (1.0, 0.85, 0.7, 0.6, 0.5, 0.4)
#: σ values of the Optical Stokes Flow sweep (each 256² estimate costs 15-30 s)
STOKES_SIGMAS = (1.0, 0.85, 0.7, 0.6)
STOKES_DOCS = DOCS.parent / "stokes.md"


def tuning_pairs(size: int = 256) -> dict:
    """Name -> ``(im1, im2, u, v, selection)``: the tuning pairs (seeds 8000+)."""
    pairs = {}
    for s in (8001, 8002):
        t = T.cemagref_like_pair(seed=s, n=size)
        pairs[f"turbulence (seed {s})"] = (t.im1, t.im2, t.u, t.v, rb.interior(t.u.shape, 8))
    for d, seed, noise in ((8.0, 8003, 2.0), (16.0, 8004, 2.0), (5.0, 8005, 5.0)):
        p = rb.vortex_pair(size, d, seed, noise=noise)
        pairs[f"vortex drift {d:g} px, {noise:g} % (seed {seed})"] = (
            p.im1, p.im2, p.u, p.v, rb.interior(p.u.shape, 14))
    c = (size - 1) / 2
    rot = flows.Rotation(center=(c, c), rate=6.0 / c, linear=True)
    for noise, seed in ((2.0, 8006), (0.0, 8010)):
        p = syn.make_pair((size, size), rot, ppp=0.05, diameter=3.0, diameter_std=0.5,
                          noise=noise, seed=seed)
        pairs[f"rotation 6 px, {noise:g} % (seed {seed})"] = (p.im1, p.im2, p.u, p.v,
                                                             rb.interior(p.u.shape, 14))
    lo = flows.LambOseen(center=(150.0, 90.0), circulation=1800.0, core_radius=14.0)
    p = syn.make_pair((180, 300), lo, ppp=0.04, diameter=3.0, diameter_std=0.7, noise=3.0,
                      seed=8007)
    pairs["Lamb–Oseen Γ = 1800 (seed 8007)"] = (p.im1, p.im2, p.u, p.v,
                                                rb.interior(p.u.shape, 16))

    def shift(x, y):
        return np.full(np.shape(x), 3.3), np.full(np.shape(x), -1.2)

    p = syn.make_pair((size, size), shift, ppp=0.05, diameter=2.5, diameter_std=0.5,
                      noise=1.0, seed=8008)
    pairs["uniform shift (3.3, −1.2) px, d = 2.5 (seed 8008)"] = (
        p.im1, p.im2, p.u, p.v, rb.interior(p.u.shape, 8))
    p = syn.make_pair((size, size), flows.Sinusoidal(amplitude=2.0, wavelength=48.0),
                      ppp=0.05, diameter=3.0, diameter_std=0.5, noise=2.0, seed=8009)
    pairs["cellular flow 2 px / 48 px (seed 8009)"] = (p.im1, p.im2, p.u, p.v,
                                                      rb.interior(p.u.shape, 8))
    return pairs


def check_pairs() -> dict:
    """The pairs checked after the choice: third-party with truth, rotation A, large motion."""
    import hs_rotation
    import robustness_limits as rl

    from femflow.estimators.horn_schunck import THESIS_COARSE_LEVELS

    pairs = {name: (p, {}) for name, p in rb.third_party_pairs().items()}
    rp, _ = hs_rotation.rotation_pair(257)
    thesis = dict(smoothness=hs_rotation.LAMBDA, scale_space=5, normalise=None,
                  noise_weight=False, robust_data=None, warps=1, **THESIS_COARSE_LEVELS)
    pairs["thesis rotation, case A (H&S R+S, back-warp)"] = (
        (rp.im1, rp.im2, rp.u, rp.v, hs_rotation.border_mask((257, 257), 8)), thesis)
    for name, p in rl.large_motion_pairs().items():
        if name not in pairs:
            pairs[name] = (p, {})
    return pairs


def _epe(f, ut, vt, sel) -> float:
    return float(np.hypot(f.u - ut, f.v - vt)[sel].mean())


def sweep(pairs: dict, sigmas, method: str = "horn-schunck", options=None) -> dict:
    """``{pair: {sigma: epe}}``; ``pairs`` values are tuples or ``(tuple, options)``."""
    rows = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for name, item in pairs.items():
            (im1, im2, ut, vt, sel), opts = item if len(item) == 2 else (item, {})
            row = {}
            for s in sigmas:
                t = time.process_time()
                f = ff.estimate(im1, im2, method=method, derivative_sigma=s,
                                **{**(options or {}), **opts})
                row[s] = _epe(f, ut, vt, sel)
                row[f"seconds {s}"] = time.process_time() - t
            rows[name] = row
            print(name, {k: round(v, 4) for k, v in row.items() if not isinstance(k, str)},
                  flush=True)
    return rows


def _geomean(rows: dict, s) -> float:
    return float(np.exp(np.mean([np.log(r[s]) for r in rows.values()])))


def markdown(rows: dict, sigmas, title: str) -> str:
    head = " | ".join(f"σ = {s:g}" for s in sigmas)
    out = [title, "", f"| pair | {head} | best |", "|---|" + "---|" * (len(sigmas) + 1)]
    for name, r in rows.items():
        best = min(sigmas, key=lambda s: r[s])
        out.append(f"| {name} | " + " | ".join(f"{r[s]:.4f}" for s in sigmas)
                   + f" | {best:g} |")
    g = {s: _geomean(rows, s) for s in sigmas}
    out.append("| geometric mean | " + " | ".join(f"{g[s]:.4f}" for s in sigmas)
               + f" | {min(sigmas, key=g.get):g} |")
    ratio = ", ".join(f"{s:g}: {g[s] / g[sigmas[0]]:.3f}" for s in sigmas[1:])
    out += ["", f"Geometric mean over σ = {sigmas[0]:g}: {ratio}.", ""]
    return "\n".join(out)


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "all"
    if what in ("tune", "all"):
        rows = sweep(tuning_pairs(), SIGMAS)
        write_section(DOCS, "derivative-tuning", markdown(
            rows, SIGMAS, "**Tuning pairs (seeds 8000+)** — default H&S, mean endpoint "
            "error (px), interior; σ of the finest level's derivative filters"))
    if what == "stokes":
        rows = sweep(tuning_pairs(), STOKES_SIGMAS, method="stokes")
        write_section(STOKES_DOCS, "derivative-tuning-stokes", markdown(
            rows, STOKES_SIGMAS, "**Tuning pairs (seeds 8000+)** — default Optical Stokes "
            "Flow, mean endpoint error (px), interior; σ of the finest level's derivative "
            "filters"))
    if what in ("check", "all"):
        sig = (1.0, DERIVATIVE_SIGMA)
        rows = sweep(check_pairs(), sig)
        write_section(DOCS, "derivative-check", markdown(
            rows, sig, "**Check pairs** — default H&S (the rotation: the thesis' H&S R+S "
            "settings), mean endpoint error (px), each pair's selection as in the table "
            "it comes from"))
