"""Optical Stokes Flow on creeping flows with analytic solutions (thesis §5.3.3 (i)).

Problem.  Synthetic particle pairs (3 ± 1 px particles, thesis density
10,000 particles on 257²) of two Stokes flows:

* Poiseuille flow between plates at the image's top and bottom edges
  (thesis h = 257 px, μ = 1, dp/dx = −10⁻³, max 8.256 px): RMS 0.0734 px with
  the force penalised everywhere, 0.0212 px with Ω₀ at the plates; dp/dx ≈
  −10⁻³ recovered; the plates' friction ``(h/2) ∂p/∂x`` per unit length.
* Annular gap (inner cylinder R₁ = 100 rotating with Ω = 0.1, outer R₂ = 220
  fixed, max 10 px): RMS 0.310 px → 0.0079 px with Ω₀ on the walls; p ≡ 0;
  tangential wall forces ``∓2μΩR₂²/(R₂² − R₁²)`` (inner) and
  ``2μΩR₁²/(R₂² − R₁²)`` (outer).

``scale`` shrinks both geometries (lengths × scale, the pressure gradient /
angular speed adjusted so that the maximum displacement stays the thesis'
one); ``scale=1`` is the thesis case.  Errors are the RMS of the endpoint
error over the fluid, and over the fluid without the image's 16 px border
(``BORDER``: in Poiseuille the inflow/outflow columns, where particles enter and
leave and a midpoint's sample lies outside a frame, carry most of the error;
``studies/stokes_diagnose.py``).  ``run`` returns the numbers; ``python
studies/stokes_analytic.py`` writes the table into docs/stokes.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import femflow as ff

DOCS = Path(__file__).resolve().parents[1] / "docs" / "stokes.md"
THESIS = {"poiseuille": {"penalised": 0.0734, "omega0": 0.0212},
          "annular": {"penalised": 0.310, "omega0": 0.0079}}


def poiseuille_case(scale: float = 1.0, *, seed: int = 0):
    """Pair, flow and Ω₀ (three rows at each plate) of the thesis Poiseuille case."""
    n = int(round(257 * scale)) | 1
    flow = ff.flows.Poiseuille(height=float(n), dpdx=-1e-3 * (257.0 / n) ** 2)
    pair = ff.imaging.synthetic.make_pair((n, n), flow, n_particles=int(10000 * (n / 257) ** 2),
                                          diameter=3.0, diameter_std=1.0, seed=seed)
    omega0 = np.zeros((n, n), dtype=bool)
    omega0[:3] = omega0[-3:] = True
    return pair, flow, omega0, np.ones((n, n), dtype=bool)


def annular_case(scale: float = 1.0, *, seed: int = 0):
    """Pair, flow, Ω₀ (±1.5 px bands on both walls) and the gap mask of the annular gap."""
    r1, r2 = 100.0 * scale, 220.0 * scale
    n = int(2 * r2) + 1
    c = (n - 1) / 2.0
    flow = ff.flows.AnnularGap(center=(c, c), r_inner=r1, r_outer=r2, omega=10.0 / r1)
    pair = ff.imaging.synthetic.make_pair((n, n), flow, n_particles=int(10000 * (n / 257) ** 2),
                                          diameter=3.0, diameter_std=1.0, seed=seed)
    yy, xx = np.mgrid[0:n, 0:n]
    r = np.hypot(xx - c, yy - c)
    omega0 = (np.abs(r - r1) <= 1.5) | (np.abs(r - r2) <= 1.5)
    gap = (r >= r1) & (r <= r2)
    return pair, flow, omega0, gap


BORDER = 16  # px removed for the "without the image border" RMS


def _rms(flow, pair, sel):
    return float(np.sqrt(np.mean((flow.u - pair.u)[sel] ** 2 + (flow.v - pair.v)[sel] ** 2)))


def run(case: str = "poiseuille", *, scale: float = 0.5, seed: int = 0,
        with_penalised: bool = True, **options) -> dict:
    """One case: H&S (default), Stokes with f penalised everywhere, Stokes with Ω₀."""
    make = {"poiseuille": poiseuille_case, "annular": annular_case}[case]
    pair, flow, omega0, fluid = make(scale, seed=seed)
    out: dict = {"case": case, "scale": scale, "seed": seed, "shape": pair.im1.shape}
    core = np.zeros(pair.im1.shape, dtype=bool)  # the fluid without the image border
    core[BORDER:-BORDER, BORDER:-BORDER] = True
    t = time.perf_counter()
    hs = ff.estimate(pair.im1, pair.im2, method="horn-schunck")
    out["hs"] = {"rms": _rms(hs, pair, fluid), "rms_inner": _rms(hs, pair, fluid & core),
                 "seconds": time.perf_counter() - t}
    variants = {"omega0": dict(no_penalty_mask=omega0)}
    if with_penalised:
        variants = {"penalised": {}, **variants}
    for name, opts in variants.items():
        t = time.perf_counter()
        est = ff.estimate(pair.im1, pair.im2, method="stokes", **opts, **options)
        rec = {"rms": _rms(est, pair, fluid), "rms_inner": _rms(est, pair, fluid & core),
               "seconds": time.perf_counter() - t,
               "solves": est.info["stokes"]["state_solves"] + est.info["stokes"]["adjoint_solves"],
               "converged": est.info["converged"],
               "alpha": est.info["options"]["force_penalty"]}
        p = est.fields["pressure"]
        inner = fluid & ~omega0
        if case == "poiseuille":
            n = p.shape[0]
            x = np.arange(p.shape[1], dtype=float)
            prof = p[n // 4: 3 * n // 4].mean(axis=0)
            rec["dpdx"] = float(np.polyfit(x[8:-8], prof[8:-8], 1)[0])
            rec["dpdx_true"] = flow.dpdx
            # friction per unit length on each plate: (h/2) dp/dx, against the flow
            walls = est.info["wall_forces"]
            if walls:
                rec["friction_per_length"] = [w["force"][0] / p.shape[1] for w in walls]
                rec["friction_true"] = flow.height / 2 * flow.dpdx
        else:
            r1, r2, om = flow.r_inner, flow.r_outer, flow.omega
            tau_w = 2 * flow.mu * om * r2**2 / (r2**2 - r1**2)
            rec["pressure_spread"] = float(np.std(p[inner]))
            rec["wall_shear"] = tau_w
            rec["spread_over_shear"] = rec["pressure_spread"] / tau_w
        out[name] = rec
    return out


def _physics(case: str, rec: dict) -> str:
    if case == "poiseuille":
        return f"dp/dx {rec['dpdx']:.3g}"
    return f"std p / τ_w {rec['spread_over_shear']:.3f}"


def _table(results: list[dict]) -> str:
    lines = ["| case | image | seed | H&S RMS | Stokes RMS (f penalised) | Stokes RMS (Ω₀) | "
             f"H&S / Stokes Ω₀ RMS without the {BORDER} px border | "
             "thesis (penalised → Ω₀) | physics (penalised / Ω₀) | truth | α (penalised / Ω₀) | "
             "time Ω₀ (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        th = THESIS[r["case"]]
        om = r["omega0"]
        pen = r.get("penalised")
        phys = _physics(r["case"], om)
        if pen is not None:
            phys = f"{_physics(r['case'], pen)} / {phys}"
        truth = (f"dp/dx {om['dpdx_true']:.3g}, friction/length {om['friction_true']:.3g} "
                 f"(Ω₀: {', '.join(f'{f:.3g}' for f in om['friction_per_length'])})"
                 if r["case"] == "poiseuille" else "p ≡ 0")
        pen_rms = "—" if pen is None else f"{pen['rms']:.4f}"
        alphas = " / ".join(f"{v['alpha']:.3g}" for v in (pen, om) if v is not None)
        lines.append(f"| {r['case']} | {r['shape'][0]}² | {r['seed']} | {r['hs']['rms']:.4f} | "
                     f"{pen_rms} | {om['rms']:.4f} | "
                     f"{r['hs']['rms_inner']:.4f} / {om['rms_inner']:.4f} | "
                     f"{th['penalised']} → {th['omega0']} | {phys} | {truth} | {alphas} | "
                     f"{om['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from correlation_openpiv import write_section

    scale = float(sys.argv[1]) if len(sys.argv) > 1 else 0.5
    seeds = [int(a) for a in sys.argv[2:]] or [101]
    # both at the thesis size with scale 1 (the 441² annular gap runs the direct optimiser
    # where the machine has the memory, optimizer="auto"; it ran at 0.6 of that size before)
    res = [run(case, scale=scale, seed=seed) for seed in seeds
           for case in ("poiseuille", "annular")]
    for r in res:
        print(r)
    write_section(DOCS, "analytic", _table(res))
