"""Fluid masks that help: the regulariser cut at the bodies, its multigrid, the driver's masks."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from skfem import BilinearForm, asm
from skfem.helpers import dot, grad

import femflow as ff
from femflow.estimators import coarse_to_fine as c2f
from femflow.estimators import horn_schunck as hs
from femflow.fem import grid, meshes, multigrid, spaces
from femflow.flows.analytic import AnalyticFlow
from femflow.imaging import synthetic as syn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
import robustness  # noqa: E402


@BilinearForm
def _weighted_laplace(u, v, w):
    """``∫ k ∇u·∇v`` with an element-wise coefficient k (1 = fluid cell, 0 = solid)."""
    return w["k"] * dot(grad(u), grad(v))


def _disc_fluid(shape, center, radius):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]].astype(float)
    return np.hypot(xx - center[0], yy - center[1]) >= radius


def _skfem_cut_stiffness(shape, cells):
    basis = spaces.scalar(meshes.image_grid(shape, kind="quad"))
    k = cells.ravel().astype(float)[:, None] * np.ones((1, basis.X.shape[1]))
    return asm(_weighted_laplace, basis, k=k)


@pytest.mark.parametrize("shape", [(9, 12), (8, 7)])
def test_cut_stiffness_equals_skfem_assembly(shape):
    fluid = _disc_fluid(shape, (0.45 * shape[1], 0.5 * shape[0]), 2.3)
    cells = hs.fluid_cells(fluid)
    assert cells is not None and 0 < cells.sum() < cells.size
    K = multigrid.cell_stiffness(cells)
    ref = _skfem_cut_stiffness(shape, cells)
    assert np.abs(K.toarray() - ref.toarray()).max() <= 1e-14
    # all cells: the uncut grid stiffness
    full = multigrid.cell_stiffness(np.ones((shape[0] - 1, shape[1] - 1)))
    assert np.abs(full.toarray() - grid.grid_stiffness(shape).toarray()).max() <= 1e-15


def test_masked_multigrid_solve_equals_assembled_skfem_system():
    """CG + V-cycle on the cut system = the masked system assembled with scikit-fem."""
    shape, c = (14, 17), 2
    lam = [5e-3, 5e-3]
    fluid = _disc_fluid(shape, (7.0, 6.5), 3.4)
    cells = hs.fluid_cells(fluid)
    rng = np.random.default_rng(11)
    n = shape[0] * shape[1]
    g = rng.normal(size=(n, c))
    m = grid.lumped_mass(shape) * (rng.random(n) < 0.7) * fluid.ravel()
    D = (g[:, :, None] * g[:, None, :]) * m[:, None, None]
    rhs = g * rng.normal(size=(n, 1)) * m[:, None]
    mg = multigrid.GridMultigrid(shape, lam, cell_weights=cells, max_coarse=4)
    assert len(mg.hierarchy.K) >= 3
    mg.update(D)
    active = mg.hierarchy.active[0]
    assert (~active).sum() > 0 and not fluid.ravel()[~active].any()
    x, info = mg.solve(rhs, rtol=1e-12, maxiter=200)
    assert info.converged
    # reference: skfem cut stiffness ⊗ diag(λ) + data blocks, restricted to the active nodes
    K = _skfem_cut_stiffness(shape, cells)
    A = (sp.kron(K, sp.diags(lam)) + sp.block_diag(list(D))).tocsr()
    keep = np.repeat(active, c)
    ref = np.zeros(c * n)
    ref[keep] = spla.spsolve(A[keep][:, keep].tocsc(), rhs.ravel()[keep])
    np.testing.assert_allclose(x.ravel()[keep], ref[keep], rtol=1e-8,
                               atol=1e-8 * np.abs(ref).max())
    # the decoupled solid nodes return their right-hand side (zero here)
    assert np.abs(x[~active]).max() <= 1e-12


def test_masked_hierarchy_is_galerkin_and_keeps_the_smoother_bound():
    shape = (13, 10)
    cells = hs.fluid_cells(_disc_fluid(shape, (4.5, 6.0), 2.6))
    hier = multigrid.masked_grid_hierarchy(cells, max_coarse=4)
    for lvl in range(len(hier.K) - 1):
        P = hier.prolongation(lvl)
        ref = (P.T @ hier.stiffness(lvl) @ P).toarray()
        assert np.abs(hier.K[lvl + 1].toarray() - ref).max() <= 1e-13
        X = np.random.default_rng(lvl).normal(size=(P.shape[0], 2))
        np.testing.assert_allclose(hier.restrict(lvl, X), P.T @ X, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(hier.prolong(lvl, X[:P.shape[1]]), P @ X[:P.shape[1]])
        Kc = hier.K[lvl + 1].toarray()
        assert np.abs(Kc.sum(axis=1)).max() <= 1e-13  # zero row sums: spectrum bound holds
        assert (Kc - np.diag(np.diag(Kc))).max() <= 1e-15


def test_vcycle_with_cut_regulariser_is_spd_and_iterations_stay_bounded():
    its = []
    for n in (32, 64, 128):
        shape = (n, n)
        fluid = _disc_fluid(shape, (0.4 * n, 0.5 * n), 0.2 * n)
        mg = multigrid.GridMultigrid(shape, [5e-3, 5e-3], cell_weights=hs.fluid_cells(fluid))
        rng = np.random.default_rng(5)
        g = rng.normal(size=(n * n, 2)) * 0.3
        m = grid.lumped_mass(shape) * (rng.random(n * n) < 0.5) * fluid.ravel()
        mg.update((g[:, :, None] * g[:, None, :]) * m[:, None, None])
        x_true = rng.normal(size=(n * n, 2)) * mg.hierarchy.active[0][:, None]
        x, info = mg.solve(mg.apply(x_true), rtol=1e-8, maxiter=200)
        assert info.converged
        its.append(info.iterations)
        if n == 32:
            B = np.column_stack([mg.preconditioner.matvec(e) for e in np.eye(2 * n * n)])
            assert np.abs(B - B.T).max() <= 1e-10 * np.abs(B).max()
            assert np.linalg.eigvalsh(0.5 * (B + B.T)).min() > 0
    assert its[-1] <= its[0] + 6, its


class _Cylinder(AnalyticFlow):
    """Potential flow past a static cylinder (slip at its wall), zero inside."""

    def __init__(self, center, radius, speed):
        self.center, self.radius, self.speed = center, radius, speed

    def velocity(self, x, y):
        z = (np.asarray(x, float) - self.center[0]) + 1j * (np.asarray(y, float) - self.center[1])
        inside = np.abs(z) < self.radius
        w = self.speed * (1.0 - self.radius**2 / np.where(inside, 1.0, z) ** 2)
        w = np.where(inside, 0.0, w)
        return w.real, -w.imag


def test_a_correct_mask_lowers_the_error_beside_a_static_textured_body():
    """Ground truth: 96² pair, flow past a static particle-textured cylinder (seed 7).

    Measured (seeds 7 / 8 / 9): mean endpoint error 0.127 / 0.125 / 0.147 px
    without the mask; with it 0.135 / 0.144 / 0.141 px when the mask only
    removed the data term (worse), 0.112 / 0.116 / 0.111 px with the cut
    regulariser and the masked pyramid; within 12 px of the body (seed 7)
    0.358 px without, 0.387 px data-only, 0.301 px now.
    """
    size = 96
    flow = _Cylinder((0.45 * size, 0.5 * size), 0.15 * size, 3.0)
    p = syn.make_pair((size, size), flow, ppp=0.05, diameter=3.0, diameter_std=0.5, noise=2.0,
                      seed=7)
    fluid = _disc_fluid(p.u.shape, flow.center, flow.radius)
    sel = fluid.copy()
    sel[:8], sel[-8:], sel[:, :8], sel[:, -8:] = False, False, False, False
    f0 = ff.estimate(p.im1, p.im2)
    fm = ff.estimate(p.im1, p.im2, mask=fluid)
    e0 = np.hypot(f0.u - p.u, f0.v - p.v)
    em = np.hypot(fm.u - p.u, fm.v - p.v)
    assert em[sel].mean() < 0.95 * e0[sel].mean(), (em[sel].mean(), e0[sel].mean())
    from scipy import ndimage
    near = sel & (ndimage.distance_transform_edt(fluid) <= 12)
    assert em[near].mean() < 0.92 * e0[near].mean(), (em[near].mean(), e0[near].mean())
    # inside the body: no NaN, the nearest fluid values (the result stays plottable/exportable)
    assert np.all(np.isfinite(fm.u)) and np.all(np.isfinite(fm.v))
    assert fm.mask is not None and not fm.mask[48, 43]


def test_fluid_cells_and_fill():
    f = np.ones((6, 7), bool)
    assert hs.fluid_cells(None) is None and hs.fluid_cells(f) is None
    f[2, 3] = False
    cells = hs.fluid_cells(f)
    assert cells.shape == (5, 6) and cells.sum() == 30 - 4
    assert hs.fluid_cells(np.zeros((6, 7), bool)) is None
    act = np.zeros((4, 5), bool)
    act[:, :2] = True
    idx = hs.nearest_fill_index(act)
    assert idx.reshape(4, 5)[1, 4] == 1 * 5 + 1 and idx.reshape(4, 5)[2, 0] == 2 * 5


def test_masked_pyramid_and_normalisation_keep_the_body_out_of_the_fluid():
    rng = np.random.default_rng(3)
    img = rng.random((64, 64))
    fluid = _disc_fluid(img.shape, (32, 32), 12)
    levels = 3
    fl = c2f._fluid_pyramid(fluid, levels)
    bright = img.copy()
    bright[~fluid] += 50.0  # a bright, static body
    a = c2f._build_pyramid(img, levels, fl)
    b = c2f._build_pyramid(bright, levels, fl)
    for lev in range(levels):
        np.testing.assert_allclose(a[lev][fl[lev]], b[lev][fl[lev]], atol=1e-12)
    na = c2f.masked_contrast(a[1], fl[1], 4.0, scale=0.3)
    nb = c2f.masked_contrast(b[1], fl[1], 4.0, scale=0.3)
    np.testing.assert_allclose(na[fl[1]], nb[fl[1]], atol=1e-12)
    # an all-fluid mask is no mask: bit-identical to the unmasked estimate
    p = syn.make_pair((48, 48), lambda x, y: (1.0 + 0 * x, 0.5 + 0 * y), ppp=0.05, seed=2)
    f0 = ff.estimate(p.im1, p.im2)
    f1 = ff.estimate(p.im1, p.im2, mask=np.ones((48, 48), bool))
    np.testing.assert_array_equal(f0.u, f1.u)


def test_bad_cell_weights():
    with pytest.raises(ValueError, match="cell_weights"):
        multigrid.GridMultigrid((8, 8), [1.0], cell_weights=np.ones((8, 8)))
    with pytest.raises(ValueError, match="non-negative"):
        multigrid.cell_stiffness(-np.ones((3, 3)))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_masks_study_small():
    """Small version of the robustness study's masks section (docs/robustness.md)."""
    rows = robustness.masks_synthetic(size=96, speeds=(3.0,), seed=9, peers=False, layers=(5.0,),
                                      streams=(5.0,))
    assert "U = 3 px (max 6 px), boundary layer δ = 5 px, divergence-free" in rows
    row = rows["U = 3 px (max 6 px), slip"]
    assert row["femflow default, fluid mask"]["epe"] < row["femflow default, no mask"]["epe"]
    # at rest on the wall: the default's choice is within 2 % of the right condition alone
    # (0.0805 against 0.0793 px; the wrong one, natural, 0.128)
    row = rows["U = 3 px (max 6 px), boundary layer δ = 5 px"]
    assert row["femflow default, fluid mask"]["epe"] <= \
        1.02 * row["fluid mask, boundary=\"no-slip\""]["epe"], row
    assert row["femflow default, fluid mask"]["epe"] < \
        0.8 * row["fluid mask, boundary=\"natural\""]["epe"], row
    # the divergence-free boundary layer (where the band confidence picked the free wall):
    # the band misfit keeps the wall at rest and the mask gains (0.122 against 0.129 px
    # without it; natural 0.186)
    row = rows["U = 3 px (max 6 px), boundary layer δ = 5 px, divergence-free"]
    assert row["femflow default, fluid mask"]["epe"] < row["femflow default, no mask"]["epe"]
    assert row["femflow default, fluid mask"]["epe"] < \
        0.8 * row["fluid mask, boundary=\"natural\""]["epe"], row
    assert "Flow past a static" in robustness.masks_markdown({"synthetic": rows})
    cue = robustness.wall_cue(size=96, cases=robustness.masks_cases(
        speeds=(3.0,), seed=9, layers=(5.0,), streams=(5.0,)), annular=(), quenot=False)
    assert [r["chosen"] for r in cue.values()] == ["natural", "no-slip", "no-slip"], cue
    for r in cue.values():
        m = r["bodies"][0]["band_misfit"]
        assert r["chosen"] == min(m, key=m.get) and r["band_misfit"] == m
    assert "| 657 |" in robustness.wall_cue_markdown(cue)
    held = robustness.masks_heldout(size=96, cases=robustness.HELDOUT_BODY_CASES[:1])
    assert set(held["slip, R = 0.10·size, U = 6"]) == set(list(robustness.MASK_METHODS)[:4])
    so = robustness.masks_synthetic(size=96, speeds=(3.0,), seed=9, peers=False, layers=(),
                                    streams=(), methods=robustness.SECOND_ORDER_MASK_METHODS)
    assert set(so["U = 3 px (max 6 px), slip"]) == set(robustness.SECOND_ORDER_MASK_METHODS)
    assert "Second order: the static cylinders" in robustness.masks_markdown(
        {"second-order synthetic": so})
    # Optical Stokes Flow (128², U = 3 px): at the slip wall the mask with its natural
    # default beats no mask and the wrong (no-slip) wall, and "auto" keeps the natural run.
    # (At 96² the cylinder's band confidences were a near tie, 0.089 / 0.088 natural /
    # no-slip, and a finer derivative filter flipped the choice; at 128² they are 0.11 /
    # 0.06 on seeds 1600-1602.)
    st = robustness.run_stokes_masks(size=128, speeds=(3.0,), quenot=())
    rows = st["stokes synthetic"]
    assert set(rows) == {"U = 3 px (max 6 px), slip",
                         "U = 3 px (max 6 px), boundary layer δ = 8 px, divergence-free"}
    assert all(set(r) == set(robustness.STOKES_MASK_METHODS) for r in rows.values())
    e = {k: v["epe"] for k, v in rows["U = 3 px (max 6 px), slip"].items()}
    natural = e["Stokes, fluid mask (natural, default)"]
    assert natural < e["Stokes, no mask"]
    assert natural < e["Stokes, fluid mask, boundary=\"no-slip\""]
    assert e["Stokes, fluid mask, boundary=\"auto\""] == natural
    assert "Optical Stokes Flow: the static cylinders" in robustness.stokes_masks_markdown(st)


WALL_METHODS = ["horn-schunck", "second-order", "div-curl", "stokes"]


@pytest.mark.parametrize("method", WALL_METHODS)
def test_no_slip_holds_the_body_at_rest_and_bad_boundary(method):
    size = 64
    flow = _Cylinder((0.45 * size, 0.5 * size), 0.15 * size, 2.0)
    p = syn.make_pair((size, size), flow, ppp=0.05, diameter=3.0, seed=4)
    fluid = _disc_fluid(p.u.shape, flow.center, flow.radius)
    f = ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary="no-slip")
    from scipy import ndimage
    deep = ndimage.binary_erosion(~fluid, iterations=3)
    assert np.abs(np.hypot(f.u, f.v)[deep]).max() < 0.05
    assert f.info["options"]["boundary"] == "no-slip"
    # the free body is not held: the flow passes through it
    g = ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary="natural")
    assert np.abs(np.hypot(g.u, g.v)[deep]).max() > 0.5
    with pytest.raises(ValueError, match="boundary"):
        ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary="slip")



@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("optimizer", ["tiled", "lbfgs", "gradient"])
def test_stokes_no_slip_in_every_optimiser(optimizer, monkeypatch):
    """Optical Stokes Flow's no-slip pull is a part of the data term that every optimiser
    minimises: the tiles of the tiled minimiser (40 px, overlap 16, so that the 64² pair
    has four) and the iterative L-BFGS and gradient methods hold the body at rest as the
    direct minimiser does (the 64² slip-cylinder pair of the test above)."""
    from scipy import ndimage

    from femflow.estimators import stokes

    monkeypatch.setattr(stokes, "TILE_SIZE", 40)
    monkeypatch.setattr(stokes, "TILE_OVERLAP", 16)
    size = 64
    flow = _Cylinder((0.45 * size, 0.5 * size), 0.15 * size, 2.0)
    p = syn.make_pair((size, size), flow, ppp=0.05, diameter=3.0, seed=4)
    fluid = _disc_fluid(p.u.shape, flow.center, flow.radius)
    deep = ndimage.binary_erosion(~fluid, iterations=3)
    speed = {}
    for wall in ("natural", "no-slip"):
        f = ff.estimate(p.im1, p.im2, method="stokes", mask=fluid, boundary=wall,
                        optimizer=optimizer)
        assert f.info["stokes"]["optimizer"] == [optimizer]
        if optimizer == "tiled":
            assert f.info["steps"][-1]["tiles"] == 4
        speed[wall] = np.hypot(f.u, f.v)[deep].max()
    # L-BFGS stops at its iteration budget here (not converged): 0.044 px with the thesis'
    # derivative filters, 0.073 with the default ones; the direct minimiser 0.007-0.009
    assert speed["no-slip"] < 0.1 and speed["natural"] > 0.5, speed


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("wall", ["natural", "no-slip"])
def test_auto_boundary_picks_the_wall_the_flow_has(wall, method="horn-schunck"):
    """Ground truth: 96² pairs past a static textured cylinder, slip or with a 5-px boundary
    layer (seed 12).  ``boundary="auto"`` keeps the condition the flow has, its result is
    the one that condition gives alone (bit for bit: the coarse levels are shared), and it
    is the more accurate of the two."""
    size = 96
    centre, radius = (0.45 * size, 0.5 * size), 0.15 * size
    flow = (_Cylinder(centre, radius, 3.0) if wall == "natural"
            else robustness.CylinderBoundaryLayer(centre, radius, 3.0, delta=5.0))
    p = syn.make_pair((size, size), flow, ppp=0.05, diameter=3.0, diameter_std=0.5, noise=2.0,
                      seed=12)
    fluid = _disc_fluid(p.u.shape, centre, radius)
    sel = fluid.copy()
    sel[:8], sel[-8:], sel[:, :8], sel[:, -8:] = False, False, False, False
    fa = ff.estimate(p.im1, p.im2, method=method, mask=fluid)
    rec = fa.info["boundary"]
    assert fa.info["options"]["boundary"] == "auto" and rec["chosen"] == wall, rec
    assert rec["band_px"] == hs.BOUNDARY_BAND
    assert set(rec["band_misfit"]) == set(hs.BOUNDARIES[1:])
    other = "no-slip" if wall == "natural" else "natural"
    fw = ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary=wall)
    fo = ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary=other)
    assert np.array_equal(fa.u, fw.u) and np.array_equal(fa.v, fw.v)
    assert fa.info["levels"] == fw.info["levels"] and fa.info["iterations"] == fw.info["iterations"]
    ew, eo = (np.hypot(f.u - p.u, f.v - p.v)[sel].mean() for f in (fw, fo))
    assert ew < eo, (ew, eo)
    # without bodies there is nothing to decide: the natural run, recorded as such
    f = ff.estimate(p.im1, p.im2, method=method)
    assert f.info["boundary"] == {"chosen": "natural", "band_misfit": None}


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("method", ["second-order", "div-curl"])
def test_wall_conditions_of_second_order_and_div_curl(method):
    """Second order and div-curl: for second order ``"no-slip"`` is the better condition
    at a static wall with a resolved, divergence-free boundary layer (96², δ = 5 px, seed
    12) and the worse one at a slip wall (div-curl gains from it only on larger pairs,
    256²: docs/robustness.md); ``"auto"`` (second order's default; div-curl's is the
    natural wall) returns, bit for bit, the run of the condition it records, and for
    second order it is the right one on both pairs."""
    size = 96
    centre, radius = (0.45 * size, 0.5 * size), 0.15 * size
    fluid = _disc_fluid((size, size), centre, radius)
    sel = fluid & robustness.interior((size, size))
    err = {}
    for wall, flow in (("no-slip", robustness.CylinderStreamLayer(centre, radius, 3.0,
                                                                   delta=5.0)),
                       ("natural", _Cylinder(centre, radius, 3.0))):
        p = syn.make_pair((size, size), flow, ppp=0.05, diameter=3.0, diameter_std=0.5,
                          noise=2.0, seed=12)
        runs = {b: ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary=b)
                for b in ("natural", "no-slip")}
        err[wall] = {b: np.hypot(f.u - p.u, f.v - p.v)[sel].mean() for b, f in runs.items()}
        other = "natural" if wall == "no-slip" else "no-slip"
        if method == "second-order" or wall == "natural":
            assert err[wall][wall] < err[wall][other], err
        auto = ff.estimate(p.im1, p.im2, method=method, mask=fluid, boundary="auto")
        rec = auto.info["boundary"]
        assert rec["chosen"] in ("natural", "no-slip") and len(rec["bodies"]) == 1
        assert np.array_equal(auto.u, runs[rec["chosen"]].u)
        dflt = ff.estimate(p.im1, p.im2, method=method, mask=fluid)
        if method == "second-order":
            assert rec["chosen"] == wall, (wall, rec)
            assert np.array_equal(dflt.u, auto.u) and dflt.info["boundary"] == rec
        else:
            assert np.array_equal(dflt.u, runs["natural"].u)
            assert dflt.info["boundary"] == {"chosen": "natural", "band_misfit": None}


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_auto_boundary_chooses_per_body():
    """Ground truth: the annular gap of the Stokes study at 133² (seed 3): the inner cylinder
    turns with the fluid, the outer wall (four corner bodies at this size) is at rest.
    ``boundary="auto"`` keeps the free wall at the turning body and holds the others at rest,
    which beats either condition for all bodies (measured 0.262 / 0.344 / 0.712 px)."""
    import stokes_analytic

    pair, _, _, gap = stokes_analytic.annular_case(0.3, seed=3)
    sel = gap & (np.hypot(*np.gradient(gap.astype(float))) == 0)
    f = ff.estimate(pair.im1, pair.im2, mask=gap)
    rec = f.info["boundary"]
    assert rec["chosen"] == "per body", rec
    inner = max(rec["bodies"], key=lambda b: b["pixels"])  # the disc is the largest body
    assert inner["chosen"] == "natural"
    assert all(b["chosen"] == "no-slip" for b in rec["bodies"] if b is not inner)
    err = {b: np.hypot(g.u - pair.u, g.v - pair.v)[sel].mean()
           for b, g in (("auto", f),
                        *((w, ff.estimate(pair.im1, pair.im2, mask=gap, boundary=w))
                          for w in ("natural", "no-slip")))}
    assert err["auto"] < err["natural"] < err["no-slip"], err


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_auto_boundary_with_many_small_bodies():
    """A mask of 36 specks (3 × 3 px): one record per body, a valid field, and the choice is
    one of the three outcomes."""
    p = syn.make_pair((72, 72), ff.flows.Uniform(1.5, 0.5), ppp=0.05, diameter=3.0, seed=8)
    fluid = np.ones((72, 72), dtype=bool)
    for r in range(6, 72, 11):
        for c in range(6, 72, 11):
            fluid[r:r + 3, c:c + 3] = False
    f = ff.estimate(p.im1, p.im2, mask=fluid)
    rec = f.info["boundary"]
    assert len(rec["bodies"]) == 36 and sum(b["pixels"] for b in rec["bodies"]) == 36 * 9
    assert rec["chosen"] in ("natural", "no-slip", "per body")
    assert np.all(np.isfinite(f.u)) and np.all(np.isfinite(f.v))


def test_auto_boundary_progress_runs_on_over_the_extra_finest_level():
    size = 64
    flow = _Cylinder((0.45 * size, 0.5 * size), 0.15 * size, 2.0)
    p = syn.make_pair((size, size), flow, ppp=0.05, diameter=3.0, seed=4)
    fluid = _disc_fluid(p.u.shape, flow.center, flow.radius)
    calls = []
    hs.estimate(p.im1, p.im2, mask=fluid, progress=lambda d, t: calls.append((d, t)))
    done, total = np.array(calls).T
    assert np.all(np.diff(done) > 0) and np.all(np.diff(total) >= 0), calls
    assert done[-1] == total[-1] and total[-1] > total[0], calls
