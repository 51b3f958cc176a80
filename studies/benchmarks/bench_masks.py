"""Cost of the masked Horn–Schunck solve: cut geometric multigrid vs the shared AMG, same run.

With a fluid mask the H&S regulariser is cut at the bodies (docs/robustness.md,
"Masks"), so the stiffness is no longer the constant pixel-grid stencil the
geometric multigrid of :mod:`femflow.fem.multigrid` was built for.  Two ways
to solve one linearisation of the cut system (Q1 cut stiffness ⊗ diag(λ, λ)
plus pointwise data blocks on the fluid), timed side by side on the Quénot
two-cylinder geometry (800 × 400, 19.6 % solid) and a synthetic 512² grid with
a disc:

* ``GridMultigrid(cell_weights=...)``: Galerkin hierarchy of the cut stiffness
  (built once per pyramid level), then per linearisation only the data blocks
  are summed down and CG runs with the V-cycle;
* the shared smoothed-aggregation AMG (:func:`femflow.fem.solvers.amg`) on the
  assembled matrix: its hierarchy depends on the data blocks, so it is set up
  again at every linearisation.

The uncut geometric multigrid on the same blocks is the reference.  Ratios of
the per-linearisation cost are reported (the machine is shared: never
absolute times alone).  ``python studies/benchmarks/bench_masks.py`` prints
the markdown table.
"""

from __future__ import annotations

import time

import numpy as np

from femflow.estimators import horn_schunck as hs
from femflow.fem import grid, multigrid, solvers


def _problem(fluid: np.ndarray, seed: int):
    shape = fluid.shape
    n = shape[0] * shape[1]
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(n, 2)) * 0.05
    m = grid.lumped_mass(shape) * fluid.ravel()
    blocks = (g[:, :, None] * g[:, None, :]) * m[:, None, None]
    rhs = g * rng.normal(size=(n, 1)) * m[:, None]
    return blocks, rhs


def _time(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def measure(fluid: np.ndarray, *, rtol: float = 1e-3, repeat: int = 2, seed: int = 0) -> dict:
    """Per-linearisation cost of cut GMG, uncut GMG and AMG on one mask."""
    shape = fluid.shape
    lam = [hs.DEFAULT_SMOOTHNESS] * 2
    blocks, rhs = _problem(fluid, seed)
    cells = hs.fluid_cells(fluid)
    t_hier, mg = _time(lambda: multigrid.GridMultigrid(shape, lam, cell_weights=cells), repeat)
    t_hier0, mg0 = _time(lambda: multigrid.GridMultigrid(shape, lam), repeat)

    def gmg(m):
        m.update(blocks)
        return m.solve(rhs, rtol=rtol)[1]

    t_cut, info = _time(lambda: gmg(mg), repeat)
    t_uncut, info0 = _time(lambda: gmg(mg0), repeat)
    A = mg.to_sparse()

    def amg():
        M = solvers.amg(A, block_size=2)
        return solvers.solve_spd(A, rhs.ravel(), M=M, rtol=rtol)[1]

    t_amg, infa = _time(amg, repeat)
    return dict(shape=shape, solid=float(1 - fluid.mean()), hierarchy_cut=t_hier,
                hierarchy_uncut=t_hier0, cut=t_cut, uncut=t_uncut, amg=t_amg,
                its_cut=info.iterations, its_uncut=info0.iterations, its_amg=infa.iterations)


def run(*, repeat: int = 2) -> dict:
    from femflow import datasets

    cases = {}
    if datasets.data_root(required=False) is not None:
        cases["Quénot cylinders 800×400"] = datasets.quenot_cylinders("perfect").mask
    yy, xx = np.mgrid[0:512, 0:512]
    cases["disc in 512²"] = np.hypot(xx - 230, yy - 256) >= 77
    return {k: measure(m, repeat=repeat) for k, m in cases.items()}


def to_markdown(res: dict) -> str:
    out = ["| grid | solid | cut GMG / uncut GMG | AMG (setup + solve) / cut GMG | CG iterations "
           "cut / uncut / AMG | cut hierarchy (once per level) / one cut solve |",
           "|---|---|---|---|---|---|"]
    for k, r in res.items():
        out.append(f"| {k} | {100 * r['solid']:.1f} % | {r['cut'] / r['uncut']:.2f} | "
                   f"{r['amg'] / r['cut']:.1f} | {r['its_cut']} / {r['its_uncut']} / "
                   f"{r['its_amg']} | {r['hierarchy_cut'] / r['cut']:.2f} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(to_markdown(run()))
