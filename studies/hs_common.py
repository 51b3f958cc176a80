"""Shared pieces of the Horn–Schunck studies (thesis §4.1): variants, peers, tables.

The three thesis variants are option settings of ``ff.estimate(...,
method="horn-schunck")``:

* ``H&S R``     — coarse-to-fine pyramid only (``scale_space=0``);
* ``H&S R+S``   — plus the scale-space pre-filters at every level;
* ``H&S R+S+B`` — plus the additive brightness field b (``brightness=μ=10``).

Peers run in the same process on the same frames: scikit-image's TV-L1
(:func:`tvl1`) and OpenPIV's multi-pass window deformation (through
``correlation_openpiv.dpiv_columns``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.estimators.horn_schunck import THESIS_HS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from correlation_openpiv import write_section  # noqa: E402,F401  (re-exported)

DOCS = Path(__file__).resolve().parents[1] / "docs" / "horn_schunck.md"

#: thesis λ = 5·10⁻³, μ = 10 (gray values in [0, 1])
LAMBDA = 5e-3
MU = 10.0


def variants(scale_space: int = 9, **common) -> dict:
    """The thesis' three H&S variants as ``ff.estimate`` options.

    They work on the raw gray values with the thesis' fixed λ and one
    linearisation per scale-space step (``normalise=None``, ``noise_weight=False``,
    ``robust_data=None``, ``warps=1``, the thesis' coarse levels, derivative filters and
    pointwise data term: ``THESIS_HS``, no repair of unreliable regions: ``repair=False``);
    femflow's default adds a local contrast normalisation, a noise weight, adaptive warps,
    robust coarse levels, the integrated data term and the repair (docs/robustness.md);
    ``robust_data=None`` pins the quadratic data term.
    """
    base = dict(smoothness=LAMBDA, normalise=None, noise_weight=False, robust_data=None,
                warps=1, repair=False, **THESIS_HS)
    base.update(common)
    return {"H&S R": dict(base, scale_space=0),
            "H&S R+S": dict(base, scale_space=scale_space),
            "H&S R+S+B": dict(base, scale_space=scale_space, brightness=MU)}


def run_hs(im1, im2, options: dict):
    """One H&S estimate; returns ``(flow, seconds)``."""
    t0 = time.perf_counter()
    flow = ff.estimate(im1, im2, method="horn-schunck", **options)
    return flow, time.perf_counter() - t0


def tvl1(im1, im2, **kw) -> tuple[np.ndarray, np.ndarray, float]:
    """scikit-image TV-L1 in femflow's convention; returns ``(u, v, seconds)``.

    ``optical_flow_tvl1(reference, moving)`` returns ``(flow_row, flow_col)``
    with ``reference(r, c) ≈ moving(r + flow_row, c + flow_col)``: with
    ``reference = im1`` that is the frame-1 displacement, so ``u = flow[1]``,
    ``v = flow[0]`` with no sign change (checked by :func:`tvl1_convention`).
    Frames are jointly scaled to [0, 1] as for femflow.
    """
    from skimage.registration import optical_flow_tvl1

    a, b = _joint_scale(im1, im2)
    t0 = time.perf_counter()
    flow = optical_flow_tvl1(a, b, **kw)
    return flow[1].astype(np.float64), flow[0].astype(np.float64), time.perf_counter() - t0


def tvl1_convention(shift=(2.3, -1.4), size: int = 128, seed: int = 3) -> dict:
    """Mean TV-L1 field on a uniform particle shift ``(dx, dy)`` (convention check)."""
    from femflow.imaging.synthetic import make_pair

    pair = make_pair((size, size), ff.flows.Uniform(dx=shift[0], dy=shift[1]), ppp=0.05,
                     diameter=3.0, seed=seed)
    u, v, _ = tvl1(pair.im1, pair.im2)
    s = slice(16, -16)
    return {"true": tuple(shift), "u": float(np.median(u[s, s])), "v": float(np.median(v[s, s]))}


def _joint_scale(im1, im2):
    a = np.asarray(im1, dtype=np.float64)
    b = np.asarray(im2, dtype=np.float64)
    lo, hi = min(a.min(), b.min()), max(a.max(), b.max())
    span = hi - lo if hi > lo else 1.0
    return (a - lo) / span, (b - lo) / span


def border_mask(shape, border: int, mask=None) -> np.ndarray:
    """``mask`` (default all True) with a ``border``-pixel frame set False."""
    m = np.ones(shape, bool) if mask is None else np.asarray(mask, bool).copy()
    if border:
        m[:border] = m[-border:] = False
        m[:, :border] = m[:, -border:] = False
    return m


def errors(u, v, ut, vt, mask=None) -> dict:
    """:func:`femflow.metrics.summary` restricted to the usual keys."""
    s = ff.metrics.summary(u, v, ut, vt, mask=mask)
    keys = ("angular_mean", "angular_std", "endpoint_mean", "endpoint_std", "relative_l1", "rms")
    return {k: float(s[k]) for k in keys if k in s}


def pm(d: dict | None, key: str, digits: int = 3) -> str:
    """``mean ± std`` of ``key`` ('angular' or 'endpoint') from an errors dict."""
    if not d:
        return "—"
    return f"{d[key + '_mean']:.{digits}f} ± {d[key + '_std']:.{digits}f}"
