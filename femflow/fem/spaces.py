"""Finite-element spaces on femflow meshes: scalar, vector and Taylor–Hood bases.

``order=1`` gives P1 (triangles, tetrahedra) or Q1 (quadrilaterals) — on an image
grid one basis function per pixel (§3.4); ``order=2`` gives P2 / Q2.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from skfem import (
    Basis,
    ElementQuad1,
    ElementQuad2,
    ElementTetP1,
    ElementTetP2,
    ElementTriP1,
    ElementTriP2,
    ElementVector,
    Mesh,
    MeshQuad,
    MeshTet,
    MeshTri,
)

__all__ = ["element", "scalar", "vector", "taylor_hood", "at_quadrature"]

_ELEMENTS = {
    (MeshTri, 1): ElementTriP1,
    (MeshTri, 2): ElementTriP2,
    (MeshQuad, 1): ElementQuad1,
    (MeshQuad, 2): ElementQuad2,
    (MeshTet, 1): ElementTetP1,
    (MeshTet, 2): ElementTetP2,
}


def element(mesh: Mesh, order: int = 1):
    """The Lagrange element of ``order`` (1 or 2) matching the cell type of ``mesh``."""
    for (cls, o), elem in _ELEMENTS.items():
        if isinstance(mesh, cls) and o == order:
            return elem()
    if order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    raise TypeError(f"unsupported mesh type {type(mesh).__name__}; use MeshTri, MeshQuad or "
                    "MeshTet (femflow.fem.meshes)")


def _intorder(mesh: Mesh, order: int, intorder: int | None) -> int:
    if intorder is not None:
        return int(intorder)
    # exact for mass matrices of the element (Q elements: tensor-product degree 2*order)
    return 2 * order


def scalar(mesh: Mesh, order: int = 1, *, intorder: int | None = None) -> Basis:
    """Scalar Lagrange basis (P1/P2 or Q1/Q2).

    Parameters
    ----------
    mesh : skfem Mesh
    order : {1, 2}
    intorder : int, optional, keyword-only
        Quadrature order (default ``2*order``: exact mass matrix on affine cells).

    Returns
    -------
    skfem.Basis
        ``basis.N`` dofs; for order 1 dof i is mesh node i (pixel ``row*W + col``).
    """
    return Basis(mesh, element(mesh, order), intorder=_intorder(mesh, order, intorder))


def vector(mesh: Mesh, order: int = 1, *, intorder: int | None = None) -> Basis:
    """Vector-valued Lagrange basis with ``mesh.dim()`` components.

    Dofs are interleaved: for order 1, dof ``d*i + c`` is component ``c`` at node ``i``
    (``basis.split_indices()`` / ``basis.nodal_dofs`` give the component index sets).
    """
    e = ElementVector(element(mesh, order), mesh.dim())
    return Basis(mesh, e, intorder=_intorder(mesh, order, intorder))


def taylor_hood(mesh: Mesh, *, intorder: int | None = None) -> tuple[Basis, Basis]:
    """Taylor–Hood pair (Q2–Q1 on quads, P2–P1 on simplices) on one quadrature.

    Returns
    -------
    basis_u : skfem.Basis
        Vector Q2/P2 velocity basis.
    basis_p : skfem.Basis
        Scalar Q1/P1 pressure basis sharing ``basis_u``'s quadrature points.
    """
    basis_u = vector(mesh, 2, intorder=intorder if intorder is not None else 4)
    basis_p = basis_u.with_element(element(mesh, 1))
    return basis_u, basis_p


def at_quadrature(basis: Basis, func: Callable[..., np.ndarray]) -> np.ndarray:
    """Evaluate ``func(x, y[, z])`` at the quadrature points of ``basis``.

    Returns an array of shape ``(nelems, nqp)`` (scalar) or ``(d, nelems, nqp)``
    (vector) to pass as a coefficient ``w`` to :mod:`femflow.fem.forms` loads.
    """
    x = np.asarray(basis.global_coordinates())  # (d, nelems, nqp)
    return np.asarray(func(*x), dtype=np.float64)
