"""Benchmark data: file formats and loaders for the recordings used in the studies.

The data are *not* shipped with femflow.  Point the environment variable
``FEMFLOW_DATA`` at the benchmark folder (subfolders ``quenot-cylinders``,
``fluid-dns-turbulence``, ``cai2019``, ``uniform-shift``, ``real``); every
loader raises :class:`DataUnavailable` (a ``FileNotFoundError``) with that
instruction when it is missing.

Every loader returns a :class:`BenchmarkPair` in femflow's conventions:
x = column, y = row pointing down, ``u, v`` in px per frame interval at the
frame-1 pixel centres, ``mask`` True = fluid.  The conventions of the
truth files were checked by warping frame 2 back onto frame 1 with the
truth (tests/test_datasets.py):

* Quénot ``.uwo``: file values ``(U, V)`` → ``(u, v) = (0.1 U, −0.1 V)``
  (the file's y axis points up and its unit is 0.1 px); ``U = V = 100``
  marks the cylinders.
* FLUID ``.inr`` and Cai et al. ``.flo``: already (u, v) in px/frame, y down.
* uniform-shift ``disp_NNNa/b.bmp``: ``u = v = NNN/32`` px (positive).

Sources (cite them in results):

* Quénot, Pakleza & Kowalewski, Exp. Fluids 25:177–189 (1998),
  doi:10.1007/s003480050222.
* FLUID project / Cemagref DNS turbulence (Carlier 2005), via PyTyphoon (GPL-3.0).
* Cai, Zhou, Xu & Gao, Exp. Fluids 60:73 (2019) (research use only).
* OpenPIV example images (MIT).
* International PIV Challenge 2001/2003 (Stanislas, Okamoto, Kähler et al.);
  VSJ PIV-STD (Okamoto et al., Meas. Sci. Technol. 11:685, 2000);
  PIVTEC/ILA sample; Quénot et al. 1998 (freezing cavity).
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .imaging.io import read_image

__all__ = ["DataUnavailable", "BenchmarkPair", "data_root", "list_datasets",
           "read_uwo", "write_uwo", "read_flo", "write_flo", "read_inr", "write_inr",
           "quenot_cylinders", "fluid_dns_pair", "cai2019", "uniform_shift", "real",
           "QUENOT_VARIANTS", "CAI2019_CASES", "UNIFORM_SHIFTS", "REAL_DATASETS"]

log = logging.getLogger(__name__)

ENV_VAR = "FEMFLOW_DATA"
_MSG = f"set {ENV_VAR} to the benchmark data folder"


class DataUnavailable(FileNotFoundError):
    """The benchmark data folder (``$FEMFLOW_DATA``) or a file in it is missing."""


@dataclass
class BenchmarkPair:
    """An image pair from a benchmark, in femflow's conventions.

    Attributes
    ----------
    im1, im2 : (H, W) float64 in [0, 1]
    u, v : (H, W) float64 or None
        True displacement (px/frame, frame-1 grid); None without ground truth.
    mask : (H, W) bool
        True = fluid (where errors are to be measured).
    name : str
    meta : dict
        ``source`` (citation), ``files``, and notes.
    """

    im1: np.ndarray
    im2: np.ndarray
    u: np.ndarray | None
    v: np.ndarray | None
    mask: np.ndarray
    name: str
    meta: dict = field(default_factory=dict)


def data_root(required: bool = True) -> Path | None:
    """The benchmark data folder from ``$FEMFLOW_DATA``.

    Parameters
    ----------
    required : bool
        If True (default) raise :class:`DataUnavailable` when the variable is
        unset or not a folder; otherwise return None.
    """
    value = os.environ.get(ENV_VAR)
    if value and Path(value).is_dir():
        return Path(value)
    if not required:
        return None
    why = "is not set" if not value else f"= {value!r} is not a folder"
    raise DataUnavailable(f"benchmark data unavailable: {ENV_VAR} {why}; {_MSG}")


def _file(*parts) -> Path:
    p = data_root().joinpath(*parts)
    if not p.is_file():
        raise DataUnavailable(f"benchmark file missing: $FEMFLOW_DATA/{'/'.join(parts)}; {_MSG} "
                              "(a complete copy)")
    return p


# --------------------------------------------------------------------------- formats

#: Marker of obstacle pixels in Quénot's .uwo files.
UWO_OBSTACLE = 100.0
#: File units per px of displacement in .uwo files (and the y flip).
UWO_SCALE = 0.1


def read_uwo(path, *, return_mask: bool = False, raw: bool = False):
    """Read a Quénot ``.uwo`` velocity file.

    Format: big-endian float32; header ``[nx, ny, nx_valid, ny_valid, x0, y0]``
    then ``(U, V)`` pairs row by row.  ``U = V = 100`` marks obstacle pixels.

    Parameters
    ----------
    path : str or Path
    return_mask : bool, keyword-only
        Also return the fluid mask (False on obstacle pixels).
    raw : bool, keyword-only
        Return the file values (U, V) unconverted.

    Returns
    -------
    u, v : (ny, nx) float64
        femflow convention ``(0.1 U, −0.1 V)`` px/frame (y down), 0 on obstacles
        (unless ``raw``).
    mask : (ny, nx) bool, only with ``return_mask``.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f".uwo file not found: {p}")
    a = np.fromfile(p, dtype=">f4")
    if a.size < 6:
        raise ValueError(f"{p}: too short for a .uwo file ({a.size} floats)")
    nx, ny = int(a[0]), int(a[1])
    if a.size != 6 + 2 * nx * ny:
        raise ValueError(f"{p}: header says {nx}×{ny} vectors but the file holds "
                         f"{(a.size - 6) // 2}; not a .uwo file?")
    d = a[6:].reshape(ny, nx, 2).astype(np.float64)
    U, V = d[..., 0], d[..., 1]
    mask = ~((U == UWO_OBSTACLE) & (V == UWO_OBSTACLE))
    if raw:
        u, v = U.copy(), V.copy()
    else:
        u = np.where(mask, UWO_SCALE * U, 0.0)
        v = np.where(mask, -UWO_SCALE * V, 0.0)
    return (u, v, mask) if return_mask else (u, v)


def write_uwo(path, u, v, *, mask=None) -> None:
    """Write (u, v) in femflow's convention as a ``.uwo`` file (inverse of :func:`read_uwo`).

    ``mask`` False pixels are written as the obstacle marker (100, 100).
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if u.shape != v.shape or u.ndim != 2:
        raise ValueError(f"u and v must be 2-D of equal shape, got {u.shape}, {v.shape}")
    ny, nx = u.shape
    U, V = u / UWO_SCALE, -v / UWO_SCALE
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        U = np.where(m, U, UWO_OBSTACLE)
        V = np.where(m, V, UWO_OBSTACLE)
    head = np.array([nx, ny, nx, ny, 0, 0], dtype=">f4")
    body = np.stack([U, V], axis=-1).astype(">f4")
    with open(path, "wb") as f:
        f.write(head.tobytes())
        f.write(body.tobytes())


_FLO_TAG = 202021.25


def read_flo(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a Middlebury ``.flo`` file -> ``(u, v)`` (H, W) float64, px, y down.

    Format: little-endian float32 tag 202021.25, int32 width, int32 height,
    then interleaved float32 (u, v) row by row.  Values > 1e9 (Middlebury
    "unknown") are returned as NaN.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f".flo file not found: {p}")
    raw = p.read_bytes()
    if len(raw) < 12 or not np.isclose(np.frombuffer(raw[:4], "<f4")[0], _FLO_TAG):
        raise ValueError(f"{p}: not a Middlebury .flo file (bad tag)")
    w, h = (int(x) for x in np.frombuffer(raw[4:12], "<i4"))
    if len(raw) != 12 + 8 * w * h:
        raise ValueError(f"{p}: header says {w}×{h} but the file size does not match")
    f = np.frombuffer(raw[12:], "<f4").reshape(h, w, 2).astype(np.float64)
    f[np.abs(f) > 1e9] = np.nan
    return f[..., 0].copy(), f[..., 1].copy()


def write_flo(path, u, v) -> None:
    """Write ``(u, v)`` (H, W) as a Middlebury ``.flo`` file."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if u.shape != v.shape or u.ndim != 2:
        raise ValueError(f"u and v must be 2-D of equal shape, got {u.shape}, {v.shape}")
    h, w = u.shape
    with open(path, "wb") as f:
        f.write(np.array([_FLO_TAG], "<f4").tobytes())
        f.write(np.array([w, h], "<i4").tobytes())
        f.write(np.stack([u, v], axis=-1).astype("<f4").tobytes())


_INR_TYPES = {("float", 32): "f4", ("float", 64): "f8",
              ("unsigned fixed", 8): "u1", ("unsigned fixed", 16): "u2",
              ("unsigned fixed", 32): "u4", ("signed fixed", 8): "i1",
              ("signed fixed", 16): "i2", ("signed fixed", 32): "i4"}
_INR_BIG = {"sun", "sgi", "big"}


def read_inr(path) -> np.ndarray:
    """Read an INRIMAGE-4 file -> array ``(ZDIM, YDIM, XDIM)`` (``[..., VDIM]`` if VDIM > 1).

    The ASCII header (``#INRIMAGE-4#{`` … ``##}``) is a multiple of 256
    bytes; ``CPU=decm/pc/alpha`` is little-endian, ``sun/sgi`` big-endian.
    For the FLUID DNS truth the two planes are ``[u, v]`` in px/frame, y down.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f".inr file not found: {p}")
    raw = p.read_bytes()
    if not raw.startswith(b"#INRIMAGE-4#{"):
        raise ValueError(f"{p}: not an INRIMAGE-4 file")
    end = raw.find(b"##}")
    if end < 0:
        raise ValueError(f"{p}: INRIMAGE header not terminated by '##}}'")
    hlen = ((end + 4 + 255) // 256) * 256
    head = raw[:end].decode("ascii", "replace")
    kv = dict(re.findall(r"^(\w+)=(.*)$", head, flags=re.M))
    nx, ny = int(kv["XDIM"]), int(kv["YDIM"])
    nz, nv = int(kv.get("ZDIM", 1)), int(kv.get("VDIM", 1))
    typ = kv.get("TYPE", "float").strip()
    bits = int(re.match(r"\s*(\d+)", kv.get("PIXSIZE", "32")).group(1))
    if (typ, bits) not in _INR_TYPES:
        raise ValueError(f"{p}: unsupported INRIMAGE TYPE={typ!r} PIXSIZE={bits}")
    order = ">" if kv.get("CPU", "decm").strip().lower() in _INR_BIG else "<"
    dt = np.dtype(order + _INR_TYPES[(typ, bits)])
    n = nx * ny * nz * nv
    data = np.frombuffer(raw[hlen:hlen + n * dt.itemsize], dtype=dt)
    if data.size != n:
        raise ValueError(f"{p}: expected {n} samples after the header, found {data.size}")
    a = data.reshape(nz, ny, nx, nv).astype(np.float64)
    return a[..., 0] if nv == 1 else a


def write_inr(path, array) -> None:
    """Write ``(ZDIM, YDIM, XDIM)`` (or (Y, X)) data as little-endian float32 INRIMAGE-4."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise ValueError(f"array must be (Z, Y, X) or (Y, X), got shape {a.shape}")
    nz, ny, nx = a.shape
    head = (f"#INRIMAGE-4#{{\nXDIM={nx}\nYDIM={ny}\nZDIM={nz}\nVDIM=1\nTYPE=float\n"
            f"PIXSIZE=32 bits\nSCALE=2**0\nCPU=decm\n")
    head = head + "\n" * (-(len(head) + 4) % 256) + "##}\n"
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        f.write(a.astype("<f4").tobytes())


# --------------------------------------------------------------------------- loaders

QUENOT_VARIANTS = ("perfect", "noise05", "noise10", "noise20", "addrm05", "addrm10", "addrm20",
                   "mixed05", "mixed10", "mixed20")
CAI2019_CASES = {"backstep": "backstep_Re800_00001", "SQG": "SQG_00001",
                 "cylinder": "cylinder_Re150_00001", "uniform": "uniform_00001"}
#: Shifts NNN (u = v = NNN/32 px) present in uniform-shift/.
UNIFORM_SHIFTS = tuple(range(96, 129))
#: Real recordings: folder -> list of (frame-1 file, frame-2 file) pairs.
REAL_DATASETS = {
    "piv-challenge-2001-A": [("A001_1.tif", "A001_2.tif")],
    "piv-challenge-2001-B": [(f"B00{k}_1.tif", f"B00{k}_2.tif") for k in range(1, 7)],
    "piv-challenge-2003-A": [("A001a.tif", "A001b.tif")],
    "pivtec-vortex-pair": [("vortexPair_img1.tif", "vortexPair_img2.tif")],
    "quenot-freezing-cavity": [("ibox1046.pgm", "ibox1047.pgm"), ("ibox1274.pgm", "ibox1275.pgm")],
    "vsj-standard-01": [(f"piv01_{k}.bmp", f"piv01_{k + 1}.bmp") for k in range(1, 4)],
}
_REAL_SOURCES = {
    "piv-challenge-2001-A": "International PIV Challenge 2001, case A (Kähler, DLR)",
    "piv-challenge-2001-B": "International PIV Challenge 2001, case B (Okamoto et al.)",
    "piv-challenge-2003-A": "International PIV Challenge 2003, case A (Stanislas et al.)",
    "pivtec-vortex-pair": "PIVTEC/ILA vortex-pair sample",
    "quenot-freezing-cavity": "Quénot, Pakleza & Kowalewski, Exp. Fluids 25:177 (1998): "
                              "freezing water in a differentially heated cavity",
    "vsj-standard-01": "VSJ PIV-STD standard image #01 (Okamoto et al., Meas. Sci. Technol. "
                       "11:685, 2000)",
}
_SRC_QUENOT = ("Quénot, Pakleza & Kowalewski, 'Particle image velocimetry with optical flow', "
               "Exp. Fluids 25:177–189 (1998), doi:10.1007/s003480050222")
_SRC_FLUID = ("FLUID project DNS turbulence (Carlier 2005, Cemagref), distributed with "
              "PyTyphoon (GPL-3.0, P. Dérian)")
_SRC_CAI = ("Cai, Zhou, Xu & Gao, 'Dense motion estimation of particle images via a "
            "convolutional neural network', Exp. Fluids 60:73 (2019); research use only")
_SRC_SHIFT = "OpenPIV example images (MIT licence)"


def _images(*parts_pairs, as_gray=False):
    return [read_image(_file(*parts), as_gray=as_gray) for parts in parts_pairs]


def quenot_cylinders(variant: str = "perfect", frames: tuple[int, int] = (0, 1)) -> BenchmarkPair:
    """Quénot et al. two-cylinder flow (thesis Table 4.2), 800 × 400.

    Parameters
    ----------
    variant : str
        One of :data:`QUENOT_VARIANTS`.
    frames : (int, int)
        Frame indices 0–3 of ``cylind0..3.pgm``.  The steady truth
        ``vitvue.uwo`` is the displacement over *one* frame interval, so
        ``u, v`` are given only for consecutive frames (``frames[1] =
        frames[0] + 1``); otherwise they are None.  Frame 0 matches the
        truth less well than the later frames (warping residual ratio 0.32
        for 0→1 against 0.15 for 1→2; H&S R+S 0.295 vs 0.077 px), so the
        Table 4.2 study uses ``frames=(1, 2)``; the default stays (0, 1),
        the first pair of the sequence.  The truth is an Eulerian velocity
        field: compare it with the *midpoint* field of a symmetric estimate
        (``backwarp=False``).

    Returns
    -------
    BenchmarkPair
        ``mask`` False inside the cylinders (≈ 19.6 % of the pixels).
    """
    if variant not in QUENOT_VARIANTS:
        raise ValueError(f"unknown Quénot variant {variant!r}; choose one of {QUENOT_VARIANTS}")
    f1, f2 = (int(f) for f in frames)
    if not (0 <= f1 <= 3 and 0 <= f2 <= 3) or f1 == f2:
        raise ValueError(f"frames must be two different indices in 0..3, got {frames!r}")
    base = ("quenot-cylinders", "cyl10")
    im1, im2 = _images((*base, variant, f"cylind{f1}.pgm"), (*base, variant, f"cylind{f2}.pgm"))
    u, v, mask = read_uwo(_file(*base, "vitvue.uwo"), return_mask=True)
    meta = dict(source=_SRC_QUENOT, variant=variant, frames=(f1, f2),
                files=[f"$FEMFLOW_DATA/quenot-cylinders/cyl10/{variant}/cylind{f}.pgm"
                       for f in (f1, f2)], truth="vitvue.uwo: (0.1 U, -0.1 V) px/frame")
    if f2 == f1 - 1:
        meta["note"] = "reversed frames: truth not available (it lives on the earlier frame)"
        u = v = None
    elif f2 != f1 + 1:
        meta["note"] = "non-consecutive frames: the truth covers one frame interval only"
        u = v = None
    return BenchmarkPair(im1, im2, u, v, mask, f"quenot-cylinders/{variant}", meta)


def fluid_dns_pair() -> BenchmarkPair:
    """FLUID-project 2-D DNS turbulence pair (the thesis' "Cemagref" case, §5.1.4), 256²."""
    d = "fluid-dns-turbulence"
    im1, im2 = _images((d, "run010050000.tif"), (d, "run010050010.tif"))
    uv = read_inr(_file(d, "UVtruth.inr"))
    u, v = uv[0], uv[1]
    return BenchmarkPair(im1, im2, u, v, np.ones(im1.shape, bool), "fluid-dns-turbulence",
                         dict(source=_SRC_FLUID, truth="UVtruth.inr planes [u, v], px/frame"))


def cai2019(case: str) -> BenchmarkPair:
    """Cai et al. (2019) synthetic pair with ``.flo`` truth, 256².

    Parameters
    ----------
    case : {"backstep", "SQG", "cylinder", "uniform"} (case-insensitive)
    """
    names = {k.lower(): k for k in CAI2019_CASES}
    key = names.get(str(case).lower())
    if key is None:
        raise ValueError(f"unknown cai2019 case {case!r}; choose one of {tuple(CAI2019_CASES)}")
    stem = CAI2019_CASES[key]
    im1, im2 = _images(("cai2019", f"{stem}_img1.tif"), ("cai2019", f"{stem}_img2.tif"))
    u, v = read_flo(_file("cai2019", f"{stem}_flow.flo"))
    mask = np.isfinite(u) & np.isfinite(v)
    return BenchmarkPair(im1, im2, u, v, mask, f"cai2019/{key}", dict(source=_SRC_CAI, case=key,
                                                                     stem=stem))


def uniform_shift(n: int) -> BenchmarkPair:
    """Uniform-shift pair ``disp_NNNa/b.bmp``: u = v = n/32 px, n in 96..128 (3.0–4.0 px)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) not in UNIFORM_SHIFTS:
        raise ValueError(f"n must be an integer shift in 32nds of a pixel, 96..128, got {n!r}")
    n = int(n)
    d = "uniform-shift"
    im1, im2 = _images((d, f"disp_{n:03d}a.bmp"), (d, f"disp_{n:03d}b.bmp"), as_gray=True)
    s = n / 32.0
    return BenchmarkPair(im1, im2, np.full(im1.shape, s), np.full(im1.shape, s),
                         np.ones(im1.shape, bool), f"uniform-shift/{n:03d}",
                         dict(source=_SRC_SHIFT, shift=s))


def real(name: str, pair: int = 0) -> BenchmarkPair:
    """A real recording without ground truth (``u = v = None``).

    Parameters
    ----------
    name : str
        A key of :data:`REAL_DATASETS` (folders of ``$FEMFLOW_DATA/real``).
    pair : int
        Index into that folder's list of pairs (consecutive frames).
    """
    if name not in REAL_DATASETS:
        raise ValueError(f"unknown real dataset {name!r}; choose one of {tuple(REAL_DATASETS)}")
    pairs = REAL_DATASETS[name]
    if isinstance(pair, bool) or not isinstance(pair, (int, np.integer)) or \
            not 0 <= pair < len(pairs):
        raise ValueError(f"{name} has {len(pairs)} pair(s); pair must be in 0..{len(pairs) - 1}")
    a, b = pairs[pair]
    # as_gray: some files (VSJ .bmp) are stored as RGB with equal channels
    im1, im2 = _images(("real", name, a), ("real", name, b), as_gray=True)
    return BenchmarkPair(im1, im2, None, None, np.ones(im1.shape, bool), f"real/{name}",
                         dict(source=_REAL_SOURCES[name], files=[a, b], pair=pair))


def list_datasets() -> dict[str, str]:
    """Names of the benchmark loaders and what they take (no data needed)."""
    return {
        "quenot_cylinders": f"variant in {QUENOT_VARIANTS}, frames=(i, i+1), i in 0..2; "
                            "800×400, truth + cylinder mask",
        "fluid_dns_pair": "2-D DNS turbulence, 256², truth (.inr)",
        "cai2019": f"case in {tuple(CAI2019_CASES)}; 256², truth (.flo)",
        "uniform_shift": "n in 96..128: uniform shift n/32 px in x and y, 256²",
        "real": "; ".join(f"{k} (pair 0..{len(v) - 1})" for k, v in REAL_DATASETS.items())
                + " — images only, no truth",
    }
