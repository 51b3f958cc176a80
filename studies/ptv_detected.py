"""Detected-particle comparison of VAR, NRX, trackpy and NN (thesis Table 4.3 analogue).

Problem: images rendered from the 2-D impinging-jet set
(:func:`femflow.ptv.synthetic.impinging_jet_2d`, 3 px particles with
random peak intensity) are run through detection
(:func:`femflow.ptv.detect`, particle-mask correlation) and the detected
points are tracked — detection + tracking end to end.  A detected point is
identified with the true particle within ``match_radius`` px (else it is
spurious); a reported match is correct if both ends are the same true
particle.  Measured per method and frame spacing: detected particles,
estimated matches, correct matches, reliability, plus the detection error.

Thesis reference (VSJ 301, mask-correlation detection): VAR 0→1 872
matches, 865 correct (99.20 %), 0→2 904 / 885 (97.90 %); NRX 0→1 808 / 788
(97.52 %), 0→2 714 / 680 (95.24 %); BCC 91.6 %; four-frame FIT 88.7 %.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

import femflow as ff
from femflow.imaging.synthetic import render_particles
from femflow.ptv import synthetic


def _identify(detected, true_pts, true_ids, radius):
    d, i = cKDTree(true_pts).query(detected)
    ids = np.where(d <= radius, true_ids[i], -1)
    return ids, d[d <= radius]


def run(*, n_particles: int = 4150, size: int = 768, gaps=(1, 2), diameter: float = 3.0,
        match_radius: float = 1.0, inlier_step: float | None = None, noise: float = 0.01,
        seed: int = 0) -> dict:
    """Render, detect, track; returns a dict per frame gap and method."""
    ps = synthetic.impinging_jet_2d(n_particles=n_particles, n_frames=max(gaps) + 1,
                                    size=size, seed=seed)
    rng = np.random.default_rng(seed + 7)
    det, ids, errs = [], [], []
    for k in range(max(gaps) + 1):
        p = ps.frames[k]
        inten = rng.uniform(0.5, 1.0, len(p))
        im = render_particles((size, size), p[:, 0], p[:, 1], diameter=diameter,
                              intensity=inten)
        im = im + rng.normal(0.0, noise, im.shape)
        q = ff.ptv.detect(im, method="mask-correlation", diameter=diameter)
        i, e = _identify(q, p, ps.ids[k], match_radius)
        det.append(q)
        ids.append(i)
        errs.append(e)
    out = {"params": dict(n_particles=n_particles, size=size, diameter=diameter, noise=noise,
                          inlier_step=inlier_step, seed=seed),
           "detected": [len(q) for q in det], "true": [len(f) for f in ps.frames[:len(det)]],
           "detection_rms_px": round(float(np.sqrt(np.mean(np.concatenate(errs) ** 2))), 4),
           "rows": []}
    for g in gaps:
        a, b = det[0], det[g]
        ia, ib = ids[0], ids[g]
        # true matching between detected sets (spurious detections have no partner)
        truth = synthetic.true_targets(ia, np.where(ib >= 0, ib, -2))
        truth[ia < 0] = -1
        sr = 11.0 * g
        methods = {
            "VAR": lambda a=a, b=b: ff.ptv.track(a, b, inlier_step=inlier_step),
            "NRX": lambda a=a, b=b, sr=sr: ff.ptv.relaxation(a, b, max_displacement=sr),
            "trackpy": lambda a=a, b=b, sr=sr: ff.ptv.trackpy_link(a, b, search_range=sr),
            "NN": lambda a=a, b=b: ff.ptv.nearest_neighbour(a, b),
        }
        for name, fn in methods.items():
            try:
                m = fn()
            except Exception as exc:  # noqa: BLE001 - a baseline may refuse a dense set
                out["rows"].append({"gap": g, "method": name, "error": str(exc)[:80]})
                continue
            sc = ff.ptv.scores(m.target, truth)
            out["rows"].append({"gap": g, "method": name, "estimated": sc["n_reported"],
                                "correct": sc["n_correct"], "possible": sc["n_true"],
                                "reliability": round(100 * sc["reliability"], 2),
                                "yield": round(100 * sc["yield"], 2)})
    return out


def _schedule(step) -> str:
    if step is None:
        return ("`ff.ptv.track` defaults (predictor, Q1 grid of 2 spacings, 50 % initial "
                "outliers, 10 % admitted per iteration)")
    return f"{100 * step:.2f} % admitted per iteration"


def to_markdown(res: dict) -> str:
    p = res["params"]
    lines = ["# Detected particles: VAR vs NRX vs trackpy vs NN (Table 4.3 analogue)", "",
             f"Images {p['size']}² px rendered from the 2-D jet set ({p['n_particles']} "
             f"particles, d = {p['diameter']} px, peak 0.5–1, noise σ = {p['noise']}), "
             "particle-mask correlation detection (5 × 5 Gaussian mask), seed "
             f"{p['seed']}. Detected per frame: {res['detected']} of {res['true']} true; "
             f"detection RMS error {res['detection_rms_px']} px.", "",
             "| frames | method | estimated | correct | possible | reliability % | yield % |",
             "|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if "error" in r:
            lines.append(f"| 0→{r['gap']} | {r['method']} | failed: {r['error']} | | | | |")
        else:
            lines.append(f"| 0→{r['gap']} | {r['method']} | {r['estimated']} | {r['correct']} "
                         f"| {r['possible']} | {r['reliability']:.2f} | {r['yield']:.2f} |")
    lines += ["", "Thesis (VSJ 301): VAR 0→1 872/865 (99.20 %), 0→2 904/885 (97.90 %); "
              "NRX 0→1 808/788 (97.52 %), 0→2 714/680 (95.24 %)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[1] / "docs" / "ptv_detected.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
