"""Read and write gray-value images as float64 in [0, 1].

Scaling: 8-bit data are divided by 255, 16-bit data by 65535.  Cameras that
store 12-bit (or 10/14-bit) samples in 16-bit containers are *also* divided
by 65535, so their gray values occupy only [0, 4095/65535]; that is
harmless for femflow, whose estimators scale both frames jointly to [0, 1]
(:func:`femflow.estimate`).  Float images are passed through if they lie in
[0, 1], otherwise they are refused (rescale them yourself: the right
scaling of arbitrary floats is not knowable from the file).

Formats: ``.tif``/``.tiff`` through :mod:`tifffile` (multi-page: ``page=`` or
:func:`read_stack`), ``.png``, ``.bmp``, ``.pgm``/``.ppm``/``.pnm`` and
anything else :mod:`imageio` reads.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

__all__ = ["read_image", "read_stack", "write_image"]

log = logging.getLogger(__name__)

_TIFF = {".tif", ".tiff"}
_PILLOW = {".png", ".bmp", ".pgm", ".ppm", ".pnm", ".pbm", ".jpg", ".jpeg", ".gif"}
#: ITU-R BT.601 luminance weights used by ``as_gray=True``.
_LUMA = np.array([0.299, 0.587, 0.114])


def _to_unit(a: np.ndarray, path) -> np.ndarray:
    """Integer or float array -> float64 in [0, 1] following the module rules."""
    if a.dtype == bool:
        return a.astype(np.float64)
    if np.issubdtype(a.dtype, np.unsignedinteger) or np.issubdtype(a.dtype, np.signedinteger):
        bits = a.dtype.itemsize * 8
        if bits == 8:
            scale = 255.0
        elif bits == 16:
            scale = 65535.0
        else:
            scale = float(np.iinfo(a.dtype).max)
        if np.issubdtype(a.dtype, np.signedinteger) and a.size and a.min() < 0:
            raise ValueError(f"{path}: signed integer image with negative values; convert it "
                             "to unsigned gray values first")
        return a.astype(np.float64) / scale
    if np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
        if not np.all(np.isfinite(a)):
            n = int(np.count_nonzero(~np.isfinite(a)))
            raise ValueError(f"{path}: float image contains {n} NaN/inf values; replace them "
                             "(e.g. np.nan_to_num) before use")
        if a.size and (a.min() < 0.0 or a.max() > 1.0):
            raise ValueError(f"{path}: float image has values in [{a.min():.4g}, {a.max():.4g}], "
                             "outside [0, 1]; rescale it (e.g. (a - a.min()) / np.ptp(a)) and "
                             "pass the array instead of the file")
        return a
    raise TypeError(f"{path}: unsupported pixel type {a.dtype}")


def _gray(a: np.ndarray, path, as_gray: bool) -> np.ndarray:
    """Reduce an (H, W[, C]) array to (H, W), refusing colour unless ``as_gray``."""
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        if not as_gray:
            raise ValueError(f"{path} is an RGB{'A' if a.shape[-1] == 4 else ''} image "
                             f"(shape {a.shape}); femflow needs gray values: call "
                             "read_image(path, as_gray=True) to convert by luminance")
        rgb = a[..., :3]
        return _to_unit(rgb, path) @ _LUMA
    if a.ndim == 3 and a.shape[-1] == 2:  # gray + alpha
        if not as_gray:
            raise ValueError(f"{path} is a gray+alpha image (shape {a.shape}); call "
                             "read_image(path, as_gray=True) to drop the alpha channel")
        return _to_unit(a[..., 0], path)
    if a.ndim != 2:
        raise ValueError(f"{path}: expected a 2-D gray image, got shape {a.shape}; use "
                         "read_stack for multi-frame files")
    return _to_unit(a, path)


def _narrow(a: np.ndarray) -> np.ndarray:
    """Pillow hands 16-bit PGM/PNG data over as int32: return it as uint16 when it fits."""
    if a.dtype in (np.int32, np.uint32, np.int64) and a.size and 0 <= a.min() and a.max() <= 65535:
        return a.astype(np.uint16)
    return a


def _check_path(path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"image file not found: {p}")
    return p


def _read_raw(p: Path, page: int | None):
    """Return the raw array of one page (or all pages if ``page is None``)."""
    try:
        if p.suffix.lower() in _TIFF:
            import tifffile

            with tifffile.TiffFile(p) as tf:
                n = len(tf.pages)
                if page is None:
                    return [pg.asarray() for pg in tf.pages]
                if not 0 <= page < n:
                    raise IndexError(f"{p} has {n} page(s); page={page} does not exist")
                return tf.pages[page].asarray()
        import imageio.v3 as iio

        kw = {"plugin": "pillow"} if p.suffix.lower() in _PILLOW else {}
        if page is None:
            return [_narrow(np.asarray(f)) for f in iio.imiter(p, **kw)]
        return _narrow(iio.imread(p, **kw) if page == 0 else iio.imread(p, index=page, **kw))
    except (IndexError, FileNotFoundError):
        raise
    except Exception as exc:  # noqa: BLE001 - re-raised with the path
        raise OSError(f"cannot read image {p}: {exc}") from exc


def read_image(path, *, page: int = 0, as_gray: bool = False) -> np.ndarray:
    """Read one gray-value image as float64 in [0, 1].

    Parameters
    ----------
    path : str or Path
        ``.tif``/``.tiff`` (multi-page), ``.png``, ``.bmp``, ``.pgm``, …
    page : int, keyword-only
        Page of a multi-page TIFF (default 0).
    as_gray : bool, keyword-only
        Convert RGB(A) to gray by luminance (0.299 R + 0.587 G + 0.114 B);
        without it colour images are refused.

    Returns
    -------
    (H, W) float64 in [0, 1]
        8-bit / 255, 16-bit / 65535 (also 12-bit data in 16-bit files).

    Raises
    ------
    FileNotFoundError
        the file does not exist (the message names the path).
    OSError
        the file cannot be decoded.
    ValueError
        colour without ``as_gray``, NaN or out-of-range floats.
    """
    p = _check_path(path)
    if isinstance(page, bool) or not isinstance(page, (int, np.integer)) or page < 0:
        raise ValueError(f"page must be a non-negative integer, got {page!r}")
    return _gray(np.asarray(_read_raw(p, int(page))), p, as_gray)


def read_stack(path, *, as_gray: bool = False) -> np.ndarray:
    """Read every page/frame of a file as a stack.

    Parameters
    ----------
    path : str or Path
        Multi-page TIFF (or any multi-frame format imageio reads); a
        single-page file gives ``n = 1``.
    as_gray : bool, keyword-only
        As in :func:`read_image`.

    Returns
    -------
    (n, H, W) float64 in [0, 1]
    """
    p = _check_path(path)
    frames = []
    for raw in _read_raw(p, None):
        raw = np.asarray(raw)
        if raw.ndim == 3 and raw.shape[-1] not in (2, 3, 4):  # a page holding several frames
            frames.extend(_gray(f, p, as_gray) for f in raw)
        else:
            frames.append(_gray(raw, p, as_gray))
    shapes = {f.shape for f in frames}
    if len(shapes) != 1:
        raise ValueError(f"{p}: frames differ in shape {sorted(shapes)}; read them one by one "
                         "with read_image(path, page=k)")
    return np.stack(frames)


def write_image(path, image, *, bits: int = 8) -> None:
    """Write a float image in [0, 1] (or a stack (n, H, W) to a multi-page TIFF).

    Parameters
    ----------
    path : str or Path
        Format by suffix (``.tif`` via tifffile; ``.png``, ``.bmp``, ``.pgm``
        via imageio; BMP supports 8 bits only).
    image : (H, W) or (n, H, W) float array in [0, 1]
    bits : {8, 16}, keyword-only
        Integer depth of the file; values are ``round(image · (2**bits − 1))``.
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits!r}")
    a = np.asarray(image, dtype=np.float64)
    if a.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or a stack (n, H, W), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains NaN/inf; replace them before writing")
    if a.size and (a.min() < 0.0 or a.max() > 1.0):
        raise ValueError(f"image values lie in [{a.min():.4g}, {a.max():.4g}]; write_image expects "
                         "[0, 1] (clip with np.clip(image, 0, 1) or rescale first)")
    dtype = np.uint8 if bits == 8 else np.uint16
    q = np.rint(a * (2**bits - 1)).astype(dtype)
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in _TIFF:
        import tifffile

        with tifffile.TiffWriter(p) as tw:
            for frame in q.reshape(-1, *q.shape[-2:]):
                tw.write(frame, photometric="minisblack", contiguous=False)
        return
    if q.ndim == 3:
        raise ValueError(f"stacks can only be written as multi-page TIFF, not {suffix!r}")
    if suffix == ".bmp" and bits != 8:
        raise ValueError("BMP files hold 8-bit gray values only; use bits=8 or a .png/.tif file")
    import imageio.v3 as iio

    iio.imwrite(p, q)
