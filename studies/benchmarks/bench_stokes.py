"""Cost of Optical Stokes Flow against Horn–Schunck and second order, same pairs, same run.

All three estimators run on the same Cemagref-like turbulent pairs
(:func:`femflow.flows.turbulence.cemagref_like_pair`, centre crop of ``n``²)
through the same coarse-to-fine driver.  Reported: wall time, its ratio to
H&S, the Stokes state/adjoint solve counts and times from ``flow.info["stokes"]``,
the cost per optimiser iteration (one state + one adjoint solve for L-BFGS),
and the fitted scaling exponent of the Stokes time against the pixel count.

``python studies/benchmarks/bench_stokes.py [n ...]`` prints the markdown table
and writes it into its section of docs/stokes.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.flows.turbulence import cemagref_like_pair

METHODS = {"horn-schunck": {}, "second-order": {}, "stokes": {}}


def run(*, sizes=(128, 256), seed: int = 2006) -> dict:
    pair = cemagref_like_pair(seed=seed)
    out: dict = {"sizes": list(sizes), "results": {}}
    for n in sizes:
        o = (pair.im1.shape[0] - n) // 2
        sl = (slice(o, o + n), slice(o, o + n))
        res = {}
        for m, opts in METHODS.items():
            t0 = time.perf_counter()
            flow = ff.estimate(pair.im1[sl], pair.im2[sl], method=m, **opts)
            rec = {"time": time.perf_counter() - t0}
            if m == "stokes":
                st = flow.info["stokes"]
                rec.update({k: st[k] for k in ("state_solves", "adjoint_solves", "state_time",
                                               "adjoint_time", "minres_iterations",
                                               "optimizer_iterations")})
                rec["per_iteration"] = ((st["state_time"] + st["adjoint_time"])
                                        / max(st["optimizer_iterations"], 1))
                rec["converged"] = flow.info["converged"]
            res[m] = rec
        out["results"][n] = res
    if len(sizes) > 1:
        npx = np.array(sizes, dtype=float) ** 2
        t = np.array([out["results"][n]["stokes"]["time"] for n in sizes])
        out["stokes_exponent"] = float(np.polyfit(np.log(npx), np.log(t), 1)[0])
    return out


def to_markdown(res: dict) -> str:
    lines = ["| size | H&S (s) | 2nd order (s) | Stokes (s) | Stokes / H&S | state + adjoint "
             "solves | solve time (s) | per L-BFGS iteration (s) | converged |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n in res["sizes"]:
        r = res["results"][n]
        s = r["stokes"]
        lines.append(f"| {n}² | {r['horn-schunck']['time']:.1f} | {r['second-order']['time']:.1f}"
                     f" | {s['time']:.1f} | {s['time'] / r['horn-schunck']['time']:.0f}× | "
                     f"{s['state_solves']} + {s['adjoint_solves']} | "
                     f"{s['state_time'] + s['adjoint_time']:.1f} | {s['per_iteration']:.2f} | "
                     f"{s['converged']} |")
    if "stokes_exponent" in res:
        lines.append(f"\nStokes time ∝ pixels^{res['stokes_exponent']:.2f}.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from correlation_openpiv import write_section

    sizes = tuple(int(a) for a in sys.argv[1:]) or (128, 256)
    result = run(sizes=sizes)
    text = to_markdown(result)
    write_section(Path(__file__).resolve().parents[2] / "docs" / "stokes.md", "benchmark", text)
    print(text)
