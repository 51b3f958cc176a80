"""Sensitivity of Horn–Schunck R+S to the smoothness weight λ (thesis §4.1.4, Fig. 4.16).

Problem
-------
The thesis sets λ = 5·10⁻³ (gray values in [0, 1]) "experimentally" and
shows that, up to a point, changing λ does not deteriorate the results
distinctly (Fig. 4.16: relative L1 error of the VSJ pairs 01, 05, 06 versus
λ on a logarithmic axis).  Here the mean endpoint error of H&S R+S versus
λ ∈ [10⁻⁴, 10⁻¹] on

* the rotation case A (257², :func:`hs_rotation.rotation_pair`, back-warped
  field, 8-px border excluded), and
* the Quénot "perfect" pair (frames 1 → 2, cylinders masked, midpoint
  field — see docs/horn_schunck.md for why), if $FEMFLOW_DATA is set.

scale_space = 5 here (on the Quénot pair 5 and 9 steps give the same error
to 10⁻⁴ px).

``python studies/hs_lambda.py`` writes its section of docs/horn_schunck.md
and docs/figures/hs_lambda.png.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.estimators.horn_schunck import THESIS_HS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hs_common import DOCS, border_mask, errors, write_section  # noqa: E402
from hs_rotation import rotation_pair  # noqa: E402

MARK = "hs_lambda"
LAMBDAS = (1e-4, 3e-4, 1e-3, 3e-3, 5e-3, 1e-2, 3e-2, 1e-1)


def run(*, lambdas: tuple = LAMBDAS, size: int = 257, quenot: bool = True,
        scale_space: int = 5, border: int = 8) -> dict:
    """Endpoint error versus λ.

    Returns
    -------
    dict
        ``{"lambdas": [...], "rotation": [errors...], "quenot": [errors...] or None}``.
    """
    pair, _ = rotation_pair(size)
    sel = border_mask(pair.im1.shape, border)
    rot = []
    for lam in lambdas:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            f = ff.estimate(pair.im1, pair.im2, method="horn-schunck", smoothness=lam,
                            scale_space=scale_space, noise_weight=False, robust_data=None, warps=1,
                            **THESIS_HS)
        rot.append(errors(f.u, f.v, pair.u, pair.v, sel))
    que = None
    if quenot and ff.datasets.data_root(required=False) is not None:
        q = ff.datasets.quenot_cylinders("perfect", frames=(1, 2))
        que = []
        for lam in lambdas:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                f = ff.estimate(q.im1, q.im2, method="horn-schunck", smoothness=lam,
                                scale_space=scale_space, max_displacement=14.0,
                                backwarp=False, noise_weight=False, robust_data=None, warps=1,
                                **THESIS_HS)
            que.append(errors(f.u, f.v, q.u, q.v, q.mask))
    return {"lambdas": [float(x) for x in lambdas], "rotation": rot, "quenot": que,
            "settings": dict(size=size, scale_space=scale_space, border=border)}


def to_markdown(res: dict) -> str:
    cols = ["rotation A endpoint (px)"] + (["Quénot perfect endpoint (px)", "Quénot angle (°)"]
                                      if res["quenot"] else [])
    out = [f"H&S R+S, scale_space = {res['settings']['scale_space']}; thesis default "
           "λ = 5·10⁻³ in bold.", "", "| λ | " + " | ".join(cols) + " |",
           "|---|" + "---|" * len(cols)]
    for i, lam in enumerate(res["lambdas"]):
        cells = [f"{res['rotation'][i]['endpoint_mean']:.4f}"]
        if res["quenot"]:
            cells += [f"{res['quenot'][i]['endpoint_mean']:.4f}",
                      f"{res['quenot'][i]['angular_mean']:.3f}"]
        lab = f"**{lam:g}**" if np.isclose(lam, 5e-3) else f"{lam:g}"
        out.append(f"| {lab} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n\nFigure: `figures/hs_lambda.png`.\n"


def figures(res: dict, folder: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6))
    lam = res["lambdas"]
    ax.loglog(lam, [e["endpoint_mean"] for e in res["rotation"]], "o-", label="rotation A")
    if res["quenot"]:
        ax.loglog(lam, [e["endpoint_mean"] for e in res["quenot"]], "s-",
                  label="Quénot perfect")
    ax.axvline(5e-3, color="gray", ls=":")
    ax.set_xlabel("λ (smoothness)")
    ax.set_ylabel("mean endpoint error (px)")
    ax.legend()
    fig.tight_layout()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "hs_lambda.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


if __name__ == "__main__":
    result = run()
    figures(result, DOCS.parent / "figures")
    text = to_markdown(result)
    write_section(DOCS, MARK, text)
    print(text)
