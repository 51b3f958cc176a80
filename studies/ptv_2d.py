"""2-D variational PTV on the impinging-jet analogue of VSJ 301 (thesis §4.2.3).

Problem: ≈ 4,150 particles per frame in a light sheet, an impinging jet
with ≤ 10 px/frame, 10 frames (:func:`femflow.ptv.synthetic.impinging_jet_2d`),
some particles leaving/entering the sheet and a slight depth shear so the
2-D projection is not exactly smooth.  Measured: yield E_Y and reliability
E_R per frame pair for image pairs and for the whole sequence with temporal
smoothness (Table 4.4 analogue), the yield/reliability-vs-iteration curve
(Fig. 4.28), the λ sensitivity (Fig. 4.29), the dependence on particle
spacing (view size) and the baselines nearest neighbour, trackpy and the
relaxation method NRX.

Thesis reference figures (VSJ 301): pair 0→1 E_Y 96.34 %, E_R 95.93 %
(720 iterations); sequence 97.72 % / 96.41 % (λ_temp = 10); other pairs
93–97 %; results insensitive to λ over a wide range.
"""

from __future__ import annotations

import numpy as np

import femflow as ff
from femflow.ptv import synthetic

THESIS = {"pair01": (96.34, 95.93), "sequence01": (97.72, 96.41)}


def _pct(sc):
    return round(100 * sc["yield"], 2), round(100 * sc["reliability"], 2)


def run(*, n_particles: int = 4150, n_frames: int = 10, size: int = 768,
        inlier_step: float | None = None, lambdas=(0.01, 0.03, 0.1, 0.3, 1.0, 3.0),
        sizes=(256, 512, 768), sequence: bool = True, baselines: bool = True,
        n_pairs: int | None = None, curve: bool = True, seed: int = 0) -> dict:
    """Run the 2-D study; returns a dict of tables (percentages)."""
    ps = synthetic.impinging_jet_2d(n_particles=n_particles, n_frames=n_frames, size=size,
                                    seed=seed)
    out: dict = {"params": dict(n_particles=n_particles, n_frames=n_frames, size=size,
                                inlier_step=inlier_step, seed=seed)}
    pairs = []
    for k in range(n_frames - 1 if n_pairs is None else n_pairs):
        p1, p2, truth = ps.pair(k, k + 1)
        m = ff.ptv.track(p1, p2, inlier_step=inlier_step)
        row = {"pair": f"{k:02d}-{k + 1:02d}", "possible": int((truth >= 0).sum()),
               "var": _pct(ff.ptv.scores(m.target, truth)), "iterations": m.info["iterations"],
               "time_s": round(m.info["timings"]["total"], 2)}
        if baselines:
            row["nn"] = _pct(ff.ptv.scores(ff.ptv.nearest_neighbour(p1, p2).target, truth))
            row["trackpy"] = _pct(ff.ptv.scores(
                ff.ptv.trackpy_link(p1, p2, search_range=11.0).target, truth))
            try:
                row["nrx"] = _pct(ff.ptv.scores(
                    ff.ptv.relaxation(p1, p2, max_displacement=11.0).target, truth))
            except ValueError as exc:      # too dense for the candidate budget
                row["nrx"] = str(exc)[:60]
        pairs.append(row)
    out["pairs"] = pairs
    if sequence and pairs:
        seq = ff.ptv.track_sequence(ps.frames, temporal=10.0, inlier_step=inlier_step)
        for k, r in enumerate(seq.pairs[:len(pairs)]):
            truth = synthetic.true_targets(ps.ids[k], ps.ids[k + 1])
            pairs[k]["sequence"] = _pct(ff.ptv.scores(r.target, truth))
        out["sequence_info"] = {"iterations": seq.info["iterations"],
                                "time_s": round(seq.info["timings"]["total"], 1),
                                "n_tracks": seq.info["n_tracks"]}
    # Fig. 4.28: yield / reliability vs iteration, pair 0 -> 1
    p1, p2, truth = ps.pair(0, 1)
    curve_rows: list = []

    def cb(it, state):
        st = state[0]
        tgt = np.where(st["inlier"], st["nearest"], -1)
        sc = ff.ptv.scores(tgt, truth)
        curve_rows.append((it, round(100 * sc["yield"], 2), round(100 * sc["reliability"], 2),
                      round(100 * float(st["inlier"].mean()), 1)))

    if curve:
        ff.ptv.track(p1, p2, inlier_step=inlier_step, callback=cb)
        out["curve"] = curve_rows
    # Fig. 4.29: λ sensitivity
    out["lambda"] = [(lam, *_pct(ff.ptv.scores(
        ff.ptv.track(p1, p2, smoothness=lam, inlier_step=inlier_step).target, truth)))
        for lam in lambdas]
    # particle spacing (view size) at fixed particle count and speed
    dens = []
    for sz in sizes:
        q = synthetic.impinging_jet_2d(n_particles=n_particles, n_frames=2, size=sz, seed=seed)
        a, b, t = q.pair(0, 1)
        from scipy.spatial import cKDTree
        spacing = float(np.median(cKDTree(b).query(b, k=2)[0][:, 1]))
        row = {"size": sz, "spacing": round(spacing, 2),
               "var": _pct(ff.ptv.scores(ff.ptv.track(a, b, inlier_step=inlier_step).target, t)),
               "nn": _pct(ff.ptv.scores(ff.ptv.nearest_neighbour(a, b).target, t))}
        dens.append(row)
    out["spacing"] = dens
    return out


def _schedule(step) -> str:
    if step is None:
        return ("`ff.ptv.track` defaults (predictor, Q1 grid of 2 spacings, 50 % initial "
                "outliers, 10 % admitted per iteration)")
    return f"{100 * step:.2f} % admitted per iteration"


def to_markdown(res: dict) -> str:
    p = res["params"]
    lines = ["# 2-D variational PTV — impinging-jet analogue of VSJ 301", "",
             f"{p['n_particles']} particles/frame, {p['size']}² px view, ≤ 10 px/frame, "
             f"{p['n_frames']} frames, λ = 0.1, α = 0.8, "
             f"{_schedule(p['inlier_step'])}, seed {p['seed']}. "
             "Yield / reliability in %.", "",
             "## Table 4.4 analogue: pairs vs sequence (λ_t = 10)", "",
             "| frames | possible | VAR pair | VAR sequence | NN | trackpy | NRX | iters | s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in res.get("pairs", []):
        f = lambda v: v if isinstance(v, str) else f"{v[0]:.2f} / {v[1]:.2f}"  # noqa: E731
        lines.append(f"| {r['pair']} | {r['possible']} | {f(r['var'])} | "
                     f"{f(r.get('sequence', '–'))} | {f(r.get('nn', '–'))} | "
                     f"{f(r.get('trackpy', '–'))} | {f(r.get('nrx', '–'))} | "
                     f"{r['iterations']} | {r['time_s']} |")
    if "sequence_info" in res:
        si = res["sequence_info"]
        lines += ["", f"Sequence: {si['iterations']} iterations, {si['time_s']} s, "
                  f"{si['n_tracks']} tracks."]
    lines += ["", "Thesis (VSJ 301): pair 00–01 96.34 / 95.93, sequence 97.72 / 96.41."]
    c = res.get("curve", [])
    if c:
        lines += ["", "## Fig. 4.28 analogue: yield / reliability vs iteration (pair 00–01)",
                  "", "| iteration | yield | reliability | inliers % |", "|---|---|---|---|"]
        for row in c[:: max(1, len(c) // 15)] + [c[-1]]:
            lines.append("| " + " | ".join(str(v) for v in row) + " |")
    lines += ["", "## Fig. 4.29 analogue: λ sensitivity (pair 00–01)", "",
              "| λ | yield | reliability |", "|---|---|---|"]
    lines += [f"| {lam} | {y} | {r} |" for lam, y, r in res.get("lambda", [])]
    lines += ["", "## Particle spacing: same particles and speeds in smaller views", "",
              "| view px | median NN spacing px | VAR | NN |", "|---|---|---|---|"]
    for r in res.get("spacing", []):
        lines.append(f"| {r['size']} | {r['spacing']} | {r['var'][0]} / {r['var'][1]} | "
                     f"{r['nn'][0]} / {r['nn'][1]} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[1] / "docs" / "ptv_2d.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
