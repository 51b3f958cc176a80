"""Highly non-rigid 2-D turbulence: first- vs second-order regularisation (thesis §5.1.4).

Problem.  The thesis evaluates every physical prior on a synthetic PIV pair of
2-D DNS turbulence (the "Cemagref" pair, 256², maximum displacement ≈ 3.5 px,
computed by a pseudo-spectral vorticity-transport code): multi-pass
cross-correlation 0.1420 px, H&S R+S 0.0821 px, second-order div-curl
0.0525 px mean endpoint error (Fig. 5.7, §5.3.3; Optical Stokes Flow 0.0480).
First-order smoothness underestimates the vorticity (Fig. 5.2); the
vorticity spectrum of each estimate is compared with the truth (Fig. 5.24),
error maps in Fig. 5.22.

This study runs

* ``verification``: femflow's own turbulence solver — Taylor–Green decay
  rate, divergence, inviscid energy/enstrophy conservation order, spectrum
  slope (:mod:`femflow.flows.turbulence`);
* ``cases``: the real FLUID DNS pair (``$FEMFLOW_DATA/fluid-dns-turbulence``,
  skipped without data) and femflow's own Cemagref-like pair
  (:func:`femflow.flows.turbulence.cemagref_like_pair`, regenerated from a
  seed), each with multi-pass cross-correlation (32 → 16 → 8 px windows,
  50 % overlap), H&S R+S, first-order div-curl and second-order div-curl:
  endpoint and RMS errors, vorticity RMS error, vorticity (enstrophy)
  spectra against the truth, error maps.

``python studies/turbulence_dns.py`` writes docs/turbulence.md and the
figures docs/turbulence_spectra.png, docs/turbulence_error_maps.png.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

import femflow as ff
from femflow import metrics
from femflow.flows import turbulence as T

#: thesis §5.1.4 / §5.3.3 mean endpoint errors on the Cemagref pair (px)
THESIS = {"cross-correlation": 0.1420, "horn-schunck": 0.0821, "div-curl": None,
          "second-order": 0.0525, "second-order:alternating": 0.0525}

LABELS = {"cross-correlation": "multi-pass CC 32→8", "horn-schunck": "H&S R+S",
          "div-curl": "div-curl (1st order)",
          "second-order:alternating": "2nd-order, alternating (3/linearisation)",
          "second-order": "2nd-order, coupled CG (default)"}


def default_methods(scale_space: int = 5) -> dict:
    """Method name -> options (thesis settings where the thesis gives them).

    A key ``"method:variant"`` runs ``method`` (the variant only labels the column).
    """
    dense = dict(scale_space=scale_space, max_displacement=4.0)
    return {
        "cross-correlation": dict(window_sizes=(32, 16, 8)),
        "horn-schunck": dict(smoothness=5e-3, **dense),
        "div-curl": dict(**dense),
        "second-order:alternating": dict(scheme="alternating", **dense),
        "second-order": dict(**dense),
    }


def _vorticity(u, v):
    return np.gradient(v, axis=1) - np.gradient(u, axis=0)


# ------------------------------------------------------------------------------ verification
def verification(*, n_tg: int = 32, n_spec: int = 256) -> dict:
    """Measured properties of the pseudo-spectral solver."""
    out = {}
    # Taylor–Green: exact decay exp(−2νk²t) for ω
    nu, k = 0.05, 2
    rates = {}
    for scheme, dts in (("ifrk4", (0.1,)), ("rk4", (0.04, 0.02, 0.01))):
        errs = []
        for dt in dts:
            s = T.VorticitySolver(n_tg, T.taylor_green(n_tg, k=k), nu=nu, scheme=scheme)
            w0 = np.max(np.abs(s.omega))
            s.step(dt, int(round(1.0 / dt)))
            rate = -np.log(np.max(np.abs(s.omega)) / w0) / s.t
            errs.append(abs(rate - 2 * nu * k * k) / (2 * nu * k * k))
        rates[scheme] = dict(dt=list(dts), rel_error=errs)
        if len(dts) > 1:
            rates[scheme]["order"] = float(np.polyfit(np.log(dts), np.log(errs), 1)[0])
    out["taylor_green"] = rates
    # inviscid conservation
    w = T.random_vorticity(64, k0=6, seed=3)
    dts = np.array([0.016, 0.008, 0.004])
    eE, eZ = [], []
    for dt in dts:
        s = T.VorticitySolver(64, w)
        e0, z0 = s.energy(), s.enstrophy()
        s.step(dt, int(round(1.0 / dt)))
        eE.append(abs(s.energy() - e0) / e0)
        eZ.append(abs(s.enstrophy() - z0) / z0)
    out["conservation"] = dict(
        dt=dts.tolist(), energy_rel_drift=eE, enstrophy_rel_drift=eZ,
        energy_order=float(np.polyfit(np.log(dts), np.log(eE), 1)[0]),
        enstrophy_order=float(np.polyfit(np.log(dts), np.log(eZ), 1)[0]))
    # divergence and spectrum of a spun-up field
    s = T.VorticitySolver(n_spec, T.random_vorticity(n_spec, k0=6.0, seed=1),
                          hyperviscosity=20.0 / (n_spec / 3.0) ** 8)
    s.advance(1.0)
    u, v = s.velocity()
    out["divergence_max_over_speed"] = float(np.max(np.abs(s.divergence()))
                                             / np.max(np.hypot(u, v)))
    kk, ee = T.velocity_spectrum(u, v)
    out["spectrum_slope_solver"] = T.power_law_slope(kk, ee, n_spec / 16, n_spec / 6)
    out["spectrum_range"] = (n_spec / 16, n_spec / 6)
    return out


# ------------------------------------------------------------------------------ cases
def _evaluate(flow, ut, vt, wt, border: int) -> dict:
    sel = np.zeros(ut.shape, bool)
    sel[border:ut.shape[0] - border, border:ut.shape[1] - border] = True
    s = metrics.summary(flow.u, flow.v, ut, vt, mask=sel)
    w = _vorticity(flow.u, flow.v)
    rec = dict(endpoint_mean=s["endpoint_mean"], endpoint_std=s["endpoint_std"], rms=s["rms"],
               angular_mean=s["angular_mean"],
               vorticity_rms=float(np.sqrt(np.mean((w - wt)[sel] ** 2))))
    if "vorticity" in flow.fields:
        rec["vorticity_field_rms"] = float(np.sqrt(np.mean((flow.fields["vorticity"] - wt)[sel]
                                                           ** 2)))
    k, e = metrics.energy_spectrum(w)
    rec["spectrum"] = (k, e)
    rec["error_map"] = np.hypot(flow.u - ut, flow.v - vt)
    return rec


def run_case(im1, im2, ut, vt, *, methods: dict, border: int = 0) -> dict:
    """All methods on one pair; returns per-method records and the truth's spectrum."""
    wt = _vorticity(ut, vt)
    res = {"truth": dict(spectrum=metrics.energy_spectrum(wt),
                         vorticity_rms=float(np.sqrt(np.mean(wt**2))),
                         max_displacement=float(np.max(np.hypot(ut, vt))))}
    kk, ee = T.velocity_spectrum(ut, vt)
    res["truth"]["velocity_spectrum_slope"] = T.power_law_slope(kk, ee, ut.shape[0] / 16,
                                                               ut.shape[0] / 6)
    for name, opts in methods.items():
        t0 = time.perf_counter()
        flow = ff.estimate(im1, im2, method=name.split(":")[0], **opts)
        rec = _evaluate(flow, ut, vt, wt, border)
        rec["time"] = time.perf_counter() - t0
        rec["options"] = opts
        res[name] = rec
    return res


def run(*, n: int = 256, seed: int = 2006, dns: bool = True, own: bool = True,
        scale_space: int = 5, methods: dict | None = None, border: int = 0,
        do_verification: bool = True, pair_options: dict | None = None) -> dict:
    """Run the study.

    Parameters
    ----------
    n, seed : int
        Size and seed of femflow's own Cemagref-like pair.
    dns : bool
        Include the FLUID DNS pair (needs FEMFLOW_DATA; skipped otherwise).
    own : bool
        Include femflow's own pair.
    scale_space : int
        Scale-space steps of the dense methods (thesis: R+S).
    methods : dict, optional
        Method -> options (default :func:`default_methods`).
    border : int
        Pixels excluded at each image edge from the errors (0 = whole image).
    do_verification : bool
        Also measure the solver's verification numbers.
    pair_options : dict, optional
        Extra options of :func:`femflow.flows.turbulence.turbulent_sequence`.

    Returns
    -------
    dict
        ``verification`` and ``cases`` -> case -> method -> record.
    """
    methods = default_methods(scale_space) if methods is None else methods
    out: dict = {"cases": {}, "border": border}
    if do_verification:
        out["verification"] = verification(n_spec=n)
    if dns:
        if os.environ.get("FEMFLOW_DATA"):
            p = ff.datasets.fluid_dns_pair()
            out["cases"]["FLUID DNS pair"] = run_case(p.im1, p.im2, p.u, p.v, methods=methods,
                                                      border=border)
        else:
            out["skipped"] = "FLUID DNS pair: FEMFLOW_DATA is not set"
    if own:
        t0 = time.perf_counter()
        p = T.cemagref_like_pair(seed=seed, n=n, **(pair_options or {}))
        t_gen = time.perf_counter() - t0
        case = run_case(p.im1, p.im2, p.u, p.v, methods=methods, border=border)
        case["truth"]["generation_time"] = t_gen
        case["truth"]["info"] = {k: p.info[k] for k in ("seed", "dt_frame", "particles",
                                                        "spectrum_slope", "max_truth")}
        out["cases"][f"femflow Cemagref-like (seed {seed})"] = case
    return out


# ------------------------------------------------------------------------------ output
def to_markdown(res: dict) -> str:
    lines = ["# Turbulent ground truth and higher-order regularisation", "",
             "Generated by `python studies/turbulence_dns.py` (thesis §5.1.4, Figs. 5.5–5.7, "
             "5.22, 5.24). Femflow's turbulence solver: `femflow.flows.turbulence` "
             "(2-D pseudo-spectral vorticity transport, 2/3 dealiasing, integrating-factor "
             "RK4, hyperviscosity, drag, band forcing). Estimators: `method=\"div-curl\"` "
             "(eq. 5.4) and `method=\"second-order\"` (eq. 5.6; by default CG on the joint "
             "(u, ξ, ω) system with the grid-multigrid block preconditioner, "
             "`scheme=\"alternating\"` for the thesis' alternating minimisation).", ""]
    v = res.get("verification")
    if v:
        tg = v["taylor_green"]
        c = v["conservation"]
        lines += ["## Solver verification", "",
                  "| check | measured |", "|---|---|",
                  "| Taylor–Green decay rate, IF-RK4 (rel. error) | "
                  f"{tg['ifrk4']['rel_error'][0]:.1e} |",
                  "| Taylor–Green decay rate, explicit RK4, fitted order | "
                  f"{tg['rk4']['order']:.2f} (errors "
                  f"{', '.join(f'{e:.1e}' for e in tg['rk4']['rel_error'])}) |",
                  "| max |div u| / max |u| (spun-up field) | "
                  f"{v['divergence_max_over_speed']:.1e} |",
                  f"| inviscid energy drift order (dt {c['dt'][0]}→{c['dt'][-1]}) | "
                  f"{c['energy_order']:.2f} (drift {c['energy_rel_drift'][-1]:.1e}) |",
                  f"| inviscid enstrophy drift order | {c['enstrophy_order']:.2f} "
                  f"(drift {c['enstrophy_rel_drift'][-1]:.1e}) |",
                  "| energy-spectrum slope, k = n/16…n/6 (decaying, k₀ = 6, t = 1) | "
                  f"{v['spectrum_slope_solver']:.2f} |", ""]
    lines += ["## Cemagref pair: errors", "",
              f"Errors over the whole image minus a {res['border']}-px border. "
              "Vorticity = ∂v/∂x − ∂u/∂y by central differences of each field (1/frame); "
              "“ω field” is the estimator's own vorticity field (`flow.fields['vorticity']`: "
              "the auxiliary ω for second order, the Q1 curl for div-curl).", ""]
    for case, r in res["cases"].items():
        t = r["truth"]
        lines += [f"### {case}", "",
                  f"Truth: max displacement {t['max_displacement']:.2f} px, vorticity rms "
                  f"{t['vorticity_rms']:.4f} /frame, velocity-spectrum slope (k = n/16…n/6) "
                  f"{t['velocity_spectrum_slope']:.2f}.", "",
                  "| method | endpoint mean (px) | thesis (px) | RMS (px) | angular (°) | "
                  "vorticity RMS err | ω field RMS err | time (s) |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in LABELS:
            if m not in r:
                continue
            e = r[m]
            th = THESIS.get(m)
            lines.append(f"| {LABELS[m]} | {e['endpoint_mean']:.4f} | "
                         f"{'—' if th is None else f'{th:.4f}'} | {e['rms']:.4f} | "
                         f"{e['angular_mean']:.2f} | {e['vorticity_rms']:.4f} | "
                         f"{e.get('vorticity_field_rms', float('nan')):.4f} | {e['time']:.1f} |")
        # spectrum ratios in bands
        kt, et = t["spectrum"]
        kmax = kt.max()
        bands = [(0, kmax / 8), (kmax / 8, kmax / 4), (kmax / 4, kmax / 2), (kmax / 2, kmax)]
        lines += ["", "Vorticity (enstrophy) spectrum of each estimate / truth, band averages "
                  "(Fig. 5.24 analogue; 1 = exact; k in rad/px):", "",
                  "| method | " + " | ".join(f"k {a:.2f}–{b:.2f}" for a, b in bands) + " |",
                  "|---|" + "---|" * len(bands)]
        for m in LABELS:
            if m not in r:
                continue
            ke, ee = r[m]["spectrum"]
            vals = []
            for a, b in bands:
                s = (kt > a) & (kt <= b)
                vals.append(f"{ee[s].sum() / et[s].sum():.3f}")
            lines.append(f"| {LABELS[m]} | " + " | ".join(vals) + " |")
        lines.append("")
    if res.get("skipped"):
        lines += [f"Skipped: {res['skipped']}.", ""]
    lines += ["Figures: `turbulence_spectra.png` (vorticity spectra, Fig. 5.24 analogue), "
              "`turbulence_error_maps.png` (endpoint-error maps, Fig. 5.22 analogue).", "",
              "Data: FLUID DNS pair © FLUID project / Cemagref (J. Carlier 2005), via the "
              "PyTyphoon repository (P. Dérian, GPL-3.0); read from "
              "`$FEMFLOW_DATA/fluid-dns-turbulence`.", ""]
    return "\n".join(lines)


def figures(res: dict, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(res["cases"].items())
    fig, axes = plt.subplots(1, len(cases), figsize=(6 * len(cases), 4.5), squeeze=False)
    for ax, (case, r) in zip(axes[0], cases, strict=True):
        k, e = r["truth"]["spectrum"]
        ax.loglog(k, e, "k-", lw=2, label="truth")
        for m in LABELS:
            if m in r:
                k, e = r[m]["spectrum"]
                ax.loglog(k, e, label=LABELS[m])
        ax.set(title=case, xlabel="k (rad/px)", ylabel="vorticity spectrum")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "turbulence_spectra.png", dpi=90)
    plt.close(fig)
    ms = [m for m in LABELS if any(m in r for _, r in cases)]
    fig, axes = plt.subplots(len(cases), len(ms), figsize=(3.2 * len(ms), 3.2 * len(cases)),
                             squeeze=False)
    for i, (case, r) in enumerate(cases):
        for j, m in enumerate(ms):
            ax = axes[i, j]
            if m in r:
                im = ax.imshow(r[m]["error_map"], vmin=0, vmax=0.3, cmap="magma")
                ax.set_title(f"{LABELS[m]}\n{r[m]['endpoint_mean']:.4f} px", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[i, 0].set_ylabel(case, fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.6, label="|Δu| (px)")
    fig.savefig(folder / "turbulence_error_maps.png", dpi=90)
    plt.close(fig)


def write_section(path: Path, marker: str, text: str) -> None:
    """Replace (or append) the block between ``<!-- marker -->`` and ``<!-- /marker -->``."""
    start, end = f"<!-- {marker} -->", f"<!-- /{marker} -->"
    old = path.read_text() if path.exists() else ""
    block = f"{start}\n{text}\n{end}"
    if start in old and end in old:
        new = old[:old.index(start)] + block + old[old.index(end) + len(end):]
    else:
        new = (old.rstrip() + "\n\n" if old.strip() else "") + block + "\n"
    path.write_text(new)


if __name__ == "__main__":
    docs = Path(__file__).resolve().parents[1] / "docs"
    result = run()
    text = to_markdown(result)
    write_section(docs / "turbulence.md", "turbulence_dns", text)
    figures(result, docs)
    print(text)
