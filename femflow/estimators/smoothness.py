"""Automatic smoothness weight: generalised cross-validation of the finest linearisation.

Horn–Schunck's λ trades the data term against the regulariser, and the best
value varies about tenfold between recordings (dense turbulence wants a
small λ, noisy smooth flows a large one).  ``smoothness="auto"`` chooses it
per pair from the data by generalised cross-validation (GCV, Craven & Wahba
1979; Golub, Heath & Wahba 1979) of the finest level's linearised problem::

    A(λ) x = Gᵀ W r0,   A(λ) = λ K ⊗ I + Gᵀ W G,
    GCV(λ) = Σ w (G x − r0)² / (n − tr H(λ))²,   H = W^½ G A⁻¹ Gᵀ W^½

with ``G`` the per-pixel row ``(Ix, Iy[, −1])``, ``W`` the data weights
(lumped mass × data support) and ``n = Σ W`` the data count.  GCV is the
leave-one-out prediction error of the data residual made rotation
invariant: it needs no noise estimate, and that is the point — a noise
estimate alone cannot tell dense seeding from image noise.  The trace of the
influence matrix is estimated by Hutchinson's method with Rademacher probes
``z``: ``tr H ≈ mean (W^½ z)ᵀ G A⁻¹ Gᵀ (W^½ z)``, one multigrid solve per probe
and candidate λ; the same probes serve every candidate (common random
numbers: the GCV curve is smooth in λ even with few probes).

The candidates lie on a logarithmic grid through the thesis value; the
search walks downhill to a bracketed minimum and interpolates it
(:func:`choose`).
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..fem import multigrid

log = logging.getLogger(__name__)

__all__ = ["GCVResult", "choose", "gcv", "gcv_score", "log_grid_search"]

#: the search range of λ (gray values in [0, 1], contrast-normalised frames)
LAMBDA_RANGE = (1e-3, 2e-1)
#: step of the search grid (factor in λ)
SEARCH_STEP = 10 ** 0.5
#: Hutchinson probes per candidate
PROBES = 1
#: CG tolerance of the candidate and probe solves (the score needs ≈ 1 %); the chosen λ's
#: field is then solved to the estimate's ``rtol``
PROBE_RTOL = 1e-2
#: γ of the modified GCV score ``RSS / (n − γ tr H)²`` (γ = 1: classical GCV).  Classical GCV
#: under-smooths here: the data residuals are correlated over the derivative filters' support,
#: so n over-counts the independent data; γ > 1 charges each effective parameter more
#: (Cummins, Filloon & Nychka 2001).  Chosen on seeds not used in the study tables
#: (docs/robustness.md, "automatic smoothness").
GCV_GAMMA = 1.1


@dataclass
class GCVResult:
    """The chosen λ, its solution and the GCV curve (``lambdas``, ``scores``, ``traces``)."""

    smoothness: float
    x: np.ndarray
    lambdas: list = field(default_factory=list)
    scores: list = field(default_factory=list)
    traces: list = field(default_factory=list)
    iterations: int = 0
    converged: bool = True

    def record(self) -> dict:
        return {"smoothness": self.smoothness, "lambdas": list(self.lambdas),
                "gcv": list(self.scores), "trace_fraction": list(self.traces)}


def _rows(lin, c: int):
    """Per-pixel data rows ``G (N, c)`` and the residual offset ``r0 (N,)``."""
    ix = lin.Ix.ravel()
    iy = lin.Iy.ravel()
    r0 = (lin.Ix * lin.u0 + lin.Iy * lin.v0 - lin.It).ravel()
    g = np.stack([ix, iy, -np.ones_like(ix)] if c == 3 else [ix, iy], axis=1)
    return g, r0


def gcv(lam: float, lin, weight: np.ndarray, blocks: np.ndarray, rhs: np.ndarray, *,
        extra_weights=(), cell_weights=None, x0=None, y0=None, probes: np.ndarray,
        gamma: float = GCV_GAMMA, rtol: float = 1e-3, maxiter: int = 400):
    """Modified GCV score of one λ.

    ``probes`` are Rademacher vectors ``(P, N)``; ``blocks``/``rhs`` the data
    blocks and right-hand side of
    :func:`~femflow.estimators.horn_schunck.pointwise_data_blocks` (pointwise:
    no integration); ``extra_weights`` the regularisation weights of further
    components (μ of b); ``x0``, ``y0`` warm starts of the field and of the
    probe solves.  Returns ``(score, trace fraction tr H / n, x, ys, iterations, converged)``.
    """
    c = blocks.shape[1]
    mg = multigrid.GridMultigrid(lin.shape, [lam, lam, *extra_weights], cell_weights=cell_weights)
    mg.update(blocks)
    its, ok = 0, True
    ys = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        x, info = mg.solve(rhs, x0=x0, rtol=PROBE_RTOL, maxiter=maxiter)
        its += info.iterations
        ok &= info.converged
        g, r0 = _rows(lin, c)
        res = np.einsum("ij,ij->i", g, x) - r0
        rss = float(np.sum(weight * res * res))
        sw = np.sqrt(weight)
        tr = 0.0
        for k, z in enumerate(probes):
            t = sw * z
            y, info = mg.solve(g * t[:, None], x0=None if y0 is None else y0[k],
                               rtol=PROBE_RTOL, maxiter=maxiter)
            its += info.iterations
            ys.append(y)
            tr += float(np.sum(t * np.einsum("ij,ij->i", g, y)))
    tr /= len(probes)
    n = float(weight.sum())
    return gcv_score(rss, n, tr, gamma), tr / n, x, ys, its, ok


def gcv_score(rss: float, n: float, trace: float, gamma: float) -> float:
    """The modified GCV score ``(RSS / n) / (1 − γ tr H / n)²`` (γ = 1: classical GCV)."""
    return rss / n / max(1.0 - gamma * trace / n, 1e-12) ** 2


def log_grid_search(evaluate, start: float, lo: float, hi: float,
                    step: float) -> tuple[float, float]:
    """Minimise ``evaluate(value) -> score`` over the grid ``start · step**k`` in [lo, hi].

    Evaluates k = 0, 1, −1, walks downhill until the minimum is bracketed (or
    the range ends) — 3–5 evaluations — then takes the vertex of the parabola
    through the minimum and its two neighbours (in log value, at most half a
    step off).  Returns ``(refined value, best grid value)``.
    """
    v0 = float(min(max(start, lo), hi))
    kmin = math.ceil(math.log(lo / v0) / math.log(step) - 1e-9)
    kmax = math.floor(math.log(hi / v0) / math.log(step) + 1e-9)
    scores: dict = {}

    def ev(k):
        if k not in scores and kmin <= k <= kmax:
            scores[k] = float(evaluate(v0 * step ** k))

    for k in (0, 1, -1):
        ev(k)
    k = min(scores, key=scores.get)
    while k in (min(scores), max(scores)) and kmin < k < kmax:  # walk downhill to a bracket
        ev(k + (1 if k == max(scores) else -1))
        k = min(scores, key=scores.get)
    best = v0 * step ** k
    out = best
    if k - 1 in scores and k + 1 in scores:
        ya, yb, yc = scores[k - 1], scores[k], scores[k + 1]
        curv = ya - 2 * yb + yc
        if curv > 0:
            shift = 0.5 * (ya - yc) / curv  # grid steps, within ±0.5 at a bracketed minimum
            out = float(best * step ** float(np.clip(shift, -0.5, 0.5)))
    return out, best


def choose(lin, weight: np.ndarray, blocks: np.ndarray, rhs: np.ndarray, *, start: float,
           x0=None, extra_weights=(), cell_weights=None, lambda_range=LAMBDA_RANGE,
           step: float = SEARCH_STEP, n_probes: int = PROBES, gamma: float = GCV_GAMMA,
           seed: int = 0, rtol: float = 1e-3, maxiter: int = 400) -> GCVResult:
    """λ minimising the modified :func:`gcv` score.

    Descent on a logarithmic grid from ``start`` (factor ``step``, within
    ``lambda_range``) until the score rises — 3–5 candidates, each
    warm-started from its nearest evaluated neighbour — then the vertex of
    the parabola through the minimum and its two neighbours (in log λ),
    where one more solve (no probes) gives the field.
    """
    lo, hi = lambda_range
    rng = np.random.default_rng(seed)
    probes = rng.choice([-1.0, 1.0], size=(n_probes, weight.size))
    out = GCVResult(smoothness=float("nan"), x=None)
    sols = {}  # λ -> (score, trace fraction, x, probe solutions)

    def evaluate(lam):
        near = min(sols, key=lambda j: abs(math.log(j / lam))) if sols else None
        xs, ys = (x0, None) if near is None else (sols[near][2], sols[near][3])
        s, f, x, yy, its, ok = gcv(lam, lin, weight, blocks, rhs,
                                   extra_weights=extra_weights, cell_weights=cell_weights,
                                   x0=xs, y0=ys, probes=probes, gamma=gamma, rtol=rtol,
                                   maxiter=maxiter)
        out.iterations += its
        out.converged &= ok
        sols[lam] = (s, f, x, yy)
        return s

    out_lam, best = log_grid_search(evaluate, start, lo, hi, step)
    x_best = sols[best][2]
    # the candidates were solved to PROBE_RTOL only: the field of the chosen λ to rtol
    mg = multigrid.GridMultigrid(lin.shape, [out_lam, out_lam, *extra_weights],
                                 cell_weights=cell_weights)
    mg.update(blocks)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        x_best, info = mg.solve(rhs, x0=x_best, rtol=rtol, maxiter=maxiter)
    out.iterations += info.iterations
    out.converged &= info.converged
    for j in sorted(sols):
        out.lambdas.append(float(j))
        out.scores.append(float(sols[j][0]))
        out.traces.append(float(sols[j][1]))
    out.smoothness = float(out_lam)
    out.x = x_best
    log.info("smoothness='auto': GCV chose λ = %.3g (%d candidates)", out_lam, len(sols))
    return out
