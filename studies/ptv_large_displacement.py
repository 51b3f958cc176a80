"""Large displacements: variational PTV with and without the correlation predictor.

Problem: held-out flows no default was tuned on — a Lamb–Oseen vortex plus a
sinusoidal jet in 2-D (:func:`femflow.ptv.synthetic.vortex_jet_2d`, 4,000
particles on 512² px, 5 % of the particles lost per frame) and the ABC flow
in 3-D (:func:`femflow.ptv.synthetic.abc_flow_3d`, 10,000 particles in 256³
voxels, 10 % lost per frame) — with the peak displacement set to a multiple
of the mean particle spacing ``s = (V / N)^(1/d)`` of frame 1 (4,000
particles on 512²: s ≈ 8.3 px).  Several seeds per case.  Measured: yield
E_Y and reliability E_R of VAR with the predictor (default), VAR without it
(the thesis algorithm), the predictor alone (nearest neighbour of the
predicted position), nearest neighbour and trackpy (search range 1.2 × the
true peak displacement: an oracle setting that favours trackpy).

The predictor's defaults were chosen on the impinging-jet and jet-shear sets
of :mod:`femflow.ptv.synthetic`; the flows here were not used for tuning.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import femflow as ff  # noqa: E402
from femflow.ptv import synthetic  # noqa: E402
from femflow.ptv.predictor import correlation_predictor, mean_spacing  # noqa: E402


def _pct(sc) -> tuple[float, float]:
    return round(100 * sc["yield"], 2), round(100 * sc["reliability"], 2)


def _case(d: int, factor: float, seed: int, *, n2: int, n3: int, flow: str = "abc"):
    if d == 2:
        size, loss, n = 512, 0.05, n2
        s = size / np.sqrt(n * (1 - loss))
        ps = synthetic.vortex_jet_2d(size=size, max_displacement=factor * s, n_particles=n,
                                     loss=loss, seed=seed)
    else:
        size, loss, n = 256, 0.10, n3
        s = size / (n * (1 - loss)) ** (1 / 3)
        make = synthetic.abc_flow_3d if flow == "abc" else synthetic.kinematic_turbulence_3d
        ps = make(size=size, max_displacement=factor * s, n_particles=n, loss=loss, seed=seed)
    return ps.pair(0, 1), loss


def run(*, factors2=(0.5, 1.0, 1.25, 1.5), factors3=(0.5, 0.75, 1.0), seeds=(11, 12),
        n2: int = 4000, n3: int = 10000, thesis_schedule: bool = False,
        baselines: bool = True) -> dict:
    """Run the 2-D and 3-D sweeps; returns rows of percentages and timings."""
    rows = []
    cases = [(2, "vortex-jet", f) for f in factors2]
    cases += [(3, fl, f) for fl in ("abc", "kinematic") for f in factors3]
    for d, flow, f in cases:
        for seed in seeds:
            (p1, p2, truth), loss = _case(d, f, seed, n2=n2, n3=n3, flow=flow)
            ok = truth >= 0
            s = mean_spacing(p1)
            dmax = float(np.max(np.linalg.norm(p2[truth[ok]] - p1[ok], axis=1)))
            row = {"d": d, "flow": flow, "factor": f, "seed": seed, "n": len(p1),
                   "loss": loss,
                   "spacing": round(s, 2), "max_disp_spacings": round(dmax / s, 2)}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                t0 = time.perf_counter()
                m = ff.ptv.track(p1, p2)
                row["var_s"] = round(time.perf_counter() - t0, 2)
                row["var"] = _pct(ff.ptv.scores(m.target, truth))
                u, _ = correlation_predictor(p1, p2)
                dist, nn = cKDTree(p2).query(p1 + u)
                tau = m.info["cutoff"]
                row["pred_nn"] = _pct(ff.ptv.scores(np.where(dist <= tau, nn, -1), truth))
                if thesis_schedule:
                    m0 = ff.ptv.track(p1, p2, predictor=None)
                    row["var_nopred"] = _pct(ff.ptv.scores(m0.target, truth))
                else:
                    m0 = ff.ptv.track(p1, p2, predictor=None, inlier_step=0.01)
                    row["var_nopred"] = _pct(ff.ptv.scores(m0.target, truth))
            if baselines:
                row["nn"] = _pct(ff.ptv.scores(ff.ptv.nearest_neighbour(p1, p2).target,
                                               truth))
                t0 = time.perf_counter()
                tp = ff.ptv.trackpy_link(p1, p2, search_range=1.2 * dmax)
                row["trackpy_s"] = round(time.perf_counter() - t0, 2)
                row["trackpy"] = _pct(ff.ptv.scores(tp.target, truth))
            rows.append(row)
    return {"rows": rows, "thesis_schedule": thesis_schedule}


def to_markdown(res: dict) -> str:
    sched = "0.1 %" if res["thesis_schedule"] else "1 %"
    lines = ["# Large displacements: the correlation predictor (held-out flows)", "",
             "2-D: vortex + sinusoidal jet, 4,000 particles on 512² px, 5 % lost per frame; "
             "3-D: ABC flow and kinematic-simulation turbulence (64 random divergence-free "
             "modes, E ∝ k^-5/3, 1–4 periods per view), 10,000 particles in 256³ voxels, "
             "10 % lost per frame. Peak "
             "displacement in mean spacings s = (V/N)^(1/d). Yield / reliability in %. "
             "VAR = `ff.ptv.track` defaults (predictor, Q1 grid of 2 spacings, 50 % initial "
             "outliers, 10 %/iteration); "
             "VAR no pred. = the "
             f"thesis algorithm without predictor at {sched}/iteration; pred.+NN = nearest "
             "neighbour of the predicted position within the cut-off; trackpy with search "
             "range 1.2 × true peak displacement (oracle).", "",
             "| flow | peak/s | seed | N | VAR | VAR no pred. | pred.+NN | NN | trackpy "
             "| VAR s | trackpy s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda v: "–" if v is None else f"{v[0]:.2f} / {v[1]:.2f}"  # noqa: E731
    for r in res["rows"]:
        lines.append(f"| {r['d']}-D {r['flow']} | {r['max_disp_spacings']} | {r['seed']} | "
                     f"{r['n']} | "
                     f"{f(r['var'])} | {f(r.get('var_nopred'))} | {f(r['pred_nn'])} | "
                     f"{f(r.get('nn'))} | {f(r.get('trackpy'))} | {r['var_s']} | "
                     f"{r.get('trackpy_s', '–')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[1] / "docs" / "ptv_large_displacement.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
