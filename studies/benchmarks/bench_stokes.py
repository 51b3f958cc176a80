"""Cost of Optical Stokes Flow against Horn–Schunck and second order, same pairs, same run.

H&S, second order, Optical Stokes Flow with its default (direct) optimiser and with
L-BFGS (25 iterations) run on the same Cemagref-like turbulent pairs
(:func:`femflow.flows.turbulence.cemagref_like_pair`, centre crop of ``n``²)
through the same coarse-to-fine driver.  Reported: wall time, its ratio to H&S,
the mean endpoint error over the interior (8 px border removed), the Stokes
factorisations (time, fill of L + U) and state/adjoint solves from
``flow.info["stokes"]``, and the fitted scaling exponent of the default Stokes time.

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

METHODS = {"horn-schunck": ("horn-schunck", {}), "second-order": ("second-order", {}),
           "stokes": ("stokes", {}),  # default: direct up to 320², tiled above
           "stokes-lbfgs": ("stokes", {"optimizer": "lbfgs"})}


def run(*, sizes=(128, 256), seed: int = 2006, methods=None) -> dict:
    """Sizes up to 256 are centre crops of the 256² pair; larger sizes are pairs of
    their own size (same seed and settings)."""
    pairs = {256: cemagref_like_pair(seed=seed)}
    out: dict = {"sizes": list(sizes), "results": {}}
    names = list(METHODS) if methods is None else list(methods)
    for n in sizes:
        m = max(256, n)
        if m not in pairs:
            pairs[m] = cemagref_like_pair(seed=seed, n=m)
        pair = pairs[m]
        o = (pair.im1.shape[0] - n) // 2
        sl = (slice(o, o + n), slice(o, o + n))
        inner = (slice(8, -8), slice(8, -8))
        res = {}
        for name in names:
            m, opts = METHODS[name]
            t0 = time.perf_counter()
            flow = ff.estimate(pair.im1[sl], pair.im2[sl], method=m, **opts)
            rec = {"time": time.perf_counter() - t0,
                   "epe": float(np.hypot(flow.u - pair.u[sl], flow.v - pair.v[sl])[inner].mean())}
            if m == "stokes":
                st = flow.info["stokes"]
                rec.update({k: st[k] for k in ("direct_solves", "direct_time", "direct_fill",
                                               "state_solves", "adjoint_solves", "state_time",
                                               "adjoint_time", "minres_iterations",
                                               "optimizer_iterations", "optimizer")})
                rec["converged"] = flow.info["converged"]
            res[name] = rec
        out["results"][n] = res
    if len(sizes) > 1 and "stokes" in names:
        npx = np.array(sizes, dtype=float) ** 2
        t = np.array([out["results"][n]["stokes"]["time"] for n in sizes])
        out["stokes_exponent"] = float(np.polyfit(np.log(npx), np.log(t), 1)[0])
    return out


def to_markdown(res: dict) -> str:
    lines = ["| size | method | time (s) | / H&S | EPE (px) | factorisations (s, fill) | "
             "state + adjoint solves (s) | converged |", "|---|---|---|---|---|---|---|---|"]
    for n in res["sizes"]:
        r = res["results"][n]
        t_hs = r["horn-schunck"]["time"] if "horn-schunck" in r else float("nan")
        for name, s in r.items():
            fact = solves = conv = "—"
            if "direct_solves" in s:
                fact = (f"{s['direct_solves']} ({s['direct_time']:.1f} s, "
                        f"{s['direct_fill'] / 1e6:.0f} M)" if s["direct_solves"] else "0")
                solves = (f"{s['state_solves']} + {s['adjoint_solves']} "
                          f"({s['state_time'] + s['adjoint_time']:.1f} s)")
                conv = str(s["converged"])
            label = name if "optimizer" not in s else f"{name} ({', '.join(s['optimizer'])})"
            lines.append(f"| {n}² | {label} | {s['time']:.1f} | {s['time'] / t_hs:.1f}× | "
                         f"{s['epe']:.4f} | {fact} | {solves} | {conv} |")
    if "stokes_exponent" in res:
        lines.append(f"\nDefault Stokes time ∝ pixels^{res['stokes_exponent']:.2f}.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from correlation_openpiv import write_section

    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    sizes = tuple(int(a) for a in args) or (128, 256)
    # --no-lbfgs: skip the 25-iteration L-BFGS column (≈ 10 min per size above 256²)
    names = [m for m in METHODS if not (m == "stokes-lbfgs" and "--no-lbfgs" in sys.argv)]
    result = run(sizes=sizes, methods=names)
    text = to_markdown(result)
    write_section(Path(__file__).resolve().parents[2] / "docs" / "stokes.md", "benchmark", text)
    print(text)
