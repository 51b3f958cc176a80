"""Geometric multigrid for pointwise-coupled Q1 systems on the pixel grid.

The systems of the dense estimators at one linearisation are, on an
``(H, W)`` image grid with ``c`` unknowns per pixel (interleaved, node
``k = row * W + col``, component fastest)::

    A = K ⊗ diag(w) + blockdiag(D_k),        D_k ∈ R^{c×c} SPD(semi),

with K the exact Q1 stiffness matrix of the grid
(:func:`femflow.fem.grid.grid_operators`), ``w`` the regularisation weights
(λ, λ[, μ] of Horn–Schunck, eq. 3.4 / §4.1.1) and ``D_k`` the lumped data
term of pixel k (a rank-one 2×2 or 3×3 block).  :class:`GridMultigrid` keeps
exactly this structure instead of a general sparse matrix:

* ``A x`` is one product of K with the ``(N, c)`` array of unknowns (all
  components at once) plus the pointwise blocks as a block-diagonal BSR
  product — about 4× faster than the same operator stored as a 2×2 BSR
  matrix.  On the finest level K is applied matrix-free (:class:`Q1Stencil`:
  a compiled 3×3 stencil plus an exact border correction), below it is a DIA
  matrix;
* the hierarchy aggregates 2×2 pixels per level (piecewise-constant
  prolongation P).  The Galerkin coarse operator ``Pᵀ A P`` is again of the
  same form: ``(Pᵀ K P) ⊗ diag(w)`` plus the *sums* of the data blocks over
  each aggregate.  ``Pᵀ K P`` depends only on the grid and is a Kronecker sum
  of 1-D Galerkin factors, built once per :class:`GridMultigrid`; a new
  linearisation only sums its data blocks down the levels — there is no
  per-linearisation setup;
* smoothing is Chebyshev-accelerated block Jacobi with the pointwise c×c
  diagonal blocks.  Every level's K is an M-matrix with zero row sums (Q1
  stiffness and its aggregates), so the block-Jacobi-scaled operator has its
  spectrum in ``(0, 2]`` whatever the data blocks are (Gershgorin): the
  Chebyshev interval needs no eigenvalue estimate;
* the coarsest level (≤ ``max_coarse`` pixels) is solved densely.

The V-cycle is symmetric (same polynomial smoother before and after, R = Pᵀ),
hence a valid CG preconditioner; :meth:`GridMultigrid.solve` runs CG
(:func:`femflow.fem.solvers.solve_spd`) with it on the exact fine operator.
Scalar problems (``c = 1``) such as the two velocity Poisson problems of a
Stokes velocity block (thesis App. B.3) or the Helmholtz steps of the
second-order div-curl scheme use the same class with ``weights=(μ,)`` and a
diagonal ``D`` (e.g. the lumped mass).

For irregular meshes the general smoothed-aggregation AMG of
:func:`femflow.fem.solvers.amg` remains the solver.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import grid as fgrid
from . import solvers

__all__ = ["GridMultigrid", "block_diagonal", "grid_hierarchy", "GridHierarchy", "Q1Stencil",
           "DEFAULT_MAX_COARSE", "cell_stiffness", "masked_grid_hierarchy", "MaskedGridHierarchy"]

log = logging.getLogger(__name__)

#: the coarsest level has at most this many pixels and is solved densely
DEFAULT_MAX_COARSE = 64
#: the block-Jacobi-scaled operator of every level has its spectrum in (0, 2] (see module doc)
_LAMBDA_MAX = 2.0


def _aggregation_1d(n: int) -> sp.csr_matrix:
    """``(n, ceil(n/2))`` piecewise-constant prolongation of a line (pairs of nodes)."""
    nc = (n + 1) // 2
    return sp.csr_matrix((np.ones(n), (np.arange(n), np.arange(n) // 2)), shape=(n, nc))


def _diagonals(A: sp.spmatrix) -> np.ndarray:
    """``(3, n)`` diagonals of a tridiagonal matrix (row ``d + 1``: entry ``(i, i + d)``)."""
    n = A.shape[0]
    d = np.zeros((3, n))
    d[0, 1:] = A.diagonal(-1)
    d[1] = A.diagonal(0)
    d[2, :-1] = A.diagonal(1)
    return d


def _kron_sum_dia(terms, h: int, w: int) -> sp.dia_matrix:
    """DIA matrix of ``Σ A_y ⊗ B_x`` (9 diagonals) from tridiagonal 1-D factors.

    ``terms``: list of ``(ay (3, h), bx (3, w))`` diagonals.  DIA stores
    9 values per node and no indices (72 bytes per pixel against 108 for
    CSR) and its product is the faster one on the 9-point pattern.
    """
    stencil = {}
    for a, dr in enumerate((-1, 0, 1)):
        for b, dc in enumerate((-1, 0, 1)):
            stencil[(dr, dc)] = sum(ay[a][:, None] * bx[b][None, :] for ay, bx in terms)
    return _stencil_dia(stencil, h, w)


def _stencil_dia(S: dict, h: int, w: int) -> sp.dia_matrix:
    """DIA matrix of a 9-point stencil ``S[(dy, dx)][r, c] = A[(r, c), (r + dy, c + dx)]``
    (zero where the neighbour lies outside the grid)."""
    n = h * w
    diags: dict[int, np.ndarray] = {}
    for (dy, dx), a in S.items():
        off = dy * w + dx
        if abs(off) >= n:  # no node has such a neighbour (the stencil is zero there)
            continue
        flat = np.asarray(a, dtype=np.float64).ravel()
        # DIA convention: data[k, i + off] = A[i, i + off]; on grids 1 or 2 wide two
        # (dy, dx) share an offset on disjoint rows (the stencil vanishes elsewhere)
        d = diags.setdefault(off, np.zeros(n))
        if off >= 0:
            d[off:] += flat[:n - off]
        else:
            d[:n + off] += flat[-off:]
    offsets = sorted(diags)
    return sp.dia_matrix((np.stack([diags[o] for o in offsets]), np.array(offsets)),
                         shape=(n, n))


class Q1Stencil:
    """Matrix-free Q1 stiffness K of an ``(H, W)`` pixel grid (level 0 of the hierarchy).

    With zero padding, the interior 9-point stencil S (8/3 at the centre, −1/3
    around, for any spacing) is one compiled ``scipy.ndimage.correlate``; K
    differs from it only on the border::

        K = S − E_y ⊗ T_x − T_y ⊗ E_x + (2/3) E_y ⊗ E_x,

    with ``E`` the projector on the first and last node of a line and
    ``T = tridiag(−1/6, 4/3, −1/6)`` (from ``K1 = K1_int − E/h`` and
    ``M1 = M1_int − (h/3) E`` in ``K = M1 ⊗ K1 + K1 ⊗ M1``).  No matrix is
    stored: at 2048² the DIA form would hold 9 values per pixel (300 MB); the
    product costs about the same (5.2 vs 4.6 ms at 512², two components).
    """

    _S = np.array([[-1.0, -1.0, -1.0], [-1.0, 8.0, -1.0], [-1.0, -1.0, -1.0]]) / 3.0
    _T = np.array([-1.0, 8.0, -1.0]) / 6.0

    def __init__(self, shape, spacing: float = 1.0) -> None:
        self.grid = (int(shape[0]), int(shape[1]))
        self.spacing = float(spacing)
        n = self.grid[0] * self.grid[1]
        self.shape = (n, n)

    def __matmul__(self, X: np.ndarray) -> np.ndarray:
        from scipy import ndimage

        H, W = self.grid
        X = np.asarray(X, dtype=np.float64)
        flat = X.ndim == 1
        Xg = X.reshape(H, W, -1)
        out = ndimage.correlate(Xg, self._S[:, :, None], mode="constant")
        for r in (0, H - 1):
            out[r] -= ndimage.correlate1d(Xg[r], self._T, axis=0, mode="constant")
        for c in (0, W - 1):
            out[:, c] -= ndimage.correlate1d(Xg[:, c], self._T, axis=0, mode="constant")
        for r in (0, H - 1):
            for c in (0, W - 1):
                out[r, c] += (2.0 / 3.0) * Xg[r, c]
        return out.reshape(-1) if flat else out.reshape(X.shape)

    def diagonal(self) -> np.ndarray:
        H, W = self.grid
        d = np.full((H, W), 8.0 / 3.0)
        d[[0, -1], :] -= 4.0 / 3.0
        d[:, [0, -1]] -= 4.0 / 3.0
        d[[0, 0, -1, -1], [0, -1, 0, -1]] += 2.0 / 3.0
        return d.ravel()

    def tosparse(self) -> sp.csr_matrix:
        """The same K as a CSR matrix (:func:`femflow.fem.grid.grid_stiffness`)."""
        return fgrid.grid_stiffness(self.grid, spacing=self.spacing)

    def toarray(self) -> np.ndarray:
        return self.tosparse().toarray()


@dataclass(frozen=True)
class GridHierarchy:
    """Grid-only part of the multigrid hierarchy (shared by every linearisation).

    The stiffness of every level is a Kronecker sum ``My ⊗ Kx + Ky ⊗ Mx`` of
    tridiagonal 1-D factors: the Q1 K on level 0 and, because the 2×2
    aggregation is itself a Kronecker product ``P = Py ⊗ Px``, the Galerkin
    ``Pᵀ K P = (PyᵀMyPy) ⊗ (PxᵀKxPx) + (PyᵀKyPy) ⊗ (PxᵀMxPx)`` below.  Only the
    1-D factors are computed; each level's K is stored in DIA form.

    Attributes
    ----------
    shapes : list of (h, w)
        Level grids, finest first.
    K : list
        Stiffness of each level: :class:`Q1Stencil` (matrix-free) on level 0,
        DIA matrices below (:meth:`stiffness` gives sparse matrices).
    K_diag : list of (n_l,) arrays
    """

    shapes: list
    K: list
    K_diag: list

    def restrict(self, lvl: int, X: np.ndarray) -> np.ndarray:
        """``Pᵀ X``: sums over the 2×2 aggregates of level ``lvl`` (X ``(n_l, k)``)."""
        h, w = self.shapes[lvl]
        hc, wc = self.shapes[lvl + 1]
        Y = X.reshape(h, w, -1)
        Z = Y[0:h - 1:2] + Y[1:h:2]
        if h % 2:
            Z = np.concatenate([Z, Y[h - 1:]], axis=0)
        out = Z[:, 0:w - 1:2] + Z[:, 1:w:2]
        if w % 2:
            out = np.concatenate([out, Z[:, w - 1:]], axis=1)
        return out.reshape(hc * wc, -1)

    def prolong(self, lvl: int, E: np.ndarray) -> np.ndarray:
        """``P E``: piecewise-constant prolongation from level ``lvl + 1`` to ``lvl``."""
        h, w = self.shapes[lvl]
        hc, wc = self.shapes[lvl + 1]
        Y = E.reshape(hc, wc, -1)
        Y = np.repeat(np.repeat(Y, 2, axis=0)[:h], 2, axis=1)[:, :w]
        return Y.reshape(h * w, -1)

    def stiffness(self, lvl: int) -> sp.spmatrix:
        """K of level ``lvl`` as a sparse matrix (for tests and dense coarse solves)."""
        K = self.K[lvl]
        return K.tosparse() if isinstance(K, Q1Stencil) else K

    def prolongation(self, lvl: int) -> sp.csr_matrix:
        """``P`` of level ``lvl`` as a sparse matrix (for tests; the cycle uses :meth:`prolong`)."""
        h, w = self.shapes[lvl]
        return sp.kron(_aggregation_1d(h), _aggregation_1d(w), format="csr")


def _hierarchy(shape: tuple[int, int], spacing: float, max_coarse: int) -> GridHierarchy:
    h, w = shape
    Ky, My = fgrid.line_operators(h, spacing)
    Kx, Mx = fgrid.line_operators(w, spacing)
    shapes, Ks = [], []
    while True:
        shapes.append((h, w))
        if not Ks:
            Ks.append(Q1Stencil((h, w), spacing))  # the finest level: matrix-free
        else:
            terms = [(_diagonals(My), _diagonals(Kx)), (_diagonals(Ky), _diagonals(Mx))]
            Ks.append(_kron_sum_dia(terms, h, w))
        if h * w <= max_coarse or min(h, w) < 2:
            break
        Py, Px = _aggregation_1d(h), _aggregation_1d(w)
        Ky, My = Py.T @ Ky @ Py, Py.T @ My @ Py
        Kx, Mx = Px.T @ Kx @ Px, Px.T @ Mx @ Px
        h, w = Py.shape[1], Px.shape[1]
    return GridHierarchy(shapes, Ks, [K.diagonal() for K in Ks])


def grid_hierarchy(shape, *, spacing: float = 1.0,
                   max_coarse: int = DEFAULT_MAX_COARSE) -> GridHierarchy:
    """:class:`GridHierarchy` of an image grid (2×2 aggregates per level).

    Not cached: it costs a few passes over the grid, and a
    :class:`GridMultigrid` keeps its own for as long as it lives (a cache would
    hold every pyramid level's hierarchy at once: memory at 2048²).
    """
    (H, W), spacing = fgrid.check_grid(shape, spacing)
    if int(max_coarse) < 1:
        raise ValueError(f"max_coarse must be a positive integer, got {max_coarse!r}")
    return _hierarchy((H, W), spacing, int(max_coarse))


def cell_stiffness(cell_weights: np.ndarray) -> sp.dia_matrix:
    """Q1 stiffness ``Σ_e w_e K_e`` of a pixel grid whose cells carry weights.

    Parameters
    ----------
    cell_weights : (H-1, W-1) array
        Non-negative weight of each cell (the square between four pixel
        centres, row-major as :func:`femflow.fem.meshes.image_grid` numbers
        them); 0 removes the cell from the regulariser (a solid body: no
        smoothing across it, a natural boundary at its edge), 1 everywhere
        gives :func:`femflow.fem.grid.grid_stiffness`.

    Returns
    -------
    (H·W, H·W) DIA matrix
        Nine diagonals.  The square Q1 element stiffness does not depend on
        the spacing in 2-D: 2/3 on the diagonal, −1/6 along the cell's
        edges, −1/3 across its diagonals.
    """
    wc = _check_cell_weights(cell_weights)
    return _stencil_dia(_cell_stencil(wc), wc.shape[0] + 1, wc.shape[1] + 1)


def _check_cell_weights(cell_weights) -> np.ndarray:
    wc = np.asarray(cell_weights, dtype=np.float64)
    if wc.ndim != 2 or min(wc.shape) < 1:
        raise ValueError(f"cell_weights must be a 2-D array of shape (H-1, W-1), got "
                         f"shape {wc.shape}")
    if not np.all(np.isfinite(wc)) or np.any(wc < 0):
        raise ValueError("cell_weights must be finite and non-negative")
    return wc


def _cell_stencil(wc: np.ndarray) -> dict:
    """The nine stencil arrays of :func:`cell_stiffness`: ``S[(dy, dx)][r, c] =
    K[(r, c), (r + dy, c + dx)]`` (zero where the neighbour lies outside the grid).

    Each cell adds 2/3 of its weight to its four corners' diagonal, −1/6 to the
    pairs along its edges and −1/3 to the pairs across its diagonals.
    """
    H, W = wc.shape[0] + 1, wc.shape[1] + 1
    wp = np.zeros((H + 1, W + 1))
    wp[1:-1, 1:-1] = wc
    nw, ne = wp[:-1, :-1], wp[:-1, 1:]
    sw, se = wp[1:, :-1], wp[1:, 1:]
    return {(0, 0): (2.0 / 3.0) * (nw + ne + sw + se),
            (0, 1): -(ne + se) / 6.0, (0, -1): -(nw + sw) / 6.0,
            (1, 0): -(sw + se) / 6.0, (-1, 0): -(nw + ne) / 6.0,
            (1, 1): -se / 3.0, (-1, -1): -nw / 3.0,
            (1, -1): -sw / 3.0, (-1, 1): -ne / 3.0}


def _galerkin_stencil(S: dict, h: int, w: int) -> dict:
    """Stencil of ``Pᵀ K P`` for the 2×2 piecewise-constant aggregation P of an
    ``(h, w)`` grid: every fine entry ``K[i, j]`` adds to ``Kc[agg(i), agg(j)]``."""
    hc, wc = (h + 1) // 2, (w + 1) // 2
    out = {(dy, dx): np.zeros((hc, wc)) for dy in (-1, 0, 1) for dx in (-1, 0, 1)}
    for (dy, dx), a in S.items():
        for py in (0, 1):
            for px in (0, 1):
                part = a[py::2, px::2]  # fine nodes (2R + py, 2C + px)
                target = out[((py + dy) // 2, (px + dx) // 2)]
                target[:part.shape[0], :part.shape[1]] += part
    return out


@dataclass(frozen=True)
class MaskedGridHierarchy(GridHierarchy):
    """:class:`GridHierarchy` of a regulariser cut at a mask (cell weights).

    Level 0 is the cell-weighted stiffness (:func:`cell_stiffness`); below it
    the Galerkin products ``Pᵀ K P`` of the 2×2 aggregation, computed as
    sparse triple products once per hierarchy (the coefficients are no
    longer a Kronecker sum).  A node of no weighted cell is *inactive*: its
    row of K vanishes, and the transfers skip it (the prolongation is
    ``diag(active) P``), so whatever the caller puts there never reaches the
    coarse levels.  A coarse node is active when one of its aggregate's
    nodes is.  Every level's K is still an M-matrix with zero row sums.

    Attributes
    ----------
    active : list of (n_l,) bool
    """

    active: list

    def restrict(self, lvl: int, X: np.ndarray) -> np.ndarray:
        """``(diag(a) P)ᵀ X``: sums of the active nodes over the 2×2 aggregates."""
        a = self.active[lvl]
        Y = np.asarray(X).reshape(a.size, -1) * a[:, None]
        return super().restrict(lvl, Y)

    def prolong(self, lvl: int, E: np.ndarray) -> np.ndarray:
        """``diag(a) P E``: piecewise-constant prolongation, zero on inactive nodes."""
        out = super().prolong(lvl, E)
        out *= self.active[lvl][:, None]
        return out

    def prolongation(self, lvl: int) -> sp.csr_matrix:
        return (sp.diags(self.active[lvl].astype(np.float64))
                @ super().prolongation(lvl)).tocsr()


def masked_grid_hierarchy(cell_weights: np.ndarray, *,
                          max_coarse: int = DEFAULT_MAX_COARSE) -> MaskedGridHierarchy:
    """:class:`MaskedGridHierarchy` of an ``(H, W)`` grid with cell weights ``(H-1, W-1)``.

    The grid hierarchy of :func:`grid_hierarchy` with the regulariser cut at
    the cells of weight 0 (a solid body in the image): Galerkin coarse
    operators of the weighted stiffness, built once (a few sparse products
    over the grid) and shared by every linearisation, as the uncut hierarchy.
    """
    if int(max_coarse) < 1:
        raise ValueError(f"max_coarse must be a positive integer, got {max_coarse!r}")
    wc = _check_cell_weights(cell_weights)
    h, w = wc.shape[0] + 1, wc.shape[1] + 1
    # the Galerkin products on the 9-point stencils (equal to the sparse triple products
    # Pᵀ K P, tested; 5× faster: a hierarchy per linearisation for the robust coarse
    # levels of H&S)
    S = _cell_stencil(wc)
    K = _stencil_dia(S, h, w)
    shapes, Ks = [], []
    active = [K.diagonal() > 0]
    while True:
        shapes.append((h, w))
        Ks.append(K)
        if h * w <= int(max_coarse) or min(h, w) < 2:
            break
        S = _galerkin_stencil(S, h, w)
        a = active[-1].reshape(h, w)
        if h % 2 or w % 2:
            a = np.pad(a, ((0, h % 2), (0, w % 2)))
        h, w = (h + 1) // 2, (w + 1) // 2
        K = _stencil_dia(S, h, w)
        active.append(a.reshape(h, 2, w, 2).any(axis=(1, 3)).ravel())
    return MaskedGridHierarchy(shapes, Ks, [K.diagonal() for K in Ks], active)


def block_diagonal(D: np.ndarray) -> sp.bsr_matrix:
    """Block-diagonal BSR matrix of ``D (n, c, c)`` (shares D's memory).

    Its product with the flattened ``(n, c)`` array is the fastest pointwise
    ``D[k] @ X[k]`` available (compiled; 2.5× faster than ``np.einsum``).
    """
    n, c, _ = D.shape
    idx = np.arange(n + 1, dtype=np.int32)
    return sp.bsr_matrix((D, idx[:-1], idx), shape=(c * n, c * n), copy=False)


def _block_apply(Dm: sp.bsr_matrix, X: np.ndarray) -> np.ndarray:
    """``out[k] = D[k] @ X[k]`` for the block diagonal ``Dm`` and ``X (n, c)``."""
    return (Dm @ X.reshape(-1)).reshape(X.shape)


def _block_inverse(B: np.ndarray) -> np.ndarray:
    """Inverse of every SPD block of ``B (n, c, c)`` (closed form for c ≤ 2)."""
    c = B.shape[1]
    if c == 1:
        return 1.0 / B
    if c == 2:
        a, b, d = B[:, 0, 0], B[:, 0, 1], B[:, 1, 1]
        det = a * d - b * B[:, 1, 0]
        out = np.empty_like(B)
        out[:, 0, 0] = d / det
        out[:, 1, 1] = a / det
        out[:, 0, 1] = -b / det
        out[:, 1, 0] = -B[:, 1, 0] / det
        return out
    return np.linalg.inv(B)


class GridMultigrid:
    """CG with a geometric multigrid V-cycle for ``K ⊗ diag(w) + blockdiag(D)``.

    Parameters
    ----------
    shape : (H, W)
        Pixel grid (node ``row * W + col``).
    weights : sequence of float, length c
        Regularisation weight of each component (e.g. ``(λ, λ)``; thesis eq. 3.4).
    spacing : float, keyword-only
        Pixel spacing of the Q1 grid.
    degree : int, keyword-only
        Degree of the Chebyshev block-Jacobi smoother (pre and post).
    smoothing_range : float, keyword-only
        The smoother damps the spectrum of the block-Jacobi-scaled operator
        on ``[2 / smoothing_range, 2]``; the coarse levels handle the rest.
    max_coarse : int, keyword-only
        The coarsest level, at most this many pixels, is solved densely.
    coarse_scale : float, keyword-only
        Over-correction of the coarse-grid correction, in (0, 2).  Piecewise-
        constant aggregates make the Galerkin regulariser about twice too
        stiff on smooth modes; scaling the correction by 1.6 cut the CG
        iterations on data-sparse grids from 20–35 to 15–16 (32²–256², rtol
        10⁻⁸, tests/test_fem_multigrid.py's blocks on 5 % and 0.01 % of the
        pixels) and changed nothing where data cover every pixel (10).
    cell_weights : (H-1, W-1) array, keyword-only, optional
        Cut the regulariser: ``K = Σ_e w_e K_e`` (:func:`cell_stiffness`;
        0 = a solid cell) with the Galerkin hierarchy of
        :func:`masked_grid_hierarchy`.  A node of no weighted cell is
        decoupled: :meth:`update` gives it a unit block, so its solution is
        its right-hand side (fill such nodes afterwards).  ``None`` (default)
        is the uncut grid with the matrix-free finest level.

    Notes
    -----
    Call :meth:`update` with the data blocks of the current linearisation,
    then :meth:`solve` (or use :attr:`operator` / :attr:`preconditioner`).
    The operator is *exactly* the assembled system: a test compares it with
    the scikit-fem assembly of the Q1 stiffness plus the blocks.
    """

    def __init__(self, shape, weights, *, spacing: float = 1.0, degree: int = 1,
                 smoothing_range: float = 4.0, max_coarse: int = DEFAULT_MAX_COARSE,
                 coarse_scale: float = 1.6, cell_weights: np.ndarray | None = None) -> None:
        w = np.atleast_1d(np.asarray(weights, dtype=np.float64))
        if w.ndim != 1 or w.size < 1 or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(f"weights must be a 1-D sequence of non-negative numbers, got "
                             f"{weights!r}")
        if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
            raise ValueError(f"degree must be a positive integer, got {degree!r}")
        if not np.isfinite(smoothing_range) or smoothing_range <= 1:
            raise ValueError(f"smoothing_range must be > 1, got {smoothing_range!r}")
        if not 0 < coarse_scale < 2:
            raise ValueError(f"coarse_scale must lie in (0, 2), got {coarse_scale!r}")
        self.coarse_scale = float(coarse_scale)
        if cell_weights is None:
            self.hierarchy = grid_hierarchy(shape, spacing=spacing, max_coarse=max_coarse)
        else:
            (H, W), _ = fgrid.check_grid(shape, spacing)
            cw = np.asarray(cell_weights)
            if cw.shape != (H - 1, W - 1):
                raise ValueError(f"cell_weights must have shape {(H - 1, W - 1)} (one per cell "
                                 f"of the {(H, W)} grid), got {cw.shape}")
            self.hierarchy = masked_grid_hierarchy(cw, max_coarse=max_coarse)
        self.shape = self.hierarchy.shapes[0]
        self.weights = w
        self.components = int(w.size)
        self.n = self.shape[0] * self.shape[1]
        self.degree = int(degree)
        b = _LAMBDA_MAX
        a = b / float(smoothing_range)
        self._theta, self._delta = 0.5 * (a + b), 0.5 * (b - a)
        self._D: list[np.ndarray] | None = None
        self._Binv: list[np.ndarray] = []
        self._coarse = None

    # The operators are made on access: stored, their bound methods would tie the object
    # to itself, and a reference cycle outlives its last use until the cyclic collector
    # runs (one hierarchy per linearisation with the robust coarse levels of H&S).
    @property
    def operator(self) -> spla.LinearOperator:
        """``A`` as a LinearOperator on flat interleaved vectors."""
        size = self.components * self.n
        return spla.LinearOperator((size, size), matvec=self._matvec_flat, dtype=np.float64)

    @property
    def preconditioner(self) -> spla.LinearOperator:
        """One V-cycle from a zero guess, as a LinearOperator on flat vectors."""
        size = self.components * self.n
        return spla.LinearOperator((size, size), matvec=self._vcycle_flat, dtype=np.float64)

    # ------------------------------------------------------------------ setup
    def update(self, blocks: np.ndarray | None) -> None:
        """Set the pointwise blocks ``D (N, c, c)`` (``None`` = no data term).

        Sums them over the aggregates of every level and refreshes the
        block-Jacobi inverses and the coarsest level's dense factor.
        """
        c, hier = self.components, self.hierarchy
        self.release()
        if blocks is None:
            blocks = np.zeros((self.n, c, c))
        blocks = np.asarray(blocks, dtype=np.float64)
        if blocks.shape != (self.n, c, c):
            raise ValueError(f"blocks must have shape {(self.n, c, c)}, got {blocks.shape}")
        if not np.all(np.isfinite(blocks)):
            raise ValueError("blocks contain NaN/inf")
        masked = isinstance(hier, MaskedGridHierarchy)
        if masked:  # decouple the nodes of no weighted cell (the transfers skip them)
            off = ~hier.active[0]
            if off.any():
                blocks = blocks.copy()
                blocks[off] = np.eye(c)
        Ds = [blocks]
        for lvl in range(len(hier.K) - 1):
            Ds.append(hier.restrict(lvl, Ds[-1].reshape(-1, c * c)).reshape(-1, c, c))
        self._D = Ds
        self._Dm = [block_diagonal(D) for D in Ds]
        wdiag = np.diag(self.weights)
        self._Binv = []
        for lvl, D in enumerate(Ds[:-1]):
            B = D + hier.K_diag[lvl][:, None, None] * wdiag[None]
            if masked:
                # a coarse node of inactive nodes only, or whose aggregate is a closed
                # island of the cut grid, has no stiffness: keep its smoother block
                # invertible (its residual is zero or it is decoupled)
                lone = hier.K_diag[lvl] <= 0
                if lvl == 0:
                    lone &= hier.active[0]  # the decoupled fine nodes have their unit block
                if lone.any():
                    B[lone] += wdiag[None] + np.eye(c)[None]
            self._Binv.append(block_diagonal(_block_inverse(B)))
        # coarsest level: dense matrix (interleaved), Cholesky or pseudo-inverse
        Kc = hier.stiffness(len(hier.K) - 1).toarray()
        nc = Kc.shape[0]
        A = np.kron(Kc, wdiag)
        for k in range(nc):
            A[k * c:(k + 1) * c, k * c:(k + 1) * c] += Ds[-1][k]
        if masked and len(hier.K) > 1:  # coarsest nodes of inactive nodes only: decoupled
            for k in np.flatnonzero(~hier.active[-1]):
                A[k * c:(k + 1) * c, k * c:(k + 1) * c] += np.eye(c)
        try:
            self._coarse = ("chol", sla.cho_factor(A, lower=True))
        except np.linalg.LinAlgError:
            self._coarse = ("pinv", np.linalg.pinv(A, hermitian=True))

    def release(self) -> None:
        """Drop the data-dependent arrays (blocks, inverses) until the next :meth:`update`.

        Call it before assembling the next linearisation's blocks so that the old and
        new ones never coexist (memory at 2048²).
        """
        self._D = None
        self._Dm = []
        self._Binv = []
        self._coarse = None

    # ------------------------------------------------------------------ operators
    def _apply(self, lvl: int, X: np.ndarray) -> np.ndarray:
        out = self.hierarchy.K[lvl] @ X
        out *= self.weights[None, :]
        out += _block_apply(self._Dm[lvl], X)
        return out

    def apply(self, X: np.ndarray) -> np.ndarray:
        """``A X`` on the fine grid for ``X (N, c)``."""
        self._require()
        return self._apply(0, X)

    def _matvec_flat(self, x):
        c = self.components
        return self._apply(0, np.asarray(x, dtype=np.float64).reshape(-1, c)).ravel()

    def _require(self):
        if self._D is None:
            raise RuntimeError("GridMultigrid.update(blocks) must be called before solving")

    def _smooth(self, lvl: int, X: np.ndarray | None, R: np.ndarray,
                residual: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Chebyshev block-Jacobi sweeps on level ``lvl``; ``R`` is the residual of X.

        ``X = None`` stands for a zero guess.  Returns the new X (updated in place
        when given) and, if ``residual``, its residual (else None).  ``R`` itself is
        never modified; temporaries are reused (memory at the finest level).
        """
        Binv = self._Binv[lvl]
        theta, delta = self._theta, self._delta
        sigma = theta / delta
        rho = 1.0 / sigma
        d = _block_apply(Binv, R)
        d *= 1.0 / theta
        for k in range(self.degree):
            if X is None:
                X = d.copy() if self.degree > 1 else d
            else:
                X += d
            last = k + 1 == self.degree
            if last and not residual:
                return X, None
            Ad = self._apply(lvl, d)
            R = np.subtract(R, Ad, out=Ad)
            if not last:
                rho_new = 1.0 / (2.0 * sigma - rho)
                d *= rho_new * rho
                d += (2.0 * rho_new / delta) * _block_apply(Binv, R)
                rho = rho_new
        return X, R

    def _cycle(self, lvl: int, Bx: np.ndarray) -> np.ndarray:
        hier = self.hierarchy
        if lvl == len(hier.K) - 1:
            kind, f = self._coarse
            b = Bx.ravel()
            x = sla.cho_solve(f, b) if kind == "chol" else f @ b
            return x.reshape(Bx.shape)
        X, R = self._smooth(lvl, None, Bx, True)
        Rc = hier.restrict(lvl, R)
        del R
        E = hier.prolong(lvl, self._cycle(lvl + 1, Rc))
        del Rc
        if self.coarse_scale != 1.0:
            E *= self.coarse_scale
        X += E
        del E
        AX = self._apply(lvl, X)
        R = np.subtract(Bx, AX, out=AX)
        X, _ = self._smooth(lvl, X, R, False)
        return X

    def _vcycle_flat(self, r):
        c = self.components
        return self._cycle(0, np.asarray(r, dtype=np.float64).reshape(-1, c)).ravel()

    def vcycle(self, R: np.ndarray) -> np.ndarray:
        """One V-cycle from a zero guess: an approximation of ``A⁻¹ R`` for ``R (N, c)``."""
        self._require()
        return self._cycle(0, np.asarray(R, dtype=np.float64))

    # ------------------------------------------------------------------ solve
    def solve(self, rhs: np.ndarray, *, x0: np.ndarray | None = None, rtol: float = 1e-3,
              maxiter: int = 400) -> tuple[np.ndarray, solvers.SolveInfo]:
        """CG on the exact operator, preconditioned by one V-cycle per iteration.

        Parameters
        ----------
        rhs : (N, c) or (N·c,) array
            Right-hand side (interleaved).
        x0 : same shape, optional
            Warm start (e.g. the previous linearisation's field).
        rtol, maxiter : float, int
            CG tolerance ``‖b − A x‖ ≤ rtol ‖b‖`` and iteration cap.

        Returns
        -------
        x : (N, c) array
        info : SolveInfo
            Non-convergence is recorded there and raised as a RuntimeWarning
            (by :func:`femflow.fem.solvers.solve_spd`).
        """
        self._require()
        c = self.components
        b = np.asarray(rhs, dtype=np.float64).reshape(-1)
        if b.size != c * self.n:
            raise ValueError(f"rhs must have {c * self.n} entries ((N, c) = ({self.n}, {c})), "
                             f"got {b.size}")
        if x0 is not None:
            x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
            if x0.size != b.size:
                raise ValueError(f"x0 must have {b.size} entries, got {x0.size}")
        x, info = solvers.solve_spd(self.operator, b, x0=x0, M=self.preconditioner, rtol=rtol,
                                    maxiter=maxiter)
        info = solvers.SolveInfo(info.iterations, info.residual, info.converged, "cg+gmg",
                                 info.time)
        return x.reshape(-1, c), info

    def to_sparse(self) -> sp.csr_matrix:
        """The fine operator as an interleaved CSR matrix (for tests and small problems)."""
        self._require()
        c = self.components
        A = sp.kron(self.hierarchy.stiffness(0), sp.diags(self.weights), format="csr")
        n = self.n
        D = sp.bsr_matrix((self._D[0], np.arange(n), np.arange(n + 1)), shape=(c * n, c * n))
        return (A + D.tocsr()).tocsr()
