"""Robustness of the default dense estimate outside the comfortable cases (docs/robustness.md).

Problem: a variational estimate is excellent on moderate motion and clean,
evenly lit images, and can fail badly — and silently — outside them: large
displacements, illumination changes (a brighter second laser pulse, uneven
light sheets, reflections, saturated pixels), seeding holes, noise.  This
study sweeps each factor on synthetic particle pairs with known truth
(seeds never used to choose a default: 1000 + k), compares femflow's default
(local contrast normalisation at every pyramid level, saturated pixels out
of the data term, automatic depth) with the thesis' raw-gray-value H&S and
with cross-correlation (OpenPIV windef 64/32/16 when installed, femflow's
own multi-pass correlation), and checks that the confidence map ranks the
errors.  Real recordings (``$FEMFLOW_DATA/real``) have no truth: the dense
estimate is compared with femflow's cross-correlation (median and 90th
percentile of the endpoint difference over the interior).

Reference: the thesis reports H&S only on clean, evenly lit synthetic data
(case B: a 35 % Gaussian patch, RMS 0.254 px without and 0.017 px with the
brightness term).

Run ``python studies/robustness.py`` for the full tables (written into
docs/robustness.md); a small version runs in the test suite.
"""

from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import femflow as ff
from femflow import flows
from femflow.estimators import quality
from femflow.estimators.horn_schunck import THESIS_HS
from femflow.imaging import synthetic as syn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from correlation_openpiv import dense, openpiv_windef, write_section  # noqa: E402

MARK = "robustness"
METHODS = {
    "femflow default": dict(),
    "default, warps=1": dict(warps=1),
    "default, noise_weight=False": dict(noise_weight=False),
    "H&S raw (thesis)": dict(normalise=None, noise_weight=False, robust_data=None, warps=1,
                             **THESIS_HS),
}
#: the held-out noise section also shows the default without the noise weight
NOISE_METHODS = {
    "femflow default": dict(),
    "default, noise_weight=False": dict(noise_weight=False),
}


def vortex_drift(size: int, max_displacement: float):
    """Two counter-rotating Lamb–Oseen vortices plus a uniform drift along x.

    The drift is 30 % of the vortices' peak speed; the whole field is scaled
    so that its largest displacement on the ``size``² grid is ``max_displacement``.
    Returns ``displacement(x, y) -> (u, v)`` (the field itself is the displacement).
    """
    c = size / 2
    v1 = flows.LambOseen(center=(c - size / 5, c), circulation=1.0, core_radius=size / 12)
    v2 = flows.LambOseen(center=(c + size / 5, c + size / 10), circulation=-0.7,
                         core_radius=size / 10)
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    peak = np.hypot(*v1.velocity(xx, yy)).max()

    def vel(x, y):
        a, b = v1.velocity(x, y)
        e, f = v2.velocity(x, y)
        return a + e + 0.3 * peak, b + f

    scale = max_displacement / np.hypot(*vel(xx, yy)).max()

    def disp(x, y):
        u, v = vel(np.asarray(x, float), np.asarray(y, float))
        return scale * u, scale * v

    return disp


def vortex_pair(size: int, max_displacement: float, seed: int, *, ppp: float = 0.05,
                noise: float = 2.0):
    """The sweeps' particle pair of :func:`vortex_drift` (3 ± 0.5 px particles)."""
    return syn.make_pair((size, size), vortex_drift(size, max_displacement), ppp=ppp,
                         diameter=3.0, diameter_std=0.5, noise=noise, seed=seed)


@dataclass(frozen=True)
class CylinderPotential(flows.analytic.AnalyticFlow):
    """Potential flow past a static cylinder: ``u − i v = U (1 − R²/z²)``, zero inside.

    ``speed`` U (px/frame) far away, 2U tangentially at the cylinder's top and
    bottom (slip: the static body borders the fastest fluid), ``center`` (x, y)
    and ``radius`` R in px.  Particles inside the cylinder do not move: a
    static, textured body, as in a PIV recording of a flow around a model.
    """

    center: tuple[float, float] = (128.0, 128.0)
    radius: float = 40.0
    speed: float = 4.0

    def velocity(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        z = (x - self.center[0]) + 1j * (y - self.center[1])
        inside = np.abs(z) < self.radius
        with np.errstate(divide="ignore", invalid="ignore"):
            w = self.speed * (1.0 - self.radius**2 / np.where(inside, 1.0, z) ** 2)
        w = np.where(inside, 0.0, w)
        return w.real, -w.imag

    def mask(self, shape):
        y, x = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
        return np.hypot(x - self.center[0], y - self.center[1]) >= self.radius


@dataclass(frozen=True)
class CylinderBoundaryLayer(CylinderPotential):
    """:class:`CylinderPotential` at rest on its wall: × (1 − exp(−(r − R)/δ)).

    A no-slip wall with a boundary layer of thickness ``delta`` px that the
    images resolve (not a solution of the flow equations: a test flow for
    the wall condition of a mask).
    """

    delta: float = 8.0

    def velocity(self, x, y):
        u, v = super().velocity(x, y)
        r = np.hypot(np.asarray(x, float) - self.center[0], np.asarray(y, float) - self.center[1])
        damp = 1.0 - np.exp(-np.maximum(r - self.radius, 0.0) / self.delta)
        return u * damp, v * damp


@dataclass(frozen=True)
class CylinderStreamLayer(CylinderPotential):
    """A divergence-free :class:`CylinderBoundaryLayer`: the potential flow's stream function
    ``ψ = U Y (1 − R²/r²)`` times ``g = 1 − exp(−(r − R)/δ)``, ``u = ∂ψ/∂Y, v = −∂ψ/∂X``.

    Both velocity components vanish on the wall and ``div u = 0`` exactly (the
    damped velocity of :class:`CylinderBoundaryLayer` has ``|div u|`` up to 0.06 per
    frame beside the wall, which the incompressible priors cannot fit).
    """

    delta: float = 8.0

    def velocity(self, x, y):
        u, v = super().velocity(x, y)
        X = np.asarray(x, float) - self.center[0]
        Y = np.asarray(y, float) - self.center[1]
        r = np.maximum(np.hypot(X, Y), 1e-12)
        out = r < self.radius
        e = np.exp(-np.maximum(r - self.radius, 0.0) / self.delta)
        psi = self.speed * Y * (1.0 - self.radius**2 / r**2)
        dg = e / self.delta  # g'(r)
        uu = u * (1.0 - e) + psi * dg * Y / r
        vv = v * (1.0 - e) - psi * dg * X / r
        return np.where(out, 0.0, uu), np.where(out, 0.0, vv)


def interior(shape, border: int = 8) -> np.ndarray:
    m = np.zeros(shape, bool)
    m[border:-border, border:-border] = True
    return m


def _epe(u, v, ut, vt, sel) -> float:
    return float(np.hypot(u - ut, v - vt)[sel].mean())


def _estimate(im1, im2, clock=time.perf_counter, **kw):
    """``(flow, seconds)`` of one estimate (``clock``: wall by default, or CPU time)."""
    t0 = clock()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        f = ff.estimate(im1, im2, **kw)
    return f, clock() - t0


def _default_uv(im1, im2):
    f = ff.estimate(im1, im2)
    return f.u, f.v


def _openpiv(im1, im2):
    try:
        res = openpiv_windef(im1, im2)
    except ImportError:  # the peer is optional
        return None
    return dense(res, im1.shape)


def _peer_errors(im1, im2, ut, vt, sel, *, cc: bool = False) -> dict:
    """The peers' mean endpoint errors: OpenPIV windef (when installed) and, with ``cc``,
    femflow's cross-correlation first."""
    out = {}
    if cc:
        f, _ = _estimate(im1, im2, method="cross-correlation")
        out["femflow CC"] = dict(epe=_epe(f.u, f.v, ut, vt, sel))
    o = _openpiv(im1, im2)
    if o is not None:
        out["OpenPIV windef"] = dict(epe=_epe(*o, ut, vt, sel))
    return out


def evaluate(pair, sel, *, peers: bool = True, methods=None) -> dict:
    """Endpoint error of every method on one synthetic pair (and the default's confidence)."""
    methods = METHODS if methods is None else methods
    out = {}
    for name, kw in methods.items():
        f, t = _estimate(pair.im1, pair.im2, **kw)
        out[name] = dict(epe=_epe(f.u, f.v, pair.u, pair.v, sel), seconds=t,
                         confidence=f.info.get("quality", {}).get("mean_confidence"))
    if peers:
        f, t = _estimate(pair.im1, pair.im2, method="cross-correlation")
        out["femflow CC"] = dict(epe=_epe(f.u, f.v, pair.u, pair.v, sel), seconds=t)
        o = _openpiv(pair.im1, pair.im2)
        if o is not None:
            out["OpenPIV windef"] = dict(epe=_epe(*o, pair.u, pair.v, sel))
    return out


def displacement_sweep(*, size=256, displacements=(1, 2, 4, 8, 16, 25), seed=1000, **kw):
    rows = {}
    for k, d in enumerate(displacements):
        p = vortex_pair(size, d, seed + k)
        rows[f"{d} px"] = evaluate(p, interior(p.u.shape, 8 + int(d)), **kw)
    return rows


def illumination_sweep(*, size=256, amplitudes=(0.0, 0.1, 0.2, 0.35, 0.5), seed=1100, **kw):
    c = (size - 1) / 2
    rot = flows.Rotation(center=(c, c), rate=8.0 / (c * np.sqrt(2)))
    rows = {}
    for a in amplitudes:
        ill = None if not a else dict(amplitude=a, center=(0.6 * size, 0.4 * size), sigma=30.0)
        p = syn.make_pair((size, size), rot, ppp=0.05, diameter=3.0, diameter_std=0.5,
                          illumination=ill, seed=seed)
        rows[f"{int(100 * a)} %"] = evaluate(p, interior(p.u.shape), **kw)
    return rows


def noise_sweep(*, size=256, noises=(0.0, 5.0, 10.0, 20.0), seed=1200, **kw):
    rows = {}
    for n in noises:
        p = vortex_pair(size, 6.0, seed, noise=n)
        rows[f"{n:g} %"] = evaluate(p, interior(p.u.shape, 14), **kw)
    return rows


def seeding_sweep(*, size=256, densities=(0.01, 0.02, 0.05, 0.1), seed=1300, **kw):
    rows = {}
    for d in densities:
        p = vortex_pair(size, 6.0, seed, ppp=d)
        rows[f"{d:g} ppp"] = evaluate(p, interior(p.u.shape, 14), **kw)
    return rows


def _rank(conf, err, sel) -> float:
    """Mean error of the 20 % least confident pixels over that of the 50 % most confident."""
    c, e = conf[sel], err[sel]
    return float(e[c <= np.quantile(c, 0.2)].mean() / max(e[c >= np.quantile(c, 0.5)].mean(),
                                                            1e-12))


def confidence_checks(*, size=256, seed=1400) -> dict:
    """Does the confidence map rank the errors, and does it fall for unrelated frames?"""
    out = {}
    c = (size - 1) / 2
    rot = flows.Rotation(center=(c, c), rate=8.0 / (c * np.sqrt(2)))
    p = syn.make_pair((size, size), rot, ppp=0.05, diameter=3.0, seed=seed)
    q = syn.make_pair((size, size), rot, ppp=0.05, diameter=3.0, seed=seed + 1)
    sel = interior(p.u.shape)
    good, _ = _estimate(p.im1, p.im2)
    bad, _ = _estimate(p.im1, q.im2)
    out["unrelated frames"] = dict(
        good=good.info["quality"]["mean_confidence"], bad=bad.info["quality"]["mean_confidence"],
        ratio=bad.info["quality"]["mean_confidence"] / good.info["quality"]["mean_confidence"],
        warned=not bad.info["quality"]["plausible"])
    yy, xx = np.mgrid[0:size, 0:size]
    hole = np.hypot(xx - 0.35 * size, yy - 0.6 * size) < 0.12 * size
    im1, im2 = p.im1.copy(), p.im2.copy()
    im1[hole] = im2[hole] = 0.0
    f, _ = _estimate(im1, im2)
    err = np.hypot(f.u - p.u, f.v - p.v)
    out["seeding hole"] = dict(rank=_rank(f.fields["confidence"], err, sel),
                               epe=float(err[sel].mean()))
    big = syn.make_pair((size, size), vortex_drift(size, 25.0), ppp=0.05, diameter=3.0,
                        seed=seed + 2)
    f, _ = _estimate(big.im1, big.im2, levels=3)  # too shallow a pyramid: a real failure
    err = np.hypot(f.u - big.u, f.v - big.v)
    out["large motion, 3 levels"] = dict(rank=_rank(f.fields["confidence"], err, sel),
                                         epe=float(err[sel].mean()))
    t = flows.turbulence.cemagref_like_pair(seed=seed + 3, n=size)
    f, _ = _estimate(t.im1, t.im2)
    err = np.hypot(f.u - t.u, f.v - t.v)
    out["turbulence pair"] = dict(rank=_rank(f.fields["confidence"], err, sel),
                                  epe=float(err[sel].mean()))
    return out


def quenot_pathline(u1: np.ndarray, v1: np.ndarray, intervals: int, *, steps: int = 16):
    """Trajectory through the steady Quénot field from the frame-1 pixel centres.

    RK4 through ``(u1, v1)`` (px per frame interval, bilinear interpolation),
    ``steps`` substeps per interval, over ``intervals`` intervals.
    """
    from scipy import ndimage

    h, w = u1.shape
    y0, x0 = np.mgrid[0:h, 0:w].astype(float)

    def vel(x, y):
        c = np.array([y, x])
        return (ndimage.map_coordinates(u1, c, order=1, mode="nearest"),
                ndimage.map_coordinates(v1, c, order=1, mode="nearest"))

    x, y = x0.copy(), y0.copy()
    dt = 1.0 / steps
    for _ in range(intervals * steps):
        a = vel(x, y)
        b = vel(x + 0.5 * dt * a[0], y + 0.5 * dt * a[1])
        c = vel(x + 0.5 * dt * b[0], y + 0.5 * dt * b[1])
        d = vel(x + dt * c[0], y + dt * c[1])
        x = x + dt / 6 * (a[0] + 2 * b[0] + 2 * c[0] + d[0])
        y = y + dt / 6 * (a[1] + 2 * b[1] + 2 * c[1] + d[1])
    return x - x0, y - y0


def quenot_truth(u1: np.ndarray, v1: np.ndarray, intervals: int, *, steps: int = 16):
    """Displacement over ``intervals`` frame intervals from the frame-1 pixel centres.

    The Quénot truth ``vitvue.uwo`` is a steady Eulerian field (px per frame
    interval); one interval's displacement is the trajectory through it
    (:func:`quenot_pathline`).  The sequence moves every particle by the
    *same* displacement in each interval — straight lines, not pathlines:
    the estimate of frames 2 → 3 agrees with the frame-1 displacement carried
    along to 0.045 px far from the cylinders, and with a second interval of
    pathline only to 0.29 px (:func:`quenot_motion_check`).  So the truth of
    frames k → k + ``intervals`` is ``intervals`` × that displacement.  (Until
    this check the studies used the pathline over both intervals, which put a
    false 0.3-px error floor on every 1 → 3 estimate.)
    """
    u, v = quenot_pathline(u1, v1, 1, steps=steps)
    return intervals * u, intervals * v


MARK_MOTION = "robustness-quenot-motion"


def motion_markdown(res: dict) -> str:
    out = ["Mean endpoint difference (px) over the fluid farther than 25 px from the "
           "cylinders; frames 2 → 3 on the frame-2 grid.", "",
           "| variant | estimator | 1 → 2 vs one interval | 2 → 3 vs straight lines | "
           "2 → 3 vs pathline |", "|---|---|---|---|---|"]
    for var, row in res.items():
        for name, r in row.items():
            out.append(f"| {var} | {name} | " + " | ".join(f"{x:.3f}" for x in r.values())
                       + " |")
    return "\n".join(out + [""])


def quenot_motion_check(variants=("perfect", "noise10")) -> dict:
    """How the Quénot sequence moves its particles, measured by two estimators.

    Frames 1 → 2 and 2 → 3 are estimated separately (femflow default and
    OpenPIV windef when installed); the 2 → 3 field (frame-2 grid) is compared
    with two models: the particle keeps its 1 → 2 displacement (straight
    lines, :func:`quenot_truth`) or it follows the steady field for a second
    interval (pathline).  Mean endpoint difference over the fluid farther than
    25 px from the cylinders.
    """
    from scipy import ndimage

    from femflow import datasets

    out = {}
    for var in variants:
        base = datasets.quenot_cylinders(var, frames=(1, 2))
        d1 = quenot_pathline(base.u, base.v, 1)
        h, w = base.u.shape
        y, x = np.mgrid[0:h, 0:w].astype(float)
        far = ndimage.distance_transform_edt(base.mask) > 25
        far &= interior(base.mask.shape, 16)

        def at(a, yy, xx):
            return ndimage.map_coordinates(a, [yy, xx], order=1, mode="nearest")

        # straight lines: the frame-2 point x came from x1 with x1 + d(x1) = x
        xb, yb = x.copy(), y.copy()
        for _ in range(30):
            xb, yb = x - at(d1[0], yb, xb), y - at(d1[1], yb, xb)
        straight = at(d1[0], yb, xb), at(d1[1], yb, xb)
        p23 = datasets.quenot_cylinders(var, frames=(2, 3))
        row = {}
        ests = {"femflow default": _default_uv, "OpenPIV windef": _openpiv}
        for name, est in ests.items():
            r12, r23 = est(base.im1, base.im2), est(p23.im1, p23.im2)
            if r12 is None or r23 is None:
                continue
            row[name] = {
                "1→2 vs one interval": float(np.hypot(r12[0] - d1[0], r12[1] - d1[1])[far].mean()),
                "2→3 vs straight lines": float(np.hypot(r23[0] - straight[0],
                                                        r23[1] - straight[1])[far].mean()),
                "2→3 vs pathline": float(np.hypot(r23[0] - d1[0], r23[1] - d1[1])[far].mean()),
            }
        out[var] = row
        print(var, row, flush=True)
    return out


#: estimates compared in the masks section (the fluid mask passed or not)
MASK_METHODS = {
    "femflow default, no mask": dict(),
    "femflow default, fluid mask": dict(mask=True),
    "fluid mask, boundary=\"natural\"": dict(mask=True, boundary="natural"),
    "fluid mask, boundary=\"no-slip\"": dict(mask=True, boundary="no-slip"),
    "warps=1, no mask": dict(warps=1),
    "warps=1, fluid mask": dict(warps=1, mask=True),
}
#: the masks section for second order (its wall conditions: "auto" by default)
SECOND_ORDER_MASK_METHODS = {
    "second order, no mask": dict(method="second-order"),
    "second order, fluid mask (auto, default)": dict(method="second-order", mask=True),
    "second order, fluid mask, boundary=\"natural\"": dict(method="second-order", mask=True,
                                                          boundary="natural"),
    "second order, fluid mask, boundary=\"no-slip\"": dict(method="second-order", mask=True,
                                                          boundary="no-slip"),
}

#: the masks section for Optical Stokes Flow (its wall conditions: natural by default)
STOKES_MASK_METHODS = {
    "Stokes, no mask": dict(method="stokes"),
    "Stokes, fluid mask (natural, default)": dict(method="stokes", mask=True),
    "Stokes, fluid mask, boundary=\"no-slip\"": dict(method="stokes", mask=True,
                                                    boundary="no-slip"),
    "Stokes, fluid mask, boundary=\"auto\"": dict(method="stokes", mask=True, boundary="auto"),
}


def quenot_pairs(variants):
    """Quénot cyl10 pairs at one and two frame intervals.

    Yields ``(variant, k, pair, ut, vt, base)``: frames 1 → 1+k, the truth of
    :func:`quenot_truth` on the frame-1 grid, and the 1 → 2 pair (``base.mask``:
    the fluid).
    """
    from femflow import datasets

    for var in variants:
        base = datasets.quenot_cylinders(var, frames=(1, 2))
        for k in (1, 2):
            ut, vt = quenot_truth(base.u, base.v, k)
            yield var, k, datasets.quenot_cylinders(var, frames=(1, 1 + k)), ut, vt, base


def _mask_rows(im1, im2, fluid, ut, vt, sel, *, peers: bool, methods=None) -> dict:
    methods = MASK_METHODS if methods is None else methods
    out = {}
    for name, kw in methods.items():
        kw = dict(kw)
        if kw.pop("mask", False):
            kw["mask"] = fluid
        f, t = _estimate(im1, im2, **kw)
        out[name] = dict(epe=_epe(f.u, f.v, ut, vt, sel), seconds=t)
    if peers:
        o = _openpiv(im1, im2)
        if o is not None:
            out["OpenPIV windef"] = dict(epe=_epe(*o, ut, vt, sel))
    return out


def masks_quenot(variants=("perfect", "noise10", "mixed10"), *, peers: bool = True,
                 methods=None) -> dict:
    """Quénot two-cylinder pairs at one and two frame intervals, with and without the mask.

    Frames 1 → 2 (Table 4.2's pair, ≈ 13.5 px) and 1 → 3 (twice the motion,
    up to 27 px, the issue's large-motion case); truth by
    :func:`quenot_truth` on the frame-1 grid, error over the fluid minus an
    8-px border.  The coarse-level mask margin was chosen on ``perfect``
    1 → 3; the other variants are held out.
    """
    rows = {}
    for var, k, p, ut, vt, base in quenot_pairs(variants):
        sel = base.mask & interior(base.mask.shape)
        rows[f"{var}, frames 1→{1 + k}"] = _mask_rows(p.im1, p.im2, base.mask, ut, vt, sel,
                                                  peers=peers, methods=methods)
    return rows


def cylinder_pairs(cases, *, size: int = 256):
    """Pairs past a static, particle-textured cylinder at 0.45·size, 0.5·size.

    ``cases``: ``(label, kind, U, radius/size, δ, noise %, ppp, seed)`` with kind
    ``"slip"`` (:class:`CylinderPotential`), ``"layer"`` (:class:`CylinderBoundaryLayer`)
    or ``"stream"`` (:class:`CylinderStreamLayer`).  Yields ``(label, pair, fluid, sel)``
    with the error taken over the fluid minus a border of 8 + 2U px.
    """
    kinds = {"slip": CylinderPotential, "layer": CylinderBoundaryLayer,
             "stream": CylinderStreamLayer}
    for label, kind, s, radius, delta, noise, ppp, sd in cases:
        geo = dict(center=(0.45 * size, 0.5 * size), radius=radius * size, speed=float(s))
        flow = kinds[kind](**geo) if kind == "slip" else kinds[kind](**geo, delta=delta)
        p = syn.make_pair((size, size), flow, ppp=ppp, diameter=3.0, diameter_std=0.5,
                          noise=noise, seed=sd)
        fluid = flow.mask(p.u.shape)
        yield label, p, fluid, fluid & interior(fluid.shape, 8 + int(2 * s))


def masks_cases(*, speeds=(4.0, 8.0, 12.0), seed=1600, layers=(8.0,), streams=(8.0,)):
    """The cases of :func:`masks_synthetic` for :func:`cylinder_pairs`."""
    cases = [(f"U = {s:g} px (max {2 * s:g} px), slip", "slip", s, 0.15, None, 2.0, 0.05,
              seed + k) for k, s in enumerate(speeds)]
    cases += [(f"U = {s:g} px (max {2 * s:g} px), boundary layer δ = {d:g} px", "layer", s,
               0.15, d, 2.0, 0.05, seed + 10 + k) for d in layers for k, s in enumerate(speeds)]
    cases += [(f"U = {s:g} px (max {2 * s:g} px), boundary layer δ = {d:g} px, "
               "divergence-free", "stream", s, 0.15, d, 2.0, 0.05, seed + 20 + k)
              for d in streams for k, s in enumerate(speeds)]
    return cases


def masks_synthetic(*, size=256, speeds=(4.0, 8.0, 12.0), seed=1600, peers: bool = True,
                    layers=(8.0,), streams=(8.0,), methods=None) -> dict:
    """Flow past a static, particle-textured cylinder: slip, and at rest on the wall.

    Potential flow (slip) at far-field speed U = ``speeds`` (px/frame; 2U
    beside the cylinder), radius 0.15·size, 2 % noise, seeds ``seed + k``;
    then the same flows with a boundary layer of δ = ``layers`` px
    (:class:`CylinderBoundaryLayer`, seeds ``seed + 10 + k``) and with a
    divergence-free one of δ = ``streams`` px (:class:`CylinderStreamLayer`,
    seeds ``seed + 20 + k``, added after ``boundary="auto"`` was first chosen; the
    band-misfit cue that replaced the band confidence was chosen with them in view).
    """
    cases = masks_cases(speeds=speeds, seed=seed, layers=layers, streams=streams)
    return {label: _mask_rows(p.im1, p.im2, fluid, p.u, p.v, sel, peers=peers, methods=methods)
            for label, p, fluid, sel in cylinder_pairs(cases, size=size)}


#: held-out bodies of the band-misfit wall cue (fixed before it was run on them, seeds 1700+):
#: other radii, layer thicknesses, noise and seeding than :func:`masks_cases`
HELDOUT_BODY_CASES = [
    ("slip, R = 0.10·size, U = 6", "slip", 6, 0.10, None, 2.0, 0.05, 1700),
    ("boundary layer δ = 4, U = 6", "layer", 6, 0.15, 4.0, 2.0, 0.05, 1701),
    ("boundary layer δ = 12, U = 6", "layer", 6, 0.15, 12.0, 2.0, 0.05, 1702),
    ("divergence-free δ = 4, U = 6", "stream", 6, 0.15, 4.0, 2.0, 0.05, 1703),
    ("divergence-free δ = 12, U = 6", "stream", 6, 0.15, 12.0, 2.0, 0.05, 1704),
    ("divergence-free δ = 8, R = 0.20·size, U = 6", "stream", 6, 0.20, 8.0, 2.0, 0.05, 1705),
    ("divergence-free δ = 8, U = 8, 5 % noise", "stream", 8, 0.15, 8.0, 5.0, 0.05, 1706),
    ("slip, U = 8, 5 % noise", "slip", 8, 0.15, None, 5.0, 0.05, 1707),
    ("slip, U = 6, 0.02 ppp", "slip", 6, 0.15, None, 2.0, 0.02, 1708),
    ("divergence-free δ = 8, U = 6, 0.02 ppp", "stream", 6, 0.15, 8.0, 2.0, 0.02, 1709),
]


def masks_heldout(*, size: int = 256, cases=None, methods=None) -> dict:
    """The held-out bodies (``cases``, default :data:`HELDOUT_BODY_CASES`) with the masks
    section's first four options (with and without the mask, each wall alone)."""
    methods = dict(list(MASK_METHODS.items())[:4]) if methods is None else methods
    cases = HELDOUT_BODY_CASES if cases is None else cases
    return {label: _mask_rows(p.im1, p.im2, fluid, p.u, p.v, sel, peers=False,
                              methods=methods)
            for label, p, fluid, sel in cylinder_pairs(cases, size=size)}


def wall_cue(*, size: int = 256, cases=None, annular=(3, 4), quenot: bool = True) -> dict:
    """What ``boundary="auto"`` compares: each body's band misfit with the free and the
    at-rest wall and the choice (one H&S step without repair, so the record is the first
    choice's), on the cylinder ``cases`` (default: the masks section's and the held-out
    ones), the annular gaps of seeds ``annular`` and the Quénot pairs."""
    from stokes_analytic import annular_case

    cases = masks_cases() + HELDOUT_BODY_CASES if cases is None else cases
    pairs = [(label, p.im1, p.im2, fluid) for label, p, fluid, _ in
             cylinder_pairs(cases, size=size)]
    for seed in annular:
        pair, _, _, gap = annular_case(0.6, seed=seed)
        pairs.append((f"annular gap {pair.u.shape[0]}², seed {seed}", pair.im1, pair.im2, gap))
    if quenot:
        from femflow import datasets
        if datasets.data_root(required=False) is not None:
            pairs += [(f"Quénot {var}, frames 1→{1 + k}", p.im1, p.im2, base.mask)
                      for var, k, p, _, _, base in quenot_pairs(("perfect", "noise10",
                                                                  "mixed10"))]
    out = {}
    for label, a, b, fluid in pairs:
        f, _ = _estimate(a, b, mask=fluid, repair=False, tikhonov_steps=1)
        out[label] = f.info["boundary"]
        print(label, out[label], flush=True)
    return out


def wall_cue_markdown(rows: dict) -> str:
    out = ["Band misfit (mean squared misfit of the contrast-normalised frames warped by the "
           "estimate, over the fluid within 8 px of the body) with the free wall / the wall "
           "at rest, and the choice (the annular gap's outer wall is four corner bodies at "
           "this size, its turning cylinder the body of 11277 px); bodies of fewer than "
           "100 px left out.", "",
           "| pair | body (px) | natural | no-slip | chosen |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        for b in r["bodies"]:
            if b["pixels"] >= 100:
                m = b["band_misfit"]
                out.append(f"| {name} | {b['pixels']} | {m['natural']:.3f} | "
                           f"{m['no-slip']:.3f} | {b['chosen']} |")
    return "\n".join(out) + "\n"


def real_crops(names=None, *, crop: int = 512):
    """Central crops of the real pairs: yields ``(label, im1, im2, cc, interior)``, with
    femflow's cross-correlation estimate ``cc`` (the reference without truth)."""
    from femflow import datasets

    names = tuple(datasets.REAL_DATASETS) if names is None else names
    for name in names:
        p = datasets.real(name)
        H, W = p.im1.shape
        s = (slice(max(0, H // 2 - crop // 2), H // 2 + crop // 2),
             slice(max(0, W // 2 - crop // 2), W // 2 + crop // 2))
        a, b = p.im1[s], p.im2[s]
        cc, _ = _estimate(a, b, method="cross-correlation")
        yield f"{name} ({a.shape[0]}×{a.shape[1]})", a, b, cc, interior(a.shape, 32)


def real_recordings(names=None, *, crop: int = 512, methods=None) -> dict:
    """Default dense estimate vs femflow's cross-correlation on real pairs (no truth)."""
    out = {}
    for name, a, b, cc, sel in real_crops(names, crop=crop):
        row = {}
        for label, kw in (METHODS if methods is None else methods).items():
            f, t = _estimate(a, b, **kw)
            d = np.hypot(f.u - cc.u, f.v - cc.v)
            row[label] = dict(median=float(np.median(d[sel])),
                              p90=float(np.percentile(d[sel], 90)), seconds=t,
                              confidence=f.info.get("quality", {}).get("mean_confidence"))
            if "confidence" in f.fields:  # does the map say where the two disagree?
                sure = sel & (f.fields["confidence"] >= quality.LOW_CONFIDENCE)
                unsure = sel & ~sure
                row[label]["confident"] = dict(
                    share=float(sure.sum() / sel.sum()),
                    median=float(np.median(d[sure])) if sure.any() else float("nan"),
                    p90=float(np.percentile(d[sure], 90)) if sure.any() else float("nan"),
                    median_low=float(np.median(d[unsure])) if unsure.any() else float("nan"))
        out[name] = row
    return out


def run(*, size: int = 256, real: bool = True, peers: bool = True, sweeps=None) -> dict:
    sweeps = ("displacement", "illumination", "noise", "seeding") if sweeps is None else sweeps
    fns = dict(displacement=displacement_sweep, illumination=illumination_sweep,
               noise=noise_sweep, seeding=seeding_sweep)
    res = {k: fns[k](size=size, peers=peers) for k in sweeps}
    res["confidence"] = confidence_checks(size=size)
    if real:
        from femflow import datasets
        if datasets.data_root(required=False) is not None:
            res["real"] = real_recordings()
    return res


def _table(rows: dict, title: str) -> list[str]:
    cols = list(next(iter(rows.values())))
    out = [f"| {title} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for k, r in rows.items():
        out.append(f"| {k} | " + " | ".join(f"{r[c]['epe']:.4f}" if c in r else "—"
                                            for c in cols) + " |")
    return out


def to_markdown(res: dict) -> str:
    out = []
    for key, title in (("displacement", "max displacement"), ("illumination", "patch amplitude"),
                       ("noise", "noise"), ("seeding", "seeding")):
        if key in res:
            out += [f"**{key.capitalize()} sweep** — mean endpoint error (px), interior", ""]
            out += _table(res[key], title) + [""]
    if "confidence" in res:
        c = res["confidence"]
        u = c["unrelated frames"]
        out += ["**Confidence map**", "",
                "| check | figure |", "|---|---|",
                f"| mean confidence, good pair / unrelated frames | {u['good']:.3f} / "
                f"{u['bad']:.3f} (ratio {u['ratio']:.3f}; warning raised: {u['warned']}) |"]
        for k in ("seeding hole", "large motion, 3 levels", "turbulence pair"):
            out.append(f"| {k}: error of the 20 % least / 50 % most confident pixels | "
                       f"{c[k]['rank']:.1f}× (mean error {c[k]['epe']:.3f} px) |")
        out.append("")
    if "real" in res:
        labels = list(METHODS)
        out += ["**Real recordings** — endpoint difference to femflow's cross-correlation "
                "(median / 90th percentile, px, interior) and mean confidence", "",
                "| recording | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
        for k, r in res["real"].items():
            out.append(f"| {k} | " + " | ".join(
                f"{r[m]['median']:.3f} / {r[m]['p90']:.3f} (c {r[m]['confidence']:.2f})"
                for m in labels) + " |")
        first = labels[0]
        out += ["", f"Where the map is sure ({first}): the same difference over the pixels of "
                f"confidence ≥ {quality.LOW_CONFIDENCE} and over the others", "",
                "| recording | share of pixels with c ≥ 0.5 | median / 90th pct. there (px) "
                "| median elsewhere (px) |", "|---|---|---|---|"]
        for k, r in res["real"].items():
            c = r[first].get("confident")
            if c is not None:
                out.append(f"| {k} | {c['share']:.2f} | {c['median']:.3f} / {c['p90']:.3f} | "
                           f"{c['median_low']:.3f} |")
        out.append("")
    return "\n".join(out)


@dataclass(frozen=True)
class ShearLayer(flows.analytic.AnalyticFlow):
    """Plane shear layer ``u = U tanh((y − y₀)/δ)``, ``v = 0`` (px/frame; exact displacement)."""

    y0: float = 128.0
    thickness: float = 12.0
    speed: float = 3.0

    def velocity(self, x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        return self.speed * np.tanh((y - self.y0) / self.thickness), np.zeros(np.shape(x))

    def displacement(self, x, y):
        return self.velocity(x, y)


def heldout_flows(size: int = 256) -> dict:
    """Flows no default was chosen on: a vortex pair, a cellular flow, a shear layer (≤ 5 px)."""
    c = size / 2
    a = flows.LambOseen(center=(c - size / 6, c + size / 16), circulation=600.0,
                        core_radius=size / 14)
    b = flows.LambOseen(center=(c + size / 6, c - size / 16), circulation=600.0,
                        core_radius=size / 14)

    def pair(x, y):  # two co-rotating vortices (the displacement of each rotation, summed)
        ua, va = a.displacement(x, y)
        ub, vb = b.displacement(x, y)
        return ua + ub, va + vb

    return {"vortex pair": pair,
            "cellular flow": flows.Sinusoidal(amplitude=3.0, wavelength=size / 4),
            "shear layer": ShearLayer(y0=size / 2, thickness=size / 20, speed=3.0)}


def noise_heldout(*, size: int = 256, noises=(2.0, 5.0, 10.0), seed: int = 9000,
                  peers: bool = True, methods=None) -> dict:
    """Held-out noisy pairs: flows and seeds (9000+) never used to choose the noise weight."""
    rows = {}
    for k, (name, fl) in enumerate(heldout_flows(size).items()):
        for j, n in enumerate(noises):
            p = syn.make_pair((size, size), fl, ppp=0.05, diameter=3.0, diameter_std=0.5,
                              noise=n, seed=seed + 10 * k + j)
            rows[f"{name}, {n:g} % noise"] = evaluate(
                p, interior(p.u.shape, 14), peers=peers,
                methods=NOISE_METHODS if methods is None else methods)
    return rows


def floor_diagnosis(*, size: int = 256, seed: int = 1000) -> dict:
    """The 1-px pair of the displacement sweep (seed 1000): where does its error floor come from?

    The same particles with and without the 2 % noise, the default with and
    without the noise weight, and a cross-correlation: a convention offset
    (truth vs estimate grid) would show as a mean bias and stay without
    noise; a noise floor vanishes without noise.
    """
    out = {}
    for noise in (0.0, 2.0):
        p = vortex_pair(size, 1.0, seed, noise=noise)
        sel = interior(p.u.shape, 9)
        row = {}
        for label, kw in (("default", {}), ("noise_weight=False", dict(noise_weight=False)),
                          ("cross-correlation", dict(method="cross-correlation"))):
            f, _ = _estimate(p.im1, p.im2, **kw)
            du, dv = f.u - p.u, f.v - p.v
            row[label] = dict(epe=_epe(f.u, f.v, p.u, p.v, sel), bias_u=float(du[sel].mean()),
                              bias_v=float(dv[sel].mean()), error=np.hypot(du, dv),
                              noise=f.info.get("noise"))
        out[f"{noise:g} %"] = row
    return out


MARK_NOISE = "robustness-noise"


def noise_markdown(rows: dict) -> str:
    out = ["**Held-out noisy pairs (256², 0.05 ppp, seeds 9000+)** — mean endpoint error (px), "
           "interior (14-px border)", ""]
    out += _table(rows, "pair")
    if all("OpenPIV windef" in r for r in rows.values()):
        q = [r["femflow default"]["epe"] / r["OpenPIV windef"]["epe"] for r in rows.values()]
        out += ["", "femflow default / OpenPIV windef: " + ", ".join(f"{x:.2f}" for x in q)
                + f" (geometric mean {float(np.exp(np.mean(np.log(q)))):.2f})"]
    return "\n".join(out + [""])


MARK_MASKS = "robustness-masks"
MARK_WALL_CUE = "robustness-wall-cue"


def masks_moving(*, scale: float = 0.6, seeds=(3, 4), peers: bool = True) -> dict:
    """A body that moves: the annular gap of the Stokes study (inner cylinder turning with
    the fluid, outer wall at rest), mask = the gap, error over the gap's interior."""
    from scipy import ndimage
    from stokes_analytic import annular_case

    rows = {}
    for seed in seeds:
        pair, _, _, gap = annular_case(scale, seed=seed)
        sel = ndimage.binary_erosion(gap)
        rows[f"annular gap {pair.u.shape[0]}², seed {seed}"] = _mask_rows(
            pair.im1, pair.im2, gap, pair.u, pair.v, sel, peers=peers)
    return rows


def run_masks(*, size: int = 256, peers: bool = True, quenot: bool = True) -> dict:
    """The masks section alone (``python studies/robustness.py masks``)."""
    res = {"synthetic": masks_synthetic(size=size, peers=peers),
           "held-out": masks_heldout(size=size),
           "moving": masks_moving(peers=peers),
           "second-order synthetic": masks_synthetic(size=size, peers=False,
                                                     methods=SECOND_ORDER_MASK_METHODS)}
    if quenot:
        from femflow import datasets
        if datasets.data_root(required=False) is not None:
            res["quenot"] = masks_quenot(peers=peers)
            res["second-order quenot"] = masks_quenot(peers=False,
                                                      methods=SECOND_ORDER_MASK_METHODS)
    return res


def _epe_tables(res: dict, titles) -> str:
    """One titled mean-EPE table per ``(key, title)`` of ``titles`` present in ``res``."""
    out = []
    for key, title in titles:
        if key in res:
            out += [f"**{title}** — mean endpoint error (px)", ""]
            out += _table(res[key], "pair") + [""]
    return "\n".join(out)


def masks_markdown(res: dict) -> str:
    return _epe_tables(res, (
        ("quenot", "Quénot two-cylinder pairs (cyl10), frame-1 grid, fluid minus an 8-px "
                   "border"),
        ("synthetic", "Flow past a static textured cylinder (potential flow with slip, and at "
                      "rest on the wall; 256², seeds 1600+)"),
        ("held-out", "Held-out bodies of the wall cue (256², seeds 1700+; no peers)"),
        ("moving", "A body that moves: the annular gap (inner cylinder turning with the "
                   "fluid, outer wall at rest), error over the gap"),
        ("second-order quenot", "Second order: the Quénot pairs"),
        ("second-order synthetic", "Second order: the static cylinders")))


MARK_STOKES_MASKS = "robustness-stokes-masks"


def run_stokes_masks(*, size: int = 256, speeds=(4.0, 8.0), quenot=("perfect",)) -> dict:
    """Optical Stokes Flow with and without the mask and its wall conditions
    (``python studies/robustness.py stokes-masks``): the slip cylinders and the
    divergence-free boundary layers of :func:`masks_synthetic` (seeds 1600+ and 1620+) and
    the Quénot pairs of ``quenot`` at one and two frame intervals (Stokes takes 2–4 min
    per Quénot estimate, so only ``perfect`` by default)."""
    res = {"stokes synthetic": masks_synthetic(size=size, speeds=speeds, peers=False,
                                               layers=(), streams=(8.0,),
                                               methods=STOKES_MASK_METHODS)}
    from femflow import datasets
    if quenot and datasets.data_root(required=False) is not None:
        res["stokes quenot"] = masks_quenot(quenot, peers=False, methods=STOKES_MASK_METHODS)
    return res


def stokes_masks_markdown(res: dict) -> str:
    return _epe_tables(res, (
        ("stokes quenot", "Optical Stokes Flow: the Quénot pairs (cyl10), frame-1 grid, fluid "
                          "minus an 8-px border"),
        ("stokes synthetic", "Optical Stokes Flow: the static cylinders (slip, seeds 1600+; "
                             "divergence-free boundary layer δ = 8 px, seeds 1620+)")))


MARK_WARPS = "robustness-warps"
#: the adaptive-warps section: the default (``warps="auto"``) against one warp per step
WARP_METHODS = {"warps=\"auto\" (default)": dict(), "warps=1": dict(warps=1)}


def warps_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Pairs of the adaptive-warps section: name -> (im1, im2, u, v, selection)."""
    from femflow import datasets
    from femflow.flows import turbulence as T

    pairs = {}
    for k, d in enumerate((1, 2, 4, 8, 16, 25)):  # the displacement sweep's pairs (seeds 1000+)
        p = vortex_pair(size, d, 1000 + k)
        pairs[f"vortex drift {d} px (seed {1000 + k})"] = (p.im1, p.im2, p.u, p.v,
                                                          interior(p.u.shape, 8 + d))
    for seed in (1737, 1738):  # the 16-px pair with seeds no table used
        p = vortex_pair(size, 16, seed)
        pairs[f"vortex drift 16 px (seed {seed})"] = (p.im1, p.im2, p.u, p.v,
                                                     interior(p.u.shape, 24))
    for seed in (7, 41):
        t = T.cemagref_like_pair(seed=seed, n=size)
        pairs[f"cemagref-like turbulence (seed {seed})"] = (t.im1, t.im2, t.u, t.v,
                                                           interior(t.u.shape))
    if data and datasets.data_root(required=False) is not None:
        d = datasets.fluid_dns_pair()
        pairs["FLUID DNS turbulence"] = (d.im1, d.im2, d.u, d.v, interior(d.u.shape))
        for case in ("backstep", "sqg", "cylinder", "uniform"):
            c = datasets.cai2019(case)
            pairs[f"Cai 2019 {case}"] = (c.im1, c.im2, c.u, c.v, interior(c.u.shape))
        for var, k, q, ut, vt, base in quenot_pairs(("perfect", "noise10", "mixed10")):
            pairs[f"Quénot cyl10 {var} 1→{1 + k}"] = (q.im1, q.im2, ut, vt,
                                                      base.mask & interior(base.mask.shape))
    return pairs


def warps_comparison(*, size: int = 256, data: bool = True,
                     methods=("horn-schunck", "second-order")) -> dict:
    """Default (adaptive warps) vs one warp per step: mean EPE, CPU s and warps per estimate."""
    rows = {}
    for name, (im1, im2, ut, vt, sel) in warps_pairs(size=size, data=data).items():
        row = {}
        for m in methods:
            for label, kw in WARP_METHODS.items():
                f, t = _estimate(im1, im2, clock=time.process_time, method=m, **kw)
                row[f"{m}, {label}"] = dict(epe=_epe(f.u, f.v, ut, vt, sel), seconds=t,
                                           steps=len(f.info["steps"]))
        rows[name] = row
        print(name, {k: round(v["epe"], 4) for k, v in row.items()}, flush=True)
    return rows


def warps_markdown(rows: dict) -> str:
    labels = list(WARP_METHODS)
    methods = list(dict.fromkeys(k.rsplit(", ", 1)[0] for r in rows.values() for k in r))
    head = "| pair |" + "".join(f" {m}: {labels[0]} / {labels[1]} (px) | CPU ratio | warps |"
                               for m in methods)
    out = ["Mean endpoint error, default (`warps=\"auto\"`) / one warp per scale-space step; "
           "CPU time ratio auto / 1; warps in the auto estimate (25 with one warp per step).",
           "", head, "|---" * (1 + 3 * len(methods)) + "|"]
    for name, r in rows.items():
        cells = []
        for m in methods:
            a, b = r[f"{m}, {labels[0]}"], r[f"{m}, {labels[1]}"]
            ratio = a["seconds"] / b["seconds"] if b["seconds"] > 0 else float("nan")
            cells.append(f" {a['epe']:.4f} / {b['epe']:.4f} | {ratio:.2f} | "
                         f"{a['steps']} |")
        out.append(f"| {name} |" + "".join(cells))
    return "\n".join(out + [""])


MARK_ROBUST = "robustness-robust"


def lamb_oseen_pair(size: int = 256) -> dict:
    """The robust section's strong Lamb–Oseen vortex (Γ = 2500, seed 3012): name -> pair."""
    h, w = int(0.7 * size), int(1.17 * size)
    lo = flows.LambOseen(center=(w / 2, h / 2), circulation=2500.0, core_radius=15.0)
    p = syn.make_pair((h, w), lo, ppp=0.04, diameter=3.0, diameter_std=0.7, noise=3.0,
                      seed=3012)
    return {f"Lamb–Oseen Γ = 2500 ({h}×{w}, max ≈ 16 px)": (p.im1, p.im2, p.u, p.v,
                                                           interior(p.u.shape, 16))}


def robust_pairs(*, size: int = 256, data: bool = True) -> dict:
    """The adaptive-warps pairs plus flows and seeds chosen after ε was (seeds 3000+).

    Name -> ``(im1, im2, u, v, selection[, fluid mask])``.
    """
    pairs = dict(warps_pairs(size=size, data=data))
    for d, seed in ((12, 3001), (20, 3002), (20, 3003), (30, 3004)):
        p = vortex_pair(size, d, seed)
        pairs[f"vortex drift {d} px (seed {seed})"] = (p.im1, p.im2, p.u, p.v,
                                                      interior(p.u.shape, 8 + d))
    c = size / 2
    p = syn.make_pair((size, size), flows.Rotation(center=(c, c), rate=0.1), ppp=0.05,
                      diameter=3.0, diameter_std=0.5, noise=2.0, seed=3010)
    pairs["rotation 0.1 rad/frame (max 18 px at 256²)"] = (p.im1, p.im2, p.u, p.v,
                                                           interior(p.u.shape, 30))
    h, w = int(0.8 * size), int(1.24 * size)
    p = syn.make_pair((h, w), flows.Uniform(12.3, -4.7), ppp=0.05, diameter=2.5, seed=3011)
    pairs[f"uniform 12.3, −4.7 px ({h}×{w})"] = (p.im1, p.im2, p.u, p.v,
                                                 interior(p.u.shape, 20))
    pairs.update(lamb_oseen_pair(size))
    p = syn.make_pair((size, size), heldout_flows(size)["cellular flow"], ppp=0.05,
                      diameter=3.0, diameter_std=0.5, noise=2.0, seed=3013)
    pairs["cellular flow, 2 % noise"] = (p.im1, p.im2, p.u, p.v, interior(p.u.shape, 14))
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        for var, k, q, ut, vt, base in quenot_pairs(("perfect", "mixed10")):
            if k == 2:
                pairs[f"Quénot cyl10 {var} 1→3, fluid mask"] = (
                    q.im1, q.im2, ut, vt, base.mask & interior(base.mask.shape), base.mask)
    return pairs


def robust_comparison(*, size: int = 256, data: bool = True, peers: bool = True,
                      pairs: dict | None = None, alternatives: dict | None = None) -> dict:
    """Default H&S (robust coarse levels) vs ``coarse_robust=None``: mean EPE and CPU s.

    ``alternatives`` (label -> options, or a function ``(im1, im2) -> options``) replaces
    the two estimates compared; levels per estimate are kept too.
    """
    rows = {}
    pairs = robust_pairs(size=size, data=data) if pairs is None else pairs
    if alternatives is None:
        alternatives = {"default": {}, "coarse_robust=None": {"coarse_robust": None}}
    for name, v in pairs.items():
        im1, im2, ut, vt, sel = v[:5]
        kw = {"mask": v[5]} if len(v) > 5 else {}
        row = {}
        for label, opt in alternatives.items():
            opt = opt(im1, im2) if callable(opt) else opt
            f, t = _estimate(im1, im2, clock=time.process_time, **opt, **kw)
            row[label] = dict(epe=_epe(f.u, f.v, ut, vt, sel), seconds=t,
                              levels=f.info["levels"])
        if peers:
            row.update(_peer_errors(im1, im2, ut, vt, sel))
        rows[name] = row
        print(name, {k: round(r["epe"], 4) for k, r in row.items()}, flush=True)
    return rows


def comparison_table(rows: dict, other: str, *, levels: bool = False) -> list[str]:
    """Rows ``{pair: {"default": …, other: …[, "OpenPIV windef": …]}}`` of
    :func:`robust_comparison` as table lines, with the error and CPU ratio summary."""
    head = f"| pair | default | {other} | ratio |" + (f" levels (default / {other}) |"
                                                       if levels else "")
    out = [head + " CPU ratio | OpenPIV windef |", "|---" * (6 + levels) + "|"]
    for name, r in rows.items():
        a, b = r["default"], r[other]
        o = r.get("OpenPIV windef")
        out.append(f"| {name} | {a['epe']:.4f} | {b['epe']:.4f} | {a['epe'] / b['epe']:.3f} | "
                   + (f"{a['levels']} / {b['levels']} | " if levels else "")
                   + f"{a['seconds'] / b['seconds']:.2f} | "
                   f"{'—' if o is None else format(o['epe'], '.4f')} |")
    ratios = np.array([r["default"]["epe"] / r[other]["epe"] for r in rows.values()])
    cpu = np.array([r["default"]["seconds"] / r[other]["seconds"] for r in rows.values()])
    return out + ["", f"Error ratio default / {other} over these {len(rows)} pairs: geometric "
                  f"mean {np.exp(np.log(ratios).mean()):.3f}, range {ratios.min():.3f}–"
                  f"{ratios.max():.3f}; CPU ratio median {np.median(cpu):.2f}.", ""]


def robust_markdown(rows: dict) -> str:
    out = ["Mean endpoint error (px) of default H&S (robust coarse levels, ε = 2 × the RMS "
           "gradient) and of the quadratic regulariser on every level (`coarse_robust=None`, "
           "everything else default); CPU time ratio; OpenPIV windef in the same run.", ""]
    return "\n".join(out + comparison_table(rows, "coarse_robust=None"))


MARK_COARSE = "robustness-coarse"


def previous_options(im1, im2) -> dict:
    """Options that reproduce the default before the coarse-level change.

    The automatic depth covered at least 16 px (now 8), the coarse levels had
    the finest level's λ and no brightness field, and a mask had the natural
    boundary (now the frames choose, ``boundary="auto"``).
    """
    from femflow.estimators.coarse_to_fine import DEPTH_MARGIN, measure_displacement

    return dict(max_displacement=max(16.0, DEPTH_MARGIN * measure_displacement(im1, im2)),
                coarse_smoothness=None, coarse_brightness=None, boundary="natural")


def patch_pairs(*, size: int = 256, seeds=range(1110, 1120), amplitudes=(0.0, 0.2, 0.35, 0.5, 0.6)):
    """Rotation pairs (max 8 px) with a σ = 30 px patch at a random place of the middle
    (seeds 1110+, chosen after the defaults): ``(seed, amplitude) -> pair``."""
    c = (size - 1) / 2
    rot = flows.Rotation(center=(c, c), rate=8.0 / (c * np.sqrt(2)))
    out = {}
    for seed in seeds:
        cen = tuple(np.random.default_rng(seed).uniform(0.3, 0.7, 2) * size)
        for a in amplitudes:
            ill = dict(amplitude=a, center=cen, sigma=30.0) if a else None
            out[seed, a] = syn.make_pair((size, size), rot, ppp=0.05, diameter=3.0,
                                         diameter_std=0.5, illumination=ill, seed=seed)
    return out


def coarse_comparison(*, size: int = 256, data: bool = True, peers: bool = True,
                      pairs: dict | None = None, patch_seeds=range(1110, 1120),
                      amplitudes=(0.0, 0.2, 0.35, 0.5, 0.6)) -> dict:
    """Default vs the previous default (:func:`previous_options`): EPE and CPU s.

    The robust section's pairs (Quénot k → k+2 against the straight-line truth)
    plus the held-out noisy pairs at 5 %, the patch pairs of :func:`patch_pairs`
    and the real recordings (median / 90th percentile difference to
    cross-correlation).
    """
    if pairs is None:
        pairs = dict(robust_pairs(size=size, data=data))
        for k, (name, fl) in enumerate(heldout_flows(size).items()):
            p = syn.make_pair((size, size), fl, ppp=0.05, diameter=3.0, diameter_std=0.5,
                              noise=5.0, seed=9000 + 10 * k + 1)
            pairs[f"{name}, 5 % noise (held out)"] = (p.im1, p.im2, p.u, p.v,
                                                     interior(p.u.shape, 14))
    alternatives = {"default": {}, "previous": previous_options}
    res = {"pairs": robust_comparison(pairs=pairs, peers=peers, alternatives=alternatives),
           "patches": {}, "real": {}}
    for (seed, a), p in patch_pairs(size=size, seeds=patch_seeds,
                                    amplitudes=amplitudes).items():
        sel = interior(p.u.shape)
        row = {}
        for label, opt in (("default", {}), ("previous", previous_options(p.im1, p.im2))):
            f, _ = _estimate(p.im1, p.im2, **opt)
            row[label] = _epe(f.u, f.v, p.u, p.v, sel)
        res["patches"][seed, a] = row
    print("patches", res["patches"], flush=True)
    from femflow import datasets
    if data and datasets.data_root(required=False) is not None:
        for name, a, b, cc, sel in real_crops():
            row = {}
            for label, opt in (("default", {}), ("previous", previous_options(a, b))):
                f, _ = _estimate(a, b, **opt)
                d = np.hypot(f.u - cc.u, f.v - cc.v)[sel]
                row[label] = (float(np.median(d)), float(np.percentile(d, 90)))
            res["real"][name] = row
            print(name, row, flush=True)
    return res


def coarse_markdown(res: dict) -> str:
    out = ["Mean endpoint error (px) of today's default and of the previous one (automatic "
           "depth ≥ 16 px, coarse levels with the finest level's λ and no brightness field); "
           "pyramid levels; CPU time ratio; OpenPIV windef in the same run.", ""]
    out += comparison_table(res["pairs"], "previous", levels=True)
    pt = res["patches"]
    if pt:
        seeds = sorted({k[0] for k in pt})
        amps = sorted({k[1] for k in pt if k[1]})
        out += [f"**Illumination patches** (rotation, max 8 px, σ = 30 px patch at a random "
                f"place of the middle, {len(seeds)} seeds {seeds[0]}–{seeds[-1]}): mean error "
                "over the seeds, worst seed, and seeds failed (error > 3× the same pair "
                "without the patch)", "",
                "| amplitude | default: mean / worst (px) | failed | previous: mean / worst "
                "(px) | failed |", "|---|---|---|---|---|"]
        for a in amps:
            cells = []
            for label in ("default", "previous"):
                e = np.array([pt[s, a][label] for s in seeds])
                ref = np.array([pt[s, 0.0][label] for s in seeds])
                cells.append(f" {e.mean():.4f} / {e.max():.4f} | {int((e > 3 * ref).sum())} |")
            out.append(f"| {int(round(100 * a))} % |" + "".join(cells))
        e0 = np.array([pt[s, 0.0]["default"] for s in seeds])
        out += ["", f"Without a patch: {e0.mean():.4f} px (default).", ""]
    if res["real"]:
        out += ["**Real recordings** — median / 90th percentile difference to femflow's "
                "cross-correlation (px, interior)", "", "| recording | default | previous |",
                "|---|---|---|"]
        for name, r in res["real"].items():
            out.append(f"| {name} | {r['default'][0]:.3f} / {r['default'][1]:.3f} | "
                       f"{r['previous'][0]:.3f} / {r['previous'][1]:.3f} |")
        out.append("")
    return "\n".join(out)


MARK_AUTO = "robustness-auto"
#: the λ sweep the automatic choice is compared with (contains the default 5·10⁻³)
AUTO_SWEEP = (1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 5e-2, 1e-1)


def _auto_row(im1, im2, ut, vt, sel, *, lambdas=AUTO_SWEEP, **kw) -> dict:
    """λ chosen by ``smoothness="auto"``, its error, the default's and the best of a sweep."""
    sweep, secs = {}, {}
    for lam in lambdas:
        f, t = _estimate(im1, im2, smoothness=lam, **kw)
        sweep[lam] = _epe(f.u, f.v, ut, vt, sel)
        secs[lam] = t
    f, t = _estimate(im1, im2, smoothness="auto", **kw)
    best = min(sweep, key=sweep.get)
    from femflow.estimators.horn_schunck import DEFAULT_SMOOTHNESS
    row = dict(chosen=f.info["smoothness"], auto=_epe(f.u, f.v, ut, vt, sel),
               default=sweep[DEFAULT_SMOOTHNESS], best_lambda=best, best=sweep[best],
               time_ratio=t / secs[DEFAULT_SMOOTHNESS], sweep=sweep)
    print({k: row[k] for k in ("chosen", "auto", "default", "best_lambda", "best",
                               "time_ratio")}, flush=True)
    return row


def auto_synthetic(*, size: int = 256) -> dict:
    """The robustness sweeps' pairs (same seeds as their tables) and the turbulence pair."""
    rows = {}
    t = flows.turbulence.cemagref_like_pair(seed=1403, n=size)
    rows["turbulence (cemagref-like, seed 1403)"] = _auto_row(t.im1, t.im2, t.u, t.v,
                                                              interior(t.u.shape))
    for n, seed in ((0.0, 1200), (5.0, 1200), (10.0, 1200), (20.0, 1200)):
        p = vortex_pair(size, 6.0, seed, noise=n)
        rows[f"noise {n:g} %"] = _auto_row(p.im1, p.im2, p.u, p.v, interior(p.u.shape, 14))
    for k, d in enumerate((1, 2, 4, 8, 16, 25)):
        p = vortex_pair(size, d, 1000 + k)
        rows[f"displacement {d} px"] = _auto_row(p.im1, p.im2, p.u, p.v,
                                                 interior(p.u.shape, 8 + int(d)))
    for dens in (0.01, 0.02, 0.05, 0.1):
        p = vortex_pair(size, 6.0, 1300, ppp=dens)
        rows[f"seeding {dens:g} ppp"] = _auto_row(p.im1, p.im2, p.u, p.v,
                                                  interior(p.u.shape, 14))
    return rows


def auto_data(quenot=("perfect", "noise10", "addrm10", "mixed20"),
              shifts=(96, 112, 128)) -> dict:
    """Every kind of pair with truth in ``$FEMFLOW_DATA`` (a subset of the cyl10 variants)."""
    return {name: _auto_row(*pair)
            for name, pair in third_party_pairs(quenot=quenot, shifts=shifts).items()}


def run_auto(*, size: int = 256, data: bool = True) -> dict:
    """The automatic-smoothness section (``python studies/robustness.py auto``)."""
    res = {}
    if data:
        from femflow import datasets
        if datasets.data_root(required=False) is not None:
            res["data"] = auto_data()
    res["synthetic"] = auto_synthetic(size=size)
    return res


def auto_markdown(res: dict) -> str:
    out = []
    allrows = []
    for key, title in (("data", "Pairs with truth in the benchmark data"),
                       ("synthetic", "Synthetic sets of this page (256², seeds 1000+) and the "
                                     "turbulence pair")):
        if key not in res:
            continue
        out += [f"**{title}** — mean endpoint error (px); best = best λ of the sweep "
                + ", ".join(f"{x:g}" for x in AUTO_SWEEP), "",
                "| pair | λ chosen | auto | default (5·10⁻³) | best λ | best | auto / best "
                "| default / best | time auto / default |", "|---" * 9 + "|"]
        for k, r in res[key].items():
            allrows.append(r)
            out.append(f"| {k} | {r['chosen']:.3g} | {r['auto']:.4f} | {r['default']:.4f} | "
                       f"{r['best_lambda']:g} | {r['best']:.4f} | {r['auto'] / r['best']:.2f} | "
                       f"{r['default'] / r['best']:.2f} | {r['time_ratio']:.2f} |")
        out.append("")
    if allrows:
        ga = np.exp(np.mean([np.log(r["auto"] / r["best"]) for r in allrows]))
        gd = np.exp(np.mean([np.log(r["default"] / r["best"]) for r in allrows]))
        wins = sum(r["auto"] < r["default"] for r in allrows)
        tr = np.median([r["time_ratio"] for r in allrows])
        out += [f"Over all {len(allrows)} pairs: error / best λ's error, geometric mean: "
                f"auto {ga:.3f}, default {gd:.3f}; auto better than the default on {wins}; "
                f"median time ratio auto / default {tr:.2f}.", ""]
    return "\n".join(out)


MARK_TVL1 = "robustness-tvl1"
#: scikit-image TV-L1 runs of the comparison (defaults, and the data weight the
#: thesis-replication tables also use)
TVL1_RUNS = {"TV-L1 (skimage)": {}, "TV-L1 attachment 100": dict(attachment=100.0)}


def third_party_pairs(quenot=("perfect", "noise10", "mixed10"), shifts=(96, 112, 128)) -> dict:
    """Every third-party pair with truth in ``$FEMFLOW_DATA``: name -> (im1, im2, u, v, sel).

    The FLUID DNS pair, the four Cai et al. (2019) pairs, the uniform shifts
    and the Quénot cyl10 frames 1 → 2 (their truth: :func:`quenot_truth`).
    Empty without the data.
    """
    from femflow import datasets

    if datasets.data_root(required=False) is None:
        return {}
    pairs = {}
    d = datasets.fluid_dns_pair()
    pairs["FLUID DNS turbulence"] = (d.im1, d.im2, d.u, d.v, interior(d.u.shape))
    for case in datasets.CAI2019_CASES:
        c = datasets.cai2019(case)
        pairs[f"Cai 2019 {case}"] = (c.im1, c.im2, c.u, c.v, c.mask & interior(c.u.shape))
    for n in shifts:
        c = datasets.uniform_shift(n)
        pairs[f"uniform shift {n / 32:g} px"] = (c.im1, c.im2, c.u, c.v, interior(c.u.shape))
    for var in quenot:
        q = datasets.quenot_cylinders(var, frames=(1, 2))
        ut, vt = quenot_truth(q.u, q.v, 1)
        pairs[f"Quénot cyl10 {var} 1→2"] = (q.im1, q.im2, ut, vt,
                                           q.mask & interior(q.mask.shape))
    return pairs


def tvl1_comparison(pairs: dict | None = None) -> dict:
    """Default H&S against scikit-image TV-L1 (:data:`TVL1_RUNS`) on third-party pairs."""
    from hs_common import tvl1

    pairs = third_party_pairs() if pairs is None else pairs
    rows = {}
    for name, (im1, im2, ut, vt, sel) in pairs.items():
        f, t = _estimate(im1, im2)
        row = {"femflow default": dict(epe=_epe(f.u, f.v, ut, vt, sel), seconds=t)}
        for label, kw in TVL1_RUNS.items():
            u, v, t = tvl1(im1, im2, **kw)
            row[label] = dict(epe=_epe(u, v, ut, vt, sel), seconds=t)
        rows[name] = row
        print(name, {k: round(r["epe"], 4) for k, r in row.items()}, flush=True)
    return rows


def tvl1_markdown(rows: dict) -> str:
    """The comparison table; ratio = femflow's error over the better TV-L1 run's."""
    labels = ["femflow default", *TVL1_RUNS]
    out = ["Mean endpoint error (px) on every third-party pair with truth; ratio: femflow's "
           "error over the better of the two TV-L1 runs (the issue asks ≤ 0.65).", "",
           "| pair | " + " | ".join(labels) + " | ratio |", "|---" * (len(labels) + 2) + "|"]
    ratios = []
    for name, row in rows.items():
        best = min(row[k]["epe"] for k in TVL1_RUNS)
        ratios.append(row["femflow default"]["epe"] / best)
        out.append(f"| {name} | " + " | ".join(f"{row[k]['epe']:.4f}" for k in labels)
                   + f" | {ratios[-1]:.2f} |")
    if ratios:
        out += ["", f"Geometric mean of the ratio: {np.exp(np.mean(np.log(ratios))):.2f}; "
                f"worst {max(ratios):.2f}; ≤ 0.65 on {sum(r <= 0.65 for r in ratios)} of "
                f"{len(ratios)} pairs."]
    return "\n".join(out) + "\n"


MARK_PARTNERS = "robustness-partners"
#: the ``partners`` section's estimates: the robust data term (an option) and the default
PARTNER_METHODS = {
    "femflow default": dict(),
    "default, robust_data=None": dict(robust_data=None),
}


def partner_pairs(*, size: int = 256, data: bool = True) -> dict:
    """Pairs whose particles do not all have a partner, and check pairs without that.

    Name -> ``(im1, im2, u, v, sel)``.  Particles replaced between the frames
    (``add_remove``) and out-of-plane motion in a Gaussian light sheet (10 px thick)
    on the sweeps' vortex drift (6 px) and the held-out flows, seeds 62000+ (the
    robust data term was chosen by hand on seed 61003, its first row); then the
    same drift without either, femflow's turbulence pair and the third-party pairs
    with truth (their Quénot variants include ``addrm10``: 10 % of the particles
    replaced).
    """
    shape = (size, size)
    drift = vortex_drift(size, 6.0)
    heldout = heldout_flows(size)
    sel = interior(shape, 14)
    pairs = {}

    def add(name, fl, seed, **kw):
        p = syn.make_pair(shape, fl, ppp=0.05, diameter=3.0, diameter_std=0.5, noise=2.0,
                          seed=seed, **kw)
        pairs[f"{name} (seed {seed})"] = (p.im1, p.im2, p.u, p.v, sel)

    add("vortex drift, 5 % replaced (chosen on)", drift, 61003, add_remove=5.0)
    for k, frac in enumerate((5.0, 10.0, 20.0)):
        add(f"vortex drift, {frac:g} % replaced", drift, 62001 + k, add_remove=frac)
    add("vortex pair, 10 % replaced", heldout["vortex pair"], 62011, add_remove=10.0)
    add("shear layer, 10 % replaced", heldout["shear layer"], 62012, add_remove=10.0)
    add("cellular flow, 10 % replaced", heldout["cellular flow"], 62013, add_remove=10.0)
    for k, dz in enumerate((1.0, 3.0)):
        add(f"vortex drift, out-of-plane {dz / 10:.0%} of the sheet", drift, 62021 + k,
            sheet_thickness=10.0, out_of_plane=dz)
    add("shear layer, out-of-plane 30 % of the sheet", heldout["shear layer"], 62023,
        sheet_thickness=10.0, out_of_plane=3.0)
    add("vortex drift, every particle kept", drift, 62031)
    t = flows.turbulence.cemagref_like_pair(seed=5001, n=size)
    pairs["own turbulence, seed 5001"] = (t.im1, t.im2, t.u, t.v, interior(t.u.shape))
    if data:
        pairs.update(third_party_pairs(quenot=("perfect", "noise10", "addrm10", "mixed10"),
                                       shifts=()))
    return pairs


def partners_comparison(pairs: dict | None = None, *, peers: bool = True,
                        methods: dict | None = None) -> dict:
    """The default (``robust_data=0.3``) and the same with the quadratic data term
    (``methods``: label -> options, :data:`PARTNER_METHODS` by default), and the
    correlation peers."""
    pairs = partner_pairs() if pairs is None else pairs
    rows = {}
    for name, (im1, im2, ut, vt, sel) in pairs.items():
        row = {}
        for label, kw in (PARTNER_METHODS if methods is None else methods).items():
            f, t = _estimate(im1, im2, clock=time.process_time, **kw)
            row[label] = dict(epe=_epe(f.u, f.v, ut, vt, sel), seconds=t)
        if peers:
            row.update(_peer_errors(im1, im2, ut, vt, sel, cc=True))
        rows[name] = row
        print(name, {k: round(r["epe"], 4) for k, r in row.items()}, flush=True)
    return rows


def partners_markdown(rows: dict, pairs=(("femflow default", "default, robust_data=None"),),
                      what: str = "the default (`robust_data=0.3`) over the same default "
                                  "with the quadratic data term, `robust_data=None`") -> str:
    """The table of :func:`partners_comparison`; ``pairs``: (robust, quadratic) columns
    whose ratio is given."""
    cols = list(next(iter(rows.values())))
    multi = len(pairs) > 1
    heads = [f"{a} / {b}" if multi else "robust / quadratic" for a, b in pairs]
    out = ["Mean endpoint error (px), interior (synthetic: 256², 0.05 ppp, 3 ± 0.5 px, 2 % "
           "noise, 14-px border; third-party pairs as in the TV-L1 table).  \"robust / "
           f"quadratic\": {what} (CPU time ratio in brackets).", "",
           "| pair | " + " | ".join(cols + heads) + " |",
           "|---" * (len(cols) + len(heads) + 1) + "|"]
    ratios = [[] for _ in pairs]
    for name, r in rows.items():
        cells = []
        for k, (a, b) in enumerate(pairs):
            ra, rb = r[a], r[b]
            ratios[k].append(ra["epe"] / rb["epe"])
            cells.append(f"{ra['epe'] / rb['epe']:.2f} ({ra['seconds'] / rb['seconds']:.2f})")
        out.append(f"| {name} | " + " | ".join([f"{r[c]['epe']:.4f}" for c in cols] + cells)
                   + " |")
    out.append("")
    for (a, b), q in zip(pairs, ratios, strict=True):
        g = float(np.exp(np.mean(np.log(q))))
        label = f"{a} / {b}" if multi else "robust / quadratic"
        out.append(("* " if multi else "") + f"Geometric mean of {label}: {g:.3f}; range "
                   f"{min(q):.3f}–{max(q):.3f}; lower on {sum(x < 1 for x in q)} of "
                   f"{len(q)} pairs.")
    return "\n".join(out).rstrip() + "\n"


#: the other dense methods that share the driver, with and without the robust data term
PARTNER_DENSE_METHODS = {
    "div-curl": dict(method="div-curl"),
    "div-curl, robust_data=None": dict(method="div-curl", robust_data=None),
    "second order": dict(method="second-order"),
    "second order, robust_data=None": dict(method="second-order", robust_data=None),
}
MARK_PARTNERS_DENSE = "robustness-partners-dense"


def partners_dense() -> dict:
    """The partner pairs for div-curl and second order with and without the robust term."""
    return partners_comparison(methods=PARTNER_DENSE_METHODS, peers=False)


def partners_dense_markdown(rows: dict) -> str:
    return partners_markdown(
        rows, pairs=(("div-curl", "div-curl, robust_data=None"),
                     ("second order", "second order, robust_data=None")),
        what="each method's default (`robust_data=0.3`) over the same with the quadratic "
             "data term (`robust_data=None`)")


MARK_PARTNERS_REAL = "robustness-partners-real"
MARK_PARTNERS_NOISE = "robustness-partners-noise"


def partners_noise() -> dict:
    """The held-out noisy pairs (:func:`noise_heldout`) with and without the robust term."""
    return noise_heldout(methods=PARTNER_METHODS)


def partners_real(names=None) -> dict:
    """The real recordings with and without the robust data term (against correlation)."""
    return real_recordings(names, methods=PARTNER_METHODS)


def partners_real_markdown(rows: dict) -> str:
    cols = list(next(iter(rows.values())))
    out = ["Real recordings: endpoint difference to femflow's cross-correlation (median / "
           "90th percentile, px, interior) and mean confidence.", "",
           "| recording | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        out.append(f"| {name} | " + " | ".join(
            f"{r[c]['median']:.3f} / {r[c]['p90']:.3f} (c {r[c]['confidence']:.2f})"
            for c in cols) + " |")
    return "\n".join(out) + "\n"


#: sections run by ``python studies/robustness.py NAME``: (run, docs marker, table)
SECTIONS = {
    "partners": (partners_comparison, MARK_PARTNERS, partners_markdown),
    "partners-real": (partners_real, MARK_PARTNERS_REAL, partners_real_markdown),
    "partners-noise": (partners_noise, MARK_PARTNERS_NOISE, noise_markdown),
    "partners-dense": (partners_dense, MARK_PARTNERS_DENSE, partners_dense_markdown),
    "auto": (run_auto, MARK_AUTO, auto_markdown),
    "noise": (noise_heldout, MARK_NOISE, noise_markdown),
    "warps": (warps_comparison, MARK_WARPS, warps_markdown),
    "robust": (robust_comparison, MARK_ROBUST, robust_markdown),
    "coarse": (coarse_comparison, MARK_COARSE, coarse_markdown),
    "motion": (quenot_motion_check, MARK_MOTION, motion_markdown),
    "masks": (run_masks, MARK_MASKS, masks_markdown),
    "wall-cue": (wall_cue, MARK_WALL_CUE, wall_cue_markdown),
    "stokes-masks": (run_stokes_masks, MARK_STOKES_MASKS, stokes_masks_markdown),
    "tvl1": (tvl1_comparison, MARK_TVL1, tvl1_markdown),
}


def floor_figure(doc: Path) -> None:
    """The error maps of :func:`floor_diagnosis` (docs/figures/robustness_floor.png)."""
    import matplotlib.pyplot as plt

    result = floor_diagnosis()
    fig, axes = plt.subplots(2, 3, figsize=(11, 7), constrained_layout=True)
    for i, (nz, row) in enumerate(result.items()):
        for j, (label, r) in enumerate(row.items()):
            ax = axes[i, j]
            im = ax.imshow(r["error"], vmin=0, vmax=0.1, cmap="magma")
            ax.set_title(f"{label}, {nz} noise: {r['epe']:.4f} px", fontsize=9)
            ax.set_axis_off()
            print(nz, label, {k: v for k, v in r.items() if k != "error"})
    fig.colorbar(im, ax=axes, shrink=0.6, label="endpoint error (px)")
    fig.savefig(doc.parent / "figures" / "robustness_floor.png", dpi=80)


if __name__ == "__main__":
    doc = Path(__file__).resolve().parents[1] / "docs" / "robustness.md"
    name = sys.argv[1] if len(sys.argv) == 2 else None
    if name == "floor":
        floor_figure(doc)
    else:
        fn, mark, table = SECTIONS.get(name, (run, MARK, to_markdown))
        text = table(fn())
        write_section(doc, mark, text)
        print(text)
