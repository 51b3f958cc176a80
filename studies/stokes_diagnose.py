"""Where the Optical Stokes Flow error sits on the analytic creeping flows, and why.

Problem.  ``studies/stokes_analytic.py`` measures 0.066 px (Poiseuille 257²) and
0.044 px (annular gap 441²) where the thesis reports 0.0212 and 0.0079 px.  This
study takes the estimates apart:

* **Where** (:func:`error_location`): the share of the squared endpoint error and
  the RMS in the inflow/outflow columns (the image's left and right ``strip`` px,
  where particles enter and leave), the rows at the plates, and the bulk
  (Poiseuille); in rings at the inner and outer walls and in the bulk (annular).
* **Model or optimiser** (:func:`energy_at_truth`, Poiseuille only: there the
  displacement is the velocity and the discrete Stokes state with ``f = 0`` and
  ``g`` = the true boundary trace reproduces it to the solver tolerance): J at the
  truth against J at the estimate, both on one linearisation made *at the truth*
  (one level, no scale space).  ``J(truth) > J(estimate)`` means the data term's own
  error at the truth is what the estimate follows — the limit is the data term (or
  the model), not the optimiser.  The per-column sums of the truth's residual show
  where the data term is wrong.
* **Data generation** (:func:`thesis_style_pair`): the thesis made its second
  frame by *warping* the first with the target field (§5.3.3 (i): "the target
  velocity field with which the image was warped"), femflow's pairs render every
  particle at its moved position (round particle images whose pattern deforms
  with the flow, particles that enter and leave, saturated overlaps).  The same
  estimators on a thesis-style pair (frame 1 rendered on a larger canvas, frame 2
  = frame 1 at the exact inverse map, cubic spline, cropped) separate the
  method's error from what the rendered images add.
* H&S with a 100× smaller λ on both pairs: a data-term floor shared by every
  method grows as the regulariser is removed.

``run(case, scale, seed)`` returns the numbers; ``python studies/stokes_diagnose.py
[scale] [seed ...]`` writes the tables into docs/stokes.md (section "diagnosis").
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

import femflow as ff
from femflow.estimators import stokes as S
from femflow.estimators.coarse_to_fine import coarse_to_fine

sys.path.insert(0, str(Path(__file__).resolve().parent))
import stokes_analytic as sa  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs" / "stokes.md"
STRIP = 8  # px: width of the inflow/outflow columns, the plate rows, the wall rings


def _cases():
    return {"poiseuille": sa.poiseuille_case, "annular": sa.annular_case}


def error_location(case: str, flow, pair, est, fluid, *, strip: int = STRIP) -> list[dict]:
    """RMS and share of the summed squared endpoint error per region (see module doc)."""
    e2 = (est.u - pair.u) ** 2 + (est.v - pair.v) ** 2
    h, w = e2.shape
    if case == "poiseuille":
        cols = np.zeros((h, w), bool)
        cols[:, :strip] = cols[:, -strip:] = True
        rows = np.zeros((h, w), bool)
        rows[:strip] = rows[-strip:] = True
        regions = {f"inflow/outflow columns ({strip} px each side)": cols,
                   f"plate rows ({strip} px), without those columns": rows & ~cols,
                   "bulk": ~rows & ~cols}
    else:
        c = (h - 1) / 2.0
        yy, xx = np.mgrid[0:h, 0:w]
        r = np.hypot(xx - c, yy - c)
        r1, r2 = flow.r_inner, flow.r_outer
        regions = {f"inner wall ring (R₁ … R₁+{strip + 2} px)": (r < r1 + strip + 2),
                   f"outer wall ring (R₂−{strip} px … R₂)": (r >= r2 - strip),
                   "bulk": (r >= r1 + strip + 2) & (r < r2 - strip)}
    total = float(e2[fluid].sum())
    out = []
    for name, sel in regions.items():
        sel = sel & fluid
        out.append({"region": name, "area": float(sel.sum() / fluid.sum()),
                    "share": float(e2[sel].sum() / total),
                    "rms": float(np.sqrt(e2[sel].mean()))})
    return out


class _Recording(S.StokesControlSolver):
    """The Stokes level solve, keeping the finest level's last linearisation."""

    def __call__(self, lin, state, cache):
        out, rec = super().__call__(lin, state, cache)
        if rec.get("stokes") and lin.level == 0:
            self.last = {"lin": lin, "level": cache["level"], "x": cache["x"], "u": cache["u"]}
        return out, rec


def energy_at_truth(pair, omega0) -> dict:
    """Poiseuille: J at the truth and at the exact minimiser on one linearisation made at
    the truth (default parameters, Ω₀ given), per term, and the per-column residual
    of the truth relative to the bulk."""
    solver = _Recording(no_penalty_mask=omega0)
    coarse_to_fine(pair.im1, pair.im2, solver, levels=1, scale_space=0, backwarp=False,
                   initial={"u": pair.u, "v": pair.v})
    lin, lev = solver.last["lin"], solver.last["level"]
    data = S._Data.from_lin(lin, lev)
    xt = lev.zero_controls()
    xt.g = lev.to_dofs(lev.pad(pair.u), lev.pad(pair.v))[lev.D].copy()
    lev.solver.rtol = 1e-10
    ut, _ = lev.state(lev.project(xt))
    uu, vv = lev.to_pixels(ut)
    repro = float(max(np.abs(lev.crop(uu) - pair.u).max(), np.abs(lev.crop(vv) - pair.v).max()))
    hp, wp = lev.padded
    out = {"truth_reproduced": repro}
    for name, x, u in (("truth", xt, ut), ("estimate", solver.last["x"], solver.last["u"])):
        rho = data.rho(lev, u)
        out[name] = {"data": data.energy(rho), "penalty": lev.penalty(x),
                     "columns": (data.w * rho * rho).reshape(hp, wp).sum(axis=0)}
        out[name]["J"] = out[name]["data"] + out[name]["penalty"]
    col = out["truth"]["columns"]
    bulk = float(col[STRIP:-STRIP].mean())
    out["truth_residual_border"] = float(np.concatenate([col[:STRIP], col[-STRIP:]]).mean()
                                         / bulk)
    return out


def thesis_style_pair(case: str, scale: float, seed: int, *, pad: int = 24):
    """The thesis' technique: frame 2 = frame 1 warped with the exact inverse map.

    Frame 1 is rendered (same particles per area as the study's pairs) on a canvas
    ``pad`` px larger on every side, frame 2 samples it at the exact pre-image of each
    pixel (cubic spline), both are cropped.  Returns ``(im1, im2, pair, flow, omega0,
    fluid)`` with the truth of the rendered pair (the same field)."""
    pair, flow, omega0, fluid = _cases()[case](scale, seed=seed)
    n = pair.im1.shape[0]
    m = n + 2 * pad
    big = ff.imaging.synthetic.make_pair((m, m), lambda x, y: (0.0 * x, 0.0 * y),
                                         n_particles=int(10000 * (m / 257) ** 2), diameter=3.0,
                                         diameter_std=1.0, seed=seed)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    if case == "poiseuille":
        xs, ys = xx - pair.u, yy
    else:  # rotation by the angle θ(r) of the circular trajectory at radius r
        c = (n - 1) / 2.0
        r = np.hypot(xx - c, yy - c)
        phi = np.arctan2(yy - c, xx - c)
        r1, r2, om = flow.r_inner, flow.r_outer, flow.omega
        k = om * r1**2 / (r2**2 - r1**2)
        theta = np.where(r < r1, om, np.where(r <= r2, k * (r2**2 / np.maximum(r, 1e-9)**2 - 1),
                                              0.0))
        xs, ys = c + r * np.cos(phi - theta), c + r * np.sin(phi - theta)
    im1 = big.im1[pad:-pad, pad:-pad]
    im2 = ndimage.map_coordinates(big.im1, [ys + pad, xs + pad], order=3, mode="nearest")
    return im1, np.clip(im2, 0.0, 1.0), pair, flow, omega0, fluid


def _rms(est, pair, sel) -> float:
    return float(np.sqrt(np.mean((est.u - pair.u)[sel] ** 2 + (est.v - pair.v)[sel] ** 2)))


def run(case: str = "poiseuille", *, scale: float = 0.5, seed: int = 0,
        small_lambda: bool = True, truth_energy: bool = True) -> dict:
    """Error location, J at the truth (Poiseuille), rendered vs thesis-style pairs."""
    im1w, im2w, pair, flow, omega0, fluid = thesis_style_pair(case, scale, seed)
    h, w = pair.u.shape
    inner = np.zeros((h, w), bool)
    inner[2 * STRIP:-2 * STRIP, 2 * STRIP:-2 * STRIP] = True
    out: dict = {"case": case, "seed": seed, "shape": (h, w),
                 "saturated": float(np.mean(pair.im1 >= 1.0))}
    for kind, (a, b) in (("rendered", (pair.im1, pair.im2)), ("thesis-style", (im1w, im2w))):
        rec = {}
        runs = [("H&S", "horn-schunck", {}), ("Stokes Ω₀", "stokes", {"no_penalty_mask": omega0})]
        if small_lambda:
            runs.insert(1, ("H&S λ/100", "horn-schunck", {"smoothness": 5e-5}))
        for name, method, opts in runs:
            est = ff.estimate(a, b, method=method, **opts)
            rec[name] = {"rms": _rms(est, pair, fluid), "rms_inner": _rms(est, pair, fluid & inner)}
            if method == "stokes":
                rec[name]["location"] = error_location(case, flow, pair, est, fluid)
        out[kind] = rec
    if truth_energy and case == "poiseuille":
        out["energy"] = energy_at_truth(pair, omega0)
    return out


def _tables(results: list[dict]) -> str:
    lines = ["| case | pair | H&S RMS | H&S λ/100 RMS | Stokes Ω₀ RMS | Stokes Ω₀ RMS "
             f"({2 * STRIP} px border removed) | thesis |", "|---|---|---|---|---|---|---|"]
    for r in results:
        for kind in ("rendered", "thesis-style"):
            rec = r[kind]
            lam = rec.get("H&S λ/100", {}).get("rms")
            lines.append(f"| {r['case']} {r['shape'][0]}² seed {r['seed']} | {kind} | "
                         f"{rec['H&S']['rms']:.4f} | {'—' if lam is None else f'{lam:.4f}'} | "
                         f"{rec['Stokes Ω₀']['rms']:.4f} | {rec['Stokes Ω₀']['rms_inner']:.4f} | "
                         f"{sa.THESIS[r['case']]['omega0']} |")
    lines += ["", "| case | pair | region | area | share of squared error | RMS |",
              "|---|---|---|---|---|---|"]
    for r in results:
        for kind in ("rendered", "thesis-style"):
            for loc in r[kind]["Stokes Ω₀"]["location"]:
                lines.append(f"| {r['case']} {r['shape'][0]}² seed {r['seed']} | {kind} | "
                             f"{loc['region']} | "
                             f"{loc['area']:.2f} | {loc['share']:.2f} | {loc['rms']:.4f} |")
    en = [r for r in results if "energy" in r]
    if en:
        lines += ["", "| case | J(truth): data + penalty | J(estimate): data + penalty | "
                  f"truth residual in the {STRIP} border columns / bulk |", "|---|---|---|---|"]
        for r in en:
            e = r["energy"]
            t, s = e["truth"], e["estimate"]
            lines.append(f"| {r['case']} {r['shape'][0]}² seed {r['seed']} | "
                         f"{t['data']:.3f} + {t['penalty']:.3f} = {t['J']:.3f} | "
                         f"{s['data']:.3f} + {s['penalty']:.3f} = {s['J']:.3f} | "
                         f"{e['truth_residual_border']:.1f}× |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    from correlation_openpiv import write_section

    scale = float(sys.argv[1]) if len(sys.argv) > 1 else 1.0
    seeds = [int(a) for a in sys.argv[2:]] or [101]
    # both at the thesis size with scale 1 (the annular gap ran at 0.6 of it before the
    # tiled optimiser)
    res = [run(case, scale=scale, seed=seed, small_lambda=scale < 1)
           for seed in seeds for case in ("poiseuille", "annular")]
    for r in res:
        print({k: v for k, v in r.items() if k != "energy"})
    write_section(DOCS, "diagnosis", _tables(res))
