"""Horn–Schunck with and without the brightness term on a synthetic "combustion" pair.

Problem
-------
Thesis §4.1.4, Figs. 4.13 and 4.17: a particle-free gray-value structure
(a combustion-like passive scalar) moved by a sinusoidal field of max
2 px/frame, with a local illumination change between the frames.  Without
the brightness term the estimate is badly wrong (absolute L1 error 0.585
px, H&S R+S); with it (H&S R+S+B, μ = 10) 0.083 px.

Set-up (ours; the thesis' texture and patch are not given): a smooth random
texture of correlation length 4 px, 256² (:func:`femflow.imaging.synthetic.scalar_texture_pair`,
frame 2 exactly advected, no interpolation), the cellular field
:class:`femflow.flows.Sinusoidal` (amplitude 2 px, wavelength 128 px) used as
the displacement, and a Gaussian brightness patch added to frame 2
(amplitude 0.3 of the frame-1 gray range, σ = 40 px, centred at (x, y) =
(150, 110)), 1 % noise.  L1 = mean |Δu| over the image minus an 8-px
border.

``python studies/hs_combustion.py`` writes its section of docs/horn_schunck.md.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import femflow as ff
from femflow.estimators.horn_schunck import THESIS_HS
from femflow.imaging.synthetic import scalar_texture_pair

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hs_common import DOCS, LAMBDA, MU, border_mask, errors, write_section  # noqa: E402

MARK = "hs_combustion"
THESIS = {"H&S R+S": 0.585, "H&S R+S+B": 0.083}


def combustion_pair(size: int = 256, *, amplitude: float = 0.3, sigma: float = 40.0,
                    center=None, noise: float = 1.0, seed: int = 0):
    """The texture pair, the flow and the patch parameters."""
    flow = ff.flows.Sinusoidal(amplitude=2.0, wavelength=size / 2.0, linear=True)
    if center is None:
        center = (150.0 * size / 256, 110.0 * size / 256)
    illum = dict(amplitude=amplitude, center=center, sigma=sigma * size / 256)
    pair = scalar_texture_pair((size, size), flow, correlation_length=4.0, illumination=illum,
                               noise=noise, seed=seed)
    return pair, flow, illum


def run(*, size: int = 256, seed: int = 0, scale_space: int = 9, amplitude: float = 0.3,
        border: int = 8) -> dict:
    """L1 error of H&S R+S and H&S R+S+B (and without the patch, as a control).

    Returns
    -------
    dict
        ``{"patch": {variant: errors}, "no_patch": {variant: errors}, "settings"}``.
    """
    out = {"settings": dict(size=size, seed=seed, scale_space=scale_space,
                            amplitude=amplitude, border=border)}
    runs = {"H&S R+S": {}, "H&S R+S+B": dict(brightness=MU)}
    for key, amp in (("patch", amplitude), ("no_patch", 0.0)):
        pair, _, illum = combustion_pair(size, amplitude=amp, seed=seed)
        sel = border_mask(pair.im1.shape, border)
        out[key] = {}
        for name, extra in runs.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                # the thesis' raw gray values (femflow's default normalisation already
                # removes this patch: docs/robustness.md)
                f = ff.estimate(pair.im1, pair.im2, method="horn-schunck", smoothness=LAMBDA,
                                scale_space=scale_space, normalise=None,
                                noise_weight=False, robust_data=None, warps=1,
                                **THESIS_HS,
                                **extra)
            out[key][name] = errors(f.u, f.v, pair.u, pair.v, sel)
        out["settings"]["illumination"] = illum if amp else out["settings"].get("illumination")
    return out


def to_markdown(res: dict) -> str:
    s = res["settings"]
    il = s["illumination"]
    out = [f"Texture pair {s['size']}², Sinusoidal ±2 px (wavelength {s['size'] // 2} px), "
           f"brightness patch amplitude {il['amplitude']} (frame-1 gray range 1), σ = "
           f"{il['sigma']:.0f} px, centre ({il['center'][0]:.0f}, {il['center'][1]:.0f}); "
           f"scale_space = {s['scale_space']}, {s['border']}-px border excluded.", "",
           "| | L1 with patch (px) | RMS with patch (px) | L1 without patch (px) "
           "| thesis L1 (px) |",
           "|---|---|---|---|---|"]
    for name in ("H&S R+S", "H&S R+S+B"):
        p, n = res["patch"][name], res["no_patch"][name]
        out.append(f"| {name} | {p['endpoint_mean']:.4f} | {p['rms']:.4f} | "
                   f"{n['endpoint_mean']:.4f} | {THESIS[name]} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    result = run()
    text = to_markdown(result)
    write_section(DOCS, MARK, text)
    print(text)
