"""Meshes: image grids (one node per pixel), Delaunay meshes of point sets, fitted domains.

Conventions
-----------
Image grids carry one mesh node per pixel.  Node ``k = row * W + col`` sits at
``(x, y) = (col * spacing, row * spacing)``: x is the column, y the row, pointing
*down* as in images.  Element connectivity is ordered so that every Jacobian is
positive in the (x, y) coordinate system (skfem integrates with ``|det J|`` anyway,
but positive orientation keeps normals and facet orientation consistent).

Delaunay meshes keep the input order: node ``i`` is ``points[i]`` (thesis §4.2,
App. A.3: P1 interpolation of per-particle vectors on the Delaunay mesh of S).

Fitted domain meshes (annular gap, channel with two cylinders) live in the
``meshes/`` folder at the repository root; :func:`load_mesh` reads them and
regenerates them in memory when the files are not available (e.g. a wheel
install).
"""

from __future__ import annotations

import importlib.util
import logging
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
from skfem import MeshQuad, MeshTet, MeshTri

from .grid import check_grid

__all__ = ["image_grid", "delaunay", "load_mesh", "available_meshes", "MESH_DIR"]

logger = logging.getLogger(__name__)

#: Folder with the fitted domain meshes and the scripts that made them.
MESH_DIR = Path(__file__).resolve().parents[2] / "meshes"


def image_grid(
    shape: tuple[int, int],
    *,
    kind: Literal["quad", "tri"] = "quad",
    spacing: float = 1.0,
) -> MeshQuad | MeshTri:
    """Structured mesh with one node per pixel of an ``(H, W)`` image.

    Parameters
    ----------
    shape : (int, int)
        Image shape ``(H, W)``; both must be >= 2.
    kind : {"quad", "tri"}
        ``"quad"``: ``(H-1)(W-1)`` bilinear cells (Q1/Q2); ``"tri"``: each cell split
        along its (row, col)->(row+1, col+1) diagonal into two triangles (P1/P2).
        All cells are counter-clockwise in (x, y): ``det J > 0``.
    spacing : float
        Pixel spacing Δx (> 0); node coordinates are ``(col, row) * spacing``.

    Returns
    -------
    skfem.MeshQuad or skfem.MeshTri
        ``mesh.p`` has shape ``(2, H*W)``; node ``k = row*W + col``.
    """
    if kind not in ("quad", "tri"):
        raise ValueError(f"kind must be 'quad' or 'tri', got {kind!r}")
    (H, W), spacing = check_grid(shape, spacing)
    if H * W >= 2**31:
        raise ValueError(f"grid {(H, W)} has too many nodes for int32 connectivity")

    col = np.arange(W, dtype=np.float64) * spacing
    row = np.arange(H, dtype=np.float64) * spacing
    p = np.empty((2, H * W), dtype=np.float64)
    p[0] = np.tile(col, H)
    p[1] = np.repeat(row, W)

    # lower-left node (row, col) of every cell, in cell order row-major
    k = (np.arange(H - 1, dtype=np.int32)[:, None] * W
         + np.arange(W - 1, dtype=np.int32)[None, :]).ravel()
    if kind == "quad":
        # (c,r) -> (c+1,r) -> (c+1,r+1) -> (c,r+1): counter-clockwise in (x, y), det J > 0
        t = np.vstack((k, k + 1, k + W + 1, k + W))
        return MeshQuad(p, t)
    t = np.empty((3, 2 * k.size), dtype=np.int32)
    t[:, 0::2] = np.vstack((k, k + 1, k + W + 1))
    t[:, 1::2] = np.vstack((k, k + W + 1, k + W))
    # keep the counter-clockwise order (MeshTri would sort t by default, flipping half of
    # the triangles to negative orientation)
    return MeshTri(p, t, sort_t=False)


def _simplex_volumes(points: np.ndarray, simplices: np.ndarray) -> np.ndarray:
    """Unsigned volumes of simplices ``(M, d+1)`` over ``points (N, d)`` -> ``(M,)``."""
    v0 = points[simplices[:, 0]]
    edges = points[simplices[:, 1:]] - v0[:, None, :]  # (M, d, d)
    d = points.shape[1]
    return np.abs(np.linalg.det(edges)) / (1.0 if d == 1 else float(np.prod(range(1, d + 1))))


def delaunay(points: np.ndarray, *, sliver_rtol: float = 1e-10) -> MeshTri | MeshTet:
    """Delaunay mesh of a 2-D or 3-D point set, node ``i`` at ``points[i]``.

    Parameters
    ----------
    points : (N, 2) or (N, 3) array_like
        Point coordinates in ``(x, y[, z])`` order (e.g. particle positions S).
    sliver_rtol : float, keyword-only
        Simplices with volume below ``sliver_rtol * mean simplex volume`` are treated
        as zero-volume slivers (numerically flat qhull artefacts) and removed; the
        count is logged.

    Returns
    -------
    skfem.MeshTri or skfem.MeshTet
        Node coordinates ``mesh.p == points.T``.

    Raises
    ------
    ValueError
        Wrong shape, fewer than ``d + 1`` points, non-finite values, duplicate
        points (indices named), or a degenerate (collinear / coplanar) point set.
    """
    from scipy.spatial import Delaunay, QhullError

    pts = np.asarray(points)
    if not np.issubdtype(pts.dtype, np.number) or np.iscomplexobj(pts):
        raise TypeError(f"points must be a real numeric (N, d) array, got dtype {pts.dtype}")
    pts = pts.astype(np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {pts.shape}")
    n, d = pts.shape
    if n < d + 1:
        raise ValueError(f"a {d}-D Delaunay mesh needs at least {d + 1} points, got {n}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise ValueError(
            f"points contain NaN/inf at indices {idx[:10].tolist()}"
            f"{' ...' if idx.size > 10 else ''}; remove or fix them"
        )
    _, inverse, counts = np.unique(pts, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    if (counts > 1).any():
        groups = [np.flatnonzero(inverse == g).tolist() for g in np.flatnonzero(counts > 1)[:5]]
        raise ValueError(
            f"{int((counts[counts > 1] - 1).sum())} duplicate point(s); identical index groups "
            f"{groups}{' ...' if (counts > 1).sum() > 5 else ''}; remove duplicates first"
        )
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] <= 1e-12 * sv[0]:
        what = "collinear" if d == 2 else "coplanar (or collinear)"
        raise ValueError(
            f"points are {what}: the set spans fewer than {d} dimensions, so no {d}-D "
            "Delaunay mesh exists"
        )
    try:
        tri = Delaunay(pts)
    except QhullError as exc:  # pragma: no cover - guarded by the checks above
        raise ValueError(f"Delaunay triangulation failed (degenerate point set?): {exc}") from exc

    simplices = tri.simplices
    vol = _simplex_volumes(pts, simplices)
    sliver = vol <= sliver_rtol * vol.mean()
    if sliver.any():
        logger.info("delaunay: removed %d zero-volume sliver simplices of %d",
                    int(sliver.sum()), simplices.shape[0])
        simplices = simplices[~sliver]
    used = np.zeros(n, dtype=bool)
    used[simplices.ravel()] = True
    if not used.all():
        idx = np.flatnonzero(~used)
        msg = (f"delaunay: {idx.size} point(s) are in no simplex (indices "
               f"{idx[:10].tolist()}); their basis functions have no support, so systems "
               "assembled on this mesh are singular there")
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    # orient positively (det J > 0)
    edges = pts[simplices[:, 1:]] - pts[simplices[:, [0]]]
    neg = np.linalg.det(edges) < 0
    simplices = simplices.copy()
    simplices[neg, 0], simplices[neg, 1] = simplices[neg, 1], simplices[neg, 0].copy()
    t = np.ascontiguousarray(simplices.T, dtype=np.int32)
    if d == 2:
        return MeshTri(pts.T.copy(), t, sort_t=False)
    return MeshTet(pts.T.copy(), t)


# --------------------------------------------------------------------------- fitted meshes

_GENERATORS = {
    "annulus": ("make_meshes", "annulus"),
    "channel_cylinders": ("make_meshes", "channel_cylinders"),
}


def available_meshes() -> tuple[str, ...]:
    """Names accepted by :func:`load_mesh`."""
    return tuple(_GENERATORS)


def _generate(name: str, **params):
    module, func = _GENERATORS[name]
    script = MESH_DIR / f"{module}.py"
    if script.is_file():
        spec = importlib.util.spec_from_file_location(f"_femflow_meshes_{module}", script)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
        return getattr(mod, func)(**params)
    raise FileNotFoundError(
        f"neither {name}.msh nor the generator script {script.name} was found in {MESH_DIR}; "
        "use a source checkout of femflow (the meshes/ folder is not part of the wheel)"
    )


def load_mesh(name: str, **params) -> MeshTri:
    """Load a fitted domain mesh from the ``meshes/`` folder.

    Parameters
    ----------
    name : str
        ``"annulus"`` (annular gap between circles R1 = 100 and R2 = 220 centred at the
        origin; boundaries ``"inner"``, ``"outer"``) or ``"channel_cylinders"`` (channel
        [0, 800] x [0, 300] around two cylinders of radius 40 at (250, 150) and
        (550, 150); boundaries ``"inlet"``, ``"outlet"``, ``"walls"``, ``"cylinders"``).
    **params
        Generator parameters (e.g. edge length ``h``, default 10): when given, the mesh is
        regenerated in memory instead of read from the stored file (refinement studies).

    Returns
    -------
    skfem.MeshTri
        With named boundary facets in ``mesh.boundaries``.

    Notes
    -----
    The ``.msh`` file is read with meshio when present; otherwise the generating
    function of ``meshes/make_meshes.py`` rebuilds the mesh in memory.
    """
    if name not in _GENERATORS:
        raise ValueError(f"unknown mesh {name!r}; available: {', '.join(available_meshes())}")
    if params:
        return _generate(name, **params)
    path = MESH_DIR / f"{name}.msh"
    if path.is_file():
        try:
            return _read_msh(path)
        except Exception as exc:  # noqa: BLE001 - fall back to regeneration
            logger.warning("could not read %s (%s); regenerating", path.name, exc)
    logger.info("mesh file %s missing; regenerating %r", path.name, name)
    return _generate(name)


def _read_msh(path: Path) -> MeshTri:
    import contextlib
    import io

    import meshio
    from skfem.io.meshio import from_meshio

    with contextlib.redirect_stdout(io.StringIO()):  # meshio's gmsh reader prints
        data = meshio.read(path)
    return from_meshio(data)
