"""What limits two of the robustness targets (docs/robustness.md, "What limits the targets").

Two targets of the robustness work are not met by the default estimate: a mean
endpoint error ≤ 0.15 px on clean large-motion pairs (Quénot cyl10 frames
1 → 3, synthetic flows up to 25 px), and a confidence map whose 20 % least
confident pixels carry ≥ 3× the mean error of its 50 % most confident ones on
ordinary turbulence pairs.  This study measures what stands between the
default and each target, rather than tuning towards it.

``floors`` — large motion.  For each pair:

* the estimate of the default;
* the *energy floor*: the default's solver started at the exact midpoint
  truth (:func:`frame1_to_midpoint`) on the finest 1, 2 or 3 pyramid levels.
  Started at the truth on one level, the estimate ends where the energy's own
  minimum near the truth is: no coarse-to-fine strategy can do better with
  this data term and regulariser.  With more levels it shows on which level a
  wrong minimum takes over;
* the default with a stronger robust regulariser on the coarse levels
  (``coarse_robust`` = 1 and 0.5, the API option), which lets the fast fluid
  beside a static, textured body part from it;
* the flow's displacement gradient, 99th percentile and maximum (a 16-px
  particle window sees relative motion of ``16 × |∇u|`` px across it).

The same ``coarse_robust`` values on the illumination patch pairs of
:func:`robustness.patch_pairs` (50 % and 60 %), which decided against them.

``oracle`` — the confidence ranking on turbulence.  The ranking of the default
map beside rankings by the *true* error: the error itself, and the error
smoothed with Gaussians of σ = 1…8 px (what a map that knows the error
perfectly but resolves only σ can do).  A map built from image windows of
σ = 4 px cannot rank better than the σ = 4 px oracle.

``regions`` — local failures.  What :func:`femflow.estimators.quality.unreliable_mask`
flags (connected regions of confidence < 0.05 and ≥ 256 px, off the image
border, reported in ``info["quality"]["unreliable_regions"]`` with a
warning): on pairs with truth the mean error inside the flagged regions and
outside them; on the real recordings (no truth) the median difference to
femflow's cross-correlation inside and outside.

``gradient`` — displacement or gradient?  The large-motion pairs above grow
their displacement *and* their displacement gradient together (the vortex
drift is the vortex pair scaled).  This sweep separates them: a uniform drift
of 0–30 px plus the vortex pair scaled to a peak of 4 or 8 px of its own
(:func:`drift_plus_vortices`, seeds 7000+), default and second order against
OpenPIV windef and femflow's correlation in the same run.

``tikhonov`` — does the regulariser or the noise limit the default?  The
first-order regulariser pulls every gradient of the field down, and the
pixel-wise particle data term (round particles in both frames, a warp that
stretches them) prefers a field that is constant over each particle: both
shrink the gradients of a vortex core or a turbulent eddy.  Iterated Tikhonov
(``tikhonov_steps``) penalises only the change from the previous step's field
(smoothed, :data:`femflow.estimators.horn_schunck.TIKHONOV_PRIOR_SIGMA`), so it
undoes that shrinkage where it dominates and passes more noise on where noise
does.  The section runs 1, 2 and 3 steps and ``"auto"`` on every third-party pair
with truth, femflow's own turbulence pairs, the held-out noisy pairs, smooth
vortices at 3 % noise (seeds 32000+, chosen after the option) and the large-motion
pairs, with the noise ratio Q of :func:`femflow.estimators.coarse_to_fine.noise_level`
(the λ the noise asks for; the default λ is 5·10⁻³); then 1 step, ``"auto"`` and 2
steps on two held-out sets (seeds 33000+ and 34000+).

``smoothness`` — is the default λ too small now?  With the iterated-Tikhonov step the
best fixed λ of the automatic-smoothness study moved up.  The section runs the default
with λ = 5·10⁻³ (the default), 10⁻² and 2·10⁻² (everything else default: the coarse
levels and the noise weight scale with it) on the three sets of ``tikhonov`` and on a
fourth set made for this section (:func:`smoothness_heldout_pairs`, seeds 36000+: flows,
seedings, particle sizes and noise levels of no other set).

``border`` — the image border.  Every filter of the data term (contrast
normalisation, scale-space pre-filter, derivatives, spline) needs content
beyond the image; mirrored content does not move with the flow, so the
filtered frames disagree near the edges even at the true field.  The driver
now extends both frames with content consistent with the current field
(:func:`femflow.estimators.coarse_to_fine.extend_pair`).  This section runs
each pair with the extension and with the old mirror
(``coarse_to_fine.BORDER_REACH = 0``) and reports the error over the whole
image, over its outer :data:`BORDER_STRIP` px and over the rest.

Run ``python studies/robustness_limits.py SECTION`` with SECTION one of floors, oracle,
regions, gradient, tikhonov, smoothness, border (tables into docs/robustness.md); a small
version of each runs in the test suite.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy import ndimage

import femflow as ff
from femflow import flows
from femflow.estimators.coarse_to_fine import midpoint_from_frame1 as frame1_to_midpoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
import robustness as rb  # noqa: E402
from correlation_openpiv import write_section  # noqa: E402

MARK_FLOORS = "robustness-limits-floors"
MARK_ORACLE = "robustness-limits-oracle"
MARK_REGIONS = "robustness-limits-regions"
MARK_GRADIENT = "robustness-limits-gradient"
MARK_BORDER = "robustness-limits-border"
MARK_TIKHONOV = "robustness-limits-tikhonov"
MARK_SMOOTHNESS = "robustness-limits-smoothness"
#: λ values compared with the default (5·10⁻³) in the ``smoothness`` section
SMOOTHNESS_VALUES = (1e-2, 2e-2)
#: ``tikhonov_steps`` compared with one step (the plain estimate)
TIKHONOV_STEPS = (2, 3)
#: width (px) of the image border strip of the ``border`` section
BORDER_STRIP = 16
#: coarse_robust values compared with the default (2.0)
ROBUST_VALUES = (1.0, 0.5)
#: a patch pair counts as broken above this multiple of its error without the patch
BROKEN_RATIO = 3.0
#: σ (px) of the smoothed-error oracles
ORACLE_SIGMAS = (1.0, 2.0, 4.0, 8.0)


def gradient_stats(u: np.ndarray, v: np.ndarray, sel: np.ndarray) -> tuple[float, float]:
    """99th percentile and maximum of the displacement gradient's norm over ``sel`` (px/px).

    The Frobenius norm of ∇(u, v) by central differences; the maximum of a field
    that ends at a static body is the step at its edge, the percentile is the flow's.
    """
    g = np.sqrt(sum(a * a for a in (*np.gradient(u), *np.gradient(v))))[sel]
    return float(np.percentile(g, 99)), float(g.max())


def large_motion_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Name -> ``(im1, im2, u, v, selection)``: the large-motion pairs of the tables."""
    pairs = {}
    for d, seed in ((16, 1004), (20, 3002), (25, 1005)):
        p = rb.vortex_pair(size, d, seed)
        pairs[f"vortex drift {d} px (seed {seed})"] = (p.im1, p.im2, p.u, p.v,
                                                      rb.interior(p.u.shape, 8 + d))
    pairs.update(rb.lamb_oseen_pair(size))
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        for var, k, q, ut, vt, base in rb.quenot_pairs(("perfect", "noise10")):
            if k == 2:
                pairs[f"Quénot cyl10 {var} 1→3"] = (q.im1, q.im2, ut, vt,
                                                   base.mask & rb.interior(base.mask.shape))
    return pairs


def _epe(f, ut, vt, sel) -> float:
    return float(np.hypot(f.u - ut, f.v - vt)[sel].mean())


def energy_floors(pairs: dict | None = None, *, start_levels=(1, 2, 3),
                  robust=ROBUST_VALUES) -> dict:
    """Default, energy floors from the midpoint truth, coarse_robust variants per pair."""
    pairs = large_motion_pairs() if pairs is None else pairs
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for name, (im1, im2, ut, vt, sel) in pairs.items():
            t = time.process_time()
            f = ff.estimate(im1, im2)
            row = {"default": _epe(f, ut, vt, sel), "levels": f.info["levels"],
                   "seconds": time.process_time() - t,
                   "gradient": gradient_stats(ut, vt, sel)}
            um, vm = frame1_to_midpoint(ut, vt)
            for n in start_levels:
                # the energy's own floor: no repair (it would start from other methods)
                g = ff.estimate(im1, im2, initial={"u": um, "v": vm}, levels=n, repair=False)
                row[f"from truth, {n} level{'s' if n > 1 else ''}"] = _epe(g, ut, vt, sel)
            for eps in robust:
                g = ff.estimate(im1, im2, coarse_robust=eps)
                row[f"coarse_robust={eps:g}"] = _epe(g, ut, vt, sel)
            out[name] = row
            print(name, row, flush=True)
    return out


def patch_effect(*, seeds=range(1110, 1120), amplitudes=(0.5, 0.6), robust=ROBUST_VALUES,
                 size: int = 256) -> dict:
    """``coarse_robust`` on the patch pairs: mean / worst EPE per amplitude and value.

    ``broken`` counts the pairs whose error is above :data:`BROKEN_RATIO` × the
    default's error on the same seed without a patch.
    """
    values = {"default (2)": {}} | {f"coarse_robust={e:g}": {"coarse_robust": e} for e in robust}
    errs = {(lab, a): [] for lab in values for a in amplitudes}
    clean = {}
    for (seed, a), p in rb.patch_pairs(size=size, seeds=seeds,
                                       amplitudes=(0.0, *amplitudes)).items():
        sel = rb.interior(p.u.shape)
        if a == 0.0:  # patch_pairs yields a seed's pair without a patch first
            clean[seed] = _epe(ff.estimate(p.im1, p.im2), p.u, p.v, sel)
            continue
        for lab, opt in values.items():
            e = _epe(ff.estimate(p.im1, p.im2, **opt), p.u, p.v, sel)
            errs[lab, a].append((e, e / clean[seed]))
    out = {"no patch": float(np.mean(list(clean.values())))}
    for key, rows in errs.items():
        e, ratio = np.asarray(rows).T
        out[key] = dict(mean=float(e.mean()), worst=float(e.max()),
                        worst_ratio=float(ratio.max()),
                        broken=int(np.sum(ratio > BROKEN_RATIO)), n=int(e.size))
    return out


def run_floors(*, data: bool = True) -> dict:
    return {"pairs": energy_floors(large_motion_pairs(data=data)), "patches": patch_effect()}


def floors_markdown(res: dict) -> str:
    rows = res["pairs"]
    keys = [k for k in next(iter(rows.values())) if k not in ("levels", "seconds", "gradient")]
    out = ["Mean endpoint error (px) over the interior (Quénot: the fluid, against the "
           "straight-line truth).  \"From truth, n levels\": the default solver started at "
           "the exact midpoint truth on the finest n pyramid levels.  \\|∇u\\|: the 99th "
           "percentile / maximum of the truth's displacement gradient (px/px).", "",
           "| pair | \\|∇u\\| | " + " | ".join(keys) + " |",
           "|---" * (len(keys) + 2) + "|"]
    for name, r in rows.items():
        out.append(f"| {name} | {r['gradient'][0]:.2f} / {r['gradient'][1]:.2f} | "
                   + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")
    pt = res["patches"]
    out += ["", "The same options on the patch pairs (rotation, max 8 px, σ = 30 px patch; "
            f"seeds 1110–1119).  Without a patch the default gives {pt['no patch']:.4f} px "
            "on average; \"worst ratio\": the largest error over that of the same seed without "
            f"the patch; \"broken\": pairs above {BROKEN_RATIO:g}× it:", "",
            "| option | patch | mean (px) | worst (px) | worst ratio | broken |",
            "|---|---|---|---|---|---|"]
    for key, r in pt.items():
        if key == "no patch":
            continue
        lab, a = key
        out.append(f"| {lab} | {a:.0%} | {r['mean']:.4f} | {r['worst']:.4f} | "
                   f"{r['worst_ratio']:.1f} | {r['broken']} of {r['n']} |")
    return "\n".join(out) + "\n"


def confidence_oracle(*, seeds=(5001, 5002, 5003, 41), size: int = 256,
                      sigmas=ORACLE_SIGMAS) -> dict:
    """Ranking of the default map and of the true error (itself and smoothed) per pair."""
    out = {}
    pairs = {f"own turbulence, seed {s}": flows.turbulence.cemagref_like_pair(seed=s, n=size)
             for s in seeds}
    for name, t in pairs.items():
        f = ff.estimate(t.im1, t.im2)
        err = np.hypot(f.u - t.u, f.v - t.v)
        sel = rb.interior(t.u.shape)
        row = {"epe": float(err[sel].mean()),
               "map": rb._rank(f.fields["confidence"], err, sel),
               "error itself": rb._rank(-err, err, sel)}
        for s in sigmas:
            row[f"error, σ = {s:g} px"] = rb._rank(-ndimage.gaussian_filter(err, s), err, sel)
        out[name] = row
        print(name, row, flush=True)
    return out


def oracle_markdown(rows: dict) -> str:
    keys = [k for k in next(iter(rows.values())) if k != "epe"]
    out = ["Ranking = mean error of the 20 % lowest-scored pixels over that of the 50 % "
           "highest-scored, interior (the issue asks ≥ 3×).  \"map\": the default confidence "
           "map; the other columns score the pixels by the true error, itself or smoothed "
           "with a Gaussian of σ px.", "",
           "| pair | EPE (px) | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2) + "|"]
    for name, r in rows.items():
        out.append(f"| {name} | {r['epe']:.4f} | "
                   + " | ".join(f"{r[k]:.2f}" for k in keys) + " |")
    return "\n".join(out) + "\n"


def region_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Name -> ``(im1, im2, u, v)`` (truth None for real recordings): the regions' pairs."""
    from femflow.imaging import synthetic as syn

    pairs = {k: v[:4] for k, v in large_motion_pairs(size=size, data=data).items()}
    for s in (7, 2027):
        t = flows.turbulence.cemagref_like_pair(seed=s, n=size)
        pairs[f"own turbulence, seed {s}"] = (t.im1, t.im2, t.u, t.v)
    for k, (name, fl) in enumerate(rb.heldout_flows(size).items()):
        p = syn.make_pair((size, size), fl, ppp=0.05, diameter=3.0, diameter_std=0.5,
                          noise=5.0, seed=9990 + k)
        pairs[f"{name}, 5 % noise (seed {9990 + k})"] = (p.im1, p.im2, p.u, p.v)
    for (seed, a), p in rb.patch_pairs(size=size, seeds=(1111,), amplitudes=(0.35, 0.5)).items():
        pairs[f"rotation, {100 * a:.0f} % patch (seed {seed})"] = (p.im1, p.im2, p.u, p.v)
    for d, seed in ((0.01, 9995), (0.02, 9996)):
        p = syn.make_pair((size, size), rb.vortex_drift(size, 4.0), ppp=d, diameter=3.0,
                          diameter_std=0.5, noise=2.0, seed=seed)
        pairs[f"vortex drift 4 px, {d:g} ppp (seed {seed})"] = (p.im1, p.im2, p.u, p.v)
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        for var, k, q, ut, vt, _base in rb.quenot_pairs(("perfect", "noise10")):
            if k == 1:
                pairs[f"Quénot cyl10 {var} 1→2"] = (q.im1, q.im2, ut, vt)
        for label, a, b, _cc, _sel in rb.real_crops():
            pairs[f"real: {label}"] = (a, b, None, None)
    return pairs


def local_failures(pairs: dict | None = None) -> dict:
    """Flagged regions of the plain estimate (``repair=False``) per pair, the error inside
    and outside them, and the same for the default (which repairs them)."""
    from femflow.estimators import quality as Q

    pairs = region_pairs() if pairs is None else pairs
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for name, (im1, im2, ut, vt) in pairs.items():
            t = time.perf_counter()
            f0 = ff.estimate(im1, im2, repair=False)
            t0 = time.perf_counter() - t
            t = time.perf_counter()
            f = ff.estimate(im1, im2)
            t1 = time.perf_counter() - t
            q = f0.info["quality"]
            bad = Q.unreliable_mask(f0.fields["confidence"], f0.u, f0.v)
            if ut is None:  # no truth: femflow's correlation is the reference
                ref = ff.estimate(im1, im2, method="cross-correlation")
                ut, vt, stat, truth = ref.u, ref.v, np.median, False
            else:
                stat, truth = np.mean, True
            row = {"mean_confidence": q["mean_confidence"],
                   "regions": len(q["unreliable_regions"]),
                   "fraction": q["unreliable_fraction"], "truth": truth,
                   "seconds": (t0, t1), "repair": f.info.get("repair"),
                   "regions_after": len(f.info["quality"]["unreliable_regions"])}
            for lab, g in (("plain", f0), ("default", f)):
                err = np.hypot(g.u - ut, g.v - vt)
                row[lab] = {"inside": float(stat(err[bad])) if bad.any() else None,
                            "outside": float(stat(err[~bad])), "all": float(stat(err))}
            out[name] = row
            print(name, row, flush=True)
    return out


def regions_markdown(rows: dict) -> str:
    out = ["Flagged = connected regions of confidence < 0.05 and ≥ 256 px off the image border "
           "in the plain coarse-to-fine estimate (`repair=False`; `info[\"quality\"]"
           "[\"unreliable_regions\"]`, with a `RuntimeWarning`).  The default re-starts them "
           "from the second-order or div-curl estimate where that is more confident "
           "(`info[\"repair\"]`).  Error: mean endpoint error against the truth over the "
           "flagged regions / the rest / the whole image; on the real recordings (*) the "
           "median difference to femflow's cross-correlation.  Times: plain / default (s).", "",
           "| pair | mean confidence | flagged regions | flagged area | plain: inside / outside "
           "/ all (px) | default: inside / outside / all (px) | taken from | regions left | "
           "time (s) |", "|---|---|---|---|---|---|---|---|---|"]

    def fmt(d, star):
        inside = "—" if d["inside"] is None else f"{d['inside']:.3f}"
        return f"{inside} / {d['outside']:.3f} / {d['all']:.3f}{star}"

    for name, r in rows.items():
        star = "" if r["truth"] else " *"
        rep = r["repair"] or {}
        chosen = [c for c in rep.get("chosen", []) if c]
        taken = "—" if not chosen else ", ".join(sorted(set(chosen))) + (
            "" if rep.get("kept") else " (re-run not kept)")
        out.append(f"| {name} | {r['mean_confidence']:.2f} | {r['regions']} | "
                   f"{100 * r['fraction']:.1f} % | {fmt(r['plain'], star)} | "
                   f"{fmt(r['default'], star)} | {taken} | {r['regions_after']} | "
                   f"{r['seconds'][0]:.0f} / {r['seconds'][1]:.0f} |")
    return "\n".join(out) + "\n"


def drift_plus_vortices(size: int, drift: float, peak: float):
    """A uniform drift along x plus :func:`robustness.vortex_drift`'s field scaled to ``peak``.

    The vortex part (with its own 30 % drift) has its largest displacement
    ``peak`` px, so its gradient is that of ``vortex_drift(size, peak)``
    whatever the drift.
    """
    base = rb.vortex_drift(size, float(peak))

    def disp(x, y):
        u, v = base(x, y)
        return u + drift, v

    return disp


def gradient_sweep(*, size: int = 256, drifts=(0.0, 10.0, 20.0, 25.0, 30.0), peaks=(4.0, 8.0),
                   seed: int = 7000, peers: bool = True) -> dict:
    """Default and second order on drift × vortex-strength pairs, beside the peers."""
    from femflow.imaging import synthetic as syn

    methods = {"femflow default": {}, "second order": dict(method="second-order")}
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for peak in peaks:
            for drift in drifts:
                p = syn.make_pair((size, size), drift_plus_vortices(size, drift, peak),
                                  ppp=0.05, diameter=3.0, diameter_std=0.5, noise=2.0,
                                  seed=seed)
                seed += 1
                dmax = float(np.hypot(p.u, p.v).max())
                sel = rb.interior(p.u.shape, 8 + int(np.ceil(np.abs(p.u).max())))
                row = rb.evaluate(p, sel, peers=peers, methods=methods)
                row["max"] = dmax
                row["gradient"] = gradient_stats(p.u, p.v, sel)
                name = f"drift {drift:g} px + vortices {peak:g} px"
                out[name] = row
                print(name, row, flush=True)
    return out


def gradient_markdown(rows: dict) -> str:
    cols = [k for k in ("femflow default", "second order", "femflow CC", "OpenPIV windef")
            if k in next(iter(rows.values()))]
    out = ["Mean endpoint error (px), interior (8 px + the drift removed); 256², 0.05 ppp, "
           "3 ± 0.5 px particles, 2 % noise.  \\|∇u\\|: 99th percentile / maximum of the "
           "truth's displacement gradient (px/px).", "",
           "| pair | max (px) | \\|∇u\\| | " + " | ".join(cols) + " | default / windef |",
           "|---" * (len(cols) + 4) + "|"]
    for name, r in rows.items():
        ratio = "—"
        if "OpenPIV windef" in r:
            x = r["femflow default"]["epe"] / r["OpenPIV windef"]["epe"]
            ratio = f"{x:.2f}" if x >= 0.01 else f"{x:.1g}"
        out.append(f"| {name} | {r['max']:.1f} | {r['gradient'][0]:.2f} / {r['gradient'][1]:.2f} | "
                   + " | ".join(f"{r[c]['epe']:.4f}" for c in cols) + f" | {ratio} |")
    return "\n".join(out) + "\n"


def border_pairs(*, data: bool = True) -> dict:
    """Name -> ``(im1, im2, u, v, runs)``; ``runs`` = ``[(label, method, options)]``."""
    import hs_rotation
    import stokes_analytic

    from femflow.flows import turbulence as T
    pairs = {}
    for seed in (101, 4242):
        p, _, omega0, _ = stokes_analytic.poiseuille_case(1.0, seed=seed)
        pairs[f"Poiseuille 257² (seed {seed})"] = (
            p.im1, p.im2, p.u, p.v,
            [("H&S", "horn-schunck", {}), ("Stokes, Ω₀ at the plates", "stokes",
                                           {"no_penalty_mask": omega0})])
    p = T.cemagref_like_pair(seed=7, n=256)
    pairs["Cemagref-like turbulence 256² (seed 7)"] = (
        p.im1, p.im2, p.u, p.v, [("H&S", "horn-schunck", {}),
                                  ("second order", "second-order", {}),
                                  ("Stokes", "stokes", {})])
    p, _ = hs_rotation.rotation_pair(257)
    pairs["rotation, case A 257² (the demo)"] = (p.im1, p.im2, p.u, p.v,
                                                [("H&S", "horn-schunck", {})])
    p = rb.vortex_pair(256, 20, 3002)
    pairs["vortex drift 20 px (seed 3002)"] = (p.im1, p.im2, p.u, p.v,
                                               [("H&S", "horn-schunck", {})])
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        d = datasets.fluid_dns_pair()
        pairs["FLUID DNS pair 256²"] = (d.im1, d.im2, d.u, d.v,
                                        [("H&S", "horn-schunck", {}),
                                         ("Stokes", "stokes", {})])
    return pairs


def border_effect(pairs: dict | None = None, *, strip: int = BORDER_STRIP) -> dict:
    """Each run with the frames mirrored at the edges and extended (the default)."""
    from femflow.estimators import coarse_to_fine as C
    pairs = border_pairs() if pairs is None else pairs
    out = {}
    default = C.BORDER_REACH
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for name, (im1, im2, ut, vt, runs) in pairs.items():
            core = rb.interior(ut.shape, strip)
            for label, method, opts in runs:
                row = {}
                for border, reach in (("mirror", 0.0), ("extended", default)):
                    C.BORDER_REACH = reach
                    try:
                        f = ff.estimate(im1, im2, method=method, **opts)
                    finally:
                        C.BORDER_REACH = default
                    e2 = (f.u - ut) ** 2 + (f.v - vt) ** 2
                    e = np.sqrt(e2)
                    row[border] = {"epe": float(e.mean()), "strip": float(e[~core].mean()),
                                   "interior": float(e[core].mean()),
                                   "rms": float(np.sqrt(e2.mean()))}
                out[name, label] = row
                print(name, label, row, flush=True)
    return out


def border_markdown(res: dict) -> str:
    out = [f"Mean endpoint error (px) with the frames mirrored at their edges → extended "
           f"(the default); strip = the outer {BORDER_STRIP} px, interior = the rest; RMS = "
           "root mean square endpoint error over the whole image (the analytic flows' "
           "measure, docs/stokes.md).", "",
           "| pair | method | whole image | strip | interior | whole-image RMS |",
           "|---|---|---|---|---|---|"]
    for (name, label), r in res.items():
        a, b = r["mirror"], r["extended"]
        out.append(f"| {name} | {label} | "
                   + " | ".join(f"{a[k]:.4f} → **{b[k]:.4f}**"
                                for k in ("epe", "strip", "interior", "rms")) + " |")
    return "\n".join(out) + "\n"


def _particle_pair(flow, shape, noise: float, seed: int, border: int, *, ppp: float = 0.05,
                   diameter: float = 3.0, diameter_std: float = 0.5) -> tuple:
    """``(im1, im2, u, v, interior)``; by default 0.05 ppp, 3 ± 0.5 px particles (the
    sweeps' seeding)."""
    p = rb.syn.make_pair(shape, flow, ppp=ppp, diameter=diameter, diameter_std=diameter_std,
                         noise=noise, seed=seed)
    return p.im1, p.im2, p.u, p.v, rb.interior(p.u.shape, border)


def _turbulence_pairs(seeds, size: int, *, with_size: bool = False) -> dict:
    """femflow's own turbulence pairs (clean, 0.1 ppp) of ``seeds`` (or ``(seed, n)``)."""
    out = {}
    for item in seeds:
        seed, n = item if isinstance(item, tuple) else (item, size)
        t = flows.turbulence.cemagref_like_pair(seed=seed, n=n)
        name = f"own turbulence, seed {seed}" + (f", {n}²" if with_size else "")
        out[name] = (t.im1, t.im2, t.u, t.v, rb.interior(t.u.shape))
    return out


def _rotation(size: int):
    """The rotation of the sweeps: 8 px at the image corners."""
    c = (size - 1) / 2
    return flows.Rotation(center=(c, c), rate=8.0 / (c * np.sqrt(2)))


def tikhonov_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Name -> ``(im1, im2, u, v, selection)``: the pairs the ``"auto"`` rule was chosen on."""
    pairs = dict(rb.third_party_pairs(shifts=(112,))) if data else {}
    pairs.update(_turbulence_pairs((5001, 5002), size))
    heldout = rb.heldout_flows(size)
    for k, name in enumerate(heldout):
        for j, noise in enumerate((2.0, 5.0)):
            seed = 9000 + 10 * k + j
            pairs[f"{name}, {noise:g} % noise (seed {seed})"] = _particle_pair(
                heldout[name], (size, size), noise, seed, 14)
    for seed, ppp in ((32000, 0.2), (32001, 0.05)):
        pairs.update(_lamb_oseen_wide(ppp, 3.0, seed))
    for name, pair in large_motion_pairs(size=size, data=False).items():
        if not name.startswith("vortex drift 16"):
            pairs[name] = pair[:5]
    return pairs


def _lamb_oseen_wide(ppp: float, noise: float, seed: int) -> dict:
    """A smooth Lamb–Oseen vortex on 300 × 500 px (max 3.7 px, core radius 25 px)."""
    lo = flows.LambOseen(center=(250, 150), circulation=900.0, core_radius=25.0)
    p = rb.syn.make_pair((300, 500), lo, ppp=ppp, diameter=2.5, diameter_std=0.5,
                         noise=noise, seed=seed)
    return {f"Lamb–Oseen 300×500, {ppp:g} ppp, {noise:g} % noise (seed {seed})":
            (p.im1, p.im2, p.u, p.v, rb.interior(p.u.shape, 12))}


def tikhonov_heldout_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Pairs made after a first ``"auto"`` rule (a threshold on the noise ratio Q) and
    before the change rule was chosen (seeds 33000+, flows and noise levels not in
    :func:`tikhonov_pairs`)."""
    pairs = _turbulence_pairs((5003, 41), size)
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        d = datasets.fluid_dns_pair()
        rng = np.random.default_rng(33000)
        scale = 0.02 * max(float(d.im1.max()), float(d.im2.max()))
        pairs["FLUID DNS + 2 % noise"] = (d.im1 + rng.normal(0, scale, d.im1.shape),
                                          d.im2 + rng.normal(0, scale, d.im2.shape),
                                          d.u, d.v, rb.interior(d.u.shape))
        for _var, k, q, ut, vt, base in rb.quenot_pairs(("perfect",)):
            if k == 2:
                pairs["Quénot cyl10 perfect 1→3"] = (q.im1, q.im2, ut, vt,
                                                    base.mask & rb.interior(base.mask.shape))
    cell = flows.Sinusoidal(amplitude=2.5, wavelength=48.0)
    for seed, noise in ((33001, 0.0), (33002, 3.0)):
        pairs[f"cellular flow λ = 48 px, {noise:g} % noise (seed {seed})"] = _particle_pair(
            cell, (size, size), noise, seed, 14)
    for seed, noise in ((33003, 0.0), (33004, 1.0)):
        pairs.update(_lamb_oseen_wide(0.05, noise, seed))
    pairs["rotation, max 8 px, clean (seed 33005)"] = _particle_pair(
        _rotation(size), (size, size), 0.0, 33005, 16)
    heldout = rb.heldout_flows(size)
    for seed, name in ((33006, "vortex pair"), (33007, "shear layer")):
        pairs[f"{name}, clean (seed {seed})"] = _particle_pair(heldout[name], (size, size),
                                                               0.0, seed, 14)
    return pairs


def tikhonov_heldout_pairs_2(*, size: int = 256, data: bool = True) -> dict:
    """Pairs made after the change rule of ``tikhonov_steps="auto"`` was chosen
    (seeds 34000+ and unused turbulence seeds; flows, sizes and noise levels new)."""
    pairs = _turbulence_pairs(((777, size), (2468, size), (5005, 192)), size, with_size=True)
    heldout = rb.heldout_flows(size)
    for seed, name, noise in ((34001, "vortex pair", 3.0), (34002, "shear layer", 1.0)):
        pairs[f"{name}, {noise:g} % noise (seed {seed})"] = _particle_pair(
            heldout[name], (size, size), noise, seed, 14)
    pairs["cellular flow λ = 80 px, 1 % noise (seed 34003)"] = _particle_pair(
        flows.Sinusoidal(amplitude=3.0, wavelength=80.0), (size, size), 1.0, 34003, 14)
    pairs.update(_lamb_oseen_wide(0.1, 2.0, 34004))
    pairs["rotation, max 8 px, 5 % noise (seed 34005)"] = _particle_pair(
        _rotation(size), (size, size), 5.0, 34005, 16)
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        for _var, k, q, ut, vt, base in rb.quenot_pairs(("noise10",)):
            if k == 2:
                pairs["Quénot cyl10 noise10 1→3"] = (q.im1, q.im2, ut, vt,
                                                    base.mask & rb.interior(base.mask.shape))
    return pairs


def iterated_tikhonov(pairs: dict | None = None, *, variants=TIKHONOV_STEPS) -> dict:
    """One Tikhonov step (the plain estimate) and each ``tikhonov_steps`` of ``variants`` (an int or
    ``"auto"``) per pair: EPE, CPU s, steps taken; the one-step estimate's noise ratio Q."""
    pairs = tikhonov_pairs() if pairs is None else pairs
    out = {}
    for name, (im1, im2, ut, vt, sel) in pairs.items():
        row = {}
        for k in (1, *variants):
            f, t = rb._estimate(im1, im2, clock=time.process_time, tikhonov_steps=k)
            row[k] = {"epe": _epe(f, ut, vt, sel), "seconds": t,
                      "steps": f.info.get("tikhonov", {}).get("steps", 1)}
            if k == 1:
                row["ratio"] = f.info.get("noise", {}).get("ratio")
        out[name] = row
        print(name, {k: round(r["epe"], 4) for k, r in row.items() if k != "ratio"},
              flush=True)
    return out


def _tally(ratios, label: str, *, best: bool = False) -> str:
    """One line of a comparison table: how many pairs ``ratios`` (variant / reference
    error) put lower, level (±1 %) and higher, their geometric mean and extremes."""
    g = np.asarray(ratios)
    extremes = (f", best {float(g.min()):.3f}" if best else "") + f", worst {float(g.max()):.3f}"
    return (f"{label}: lower on {int((g < 0.99).sum())}, level (±1 %) on "
            f"{int(((g >= 0.99) & (g <= 1.01)).sum())}, higher on {int((g > 1.01).sum())} of "
            f"{g.size} pairs; geometric mean of the ratio "
            f"{float(np.exp(np.log(g).mean())):.3f}{extremes}.")


def _label(k) -> str:
    return "auto" if k == "auto" else f"{k} steps"


def tikhonov_markdown(rows: dict) -> str:
    variants = [k for k in next(iter(rows.values())) if k not in (1, "ratio")]
    first = variants[0]
    out = ["Mean endpoint error (px) of the default options with one Tikhonov step "
           "(`tikhonov_steps=1`) and with `tikhonov_steps`; change against 1 step (auto, the "
           "default since these tables: and the steps it took); CPU time ratio; Q = the "
           "noise ratio of the one-step estimate's finest level (noise against flow "
           "structure, the λ the noise asks for; the default λ is 0.005).", "",
           "| pair | Q | 1 step | " + " | ".join(_label(k) for k in variants)
           + f" | CPU ratio ({_label(first)}) |", "|---" * (len(variants) + 4) + "|"]
    gains = {k: [] for k in variants}
    for name, r in rows.items():
        e1 = r[1]["epe"]
        cells = []
        for k in variants:
            gains[k].append(r[k]["epe"] / e1)
            took = f", {r[k]['steps']}" if k == "auto" else ""
            cells.append(f"{r[k]['epe']:.4f} ({r[k]['epe'] / e1 - 1:+.0%}{took})")
        q = "—" if r.get("ratio") is None else f"{r['ratio']:.4f}"
        out.append(f"| {name} | {q} | {e1:.4f} | " + " | ".join(cells)
                   + f" | {r[first]['seconds'] / r[1]['seconds']:.2f} |")
    out.append("")
    for k in variants:
        out.append(_tally(gains[k], f"{_label(k)} against 1 step"))
    return "\n".join(out) + "\n"


def run_tikhonov(*, data: bool = True) -> dict:
    return {"chosen on": iterated_tikhonov(tikhonov_pairs(data=data),
                                           variants=(*TIKHONOV_STEPS, "auto")),
            "held out": iterated_tikhonov(tikhonov_heldout_pairs(data=data),
                                          variants=("auto", 2)),
            "held out 2": iterated_tikhonov(tikhonov_heldout_pairs_2(data=data),
                                            variants=("auto", 2))}


def tikhonov_tables(res: dict) -> str:
    return ("**The pairs the `\"auto\"` rule was chosen on**\n\n"
            + tikhonov_markdown(res["chosen on"])
            + "\n**Held out** (made before the rule was chosen, after a first rule on the "
            "noise ratio Q: seeds 33000+, other flows and noise levels)\n\n"
            + tikhonov_markdown(res["held out"])
            + "\n**Held out, second set** (made after the rule: seeds 34000+ and unused "
            "turbulence seeds)\n\n" + tikhonov_markdown(res["held out 2"]))


def smoothness_heldout_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Pairs made for the ``smoothness`` section (seeds 36000+ and unused turbulence seeds):
    sparse and dense seeding, small and large particles, a channel profile, a large
    rotation, a drift with vortices, a long-wave cellular flow; the Quénot mixed10 pairs at
    one and two intervals."""
    pairs = _turbulence_pairs(((90210, size), (31337, 192)), size, with_size=True)
    shape = (size, size)

    def pair(name, flow, seed, *, ppp=0.05, d=3.0, noise=0.0, border=14):
        pairs[f"{name} (seed {seed})"] = _particle_pair(flow, shape, noise, seed, border,
                                                        ppp=ppp, diameter=d,
                                                        diameter_std=0.25 * d)

    heldout = rb.heldout_flows(size)
    pair("vortex pair, 0.02 ppp, clean", heldout["vortex pair"], 36001, ppp=0.02)
    pair("shear layer, 5 px particles, 2 % noise", heldout["shear layer"], 36002, d=5.0,
         noise=2.0)
    pair("cellular flow λ = 100 px, 4 px, 0.1 ppp, 3 % noise",
         flows.Sinusoidal(amplitude=4.0, wavelength=100.0), 36003, ppp=0.1, noise=3.0)
    pair("Poiseuille 5 px, 2 % noise", flows.Poiseuille(height=float(size), dpdx=-40.0 / size ** 2),
         36004, noise=2.0)
    c = (size - 1) / 2
    pair("rotation, max 12 px, 2.2 px particles, clean",
         flows.Rotation(center=(c, c), rate=12.0 / (c * np.sqrt(2))), 36005, d=2.2,
         border=20)
    p = rb.vortex_pair(size, 12, 36006)
    pairs["vortex drift 12 px (seed 36006)"] = (p.im1, p.im2, p.u, p.v,
                                                rb.interior(p.u.shape, 20))
    pair("Lamb–Oseen, core 12 px, 4 % noise",
         flows.LambOseen(center=(c, c), circulation=450.0, core_radius=12.0), 36007,
         noise=4.0)
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        for var, k, q, ut, vt, base in rb.quenot_pairs(("mixed10",)):
            pairs[f"Quénot cyl10 {var} 1→{1 + k}"] = (q.im1, q.im2, ut, vt,
                                                     base.mask & rb.interior(base.mask.shape))
    return pairs


def smoothness_compare(pairs: dict, *, values=SMOOTHNESS_VALUES) -> dict:
    """Per pair: the default's EPE and CPU s, and the same with ``smoothness`` = each of
    ``values`` (everything else default)."""
    from femflow.estimators.horn_schunck import DEFAULT_SMOOTHNESS
    out = {}
    for name, (im1, im2, ut, vt, sel) in pairs.items():
        row = {}
        for lam in (DEFAULT_SMOOTHNESS, *values):
            f, t = rb._estimate(im1, im2, clock=time.process_time, smoothness=lam)
            row[lam] = {"epe": _epe(f, ut, vt, sel), "seconds": t,
                        "kept": bool(f.info.get("tikhonov", {}).get("kept", False))}
        out[name] = row
        print(name, {k: round(r["epe"], 4) for k, r in row.items()}, flush=True)
    return out


def run_smoothness(*, data: bool = True) -> dict:
    return {"chosen on": smoothness_compare(tikhonov_pairs(data=data)),
            "held out": smoothness_compare(tikhonov_heldout_pairs(data=data)),
            "held out 2": smoothness_compare(tikhonov_heldout_pairs_2(data=data)),
            "held out 3": smoothness_compare(smoothness_heldout_pairs(data=data))}


def smoothness_markdown(rows: dict) -> str:
    lams = list(next(iter(rows.values())))
    base = lams[0]
    out = [f"Mean endpoint error (px) of the default (λ = {base:g}) and of the default with "
           "a larger `smoothness` (change against the default; `*` = the Tikhonov step "
           "kept).", "",
           "| pair | " + " | ".join(f"λ = {lam:g}" for lam in lams) + " |",
           "|---" * (len(lams) + 1) + "|"]
    ratios = {lam: [] for lam in lams[1:]}
    for name, r in rows.items():
        e0 = r[base]["epe"]
        cells = [f"{e0:.4f}{'*' if r[base]['kept'] else ''}"]
        for lam in lams[1:]:
            ratios[lam].append(r[lam]["epe"] / e0)
            cells.append(f"{r[lam]['epe']:.4f}{'*' if r[lam]['kept'] else ''} "
                         f"({r[lam]['epe'] / e0 - 1:+.0%})")
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    out.append("")
    for lam, g in ratios.items():
        out.append(_tally(g, f"λ = {lam:g} against {base:g}", best=True))
    return "\n".join(out) + "\n"


def smoothness_tables(res: dict) -> str:
    titles = {"chosen on": "The pairs the `tikhonov_steps=\"auto\"` rule was chosen on",
              "held out": "Held out (seeds 33000+)",
              "held out 2": "Held out, second set (seeds 34000+)",
              "held out 3": "Held out, third set (made for this table: seeds 36000+)"}
    return "\n".join(f"**{titles[k]}**\n\n" + smoothness_markdown(v)
                     for k, v in res.items() if v)


SECTIONS = {
    "floors": (run_floors, MARK_FLOORS, floors_markdown),
    "oracle": (confidence_oracle, MARK_ORACLE, oracle_markdown),
    "regions": (local_failures, MARK_REGIONS, regions_markdown),
    "gradient": (gradient_sweep, MARK_GRADIENT, gradient_markdown),
    "tikhonov": (run_tikhonov, MARK_TIKHONOV, tikhonov_tables),
    "smoothness": (run_smoothness, MARK_SMOOTHNESS, smoothness_tables),
    "border": (border_effect, MARK_BORDER, border_markdown),
}

if __name__ == "__main__":
    doc = Path(__file__).resolve().parents[1] / "docs" / "robustness.md"
    if len(sys.argv) != 2 or sys.argv[1] not in SECTIONS:
        raise SystemExit(f"usage: python {Path(__file__).name} {'|'.join(SECTIONS)}")
    fn, mark, table = SECTIONS[sys.argv[1]]
    text = table(fn())
    write_section(doc, mark, text)
    print(text)
