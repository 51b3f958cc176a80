"""Result export and import: the only module that touches meshio and xarray.

Formats of :func:`save_flow` / :func:`load_flow`, chosen by suffix:

``.vtu``
    VTK unstructured grid (meshio) for ParaView: a quad mesh with one point
    per pixel at ``(x, y, z) = (col, row, 0)``; point data ``u``, ``v``,
    ``displacement`` (3-vector ``(u, v, 0)`` for glyphs), ``magnitude``,
    ``vorticity``, ``divergence`` (finite differences, see
    :class:`femflow.Flow`), every ``flow.fields`` entry and ``mask`` (1 =
    fluid) when the flow has one. Metadata are field data (UTF-8 bytes):
    ``conventions``, ``method``, ``units``, ``femflow_info`` (JSON); the
    conventions are also an XML comment at the top of the file.
``.xdmf``
    The same mesh and arrays as XDMF 3 + HDF5 (``<name>.h5`` beside the
    ``.xdmf``); metadata are attributes of the HDF5 root group and an XML
    comment in the ``.xdmf``.
``.nc``
    NetCDF-4 via xarray in the layout pivpy reads: dims ``(y, x, t)``,
    coordinates ``x``, ``y`` in ``pix`` (pixel centres 0 … W−1, 0 … H−1,
    y pointing down), ``t = [0]`` in ``frame``; variables ``u``, ``v`` in
    ``pix/dt`` (displacement per frame interval), ``chc`` (validity flag,
    1 = valid) and one variable per ``flow.fields`` entry; global attributes
    ``conventions``, ``method``, ``units``, ``femflow_info`` (JSON),
    ``delta_t`` (0 = unknown physical time, as in pivpy), ``files``.
``.npz``
    numpy archive: ``u``, ``v``, ``mask`` (if any), ``fields/<name>``,
    ``field_names``, ``info`` (JSON), ``conventions``, ``method``, ``units``;
    readable with ``np.load(path)`` (no pickle).

Particle vectors and tracks (:func:`save_points` / :func:`load_points`) go
to VTK ``.vtu`` (meshio; vertex cells for particles, line cells for track
segments) or ``.vtp`` poly data (VTK's XML writer, since meshio has none).
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import meshio
import numpy as np
import xarray as xr

from ._validate import as_points
from .flow import CONVENTIONS, Flow

__all__ = ["save_flow", "load_flow", "save_series", "save_fem", "save_points", "load_points",
           "PointData", "Export", "FLOW_SUFFIXES", "POINT_SUFFIXES", "SERIES_SUFFIXES"]

log = logging.getLogger(__name__)

FLOW_SUFFIXES = (".vtu", ".xdmf", ".nc", ".npz")
POINT_SUFFIXES = (".vtu", ".vtp")
UNITS = "px/frame"
FORMAT = "femflow-flow-1"
_MESH_RESERVED = ("u", "v", "displacement", "magnitude", "mask")
_NC_RESERVED = ("u", "v", "chc", "x", "y", "t")
SERIES_SUFFIXES = (".nc", ".xdmf")


@dataclass(frozen=True)
class Export:
    """Physical units and orientation of an exported flow.

    Parameters
    ----------
    scale : float or None
        Length of one pixel in metres (m/px).  ``None`` keeps pixels.
    dt : float or None
        Time between the two frames of a pair in seconds (s/frame).
        ``None`` keeps frame intervals.
    y_up : bool
        Write physical axes with ``y`` pointing *up*: the point of pixel
        (row, col) is ``(col, H - 1 - row) · scale`` and the y velocity is
        ``−v``, so ParaView's default view (y up) shows the field as the
        camera image; vorticity changes sign with the axes (positive =
        counter-clockwise on screen).  ``False`` keeps the image axes
        (y down, points at ``(col, row)``).

    Notes
    -----
    Velocities are ``u · scale / dt``: m/s with both, m/frame with only
    ``scale``, px/s with only ``dt``.  Vorticity and divergence are divided
    by ``dt``.  Other fields (brightness, confidence, …) keep their own units.
    A file written with an ``Export`` is read back by :func:`load_flow` as
    a :class:`~femflow.Flow` in image axes and px/frame again.
    """

    scale: float | None = None
    dt: float | None = None
    y_up: bool = False

    def __post_init__(self):
        for name in ("scale", "dt"):
            val = getattr(self, name)
            if val is None:
                continue
            if isinstance(val, bool) or not isinstance(val, (int, float, np.integer,
                                                              np.floating)):
                raise TypeError(f"{name} must be a positive number or None, got "
                                f"{type(val).__name__}")
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be a positive finite number (scale in m/px, dt "
                                 f"in s/frame), got {val!r}")
            object.__setattr__(self, name, float(val))
        if not isinstance(self.y_up, (bool, np.bool_)):
            raise TypeError(f"y_up must be True or False, got {self.y_up!r}")
        object.__setattr__(self, "y_up", bool(self.y_up))

    @property
    def identity(self) -> bool:
        return self.scale is None and self.dt is None and not self.y_up

    @property
    def length_unit(self) -> str:
        return "m" if self.scale is not None else "px"

    @property
    def time_unit(self) -> str:
        return "s" if self.dt is not None else "frame"

    @property
    def velocity_unit(self) -> str:
        if self.scale is None and self.dt is None:
            return UNITS
        return f"{self.length_unit}/{self.time_unit}"

    @property
    def velocity_factor(self) -> float:
        return (self.scale or 1.0) / (self.dt or 1.0)

    def coords(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """(W,), (H,) physical x of each column and y of each row."""
        h, w = shape
        s = self.scale or 1.0
        ys = (h - 1 - np.arange(h, dtype=np.float64)) if self.y_up else np.arange(
            h, dtype=np.float64)
        return np.arange(w, dtype=np.float64) * s, ys * s

    def velocity(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Image (u, v) in px/frame -> physical (U, V)."""
        f = self.velocity_factor
        return u * f, (-v if self.y_up else v) * f

    def image_velocity(self, U: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Physical (U, V) -> image (u, v) in px/frame (inverse of :meth:`velocity`)."""
        f = self.velocity_factor
        return U / f, (-V if self.y_up else V) / f

    def rate(self, a: np.ndarray, *, pseudo: bool) -> np.ndarray:
        """A per-frame rate (divergence; vorticity if ``pseudo``) in the exported axes."""
        out = a / (self.dt or 1.0)
        return -out if (pseudo and self.y_up) else out

    def to_json(self) -> str:
        return json.dumps({"scale": self.scale, "dt": self.dt, "y_up": self.y_up,
                           "velocity_units": self.velocity_unit,
                           "length_units": self.length_unit, "time_units": self.time_unit})

    @classmethod
    def from_json(cls, text: str | None) -> Export:
        if not text:
            return cls()
        d = json.loads(text)
        return cls(scale=d.get("scale"), dt=d.get("dt"), y_up=bool(d.get("y_up", False)))


def as_export(export=None, *, scale=None, dt=None, y_up=False) -> Export:
    """An :class:`Export` from an instance or from the keywords (not both)."""
    if export is not None:
        if not isinstance(export, Export):
            raise TypeError(f"export must be a femflow.io.Export, got {type(export).__name__}")
        if scale is not None or dt is not None or y_up:
            raise ValueError("give either export= or scale=/dt=/y_up=, not both")
        return export
    return Export(scale=scale, dt=dt, y_up=y_up)


# --------------------------------------------------------------------------- helpers
def _version() -> str:
    from . import __version__

    return __version__


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=repr)
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)


def _to_json(obj) -> str:
    """JSON text of ``obj``; arrays become lists, other objects their repr."""
    return json.dumps(obj, default=_json_default, allow_nan=True)


def _suffix(path: Path, allowed: tuple[str, ...], what: str) -> str:
    suf = path.suffix.lower()
    if suf not in allowed:
        raise ValueError(f"cannot {what} {path.name!r}: unknown suffix {path.suffix!r}; "
                         f"supported: {', '.join(allowed)}")
    return suf


def _check_flow(flow) -> None:
    if not isinstance(flow, Flow):
        raise TypeError(f"expected a femflow.Flow, got {type(flow).__name__}; build one with "
                        "femflow.Flow(u, v) or use ff.estimate(...)")


def _field_arrays(flow: Flow, reserved: tuple[str, ...]) -> dict[str, np.ndarray]:
    out = {}
    for name, arr in flow.fields.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"field names must be non-empty strings, got {name!r}")
        if name in reserved:
            raise ValueError(f"flow.fields key {name!r} clashes with a reserved array name "
                             f"({', '.join(reserved)}); rename the field")
        a = np.asarray(arr)
        if a.dtype == bool:
            a = a.astype(np.uint8)
        out[name] = a
    return out


def _metadata(flow: Flow, ex: Export) -> dict[str, str]:
    conv = CONVENTIONS
    if not ex.identity:
        conv = (f"{CONVENTIONS}. EXPORTED IN PHYSICAL UNITS: x = column · scale, "
                + ("y = (H - 1 - row) · scale (y UP), V = -v · scale/dt, vorticity sign "
                   "flipped (positive = counter-clockwise on screen)" if ex.y_up else
                   "y = row · scale (y down), V = v · scale/dt")
                + f"; scale = {ex.scale} m/px, dt = {ex.dt} s/frame, velocity in "
                f"{ex.velocity_unit}")
    return {
        "conventions": conv,
        "method": str(flow.info.get("method", "unknown")),
        "units": ex.velocity_unit,
        "femflow_info": _to_json(flow.info),
        "femflow_version": _version(),
        "femflow_format": FORMAT,
        "femflow_export": ex.to_json(),
    }


def _xml_comment(meta: dict[str, str]) -> str:
    text = (f"femflow {meta['femflow_version']} result; method: {meta['method']}; "
            f"units: {meta['units']}; conventions: {meta['conventions']}")
    return "<!-- " + text.replace("--", "- -") + " -->\n"


def _insert_comment(path: Path, comment: str, before: str) -> None:
    """Insert an XML comment before the root element ``before`` (after the declaration)."""
    text = path.read_text(encoding="utf-8")
    i = text.find("<" + before)
    if i < 0:  # pragma: no cover - meshio always writes the root element
        raise RuntimeError(f"{path} has no <{before}> element")
    path.write_text(text[:i] + comment + text[i:], encoding="utf-8")


def _insert_vtu_field_data(path: Path, fd: dict[str, np.ndarray], comment: str) -> None:
    """Add a ``<FieldData>`` block (integer arrays, ascii) and a comment to a meshio VTU.

    meshio reads VTU field data but does not write it; VTK/ParaView and
    meshio both read integer ``DataArray`` elements in ascii format.
    """
    vtk_types = {np.dtype(np.uint8): "UInt8", np.dtype(np.int64): "Int64"}
    parts = ["<FieldData>\n"]
    for name, a in fd.items():
        a = np.asarray(a).ravel()
        parts.append(f'<DataArray type="{vtk_types[a.dtype]}" Name="{name}" '
                     f'NumberOfTuples="{a.size}" format="ascii">\n'
                     + " ".join(map(str, a.tolist())) + "\n</DataArray>\n")
    parts.append("</FieldData>\n")
    text = path.read_text(encoding="utf-8")
    i = text.find("<Piece")
    j = text.find("<VTKFile")
    if i < 0 or j < 0:  # pragma: no cover - meshio always writes both
        raise RuntimeError(f"{path} is not a VTU file written by meshio")
    path.write_text(text[:j] + comment + text[j:i] + "".join(parts) + text[i:], encoding="utf-8")


def _str_to_bytes_array(s: str) -> np.ndarray:
    return np.frombuffer(s.encode("utf-8"), dtype=np.uint8).copy()


def _bytes_array_to_str(a) -> str:
    return np.asarray(a, dtype=np.uint8).tobytes().decode("utf-8")


def _h5py():
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover - h5py is a dependency
        raise ImportError("the .xdmf and .nc formats need h5py (HDF5): pip install h5py") from exc
    return h5py


def _info_from_meta(meta: dict) -> dict:
    if "femflow_info" in meta:
        info = json.loads(meta["femflow_info"])
        if isinstance(info, dict):
            return info
    return {"method": meta.get("method", "unknown")}


# --------------------------------------------------------------------------- mesh formats
def _grid_geometry(shape, ex: Export) -> tuple[np.ndarray, np.ndarray]:
    """Points (one per pixel, row-major) and quads of the image grid."""
    h, w = shape
    if min(h, w) < 2:
        raise ValueError(f"a {h} x {w} flow has no quad cells; .vtu/.xdmf need at least 2 x 2 "
                         "pixels (use .npz or .nc)")
    xs, ys = ex.coords((h, w))
    points = np.column_stack([np.tile(xs, h), np.repeat(ys, w), np.zeros(h * w)])
    idx = np.arange(h * w).reshape(h, w)
    quads = np.column_stack([idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(),
                             idx[1:, 1:].ravel(), idx[1:, :-1].ravel()])
    if ex.y_up:  # keep the quads counter-clockwise in the (y-up) physical axes
        quads = quads[:, ::-1]
    return points, quads


def _point_data(flow: Flow, ex: Export) -> tuple[dict, list[str], list[str]]:
    h, w = flow.shape
    fields = _field_arrays(flow, _MESH_RESERVED)
    U, V = ex.velocity(flow.u, flow.v)
    pd = {
        "u": U.ravel(),
        "v": V.ravel(),
        "displacement": np.column_stack([U.ravel(), V.ravel(), np.zeros(h * w)]),
        "magnitude": np.hypot(U, V).ravel(),
    }
    derived = []
    for name, fn in (("vorticity", flow.vorticity), ("divergence", flow.divergence)):
        key = name if name not in fields else name + "_fd"
        pd[key] = ex.rate(fn(), pseudo=name == "vorticity").ravel()
        derived.append(key)
    for name, a in fields.items():
        pd[name] = a.ravel()
    if flow.mask is not None:
        pd["mask"] = np.asarray(flow.mask, dtype=np.uint8).ravel()
    return pd, list(fields), derived


def _grid_mesh(flow: Flow, ex: Export) -> tuple[meshio.Mesh, list[str], list[str]]:
    """Image-grid quad mesh with one point per pixel and all point data."""
    points, quads = _grid_geometry(flow.shape, ex)
    pd, field_names, derived = _point_data(flow, ex)
    return meshio.Mesh(points, [("quad", quads)], point_data=pd), field_names, derived


def _save_vtu(flow: Flow, path: Path, compress: bool, ex: Export) -> None:
    mesh, field_names, derived = _grid_mesh(flow, ex)
    meta = _metadata(flow, ex)
    fd = {k: _str_to_bytes_array(v) for k, v in meta.items()}
    fd["femflow_fields"] = _str_to_bytes_array(json.dumps(field_names))
    fd["femflow_derived"] = _str_to_bytes_array(json.dumps(derived))
    fd["femflow_shape"] = np.asarray(flow.shape, dtype=np.int64)
    meshio.write(path, mesh, file_format="vtu", binary=True,
                 compression="zlib" if compress else None)
    _insert_vtu_field_data(path, fd, _xml_comment(meta))


def _save_xdmf(flow: Flow, path: Path, compress: bool, ex: Export) -> None:
    h5py = _h5py()

    mesh, field_names, derived = _grid_mesh(flow, ex)
    meta = _metadata(flow, ex)
    meshio.write(path, mesh, file_format="xdmf", data_format="HDF",
                 compression="gzip" if compress else None)
    with h5py.File(path.with_suffix(".h5"), "a") as f:
        for k, v in meta.items():
            f.attrs[k] = v
        f.attrs["femflow_fields"] = json.dumps(field_names)
        f.attrs["femflow_derived"] = json.dumps(derived)
        f.attrs["femflow_shape"] = np.asarray(flow.shape, dtype=np.int64)
    _insert_comment(path, _xml_comment(meta), "Xdmf")


def _flow_from_mesh(mesh: meshio.Mesh, meta: dict, shape, path: Path) -> Flow:
    ex = Export.from_json(meta.get("femflow_export"))
    pts = np.asarray(mesh.points, dtype=np.float64)[:, :2] / (ex.scale or 1.0)
    if ex.y_up:
        if shape is None:
            raise ValueError(f"{path.name}: a y-up export without its femflow_shape metadata "
                             "cannot be mapped back to pixels")
        pts[:, 1] = (int(shape[0]) - 1) - pts[:, 1]
    cols = np.rint(pts[:, 0]).astype(np.int64)
    rows = np.rint(pts[:, 1]).astype(np.int64)
    if (np.abs(pts[:, 0] - cols).max(initial=0) > 1e-6
            or np.abs(pts[:, 1] - rows).max(initial=0) > 1e-6 or cols.min(initial=0) < 0
            or rows.min(initial=0) < 0):
        raise ValueError(f"{path.name}: points are not on the pixel grid (integer x = col, "
                         "y = row ≥ 0); only image-grid results can be loaded as a Flow")
    if shape is None:
        shape = (int(rows.max()) + 1, int(cols.max()) + 1)
    h, w = (int(s) for s in shape)
    if len(pts) != h * w:
        raise ValueError(f"{path.name}: {len(pts)} points do not fill a {h} x {w} pixel grid")
    flat = rows * w + cols
    if np.unique(flat).size != h * w:
        raise ValueError(f"{path.name}: duplicate or missing pixels in the point set")
    order = np.empty(h * w, dtype=np.int64)
    order[flat] = np.arange(h * w)

    def grid(a):
        a = np.asarray(a)
        if a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        return a[order].reshape(h, w)

    pd = mesh.point_data
    if "u" in pd and "v" in pd:
        u, v = grid(pd["u"]), grid(pd["v"])
    elif "displacement" in pd:
        d = np.asarray(pd["displacement"])
        u, v = grid(d[:, 0]), grid(d[:, 1])
    else:
        raise ValueError(f"{path.name}: no 'u'/'v' or 'displacement' point data")
    u, v = ex.image_velocity(np.asarray(u, np.float64), np.asarray(v, np.float64))
    if "femflow_fields" in meta:
        names = json.loads(meta["femflow_fields"])
    else:  # a foreign file: every scalar point array that is not ours
        skip = set(_MESH_RESERVED) | {"vorticity", "divergence"}
        names = [k for k, a in pd.items()
                 if k not in skip and (np.ndim(a) == 1 or np.shape(a)[1] == 1)]
    fields = {n: grid(pd[n]).astype(np.float64) for n in names}
    mask = grid(pd["mask"]).astype(bool) if "mask" in pd else None
    return Flow(u, v, fields=fields, info=_info_from_meta(meta), mask=mask)


def _load_vtu(path: Path) -> Flow:
    mesh = meshio.read(path, file_format="vtu")
    meta, shape = {}, None
    for k, a in mesh.field_data.items():
        if k == "femflow_shape":
            shape = tuple(np.asarray(a).ravel())
        elif np.asarray(a).dtype == np.uint8:
            meta[k] = _bytes_array_to_str(a)
    return _flow_from_mesh(mesh, meta, shape, path)


def _load_xdmf(path: Path) -> Flow:
    h5py = _h5py()

    mesh = meshio.read(path, file_format="xdmf")
    meta, shape = {}, None
    h5 = path.with_suffix(".h5")
    if h5.exists():
        with h5py.File(h5, "r") as f:
            for k, a in f.attrs.items():
                if k == "femflow_shape":
                    shape = tuple(np.asarray(a).ravel())
                else:
                    meta[k] = a.decode() if isinstance(a, bytes) else str(a)
    return _flow_from_mesh(mesh, meta, shape, path)


# --------------------------------------------------------------------------- netCDF
def _nc_velocity_unit(ex: Export) -> str:
    return "pix/dt" if ex.scale is None and ex.dt is None else ex.velocity_unit


def _nc_var_attrs(ex: Export, given_mask: bool) -> dict[str, dict]:
    """Attributes of the pivpy variables u, v, chc (dims y, x, t)."""
    vu = _nc_velocity_unit(ex)
    ydir = "up" if ex.y_up else "rows, down"
    return {
        "u": {"units": vu, "standard_name": "u_velocity",
              "long_name": "displacement along x (columns)" if ex.identity else
              "velocity along x (columns)"},
        "v": {"units": vu, "standard_name": "v_velocity",
              "long_name": f"{'displacement' if ex.identity else 'velocity'} along y ({ydir})"},
        "chc": {"standard_name": "validity_flag", "long_name": "1 = valid (fluid), 0 = masked",
                "femflow_mask": int(given_mask)},
    }


def _nc_coords(shape, ex: Export, times, time_units: str) -> dict:
    xs, ys = ex.coords(shape)
    lu = "pix" if ex.scale is None else "m"
    return {
        "x": ("x", xs, {"units": lu, "long_name": "column (pixel centre)"}),
        "y": ("y", ys, {"units": lu, "long_name": "row (pixel centre, up: (H-1-row)·scale)"
                        if ex.y_up else "row (pixel centre, down)"}),
        "t": ("t", np.asarray(times, dtype=np.float64), {"units": time_units}),
    }


def _save_nc(flow: Flow, path: Path, compress: bool, ex: Export) -> None:
    _h5py()  # the h5netcdf engine needs it; fail with the fix before any work
    h, w = flow.shape
    fields = _field_arrays(flow, _NC_RESERVED)
    dims = ("y", "x", "t")
    given = flow.mask is not None
    chc = np.ones((h, w)) if not given else np.asarray(flow.mask, dtype=np.float64)
    meta = _metadata(flow, ex)
    U, V = ex.velocity(flow.u, flow.v)
    va = _nc_var_attrs(ex, given)
    data_vars = {
        "u": (dims, U[:, :, None], va["u"]),
        "v": (dims, V[:, :, None], va["v"]),
        "chc": (dims, chc[:, :, None], va["chc"]),
    }
    for name, a in fields.items():
        data_vars[name] = (dims, np.asarray(a, dtype=np.float64)[:, :, None])
    coords = _nc_coords(flow.shape, ex, [0.0], ex.time_unit)
    attrs = dict(meta)
    attrs.update({"delta_t": ex.dt or 0.0, "files": []})
    ds = xr.Dataset(data_vars=data_vars, coords=coords, attrs=attrs)
    enc = {k: {"zlib": True, "complevel": 4} for k in data_vars} if compress else None
    ds.to_netcdf(path, engine="h5netcdf", encoding=enc)


def _load_nc(path: Path) -> Flow:
    _h5py()
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    for name in ("u", "v"):
        if name not in ds:
            raise ValueError(f"{path.name}: no variable {name!r}; expected the pivpy layout "
                             "(u, v, chc over dims y, x, t)")
    if "t" in ds.dims:
        if ds.sizes["t"] != 1:
            raise ValueError(f"{path.name} holds {ds.sizes['t']} time steps; load_flow reads "
                             "one: select one with xarray first (ds.isel(t=i))")
        ds = ds.isel(t=0)

    def grid(name):
        return np.asarray(ds[name].transpose("y", "x").values, dtype=np.float64)

    meta = {k: str(v) for k, v in ds.attrs.items() if isinstance(v, str)}
    info = _info_from_meta(meta)
    ex = Export.from_json(meta.get("femflow_export"))
    h, w = ds.sizes["y"], ds.sizes["x"]
    xs, ys = ds["x"].values / (ex.scale or 1.0), ds["y"].values / (ex.scale or 1.0)
    if ex.y_up:
        ys = (h - 1) - ys
    if ex.scale is not None:  # undo the rounding of the physical coordinates
        xs = np.where(np.abs(xs - np.rint(xs)) < 1e-6, np.rint(xs), xs)
        ys = np.where(np.abs(ys - np.rint(ys)) < 1e-6, np.rint(ys), ys)
    if not (np.array_equal(xs, np.arange(w)) and np.array_equal(ys, np.arange(h))):
        warnings.warn(f"{path.name}: coordinates are not the pixel grid 0..W-1, 0..H-1; the "
                      "Flow keeps array order, the coordinates go to info['grid_x'/'grid_y']",
                      UserWarning, stacklevel=3)
        info["grid_x"], info["grid_y"] = xs.tolist(), ys.tolist()
    mask = None
    if "chc" in ds:
        chc = grid("chc")
        given = ds["chc"].attrs.get("femflow_mask")
        if given is None:
            given = not np.all(chc == 1)
        mask = (chc == 1) if int(given) else None
    skip = set(_NC_RESERVED) | {"mask"}
    fields = {k: grid(k) for k in ds.data_vars if k not in skip
              and set(ds[k].dims) == {"y", "x"}}
    u, v = ex.image_velocity(grid("u"), grid("v"))
    return Flow(u, v, fields=fields, info=info, mask=mask)


# --------------------------------------------------------------------------- npz
def _save_npz(flow: Flow, path: Path, compress: bool, ex: Export) -> None:
    fields = _field_arrays(flow, ())
    U, V = ex.velocity(flow.u, flow.v)
    arrays = {"u": U, "v": V}
    if flow.mask is not None:
        arrays["mask"] = np.asarray(flow.mask, dtype=bool)
    for name, a in fields.items():
        if "/" in name:
            raise ValueError(f"field name {name!r} must not contain '/'")
        arrays["fields/" + name] = a
    meta = _metadata(flow, ex)
    arrays["field_names"] = np.array(json.dumps(list(fields)))
    arrays["info"] = np.array(meta.pop("femflow_info"))
    for k, v in meta.items():
        arrays[k] = np.array(v)
    with open(path, "wb") as fh:
        (np.savez_compressed if compress else np.savez)(fh, **arrays)


def _load_npz(path: Path) -> Flow:
    with np.load(path, allow_pickle=False) as z:
        if "u" not in z.files or "v" not in z.files:
            raise ValueError(f"{path.name}: not a femflow .npz (no 'u'/'v' arrays)")
        names = json.loads(str(z["field_names"])) if "field_names" in z.files else [
            k[len("fields/"):] for k in z.files if k.startswith("fields/")]
        fields = {n: z["fields/" + n] for n in names}
        info = json.loads(str(z["info"])) if "info" in z.files else {}
        mask = z["mask"] if "mask" in z.files else None
        ex = Export.from_json(str(z["femflow_export"]) if "femflow_export" in z.files else None)
        u, v = ex.image_velocity(np.asarray(z["u"], np.float64), np.asarray(z["v"], np.float64))
        return Flow(u, v, fields=fields, info=info, mask=mask)


# --------------------------------------------------------------------------- public API
def save_flow(flow: Flow, path: str | Path, *, compress: bool = True, scale: float | None = None,
              dt: float | None = None, y_up: bool = False, export: Export | None = None) -> Path:
    """Write a :class:`~femflow.Flow`; the format follows the suffix.

    Parameters
    ----------
    flow : Flow
        The result (u, v (H, W) px/frame, fields, info, mask).
    path : str or Path
        Target file; suffix ``.vtu``, ``.xdmf`` (+ ``.h5`` beside it),
        ``.nc`` or ``.npz`` (see the module docstring for each layout).
        Every file states :data:`femflow.flow.CONVENTIONS`, the method and
        the units ``px/frame`` in its metadata.
    compress : bool
        zlib/gzip-compress the arrays (all formats).
    scale : float, optional
        m per px: coordinates in m, velocities ``u · scale / dt``.
    dt : float, optional
        s per frame interval: velocities per second, vorticity and
        divergence in 1/s.  With both: m/s; the units are in the metadata.
    y_up : bool
        Physical axes with y pointing up (see :class:`Export`), so that
        ParaView's default view shows the field as the camera image.
    export : Export, optional
        The same three settings as one object (instead of the keywords).

    Returns
    -------
    Path
        The path written.
    """
    _check_flow(flow)
    ex = as_export(export, scale=scale, dt=dt, y_up=y_up)
    path = Path(path)
    suf = _suffix(path, FLOW_SUFFIXES, "save a flow as")
    if not path.parent.exists():
        raise ValueError(f"directory {str(path.parent)!r} does not exist; create it first")
    writer = {".vtu": _save_vtu, ".xdmf": _save_xdmf, ".nc": _save_nc, ".npz": _save_npz}[suf]
    writer(flow, path, bool(compress), ex)
    log.info("wrote %s (%s, %d x %d)", path, suf, *flow.shape)
    return path


def save_fem(flow: Flow, path: str | Path, *, compress: bool = True) -> Path:
    """Write the Taylor–Hood layout of an Optical Stokes Flow result (``.vtu`` / ``.xdmf``).

    One biquadratic ``quad9`` cell per 2×2 pixel block (the Q2 velocity element of
    :mod:`femflow.estimators.stokes`): its nine nodes are pixel centres at
    ``(x, y, z) = (col, row, 0)``, so ``u``, ``v`` and the forces are the nodal
    values, and ParaView interpolates them biquadratically.  The Q1 pressure lives on
    the cell corners (every second pixel); the mid-edge and centre nodes carry its
    bilinear interpolant, i.e. the same piecewise bilinear field.  An even image side
    has no whole last element: its last row/column is left out.  With
    ``backwarp=False`` the velocity written is exactly the Q2 solution (otherwise the
    field moved to the frame-1 grid).  Metadata as in :func:`save_flow`.

    Parameters
    ----------
    flow : Flow
        A result with ``fields["pressure"]`` (``method="stokes"``).
    path : str or Path
        ``.vtu`` or ``.xdmf`` (+ ``.h5``).

    Returns
    -------
    Path
    """
    _check_flow(flow)
    path = Path(path)
    suf = _suffix(path, (".vtu", ".xdmf"), "save a Taylor–Hood solution as")
    if "pressure" not in flow.fields:
        raise ValueError("save_fem needs a Stokes result with fields['pressure'] "
                         "(estimate with method='stokes'); use save_flow for other methods")
    if not path.parent.exists():
        raise ValueError(f"directory {str(path.parent)!r} does not exist; create it first")
    h, w = flow.shape
    h, w = h - 1 + h % 2, w - 1 + w % 2  # whole 2x2 elements only
    if min(h, w) < 3:
        raise ValueError(f"flow {flow.shape} is too small for a Q2 element (need 3 x 3 pixels)")
    rows, cols = np.mgrid[0:h, 0:w]
    points = np.column_stack([cols.ravel(), rows.ravel(), np.zeros(h * w)]).astype(np.float64)
    idx = np.arange(h * w).reshape(h, w)
    r, c = np.mgrid[0:h - 1:2, 0:w - 1:2]
    r, c = r.ravel(), c.ravel()
    # VTK/meshio quad9 order: 4 corners (counter-clockwise), 4 edge midpoints, centre
    q9 = np.column_stack([idx[r, c], idx[r, c + 2], idx[r + 2, c + 2], idx[r + 2, c],
                          idx[r, c + 1], idx[r + 1, c + 2], idx[r + 2, c + 1], idx[r + 1, c],
                          idx[r + 1, c + 1]])
    crop = (slice(0, h), slice(0, w))
    pd = {"u": flow.u[crop].ravel(), "v": flow.v[crop].ravel(),
          "displacement": np.column_stack([flow.u[crop].ravel(), flow.v[crop].ravel(),
                                           np.zeros(h * w)])}
    for name, a in _field_arrays(flow, _MESH_RESERVED).items():
        pd[name] = np.asarray(a)[crop].ravel()
    if "force_x" in flow.fields and "force_y" in flow.fields:
        pd["force"] = np.column_stack([pd["force_x"], pd["force_y"], np.zeros(h * w)])
    mesh = meshio.Mesh(points, [("quad9", q9)], point_data=pd)
    meta = _metadata(flow, Export())  # native layout: px/frame, image axes
    meta["layout"] = ("Taylor-Hood Q2-Q1: quad9 cells, one per 2x2 pixel block; velocity "
                      "biquadratic at the nine nodes, pressure bilinear from the corners")
    if suf == ".vtu":
        meshio.write(path, mesh, file_format="vtu", binary=True,
                     compression="zlib" if compress else None)
        _insert_vtu_field_data(path, {k: _str_to_bytes_array(v) for k, v in meta.items()},
                               _xml_comment(meta))
    else:
        meshio.write(path, mesh, file_format="xdmf", data_format="HDF",
                     compression="gzip" if compress else None)
        with _h5py().File(path.with_suffix(".h5"), "a") as f:
            for k, v in meta.items():
                f.attrs[k] = v
        _insert_comment(path, _xml_comment(meta), "Xdmf")
    log.info("wrote %s (Taylor-Hood, %d quad9 cells)", path, len(q9))
    return path


def load_flow(path: str | Path) -> Flow:
    """Read a flow written by :func:`save_flow` (or a pivpy-layout ``.nc``).

    Parameters
    ----------
    path : str or Path
        A ``.vtu``, ``.xdmf``, ``.nc`` or ``.npz`` file.

    Returns
    -------
    Flow
        ``u``, ``v`` in px/frame and image axes (a file exported with
        ``scale``/``dt``/``y_up`` is converted back), ``fields`` (derived
        vorticity/divergence are not fields and are recomputed by the
        Flow), ``info`` (from the JSON
        metadata; tuples come back as lists) and ``mask``.
    """
    path = Path(path)
    suf = _suffix(path, FLOW_SUFFIXES, "load a flow from")
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    reader = {".vtu": _load_vtu, ".xdmf": _load_xdmf, ".nc": _load_nc, ".npz": _load_npz}[suf]
    return reader(path)


# --------------------------------------------------------------------------- time series
class _TimeSeriesWriter(meshio.xdmf.TimeSeriesWriter):
    """meshio's XDMF time-series writer with the ``.h5`` beside the ``.xdmf``.

    meshio opens ``<stem>.h5`` in the *current directory* (its references in
    the ``.xdmf`` are relative basenames); this opens it next to the file.
    """

    def __enter__(self):
        h5py = _h5py()
        self.h5_filename = str(self.filename.with_suffix(".h5"))
        self.h5_file = h5py.File(self.h5_filename, "w")
        return self


def _series_flows(flows):
    for k, flow in enumerate(flows):
        _check_flow(flow)
        yield k, flow


def save_series(flows, path: str | Path, *, times, time_units: str | None = None,
                names=None, compress: bool = True, scale: float | None = None,
                dt: float | None = None, y_up: bool = False,
                export: Export | None = None) -> Path:
    """Write flows on one pixel grid as one time series (one flow in memory at a time).

    Parameters
    ----------
    flows : iterable of Flow
        T flows of equal shape (H, W), consumed once in order (a generator
        that loads one result at a time keeps memory at one frame).
    path : str or Path
        ``.nc``: NetCDF-4 in the pivpy layout, dims ``(y, x, t)``, the same
        variables and attributes as :func:`save_flow` writes for one flow,
        chunked per time step.  ``.xdmf``: an XDMF temporal collection
        (+ ``<name>.h5``) with one grid and one step per flow, which
        ParaView opens as one animated dataset.
    times : (T,) array_like of float
        Time of each flow, e.g. the index of its first frame.
    time_units : str, optional
        Units of ``times`` (default ``"s"`` with ``dt``, else ``"frame"``).
    names : sequence of str, optional
        One label per flow (e.g. the result file), stored as ``files``.
    compress, scale, dt, y_up, export
        As in :func:`save_flow`.

    Returns
    -------
    Path
    """
    ex = as_export(export, scale=scale, dt=dt, y_up=y_up)
    path = Path(path)
    suf = _suffix(path, SERIES_SUFFIXES, "save a time series as")
    if not path.parent.exists():
        raise ValueError(f"directory {str(path.parent)!r} does not exist; create it first")
    times = np.asarray(times, dtype=np.float64).ravel()
    if times.size == 0 or not np.all(np.isfinite(times)):
        raise ValueError(f"times must be a non-empty array of finite numbers, got {times!r}")
    if names is not None:
        names = [str(n) for n in names]
        if len(names) != times.size:
            raise ValueError(f"{len(names)} names for {times.size} times; give one per flow")
    tu = time_units or ex.time_unit
    writer = _save_series_nc if suf == ".nc" else _save_series_xdmf
    n = writer(_series_flows(flows), path, times, tu, names, bool(compress), ex)
    if n != times.size:
        raise ValueError(f"got {n} flows for {times.size} times; give one time per flow")
    log.info("wrote %s (%d steps)", path, n)
    return path


def _save_series_nc(flows, path, times, tu, names, compress, ex) -> int:
    import h5netcdf

    _h5py()
    n = 0
    with h5netcdf.File(path, "w") as f:
        for k, flow in flows:
            if k >= times.size:
                raise ValueError(f"more flows than the {times.size} times given")
            h, w = flow.shape
            given = flow.mask is not None
            if k == 0:
                shape0 = flow.shape
                fields0 = list(_field_arrays(flow, _NC_RESERVED))
                f.dimensions = {"y": h, "x": w, "t": times.size}
                for name, (dim, data, attrs) in _nc_coords(flow.shape, ex, times, tu).items():
                    var = f.create_variable(name, (dim,), data=data)
                    var.attrs.update(attrs)
                kw = {"chunks": (h, w, 1)}
                if compress:
                    kw.update(compression="gzip", compression_opts=4)
                va = _nc_var_attrs(ex, True)
                va["chc"]["femflow_mask"] = int(given)
                for name in ["u", "v", "chc", *fields0]:
                    var = f.create_variable(name, ("y", "x", "t"), np.float64, fillvalue=np.nan,
                                            **kw)
                    var.attrs.update(va.get(name, {}))
                meta = _metadata(flow, ex)
                meta["femflow_info"] = _to_json({"first": flow.info})
                f.attrs.update(meta)
                f.attrs["delta_t"] = ex.dt or 0.0
                f.attrs["files"] = json.dumps(names or [])
            elif flow.shape != shape0:
                raise ValueError(f"flow {k} has shape {flow.shape}, the first {shape0}; a time "
                                 "series needs one pixel grid")
            U, V = ex.velocity(flow.u, flow.v)
            f.variables["u"][:, :, k] = U
            f.variables["v"][:, :, k] = V
            f.variables["chc"][:, :, k] = (np.ones((h, w)) if not given
                                           else np.asarray(flow.mask, np.float64))
            for name in fields0:
                if name in flow.fields:
                    f.variables[name][:, :, k] = np.asarray(flow.fields[name], np.float64)
            n = k + 1
    return n


def _save_series_xdmf(flows, path, times, tu, names, compress, ex) -> int:
    h5py = _h5py()
    n = 0
    meta = None
    with _TimeSeriesWriter(path) as writer:
        for k, flow in flows:
            if k >= times.size:
                raise ValueError(f"more flows than the {times.size} times given")
            if k == 0:
                shape0 = flow.shape
                points, quads = _grid_geometry(flow.shape, ex)
                writer.write_points_cells(points, [("quad", quads)])
                meta = _metadata(flow, ex)
                meta["femflow_info"] = _to_json({"first": flow.info})
            elif flow.shape != shape0:
                raise ValueError(f"flow {k} has shape {flow.shape}, the first {shape0}; a time "
                                 "series needs one pixel grid")
            pd, _, _ = _point_data(flow, ex)
            writer.write_data(float(times[k]), point_data=pd)
            n = k + 1
    if meta is not None:
        with h5py.File(path.with_suffix(".h5"), "a") as f:
            for key, val in meta.items():
                f.attrs[key] = val
            f.attrs["femflow_shape"] = np.asarray(shape0, dtype=np.int64)
            f.attrs["time_units"] = tu
            f.attrs["files"] = json.dumps(names or [])
        _insert_comment(path, _xml_comment(meta), "Xdmf")
    return n


# --------------------------------------------------------------------------- particles
@dataclass(frozen=True)
class PointData:
    """Particles read back by :func:`load_points`.

    Attributes
    ----------
    points : (N, d) float64
        Positions in (x, y[, z]) order, px.
    vectors : (N, d) float64 or None
        Displacements, px/frame.
    point_data : dict[str, ndarray]
        Per-particle arrays ((N,) or (N, k)).
    lines : (M, 2) int64 or None
        Track segments as pairs of point indices.
    info : dict
        Metadata given to :func:`save_points` plus ``conventions``.
    """

    points: np.ndarray
    vectors: np.ndarray | None = None
    point_data: dict = field(default_factory=dict)
    lines: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def _as_segments(lines, n: int) -> np.ndarray:
    """(M, 2) int64 segments from an (M, 2) array or a list of polylines."""
    if isinstance(lines, np.ndarray) and lines.ndim == 2:
        segs = [lines]
    else:
        segs = []
        for tr in lines:
            t = np.asarray(tr)
            if t.ndim != 1 or t.size < 2:
                raise ValueError("each track must be a 1-D sequence of ≥ 2 point indices, got "
                                 f"shape {t.shape}")
            segs.append(np.column_stack([t[:-1], t[1:]]))
    out = np.concatenate(segs, axis=0) if segs else np.zeros((0, 2), dtype=np.int64)
    if out.shape[1:] != (2,) or not (np.issubdtype(out.dtype, np.integer) or out.size == 0):
        raise ValueError(f"lines must be (M, 2) integer point-index pairs or a list of index "
                         f"sequences, got {out.dtype} {out.shape}")
    out = out.astype(np.int64)
    if out.size and (out.min() < 0 or out.max() >= n):
        raise ValueError(f"line indices must lie in [0, {n - 1}]")
    return out


def save_points(path: str | Path, points, vectors=None, *, point_data: dict | None = None,
                lines=None, info: dict | None = None) -> Path:
    """Write particles (and their displacement vectors or tracks) as VTK data.

    Parameters
    ----------
    path : str or Path
        ``.vtu`` (meshio unstructured grid) or ``.vtp`` (VTK poly data).
    points : (N, 2) or (N, 3) array
        Positions in (x, y[, z]) order, px (x = column, y = row, down).
    vectors : (N, d) array, optional
        Displacements (same d), written as 3-vector ``displacement`` for
        ParaView glyphs plus its ``magnitude``.
    point_data : dict of (N,) or (N, k) arrays, optional
        E.g. ``{"inlier": m.inlier, "target": m.target}``; bool arrays are
        stored as 0/1 and come back as bool.
    lines : (M, 2) int array or list of index sequences, optional
        Tracks: pairs of point indices, or polylines (split into segments).
    info : dict, optional
        Metadata (JSON-serialisable); the conventions are always added.

    Returns
    -------
    Path
    """
    path = Path(path)
    suf = _suffix(path, POINT_SUFFIXES, "save points as")
    p = as_points(points, name="points")
    n, d = p.shape
    pts3 = np.zeros((n, 3))
    pts3[:, :d] = p
    pd: dict[str, np.ndarray] = {}
    if vectors is not None:
        vec = as_points(vectors, name="vectors")
        if vec.shape != p.shape:
            raise ValueError(f"vectors have shape {vec.shape}, points {p.shape}; need one "
                             "vector per point with the same dimension")
        v3 = np.zeros((n, 3))
        v3[:, :d] = vec
        pd["displacement"] = v3
        pd["magnitude"] = np.linalg.norm(vec, axis=1)
    bool_names = []
    for k, a in (point_data or {}).items():
        if k in ("displacement", "magnitude"):
            raise ValueError(f"point_data key {k!r} is reserved; rename it")
        a = np.asarray(a)
        if a.shape[:1] != (n,) or a.ndim > 2:
            raise ValueError(f"point_data[{k!r}] has shape {a.shape}; need ({n},) or ({n}, k)")
        if a.dtype == bool:
            a = a.astype(np.uint8)
            bool_names.append(k)
        pd[k] = a
    segs = None if lines is None else _as_segments(lines, n)
    meta = {"conventions": CONVENTIONS + "; points are (x, y[, z]) in px",
            "femflow_version": _version(),
            "femflow_points": json.dumps({"dim": d, "has_vectors": vectors is not None,
                                          "bool_fields": bool_names}),
            "femflow_info": _to_json(info or {})}
    if suf == ".vtu":
        cells = [("vertex", np.arange(n, dtype=np.int64)[:, None])]
        if segs is not None and len(segs):
            cells.append(("line", segs))
        mesh = meshio.Mesh(pts3, cells, point_data=pd)
        meshio.write(path, mesh, file_format="vtu", binary=True, compression="zlib")
        _insert_vtu_field_data(path, {k: _str_to_bytes_array(v) for k, v in meta.items()},
                               "<!-- femflow particles; conventions: "
                               + meta["conventions"].replace("--", "- -") + " -->\n")
    else:
        _write_vtp(path, pts3, pd, segs, meta)
    log.info("wrote %d points to %s", n, path)
    return path


def _write_vtp(path: Path, pts3, pd, segs, meta) -> None:
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints, vtkStringArray
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    n = len(pts3)
    poly = vtkPolyData()
    vp = vtkPoints()
    vp.SetData(numpy_to_vtk(np.ascontiguousarray(pts3), deep=True))
    poly.SetPoints(vp)

    def cell_array(conn: np.ndarray, k: int) -> vtkCellArray:
        ca = vtkCellArray()
        offs = np.arange(0, conn.size + 1, k, dtype=np.int64)
        ca.SetData(numpy_to_vtkIdTypeArray(offs, deep=True),
                   numpy_to_vtkIdTypeArray(np.ascontiguousarray(conn.ravel(), np.int64),
                                           deep=True))
        return ca

    poly.SetVerts(cell_array(np.arange(n, dtype=np.int64), 1))
    if segs is not None and len(segs):
        poly.SetLines(cell_array(segs, 2))
    for k, a in pd.items():
        arr = numpy_to_vtk(np.ascontiguousarray(a), deep=True)
        arr.SetName(k)
        poly.GetPointData().AddArray(arr)
    for k, v in meta.items():
        s = vtkStringArray()
        s.SetName(k)
        s.InsertNextValue(v)
        poly.GetFieldData().AddArray(s)
    w = vtkXMLPolyDataWriter()
    w.SetFileName(str(path))
    w.SetInputData(poly)
    w.SetDataModeToBinary()
    if w.Write() != 1:
        raise OSError(f"VTK could not write {path}")


def _read_vtp(path: Path):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    poly = r.GetOutput()
    if poly is None or poly.GetPoints() is None:
        raise ValueError(f"{path.name}: not a readable VTK poly data file")
    pts3 = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    pd = {}
    pdat = poly.GetPointData()
    for i in range(pdat.GetNumberOfArrays()):
        a = pdat.GetArray(i)
        pd[a.GetName()] = vtk_to_numpy(a).copy()
    meta = {}
    fdat = poly.GetFieldData()
    for i in range(fdat.GetNumberOfArrays()):
        a = fdat.GetAbstractArray(i)
        if a.GetDataTypeAsString() == "string" and a.GetNumberOfValues():
            meta[a.GetName()] = a.GetValue(0)
    segs = None
    lines = poly.GetLines()
    if lines is not None and lines.GetNumberOfCells():
        conn = vtk_to_numpy(lines.GetConnectivityArray()).astype(np.int64)
        offs = vtk_to_numpy(lines.GetOffsetsArray()).astype(np.int64)
        if not np.all(np.diff(offs) == 2):
            raise ValueError(f"{path.name}: lines are not 2-point segments")
        segs = conn.reshape(-1, 2)
    return pts3, pd, segs, meta


def load_points(path: str | Path) -> PointData:
    """Read particles written by :func:`save_points`.

    Returns
    -------
    PointData
        ``points`` (N, d), ``vectors`` (N, d) or None, ``point_data``,
        ``lines`` (M, 2) or None, ``info`` (the saved info plus
        ``conventions``).
    """
    path = Path(path)
    suf = _suffix(path, POINT_SUFFIXES, "load points from")
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if suf == ".vtu":
        mesh = meshio.read(path, file_format="vtu")
        pts3 = np.asarray(mesh.points, dtype=np.float64)
        pd = {k: np.asarray(a) for k, a in mesh.point_data.items()}
        meta = {k: _bytes_array_to_str(a) for k, a in mesh.field_data.items()
                if np.asarray(a).dtype == np.uint8}
        segs = None
        for block in mesh.cells:
            if block.type == "line":
                segs = np.asarray(block.data, dtype=np.int64)
    else:
        pts3, pd, segs, meta = _read_vtp(path)
    desc = json.loads(meta.get("femflow_points", "{}"))
    d = int(desc.get("dim", 3 if np.any(pts3[:, 2] != 0) else 2))
    vectors = None
    if desc.get("has_vectors", "displacement" in pd):
        vectors = np.asarray(pd["displacement"], dtype=np.float64)[:, :d]
    pd.pop("displacement", None)
    pd.pop("magnitude", None)
    for k in desc.get("bool_fields", []):
        pd[k] = pd[k].astype(bool)
    info = json.loads(meta.get("femflow_info", "{}"))
    if not isinstance(info, dict):
        info = {"info": info}
    if "conventions" in meta:
        info.setdefault("conventions", meta["conventions"])
    return PointData(points=pts3[:, :d].copy(), vectors=vectors, point_data=pd,
                     lines=segs, info=info)
