"""Horn–Schunck R+S(+B) on eight VSJ-like standard pairs (thesis Table 4.1, Fig. 4.15).

Problem
-------
Thesis §4.1.4: the VSJ standard images 01–08 (256², Table 4.1) vary one
parameter at a time around case 01 (mean displacement 7.4 px, max 15 px,
4000 particles, d = 5 ± 1.4 px, out-of-plane velocity 0.017): mean
displacement 22 / 2.5 px (02, 03), 10000 / 1000 particles (04, 05), equal
diameters (06), d = 10 ± 4 px (07), out-of-plane 0.17 (08).  H&S R+S+B
(λ = 5·10⁻³, μ = 10) reaches relative L1 errors of a few per cent; the error
depends most on the particle density (thesis Fig. 4.15, 4.16).

The VSJ jet field is not distributed, so a jet-like field of our choice
stands in: a self-similar planar jet issuing from the left edge along the
image centre line, stream function

    ψ(x, y) = U₀ √(b₀ b(x)) tanh(η),   η = (y − c)/b(x),   b(x) = b₀ + s x,

with b₀ = 48 px, s = 0.25, giving ``u = ∂ψ/∂y = U₀ √(b₀/b) sech²η`` and
``v = −∂ψ/∂x = U₀ s √(b₀/b) (η sech²η − tanh(η)/2)`` — divergence-free,
spreading and decaying downstream with entrainment from the sides, like the
VSJ jet.  U₀ is scaled so that the mean displacement over the image equals
the case's (max/mean ≈ 2.3; VSJ: 2.0).  The field is used as the
displacement (as the VSJ images, which scale a velocity field to a mean
image velocity).  Particles: :func:`femflow.imaging.synthetic.make_pair`
with the table's count, diameter ± std, a Gaussian light sheet of 10 px
(e⁻² thickness) and out-of-plane displacement = table value × 10 px per
frame, 1 % noise.  Error: relative L1 (mean |Δu| / mean |u|) over the image
minus an 8-px border.

``python studies/hs_vsj_like.py`` writes its section of docs/horn_schunck.md.
"""

from __future__ import annotations

import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.estimators.horn_schunck import THESIS_HS
from femflow.imaging.synthetic import make_pair

sys.path.insert(0, str(Path(__file__).resolve().parent))
from correlation_openpiv import VSJ_CASES  # noqa: E402
from hs_common import DOCS, LAMBDA, MU, border_mask, errors, write_section  # noqa: E402

MARK = "hs_vsj_like"


@dataclass(frozen=True)
class PlanarJet:
    """Self-similar planar jet (see module docstring); ``displacement(x, y) -> (u, v)``."""

    u0: float = 1.0
    b0: float = 48.0
    spread: float = 0.25
    center: float = 127.5

    def displacement(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        b = self.b0 + self.spread * np.maximum(x, 0.0)
        eta = (y - self.center) / b
        amp = self.u0 * np.sqrt(self.b0 / b)
        sech2 = 1.0 / np.cosh(eta) ** 2
        return amp * sech2, amp * self.spread * (eta * sech2 - 0.5 * np.tanh(eta))

    def field(self, shape):
        yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
        return self.displacement(xx, yy)


def jet_for(mean: float, size: int = 256) -> PlanarJet:
    """The jet scaled to a mean displacement ``mean`` (px) over a size² image."""
    probe = PlanarJet(center=(size - 1) / 2.0)
    u, v = probe.field((size, size))
    k = mean / float(np.hypot(u, v).mean())
    return PlanarJet(u0=k, center=(size - 1) / 2.0)


def vsj_like_jet_pair(case: str, *, size: int = 256, seed: int = 0):
    """Synthetic pair with Table 4.1 parameters of ``case`` on the planar jet."""
    p = VSJ_CASES[case]
    flow = jet_for(p["mean"], size)
    n = int(round(p["n"] * size * size / 256 ** 2))
    pair = make_pair((size, size), flow.displacement, n_particles=n, diameter=p["d"],
                     diameter_std=p["sd"], sheet_thickness=10.0, out_of_plane=10.0 * p["oop"],
                     noise=1.0, seed=seed)
    return pair, flow


def run(*, cases: tuple = tuple(VSJ_CASES), size: int = 256, seed: int = 0,
        scale_space: int = 9, border: int = 8, with_rs: bool = True) -> dict:
    """Relative L1 error of H&S R+S+B (and R+S) for each VSJ-like case.

    Parameters
    ----------
    cases : tuple of str
        "01" … "08".
    size, seed : int
        Image side and particle seed.
    scale_space : int
        Scale-space steps (thesis 9).
    border : int
        Pixels excluded at each edge.
    with_rs : bool
        Also run R+S (no brightness term).

    Returns
    -------
    dict
        case -> {"params": Table 4.1 row, "max": max displacement,
        "H&S R+S+B": errors, "H&S R+S": errors}.
    """
    out = {}
    for case in cases:
        pair, _ = vsj_like_jet_pair(case, size=size, seed=seed)
        sp = np.hypot(pair.u, pair.v)
        md = float(1.1 * sp.max())
        sel = border_mask(pair.im1.shape, border)
        row = {"params": dict(VSJ_CASES[case]), "max": float(sp.max()),
               "mean": float(sp.mean())}
        runs = {"H&S R+S+B": dict(brightness=MU)}
        if with_rs:
            runs["H&S R+S"] = {}
        for name, extra in runs.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                f = ff.estimate(pair.im1, pair.im2, method="horn-schunck", smoothness=LAMBDA,
                                scale_space=scale_space, max_displacement=md,
                                noise_weight=False, robust_data=None, warps=1,
                                **THESIS_HS,
                                **extra)
            row[name] = errors(f.u, f.v, pair.u, pair.v, sel)
        out[case] = row
    return {"cases": out, "settings": dict(size=size, seed=seed, scale_space=scale_space,
                                           border=border)}


def to_markdown(res: dict) -> str:
    s = res["settings"]
    rows = res["cases"]
    cols = [c for c in ("H&S R+S+B", "H&S R+S") if any(c in r for r in rows.values())]
    out = [f"Planar-jet stand-in for the VSJ field ({s['size']}², Table 4.1 particle "
           f"parameters, scale_space = {s['scale_space']}, max_displacement = 1.1 × the case's "
           f"max), relative L1 error (mean |Δu| / mean |u|, {s['border']}-px border excluded). "
           "Thesis (real VSJ images, Fig. 4.15): R+S+B between 0.40 % (04, densest) and a "
           "larger value for 05 (sparsest) on pairs 01 and 04–07 (the upper figure is lost in "
           "the OCR); R+S+B slightly better than R+S on every pair.", "",
           "| case | mean / max (px) | particles | d ± σ (px) | out-of-plane | "
           + " | ".join(f"{c} rel. L1 (%)" for c in cols) + " | R+S+B endpoint (px) |",
           "|---|---|---|---|---|" + "---|" * len(cols) + "---|"]
    for case, r in rows.items():
        p = r["params"]
        out.append(f"| {case} | {r['mean']:.1f} / {r['max']:.1f} | {p['n']} | "
                   f"{p['d']:.0f} ± {p['sd']:.1f} | {p['oop']} | "
                   + " | ".join(f"{100 * r[c]['relative_l1']:.2f}" for c in cols)
                   + f" | {r['H&S R+S+B']['endpoint_mean']:.3f} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    result = run()
    text = to_markdown(result)
    write_section(DOCS, MARK, text)
    print(text)
