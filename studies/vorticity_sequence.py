"""Vorticity-transport spatio-temporal estimation on a turbulent sequence (thesis §5.4.3).

Problem.  The thesis (Fig. 5.32) estimates the first 100 frames of a 2-D DNS
particle sequence with multi-pass cross-correlation, Horn–Schunck,
second-order div-curl, Optical Stokes Flow and its vorticity-transport
approach (λ = 0.005, μ = 0.0025, ν = 1, κ = 0.0005, ω₀ = 0): every pair
method's error stays flat, the vorticity approach starts worse (ω₀ = 0)
and becomes the lowest after ≈ 10 frames; Fig. 5.33 compares the estimated
vorticity of frame 100 with the truth.

This study runs femflow's own turbulence sequence
(:func:`femflow.flows.turbulence.turbulent_sequence`, regenerated from a
seed) and reports, per pair, the mean endpoint error over the interior
(a ``border`` of 8 px excluded from every method alike) of

* multi-pass cross-correlation (32 → 16 → 8 px windows), H&S (λ = 0.005),
  second-order div-curl (femflow defaults) — pair methods;
* vorticity transport, on-line with ω₀ = H&S vorticity (default) and with
  ω₀ = 0 (the thesis), and the forward–backward ``mode="smoothing"``;

plus the vorticity RMS error, the cost per frame relative to H&S in the
same run, and the issue's check on a sequence nothing was chosen on (a new
seed and a steady band forcing): mean endpoint error over pairs 10–15
against default H&S, smoothing vs on-line over pairs 0–9.

``python studies/vorticity_sequence.py [n] [frames]`` (default 64², 21 frames)
writes docs/vorticity_results.md and docs/figures/vorticity_error_vs_frame.png,
docs/figures/vorticity_maps.png; ``... 128 21 larger`` runs the main sequence
at 128² with H&S and the two vorticity modes only (docs/vorticity_results_128.md).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.flows import turbulence as T

#: thesis defaults of the vorticity-transport approach (§5.4.3)
THESIS_PARAMS = dict(smoothness=5e-3, augmentation=2.5e-3, viscosity=1.0,
                     vorticity_smoothness=5e-4)

PAIR_METHODS = {
    "cross-correlation": dict(window_sizes=(32, 16, 8)),
    "horn-schunck": dict(smoothness=5e-3),
    "second-order": dict(),
}

SEQUENCE_VARIANTS = {
    "vorticity (on-line, ω₀ = H&S)": dict(mode="online", initial="horn-schunck"),
    "vorticity (on-line, ω₀ = 0)": dict(mode="online", initial="zero"),
    "vorticity (smoothing)": dict(mode="smoothing", initial="horn-schunck"),
}


def _epe(flow, u, v, border):
    sl = (slice(border, -border or None),) * 2
    return float(np.mean(np.hypot(flow.u - u, flow.v - v)[sl]))


def _rms(a, border):
    sl = (slice(border, -border or None),) * 2
    return float(np.sqrt(np.mean(a[sl] ** 2)))


def run(*, n: int = 128, n_frames: int = 21, seed: int = 2006, forcing: float = 0.0,
        border: int = 8, methods: tuple[str, ...] | None = None,
        variants: tuple[str, ...] | None = None, keep_maps: bool = False) -> dict:
    """Per-pair errors of pair methods and the vorticity-transport variants.

    Parameters
    ----------
    n, n_frames, seed, forcing
        The sequence (:func:`~femflow.flows.turbulence.turbulent_sequence`).
    border : int
        Pixels excluded at each image edge in the error means.
    methods, variants : tuple of str, optional
        Subsets of :data:`PAIR_METHODS` / :data:`SEQUENCE_VARIANTS` (default all).
    keep_maps : bool
        Keep the last pair's vorticity maps (truth, H&S, on-line).

    Returns
    -------
    dict
        ``"epe"``: name -> (n_frames − 1,) endpoint errors; ``"vort_rms"``:
        name -> vorticity RMS errors (methods with a vorticity field);
        ``"seconds_per_frame"``: name -> mean wall time per pair;
        ``"sequence"``: generator parameters.
    """
    seq = T.turbulent_sequence(n_frames, n=n, seed=seed, forcing=forcing)
    methods = tuple(PAIR_METHODS) if methods is None else methods
    variants = tuple(SEQUENCE_VARIANTS) if variants is None else variants
    epe, vort, secs, maps = {}, {}, {}, {}
    for name in methods:
        e, w, t = [], [], []
        for k in range(n_frames - 1):
            t0 = time.perf_counter()
            f = ff.estimate(seq.frames[k], seq.frames[k + 1], method=name, **PAIR_METHODS[name])
            t.append(time.perf_counter() - t0)
            e.append(_epe(f, seq.u[k], seq.v[k], border))
            om = f.fields.get("vorticity", f.vorticity())
            w.append(_rms(om - seq.vorticity[k], border))
        epe[name], vort[name], secs[name] = np.array(e), np.array(w), float(np.mean(t))
        if keep_maps and name == "horn-schunck":
            maps[name] = f.vorticity()
    for name in variants:
        opts = dict(THESIS_PARAMS, **SEQUENCE_VARIANTS[name])
        e, w = [], []
        t0 = time.perf_counter()
        for k, f in enumerate(ff.estimate_sequence(seq.frames, method="vorticity-transport",
                                                   **opts)):
            e.append(_epe(f, seq.u[k], seq.v[k], border))
            w.append(_rms(f.fields["vorticity"] - seq.vorticity[k], border))
        secs[name] = (time.perf_counter() - t0) / (n_frames - 1)
        epe[name], vort[name] = np.array(e), np.array(w)
        if keep_maps and name.startswith("vorticity (on-line, ω₀ = H&S"):
            maps[name] = f.fields["vorticity"]
    if keep_maps:
        maps["truth"] = seq.vorticity[-1]
    return {"epe": epe, "vort_rms": vort, "seconds_per_frame": secs, "maps": maps,
            "sequence": dict(n=n, n_frames=n_frames, seed=seed, forcing=forcing,
                             max_truth=seq.info["max_truth"],
                             vorticity_rms=float(np.sqrt(np.mean(seq.vorticity**2))))}


def must_show(res: dict) -> dict:
    """The issue's checks on a result of :func:`run` (needs ≥ 17 frames)."""
    e = res["epe"]
    online = "vorticity (on-line, ω₀ = H&S)"
    out = {"ratio_10_15": float(e[online][10:16].mean() / e["horn-schunck"][10:16].mean())}
    for name in ("horn-schunck", online, "vorticity (smoothing)"):
        if name in e:
            out[f"{name}: 10-15"] = float(e[name][10:16].mean())
            out[f"{name}: 0-9"] = float(e[name][:10].mean())
    return out


def _table(res: dict, every: int = 2) -> str:
    names = list(res["epe"])
    k = len(next(iter(res["epe"].values())))
    rows = ["| pair | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for i in list(range(0, k, every)) + ([k - 1] if (k - 1) % every else []):
        rows.append(f"| {i} | " + " | ".join(f"{res['epe'][m][i]:.3f}" for m in names) + " |")
    rows.append("| mean | " + " | ".join(f"{res['epe'][m].mean():.3f}" for m in names) + " |")
    rows.append("| vorticity RMS error (mean) | "
                + " | ".join(f"{res['vort_rms'][m].mean():.3f}" for m in names) + " |")
    hs = res["seconds_per_frame"]["horn-schunck"]
    rows.append("| cost per pair / H&S | "
                + " | ".join(f"{res['seconds_per_frame'][m] / hs:.1f}" for m in names) + " |")
    return "\n".join(rows)


def _figures(res: dict, docs: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, e in res["epe"].items():
        ax.plot(np.arange(len(e)), e, marker=".", label=name)
    ax.set_xlabel("pair")
    ax.set_ylabel("mean endpoint error (px)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    (docs / "figures").mkdir(parents=True, exist_ok=True)
    fig.savefig(docs / "figures" / "vorticity_error_vs_frame.png", dpi=110)
    plt.close(fig)
    maps = res["maps"]
    if maps:
        fig, axs = plt.subplots(1, len(maps), figsize=(3.2 * len(maps), 3.2))
        lim = np.abs(maps["truth"]).max()
        for a, (name, m) in zip(axs, maps.items(), strict=True):
            a.imshow(m, cmap="RdBu_r", vmin=-lim, vmax=lim)
            a.set_title(name, fontsize=8)
            a.axis("off")
        fig.tight_layout()
        fig.savefig(docs / "figures" / "vorticity_maps.png", dpi=110)
        plt.close(fig)


if __name__ == "__main__":
    import sys

    docs = Path(__file__).resolve().parents[1] / "docs"
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 64
    nf = int(sys.argv[2]) if len(sys.argv) > 2 else 21
    if len(sys.argv) > 3 and sys.argv[3] == "larger":
        # the main sequence at a larger size, H&S and the two vorticity modes only
        big = run(n=n, n_frames=nf, seed=2006, methods=("horn-schunck",),
                  variants=("vorticity (on-line, ω₀ = H&S)", "vorticity (smoothing)"))
        text = (f"# Vorticity-transport study at {n}²: generated table\n\n"
                f"Written by `studies/vorticity_sequence.py {n} {nf} larger`.\n\n"
                f"{big['sequence']}\n\n{_table(big)}\n")
        print(text)
        (docs / f"vorticity_results_{n}.md").write_text(text)
        sys.exit(0)
    main = run(n=n, n_frames=nf, seed=2006, keep_maps=True)
    _figures(main, docs)
    check = run(n=n, n_frames=17, seed=4242, forcing=1.0, methods=("horn-schunck",))
    ms = must_show(check)
    text = (f"# Vorticity-transport study: generated tables\n\n"
            f"Written by `studies/vorticity_sequence.py`; see vorticity.md.\n\n"
            f"## Main sequence\n\n{main['sequence']}\n\n{_table(main)}\n\n"
            f"## Check sequence (new seed, band forcing)\n\n{check['sequence']}\n\n"
            f"{_table(check)}\n\nmust-show figures: {ms}\n")
    print(text)
    (docs / "vorticity_results.md").write_text(text)
