"""Dense estimators: one module per method, all dispatched by :func:`estimate`.

Each method module exposes ``estimate(im1, im2, *, mask=None, **options) -> Flow``
taking frames already checked and jointly scaled to [0, 1].  Register a new
method in :data:`METHODS` (name -> "module:function").
"""

from __future__ import annotations

import importlib
import time

from .._validate import as_image_pair, as_mask, check_memory

__all__ = ["METHODS", "estimate", "estimate_sequence"]

#: method name -> "module:function" inside femflow.estimators
METHODS: dict[str, str] = {
    "horn-schunck": "horn_schunck:estimate",
    "cross-correlation": "correlation:estimate",
    "div-curl": "div_curl:estimate_div_curl",
    "second-order": "div_curl:estimate_second_order",
    "stokes": "stokes:estimate",
}

_SEQUENCE_METHODS: dict[str, str] = {
    "vorticity-transport": "vorticity:estimate_sequence",
}

#: measured peak memory per pixel (bytes; growth of the peak RSS over the estimate at
#: 256² and 512², uniform flow, default options); the estimate is refused beforehand if
#: it would not fit.  A method without an entry gets the largest value.
PEAK_BYTES_PER_PIXEL: dict[str, float] = {
    "horn-schunck": 2300.0,
    "cross-correlation": 450.0,
    "div-curl": 5500.0,
    "second-order": 3000.0,   # grid-preconditioned solver: 454 MB heap at 512²
    # direct optimiser (default up to 320²): 3.2 GB peak at 256², the factor grows N log N
    "stokes": 50000.0,
}


def _resolve(table: dict[str, str], method: str):
    if not isinstance(method, str) or method.lower() not in table:
        raise ValueError(f"unknown method {method!r}; choose one of {sorted(table)}")
    mod, fn = table[method.lower()].split(":")
    try:
        module = importlib.import_module(f".{mod}", __name__)
    except ModuleNotFoundError as exc:
        if exc.name != f"{__name__}.{mod}":
            raise  # a dependency is missing: show the real error
        raise ValueError(f"method {method!r} is not available in this build") from exc
    return getattr(module, fn)


def estimate(im1, im2, method: str = "horn-schunck", *, mask=None, **options):
    """Estimate the displacement from frame ``im1`` to frame ``im2``.

    Parameters
    ----------
    im1, im2 : (H, W) array_like, real or integer
        The two frames; scaled jointly to [0, 1] here, so parameters mean
        the same for 8-bit, 16-bit and float images.
    method : str
        One of :data:`METHODS`.
    mask : (H, W) bool, optional
        True = fluid.  Pixels outside carry no data term.
    **options
        Keyword-only tuning parameters of the method (see its module).

    Returns
    -------
    femflow.Flow
        ``u, v`` in px/frame on the frame-1 pixel grid.

    Raises
    ------
    MemoryError
        before any work, if the measured peak memory per pixel of the method
        (:data:`PEAK_BYTES_PER_PIXEL`) times the pixel count exceeds the
        available memory (or ``FEMFLOW_MEMORY_LIMIT``, e.g. ``8G``).
    """
    fn = _resolve(METHODS, method)
    a, b = as_image_pair(im1, im2)
    m = as_mask(mask, a.shape)
    per_px = PEAK_BYTES_PER_PIXEL.get(method.lower(), max(PEAK_BYTES_PER_PIXEL.values()))
    check_memory(per_px * a.size, f"{method!r} on a {a.shape[0]} x {a.shape[1]} image",
                 "crop the region of interest, bin the frames (e.g. 2 x 2) or use "
                 "method='cross-correlation'")
    t0 = time.perf_counter()
    flow = fn(a, b, mask=m, **options)
    flow.info.setdefault("method", method.lower())
    flow.info.setdefault("timings", {})["total"] = time.perf_counter() - t0
    return flow


def estimate_sequence(frames, method: str = "horn-schunck", **options):
    """Yield one :class:`~femflow.Flow` per consecutive frame pair of ``frames``.

    Every pair method of :data:`METHODS` works pair by pair; spatio-temporal
    methods register in ``_SEQUENCE_METHODS`` and receive the whole sequence:
    ``method="vorticity-transport"`` (METHODS.md §6,
    :func:`femflow.estimators.vorticity.estimate_sequence`) takes
    ``mode="online"|"smoothing"``, ``initial="horn-schunck"|"zero"`` and
    holds a fixed amount of memory per frame on-line.
    """
    if isinstance(method, str) and method.lower() in _SEQUENCE_METHODS:
        yield from _resolve(_SEQUENCE_METHODS, method)(frames, **options)
        return
    frames = list(frames)
    if len(frames) < 2:
        raise ValueError(f"a sequence needs at least 2 frames, got {len(frames)}")
    for f1, f2 in zip(frames[:-1], frames[1:], strict=True):
        yield estimate(f1, f2, method=method, **options)
