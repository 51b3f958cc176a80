"""Input checks shared by every public entry point.

Every function raises ``TypeError``/``ValueError`` whose message names the
problem and says what to change; none of them returns garbage silently.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["as_image", "as_image_pair", "as_mask", "as_points", "check_positive",
           "check_range", "available_memory", "check_memory"]


def as_image(image, *, name: str = "image", allow_constant: bool = False) -> np.ndarray:
    """Return ``image`` as a finite 2-D float64 array (no rescaling).

    Raises
    ------
    TypeError
        if it is not a real numeric array.
    ValueError
        if it is not 2-D (RGB and stacks are refused with the fix), empty,
        contains NaN/inf, or is constant (unless ``allow_constant``).
    """
    if isinstance(image, (str, bytes)) or image is None:
        raise TypeError(f"{name} must be a 2-D numeric array, got {type(image).__name__}; "
                        "read files with femflow.imaging.read_image")
    a = np.asarray(image)
    if a.dtype == bool:
        a = a.astype(np.float64)
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise TypeError(f"{name} must be a real integer or float array, got dtype {a.dtype}")
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        raise ValueError(f"{name} has shape {a.shape}: looks like an RGB(A) image; convert it to "
                         "gray values first, e.g. image.mean(axis=-1) or "
                         "femflow.imaging.read_image(path, as_gray=True)")
    if a.ndim != 2:
        raise ValueError(f"{name} must be 2-D (rows, cols), got shape {a.shape}; "
                         "pass one frame of a stack at a time")
    if a.size == 0 or min(a.shape) < 2:
        raise ValueError(f"{name} is empty or degenerate (shape {a.shape}); "
                         "need at least 2x2 pixels")
    a = a.astype(np.float64, copy=False)
    if not np.all(np.isfinite(a)):
        n = int(np.count_nonzero(~np.isfinite(a)))
        raise ValueError(f"{name} contains {n} NaN/inf values; replace them (e.g. np.nan_to_num) "
                         "and pass a mask= to exclude those pixels")
    if not allow_constant and np.ptp(a) == 0:
        raise ValueError(f"{name} is constant (every pixel = {a.flat[0]!r}): there is no texture "
                         "to measure motion from; check the file or the exposure")
    return a


def as_image_pair(im1, im2) -> tuple[np.ndarray, np.ndarray]:
    """Check two frames and scale both *jointly* to [0, 1].

    Joint scaling keeps brightness differences between the frames (which
    the brightness term b models) and makes parameters mean the same for
    8-bit, 16-bit and float images.
    """
    a = as_image(im1, name="im1")
    b = as_image(im2, name="im2")
    if a.shape != b.shape:
        raise ValueError(f"frames differ in shape: im1 {a.shape} vs im2 {b.shape}; "
                         "crop or pad them to the same size")
    lo = min(a.min(), b.min())
    hi = max(a.max(), b.max())
    scale = 1.0 / (hi - lo)
    return (a - lo) * scale, (b - lo) * scale


def as_mask(mask, shape: tuple[int, int], *, name: str = "mask") -> np.ndarray | None:
    """Return a boolean (H, W) mask (True = fluid) or None."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise ValueError(f"{name} has shape {m.shape}, the images have {tuple(shape)}")
    if m.dtype != bool:
        if not np.all(np.isin(m, (0, 1))):
            raise ValueError(f"{name} must be boolean (True = fluid) or 0/1")
        m = m.astype(bool)
    if not m.any():
        raise ValueError(f"{name} excludes every pixel: nothing left to estimate")
    return m


def check_positive(value, name: str, *, allow_zero: bool = False, allow_none: bool = False):
    """Raise ``ValueError`` unless ``value`` is a finite positive real number."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    v = float(value)
    ok = np.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        need = "≥ 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {need}, got {value!r}")
    return v


def check_range(value, name: str, lo: float, hi: float):
    """Raise ``ValueError`` unless lo ≤ value ≤ hi."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not np.isfinite(value):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    if not lo <= value <= hi:
        raise ValueError(f"{name} must lie in [{lo}, {hi}], got {value!r}")
    return value


def as_points(points, *, name: str, dim: int | None = None, min_points: int = 1) -> np.ndarray:
    """Check a particle array: finite real (N, d) with d ∈ {2, 3}."""
    if isinstance(points, (str, bytes)) or points is None:
        raise TypeError(f"{name} must be an (N, d) array of particle positions, got "
                        f"{type(points).__name__}; read files with femflow.ptv.load_points_file")
    a = np.asarray(points)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.integer)
                                 or np.issubdtype(a.dtype, np.floating)):
        raise TypeError(f"{name} must be a real numeric array, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3) in (x, y[, z]) order, "
                         f"got {a.shape}")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(f"{name} has NaN/inf coordinates at rows {idx[:10].tolist()}"
                         f"{' ...' if idx.size > 10 else ''}; drop those particles first")
    if dim is not None and a.shape[1] != dim:
        raise ValueError(f"{name} is {a.shape[1]}-D but the other frame is {dim}-D; "
                         "all frames must have the same dimension")
    if a.shape[0] < min_points:
        raise ValueError(f"{name} has {a.shape[0]} particles; need at least {min_points} "
                         f"(a {a.shape[1]}-D Delaunay simplex needs {a.shape[1] + 1})")
    return a


_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}


def available_memory() -> int | None:
    """Bytes this process may still allocate: ``FEMFLOW_MEMORY_LIMIT`` if set, else the
    kernel's MemAvailable (Linux) or the free physical pages; None if unknown."""
    import os

    limit = os.environ.get("FEMFLOW_MEMORY_LIMIT", "").strip().upper().rstrip("B")
    if limit:
        unit = limit[-1] if limit[-1] in _UNITS else ""
        try:
            return int(float(limit[:-1] if unit else limit) * _UNITS[unit])
        except ValueError as exc:
            raise ValueError(f"FEMFLOW_MEMORY_LIMIT={os.environ['FEMFLOW_MEMORY_LIMIT']!r} is "
                             "not a size; use e.g. 8G, 500M or a number of bytes") from exc
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _gb(n: float) -> str:
    return f"{n / 2**30:.3g} GiB" if n >= 2**30 else f"{n / 2**20:.3g} MiB"


def check_memory(needed: float, what: str, fix: str) -> None:
    """Raise ``MemoryError`` *before* a computation that would not fit in memory.

    Parameters
    ----------
    needed : float
        Estimated peak bytes of the computation.
    what : str
        What is being computed (named in the message).
    fix : str
        What the user can do instead.
    """
    avail = available_memory()
    if avail is not None and needed > avail:
        raise MemoryError(f"{what} needs about {_gb(needed)} of memory but only {_gb(avail)} "
                          f"is available; {fix} (FEMFLOW_MEMORY_LIMIT overrides the limit)")
