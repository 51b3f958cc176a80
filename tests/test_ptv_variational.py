"""Variational PTV (thesis §4.2): exact rigid motions, ground-truth yields, properties, errors."""

import warnings

import numpy as np
import pytest

import femflow as ff
from femflow.ptv import synthetic as s
from femflow.ptv.variational import _grid_interpolation, _grid_operators, _stiffness


def _uniform(n=400, d=2, seed=0, extent=100.0):
    return np.random.default_rng(seed).uniform(0, extent, (n, d))


def test_rigid_translation_recovered_exactly():
    p1 = _uniform()
    shift = np.array([1.2, -0.8])               # ≈ 0.5 mean particle spacings
    m = ff.ptv.track(p1, p1 + shift)
    np.testing.assert_array_equal(m.target, np.arange(len(p1)))   # yield 100 %
    np.testing.assert_allclose(m.displacement, np.broadcast_to(shift, p1.shape), atol=1e-12)
    assert m.inlier.all() and m.info["converged"]


def test_large_translation_needs_and_uses_an_initial_guess():
    p1 = _uniform(seed=1)
    shift = np.array([9.0, -6.0])               # several spacings everywhere
    m = ff.ptv.track(p1, p1 + shift, initial_displacement=[7.5, -5.0])
    np.testing.assert_array_equal(m.target, np.arange(len(p1)))


@pytest.mark.parametrize("d", [2, 3])
def test_rotation_recovered_exactly(d):
    p1 = _uniform(n=300, d=d, seed=2)
    p2 = s.rigid_motion(p1, angle=0.04)       # up to ≈ 2.8 px at the corners
    m = ff.ptv.track(p1, p2, inlier_step=0.003)
    np.testing.assert_array_equal(m.target, np.arange(len(p1)))
    np.testing.assert_allclose(m.displacement, p2 - p1, atol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_smoothness_matrix_is_the_p1_dirichlet_energy(d):
    # constants cost nothing; a linear field costs exactly |grad|^2 * |hull| (P1 is exact)
    p = _uniform(n=300, d=d, seed=3) / 100.0
    K, lumped = _stiffness(p, "p")
    np.testing.assert_allclose(K @ np.ones(len(p)), 0.0, atol=1e-12)
    g = np.array([0.3, -0.7, 0.2][:d])
    lin = p @ g + 0.1
    np.testing.assert_allclose(lin @ K @ lin, g @ g * lumped.sum(), rtol=1e-10)


@pytest.mark.parametrize("d", [2, 3])
def test_grid_stiffness_is_the_q1_assembly(d):
    # the Kronecker-sum stiffness equals scikit-fem's Q1 assembly of the Laplace form on the
    # same tensor mesh (node order mapped), and its lumped mass sums to the box volume
    from skfem import Basis, ElementHex1, ElementQuad1, MeshHex, MeshQuad

    from femflow.fem import forms

    shape, h = (4, 3, 5)[:d], 0.3
    axes = [h * np.arange(n) for n in shape]
    mesh = (MeshQuad if d == 2 else MeshHex).init_tensor(*axes)
    basis = Basis(mesh, ElementQuad1() if d == 2 else ElementHex1())
    K_ref = forms.laplace.assemble(basis).toarray()
    order = np.ravel_multi_index(tuple(np.rint(mesh.p / h).astype(int)), shape)
    K, lumped = _grid_operators(np.zeros(d), shape, h)
    K = K.toarray()[np.ix_(order, order)]
    np.testing.assert_allclose(K, K_ref, atol=1e-12)
    assert lumped.sum() == pytest.approx(np.prod([h * (n - 1) for n in shape]))


@pytest.mark.parametrize("d", [2, 3])
def test_grid_interpolation_is_exact_for_linear_fields(d):
    rng = np.random.default_rng(8)
    shape, h, lo = (6, 5, 4)[:d], 0.25, np.full(d, -0.1)
    pts = lo + rng.uniform(0, 1, (200, d)) * h * (np.array(shape) - 1)
    nodes = lo + h * np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"),
                              -1).reshape(-1, d)
    g = np.array([0.3, -0.7, 0.2][:d])
    P = _grid_interpolation(pts, lo, shape, h)
    np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(P @ (nodes @ g + 0.1), pts @ g + 0.1, atol=1e-12)


@pytest.mark.parametrize("d", [2, 3])
def test_grid_and_delaunay_discretisations_both_track_a_rotation(d):
    p1 = _uniform(n=600, d=d, seed=9)
    p2 = s.rigid_motion(p1, angle=0.04)
    for mesh in ("grid", "delaunay"):
        m = ff.ptv.track(p1, p2, mesh=mesh)
        assert m.info["options"]["mesh"] == mesh
        np.testing.assert_array_equal(m.target, np.arange(len(p1)))
    # the grid field itself is close to the motion (2 spacings, Q1)
    m = ff.ptv.track(p1, p2)
    err = np.linalg.norm(m.info["field"] - (p2 - p1), axis=1)
    assert np.median(err) < 0.05 * ff.ptv.predictor.mean_spacing(p1)
    assert m.info["grid"]["nodes"] < len(p1)


def test_grid_matches_delaunay_on_the_3d_jet_with_losses():
    ps = s.jet_shear_3d(n_frames=3, seed=2)
    rng = np.random.default_rng(3)
    a, ia = s.remove_random(ps.frames[0], ps.ids[0], 0.10, rng=rng)
    b, ib = s.remove_random(ps.frames[2], ps.ids[2], 0.10, rng=rng)   # 0 -> 2: 0.7 spacings
    truth = s.true_targets(ia, ib)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        grid = ff.ptv.scores(ff.ptv.track(a, b).target, truth)
        dela = ff.ptv.scores(ff.ptv.track(a, b, mesh="delaunay").target, truth)
    # measured: grid 99.96 / 99.81, Delaunay 99.96 / 99.85, nearest neighbour 85.7 / 75.7
    assert grid["yield"] >= 0.99 and grid["reliability"] >= 0.99
    assert grid["yield"] >= dela["yield"] - 0.003


def test_grid_solve_with_the_shared_amg_preconditioner_agrees():
    p1 = _uniform(n=800, d=3, seed=12)
    p2 = s.rigid_motion(p1, angle=0.03)
    jac = ff.ptv.track(p1, p2)
    amg = ff.ptv.track(p1, p2, preconditioner="amg")
    np.testing.assert_array_equal(amg.target, np.arange(len(p1)))
    np.testing.assert_array_equal(amg.target, jac.target)
    assert amg.info["amg_builds"] >= 1


def test_grid_of_a_nearly_flat_set_stays_small():
    # a 3-D set 1e-7 thick has a tiny mean spacing s but a large extent: the grid of 2 s
    # would need ~10^9 nodes; it is coarsened to at most about one node per particle
    p1 = _uniform(n=2000, d=3, seed=11)
    p1[:, 2] *= 1e-7
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m = ff.ptv.track(p1, p1 + [0.5, 0.2, 0.0])
    assert m.info["grid"]["nodes"] <= len(p1) + 64


def test_mesh_options_are_checked():
    p = _uniform(n=50)
    with pytest.raises(ValueError, match="mesh must be"):
        ff.ptv.track(p, p, mesh="voronoi")
    with pytest.raises(ValueError, match="grid_spacing"):
        ff.ptv.track(p, p, grid_spacing=0.0)


def test_jet_shear_3d_with_10_percent_removal_yield_reliability_above_99():
    ps = s.jet_shear_3d(n_frames=2)
    rng = np.random.default_rng(1)
    a, ia = s.remove_random(ps.frames[0], ps.ids[0], 0.10, rng=rng)
    b, ib = s.remove_random(ps.frames[1], ps.ids[1], 0.10, rng=rng)
    truth = s.true_targets(ia, ib)
    m = ff.ptv.track(a, b, inlier_step=0.005)     # 5x the thesis step to fit the test budget
    sc = ff.ptv.scores(m.target, truth)
    assert sc["yield"] >= 0.99 and sc["reliability"] >= 0.99
    # a missing partner is reported as no match, not guessed
    lost = truth < 0
    assert np.mean(m.target[lost] < 0) > 0.95


def test_jet_2d_beats_nearest_neighbour_and_trackpy():
    ps = s.impinging_jet_2d(n_frames=2)
    p1, p2, truth = ps.pair(0, 1)
    m = ff.ptv.track(p1, p2, inlier_step=0.005)
    var = ff.ptv.scores(m.target, truth)
    nn = ff.ptv.scores(ff.ptv.nearest_neighbour(p1, p2).target, truth)
    tp = ff.ptv.scores(ff.ptv.trackpy_link(p1, p2, search_range=11.0).target, truth)
    assert var["yield"] >= 0.96 and var["reliability"] >= 0.96
    for other in (nn, tp):
        assert var["yield"] > other["yield"] and var["reliability"] > other["reliability"]


def test_energy_history_callback_and_info():
    p1 = _uniform(n=200, seed=4)
    p2 = s.rigid_motion(p1, angle=0.02) + 0.3
    seen = []
    m = ff.ptv.track(p1, p2, inlier_step=0.01, callback=lambda k, st: seen.append(k))
    assert len(m.energy) == m.info["iterations"] == len(seen)
    assert m.energy[-1] <= m.energy[0]
    assert m.info["converged"] and not m.info["warnings"]
    assert m.info["field"].shape == p1.shape
    assert np.all(np.isfinite(m.info["field"]))


def test_callback_and_results_are_in_the_callers_particle_order():
    # the grid path works internally in a spatial order; nothing of it may leak out
    rng = np.random.default_rng(14)
    p1 = rng.uniform(0, 100, (3000, 3))
    perm = rng.permutation(len(p1))
    p2 = s.rigid_motion(p1, angle=0.01)[perm]          # frame 2 shuffled
    truth = np.argsort(perm)
    last = []
    m = ff.ptv.track(p1, p2, callback=lambda k, st: last.append(st[0]))
    np.testing.assert_array_equal(m.target, truth)
    np.testing.assert_allclose(m.displacement, p2[truth] - p1, atol=1e-9)
    st = last[-1]
    np.testing.assert_array_equal(np.where(st["inlier"], st["nearest"], truth), truth)
    np.testing.assert_allclose(st["field"] * m.info["scale"], m.info["field"], atol=1e-12)


def test_no_match_possible_is_reported_not_guessed():
    p1 = _uniform(n=50, seed=5)
    p2 = _uniform(n=50, seed=6) + 1000.0
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m = ff.ptv.track(p1, p2, inlier_step=0.05)
    assert (m.target == -1).all() and not m.inlier.any()
    assert any("no match possible" in str(x.message) for x in w)


def test_bad_input_gives_clear_errors():
    p = _uniform(n=20)
    with pytest.raises(ValueError, match="at least 3"):
        ff.ptv.track(p[:2], p)
    with pytest.raises(ValueError, match="duplicate"):
        ff.ptv.track(np.vstack([p, p[:1]]), p)
    line = np.c_[np.arange(10.0), 2 * np.arange(10.0)]
    with pytest.raises(ValueError, match="collinear"):
        ff.ptv.track(line, line + 0.1)
    plane = np.c_[_uniform(n=20, seed=7), np.zeros(20)]
    with pytest.raises(ValueError, match="coplanar"):
        ff.ptv.track(plane, plane + 0.1)
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ff.ptv.track(bad, p)
    with pytest.raises(ValueError, match="dimension"):
        ff.ptv.track(p, np.c_[p, p[:, :1]])
    with pytest.raises(ValueError, match="shape"):
        ff.ptv.track(p[:, :1], p)
    with pytest.raises(ValueError, match="alpha"):
        ff.ptv.track(p, p, alpha=1.5)
    with pytest.raises(ValueError, match="initial_displacement"):
        ff.ptv.track(p, p, initial_displacement=np.zeros((3, 2)))
    with pytest.raises(TypeError):
        ff.ptv.track("a.csv", p)
