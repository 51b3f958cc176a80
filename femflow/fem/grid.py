"""Image-grid helpers: node ordering and cached Q1 operators on pixel grids.

This module is the single place that knows the pixel <-> node ordering of
:func:`femflow.fem.meshes.image_grid`: node ``k = row * W + col``.

The Q1 stiffness and mass matrices of a regular grid are Kronecker products of
1-D P1 matrices (exact, no quadrature error):
``K = M1y ⊗ K1x + K1y ⊗ M1x`` and ``M = M1y ⊗ M1x``, where the slow (row) index
comes first.  They are built once per ``(shape, spacing)`` and cached; a test checks
that they equal scikit-fem's assembly of :func:`femflow.fem.forms.laplace` /
:func:`~femflow.fem.forms.mass` on :func:`~femflow.fem.meshes.image_grid`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["check_grid", "to_nodes", "to_grid", "GridOperators", "grid_operators", "line_operators",
           "grid_aggregates"]


def check_grid(shape, spacing: float = 1.0) -> tuple[tuple[int, int], float]:
    """Validate an image-grid ``shape`` (≥ 2×2) and ``spacing`` (> 0); return them normalised."""
    try:
        H, W = (int(s) for s in shape)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"shape must be a pair of ints (H, W), got {shape!r}") from exc
    if H < 2 or W < 2:
        raise ValueError(f"image grid needs at least 2x2 pixels, got shape {(H, W)}")
    spacing = float(spacing)
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"spacing must be a positive finite number, got {spacing}")
    return (H, W), spacing


def to_nodes(field: np.ndarray) -> np.ndarray:
    """Pixel field ``(H, W)`` -> nodal vector ``(H*W,)`` (node ``row*W + col``).

    A trailing component axis is kept: ``(H, W, c)`` -> ``(H*W, c)``.
    """
    a = np.asarray(field)
    if a.ndim not in (2, 3):
        raise ValueError(f"field must have shape (H, W) or (H, W, c), got {a.shape}")
    return a.reshape((a.shape[0] * a.shape[1],) + a.shape[2:])


def to_grid(x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nodal vector ``(H*W,)`` -> pixel field ``(H, W)`` (inverse of :func:`to_nodes`)."""
    a = np.asarray(x)
    H, W = (int(s) for s in shape)
    if a.shape[0] != H * W:
        raise ValueError(f"vector of length {a.shape[0]} does not match grid {(H, W)} "
                         f"({H * W} nodes)")
    return a.reshape((H, W) + a.shape[1:])


def line_operators(n: int, spacing: float = 1.0) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """1-D P1 stiffness and mass matrices ``(K1, M1)``, each ``(n, n)``, on ``n`` nodes."""
    if n < 2:
        raise ValueError(f"need at least 2 nodes, got {n}")
    h = float(spacing)
    e = np.ones(n)
    dk = 2.0 * e
    dk[[0, -1]] = 1.0
    dm = 4.0 * e
    dm[[0, -1]] = 2.0
    K1 = sp.diags([-e[1:], dk, -e[1:]], [-1, 0, 1], format="csr") / h
    M1 = sp.diags([e[1:], dm, e[1:]], [-1, 0, 1], format="csr") * (h / 6.0)
    return K1, M1


@dataclass(frozen=True)
class GridOperators:
    """Q1 operators of an ``(H, W)`` pixel grid (node ``row*W + col``).

    Attributes
    ----------
    shape : (int, int)
    spacing : float
    K : (H*W, H*W) scipy CSR
        Stiffness ``∫ ∇φ_i · ∇φ_j dx`` (smoothness term, §3.4).
    M : (H*W, H*W) scipy CSR
        Consistent mass ``∫ φ_i φ_j dx``.
    m_lumped : (H*W,) array
        Row sums of M (lumped mass; pixel area weights, 1/4 at corners, 1/2 at edges).
    """

    shape: tuple[int, int]
    spacing: float
    K: sp.csr_matrix
    M: sp.csr_matrix
    m_lumped: np.ndarray


def _freeze(A: sp.csr_matrix) -> sp.csr_matrix:
    A.sort_indices()
    for arr in (A.data, A.indices, A.indptr):
        arr.flags.writeable = False
    return A


def _tridiag(n: int, spacing: float):
    """COO pattern ``(rows, cols)`` of an n x n tridiagonal matrix and the data of the
    1-D P1 stiffness ``k`` and mass ``m`` in that order."""
    i = np.arange(n)
    rows = np.concatenate((i[1:], i, i[:-1]))
    cols = np.concatenate((i[:-1], i, i[1:]))
    K1, M1 = line_operators(n, spacing)
    return rows, cols, np.asarray(K1[rows, cols]).ravel(), np.asarray(M1[rows, cols]).ravel()


@functools.lru_cache(maxsize=16)
def _grid_operators(shape: tuple[int, int], spacing: float) -> GridOperators:
    H, W = shape
    ry, cy, ky, my = _tridiag(H, spacing)
    rx, cx, kx, mx = _tridiag(W, spacing)
    # Kronecker products A_y ⊗ A_x share one 9-point pattern: build it once (COO -> CSR
    # with the entry numbers as data gives the permutation), then only multiply data.
    nx = rx.size
    rows = np.repeat(ry, nx) * W + np.tile(rx, ry.size)
    cols = np.repeat(cy, nx) * W + np.tile(cx, cy.size)
    n = H * W
    order = sp.csr_matrix((np.arange(rows.size, dtype=np.float64), (rows, cols)), shape=(n, n))
    order.sort_indices()
    perm = order.data.astype(np.int64)
    indices, indptr = order.indices, order.indptr

    def _csr(data):
        A = sp.csr_matrix((data[perm], indices.copy(), indptr.copy()), shape=(n, n))
        A.has_sorted_indices = True
        return A

    K = _csr(np.kron(my, kx) + np.kron(ky, mx))
    M = _csr(np.kron(my, mx))
    m = np.kron(np.bincount(ry, my, minlength=H), np.bincount(rx, mx, minlength=W))
    m.flags.writeable = False
    return GridOperators((H, W), spacing, _freeze(K), _freeze(M), m)


def grid_operators(shape: tuple[int, int], *, spacing: float = 1.0) -> GridOperators:
    """Cached Q1 stiffness/mass operators of an image grid.

    Parameters
    ----------
    shape : (int, int)
        Image shape ``(H, W)`` (>= 2 each).
    spacing : float, keyword-only
        Pixel spacing Δx (> 0).

    Returns
    -------
    GridOperators
        Read-only matrices shared between callers (copy before modifying in place;
        ``A = lam * ops.K + D`` creates new matrices and is fine).
    """
    (H, W), spacing = check_grid(shape, spacing)
    return _grid_operators((H, W), spacing)


def grid_aggregates(shape: tuple[int, int], *, size: int = 3,
                    max_coarse: int = 50) -> list[sp.csr_matrix]:
    """Geometric aggregation of a pixel grid for smoothed-aggregation AMG.

    Pixels are grouped into ``size × size`` blocks, level after level, until
    at most ``max_coarse`` aggregates remain.  On the structured image grid
    this replaces pyamg's strength-of-connection and aggregation passes (the
    costliest part of its setup) with the obvious answer; pass the result as
    ``aggregate=[("predefined", {"AggOp": a}) for a in aggs]``.

    Returns
    -------
    list of (n_l, n_{l+1}) CSR matrices
        Node-to-aggregate maps, finest first (node ``row*W + col``).
    """
    h, w = (int(s) for s in shape)
    out = []
    while h * w > max_coarse and min(h, w) > 1:
        r = np.arange(h) // size
        c = np.arange(w) // size
        hc, wc = (h + size - 1) // size, (w + size - 1) // size
        ids = (r[:, None] * wc + c[None, :]).ravel()
        out.append(sp.csr_matrix((np.ones(h * w), (np.arange(h * w), ids)), shape=(h * w, hc * wc)))
        h, w = hc, wc
    return out
