"""femflow's cross-correlation PIV verified against OpenPIV's windef (thesis §2.2.1).

Problem
-------
femflow ships its own FFT cross-correlation baseline so that studies can
compare methods on identical pre-processing.  This study checks it against
the reference open-source implementation, OpenPIV (``openpiv.windef``),
run with the *same* settings: normalised circular correlation, window
sizes/overlaps, Gaussian three-point fit, symmetric window deformation with
cubic B-splines, normalised median test (threshold 2, ε = 0.2 px as OpenPIV
hard-codes) with replacement, same window positions (femflow
``center=False``).

1. Agreement: endpoint difference ``|d_femflow − d_OpenPIV|`` of the vector
   grids (median and 95th percentile) on OpenPIV's bundled real pairs
   (``openpiv/data/test1``, ``test2``, ``test3``, ``test5``) and on synthetic
   pairs.
2. Ground truth (synthetic pairs from :func:`femflow.imaging.synthetic.make_pair`):
   RMS/mean endpoint error of both, on the vector grid, against the truth at
   the trajectory midpoint the vectors belong to.
3. Thesis Table 4.2 (Quénot two-cylinder pair, 10 variants) and the
   VSJ-like Table 4.1 cases: columns DPIV 32, DPIV 48 (single pass), femflow
   multi-pass (64→32→16, 50 %, deformation) and OpenPIV windef (same),
   via :func:`dpiv_columns`.  Thesis reference (Table 4.2, perfect case):
   DPIV 32 |Δu| = 0.55 px, angle 5.95°; DPIV 48 0.87 px, 9.35°
   (numbers of Quénot et al. 1998); noise 20 %: 3.11 / 2.06 px.

Conventions: OpenPIV's ``simple_multipass`` returns ``v`` with y pointing
*up* (``tools.transform_coordinates``) while its arrays stay in image row
order; we use ``v_image = −v_OpenPIV``. OpenPIV labels window centres at
``start + n/2``; the true centre of pixels ``start … start+n−1`` is ``start
+ (n−1)/2`` (femflow's label). Both measure the same windows and are
compared index by index, at the true window centres. Caveat: in multi-pass
runs OpenPIV builds its predictor from its labels, which shifts the
predictor by half a pixel; on a solid-body rotation (noise-free, 256²,
64→32→16) OpenPIV's interior RMS error is 0.032 px at the true centres and
0.026 px at its labels (femflow: 0.024 px at the true centres), and femflow
agrees better with OpenPIV after interpolating to the labels there (median
0.021 → 0.005 px) — but not on the real pairs test1/test5 (0.011 → 0.019 px,
0.0008 → 0.0055 px), so no shift is applied.

Dense fields for the error tables: both vector grids are interpolated to
the pixels with the same routine (bicubic spline, then moved from the
trajectory midpoint to frame 1) so that only the vectors differ.
"""

from __future__ import annotations

import contextlib
import io
import time
from importlib import resources
from pathlib import Path

import numpy as np

import femflow as ff
from femflow.estimators import correlation as cc

MARK = "correlation_openpiv"

#: OpenPIV's bundled real pairs used here
BUNDLED = {
    "test1": ("test1", "exp1_001_a.bmp", "exp1_001_b.bmp"),
    "test2": ("test2", "2image_00.tif", "2image_01.tif"),
    "test3": ("test3", "pair_4_frame_0.jpg", "pair_4_frame_1.jpg"),
    "test5": ("test5", "Pattern_1_A.tif", "Pattern_1_B.tif"),
}

#: Thesis Table 4.1 (VSJ standard images): mean/max displacement, particles, d, σ_d, out-of-plane
VSJ_CASES = {
    "01": dict(mean=7.4, n=4000, d=5.0, sd=1.4, oop=0.017),
    "02": dict(mean=22.0, n=4000, d=5.0, sd=1.4, oop=0.058),
    "03": dict(mean=2.5, n=4000, d=5.0, sd=1.4, oop=0.006),
    "04": dict(mean=7.4, n=10000, d=5.0, sd=1.4, oop=0.017),
    "05": dict(mean=7.4, n=1000, d=5.0, sd=1.4, oop=0.017),
    "06": dict(mean=7.4, n=4000, d=5.0, sd=0.0, oop=0.017),
    "07": dict(mean=7.4, n=4000, d=10.0, sd=4.0, oop=0.017),
    "08": dict(mean=7.4, n=4000, d=5.0, sd=1.4, oop=0.170),
}

QUENOT_VARIANTS = ("perfect", "noise05", "noise10", "noise20", "addrm10", "addrm20",
                   "mixed05", "mixed10", "mixed20")


# --------------------------------------------------------------------------- the two codes
def openpiv_windef(im1, im2, *, window_sizes=(64, 32, 16), overlaps=None,
                   peak_fit: str = "gaussian", median_threshold: float = 2.0) -> dict:
    """Run OpenPIV's ``windef.simple_multipass``; vectors in femflow's axes.

    Returns
    -------
    dict
        ``x, y`` (ny, nx) true window centres (px), ``u, v`` (px/frame, y
        down), ``valid`` (not replaced), ``time`` (s).
    """
    from openpiv import windef
    from openpiv.settings import PIVSettings

    ws = tuple(int(w) for w in np.atleast_1d(window_sizes))
    ov = tuple(w // 2 for w in ws) if overlaps is None else tuple(
        int(o) for o in np.atleast_1d(overlaps))
    s = PIVSettings()
    s.windowsizes, s.overlap, s.num_iterations = ws, ov, len(ws)
    s.subpixel_method = peak_fit
    s.correlation_method, s.normalized_correlation = "circular", True
    s.sig2noise_method, s.sig2noise_validate = "peak2peak", False
    s.median_normalized, s.median_threshold, s.median_size = True, median_threshold, 1
    s.std_threshold = 1e9
    s.min_max_u_disp = s.min_max_v_disp = (-1e9, 1e9)
    s.deformation_method, s.interpolation_order = "symmetric", 3
    s.show_plot = s.show_all_plots = False
    a = np.asarray(im1, dtype=np.float64)
    b = np.asarray(im2, dtype=np.float64)
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # OpenPIV prints per pass
        _, _, u, v, flags = windef.simple_multipass(a, b, s)
    t = time.perf_counter() - t0
    r0, c0 = cc.window_grid(a.shape, ws[-1], ov[-1], center=False)
    x, y = np.meshgrid(c0 + 0.5 * (ws[-1] - 1), r0 + 0.5 * (ws[-1] - 1))
    return dict(x=x, y=y, u=np.asarray(u, float), v=-np.asarray(v, float),
                valid=~np.asarray(flags, bool), time=t, midpoint=len(ws) > 1)


def femflow_cc(im1, im2, *, window_sizes=(64, 32, 16), overlaps=None, peak_fit="gaussian",
               median_threshold: float = 2.0, **extra) -> dict:
    """femflow's estimator with OpenPIV-identical settings; same keys as :func:`openpiv_windef`."""
    t0 = time.perf_counter()
    flow = ff.estimate(im1, im2, method="cross-correlation", window_sizes=window_sizes,
                       overlaps=overlaps, peak_fit=peak_fit, median_threshold=median_threshold,
                       median_epsilon=0.2, center=False, **extra)
    t = time.perf_counter() - t0
    vec = flow.info["vectors"]
    return dict(x=vec["x"], y=vec["y"], u=vec["u"], v=vec["v"], valid=vec["valid"], time=t,
                midpoint=vec["time_reference"] == "midpoint", flow=flow)


def dense(res: dict, shape) -> tuple[np.ndarray, np.ndarray]:
    """Vector grid -> frame-1 pixel grid, the same routine for both codes."""
    h, w = shape
    rows, cols = np.arange(h, dtype=float), np.arange(w, dtype=float)
    xc, yc = res["x"][0], res["y"][:, 0]
    ud = cc.grid_to_pixels(xc, yc, res["u"], cols, rows)
    vd = cc.grid_to_pixels(xc, yc, res["v"], cols, rows)
    if res["midpoint"]:
        ud, vd = cc.midpoint_to_frame1(ud, vd)
    return ud, vd


def agreement(a: dict, b: dict) -> dict:
    """Median / 95th percentile / max of the endpoint difference of two vector grids.

    ``a`` is interpolated to ``b``'s vector positions when they differ.
    """
    if a["u"].shape != b["u"].shape:
        raise ValueError(f"vector grids differ: {a['u'].shape} vs {b['u'].shape}")
    ua, va = a["u"], a["v"]
    if not (np.allclose(a["x"], b["x"]) and np.allclose(a["y"], b["y"])):
        xa, ya, xb, yb = a["x"][0], a["y"][:, 0], b["x"][0], b["y"][:, 0]
        ua = cc.grid_to_pixels(xa, ya, ua, xb, yb)
        va = cc.grid_to_pixels(xa, ya, va, xb, yb)
    d = np.hypot(ua - b["u"], va - b["v"])
    both = a["valid"] & b["valid"]
    dv = d[both] if both.any() else np.array([np.nan])
    return dict(median=float(np.median(d)), p95=float(np.percentile(d, 95)),
                max=float(d.max()), n=int(d.size), frac_over_0p1=float(np.mean(d > 0.1)),
                median_valid=float(np.median(dv)), p95_valid=float(np.percentile(dv, 95)),
                n_valid=int(both.sum()), valid_a=float(a["valid"].mean()),
                valid_b=float(b["valid"].mean()))


def truth_at_midpoint(flow, x, y, *, midpoint: bool, iterations: int = 20):
    """True displacement of the trajectory whose midpoint (or start) is (x, y)."""
    if not midpoint:
        return flow.displacement(x, y)
    x1, y1 = x.astype(float).copy(), y.astype(float).copy()
    for _ in range(iterations):
        dx, dy = flow.displacement(x1, y1)
        x1, y1 = x - 0.5 * dx, y - 0.5 * dy
    return flow.displacement(x1, y1)


# --------------------------------------------------------------------------- data
def bundled_pairs(names=tuple(BUNDLED)) -> dict:
    """OpenPIV's bundled real pairs as float gray images."""
    out = {}
    for name in names:
        folder, fa, fb = BUNDLED[name]
        base = resources.files("openpiv") / "data" / folder
        out[name] = (ff.imaging.read_image(base / fa, as_gray=True),
                     ff.imaging.read_image(base / fb, as_gray=True))
    return out


def synthetic_cases(size: int = 256, seed: int = 0) -> dict:
    """Synthetic pairs with known truth: name -> (SyntheticPair, flow)."""
    from femflow.imaging.synthetic import make_pair

    c = (size - 1) / 2.0
    flows = {
        "uniform (3.3, -1.6)": ff.flows.Uniform(dx=3.3, dy=-1.6),
        "rotation 0.03 rad": ff.flows.Rotation(center=(c, c), rate=0.03),
        "Lamb-Oseen (max 5 px)": ff.flows.LambOseen(
            center=(c, c), circulation=5.0 * 2 * np.pi * (size / 6) / 0.638,
            core_radius=size / 6),
        "cellular ±4 px": ff.flows.Sinusoidal(amplitude=4.0, wavelength=size / 2),
    }
    return {k: (make_pair((size, size), f, ppp=0.04, diameter=3.0, noise=2.0,
                          seed=seed + i), f)
            for i, (k, f) in enumerate(flows.items())}


def quenot_pair(variant: str):
    """Quénot two-cylinder pair (frames 0 → 1) with truth and mask."""
    return ff.datasets.quenot_cylinders(variant)


def vsj_like_pair(case: str, *, size: int = 256, seed: int = 0):
    """Synthetic pair with the particle parameters of VSJ standard case ``case`` (Table 4.1).

    The VSJ jet field is not available; a Lamb–Oseen vortex (core radius
    size/4, centred) scaled so that its mean displacement over the image
    equals the case's stands in (max/mean ≈ 1.6 versus 2.0 in the VSJ
    field).  Out-of-plane motion: the table's value × a 10 px light sheet
    per frame.
    """
    from femflow.imaging.synthetic import make_pair

    p = VSJ_CASES[case]
    c = (size - 1) / 2.0
    probe = ff.flows.LambOseen(center=(c, c), circulation=1.0, core_radius=size / 4)
    su, sv = probe.velocity_field((size, size))
    gamma = p["mean"] / float(np.hypot(su, sv).mean())
    flow = ff.flows.LambOseen(center=(c, c), circulation=gamma, core_radius=size / 4)
    pair = make_pair((size, size), flow, n_particles=p["n"], diameter=p["d"],
                     diameter_std=p["sd"], sheet_thickness=10.0, out_of_plane=10.0 * p["oop"],
                     noise=1.0, seed=seed)
    return pair, flow


# --------------------------------------------------------------------------- tables
def dpiv_columns(pair, *, openpiv: bool = True) -> dict:
    """The cross-correlation columns of the thesis' tables for one pair.

    Parameters
    ----------
    pair : object with ``im1, im2, u, v`` and optionally ``mask``
        E.g. :func:`femflow.datasets.quenot_cylinders` or a SyntheticPair.
    openpiv : bool, keyword-only
        Include the OpenPIV windef column (skipped if OpenPIV is missing).

    Returns
    -------
    dict
        column name -> :func:`femflow.metrics.summary` dict (dense field on
        the frame-1 grid over ``pair.mask``) plus ``time`` (s):
        ``"DPIV 32"``, ``"DPIV 48"`` (single pass, 50 % overlap, Gaussian
        fit, median test + replacement), ``"femflow multi-pass"``
        (64→32→16, 50 %, symmetric deformation) and ``"OpenPIV windef"``
        (identical multi-pass settings).
    """
    im1, im2 = pair.im1, pair.im2
    mask = getattr(pair, "mask", None)
    runs = {"DPIV 32": dict(window_sizes=(32,)), "DPIV 48": dict(window_sizes=(48,)),
            "femflow multi-pass": dict(window_sizes=(64, 32, 16))}
    out = {}
    for name, kw in runs.items():
        res = femflow_cc(im1, im2, **kw)
        ud, vd = dense(res, im1.shape)
        out[name] = ff.metrics.summary(ud, vd, pair.u, pair.v, mask=mask) | {"time": res["time"]}
    if openpiv:
        try:
            res = openpiv_windef(im1, im2, window_sizes=(64, 32, 16))
        except ImportError:
            return out
        ud, vd = dense(res, im1.shape)
        out["OpenPIV windef"] = ff.metrics.summary(ud, vd, pair.u, pair.v, mask=mask) | {
            "time": res["time"]}
    return out


def run(*, size: int = 256, real: tuple = tuple(BUNDLED), synthetic: bool = True,
        quenot: tuple = QUENOT_VARIANTS, vsj: tuple = tuple(VSJ_CASES),
        window_sizes=(64, 32, 16)) -> dict:
    """Agreement, ground-truth errors and the DPIV columns of Tables 4.2 / VSJ-like.

    Parameters
    ----------
    size : int
        Synthetic image size (px).
    real : tuple of str
        Bundled OpenPIV pairs to compare on.
    synthetic : bool
        Run the synthetic ground-truth comparison.
    quenot : tuple of str
        Quénot variants (needs $FEMFLOW_DATA; skipped when unset).
    vsj : tuple of str
        VSJ-like cases (Table 4.1 parameters).
    window_sizes : tuple of int
        Multi-pass windows for the agreement runs.
    """
    out: dict = {"agreement": {}, "truth": {}, "quenot": {}, "vsj": {}}
    for name, (a, b) in bundled_pairs(real).items():
        f = femflow_cc(a, b, window_sizes=window_sizes)
        o = openpiv_windef(a, b, window_sizes=window_sizes)
        out["agreement"][name] = agreement(f, o) | {"shape": a.shape, "t_femflow": f["time"],
                                                   "t_openpiv": o["time"]}
    if synthetic:
        for name, (pair, flow) in synthetic_cases(size).items():
            f = femflow_cc(pair.im1, pair.im2, window_sizes=window_sizes)
            o = openpiv_windef(pair.im1, pair.im2, window_sizes=window_sizes)
            out["agreement"][f"synthetic: {name}"] = agreement(f, o) | {
                "shape": pair.im1.shape, "t_femflow": f["time"], "t_openpiv": o["time"]}
            row = {}
            for label, res in (("femflow", f), ("OpenPIV", o)):
                ut, vt = truth_at_midpoint(flow, res["x"], res["y"], midpoint=res["midpoint"])
                ep = np.hypot(res["u"] - ut, res["v"] - vt)
                row[label] = dict(rms=float(np.sqrt(np.mean(ep**2))), mean=float(ep.mean()),
                                  p95=float(np.percentile(ep, 95)))
            out["truth"][name] = row
    if quenot:
        try:
            ff.datasets.data_root()
        except Exception as exc:  # noqa: BLE001 - report why the data part is skipped
            out["quenot_skipped"] = str(exc)
        else:
            for variant in quenot:
                out["quenot"][variant] = dpiv_columns(quenot_pair(variant))
    for case in vsj:
        pair, _ = vsj_like_pair(case, size=size)
        out["vsj"][case] = dpiv_columns(pair)
    return out


def _fmt_agreement(res: dict) -> list[str]:
    lines = ["| pair | size | vectors | median px | 95th pct px | > 0.1 px | "
             "valid in both | median (both valid) | 95th pct (both valid) | "
             "valid femflow / OpenPIV |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        lines.append(f"| {name} | {r['shape'][0]}×{r['shape'][1]} | {r['n']} | "
                     f"{r['median']:.4f} | {r['p95']:.4f} | "
                     f"{100 * r['frac_over_0p1']:.1f} % | {r['n_valid']} | "
                     f"{r['median_valid']:.4f} | {r['p95_valid']:.4f} | "
                     f"{100 * r['valid_a']:.0f} % / {100 * r['valid_b']:.0f} % |")
    return lines


def _fmt_columns(res: dict, key: str, title: str) -> list[str]:
    cols = list(next(iter(res.values())))
    lines = [f"| {title} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for case, r in res.items():
        if key == "angle":
            cells = [f"{r[c]['angular_mean']:.2f} ± {r[c]['angular_std']:.2f}" for c in cols]
        elif key == "disp":
            cells = [f"{r[c]['endpoint_mean']:.3f} ± {r[c]['endpoint_std']:.3f}" for c in cols]
        else:
            cells = [f"{100 * r[c]['relative_l1']:.2f} %" for c in cols]
        lines.append(f"| {case} | " + " | ".join(cells) + " |")
    return lines


def to_markdown(res: dict) -> str:
    """Markdown tables of :func:`run`'s result."""
    out = ["### Agreement with OpenPIV windef (identical settings, 64→32→16 px, 50 %)", "",
           "Endpoint difference |d_femflow − d_OpenPIV| of the vector grids.", ""]
    out += _fmt_agreement(res["agreement"])
    if res["truth"]:
        out += ["", "### Ground truth (synthetic, 256², ppp 0.04, d = 3 px, 2 % noise)", "",
                "Endpoint error on the vector grid against the truth at the trajectory "
                "midpoint, px.", "",
                "| flow | femflow RMS | OpenPIV RMS | femflow mean | OpenPIV mean | "
                "femflow 95 % | OpenPIV 95 % |", "|---|---|---|---|---|---|---|"]
        for name, r in res["truth"].items():
            f, o = r["femflow"], r["OpenPIV"]
            out.append(f"| {name} | {f['rms']:.4f} | {o['rms']:.4f} | {f['mean']:.4f} | "
                       f"{o['mean']:.4f} | {f['p95']:.4f} | {o['p95']:.4f} |")
    if res.get("quenot"):
        out += ["", "### Quénot two-cylinder pair (Table 4.2 columns), dense field, cylinders "
                "masked", "", "Angular error (°, mean ± std):", ""]
        out += _fmt_columns(res["quenot"], "angle", "case")
        out += ["", "Endpoint |Δu| (px, mean ± std):", ""]
        out += _fmt_columns(res["quenot"], "disp", "case")
    elif "quenot_skipped" in res:
        out += ["", f"Quénot part skipped: {res['quenot_skipped']}"]
    if res.get("vsj"):
        out += ["", "### VSJ-like cases (Table 4.1 particle parameters, Lamb–Oseen vortex)", "",
                "Relative L1 error (mean |Δu| / mean |u|):", ""]
        out += _fmt_columns(res["vsj"], "rel", "case")
        out += ["", "Endpoint |Δu| (px, mean ± std):", ""]
        out += _fmt_columns(res["vsj"], "disp", "case")
    return "\n".join(out) + "\n"


def write_section(doc: Path, mark: str, text: str) -> None:
    """Replace the block between ``<!-- BEGIN mark -->`` and ``<!-- END mark -->`` in ``doc``."""
    begin, end = f"<!-- BEGIN {mark} -->", f"<!-- END {mark} -->"
    body = doc.read_text() if doc.exists() else ""
    block = f"{begin}\n{text}{end}"
    if begin in body and end in body:
        pre, rest = body.split(begin, 1)
        _, post = rest.split(end, 1)
        body = pre + block + post
    else:
        body = body + ("\n" if body else "") + block + "\n"
    doc.write_text(body)


if __name__ == "__main__":
    result = run()
    doc = Path(__file__).resolve().parents[1] / "docs" / "correlation.md"
    write_section(doc, MARK, to_markdown(result))
    print(to_markdown(result))
