"""Optical Stokes Flow on 2-D turbulence against default Horn–Schunck (thesis §5.3.3 (ii)).

Problem.  femflow's own Cemagref-like turbulent pair
(:func:`femflow.flows.turbulence.cemagref_like_pair`, 256², max ≈ 3.5 px,
regenerated from a seed): mean endpoint error and vorticity RMS error of the
Stokes estimate (thesis parameters μ = 1, α = 10⁻³, γ = 2·10⁻³) and of default
H&S, and their ratios (thesis, Cemagref pair: Stokes 0.0480 px vs H&S 0.0821 px,
ratio 0.58).  ``n`` < 256 crops the pair's centre (same flow, smaller image).
``python studies/stokes_turbulence.py [n] [seed]`` writes the table into docs/stokes.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.flows import turbulence as T

DOCS = Path(__file__).resolve().parents[1] / "docs" / "stokes.md"
THESIS_RATIO = 0.0480 / 0.0821


def run(*, seed: int = 7, n: int = 256, **options) -> dict:
    pair = T.cemagref_like_pair(seed=seed)
    o = (pair.im1.shape[0] - n) // 2
    sl = (slice(o, o + n), slice(o, o + n))
    im1, im2, ut, vt = pair.im1[sl], pair.im2[sl], pair.u[sl], pair.v[sl]
    inner = (slice(8, -8), slice(8, -8))
    wt = np.gradient(vt, axis=1) - np.gradient(ut, axis=0)
    out: dict = {"seed": seed, "n": n}
    for name, method, opts in (("hs", "horn-schunck", {}), ("stokes", "stokes", options)):
        t = time.perf_counter()
        est = ff.estimate(im1, im2, method=method, **opts)
        epe = np.hypot(est.u - ut, est.v - vt)[inner].mean()
        w_rms = np.sqrt(np.mean((est.vorticity() - wt)[inner] ** 2))
        out[name] = {"epe": float(epe), "vorticity_rms": float(w_rms),
                     "seconds": time.perf_counter() - t}
    out["epe_ratio"] = out["stokes"]["epe"] / out["hs"]["epe"]
    out["vorticity_ratio"] = out["stokes"]["vorticity_rms"] / out["hs"]["vorticity_rms"]
    return out


def _table(rows: list[dict]) -> str:
    lines = ["| pair | H&S EPE (px) | Stokes EPE (px) | EPE ratio (thesis 0.58) | "
             "vorticity RMS ratio | Stokes time (s) |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| Cemagref-like seed {r['seed']}, {r['n']}² | {r['hs']['epe']:.4f} | "
                     f"{r['stokes']['epe']:.4f} | {r['epe_ratio']:.2f} | "
                     f"{r['vorticity_ratio']:.2f} | {r['stokes']['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from correlation_openpiv import write_section

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 256
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 7
    res = run(seed=seed, n=n)
    print(res)
    write_section(DOCS, "turbulence", _table([res]))
