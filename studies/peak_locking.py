"""Peak locking of cross-correlation PIV, per sub-pixel peak fit (thesis §2.2.1).

Problem
-------
Correlation PIV measures the integer peak of the correlation map and a
three-point sub-pixel fit around it.  With small particle images
(d ≲ 2–3 px) the fits are biased towards integer displacements — *peak
locking* (METHODS.md §2 "known limits"), the weakness the variational
methods of the thesis avoid (their displacement is a continuous unknown).

1. Synthetic pair with uniformly distributed sub-pixel shifts: a linear
   ramp ``u = 2 + x/W``, ``v = 2 + y/H`` (gradient 1/W px/px, so each
   window sees a nearly uniform shift and the fractional parts over the
   grid are uniform on [0, 1)).  Single pass, 32-px windows, 50 % overlap,
   no validation, and the same with a second pass at an integer window
   offset (no loss-of-pairs bias, so the locking shows alone); histogram of
   the fractional part of the measured
   displacements (10 bins; uniform = no locking), peak-locking coefficient
   ``C = 1 − min(bin)/max(bin)`` (Christensen 2004; 0 = none), bias and RMS
   error per fit, for d = 2 px and d = 3 px particles.  The same with
   64→32→16 multi-pass deformation, which removes most of the locking.
2. Real uniform-shift series ($FEMFLOW_DATA/uniform-shift, 33 pairs, shift
   3.0–4.0 px in 1/32-px steps in both x and y): mean error per shift and
   bias/RMS over the series for the three fits (single pass, 32-px
   windows), and femflow's Horn–Schunck (``method="horn-schunck"``,
   default options, every 4th shift) as the variational reference.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

import femflow as ff

MARK = "peak_locking"
FITS = ("gaussian", "parabolic", "centroid")


class _Ramp:
    """u = u0 + x/W, v = v0 + y/H (px/frame)."""

    def __init__(self, shape, u0=2.0, v0=2.0):
        self.h, self.w = shape
        self.u0, self.v0 = u0, v0

    def displacement(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        return self.u0 + x / self.w, self.v0 + y / self.h


def _histogram(values, bins=10):
    frac = np.mod(values, 1.0)
    counts, _ = np.histogram(frac, bins=bins, range=(0.0, 1.0))
    return counts


def _locking_coefficient(counts) -> float:
    return float(1.0 - counts.min() / max(counts.max(), 1))


def synthetic(*, size: int = 512, diameters=(2.0, 3.0), seed: int = 0,
              multipass: bool = True) -> dict:
    """Part 1: ramp pair, per diameter and per fit.

    Returns
    -------
    dict
        ``{(d, mode): {fit: dict(hist, C, bias, rms)}}`` with ``mode`` in
        {"single 32", "offset 32-32" (second pass with the integer window
        offset: no loss-of-pairs bias, pure peak locking), "multi 64-32-16"
        (deformation)}; hist = counts of the fractional part
        of u and v together (10 bins).
    """
    from femflow.imaging.synthetic import make_pair

    out = {}
    for d in diameters:
        flow = _Ramp((size, size))
        pair = make_pair((size, size), flow, ppp=0.04, diameter=d, noise=1.0, seed=seed)
        modes = {"single 32": dict(window_sizes=(32,)),
                 "offset 32-32": dict(window_sizes=(32, 32), deformation=False)}
        if multipass:
            modes["multi 64-32-16"] = dict(window_sizes=(64, 32, 16))
        for mode, kw in modes.items():
            row = {}
            for fit in FITS:
                f = ff.estimate(pair.im1, pair.im2, method="cross-correlation", peak_fit=fit,
                                validation=False, **kw)
                vec = f.info["vectors"]
                x, y = vec["x"], vec["y"]
                if vec["time_reference"] == "midpoint":  # truth of the trajectory midpoint
                    ut, vt = flow.displacement(x, y)
                    for _ in range(10):
                        ut, vt = flow.displacement(x - 0.5 * ut, y - 0.5 * vt)
                else:
                    ut, vt = flow.displacement(x, y)
                err = np.concatenate([(vec["u"] - ut).ravel(), (vec["v"] - vt).ravel()])
                counts = _histogram(np.concatenate([vec["u"].ravel(), vec["v"].ravel()]))
                row[fit] = dict(hist=counts.tolist(), C=_locking_coefficient(counts),
                                bias=float(err.mean()), rms=float(np.sqrt(np.mean(err**2))),
                                n=int(err.size))
            out[(d, mode)] = row
    return out


def uniform_series(*, shifts=range(96, 129), window: int = 32, horn_schunck: bool = True,
                   hs_shifts=range(96, 129, 4), hs_options: dict | None = None) -> dict:
    """Part 2: the real uniform-shift series.

    H&S (about a minute per 256² pair) runs on ``hs_shifts`` only (every
    4th shift, 1/8 px apart, by default); its summary is over those.

    Returns
    -------
    dict
        ``per_shift``: {n: {column: mean error (u and v) px}}, ``summary``:
        {column: dict(bias, rms)}, ``columns``.
    """
    columns = [f"CC {fit}" for fit in FITS]
    per_shift: dict = {}
    errors: dict = {}
    hs_note = None
    for n in shifts:
        pair = ff.datasets.uniform_shift(int(n))
        s = n / 32.0
        row = {}
        for fit in FITS:
            f = ff.estimate(pair.im1, pair.im2, method="cross-correlation", peak_fit=fit,
                            window_sizes=(window,))
            vec = f.info["vectors"]
            e = np.concatenate([(vec["u"] - s).ravel(), (vec["v"] - s).ravel()])
            row[f"CC {fit}"] = float(e.mean())
            errors.setdefault(f"CC {fit}", []).append(e)
        if horn_schunck and hs_note is None and n in hs_shifts:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    f = ff.estimate(pair.im1, pair.im2, method="horn-schunck",
                                    **(hs_options or {}))
            except ValueError as exc:  # method not in this build
                hs_note = str(exc)
            else:
                m = np.zeros(pair.im1.shape, bool)
                m[16:-16, 16:-16] = True  # interior: the dense method also fills the borders
                e = np.concatenate([(f.u - s)[m], (f.v - s)[m]])
                row["H&S"] = float(e.mean())
                errors.setdefault("H&S", []).append(e)
        per_shift[int(n)] = row
    if "H&S" in errors:
        columns.append("H&S")
    summary = {}
    for col, es in errors.items():
        e = np.concatenate(es)
        per = np.array([per_shift[n][col] for n in per_shift if col in per_shift[n]])
        summary[col] = dict(bias=float(e.mean()), rms=float(np.sqrt(np.mean(e**2))),
                            max_abs_shift_bias=float(np.abs(per).max()))
    return dict(per_shift=per_shift, summary=summary, columns=columns, hs_note=hs_note)


def run(*, size: int = 512, diameters=(2.0, 3.0), real: bool = True, shifts=range(96, 129),
        horn_schunck: bool = True, multipass: bool = True) -> dict:
    """Both parts; the real series is skipped (with the reason) when $FEMFLOW_DATA is unset."""
    out = {"synthetic": synthetic(size=size, diameters=diameters, multipass=multipass)}
    if real:
        try:
            ff.datasets.data_root()
        except Exception as exc:  # noqa: BLE001 - report why the data part is skipped
            out["real_skipped"] = str(exc)
        else:
            out["real"] = uniform_series(shifts=shifts, horn_schunck=horn_schunck)
    return out


def to_markdown(res: dict) -> str:
    lines = ["### Peak locking: synthetic ramp pair (fractional parts uniform on [0, 1))", "",
             "Histogram of the fractional part of the measured u and v (10 bins, "
             "0.0–0.1 … 0.9–1.0; a uniform histogram = no locking), peak-locking coefficient "
             "C = 1 − min/max, bias and RMS error (px).", "",
             "| d px | passes | fit | histogram | C | bias px | RMS px |",
             "|---|---|---|---|---|---|---|"]
    for (d, mode), row in res["synthetic"].items():
        for fit, r in row.items():
            hist = " ".join(str(c) for c in r["hist"])
            lines.append(f"| {d:g} | {mode} | {fit} | {hist} | {r['C']:.2f} | "
                         f"{r['bias']:+.4f} | {r['rms']:.4f} |")
    if "real" in res:
        rr = res["real"]
        cols = rr["columns"]
        lines += ["", "### Real uniform-shift series ($FEMFLOW_DATA/uniform-shift), "
                  "single pass 32 px", "",
                  "Mean error (measured − true, u and v together) per shift, px:", "",
                  "| shift px | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for n, row in rr["per_shift"].items():
            lines.append(f"| {n / 32:.4f} | " + " | ".join(
                f"{row[c]:+.4f}" if c in row else "—" for c in cols) + " |")
        lines += ["", "| over the series | " + " | ".join(cols) + " |",
                  "|---" * (len(cols) + 1) + "|"]
        for key, label in (("bias", "bias px"), ("rms", "RMS px"),
                           ("max_abs_shift_bias", "largest mean error of one shift, px")):
            lines.append(f"| {label} | " + " | ".join(
                f"{rr['summary'][c][key]:.4f}" for c in cols) + " |")
        if rr["hs_note"]:
            lines += ["", f"H&S column missing: {rr['hs_note']}"]
    elif "real_skipped" in res:
        lines += ["", f"Real series skipped: {res['real_skipped']}"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import correlation_openpiv  # the shared markdown-section writer

    result = run()
    doc = Path(__file__).resolve().parents[1] / "docs" / "correlation.md"
    correlation_openpiv.write_section(doc, MARK, to_markdown(result))
    print(to_markdown(result))
