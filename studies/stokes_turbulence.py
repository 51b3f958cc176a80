"""Optical Stokes Flow on 2-D turbulence against default Horn–Schunck (thesis §5.3.3 (ii)).

Problem.  femflow's own Cemagref-like turbulent pair
(:func:`femflow.flows.turbulence.cemagref_like_pair`, 256², max ≈ 3.5 px,
regenerated from a seed): mean endpoint error and vorticity RMS error of the
Stokes estimate (thesis parameters μ = 1, α = 10⁻³, γ = 2·10⁻³) and of default
H&S, and their ratios (thesis, Cemagref pair: Stokes 0.0480 px vs H&S 0.0821 px,
ratio 0.58).  ``n`` < 256 crops the pair's centre (same flow, smaller image).
``python studies/stokes_turbulence.py [n] [seed]`` writes the table into docs/stokes.md.

:func:`vorticity_spectrum` splits the vorticity error of both estimates into
wavenumber bands (Hann-windowed FFT of the error over the interior): how much of
it is noise at the grid scale, how much lost small-scale vorticity, and how much
of it a light Gaussian smoothing of the field would remove.
``python studies/stokes_turbulence.py spectrum [n] [seed ...]`` writes that table.
It also gives each estimate's gain and coherence against the truth per band, and the
RMS after the best gain per band: the limit of any linear post-filter of the estimate.

:func:`tikhonov_study` compares 1, 2 and 3 steps of iterated Tikhonov
(``tikhonov_steps``) with the α GCV chooses for each:
``python studies/stokes_turbulence.py tikhonov`` writes that table.

:func:`scalar_pair` replaces the particles by a passive scalar (thesis §5.3.3, Fig.
5.25: dye in 2-D turbulence, where "cross-correlation approaches completely fail"): a
smooth random texture of correlation length ℓ advected by the same turbulent
displacement, frame 2 evaluated analytically at the exact pre-image of each pixel
(:func:`femflow.imaging.synthetic.scalar_texture_pair`), so its truth is the particle
pair's.  ``python studies/stokes_turbulence.py scalar [n] [seed ...]`` writes that table.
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


def run(*, seed: int = 7, n: int = 256, pair=None, label: str | None = None,
        others: bool = True, extra: dict | None = None, **options) -> dict:
    """EPE and vorticity RMS (interior, 8 px border removed) of default H&S and Stokes
    (``options``), and with ``others`` of cross-correlation (32/16/8 px windows) and
    default second order.

    ``pair`` (with ``.im1, .im2, .u, .v``) replaces the Cemagref-like pair of ``seed``;
    ``n`` < its size crops the centre, ``n`` > 256 generates a pair of that size.
    ``extra`` adds runs: ``{name: (method, options)}``.
    """
    if pair is None:
        pair = T.cemagref_like_pair(seed=seed, n=max(256, n))
        label = label or f"Cemagref-like seed {seed}, {n}²"
    o = (pair.im1.shape[0] - n) // 2
    sl = (slice(o, o + n), slice(o, o + n))
    im1, im2, ut, vt = pair.im1[sl], pair.im2[sl], pair.u[sl], pair.v[sl]
    inner = (slice(8, -8), slice(8, -8))
    wt = np.gradient(vt, axis=1) - np.gradient(ut, axis=0)
    out: dict = {"seed": seed, "n": n, "label": label or f"{n}²"}
    runs = [("hs", "horn-schunck", {}), ("stokes", "stokes", options)]
    if others:
        # the thesis' H&S functional: one Tikhonov step (the default adds a second where
        # it moves the field coherently, docs/robustness.md "Iterated Tikhonov")
        runs.insert(1, ("hs1", "horn-schunck", {"tikhonov_steps": 1}))
        # CC with the multi-pass windows that reproduce the thesis CC on the DNS pair
        # (docs/turbulence.md: 0.1446 px against 0.1420)
        runs += [("cc", "cross-correlation", {"window_sizes": (32, 16, 8)}),
                 ("second", "second-order", {})]
    runs += [(name, method, opts) for name, (method, opts) in (extra or {}).items()]
    for name, method, opts in runs:
        t = time.perf_counter()
        est = ff.estimate(im1, im2, method=method, **opts)
        epe = np.hypot(est.u - ut, est.v - vt)[inner].mean()
        w_rms = np.sqrt(np.mean((est.vorticity() - wt)[inner] ** 2))
        out[name] = {"epe": float(epe), "vorticity_rms": float(w_rms),
                     "seconds": time.perf_counter() - t}
        if method == "stokes":
            out[name]["optimizer"] = ", ".join(est.info["stokes"]["optimizer"])
            out[name]["alpha"] = est.info["options"]["force_penalty"]
    out["epe_ratio"] = out["stokes"]["epe"] / out["hs"]["epe"]
    out["vorticity_ratio"] = out["stokes"]["vorticity_rms"] / out["hs"]["vorticity_rms"]
    if "hs1" in out:
        out["epe_ratio_1"] = out["stokes"]["epe"] / out["hs1"]["epe"]
        out["vorticity_ratio_1"] = (out["stokes"]["vorticity_rms"]
                                    / out["hs1"]["vorticity_rms"])
    return out


#: correlation lengths (px) of the passive-scalar textures of the study
SCALAR_LENGTHS = (4.0, 8.0)
#: image noise of the passive-scalar pairs, % of the maximum gray value
SCALAR_NOISE = 1.0


def scalar_pair(*, seed: int = 7, n: int = 256, correlation_length: float = 4.0,
                noise: float = SCALAR_NOISE):
    """A passive-scalar pair of the Cemagref-like flow of ``seed``: its truth, no particles.

    The turbulent box is periodic, so the Lagrangian displacement of the frame-1
    pixel centres is interpolated periodically (cubic spline) wherever the inverse map
    of frame 2 needs it.
    """
    tp = T.cemagref_like_pair(seed=seed, n=n)
    sampler = T._PeriodicSampler(tp.u, tp.v)
    sp = ff.imaging.synthetic.scalar_texture_pair(tp.u.shape, sampler,
                                                  correlation_length=correlation_length,
                                                  noise=noise, seed=seed)
    return T.TurbulentPair(im1=sp.im1, im2=sp.im2, u=tp.u, v=tp.v, vorticity=tp.vorticity,
                           info={**tp.info, "scalar": {"correlation_length": correlation_length,
                                                       "noise": noise}})


#: the options beside the defaults on the passive-scalar pairs: a texture without particles
#: has far less gradient energy than particle images, so the same weights smooth more
SCALAR_EXTRA = {"hs_auto": ("horn-schunck", {"smoothness": "auto"}),
                "hs_small": ("horn-schunck", {"smoothness": 1e-3}),
                "stokes_small": ("stokes", {"force_penalty": 1e-2, "boundary_smoothness": 2e-2})}


def _epe_cell(r: dict, k: str) -> str:
    """Table cell: the EPE of run ``k`` of row ``r``, or a dash if it did not run."""
    return f"{r[k]['epe']:.4f}" if k in r else "—"


def _scalar_table(rows: list[dict]) -> str:
    epe = _epe_cell
    lines = ["| pair | ℓ (px) | CC EPE (px) | H&S EPE (px) | 2nd-order EPE (px) | "
             "Stokes EPE (px) | EPE ratio Stokes / H&S | vorticity RMS ratio | "
             "Stokes / 2nd-order EPE | "
             "H&S `smoothness=\"auto\"` / λ = 10⁻³ | Stokes α = 10⁻², γ = 2α |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    for r in rows:
        lines.append(f"| {r['label']} | {r['correlation_length']:g} | {epe(r, 'cc')} | "
                     f"{epe(r, 'hs')} | {epe(r, 'second')} | {epe(r, 'stokes')} | "
                     f"{r['epe_ratio']:.2f} | {r['vorticity_ratio']:.2f} | "
                     f"{r['stokes']['epe'] / r['second']['epe']:.2f} | "
                     f"{epe(r, 'hs_auto')} / {epe(r, 'hs_small')} | {epe(r, 'stokes_small')} |")
    return "\n".join(lines) + "\n"


def scalar_study(*, seeds=(7, 2027), n: int = 256, lengths=SCALAR_LENGTHS,
                 extra: dict | None = SCALAR_EXTRA) -> list[dict]:
    """:func:`run` on the passive-scalar pairs of ``seeds`` × ``lengths`` (and ``extra``)."""
    rows = []
    for seed in seeds:
        for ell in lengths:
            r = run(seed=seed, n=n, pair=scalar_pair(seed=seed, n=max(256, n),
                                                     correlation_length=ell),
                    label=f"passive scalar, Cemagref-like seed {seed}, {n}²", extra=extra)
            r["correlation_length"] = ell
            rows.append(r)
    return rows


STEP_COUNTS = (1, 2, 3)


def dns_pair():
    """The FLUID DNS pair from ``FEMFLOW_DATA``, or None (with a message) without it."""
    try:
        return ff.datasets.fluid_dns_pair()
    except (FileNotFoundError, OSError, ValueError) as exc:
        print(f"FLUID DNS pair skipped: {exc}")
        return None


def tikhonov_study(*, seeds=(7, 2027), n: int = 256, steps=STEP_COUNTS,
                   dns: bool = True) -> list[dict]:
    """Default Stokes with 1, 2, 3 steps of iterated Tikhonov (``tikhonov_steps``) against
    default H&S: EPE, vorticity RMS and the α GCV chooses for each, on the Cemagref-like
    pairs of ``seeds`` (seed 7 chose the default of 2) and the FLUID DNS pair."""
    pairs = [(None, seed, None) for seed in seeds]
    d = dns_pair() if dns else None
    if d is not None:
        pairs.append((d, 0, f"FLUID DNS pair, {d.im1.shape[0]}²"))
    rows = []
    for pair, seed, label in pairs:
        extra = {f"steps {k}": ("stokes", {"tikhonov_steps": k}) for k in steps[1:]}
        r = run(seed=seed, n=n if pair is None else pair.im1.shape[0], pair=pair,
                label=label, others=False, extra=extra, tikhonov_steps=steps[0])
        r[f"steps {steps[0]}"] = r["stokes"]
        rows.append(r)
        print(r, flush=True)
    return rows


def _tikhonov_table(rows: list[dict], steps=STEP_COUNTS) -> str:
    head = " | ".join(f"{k} step{'s' if k > 1 else ''}: EPE / vorticity RMS / α"
                      for k in steps)
    lines = [f"| pair | H&S EPE / vorticity RMS | {head} |",
             "|---|---|" + "---|" * len(steps)]
    for r in rows:
        cells = [f"{r[f'steps {k}']['epe']:.4f} / {r[f'steps {k}']['vorticity_rms']:.4f} / "
                 f"{r[f'steps {k}']['alpha']:.3g}" for k in steps]
        lines.append(f"| {r['label']} | {r['hs']['epe']:.4f} / {r['hs']['vorticity_rms']:.4f} "
                     f"| {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


BANDS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.71)  # cycles/px


def _vorticity(u, v):
    return np.gradient(v, axis=1) - np.gradient(u, axis=0)


def vorticity_spectrum(*, seed: int = 7, n: int = 128, smooth=(0.7,), **options) -> dict:
    """Share of the vorticity error's power per |k| band (:data:`BANDS`, cycles/px) for
    default H&S and Stokes, the true vorticity's share per band, each estimate's gain and
    coherence against the truth per band, the regression slope of the error on the true
    vorticity (negative = lost amplitude), the vorticity RMS after Gaussian smoothing of
    the estimate with each σ in ``smooth``, and after the best real gain per band (an
    oracle: the limit of any linear post-filter of the estimate)."""
    from scipy import ndimage

    pair = T.cemagref_like_pair(seed=seed)
    o = (pair.im1.shape[0] - n) // 2
    sl = (slice(o, o + n), slice(o, o + n))
    im1, im2, ut, vt = pair.im1[sl], pair.im2[sl], pair.u[sl], pair.v[sl]
    inner = (slice(8, -8), slice(8, -8))
    wt = _vorticity(ut, vt)[inner]
    m = wt.shape[0]
    win = np.outer(np.hanning(m), np.hanning(m))
    f = np.fft.fftfreq(m)
    k = np.hypot(*np.meshgrid(f, f, indexing="ij"))

    def shares(a):
        p = np.abs(np.fft.fft2(a * win)) ** 2
        return [float(p[(k >= lo) & (k < hi)].sum() / p.sum())
                for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True)]

    sel = [(k >= lo) & (k < hi) for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True)]
    ft_w, ft = np.fft.fft2(wt * win), np.fft.fft2(wt)

    def transfer(we):
        """Per band: gain and coherence of the estimate against the truth (windowed), and
        the RMS after the best real gain per band (an oracle post-filter: it knows the
        truth; what no linear filter of the estimate can beat)."""
        fe_w, fe = np.fft.fft2(we * win), np.fft.fft2(we)
        gain, coh, best = [], [], np.zeros_like(fe)
        for b in sel:
            cross = np.sum(fe_w[b] * np.conj(ft_w[b]))
            pt, pe = np.sum(np.abs(ft_w[b]) ** 2), np.sum(np.abs(fe_w[b]) ** 2)
            gain.append(float(cross.real / pt))
            coh.append(float(np.abs(cross) ** 2 / (pe * pt)))
            c = np.sum(fe[b] * np.conj(ft[b])).real / max(np.sum(np.abs(fe[b]) ** 2), 1e-300)
            best[b] = c * fe[b]
        oracle = np.fft.ifft2(best).real - wt
        return gain, coh, float(np.sqrt(np.mean(oracle**2)))

    out: dict = {"seed": seed, "n": n, "truth": shares(wt)}
    for name, method, opts in (("hs", "horn-schunck", {}), ("stokes", "stokes", options)):
        est = ff.estimate(im1, im2, method=method, **opts)
        we = _vorticity(est.u, est.v)[inner]
        err = we - wt
        gain, coh, oracle = transfer(we)
        rec = {"rms": float(np.sqrt(np.mean(err**2))), "bands": shares(err),
               "slope": float(np.sum(err * wt) / np.sum(wt * wt)), "gain": gain,
               "coherence": coh, "oracle_filter_rms": oracle}
        for s_ in smooth:
            us, vs = ndimage.gaussian_filter(est.u, s_), ndimage.gaussian_filter(est.v, s_)
            rec[f"smoothed {s_}"] = float(np.sqrt(np.mean((_vorticity(us, vs)[inner] - wt) ** 2)))
        out[name] = rec
    return out


def _spectrum_table(rows: list[dict]) -> str:
    bands = [f"{lo:g}–{hi:g}" for lo, hi in zip(BANDS[:-1], BANDS[1:], strict=True)]
    lines = ["| pair | field | vorticity RMS | share of the error power per band "
             f"(cycles/px: {', '.join(bands)}) | gain per band | coherence per band | "
             "slope on true ω | RMS after σ = 0.7 px smoothing | RMS after the best gain "
             "per band (oracle) |", "|---|---|---|---|---|---|---|---|---|"]

    def fmt(xs):
        return " / ".join(f"{x:.2f}" for x in xs)

    for r in rows:
        lines.append(f"| seed {r['seed']}, {r['n']}² | truth (power, not error) | — | "
                     f"{fmt(r['truth'])} | — | — | — | — | — |")
        for name, label in (("hs", "H&S"), ("stokes", "Stokes")):
            e = r[name]
            lines.append(f"| seed {r['seed']}, {r['n']}² | {label} | {e['rms']:.4f} | "
                         f"{fmt(e['bands'])} | {fmt(e['gain'])} | {fmt(e['coherence'])} | "
                         f"{e['slope']:.3f} | {e['smoothed 0.7']:.4f} | "
                         f"{e['oracle_filter_rms']:.4f} |")
    return "\n".join(lines) + "\n"


def _table(rows: list[dict]) -> str:
    epe = _epe_cell
    lines = ["| pair | CC EPE (px) | H&S EPE (px) | H&S 1 step EPE (px) | 2nd-order EPE (px) | "
             "Stokes EPE (px) | EPE ratio Stokes / H&S (thesis 0.58) | vorticity RMS ratio | "
             "ratios to H&S 1 step (EPE / vorticity) | Stokes α | Stokes time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|",
             "| *thesis, Cemagref pair* | *0.1420* | *0.0821* | — | *0.0525* | *0.0480* | *0.58* "
             "| — | — | *10⁻³* | — |"]

    def ratios_1(r):
        if "epe_ratio_1" not in r:
            return "—"
        return f"{r['epe_ratio_1']:.2f} / {r['vorticity_ratio_1']:.2f}"

    for r in rows:
        lines.append(f"| {r['label']} | {epe(r, 'cc')} | {epe(r, 'hs')} | {epe(r, 'hs1')} | "
                     f"{epe(r, 'second')} | "
                     f"{epe(r, 'stokes')} ({r['stokes'].get('optimizer', '')}) | "
                     f"{r['epe_ratio']:.2f} | {r['vorticity_ratio']:.2f} | {ratios_1(r)} | "
                     f"{r['stokes']['alpha']:.3g} | {r['stokes']['seconds']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from correlation_openpiv import write_section

    if len(sys.argv) > 1 and sys.argv[1] == "scalar":
        n = int(sys.argv[2]) if len(sys.argv) > 2 else 256
        seeds = [int(a) for a in sys.argv[3:]] or [7, 2027]
        rows = scalar_study(seeds=seeds, n=n)
        for r in rows:
            print(r)
        write_section(DOCS, "scalar", _scalar_table(rows))
        sys.exit(0)
    if len(sys.argv) > 1 and sys.argv[1] == "tikhonov":
        rows = tikhonov_study()
        write_section(DOCS, "tikhonov", _tikhonov_table(rows))
        sys.exit(0)
    if len(sys.argv) > 1 and sys.argv[1] == "spectrum":
        n = int(sys.argv[2]) if len(sys.argv) > 2 else 128
        seeds = [int(a) for a in sys.argv[3:]] or [7]
        rows = [vorticity_spectrum(seed=s, n=n) for s in seeds]
        for r in rows:
            print(r)
        write_section(DOCS, "vorticity_spectrum", _spectrum_table(rows))
        sys.exit(0)
    # python studies/stokes_turbulence.py [n:seed ...]; default 256:7 512:2031, plus the
    # FLUID DNS pair when FEMFLOW_DATA holds it
    specs = [a.split(":") for a in sys.argv[1:]] or [["256", "7"], ["512", "2031"]]
    rows = [run(seed=int(sd), n=int(n)) for n, sd in specs]
    dns = dns_pair()
    if dns is not None:
        rows.append(run(pair=dns, n=dns.im1.shape[0], label="FLUID DNS pair (thesis' Cemagref "
                        f"pair), {dns.im1.shape[0]}²"))
    for r in rows:
        print(r)
    write_section(DOCS, "turbulence", _table(rows))
