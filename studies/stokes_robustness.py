"""Optical Stokes Flow under image noise and with out-of-plane motion (thesis Fig. 5.21, §5.3.1).

Problem 1, *noise* (thesis Fig. 5.21: "RMS grows only moderately with white noise up
to 50 % variance"): the Poiseuille pair of :mod:`stokes_analytic` (``scale`` of the
thesis size) with additive Gaussian noise of 0–50 % of the particle peak gray value
(std, independent per frame).  RMS endpoint error over the image of default H&S and
default Stokes.

Problem 2, *out-of-plane motion* (thesis: separation bubble, CC 0.0331 px vs relaxed
Stokes 0.0240 px; that flow is not available here): the in-plane projection of a 3-D
flow is not divergence-free.  The pair is a cellular flow with a solenoidal part
(amplitude ``a``) and a potential part (amplitude ``b``, divergence
``−2bk cos kx cos ky``), wavelength 64 px, in a Gaussian light sheet 8 px thick with a
2 px out-of-plane shift (particles fade in and out).  Mean endpoint error over the
interior (8 px border) of cross-correlation, H&S, incompressible Stokes and the relaxed
model ``∇·u = −d`` with ``β/2 ∫ d²`` for two β.

Problem 3, *large displacements and what "incompressible" means for a displacement*:
two Lamb–Oseen vortices plus a drift (the robustness study's ``vortex_drift``, max
16 px on 256²).  Once with the common synthetic-PIV shortcut "displacement = velocity
field at the frame-1 pixel" (the map x → x + v(x) is *not* area-preserving:
det(I + ∇v) = 1 + det ∇v ≠ 1 in the vortex cores), once with displacements integrated
along the trajectories of the same velocity field (RK4, 32 steps; an area-preserving
map).  In 2-D the map is area-preserving exactly when the *midpoint* field of the
symmetric data term — the field Optical Stokes Flow constrains — is divergence-free, so
the incompressible model is exact for the second pair and wrong for the first.

``python studies/stokes_robustness.py`` writes the three tables into docs/stokes.md.
"""

from __future__ import annotations

import math
import sys
import warnings
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.flows.analytic import AnalyticFlow

DOCS = Path(__file__).resolve().parents[1] / "docs" / "stokes.md"


class DivergentCells(AnalyticFlow):
    """``u = a sin kx cos ky − b sin kx cos ky``-type cells: solenoidal amplitude ``a``,
    potential amplitude ``b`` (``φ = (b/k) cos kx cos ky``, ``u_pot = ∇φ``)."""

    def __init__(self, a: float = 1.5, b: float = 0.5, wavelength: float = 64.0):
        self.a, self.b, self.k = float(a), float(b), 2 * math.pi / wavelength

    def velocity(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        k, a, b = self.k, self.a, self.b
        s = np.sin(k * x) * np.cos(k * y), -np.cos(k * x) * np.sin(k * y)
        p = -np.sin(k * x) * np.cos(k * y), -np.cos(k * x) * np.sin(k * y)
        return a * s[0] + b * p[0], a * s[1] + b * p[1]


def _rms(est, pair, sel=np.s_[:, :]):
    return float(np.sqrt(np.mean(((est.u - pair.u) ** 2 + (est.v - pair.v) ** 2)[sel])))


def noise_study(*, scale: float = 0.5, seed: int = 303, levels=(0.0, 10.0, 25.0, 50.0)) -> list:
    n = int(round(257 * scale)) | 1
    flow = ff.flows.Poiseuille(height=float(n), dpdx=-1e-3 * (257.0 / n) ** 2)
    rows = []
    for noise in levels:
        pair = ff.imaging.synthetic.make_pair((n, n), flow, n_particles=int(10000 * (n / 257) ** 2),
                                              diameter=3.0, diameter_std=1.0, noise=noise,
                                              seed=seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            hs = ff.estimate(pair.im1, pair.im2, method="horn-schunck")
            st = ff.estimate(pair.im1, pair.im2, method="stokes")
        rows.append({"noise": noise, "shape": (n, n), "hs": _rms(hs, pair),
                     "stokes": _rms(st, pair)})
    return rows


def out_of_plane_study(*, n: int = 128, seed: int = 404, betas=(1e-2, 1e-1)) -> dict:
    flow = DivergentCells()
    pair = ff.imaging.synthetic.make_pair((n, n), flow, ppp=0.06, diameter=3.0,
                                          sheet_thickness=8.0, out_of_plane=2.0, noise=2.0,
                                          seed=seed)
    inner = (slice(8, -8), slice(8, -8))
    runs = {"cross-correlation": ("cross-correlation", {}), "horn-schunck": ("horn-schunck", {}),
            "stokes": ("stokes", {})}
    for b in betas:
        runs[f"stokes β={b:g}"] = ("stokes", {"divergence_penalty": b})
    out = {"n": n, "seed": seed, "rows": {}}
    for name, (m, opts) in runs.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            est = ff.estimate(pair.im1, pair.im2, method=m, **opts)
        out["rows"][name] = float(np.hypot(est.u - pair.u, est.v - pair.v)[inner].mean())
    return out


def large_displacement_study(*, n: int = 256, d: float = 16.0, seed: int = 1005,
                             beta: float = 1e-2) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from robustness import interior, vortex_drift

    field = vortex_drift(n, d)

    class Trajectories(AnalyticFlow):
        substeps = 32

        def velocity(self, x, y):
            return field(x, y)

    sel = interior((n, n), 8 + int(d))
    out = {"n": n, "d": d, "rows": {}}
    for truth, disp in (("velocity as displacement", field),
                        ("trajectory-integrated", Trajectories())):
        pair = ff.imaging.synthetic.make_pair((n, n), disp, ppp=0.05, diameter=3.0,
                                              diameter_std=0.5, noise=2.0, seed=seed)
        row = {}
        for name, opts in (("horn-schunck", dict(method="horn-schunck")),
                           ("stokes", dict(method="stokes")),
                           (f"stokes β={beta:g}", dict(method="stokes",
                                                        divergence_penalty=beta))):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                est = ff.estimate(pair.im1, pair.im2, **opts)
            row[name] = float(np.hypot(est.u - pair.u, est.v - pair.v)[sel].mean())
        out["rows"][truth] = row
    return out


def _large_table(res) -> str:
    names = list(next(iter(res["rows"].values())))
    lines = ["| truth | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for truth, row in res["rows"].items():
        lines.append(f"| {truth} | " + " | ".join(f"{row[k]:.4f}" for k in names) + " |")
    return "\n".join(lines) + "\n"


def _noise_table(rows) -> str:
    lines = ["| noise (% of peak, std) | H&S RMS (px) | Stokes RMS (px) | Stokes / H&S |",
             "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['noise']:g} | {r['hs']:.4f} | {r['stokes']:.4f} | "
                     f"{r['stokes'] / r['hs']:.2f} |")
    return "\n".join(lines) + "\n"


def _oop_table(res) -> str:
    lines = ["| method | mean EPE (px) |", "|---|---|"]
    for k, v in res["rows"].items():
        lines.append(f"| {k} | {v:.4f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from correlation_openpiv import write_section

    rows = noise_study()
    print(_noise_table(rows))
    write_section(DOCS, "noise", _noise_table(rows))
    res = out_of_plane_study()
    print(_oop_table(res))
    write_section(DOCS, "outofplane", _oop_table(res))
    res = large_displacement_study()
    print(_large_table(res))
    write_section(DOCS, "largedisp", _large_table(res))
