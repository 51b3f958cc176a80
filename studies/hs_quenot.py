"""Horn–Schunck on the Quénot two-cylinder pairs (thesis Table 4.2) and other ground-truth pairs.

Problem
-------
Thesis §4.1.4, Table 4.2: the three H&S variants (R; R+S; R+S+B; λ = 5·10⁻³,
μ = 10, 5 resolution × 9 scale-space levels) on the Quénot et al. (1998)
synthetic two-cylinder pair (800 × 400, mean 7.58 px/frame, max ≈ 13.5 px),
10 variants (perfect; noise 5/10/20 %; particles added/removed 5/10/20 %;
both "mixed" 5/10/20 %), angular error (°) and |Δu| (px), mean ± std, over
the fluid (cylinders masked).  Thesis figures, |Δu| perfect: DPIV 32 0.55,
DPIV 48 0.87, H&S R 0.58, H&S R+S 0.06, H&S R+S+B 0.06 px; noise 20 %:
3.11 / 2.06 / 1.93 / 0.25 / 0.25 px (see :data:`THESIS`).

Peers run in the same process on the same frames: scikit-image TV-L1
(default parameters, and attachment = 100 — the default data weight 15 is
tuned for natural images and fails on particle images; its (row, col)
output is mapped to (u, v), checked on a uniform shift) and OpenPIV windef
(64→32→16 px windows, 50 % overlap, window deformation) with femflow's
DPIV 32 / DPIV 48 columns, all through ``correlation_openpiv.dpiv_columns``.
The same columns are computed for the Cai et al. (2019) pairs (backstep,
SQG, cylinder, uniform; 256²) and the FLUID DNS turbulence pair (256²),
which have no thesis figures.

All data come from $FEMFLOW_DATA (quenot-cylinders, cai2019,
fluid-dns-turbulence); without it :func:`run` raises DataUnavailable.

``python studies/hs_quenot.py`` writes its sections of docs/horn_schunck.md.
"""

from __future__ import annotations

import logging
import sys
import warnings
from pathlib import Path

import femflow as ff
from femflow.estimators.coarse_to_fine import backwarp_midpoint

sys.path.insert(0, str(Path(__file__).resolve().parent))
from correlation_openpiv import dpiv_columns  # noqa: E402
from hs_common import (  # noqa: E402
    DOCS,
    errors,
    pm,
    run_hs,
    tvl1,
    tvl1_convention,
    variants,
    write_section,  # noqa: E402
)

log = logging.getLogger(__name__)

MARK = "hs_quenot"
MARK_OTHER = "hs_benchmarks"

QUENOT = ff.datasets.QUENOT_VARIANTS
CAI = ("backstep", "SQG", "cylinder", "uniform")

#: Thesis Table 4.2 (mean, std), transcribed from the OCR text.  The H&S R
#: column has no angular error in the thesis; the add/rm 5 % row is not in it.
THESIS = {
    "perfect": {"DPIV 32": ((5.95, 13.9), (0.55, 0.94)), "DPIV 48": ((9.35, 18.3), (0.87, 1.46)),
                "H&S R": (None, (0.58, 1.67)), "H&S R+S": ((0.57, 1.85), (0.06, 0.09)),
                "H&S R+S+B": ((0.58, 1.92), (0.06, 0.09))},
    "noise05": {"DPIV 32": ((6.49, 14.6), (0.61, 1.18)), "DPIV 48": ((9.69, 19.0), (0.86, 1.49)),
                "H&S R": (None, (0.76, 1.88)), "H&S R+S": ((0.77, 1.95), (0.09, 0.09)),
                "H&S R+S+B": ((0.77, 1.98), (0.08, 0.09))},
    "noise10": {"DPIV 32": ((8.75, 17.9), (0.77, 1.57)), "DPIV 48": ((10.8, 20.0), (0.91, 1.59)),
                "H&S R": (None, (0.98, 2.12)), "H&S R+S": ((1.15, 2.25), (0.13, 0.10)),
                "H&S R+S+B": ((1.12, 2.25), (0.13, 0.10))},
    "noise20": {"DPIV 32": ((35.0, 35.5), (3.11, 4.14)), "DPIV 48": ((31.0, 30.4), (2.06, 2.88)),
                "H&S R": (None, (1.93, 2.76)), "H&S R+S": ((2.16, 3.37), (0.25, 0.19)),
                "H&S R+S+B": ((2.09, 3.28), (0.25, 0.24))},
    "addrm10": {"DPIV 32": ((5.94, 13.5), (0.55, 0.93)), "DPIV 48": ((9.52, 18.5), (0.87, 1.47)),
                "H&S R": (None, (0.72, 1.86)), "H&S R+S": ((0.61, 1.88), (0.07, 0.09)),
                "H&S R+S+B": ((0.62, 1.92), (0.07, 0.09))},
    "addrm20": {"DPIV 32": ((6.11, 14.2), (0.56, 0.99)), "DPIV 48": ((9.77, 19.2), (0.88, 1.52)),
                "H&S R": (None, (1.36, 2.56)), "H&S R+S": ((0.77, 2.06), (0.09, 0.10)),
                "H&S R+S+B": ((0.76, 2.09), (0.08, 0.10))},
    "mixed05": {"DPIV 32": ((6.40, 14.4), (0.60, 1.12)), "DPIV 48": ((9.59, 19.0), (0.86, 1.51)),
                "H&S R": (None, (0.60, 1.67)), "H&S R+S": ((0.81, 1.98), (0.09, 0.09)),
                "H&S R+S+B": ((0.80, 2.01), (0.09, 0.09))},
    "mixed10": {"DPIV 32": ((10.2, 19.6), (0.91, 1.89)), "DPIV 48": ((11.3, 20.8), (0.93, 1.66)),
                "H&S R": (None, (0.98, 2.12)), "H&S R+S": ((1.22, 2.33), (0.14, 0.10)),
                "H&S R+S+B": ((1.18, 2.32), (0.13, 0.10))},
    "mixed20": {"DPIV 32": ((40.8, 34.5), (3.73, 4.39)), "DPIV 48": ((38.3, 29.7), (2.49, 3.19)),
                "H&S R": (None, (1.02, 1.98)), "H&S R+S": ((2.41, 3.72), (0.31, 0.51)),
                "H&S R+S+B": ((2.36, 3.73), (0.32, 0.58))},
}

HS_COLUMNS = ("H&S R", "H&S R+S", "H&S R+S+B", "H&S R+S+B frame-1")
PEER_COLUMNS = ("TV-L1 (skimage)", "TV-L1 attachment 100", "OpenPIV windef", "DPIV 32",
                "DPIV 48")
#: scikit-image TV-L1 runs: its defaults (tuned for natural images) and a data weight
#: fitted to particle images (Quénot perfect |Δu|: 3.57 px with defaults, 0.24 px with 100)
TVL1_RUNS = {"TV-L1 (skimage)": {}, "TV-L1 attachment 100": dict(attachment=100.0)}


def evaluate_pair(pair, *, hs: dict, peers: bool = True) -> dict:
    """All columns for one pair: column -> errors dict (+ ``time`` s).

    Each H&S variant is run once with ``backwarp=False``; its midpoint field
    gives the column ``name`` and the same field moved to the frame-1 grid
    (:func:`backwarp_midpoint`, what ``backwarp=True`` does) ``name + " frame-1"``.
    """
    out = {}
    mask = pair.mask
    for name, opts in hs.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            flow, sec = run_hs(pair.im1, pair.im2, dict(opts, backwarp=False))
        meta = {"time": sec, "converged": bool(flow.info["converged"]),
                "levels": int(flow.info["levels"])}
        out[name] = errors(flow.u, flow.v, pair.u, pair.v, mask) | meta
        ub, vb = backwarp_midpoint(flow.u, flow.v)
        out[name + " frame-1"] = errors(ub, vb, pair.u, pair.v, mask) | meta
        log.info("%s %s: %.3f px midpoint, %.3f px frame-1 (%.1f s)", pair.name, name,
                 out[name]["endpoint_mean"], out[name + " frame-1"]["endpoint_mean"], sec)
    if peers:
        for col, kw in TVL1_RUNS.items():
            u, v, sec = tvl1(pair.im1, pair.im2, **kw)
            out[col] = errors(u, v, pair.u, pair.v, mask) | {"time": sec}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            cols = dpiv_columns(pair)
        for k in ("OpenPIV windef", "DPIV 32", "DPIV 48"):
            if k in cols:
                c = cols[k]
                out[k] = {kk: float(c[kk]) for kk in ("angular_mean", "angular_std",
                                                      "endpoint_mean", "endpoint_std",
                                                      "relative_l1", "rms", "time") if kk in c}
        log.info("%s peers: TV-L1 %.3f px, OpenPIV %.3f px", pair.name,
                 out["TV-L1 (skimage)"]["endpoint_mean"],
                 out.get("OpenPIV windef", {}).get("endpoint_mean", float("nan")))
    return out


def run(*, quenot: tuple = QUENOT, cai: tuple = CAI, dns: bool = True, scale_space: int = 9,
        max_displacement: float | None = 14.0, peers: bool = True, frames=(1, 2),
        check_frames=(0, 1)) -> dict:
    """Table 4.2 columns (measured) for the Quénot variants and the other truth pairs.

    Parameters
    ----------
    quenot : tuple of str
        Quénot variants (``ff.datasets.QUENOT_VARIANTS``).
    cai : tuple of str
        Cai et al. (2019) cases.
    dns : bool
        Include the FLUID DNS turbulence pair.
    scale_space : int
        Scale-space steps of R+S and R+S+B (thesis: 9).
    max_displacement : float or None
        Pyramid-depth hint for the Quénot pairs (max ≈ 13.5 px); the 256²
        pairs use the estimator's default.
    peers : bool
        Run TV-L1 and the OpenPIV/DPIV columns.
    frames : (int, int)
        Quénot frame pair (see the module notes: 1 → 2 matches the truth,
        0 → 1 does not).
    check_frames : (int, int) or None
        An extra H&S-only row "perfect, frames i→j" (evidence for the choice).

    Returns
    -------
    dict
        ``{"quenot": {variant: columns}, "other": {name: columns},
        "tvl1_convention": dict, "settings": dict}``.
    """
    res = {"quenot": {}, "other": {},
           "settings": dict(scale_space=scale_space, max_displacement=max_displacement,
                            frames=tuple(frames))}
    if peers:
        res["tvl1_convention"] = tvl1_convention()
    hs_q = variants(scale_space, max_displacement=max_displacement)
    for name in quenot:
        res["quenot"][name] = evaluate_pair(ff.datasets.quenot_cylinders(name, frames=frames),
                                            hs=hs_q, peers=peers)
    if check_frames is not None and tuple(check_frames) != tuple(frames) and "perfect" in quenot:
        res["quenot"][f"perfect, frames {check_frames[0]}→{check_frames[1]}"] = evaluate_pair(
            ff.datasets.quenot_cylinders("perfect", frames=check_frames), hs=hs_q, peers=False)
    hs_o = variants(scale_space)
    for case in cai:
        pair = ff.datasets.cai2019(case)
        res["other"][f"Cai 2019 {case}"] = evaluate_pair(pair, hs=hs_o, peers=peers)
    if dns:
        res["other"]["FLUID DNS"] = evaluate_pair(ff.datasets.fluid_dns_pair(), hs=hs_o,
                                                  peers=peers)
    return res


def _thesis_cell(case: str, col: str, which: int) -> str:
    t = THESIS.get(case, {}).get(col)
    if t is None or t[which] is None:
        return "—"
    m, s = t[which]
    return f"{m:.2f} ± {s:.2f}"


def _table(rows: dict, key: str, title: str, *, thesis: bool) -> list[str]:
    cols = [c for c in HS_COLUMNS + PEER_COLUMNS if any(c in r for r in rows.values())]
    out = [f"{title}", "", "| case | " + " | ".join(cols) + " |",
           "|---|" + "---|" * len(cols)]
    for case, r in rows.items():
        out.append(f"| {case} | " + " | ".join(pm(r.get(c), key) for c in cols) + " |")
        if thesis and case in THESIS:
            which = 0 if key == "angular" else 1
            out.append("| *thesis* | " + " | ".join(
                f"*{_thesis_cell(case, c, which)}*" if c in THESIS[case] else ""
                for c in cols) + " |")
    return out + [""]


def _times(rows: dict) -> list[str]:
    cols = [c for c in HS_COLUMNS + PEER_COLUMNS
            if any(c in r for r in rows.values()) and not c.endswith("frame-1")]
    out = ["Wall time (s, this run, loaded 2-core machine):", "",
           "| case | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for case, r in rows.items():
        out.append(f"| {case} | " + " | ".join(
            f"{r[c]['time']:.1f}" if c in r and "time" in r[c] else "—" for c in cols) + " |")
    return out + [""]


def to_markdown(res: dict) -> tuple[str, str]:
    """The Quénot section and the other-pairs section of docs/horn_schunck.md."""
    s = res["settings"]
    head = [f"Settings: λ = 5·10⁻³, μ = 10 (R+S+B), scale_space = {s['scale_space']} "
            f"(R: 0), max_displacement = {s['max_displacement']} px (Quénot), one warp per "
            f"step; Quénot frames {s['frames'][0]}→{s['frames'][1]}. H&S columns: the "
            "midpoint field of the symmetric data term (what the Eulerian truth describes, "
            "see notes); 'frame-1': the same field back-warped to the frame-1 grid. "
            "TV-L1: scikit-image defaults, and with attachment = 100; OpenPIV windef "
            "64→32→16 px, 50 % overlap; "
            "DPIV 32/48: femflow single-pass correlation. Thesis figures in "
            "*italics* under each measured row (DPIV from Quénot et al. 1998).", ""]
    if "tvl1_convention" in res:
        c = res["tvl1_convention"]
        head += [f"TV-L1 convention check (uniform shift {c['true']}): median (u, v) = "
                 f"({c['u']:.3f}, {c['v']:.3f}) px.", ""]
    q = head[:]
    if res["quenot"]:
        q += _table(res["quenot"], "angular", "Angular error (°, mean ± std):", thesis=True)
        q += _table(res["quenot"], "endpoint", "Endpoint error (px, mean ± std):", thesis=True)
        q += _times(res["quenot"])
    o = []
    if res["other"]:
        o += ["Same columns on the Cai et al. (2019) pairs and the FLUID DNS pair (256², "
              "whole image, no thesis figures; estimator's default pyramid depth):", ""]
        o += _table(res["other"], "endpoint", "Endpoint error (px, mean ± std):", thesis=False)
        o += _table(res["other"], "angular", "Angular error (°, mean ± std):", thesis=False)
        o += _times(res["other"])
    return "\n".join(q) + "\n", "\n".join(o) + "\n"


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    result = run()
    text_q, text_o = to_markdown(result)
    write_section(DOCS, MARK, text_q)
    write_section(DOCS, MARK_OTHER, text_o)
    print(text_q)
    print(text_o)
