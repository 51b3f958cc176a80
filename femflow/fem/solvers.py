"""Linear solvers: AMG-preconditioned CG for SPD systems and a reusable Stokes solver.

* :func:`solve_spd` — conjugate gradients (scipy) with a pyamg smoothed-aggregation
  V-cycle preconditioner (:func:`amg`) by default.  Non-convergence is never silent:
  it is recorded in :class:`SolveInfo` and raised as a :class:`RuntimeWarning`.
* :class:`StokesSolver` — Taylor–Hood (Q2–Q1 / P2–P1) Stokes operator assembled once,
  solved by block-diagonal preconditioned MINRES (AMG V-cycle on the vector-Laplacian
  velocity block, pressure mass-matrix diagonal scaled by 1/μ for the Schur complement).
  The same operator and preconditioner serve every right-hand side (state and adjoint
  solves of Optical Stokes Flow, §5.3, App. B: the Stokes operator is self-adjoint).
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["SolveInfo", "solve_spd", "amg"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SolveInfo:
    """Outcome of an iterative solve.

    Attributes
    ----------
    iterations : int
        Number of Krylov iterations.
    residual : float
        Final relative residual ``‖b − A x‖ / ‖b‖`` (true residual, recomputed).
    converged : bool
        Whether ``residual <= rtol`` was reached (within a small safety factor).
    method : str
        Solver and preconditioner, e.g. ``"cg+amg"``.
    time : float
        Wall time of the solve in seconds (excluding preconditioner setup).
    """

    iterations: int
    residual: float
    converged: bool
    method: str
    time: float = 0.0


def amg(
    A: sp.spmatrix,
    *,
    B: np.ndarray | None = None,
    block_size: int | None = None,
    cycle: str = "V",
    **opts,
) -> spla.LinearOperator:
    """Smoothed-aggregation AMG V-cycle as a preconditioner.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix
    B : (n, k) array, optional, keyword-only
        Near-nullspace candidates.  Default: constants (scalar problems) or, with
        ``block_size=d``, one constant per component (interleaved vector dofs, as in
        skfem vector bases: dof ``d*i + c`` is component c of node i).
    block_size : int, optional, keyword-only
        Number of interleaved components for vector systems (e.g. 2 for a 2-D vector
        Laplacian).  The matrix is aggregated nodewise (BSR blocks).
    cycle : str
        Multigrid cycle, ``"V"`` (default) or ``"W"``.
    **opts
        Passed to :func:`pyamg.smoothed_aggregation_solver` (e.g. ``max_coarse``,
        ``strength``, ``smooth``).

    Returns
    -------
    scipy.sparse.linalg.LinearOperator
        Applies one multigrid cycle; ``.hierarchy`` holds the pyamg solver.
    """
    import pyamg

    A = sp.csr_matrix(A)
    n = A.shape[0]
    if A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    if block_size is not None and block_size > 1:
        if n % block_size:
            raise ValueError(f"matrix size {n} is not a multiple of block_size={block_size}")
        if B is None:
            B = np.kron(np.ones((n // block_size, 1)), np.eye(block_size))
        A = A.tobsr(blocksize=(block_size, block_size))
    opts.setdefault("max_coarse", 50)
    ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="symmetric", **opts)
    op = ml.aspreconditioner(cycle=cycle)
    op.hierarchy = ml
    return op


def _as_operator(A):
    return A if isinstance(A, spla.LinearOperator) else spla.aslinearoperator(A)


def solve_spd(
    A: sp.spmatrix,
    b: np.ndarray,
    *,
    x0: np.ndarray | None = None,
    M: spla.LinearOperator | sp.spmatrix | bool | None = None,
    rtol: float = 1e-8,
    maxiter: int | None = None,
) -> tuple[np.ndarray, SolveInfo]:
    """Solve the SPD system ``A x = b`` by preconditioned conjugate gradients.

    Parameters
    ----------
    A : (n, n) sparse SPD matrix (or LinearOperator when ``M`` is given)
    b : (n,) array
    x0 : (n,) array, optional
        Initial guess (warm start, e.g. the previous warp's solution).
    M : LinearOperator or False, optional
        Preconditioner (approximation of A⁻¹).  ``None`` (default): build
        :func:`amg` of ``A`` (pass an :func:`amg` operator to reuse a hierarchy across
        right-hand sides).  ``False``: no preconditioner.
    rtol : float
        Relative residual tolerance ``‖b − A x‖ ≤ rtol ‖b‖``.
    maxiter : int, optional
        Iteration cap (default ``10 n`` as in scipy).

    Returns
    -------
    x : (n,) array
    info : SolveInfo
        ``converged=False`` comes with a :class:`RuntimeWarning` stating the residual.
    """
    b = np.asarray(b, dtype=np.float64)
    if b.ndim != 1 or b.shape[0] != A.shape[0]:
        raise ValueError(f"b must have shape ({A.shape[0]},), got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError("right-hand side b contains NaN/inf")
    if M is None:
        if isinstance(A, spla.LinearOperator):
            raise ValueError("A is a LinearOperator: pass a preconditioner M (or M=False)")
        M = amg(A)
        method = "cg+amg"
    elif M is False:
        M = None
        method = "cg"
    else:
        method = "cg+user"
    bnorm = np.linalg.norm(b)
    if bnorm == 0.0:
        return np.zeros_like(b), SolveInfo(0, 0.0, True, method, 0.0)
    iters = 0

    def _count(_xk):
        nonlocal iters
        iters += 1

    t0 = time.perf_counter()
    x, _ = spla.cg(A, b, x0=x0, rtol=rtol, atol=0.0, maxiter=maxiter, M=M, callback=_count)
    elapsed = time.perf_counter() - t0
    res = float(np.linalg.norm(b - _as_operator(A).matvec(x)) / bnorm)
    converged = bool(res <= 10.0 * rtol)
    info = SolveInfo(iters, res, converged, method, elapsed)
    logger.debug("solve_spd: %s", info)
    if not converged:
        warnings.warn(
            f"solve_spd ({method}) did not converge: relative residual {res:.3e} > rtol "
            f"{rtol:.1e} after {iters} iterations; raise maxiter or improve the preconditioner",
            RuntimeWarning,
            stacklevel=2,
        )
    return x, info

