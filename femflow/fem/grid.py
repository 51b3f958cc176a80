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

__all__ = ["nested_dissection", "velocity_dof_coordinates", "taylor_hood_order", "check_grid",
           "to_nodes", "to_grid", "GridOperators", "grid_operators", "line_operators",
           "grid_aggregates", "grid_stiffness", "lumped_mass", "odd_shape", "pad_to",
           "taylor_hood_pixel_dofs", "q1_to_pixels_matrix"]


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


def _line_diagonals(n: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Diagonals of the 1-D P1 stiffness and mass matrices on ``n`` nodes.

    Returns ``(k, m)``, each ``(3, n)``: row ``d + 1`` holds entry ``(i, i + d)``
    of node i (zero where ``i + d`` is outside ``[0, n)``).
    """
    K1, M1 = line_operators(n, spacing)
    out = []
    for A in (K1, M1):
        d = np.zeros((3, n))
        d[0, 1:] = A.diagonal(-1)
        d[1] = A.diagonal(0)
        d[2, :-1] = A.diagonal(1)
        out.append(d)
    return out[0], out[1]


def _kron_sum_csr(terms, H: int, W: int, chunk: int = 128) -> sp.csr_matrix:
    """CSR of ``Σ A_y ⊗ B_x`` for tridiagonal 1-D factors given by their diagonals.

    ``terms`` is a list of ``(ay (3, H), bx (3, W))``.  The 9-point pattern is
    written directly in sorted CSR order, a block of rows at a time, so that
    no COO triplets of the whole grid are ever held (at 2048² they took
    more than a gigabyte).
    """
    n = H * W
    vy = np.zeros((3, H), bool)
    vy[1] = True
    vy[0, 1:] = vy[2, :-1] = True
    vx = np.zeros((3, W), bool)
    vx[1] = True
    vx[0, 1:] = vx[2, :-1] = True
    per_row = vy.sum(0)[:, None] * vx.sum(0)[None, :]  # (H, W) entries per node
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(per_row.ravel(), out=indptr[1:])
    nnz = int(indptr[-1])
    idx_dtype = np.int32 if max(nnz, n) < 2**31 - 1 else np.int64
    data = np.empty(nnz)
    indices = np.empty(nnz, dtype=idx_dtype)
    cols = np.arange(W)
    for r0 in range(0, H, chunk):
        r1 = min(H, r0 + chunk)
        rows = np.arange(r0, r1)
        vals = np.zeros((r1 - r0, W, 9))
        cidx = np.zeros((r1 - r0, W, 9), dtype=np.int64)
        ok = np.zeros((r1 - r0, W, 9), bool)
        for a, dr in enumerate((-1, 0, 1)):
            for b, dc in enumerate((-1, 0, 1)):
                j = 3 * a + b
                for ay, bx in terms:
                    vals[:, :, j] += ay[a, r0:r1, None] * bx[b, None, :]
                cidx[:, :, j] = (rows[:, None] + dr) * W + (cols[None, :] + dc)
                ok[:, :, j] = vy[a, r0:r1, None] & vx[b, None, :]
        lo, hi = indptr[r0 * W], indptr[r1 * W]
        data[lo:hi] = vals[ok]
        indices[lo:hi] = cidx[ok]
    A = sp.csr_matrix((data, indices, indptr.astype(idx_dtype)), shape=(n, n))
    A.has_sorted_indices = True
    return A


@functools.lru_cache(maxsize=16)
def _stiffness(shape: tuple[int, int], spacing: float) -> sp.csr_matrix:
    H, W = shape
    ky, my = _line_diagonals(H, spacing)
    kx, mx = _line_diagonals(W, spacing)
    return _freeze(_kron_sum_csr([(my, kx), (ky, mx)], H, W))


@functools.lru_cache(maxsize=16)
def _lumped(shape: tuple[int, int], spacing: float) -> np.ndarray:
    H, W = shape
    my = _line_diagonals(H, spacing)[1].sum(0)
    mx = _line_diagonals(W, spacing)[1].sum(0)
    m = np.kron(my, mx)
    m.flags.writeable = False
    return m


@functools.lru_cache(maxsize=16)
def _grid_operators(shape: tuple[int, int], spacing: float) -> GridOperators:
    H, W = shape
    my = _line_diagonals(H, spacing)[1]
    mx = _line_diagonals(W, spacing)[1]
    M = _freeze(_kron_sum_csr([(my, mx)], H, W))
    return GridOperators((H, W), spacing, _stiffness(shape, spacing), M, _lumped(shape, spacing))


def grid_stiffness(shape: tuple[int, int], *, spacing: float = 1.0) -> sp.csr_matrix:
    """Cached Q1 stiffness matrix K of an image grid (the ``K`` of :func:`grid_operators`).

    Builds only K (not the mass matrix): what the multigrid solver needs.
    """
    (H, W), spacing = check_grid(shape, spacing)
    return _stiffness((H, W), spacing)


def lumped_mass(shape: tuple[int, int], *, spacing: float = 1.0) -> np.ndarray:
    """Cached lumped Q1 mass ``(H*W,)`` (row sums of M, = ``grid_operators(...).m_lumped``)."""
    (H, W), spacing = check_grid(shape, spacing)
    return _lumped((H, W), spacing)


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


# ------------------------------------------------------------------ Taylor–Hood on pixels
# One Q2–Q1 element per 2×2 pixel block (``meshes.image_grid(((H+1)/2, (W+1)/2),
# spacing=2)``): the nine Q2 velocity nodes are pixel centres, the Q1 nodes every second
# pixel.  Shared by the Optical Stokes Flow and vorticity-transport estimators.

def odd_shape(shape) -> tuple[int, int]:
    """The pixel shape padded to whole 2×2-pixel Q2 elements (odd sides)."""
    h, w = (int(s) for s in shape)
    return h + 1 - h % 2, w + 1 - w % 2


def pad_to(a: np.ndarray, shape) -> np.ndarray:
    """Pad an (h, w) field at the bottom/right to ``shape`` by edge replication."""
    ph, pw = shape[0] - a.shape[0], shape[1] - a.shape[1]
    if not (ph or pw):
        return a
    return np.pad(a, ((0, ph), (0, pw)), mode="edge")


def taylor_hood_pixel_dofs(basis_u, shape) -> tuple[np.ndarray, np.ndarray]:
    """Velocity dofs ``(iu, iv)`` of each pixel ``row*W + col`` of an odd ``shape`` grid.

    ``basis_u`` is the Q2 vector basis on the 2×2-pixel mesh (doflocs in px).
    """
    h, w = shape
    iu = np.empty(h * w, dtype=np.int64)
    iv = np.empty(h * w, dtype=np.int64)
    for comp, target in zip(basis_u.split_indices(), (iu, iv), strict=True):
        xy = np.rint(basis_u.doflocs[:, comp]).astype(np.int64)
        target[xy[1] * w + xy[0]] = comp
    return iu, iv


def _line_interpolation(n: int) -> sp.csr_matrix:
    """Linear interpolation from the ``(n+1)/2`` even nodes to all ``n`` pixels of a line."""
    i = np.arange(n)
    lo, hi = i // 2, (i + 1) // 2
    half = lo != hi
    rows = np.concatenate([i, i[half]])
    cols = np.concatenate([lo, hi[half]])
    data = np.concatenate([np.where(half, 0.5, 1.0), np.full(half.sum(), 0.5)])
    return sp.csr_matrix((data, (rows, cols)), shape=(n, (n + 1) // 2))


def q1_to_pixels_matrix(shape) -> sp.csr_matrix:
    """Bilinear interpolation (H·W, Hc·Wc) of Q1 nodal values (node ``row*Wc + col``)."""
    h, w = shape
    return sp.kron(_line_interpolation(h), _line_interpolation(w), format="csr")


def nested_dissection(x: np.ndarray, y: np.ndarray, cuts_x: np.ndarray, cuts_y: np.ndarray,
                      *, leaf: int = 64) -> np.ndarray:
    """Fill-reducing elimination order of a grid system by geometric nested dissection.

    Unknown ``k`` sits at ``(x[k], y[k])``; ``cuts_x``/``cuts_y`` are grid lines no
    matrix entry couples across (for one element per 2×2 pixel block: the element
    edges, every second pixel).  The set is split at the cut line nearest the median
    of its longer extent, both halves are ordered recursively and the unknowns *on*
    the line (the separator) come last, so the factor of a 2-D grid system fills
    ``O(N log N)`` instead of the bandwidth-bound fill of a general ordering
    (SuperLU's COLAMD/MMD on Taylor–Hood optimality systems: 4–5× more fill, 5× the
    time at 64²).

    Returns a permutation ``perm`` (``K[perm][:, perm]`` is the reordered matrix).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    cuts = (np.sort(np.asarray(cuts_x, dtype=np.float64)),
            np.sort(np.asarray(cuts_y, dtype=np.float64)))
    out: list[np.ndarray] = []
    stack: list[tuple[np.ndarray, bool]] = [(np.arange(x.size), False)]
    # iterative post-order: (set, expanded) — separators are emitted after both halves
    while stack:
        idx, done = stack.pop()
        if done:
            out.append(idx)
            continue
        if idx.size <= leaf:
            out.append(idx)
            continue
        xs, ys = x[idx], y[idx]
        axis = 0 if np.ptp(xs) >= np.ptp(ys) else 1
        c = xs if axis == 0 else ys
        lines = cuts[axis]
        lines = lines[(lines > c.min()) & (lines < c.max())]
        if lines.size == 0:
            out.append(idx)
            continue
        s = lines[np.argmin(np.abs(lines - np.median(c)))]
        # push in reverse: separator last in the order, so it is pushed first
        stack.append((idx[c == s], True))
        stack.append((idx[c > s], False))
        stack.append((idx[c < s], False))
    perm = np.concatenate(out) if out else np.zeros(0, dtype=np.int64)
    return perm.astype(np.int64)


def velocity_dof_coordinates(dof_x: np.ndarray, dof_y: np.ndarray,
                             shape) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(x, y)`` (column, row) of the velocity dofs of a Taylor–Hood
    pixel layout (:func:`taylor_hood_pixel_dofs`: both components at every pixel)."""
    h, w = (int(s) for s in shape)
    n = 2 * h * w
    rows, cols = np.divmod(np.arange(h * w), w)
    x, y = np.empty(n), np.empty(n)
    x[dof_x], x[dof_y], y[dof_x], y[dof_y] = cols, cols, rows, rows
    return x, y


def taylor_hood_order(x: np.ndarray, y: np.ndarray, shape) -> np.ndarray:
    """:func:`nested_dissection` of a system on the Taylor–Hood pixel layout (one element
    per 2×2 pixel block): no entry couples across an element edge, the even pixel lines."""
    h, w = (int(s) for s in shape)
    return nested_dissection(x, y, np.arange(0, w, 2), np.arange(0, h, 2))
