"""Variational particle tracking (thesis §4.2, METHODS.md §3).

Energy (4.9) for particles S (frame 1, M of them) and T (frame 2) in 2-D
or 3-D, with u(x) a finite-element displacement field sampled at the
particles, u_i = u(S_i)::

    E(u) = Σ_i ½ d_T(S_i + u_i)²  +  λ ∫ Σ_j |∇u_j|² dx,

d_T(p) = min_k |p − T_k|.  The data term is discrete and not
differentiable; following the thesis (auxiliary variable u_aux, Cohen
1996) it is minimised by alternating two steps:

* local deformation (4.11): every particle moves a fraction α of the way
  from S_i + u_i towards its nearest neighbour in T,
  ``u_aux_i = u_i + α (NN_T(S_i + u_i) − S_i − u_i)``;
* global regularisation (4.12): ``E_II(u) = Σ_{i∈inliers} ½|u_i − u_aux_i|²
  + λ ∫ |∇u|²`` per component, a sparse SPD system.  Outliers have no data
  row, so they receive the finite-element (harmonic) interpolation of
  their neighbours' field.

Two discretisations of u (``mesh``):

* ``"grid"`` (default): Q1 on a regular grid of 2 mean particle spacings,
  ``u_i = (P U)_i`` with P the multi-linear interpolation to the
  particles; ``(Pᵀ D P + 2λK) U = Pᵀ D u_aux`` with K the exact Q1
  stiffness (a Kronecker sum of 1-D P1 matrices), solved matrix-free;
* ``"delaunay"``: P1 on the Delaunay mesh of S, one unknown per particle
  (the thesis), ``(D + 2λK) u = D u_aux``.

D = diag(inlier).  Both assemble the stiffness once per call; the system
changes only through D; the default Jacobi-preconditioned CG solves all d
components at once, warm-started from the previous iterate (the AMG option
rebuilds its hierarchy when the inlier set has changed by more than
``rebuild_fraction``).

Robust cut-off (§4.2.1): particles whose matching distance exceeds a
threshold τ are outliers.  τ is annealed: the first iteration treats
75 % of the particles as outliers (τ = 25 % quantile of the distances),
every iteration admits 0.1 % more, until τ reaches the cap
``max_distance``.  The iteration stops when the schedule is finished and
the energy (with the cut-off potential ½ min(d, τ)²) no longer decreases.

Coordinates are normalised to [0, 1] (one scale for all axes, so
distances stay Euclidean) — λ = 0.1 and α = 0.8 are the thesis values in
these units.

Large displacements: by default a predictor (:mod:`femflow.ptv.predictor`:
the nearest-neighbour consensus where the motion is small, else a
point-cloud correlation) supplies the initial field u_p, and the outliers
of the cut-off are pulled weakly towards it (weight ε, see
``prior_weight``) instead of receiving only the harmonic extension of the
inliers; with the predictor the schedule starts at 50 % outliers and admits
10 % per iteration.  ``predictor=None`` is the thesis algorithm.

The same machinery serves :func:`femflow.ptv.track_sequence` (a stack of
pairs coupled by a temporal smoothness term).
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .._validate import as_points, check_positive, check_range

__all__ = ["TrackResult", "track", "scores"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackResult:
    """Matching of frame-1 particles to frame-2 particles.

    Attributes
    ----------
    displacement : (N, d) float array
        displacement of every frame-1 particle in input units per frame
        interval; for matched particles ``points2[target] − points1``,
        for the others the regularised (interpolated) field.
    target : (N,) int array
        index into points2 of the match, or -1 (no match reported).
    inlier : (N,) bool array
        particle passed the final robust cut-off (``target >= 0``).
    energy : list of float
        energy (4.9) with the cut-off potential, one entry per iteration.
    info : dict
        iterations, converged, timings, warnings, parameters, the
        regularised field ``field`` (N, d) and solver statistics.
    """

    displacement: np.ndarray
    target: np.ndarray
    inlier: np.ndarray
    energy: list = field(default_factory=list)
    info: dict = field(default_factory=dict)

    @property
    def n_matches(self) -> int:
        """Number of reported matches."""
        return int(np.count_nonzero(self.target >= 0))


def scores(target: np.ndarray, true_target: np.ndarray) -> dict:
    """Yield and reliability of a matching (thesis §4.2.3).

    ``E_Y = n_correct / n_true_pairs`` and ``E_R = n_correct / n_reported``.
    Uses :func:`femflow.metrics.ptv_scores` when available.
    """
    try:  # one metric implementation for the package when it exists
        from ..metrics import ptv_scores  # type: ignore[attr-defined]
    except ImportError:
        ptv_scores = None
    target = np.asarray(target)
    true_target = np.asarray(true_target)
    if target.shape != true_target.shape:
        raise ValueError(f"target {target.shape} and true_target {true_target.shape} differ")
    if ptv_scores is not None:
        res = dict(ptv_scores(target, true_target))
        if "yield" in res and "reliability" in res:
            return res
    reported = target >= 0
    true = true_target >= 0
    correct = reported & (target == true_target)
    n_c, n_t, n_r = int(correct.sum()), int(true.sum()), int(reported.sum())
    return {"yield": n_c / n_t if n_t else float("nan"),
            "reliability": n_c / n_r if n_r else float("nan"),
            "n_correct": n_c, "n_true": n_t, "n_reported": n_r}




# --------------------------------------------------------------------------- FEM pieces

def _stiffness(points_n: np.ndarray, name: str, *, mass: bool = True
               ) -> tuple[sp.csr_matrix, np.ndarray | None]:
    """P1 stiffness K and lumped mass (None if not ``mass``) on the Delaunay mesh of S."""
    from ..fem import forms, meshes, spaces

    try:
        mesh = meshes.delaunay(points_n)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from exc
    basis = spaces.scalar(mesh, 1)
    K = forms.laplace.assemble(basis).tocsr()
    if not mass:
        return K, None
    lumped = np.asarray(forms.mass.assemble(basis).sum(axis=1)).ravel()
    return K, lumped


def _interpolation_matrix(nodes: np.ndarray, query: np.ndarray) -> tuple[sp.csr_matrix,
                                                                         np.ndarray]:
    """P1 (barycentric) interpolation from the Delaunay mesh of ``nodes`` to ``query``.

    Returns the (n_query, n_nodes) matrix and a mask of query points inside the hull
    (rows of points outside are zero).
    """
    from scipy.spatial import Delaunay

    tri = Delaunay(nodes)
    s = tri.find_simplex(query)
    inside = s >= 0
    d = nodes.shape[1]
    q = query[inside]
    T = tri.transform[s[inside]]
    bary = np.einsum("nij,nj->ni", T[:, :d, :], q - T[:, d, :])
    bary = np.concatenate([bary, 1.0 - bary.sum(axis=1, keepdims=True)], axis=1)
    rows = np.repeat(np.flatnonzero(inside), d + 1)
    cols = tri.simplices[s[inside]].ravel()
    P = sp.csr_matrix((bary.ravel(), (rows, cols)), shape=(len(query), len(nodes)))
    return P, inside


class _SPDSystem:
    """(W + 2λK + C) x = b with warm-started preconditioned CG (W the data weights).

    ``preconditioner="jacobi"`` (default) uses diag(A)⁻¹ — cheap and, with the
    previous iterate as warm start, the fastest here (measured on Delaunay
    meshes of random particles: fewer seconds than AMG, whose aggregation is
    poor for the 0/1 data diagonal); ``"amg"`` uses
    :func:`femflow.fem.solvers.amg` of the assembled matrix, rebuilt only when
    ``rebuild_fraction`` of the data weights changed since it was built.
    """

    def __init__(self, L: sp.csr_matrix, *, preconditioner: str, rebuild_fraction: float,
                 rtol: float):
        if preconditioner not in ("jacobi", "amg"):
            raise ValueError(f"preconditioner must be 'jacobi' or 'amg', got {preconditioner!r}")
        self.L = L.tocsr()
        self.Ldiag = self.L.diagonal()
        self.kind = preconditioner
        self.rebuild_fraction = rebuild_fraction
        self.rtol = rtol
        self._M = None
        self._w_built: np.ndarray | None = None
        self.n_builds = 0
        self.cg_iterations = 0
        self.unconverged = 0

    def _precond(self, A, w, force=False):
        from ..fem import solvers

        if (force or self._M is None
                or np.mean(w != self._w_built) > self.rebuild_fraction):
            self._M = solvers.amg(A)
            self._w_built = w.copy()
            self.n_builds += 1
        return self._M

    def solve(self, A, diag: np.ndarray, w: np.ndarray, rhs: np.ndarray,
              x0: np.ndarray) -> np.ndarray:
        """Solve ``A x = rhs`` for all columns; ``A`` sparse (or, for Jacobi, any
        object with ``@`` and ``shape``), ``diag`` its diagonal, ``w`` the data
        weights (they decide when the AMG hierarchy is rebuilt)."""
        from ..fem import solvers

        if self.kind == "jacobi":
            x, its, ok = solvers.cg_columns(A, rhs, x0, 1.0 / diag, rtol=self.rtol,
                                            maxiter=20 * A.shape[0])
            self.cg_iterations += its
            self.unconverged += int(np.count_nonzero(~ok))
            return x
        M = self._precond(A, w)
        out = np.empty_like(rhs)
        for c in range(rhs.shape[1]):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                # contiguous copies: strided columns make every BLAS dot ~20x slower
                x, info = solvers.solve_spd(A, np.ascontiguousarray(rhs[:, c]),
                                            x0=np.ascontiguousarray(x0[:, c]), M=M,
                                            rtol=self.rtol, maxiter=20 * A.shape[0])
            if not info.converged:
                M = self._precond(A, w, force=True)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    x, info = solvers.solve_spd(A, np.ascontiguousarray(rhs[:, c]), x0=x, M=M,
                                                rtol=self.rtol)
            if not info.converged:
                self.unconverged += 1
            self.cg_iterations += info.iterations
            out[:, c] = x
        return out


class _ParticleField:
    """Unknowns at the particles: P1 on the Delaunay mesh of S (the thesis' (4.12)).

    ``solve(w, b)`` minimises ``½ Σ_i w_i |u_i|² − b_i·u_i + ½ uᵀ L u``, i.e.
    ``(diag(w) + L) u = b``.
    """

    def __init__(self, L: sp.csr_matrix, u0: np.ndarray, **solver):
        self.L = L
        self.system = _SPDSystem(L, **solver)
        self.u = np.array(u0, dtype=float)

    def values(self) -> np.ndarray:
        return self.u

    def regulariser(self) -> float:
        return 0.5 * float(np.einsum("ic,ic->", self.u, self.L @ self.u))

    def solve(self, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        A = (sp.diags(w) + self.L).tocsr()
        self.u = self.system.solve(A, self.system.Ldiag + w, w, b, self.u)
        return self.u


class _NormalOperator:
    """``Pᵀ diag(w) P + L`` applied without assembling it (one pass over P each way)."""

    def __init__(self, P: sp.csr_matrix, PT: sp.csr_matrix, w: np.ndarray, L: sp.csr_matrix):
        self.P, self.PT, self.w, self.L = P, PT, w, L
        self.shape = L.shape

    def __matmul__(self, X: np.ndarray) -> np.ndarray:
        return self.PT @ (self.w[:, None] * (self.P @ X)) + self.L @ X


class _GridField:
    """Unknowns at the nodes of a regular Q1 grid, sampled at the particles: u = P U.

    The same energy (4.9) with the field discretised on a tensor-product grid
    of ``grid_spacing`` mean particle spacings instead of the Delaunay mesh of
    S: the smoothness term is ``λ Uᵀ K U`` (K the exact Q1 stiffness, a
    Kronecker sum of 1-D P1 matrices, no mesh generation or quadrature), the
    data terms sample the field at the particles by multi-linear
    interpolation P.  The global step solves the normal equations
    ``(Pᵀ W P + L) U = Pᵀ b`` matrix-free by Jacobi CG warm-started from the
    previous U (``"amg"``: assembled, shared-solver AMG).
    """

    def __init__(self, P: sp.csr_matrix, L: sp.csr_matrix, u0: np.ndarray, **solver):
        self.P = P.tocsr()
        self.PT = self.P.T.tocsr()
        self.P2T = self.P.multiply(self.P).T.tocsr()
        self.L = L
        self.system = _SPDSystem(L, **solver)
        d = u0.shape[1]
        # start: least-squares fit of the initial particle field, (PᵀP + L) U = Pᵀ u0
        self.U = np.zeros((L.shape[0], d))
        if np.any(u0):
            self.solve(np.ones(len(u0)), np.asarray(u0, float))
        self.u = self.P @ self.U

    def values(self) -> np.ndarray:
        return self.u

    def regulariser(self) -> float:
        return 0.5 * float(np.einsum("ic,ic->", self.U, self.L @ self.U))

    def solve(self, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        diag = self.P2T @ w + self.system.Ldiag
        if self.system.kind == "jacobi":
            A = _NormalOperator(self.P, self.PT, w, self.L)
        else:
            A = (self.PT @ sp.diags(w) @ self.P + self.L).tocsr()
        self.U = self.system.solve(A, diag, w, self.PT @ b, self.U)
        self.u = self.P @ self.U
        return self.u


def _grid_operators(lo: np.ndarray, shape: tuple, h: float) -> tuple[sp.csr_matrix, np.ndarray]:
    """Q1 stiffness K and lumped mass of a tensor grid with ``shape`` nodes of spacing h.

    ``K = Σ_a M_1 ⊗ … ⊗ K_1(axis a) ⊗ … ⊗ M_1`` (exact; node index in C order over
    the axes (x, y[, z]), the first axis slowest, as ``np.ravel_multi_index``).
    """
    from ..fem.grid import line_operators

    ops = [line_operators(int(n), h) for n in shape]
    K = None
    for a in range(len(shape)):
        term = None
        for b, (K1, M1) in enumerate(ops):
            f = K1 if a == b else M1
            term = f if term is None else sp.kron(term, f, format="csr")
        K = term if K is None else K + term
    lumped = np.ones(1)
    for _, M1 in ops:
        lumped = np.kron(lumped, np.asarray(M1.sum(axis=1)).ravel())
    return K.tocsr(), lumped


def _grid_interpolation(points: np.ndarray, lo: np.ndarray, shape: tuple,
                        h: float) -> sp.csr_matrix:
    """(n_points, n_nodes) multi-linear interpolation matrix of the grid at ``points``."""
    from .predictor import _cic_weights

    idx, wts = _cic_weights(points, lo, h, shape)
    n = len(points)
    rows = np.tile(np.arange(n), idx.shape[0])
    return sp.csr_matrix((wts.ravel(), (rows, idx.ravel())), shape=(n, int(np.prod(shape))))


# --------------------------------------------------------------------------- core loop

@dataclass(frozen=True)
class _Schedule:
    initial_outliers: float
    inlier_step: float
    max_fraction: float


def _normaliser(frames: Sequence[np.ndarray]) -> tuple[np.ndarray, float]:
    allp = np.concatenate(frames, axis=0)
    lo = allp.min(axis=0)
    scale = float(np.max(allp.max(axis=0) - lo))
    if scale <= 0:
        raise ValueError("all particles coincide; nothing to track")
    return lo, scale


def _query(tree: cKDTree, points: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbour within ``bound`` (beyond it: distance inf, index -1).

    Only matches within the cap of the cut-off are ever used, and the bounded
    search prunes the tree early (measured: 20k 3-D particles ≈ 2× faster).
    """
    dist, nn = tree.query(points, k=1, distance_upper_bound=bound)
    far = ~np.isfinite(dist)
    nn[far] = -1
    return dist, nn


def _run(frames_n: list[np.ndarray], *, pairs: list[tuple[int, int]], smoothness: float,
         temporal: float, alpha: float, schedule: _Schedule, max_distance_n: float,
         u0: list[np.ndarray], max_iter: int, min_iter: int, tol: float, patience: int,
         unique: bool, preconditioner: str, rebuild_fraction: float, rtol: float,
         callback: Callable | None, reference: list[np.ndarray] | None = None,
         prior_weight: float = 0.1, mesh: str = "grid", grid_spacing: float = 2.0,
         trees: list | None = None) -> dict:
    """Alternating minimisation for a stack of pairs (k1 → k2), optionally coupled in time."""
    t_start = time.perf_counter()
    timings = {"mesh_assembly": 0.0, "nn_query": 0.0, "solve": 0.0}
    t0 = time.perf_counter()
    srcs = [frames_n[a] for a, _ in pairs]
    dsts = [frames_n[b] for _, b in pairs]
    sizes = [len(s) for s in srcs]
    offs = np.concatenate([[0], np.cumsum(sizes)])
    n = int(offs[-1])
    solver = dict(preconditioner=preconditioner, rebuild_fraction=rebuild_fraction, rtol=rtol)
    u_start = np.concatenate(u0)
    if mesh == "grid":
        # one grid over every frame-1 set (a sequence shares it, so ∂_t u is a node difference)
        from .predictor import mean_spacing, node_grid

        allsrc = np.concatenate(srcs)
        lo = allsrc.min(axis=0)
        h = grid_spacing * float(np.mean([mean_spacing(s) for s in srcs]))
        # at most ≈ one node per particle (nearly flat sets would otherwise ask for more)
        shape, h = node_grid(lo, allsrc.max(axis=0), h, max(sizes) + 64)
        K, lumped = _grid_operators(lo, shape, h)
        nodes = K.shape[0]
        L = 2.0 * smoothness * sp.block_diag([K] * len(pairs), format="csr")
        if temporal > 0 and len(pairs) > 1:
            # λ_t ∫ |∂_t u|² ≈ λ_t Σ_k (U^{k+1} − U^k)ᵀ M_lumped (U^{k+1} − U^k)
            G = sp.diags([-np.ones(len(pairs) - 1), np.ones(len(pairs) - 1)], [0, 1],
                         shape=(len(pairs) - 1, len(pairs)))
            C = sp.kron(G.T @ G, sp.diags(lumped), format="csr")
            L = (L + 2.0 * temporal * C).tocsr()
        P = sp.block_diag([_grid_interpolation(s, lo, shape, h) for s in srcs], format="csr")
        field_ = _GridField(P, L, u_start, **solver)
        grid_info = dict(shape=shape, spacing=h, nodes=int(nodes * len(pairs)))
    elif mesh == "delaunay":
        blocks, lumps = [], []
        for k, s in enumerate(srcs):
            K, lm = _stiffness(s, name=f"points of frame {pairs[k][0]}",
                               mass=temporal > 0 and len(pairs) > 1)
            blocks.append(K)
            lumps.append(lm)
        L = 2.0 * smoothness * sp.block_diag(blocks, format="csr")
        if temporal > 0 and len(pairs) > 1:
            # λ_t ∫ |∂_t u|²: u^{k+1} interpolated (P1) at S^k minus u^k, lumped-mass weighted
            rows = []
            for k in range(len(pairs) - 1):
                Pk, inside = _interpolation_matrix(srcs[k + 1], srcs[k])
                W = sp.diags(lumps[k] * inside)
                G = sp.hstack([sp.csr_matrix((sizes[k], offs[k])), -sp.identity(sizes[k]),
                               sp.csr_matrix((sizes[k], offs[k + 1] - offs[k] - sizes[k])), Pk,
                               sp.csr_matrix((sizes[k], n - offs[k + 2]))], format="csr")
                rows.append((G, W))
            C = sum(G.T @ W @ G for G, W in rows)
            L = (L + 2.0 * temporal * C).tocsr()
        field_ = _ParticleField(L, u_start, **solver)
        grid_info = None
    else:
        raise ValueError(f"mesh must be 'grid' or 'delaunay', got {mesh!r}")
    if trees is None:
        trees = [cKDTree(t) for t in dsts]
    timings["mesh_assembly"] = time.perf_counter() - t0

    src = np.concatenate(srcs)
    u = field_.values()
    # predicted field u_ref: outliers keep a weak pull ε |u − u_ref|² towards it instead of
    # the pure harmonic extension of the inliers (which obeys a maximum principle and so
    # cannot keep a predicted fast region); ε = prior_weight · median diag(2λK), the same
    # fraction of the local smoothing strength in 2-D and 3-D
    ref = None if reference is None else np.concatenate(reference)
    eps = prior_weight * float(np.median(L.diagonal())) if ref is not None else 0.0
    # matches beyond the cap of the cut-off are never used: bounded nearest-neighbour search
    bound = max_distance_n * (1.0 + 1e-9)
    energy: list[float] = []
    fraction = 1.0 - schedule.initial_outliers
    tau = np.zeros(len(pairs))
    inlier = np.zeros(n, dtype=bool)
    nn = np.empty(n, dtype=np.int64)
    dist = np.empty(n)
    best = np.inf
    stall = 0
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        t1 = time.perf_counter()
        for k in range(len(pairs)):
            sl = slice(offs[k], offs[k + 1])
            dist[sl], nn[sl] = _query(trees[k], src[sl] + u[sl], bound)
        timings["nn_query"] += time.perf_counter() - t1
        # annealed robust cut-off, per pair (distances beyond the cap count as the cap:
        # τ ≤ the cap either way)
        for k in range(len(pairs)):
            sl = slice(offs[k], offs[k + 1])
            dk = np.minimum(dist[sl], 2.0 * bound)
            q = float(np.quantile(dk, min(fraction, schedule.max_fraction)))
            tau[k] = min(q, max_distance_n)
            inlier[sl] = dist[sl] <= tau[k]
        tau_node = np.repeat(tau, sizes)
        cut = 0.5 * np.minimum(dist, tau_node) ** 2
        e = float(cut.sum() + field_.regulariser())
        if ref is not None:
            e += 0.5 * eps * float(np.sum(((u - ref) ** 2)[~inlier]))
        energy.append(e)
        if callback is not None:
            callback(it, _state(u, nn, inlier, offs, pairs))
        done = fraction >= schedule.max_fraction
        if done and it >= min_iter:
            if e < best - tol * abs(best):
                best, stall = e, 0
            else:
                stall += 1
                if stall >= patience:
                    converged = True
                    break
        elif done:
            best = min(best, e)
        if not inlier.any():
            break
        # local deformation (4.11) (only inliers' u_aux is used)
        target_pos = np.concatenate([dsts[k][np.maximum(nn[offs[k]:offs[k + 1]], 0)]
                                     for k in range(len(pairs))])
        u_aux = u + alpha * (target_pos - src - u)
        # global regularisation (4.12)
        t2 = time.perf_counter()
        rhs = u_aux * inlier[:, None]
        if ref is not None:
            rhs = rhs + (eps * ~inlier)[:, None] * ref
            u = field_.solve(np.where(inlier, 1.0, eps), rhs)
        else:
            u = field_.solve(inlier.astype(float), rhs)
        timings["solve"] += time.perf_counter() - t2
        fraction += schedule.inlier_step

    # final matching with the converged field
    for k in range(len(pairs)):
        sl = slice(offs[k], offs[k + 1])
        dist[sl], nn[sl] = _query(trees[k], src[sl] + u[sl], bound)
    targets, inls, disps, fields = [], [], [], []
    for k in range(len(pairs)):
        sl = slice(offs[k], offs[k + 1])
        ok = dist[sl] <= max(tau[k], 0.0) if it > 0 else np.zeros(sizes[k], bool)
        tgt = np.where(ok, nn[sl], -1)
        if unique:
            tgt = _resolve_conflicts(tgt, dist[sl])
        ok = tgt >= 0
        disp = u[sl].copy()
        disp[ok] = dsts[k][tgt[ok]] - srcs[k][ok]
        targets.append(tgt)
        inls.append(ok)
        disps.append(disp)
        fields.append(u[sl].copy())
    timings["total"] = time.perf_counter() - t_start
    system = field_.system
    return dict(targets=targets, inliers=inls, disps=disps, fields=fields, energy=energy,
                iterations=it, converged=converged, timings=timings,
                amg_builds=system.n_builds, cg_iterations=system.cg_iterations,
                unconverged_solves=system.unconverged, tau=tau.copy(), grid=grid_info)


def _state(u, nn, inlier, offs, pairs):
    return [dict(field=u[offs[k]:offs[k + 1]], nearest=nn[offs[k]:offs[k + 1]],
                 inlier=inlier[offs[k]:offs[k + 1]]) for k in range(len(pairs))]


def _resolve_conflicts(target: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """One frame-2 particle per frame-1 particle: the closest claimant keeps it."""
    tgt = target.copy()
    idx = np.flatnonzero(tgt >= 0)
    if idx.size == 0:
        return tgt
    order = idx[np.lexsort((dist[idx], tgt[idx]))]
    first = np.ones(order.size, dtype=bool)
    first[1:] = tgt[order][1:] != tgt[order][:-1]
    tgt[order[~first]] = -1
    return tgt


def _default_max_distance(points2_n: np.ndarray, tree: cKDTree | None = None) -> float:
    """Cap of the cut-off: half the median nearest-neighbour spacing of frame 2.

    Above 8,192 particles the median is taken over an evenly strided subset of at
    least 4,096 of them (the median of a few thousand samples is within ≈ 1 % of
    the full one; the full query cost as much as three tracking iterations).
    """
    if len(points2_n) < 2:
        return 1.0
    tree = cKDTree(points2_n) if tree is None else tree
    stride = max(1, len(points2_n) // 4096) if len(points2_n) > 8192 else 1
    dd, _ = tree.query(points2_n[::stride], k=2)
    return 0.5 * float(np.median(dd[:, 1]))


def _check_params(smoothness, alpha, initial_outliers, inlier_step, max_inlier_fraction,
                  max_iter):
    check_positive(smoothness, "smoothness")
    check_range(alpha, "alpha", 0.0, 1.0)
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    if not 0.0 <= initial_outliers < 1.0:
        raise ValueError(f"initial_outliers must be in [0, 1), got {initial_outliers}")
    if not 0.0 <= inlier_step <= 1.0:
        raise ValueError(f"inlier_step must be in [0, 1], got {inlier_step}")
    if not 0.0 < max_inlier_fraction <= 1.0:
        raise ValueError(f"max_inlier_fraction must be in (0, 1], got {max_inlier_fraction}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")


def _initial(u0, n: int, d: int, scale: float, name: str) -> np.ndarray:
    if u0 is None:
        return np.zeros((n, d))
    a = np.asarray(u0, dtype=float)
    if a.shape == (d,):
        a = np.broadcast_to(a, (n, d))
    if a.shape != (n, d):
        raise ValueError(f"{name} must have shape ({d},) or ({n}, {d}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN/inf")
    return np.array(a, dtype=float) / scale


def track(points1, points2, *, smoothness: float = 0.1, alpha: float = 0.8,
          initial_outliers: float | None = None, inlier_step: float | None = None,
          max_inlier_fraction: float = 1.0, max_distance: float | None = None,
          initial_displacement=None, max_iter: int = 2000, min_iter: int = 6,
          tol: float = 1e-7, patience: int | None = None, unique: bool = True,
          preconditioner: str = "jacobi", rebuild_fraction: float = 0.02,
          rtol: float = 1e-3, predictor: str | None = "correlation",
          predictor_options: dict | None = None, prior_weight: float = 1.0,
          mesh: str = "grid", grid_spacing: float = 2.0,
          callback: Callable | None = None) -> TrackResult:
    """Variational particle tracking between two frames (thesis §4.2).

    Parameters
    ----------
    points1 : (M, d) array
        particle positions S of frame 1, (x, y[, z]), d = 2 or 3; at least
        d + 1 particles in general position, no duplicates.
    points2 : (N, d) array
        particle positions T of frame 2.
    smoothness : float
        λ of (4.9), in coordinates normalised to [0, 1] (thesis: 0.1).
    alpha : float
        α ∈ (0, 1] of the local deformation step (4.11) (thesis: 0.8).
    initial_outliers : float, optional
        fraction of particles treated as outliers in the first iteration.
        Default: 0.5 with a predictor, the thesis' 0.75 without.
    inlier_step : float, optional
        fraction of particles admitted as inliers per iteration.  Default:
        0.1 with a predictor (≈ 8 iterations), the thesis' 0.001 without
        (``predictor=None``, ≈ 750 iterations).  Measured on the tuning sets:
        with the predictor, 0.75/0.01, 0.5/0.05 and 0.5/0.1 (with patience
        2) give the same yield within 0.05 %.
    max_inlier_fraction : float
        upper bound of the inlier fraction of the schedule.
    max_distance : float, optional
        cap of the robust cut-off τ in input units; matches farther away are
        never reported.  Default: half the median nearest-neighbour spacing
        of frame 2.
    initial_displacement : (d,) or (M, d) array, optional
        initial guess of u in input units (e.g. the mean flow or one known
        match); needed when displacements are many particle spacings
        everywhere (thesis: every third frame of VSJ 331).
    max_iter, min_iter : int
        iteration bounds.
    tol, patience : float, int
        stop after ``patience`` iterations without a relative energy decrease
        of ``tol`` once the outlier schedule is finished (default patience: 2
        with a predictor, 5 without).
    unique : bool
        report each frame-2 particle for at most one frame-1 particle (the
        closest); the other claimants get target -1.
    rebuild_fraction : float
        rebuild the AMG preconditioner when this fraction of the inlier flags
        changed since it was built.
    rtol : float
        relative CG tolerance of the global step (warm-started from the
        previous iterate; the alternation needs no exact solves: 1e-3 and
        1e-6 gave identical matchings on the tuning sets at 5–6× fewer CG
        iterations).
    predictor : {"correlation", None}
        large-displacement predictor run before the matching:
        ``"correlation"`` (default) = multi-pass point-cloud correlation
        (:func:`femflow.ptv.predictor.correlation_predictor`, 2-D and 3-D),
        started from ``initial_displacement`` if given; ``None`` = the thesis
        algorithm (start from ``initial_displacement`` or 0).
    predictor_options : dict, optional
        keyword options of the predictor (``windows``, ``cells``, ``overlap``,
        ``min_particles``, ``threshold``, ``epsilon``).
    prior_weight : float
        with a predictor, outliers of the robust cut-off are pulled towards
        the predicted field with weight ε = ``prior_weight`` · median of
        diag(2λK) (instead of receiving only the harmonic extension of the
        inliers, which cannot keep a fast region the inliers have not reached).
        Measured (tuning sets): 0.1 → 96.9 %, 1 → 98.9 %, 3 → 99.2 % yield on
        the 3-D ABC flow at 1 spacing; 2-D sets within ±0.3 % over 0.3–3.
    mesh : {"grid", "delaunay"}
        discretisation of the displacement field of the smoothness prior:
        ``"grid"`` (default) = Q1 on a regular grid of ``grid_spacing`` mean
        particle spacings, sampled at the particles by multi-linear
        interpolation; ``"delaunay"`` = P1 on the Delaunay mesh of the
        frame-1 particles (the thesis).  Both discretise the same energy
        (4.9); the grid needs no mesh generation (qhull alone cost as much as
        trackpy's whole linking of 20,000 3-D particles) and has ≈ 2^d times
        fewer unknowns.  Measured on the tuning sets (docs/ptv.md): equal or
        higher yield than the Delaunay mesh; 4–13× less mesh + solve time.
    grid_spacing : float
        node spacing of the grid in mean particle spacings
        ``s = (V/N)^(1/d)`` (measured: 1.5 and 2 gave the same yield within
        0.1 %, 1 and 0.5 up to 0.1 % less at 5–40× the solve time, 3 up to
        0.6 % less).
    callback : callable, optional
        ``callback(iteration, state)`` with ``state[0]`` a dict of the
        normalised ``field``, ``nearest`` index (-1 beyond the cut-off cap)
        and ``inlier`` mask — for yield-vs-iteration curves (Fig. 4.28).

    Returns
    -------
    TrackResult
        ``info["predictor"]`` holds the predictor's diagnostics.

    Raises
    ------
    ValueError
        NaN coordinates, wrong shapes, mismatched dimensions, fewer than
        d + 1 particles in frame 1, duplicate or collinear/coplanar frame-1
        particles (degenerate Delaunay mesh), bad parameters.
    """
    p1 = as_points(points1, name="points1")
    d = p1.shape[1]
    p2 = as_points(points2, name="points2", dim=d)
    if len(p1) < d + 1:
        raise ValueError(f"points1 has {len(p1)} particles; a {d}-D Delaunay simplex needs at "
                         f"least {d + 1}")
    if initial_outliers is None:
        initial_outliers = 0.75 if predictor is None else 0.5
    if inlier_step is None:
        inlier_step = 0.001 if predictor is None else 0.1
    if patience is None:
        patience = 5 if predictor is None else 2
    _check_params(smoothness, alpha, initial_outliers, inlier_step, max_inlier_fraction,
                  max_iter)
    check_positive(prior_weight, "prior_weight", allow_zero=True)
    _check_mesh(mesh, grid_spacing)
    if mesh == "grid":
        _check_frame1(p1, "points1")
    lo, scale = _normaliser([p1, p2])
    s_n, t_n = (p1 - lo) / scale, (p2 - lo) / scale
    u0 = _initial(initial_displacement, len(p1), d, scale, "initial_displacement")
    order1 = order2 = None
    if mesh == "grid":
        # work in a spatial order (grid cells of 2 spacings): the nearest-neighbour
        # queries, deposits and P products then walk memory locally (measured: 100,000
        # 3-D particles 22 % less CPU time, the queries 40 % less); undone below
        order1, order2 = _spatial_order(s_n), _spatial_order(t_n)
        s_n, t_n, u0 = s_n[order1], t_n[order2], u0[order1]
        callback = _unpermuted_callback(callback, order1, order2)
    tree = cKDTree(t_n)
    u0, ref, pinfo = _predict(predictor, predictor_options, s_n, t_n, u0, tree=tree)
    if max_distance is None:
        tau_max = _default_max_distance(t_n, tree)
    else:
        check_positive(max_distance, "max_distance")
        tau_max = float(max_distance) / scale
    out = _run([s_n, t_n], pairs=[(0, 1)], smoothness=smoothness, temporal=0.0, alpha=alpha,
               schedule=_Schedule(initial_outliers, inlier_step, max_inlier_fraction),
               max_distance_n=tau_max, u0=[u0], max_iter=int(max_iter), min_iter=int(min_iter),
               tol=tol, patience=int(patience), unique=unique,
               preconditioner=preconditioner, rebuild_fraction=rebuild_fraction, rtol=rtol,
               callback=callback, reference=None if ref is None else [ref],
               prior_weight=prior_weight, mesh=mesh, grid_spacing=float(grid_spacing),
               trees=[tree])
    if order1 is not None:
        tgt = out["targets"][0]
        out["targets"][0] = _unpermute(np.where(tgt >= 0, order2[np.maximum(tgt, 0)], -1),
                                       order1)
        for key in ("inliers", "disps", "fields"):
            out[key][0] = _unpermute(out[key][0], order1)
    res = _result(out, 0, scale, dict(smoothness=smoothness, alpha=alpha,
                                       initial_outliers=initial_outliers,
                                       inlier_step=inlier_step, max_distance=tau_max * scale,
                                       unique=unique, predictor=predictor, mesh=mesh,
                                       grid_spacing=grid_spacing))
    if pinfo is not None:
        res.info["predictor"] = pinfo
        res.info["timings"]["predictor"] = pinfo["time"]
        res.info["timings"]["total"] += pinfo["time"]
    return res


def _spatial_order(points: np.ndarray) -> np.ndarray:
    """Permutation that sorts points by grid cells of 2 mean spacings (x slowest)."""
    from .predictor import mean_spacing

    try:
        h = 2.0 * mean_spacing(points)
    except ValueError:
        return np.arange(len(points))
    cells = np.floor((points - points.min(axis=0)) / h).astype(np.int64)
    return np.lexsort(cells.T[::-1])


def _unpermute(a: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Inverse of ``a = b[order]`` along the first axis."""
    out = np.empty_like(a)
    out[order] = a
    return out


def _unpermuted_callback(callback, order1: np.ndarray, order2: np.ndarray):
    """The user's callback, seeing arrays in the caller's particle order."""
    if callback is None:
        return None

    def wrapped(it, state):
        st = state[0]
        nn = st["nearest"]
        nn = np.where(nn >= 0, order2[np.maximum(nn, 0)], -1)
        callback(it, [dict(field=_unpermute(st["field"], order1),
                           nearest=_unpermute(nn, order1),
                           inlier=_unpermute(st["inlier"], order1))])

    return wrapped


def _check_frame1(points: np.ndarray, name: str) -> None:
    """The grid's counterpart of the Delaunay mesh checks: duplicates, flat sets."""
    d = points.shape[1]
    order = np.lexsort(points.T[::-1])
    srt = points[order]
    same = np.all(srt[1:] == srt[:-1], axis=1)
    if same.any():
        first = np.flatnonzero(same)[:5]
        groups = [sorted(order[[i, i + 1]].tolist()) for i in first]
        raise ValueError(f"{name}: {int(same.sum())} duplicate point(s); identical index "
                         f"groups {groups}{' ...' if same.sum() > 5 else ''}; remove "
                         "duplicates first")
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if sv[-1] <= 1e-12 * sv[0]:
        what = "collinear" if d == 2 else "coplanar (or collinear)"
        raise ValueError(f"{name}: points are {what}: the set spans fewer than {d} "
                         "dimensions")


def _check_mesh(mesh: str, grid_spacing: float) -> None:
    if mesh not in ("grid", "delaunay"):
        raise ValueError(f"mesh must be 'grid' or 'delaunay', got {mesh!r}")
    check_positive(grid_spacing, "grid_spacing")


def _predict(predictor, options, s_n, t_n, u0, guessed: bool | None = None, tree=None):
    """Run the large-displacement predictor in normalised units; returns (u0, ref, info).

    ``guessed``: whether ``u0`` is a real guess (default: any non-zero entry).
    """
    if predictor is None:
        return u0, None, None
    if predictor != "correlation":
        raise ValueError(f"predictor must be 'correlation' or None, got {predictor!r}")
    from .predictor import correlation_predictor

    opts = dict(options or {})
    bad = set(opts) - {"windows", "cells", "overlap", "min_particles", "threshold", "epsilon",
                       "small", "consensus"}
    if bad:
        raise ValueError(f"unknown predictor_options {sorted(bad)}; see "
                         "femflow.ptv.predictor.correlation_predictor")
    if guessed is None:
        guessed = bool(np.any(u0))
    u, info = correlation_predictor(s_n, t_n, initial_displacement=u0 if guessed else None,
                                    tree=tree, **opts)
    return u, u, info


def _result(out: dict, k: int, scale: float, params: dict) -> TrackResult:
    warns = []
    target = out["targets"][k]
    if not out["converged"]:
        msg = (f"variational PTV stopped at max_iter={out['iterations']} before the energy "
               "stopped decreasing; raise max_iter or inlier_step")
        warns.append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    if out["unconverged_solves"]:
        msg = f"{out['unconverged_solves']} CG solves of the global step did not converge"
        warns.append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    if not (target >= 0).any():
        msg = ("no match possible: no frame-1 particle has a frame-2 particle within the "
               "cut-off; pass initial_displacement or a larger max_distance")
        warns.append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    info = dict(method="variational", iterations=out["iterations"],
                converged=out["converged"], timings=out["timings"], warnings=warns,
                field=out["fields"][k] * scale, options=params,
                amg_builds=out["amg_builds"], cg_iterations=out["cg_iterations"],
                cutoff=float(out["tau"][k] * scale), scale=scale, grid=out.get("grid"),
                n_matches=int((target >= 0).sum()))
    return TrackResult(displacement=out["disps"][k] * scale, target=target,
                       inlier=out["inliers"][k], energy=list(out["energy"]), info=info)
