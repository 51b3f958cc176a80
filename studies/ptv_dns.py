"""PTV on particles advected through femflow's 2-D turbulence DNS, detected from images.

Problem: decaying 2-D turbulence (pseudo-spectral DNS,
:func:`femflow.ptv.synthetic.turbulence_2d`: 512² periodic box, the camera
sees the central 384² px; 0.015 particles/px², mean spacing ≈ 8.2 px; peak
displacement ≈ 1 mean spacing per frame; the flow evolves between frames;
particles stream in and out across the view border and 3 % of them are
invisible in each frame).  Each frame is rendered as a particle image
(diameter 3 ± 0.6 px, peak intensity 0.5–1, noise σ = 0.01) and the
particles are *detected* (:func:`femflow.ptv.detect`, mask correlation), so
overlaps, missed and spurious detections and sub-pixel errors are real.  A
detected point is identified with the true particle within 1 px; a
reported match is correct if both ends are the same true particle.

Measured per frame pair: yield and reliability of VAR (pair, defaults),
VAR sequence (all frames jointly, λ_t = 10), NRX relaxation, trackpy and
nearest neighbour (NRX and trackpy with search radius 1.2 × the true peak
displacement, an oracle setting), and the same on the true (undetected)
positions.  No default was tuned on this flow.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import femflow as ff  # noqa: E402
from femflow.imaging.synthetic import render_particles  # noqa: E402
from femflow.ptv import synthetic  # noqa: E402
from femflow.ptv.predictor import mean_spacing  # noqa: E402


def _identify(detected, true_pts, true_ids, radius):
    d, i = cKDTree(true_pts).query(detected)
    return np.where(d <= radius, true_ids[i], -1), d[d <= radius]


def _truth(ia, ib):
    t = synthetic.true_targets(ia, np.where(ib >= 0, ib, -2))
    t[ia < 0] = -1
    return t


def _pct(sc):
    return round(100 * sc["yield"], 2), round(100 * sc["reliability"], 2)


def _methods(a, b, sr):
    return {
        "VAR": lambda: ff.ptv.track(a, b),
        "NRX": lambda: ff.ptv.relaxation(a, b, max_displacement=sr),
        "trackpy": lambda: ff.ptv.trackpy_link(a, b, search_range=sr),
        "NN": lambda: ff.ptv.nearest_neighbour(a, b),
    }


def run(*, n_frames: int = 4, box: int = 512, view: int = 384,
        particle_density: float = 0.015, max_displacement: float = 8.0, loss: float = 0.03,
        diameter: float = 3.0, noise: float = 0.01, seed: int = 3, sequence: bool = True,
        match_radius: float = 1.0, k0: float = 6.0) -> dict:
    """Advect, render, detect, track; returns a dict of rows (percentages)."""
    ps = synthetic.turbulence_2d(n_frames=n_frames, box=box, view=view,
                                 particle_density=particle_density,
                                 max_displacement=max_displacement, loss=loss, k0=k0,
                                 seed=seed)
    rng = np.random.default_rng(seed + 1)
    det, ids, errs = [], [], []
    for k in range(n_frames):
        p = ps.frames[k]
        diam = np.clip(diameter + 0.2 * diameter * rng.standard_normal(len(p)),
                       0.5 * diameter, None)
        im = render_particles((view, view), p[:, 0], p[:, 1], diameter=diam,
                              intensity=rng.uniform(0.5, 1.0, len(p)))
        im = np.clip(im + rng.normal(0.0, noise, im.shape), 0.0, 1.0)
        q = ff.ptv.detect(im, method="mask-correlation", diameter=diameter)
        i, e = _identify(q, p, ps.ids[k], match_radius)
        det.append(q)
        ids.append(i)
        errs.append(e)
    s = mean_spacing(ps.frames[0])
    out = {"params": dict(n_frames=n_frames, box=box, view=view,
                          particle_density=particle_density,
                          max_displacement=max_displacement, loss=loss, diameter=diameter,
                          noise=noise, seed=seed, k0=k0),
           "spacing": round(s, 2), "true": [len(f) for f in ps.frames],
           "detected": [len(q) for q in det],
           "spurious": [int((i < 0).sum()) for i in ids],
           "detection_rms_px": round(float(np.sqrt(np.mean(np.concatenate(errs) ** 2))), 3),
           "rows": []}
    for k in range(n_frames - 1):
        p1, p2, tt = ps.pair(k, k + 1)
        ok = tt >= 0
        dmax = float(np.max(np.linalg.norm(p2[tt[ok]] - p1[ok], axis=1)))
        sr = 1.2 * dmax
        for source, (a, b, truth) in (("detected", (det[k], det[k + 1],
                                                     _truth(ids[k], ids[k + 1]))),
                                      ("true positions", (p1, p2, tt))):
            for name, fn in _methods(a, b, sr).items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    t0 = time.perf_counter()
                    try:
                        m = fn()
                    except Exception as exc:  # noqa: BLE001 - a baseline may refuse a set
                        out["rows"].append({"pair": f"{k}→{k + 1}", "source": source,
                                            "method": name, "error": str(exc)[:70]})
                        continue
                    dt = time.perf_counter() - t0
                sc = ff.ptv.scores(m.target, truth)
                out["rows"].append({"pair": f"{k}→{k + 1}", "source": source, "method": name,
                                    "possible": sc["n_true"], "reported": sc["n_reported"],
                                    "yield": _pct(sc)[0], "reliability": _pct(sc)[1],
                                    "peak_spacings": round(dmax / s, 2),
                                    "seconds": round(dt, 2)})
    if sequence:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            seq = ff.ptv.track_sequence(det)
        for k, r in enumerate(seq.pairs):
            sc = ff.ptv.scores(r.target, _truth(ids[k], ids[k + 1]))
            out["rows"].append({"pair": f"{k}→{k + 1}", "source": "detected",
                                "method": "VAR sequence", "possible": sc["n_true"],
                                "reported": sc["n_reported"], "yield": _pct(sc)[0],
                                "reliability": _pct(sc)[1], "peak_spacings": None,
                                "seconds": round(seq.info["timings"]["total"], 2)})
    return out


def to_markdown(res: dict) -> str:
    p = res["params"]
    lines = ["# PTV on DNS turbulence particles detected from images", "",
             f"Decaying 2-D turbulence (femflow DNS, {p['box']}² periodic box, central "
             f"{p['view']}² px view), {p['particle_density']} particles/px² (mean spacing "
             f"{res['spacing']} px), peak displacement {p['max_displacement']} px/frame, "
             f"{100 * p['loss']:.0f} % of the particles invisible per frame plus in/outflow "
             f"across the view border; images with d = {p['diameter']} ± 20 % px, noise "
             f"σ = {p['noise']}, mask-correlation detection; seed {p['seed']}. "
             f"True particles per frame {res['true']}, detected {res['detected']} "
             f"(spurious {res['spurious']}), detection RMS error {res['detection_rms_px']} px. "
             "NRX and trackpy search 1.2 × the true peak displacement (oracle). "
             "Yield / reliability in %.", "",
             "| pair | points | method | possible | reported | yield % | reliability % | s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if "error" in r:
            lines.append(f"| {r['pair']} | {r['source']} | {r['method']} | failed: "
                         f"{r['error']} | | | | |")
            continue
        lines.append(f"| {r['pair']} | {r['source']} | {r['method']} | {r['possible']} | "
                     f"{r['reported']} | {r['yield']:.2f} | {r['reliability']:.2f} | "
                     f"{r['seconds']} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[1] / "docs" / "ptv_dns.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
