"""Generate the fitted domain meshes of femflow (pure Python: numpy, scipy, scikit-fem, meshio).

Meshes (triangles, named boundary facets):

``annulus.msh``
    Annular gap between circles R1 = 100 and R2 = 220 centred at the origin
    (Taylor–Couette-like gap flows).  Boundaries ``"inner"``, ``"outer"``.
``channel_cylinders.msh``
    Channel [0, 800] x [0, 300] around two cylinders of radius 40 centred at
    (250, 150) and (550, 150) (wake / cylinder-flow studies with Stokes priors).
    Boundaries ``"inlet"`` (x = 0), ``"outlet"`` (x = 800), ``"walls"`` (y = 0, 300),
    ``"cylinders"``.

Construction: concentric rings of points around every circle (point spacing h),
a hexagonal lattice of points in the rest of the domain, a Delaunay triangulation of
all points, and removal of the triangles inside holes.  Boundary edges are checked to
lie on the intended curves.  Run ``python meshes/make_meshes.py`` to rewrite the files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import Delaunay
from skfem import MeshTri

HERE = Path(__file__).resolve().parent


def _ring(center, radius, h, phase=0.0):
    n = max(8, int(round(2 * np.pi * radius / h)))
    a = phase * 2 * np.pi / n + np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack((center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)))


def _hex_lattice(xmin, xmax, ymin, ymax, h):
    dy = h * np.sqrt(3) / 2
    rows = np.arange(ymin, ymax + 1e-9, dy)
    pts = []
    for j, y in enumerate(rows):
        x = np.arange(xmin + (0.5 * h if j % 2 else 0.0), xmax + 1e-9, h)
        pts.append(np.column_stack((x, np.full_like(x, y))))
    return np.vstack(pts)


def _segment(p0, p1, h):
    n = max(1, int(round(np.hypot(*(np.subtract(p1, p0))) / h)))
    s = np.linspace(0, 1, n, endpoint=False)[:, None]
    return np.asarray(p0) + s * (np.asarray(p1) - np.asarray(p0))


def _triangulate(points, inside_hole):
    tri = Delaunay(points)
    t = tri.simplices
    centroids = points[t].mean(axis=1)
    t = t[~inside_hole(centroids)]
    # drop unused points and renumber
    used = np.unique(t)
    remap = -np.ones(points.shape[0], dtype=np.int64)
    remap[used] = np.arange(used.size)
    return MeshTri(points[used].T.copy(), remap[t].T.copy())


def _check_boundary(mesh, on_curve, tol):
    mid = mesh.p[:, mesh.facets[:, mesh.boundary_facets()]].mean(axis=1)
    ends = mesh.p[:, mesh.facets[:, mesh.boundary_facets()]]
    ok = on_curve(ends[:, 0], tol) & on_curve(ends[:, 1], tol)
    if not ok.all():
        raise RuntimeError(f"{(~ok).sum()} boundary edges off the domain boundary at "
                           f"{mid[:, ~ok].T[:3]}")


def annulus(r1: float = 100.0, r2: float = 220.0, h: float = 10.0) -> MeshTri:
    """Annular gap r1 < |x| < r2, boundaries ``inner`` and ``outer``; edge length ~h."""
    nr = max(2, int(round((r2 - r1) / h)))
    radii = np.linspace(r1, r2, nr + 1)
    pts = np.vstack([_ring((0.0, 0.0), r, h, phase=0.5 * (k % 2)) for k, r in enumerate(radii)])
    mesh = _triangulate(pts, lambda c: np.hypot(c[:, 0], c[:, 1]) < r1)

    def on_curve(x, tol):
        r = np.hypot(x[0], x[1])
        return (np.abs(r - r1) < tol) | (np.abs(r - r2) < tol)

    _check_boundary(mesh, on_curve, 1e-8 * r2)
    return mesh.with_boundaries({
        "inner": lambda x: np.hypot(x[0], x[1]) < 0.5 * (r1 + r2),
        "outer": lambda x: np.hypot(x[0], x[1]) > 0.5 * (r1 + r2),
    })


def channel_cylinders(
    length: float = 800.0,
    height: float = 300.0,
    centers: tuple[tuple[float, float], ...] = ((250.0, 150.0), (550.0, 150.0)),
    radius: float = 40.0,
    h: float = 10.0,
    layers: int = 3,
) -> MeshTri:
    """Channel [0, length] x [0, height] with cylinders; boundaries ``inlet``, ``outlet``,
    ``walls``, ``cylinders``; edge length ~h."""
    corners = [(0, 0), (length, 0), (length, height), (0, height)]
    frame = np.vstack([_segment(corners[i], corners[(i + 1) % 4], h) for i in range(4)])
    rings = [_ring(c, radius + k * h, h, phase=0.5 * (k % 2))
             for c in centers for k in range(layers)]
    lattice = _hex_lattice(h, length - h, h, height - h, h)
    keep = np.ones(lattice.shape[0], dtype=bool)
    for c in centers:
        keep &= np.hypot(lattice[:, 0] - c[0], lattice[:, 1] - c[1]) > radius + (layers - 0.3) * h
    keep &= (lattice[:, 0] > 0.6 * h) & (lattice[:, 0] < length - 0.6 * h)
    keep &= (lattice[:, 1] > 0.6 * h) & (lattice[:, 1] < height - 0.6 * h)
    pts = np.vstack([frame, *rings, lattice[keep]])

    def in_cyl(x, r):
        return np.any([np.hypot(x[0] - c[0], x[1] - c[1]) < r for c in centers], axis=0)

    mesh = _triangulate(pts, lambda cen: in_cyl(cen.T, radius))

    def on_curve(x, tol):
        on_rect = ((np.abs(x[0]) < tol) | (np.abs(x[0] - length) < tol)
                   | (np.abs(x[1]) < tol) | (np.abs(x[1] - height) < tol))
        on_c = np.any([np.abs(np.hypot(x[0] - c[0], x[1] - c[1]) - radius) < tol
                       for c in centers], axis=0)
        return on_rect | on_c

    _check_boundary(mesh, on_curve, 1e-8 * length)
    tol = 1e-8 * length
    return mesh.with_boundaries({
        "inlet": lambda x: np.abs(x[0]) < tol,
        "outlet": lambda x: np.abs(x[0] - length) < tol,
        "walls": lambda x: ((np.abs(x[1]) < tol) | (np.abs(x[1] - height) < tol))
        & (x[0] > tol) & (x[0] < length - tol),
        "cylinders": lambda x: in_cyl(x, radius + 0.5 * h),
    })


def write_all(folder: Path = HERE) -> list[Path]:
    """Write ``annulus.msh`` and ``channel_cylinders.msh`` (gmsh 4.1 binary via meshio)."""
    out = []
    for name, make in (("annulus", annulus), ("channel_cylinders", channel_cylinders)):
        path = Path(folder) / f"{name}.msh"
        make().save(path, file_format="gmsh", binary=True)
        out.append(path)
    return out


if __name__ == "__main__":
    for p in write_all():
        print(p.name)
