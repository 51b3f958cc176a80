"""Benchmark: variational PTV vs trackpy linking, time per frame pair and cost growth.

Particle sets of the synthetic jet flows with N = 1,250 … 10,000 particles;
the view grows with N so the particle spacing (and so the difficulty) stays
that of the study sets (2-D: ≈ 5.7 px median spacing, ≤ 10 px/frame; 3-D:
≈ 9.4 voxels, ≤ 6 voxels/frame).  Both tools run on the same points in the
same process, one after the other; reported: wall time per pair, the ratio,
yield/reliability of both, and the exponent p of t ∝ N^p fitted by
``np.polyfit(log N, log t, 1)``.  Timed results are never asserted in tests.
"""

from __future__ import annotations

import os

# single-threaded BLAS for both tools: multi-threaded OpenBLAS makes the level-1 calls
# inside CG (vectors > ~8k entries) 20-60x slower on a busy 2-core machine (measured)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

import femflow as ff  # noqa: E402
from femflow.ptv import synthetic  # noqa: E402


def _sets(d: int, n: int, seed: int):
    if d == 2:
        size = int(round(768 * np.sqrt(n / 4150)))
        ps = synthetic.impinging_jet_2d(n_particles=n, n_frames=2, size=size, seed=seed)
        return ps.pair(0, 1), 11.0
    size = int(round(256 * (n / 3500) ** (1 / 3)))
    ps = synthetic.jet_shear_3d(n_particles=n, n_frames=2, size=size, seed=seed)
    return ps.pair(0, 1), 7.0


def run(*, counts=(1250, 2500, 5000, 10000), dims=(2, 3), inlier_step: float = 0.01,
        seed: int = 0) -> dict:
    import trackpy  # noqa: F401 - import outside the timed region (it takes seconds)

    # warm-up call so neither tool pays first-call costs inside the timings
    (w1, w2, _), wsr = _sets(2, 300, seed)
    ff.ptv.track(w1, w2, inlier_step=0.05)
    ff.ptv.trackpy_link(w1, w2, search_range=wsr)
    rows = []
    for d in dims:
        for n in counts:
            (p1, p2, truth), sr = _sets(d, n, seed)
            t0 = time.perf_counter()
            m = ff.ptv.track(p1, p2, inlier_step=inlier_step)
            t_var = time.perf_counter() - t0
            t0 = time.perf_counter()
            tp = ff.ptv.trackpy_link(p1, p2, search_range=sr)
            t_tp = time.perf_counter() - t0
            sv, st = ff.ptv.scores(m.target, truth), ff.ptv.scores(tp.target, truth)
            rows.append({"d": d, "n": len(p1), "var_s": t_var, "trackpy_s": t_tp,
                         "ratio": t_var / t_tp, "iterations": m.info["iterations"],
                         "var": (100 * sv["yield"], 100 * sv["reliability"]),
                         "trackpy": (100 * st["yield"], 100 * st["reliability"]),
                         "solve_s": m.info["timings"]["solve"],
                         "nn_s": m.info["timings"]["nn_query"]})
    fits = {}
    for d in dims:
        r = [x for x in rows if x["d"] == d]
        n = np.array([x["n"] for x in r], float)
        for key in ("var_s", "trackpy_s"):
            t = np.array([x[key] for x in r])
            fits[(d, key)] = float(np.polyfit(np.log(n), np.log(t), 1)[0])
    return {"rows": rows, "exponents": fits, "inlier_step": inlier_step}


def to_markdown(res: dict) -> str:
    lines = ["# Benchmark: variational PTV vs trackpy", "",
             f"One frame pair per row, same process, VAR with {100 * res['inlier_step']:.2f} % "
             "admitted per iteration (the thesis' 0.1 % needs ≈ 755 iterations: multiply "
             "s/iter), trackpy "
             "`link_df` with adaptive search. Times in s, single-threaded BLAS "
             "(shared 2-core machine: absolute times pessimistic, ratios meaningful).", "",
             "| d | N | VAR s | trackpy s | VAR/trackpy | VAR iters | VAR s/iter | VAR solve s "
             "| VAR E_Y / E_R | trackpy E_Y / E_R |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['d']} | {r['n']} | {r['var_s']:.2f} | {r['trackpy_s']:.2f} | "
                     f"{r['ratio']:.1f} | {r['iterations']} | {r['var_s'] / r['iterations']:.4f} | "
                     f"{r['solve_s']:.2f} | "
                     f"{r['var'][0]:.2f} / {r['var'][1]:.2f} | "
                     f"{r['trackpy'][0]:.2f} / {r['trackpy'][1]:.2f} |")
    lines += ["", "Fitted cost exponents p (t ∝ N^p):", ""]
    for (d, key), p in res["exponents"].items():
        lines.append(f"- {d}-D {key.replace('_s', '')}: p = {p:.2f}")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import pathlib

    res = run()
    out = pathlib.Path(__file__).resolve().parents[2] / "docs" / "bench_ptv.md"
    out.write_text(to_markdown(res))
    print(out.read_text())
