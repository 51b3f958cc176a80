"""3-D variational PTV on the jet-shear analogue of VSJ 331 (thesis §4.2.3, Table 4.5).

Problem: ≈ 3,500 particles in a 256³ voxel volume, a swirling round jet
with a shear layer (≤ 6 voxels/frame, median particle spacing ≈ 9.4),
a random fraction 0–40 % of the particles removed from *both* frames,
frame spacing 1 (00→01), 2 (00→02) and 3 (00→03, with and without an
initial guess).  Measured: possible matches, yield E_Y and reliability E_R.

Thesis reference figures (VSJ 331): 00→01 E_Y 100 %, E_R 99.76 %, and
E_Y ≥ 99.93 %, E_R ≥ 99.26 % up to 40 % removal; 00→02 ≥ 98.2 % up to
20 % removal and breakdown (≈ 30–45 %) beyond; 00→03 fails (0 %) unless
the algorithm is given a good initial guess.
"""

from __future__ import annotations

import numpy as np

import femflow as ff
from femflow.ptv import synthetic

THESIS_0001 = {0: (100.0, 99.76), 10: (100.0, 99.60), 20: (100.0, 99.40), 40: (100.0, 99.26)}


def run(*, n_particles: int = 3500, removals=(0, 5, 10, 15, 20, 25, 30, 35, 40),
        steps=(1, 2), inlier_step: float | None = None, third_frame: bool = True,
        seed: int = 0) -> dict:
    """Run the removal × frame-spacing table; returns a dict (percentages)."""
    ps = synthetic.jet_shear_3d(n_particles=n_particles, n_frames=4, seed=seed)
    rows = []
    for rem in removals:
        rng = np.random.default_rng(seed + 100 + rem)
        kept = [synthetic.remove_random(f, i, rem / 100.0, rng=rng)
                for f, i in zip(ps.frames, ps.ids, strict=True)]
        row = {"removed": rem}
        for st in steps:
            (a, ia), (b, ib) = kept[0], kept[st]
            truth = synthetic.true_targets(ia, ib)
            m = ff.ptv.track(a, b, inlier_step=inlier_step)
            sc = ff.ptv.scores(m.target, truth)
            nn = ff.ptv.scores(ff.ptv.nearest_neighbour(a, b).target, truth)
            row[st] = {"possible": sc["n_true"], "yield": round(100 * sc["yield"], 2),
                       "reliability": round(100 * sc["reliability"], 2),
                       "nn": (round(100 * nn["yield"], 2), round(100 * nn["reliability"], 2)),
                       "iterations": m.info["iterations"],
                       "time_s": round(m.info["timings"]["total"], 2)}
        rows.append(row)
    out = {"params": dict(n_particles=n_particles, inlier_step=inlier_step, seed=seed),
           "rows": rows}
    if third_frame:
        a, b, truth = ps.pair(0, 3)
        ok = truth >= 0
        mean = (b[truth[ok]] - a[ok]).mean(axis=0)
        plain = ff.ptv.scores(ff.ptv.track(a, b, inlier_step=inlier_step).target, truth)
        guess = ff.ptv.scores(ff.ptv.track(a, b, predictor=None, inlier_step=0.0025,
                                           initial_displacement=mean).target, truth)
        thesis = ff.ptv.scores(ff.ptv.track(a, b, predictor=None,
                                            inlier_step=0.0025).target, truth)
        out["third"] = {"plain": (round(100 * plain["yield"], 2),
                                  round(100 * plain["reliability"], 2)),
                        "mean_guess": (round(100 * guess["yield"], 2),
                                       round(100 * guess["reliability"], 2)),
                        "thesis": (round(100 * thesis["yield"], 2),
                                   round(100 * thesis["reliability"], 2))}
    return out


def _schedule(step) -> str:
    if step is None:
        return ("`ff.ptv.track` defaults (predictor, Q1 grid of 2 spacings, 50 % initial "
                "outliers, 10 % admitted per iteration)")
    return f"{100 * step:.2f} % admitted per iteration"


def to_markdown(res: dict) -> str:
    p = res["params"]
    steps = [k for k in res["rows"][0] if k != "removed"]
    lines = ["# 3-D variational PTV — jet-shear analogue of VSJ 331 (Table 4.5)", "",
             f"{p['n_particles']} particles in 256³ voxels, ≤ 6 voxels/frame, λ = 0.1, "
             f"α = 0.8, {_schedule(p['inlier_step'])}, seed {p['seed']}; "
             "particles removed at random from both frames. Yield / reliability in %.", "",
             "| removed % | " + " | ".join(f"00→0{s}: possible | VAR | NN" for s in steps) + " |",
             "|---|" + "---|---|---|" * len(steps)]
    for r in res["rows"]:
        cells = []
        for s in steps:
            c = r[s]
            cells += [str(c["possible"]), f"{c['yield']:.2f} / {c['reliability']:.2f}",
                      f"{c['nn'][0]:.2f} / {c['nn'][1]:.2f}"]
        lines.append(f"| {r['removed']} | " + " | ".join(cells) + " |")
    if "third" in res:
        t = res["third"]
        lines += ["", f"Every third frame (00→03, no removal): VAR {t['plain'][0]} / "
                  f"{t['plain'][1]}; the thesis schedule without predictor (0.25 %/iteration, "
                  "on the Q1 grid) "
                  f"{t['thesis'][0]} / {t['thesis'][1]}, with the mean displacement as "
                  f"initial guess {t['mean_guess'][0]} / {t['mean_guess'][1]}."]
    lines += ["", "Thesis (VSJ 331) 00→01: 100 / 99.76 at 0 %, ≥ 99.93 / ≥ 99.26 up to 40 %; "
              "00→02 ≥ 98.2 up to 20 %, ≈ 31–45 beyond; 00→03 fails without a guess."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[1] / "docs" / "ptv_3d.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
