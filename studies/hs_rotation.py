"""Horn–Schunck on the thesis' simple rotation: back-warp (case A) and brightness (case B).

Problem
-------
Thesis §4.1.4, Figs. 4.8–4.10.  Case A: solid-body rotation, 257 × 257
particle image, linear field ``u = −rate·(y − 128)``, ``v = rate·(x − 128)``
used as the displacement, max 14.14 px at the corners, no out-of-plane
motion (:meth:`femflow.flows.Rotation.thesis_case_a`).  The symmetric data
term estimates the field at the trajectory midpoints; reporting it on the
frame-1 grid without moving it (assuming ``u(x − u/2) = u(x)``) costs a
mean error of 0.2795 px, the back-warp (§4.1.2) brings it to 0.0146 px
(H&S R+S).  Case B: the same pair with a Gaussian brightness patch added to
frame 2: H&S RMS 0.254 px, H&S+B 0.017 px, and b reproduces the patch.

Set-up (ours): particles as the VSJ standard images (4000 per 256², d = 5
± 1.4 px, :func:`femflow.imaging.synthetic.make_pair`), no noise, no clipping; case B
patch amplitude 0.5 (in units of the particle peak intensity), σ = 40 px,
centred at (x, y) = (170, 90) so that it sits where the flow moves (a
patch at the rotation centre would be motion-free).  Errors are taken over
the image minus an 8-px border (where particles leave the frame).  The
"without back-warp" column is the midpoint field of the *same* estimate
(``backwarp=False``), the "with" column that field moved by
:func:`femflow.estimators.coarse_to_fine.backwarp_midpoint` (what
``backwarp=True`` does).

The true b in the estimator's units is the patch divided by the joint gray
scale of the frames (``ff.estimate`` maps both frames to [0, 1]); b lives on
the midpoint grid, the patch is smooth, so it is compared pixel by pixel.

``python studies/hs_rotation.py`` writes its section of docs/horn_schunck.md
and the figures docs/figures/hs_rotation_b.png.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.estimators.coarse_to_fine import backwarp_midpoint
from femflow.estimators.horn_schunck import THESIS_HS
from femflow.imaging.synthetic import make_pair

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hs_common import DOCS, LAMBDA, MU, border_mask, errors, write_section  # noqa: E402

MARK = "hs_rotation"
THESIS = {"no_backwarp": 0.2795, "backwarp": 0.0146, "rms_hs": 0.254, "rms_hsb": 0.017}


def rotation_pair(size: int = 257, *, seed: int = 0, illumination: dict | None = None):
    """The case-A pair (size² image; rate scaled so the corners move 14.14 px)."""
    c = (size - 1) / 2.0
    flow = ff.flows.Rotation(center=(c, c), rate=10.0 / c, linear=True)
    n = int(round(4000 * size * size / 256 ** 2))
    pair = make_pair((size, size), flow, n_particles=n, diameter=5.0, diameter_std=1.4,
                     illumination=illumination, clip=False, seed=seed)
    return pair, flow


def run(*, size: int = 257, seed: int = 0, scale_space: int = 5, border: int = 8,
        amplitude: float = 0.5, sigma: float | None = 40.0, center=None) -> dict:
    """Case A (back-warp) and case B (brightness) errors.

    Parameters
    ----------
    size : int
        Image side (thesis 257).
    seed : int
        Particle seed.
    scale_space : int
        Scale-space steps (R+S).
    border : int
        Pixels excluded at each edge.
    amplitude, sigma, center
        Case-B patch (``center`` (x, y) default (0.66, 0.35)·size).

    Returns
    -------
    dict
        ``case_a``: errors without/with back-warp; ``case_b``: errors of H&S
        and H&S+B, b recovery (correlation, RMS in estimator units and in
        image units) and the fields for figures.
    """
    pair, _ = rotation_pair(size, seed=seed)
    sel = border_mask((size, size), border)
    # the thesis' raw gray values (femflow's default normalisation: docs/robustness.md)
    opts = dict(smoothness=LAMBDA, scale_space=scale_space, normalise=None,
                noise_weight=False, robust_data=None, warps=1,
                **THESIS_HS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mid = ff.estimate(pair.im1, pair.im2, method="horn-schunck", backwarp=False, **opts)
    ub, vb = backwarp_midpoint(mid.u, mid.v)
    case_a = {"no_backwarp": errors(mid.u, mid.v, pair.u, pair.v, sel),
              "backwarp": errors(ub, vb, pair.u, pair.v, sel)}

    if center is None:
        center = (0.66 * (size - 1), 0.35 * (size - 1))
    illum = dict(amplitude=amplitude, center=center, sigma=sigma)
    pb, _ = rotation_pair(size, seed=seed, illumination=illum)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        f0 = ff.estimate(pb.im1, pb.im2, method="horn-schunck", **opts)
        f1 = ff.estimate(pb.im1, pb.im2, method="horn-schunck", brightness=MU, **opts)
    lo = min(pb.im1.min(), pb.im2.min())
    span = max(pb.im1.max(), pb.im2.max()) - lo
    patch = ff.imaging.synthetic.gaussian_patch((size, size), **illum) / span
    b = f1.fields["brightness"]
    r = float(np.corrcoef(b[sel], patch[sel])[0, 1])
    case_b = {"hs": errors(f0.u, f0.v, pb.u, pb.v, sel),
              "hsb": errors(f1.u, f1.v, pb.u, pb.v, sel),
              "b_corr": r,
              "b_rms": float(np.sqrt(np.mean((b - patch)[sel] ** 2))),
              "b_peak": float(patch.max()), "b_peak_est": float(b[sel].max()),
              "fields": dict(b=b, patch=patch, u0=f0.u, v0=f0.v, u1=f1.u, v1=f1.v,
                             ut=pb.u, vt=pb.v)}
    return {"case_a": case_a, "case_b": case_b,
            "settings": dict(size=size, seed=seed, scale_space=scale_space, border=border,
                             amplitude=amplitude, sigma=sigma, center=tuple(center))}


def to_markdown(res: dict) -> str:
    a, b, s = res["case_a"], res["case_b"], res["settings"]
    out = [f"{s['size']}² particle pair (4000 per 256², d = 5 ± 1.4 px), H&S R+S "
           f"(λ = 5·10⁻³, scale_space = {s['scale_space']}), errors over the image minus a "
           f"{s['border']}-px border.", "",
           "Case A (rotation, max 14.14 px):", "",
           "| | mean endpoint (px) | RMS (px) | angular (°) | thesis mean (px) |",
           "|---|---|---|---|---|"]
    for k, label in (("no_backwarp", "midpoint field on frame-1 grid (no back-warp)"),
                     ("backwarp", "back-warped (§4.1.2)")):
        e = a[k]
        out.append(f"| {label} | {e['endpoint_mean']:.4f} | {e['rms']:.4f} | "
                   f"{e['angular_mean']:.3f} | {THESIS[k]} |")
    ratio = a["no_backwarp"]["endpoint_mean"] / a["backwarp"]["endpoint_mean"]
    gain = THESIS["no_backwarp"] / THESIS["backwarp"]
    out += ["", f"Back-warp gain: {ratio:.1f}× (thesis {gain:.1f}×).",
            "", f"Case B (+ Gaussian patch on frame 2: amplitude {s['amplitude']} of the particle "
            f"peak, σ = {s['sigma']} px, centre (x, y) = ({s['center'][0]:.0f}, "
            f"{s['center'][1]:.0f})):", "",
            "| | RMS (px) | mean endpoint (px) | thesis RMS (px) |", "|---|---|---|---|",
            f"| H&S R+S | {b['hs']['rms']:.4f} | {b['hs']['endpoint_mean']:.4f} | "
            f"{THESIS['rms_hs']} |",
            f"| H&S R+S+B (μ = 10) | {b['hsb']['rms']:.4f} | {b['hsb']['endpoint_mean']:.4f} | "
            f"{THESIS['rms_hsb']} |", "",
            f"Recovered b vs the true patch (estimator gray units): correlation "
            f"{b['b_corr']:.3f}, RMS {b['b_rms']:.4f} (patch peak {b['b_peak']:.3f}, "
            f"b max {b['b_peak_est']:.3f}). Figure: `figures/hs_rotation_b.png`.", ""]
    return "\n".join(out) + "\n"


def figures(res: dict, folder: Path) -> Path:
    """True patch, recovered b and the H&S / H&S+B error maps of case B."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = res["case_b"]["fields"]
    e0 = np.hypot(f["u0"] - f["ut"], f["v0"] - f["vt"])
    e1 = np.hypot(f["u1"] - f["ut"], f["v1"] - f["vt"])
    fig, ax = plt.subplots(1, 4, figsize=(14, 3.6))
    vmax = float(f["patch"].max())
    for a, img, title, kw in ((ax[0], f["patch"], "true patch", dict(vmin=0, vmax=vmax)),
                              (ax[1], f["b"], "recovered b", dict(vmin=0, vmax=vmax)),
                              (ax[2], e0, "|Δu| H&S (px)", dict(vmin=0, vmax=e0.max())),
                              (ax[3], e1, "|Δu| H&S+B (px)", dict(vmin=0, vmax=e0.max()))):
        im = a.imshow(img, cmap="viridis", **kw)
        a.set_title(title)
        a.axis("off")
        fig.colorbar(im, ax=a, shrink=0.8)
    fig.tight_layout()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "hs_rotation_b.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


if __name__ == "__main__":
    result = run()
    figures(result, DOCS.parent / "figures")
    text = to_markdown(result)
    write_section(DOCS, MARK, text)
    print(text)
