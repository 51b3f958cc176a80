"""Tests of femflow.estimators.vorticity: the Taylor–Hood saddle point (thesis 5.36/5.39)
and the vorticity-transport sequence estimator (§5.4, METHODS.md §6)."""

from __future__ import annotations

import numpy as np
import pytest

import femflow as ff
from femflow.estimators import vorticity as VT
from femflow.flows import turbulence as T

BORDER = 6


def _epe(flow, u, v):
    sl = (slice(BORDER, -BORDER),) * 2
    return float(np.mean(np.hypot(flow.u - u, flow.v - v)[sl]))


@pytest.fixture(scope="module")
def seq64():
    return T.turbulent_sequence(7, n=64, seed=11)


def test_taylor_hood_grid_layout():
    th = VT.taylor_hood_grid((8, 6))              # even sizes are padded to odd ones
    assert th.shape == (9, 7)
    assert th.n1 == 5 * 4 and th.nu == 2 * 9 * 7
    rng = np.random.default_rng(0)
    u, v = rng.standard_normal((2, 9, 7))
    uu, vv = th.velocity_fields(th.velocity_dofs(u, v))
    np.testing.assert_array_equal(uu, u)
    np.testing.assert_array_equal(vv, v)
    # Q1 interpolation to the pixels is exact for a bilinear field, and the curl matrix
    # of the solid-body rotation (−y, x) is ∫ 2 q̃
    yy, xx = np.mgrid[0:9, 0:7].astype(float)
    lin = 1.0 + 0.5 * xx - 0.25 * yy + 0.1 * xx * yy
    np.testing.assert_allclose(th.q1_to_pixels(th.q1_from_pixels(lin)), lin, atol=1e-12)
    x = th.velocity_dofs(-yy, xx)
    m = np.asarray(th.M.sum(axis=1)).ravel()
    np.testing.assert_allclose(th.Bc @ x, 2.0 * m, atol=1e-12)
    np.testing.assert_allclose(th.Bd @ x, 0.0, atol=1e-12)


def test_pair_constraints_and_prior_ground_truth(seq64):
    k = 1
    im1, im2 = seq64.frames[k], seq64.frames[k + 1]
    hs = _epe(ff.estimate(im1, im2), seq64.u[k], seq64.v[k])
    f0, mid = VT.estimate_pair(im1, im2)                            # ω_T = 0
    ft, _ = VT.estimate_pair(im1, im2, omega_pred=seq64.vorticity[k])  # exact prior
    e0, et = _epe(f0, seq64.u[k], seq64.v[k]), _epe(ft, seq64.u[k], seq64.v[k])
    # measured (64², seed 11): H&S 0.63, ω_T = 0: 0.49, exact ω_T: 0.33 px
    assert e0 < 0.9 * hs
    assert et < 0.75 * hs
    fine = [s for s in ft.info["steps"] if s["level"] == 0]
    assert all(s["converged"] for s in fine)
    w_rms = np.sqrt(np.mean(seq64.vorticity[k] ** 2))
    assert max(s["divergence_rms"] for s in fine) < 1e-5 * w_rms        # ∇·u = 0 (weakly)
    assert max(s["curl_constraint_rms"] for s in fine) < 1e-5 * w_rms   # ∇×u = ω (weakly)
    assert all(s["padded"] for s in fine)                               # 64 -> 65 px
    for key in ("vorticity", "vorticity_predicted"):
        assert ft.fields[key].shape == (64, 64)
    assert mid["u"].shape == (64, 64)
    # the prior pulls the estimated vorticity to the truth
    err = [np.sqrt(np.mean((f.fields["vorticity"] - seq64.vorticity[k])[6:-6, 6:-6] ** 2))
           for f in (f0, ft)]
    assert err[1] < 0.8 * err[0]


def test_relaxed_divergence_model(seq64):
    k = 1
    f, _ = VT.estimate_pair(seq64.frames[k], seq64.frames[k + 1], divergence="relaxed",
                            omega_pred=seq64.vorticity[k])
    fine = [s for s in f.info["steps"] if s["level"] == 0]
    assert fine[-1]["divergence_rms"] > 1e-4     # no longer a constraint, only a penalty
    hs = _epe(ff.estimate(seq64.frames[k], seq64.frames[k + 1]), seq64.u[k], seq64.v[k])
    assert _epe(f, seq64.u[k], seq64.v[k]) < 0.85 * hs


def test_prior_on_two_levels(seq64):
    # the prior is reduced to the coarser level (vorticity is scale-free)
    k = 1
    f, _ = VT.estimate_pair(seq64.frames[k], seq64.frames[k + 1], vorticity_levels=2,
                            omega_pred=seq64.vorticity[k])
    assert {s["level"] for s in f.info["steps"] if "divergence_rms" in s} == {0, 1}
    hs = _epe(ff.estimate(seq64.frames[k], seq64.frames[k + 1]), seq64.u[k], seq64.v[k])
    assert _epe(f, seq64.u[k], seq64.v[k]) < 0.75 * hs


def test_online_sequence_error_falls_below_horn_schunck(seq64):
    # the must-show in small: a sequence of 64² turbulence; means over pairs 3–5
    hs = [_epe(f, seq64.u[k], seq64.v[k])
          for k, f in enumerate(ff.estimate_sequence(seq64.frames, method="horn-schunck"))]
    flows = list(ff.estimate_sequence(seq64.frames, method="vorticity-transport"))
    vt = [_epe(f, seq64.u[k], seq64.v[k]) for k, f in enumerate(flows)]
    assert len(flows) == 6
    assert np.mean(vt[3:6]) <= 0.8 * np.mean(hs[3:6]), (vt, hs)
    assert vt[-1] < vt[0]                       # memory: the error falls over the frames
    assert [f.info["frame"] for f in flows] == list(range(6))
    assert all(f.info["method"] == "vorticity-transport" for f in flows)
    # the prior of pair k is the transported vorticity of pair k−1: close to the estimate
    w = [np.sqrt(np.mean(f.fields["vorticity_predicted"] ** 2)) for f in flows]
    assert min(w) > 0.3 * np.sqrt(np.mean(seq64.vorticity[0] ** 2))


def _particles(n, seed, shift=(0.0, 0.0), size=32):
    from femflow.imaging.synthetic import render_particles

    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-4, size + 4, (2, n))
    return render_particles((size, size), x + shift[0], y + shift[1], diameter=2.5)


def test_online_mode_reads_lazily():
    # receding horizon: the first flow is yielded after reading only two frames
    read = []

    def frames():
        for k in range(4):
            read.append(k)
            yield _particles(150, 0, shift=(0.4 * k, 0.2 * k))

    gen = ff.estimate_sequence(frames(), method="vorticity-transport", initial="zero")
    first = next(gen)
    assert read == [0, 1]
    np.testing.assert_allclose(first.fields["vorticity_predicted"], 0.0)
    rest = list(gen)
    assert read == [0, 1, 2, 3] and len(rest) == 2
    for f in [first, *rest]:     # rigid translation (0.4, 0.2) px/frame
        assert abs(np.median(f.u) - 0.4) < 0.05 and abs(np.median(f.v) - 0.2) < 0.05


def test_frames_as_file_paths(tmp_path):
    from femflow.imaging import write_image

    paths = []
    for k in range(3):
        p = tmp_path / f"f{k}.png"
        write_image(p, np.clip(_particles(150, 1, shift=(0.3 * k, 0.0)), 0, 1), bits=16)
        paths.append(str(p))
    flows = list(ff.estimate_sequence(iter(paths), method="vorticity-transport",
                                      mode="smoothing"))
    assert [f.info["mode"] for f in flows] == ["smoothing"] * 2
    assert all(abs(np.median(f.u) - 0.3) < 0.05 for f in flows)


def test_sequence_errors_name_the_frame():
    a = _particles(100, 2)
    with pytest.raises(ValueError, match="at least 2 frames, got 1"):
        list(ff.estimate_sequence([a], method="vorticity-transport"))
    with pytest.raises(ValueError, match="at least 2 frames, got 0"):
        list(ff.estimate_sequence([], method="vorticity-transport"))
    with pytest.raises(ValueError, match="frame 1 has shape"):
        list(ff.estimate_sequence([a, a[:-2]], method="vorticity-transport"))
    bad = a.copy()
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="frame 1 contains 1 NaN"):
        list(ff.estimate_sequence([a, bad], method="vorticity-transport"))
    with pytest.raises(ValueError, match="frame 0"):
        list(ff.estimate_sequence([np.zeros((32, 32)), a], method="vorticity-transport"))
    with pytest.raises(ValueError, match="mode"):
        list(ff.estimate_sequence([a, a], method="vorticity-transport", mode="batch"))
    with pytest.raises(ValueError, match="initial"):
        list(ff.estimate_sequence([a, a], method="vorticity-transport", initial="cc"))
    with pytest.raises(ValueError, match="divergence"):
        VT.estimate_pair(a, a, divergence="weak")
    with pytest.raises(ValueError, match="omega_pred has shape"):
        VT.estimate_pair(a, a, omega_pred=np.zeros((5, 5)))
    with pytest.raises(ValueError, match="inner"):
        VT.estimate_pair(a, a, inner="cholmod")


def test_cli_estimate_sequence_writes_pairs_and_xdmf_series(tmp_path, capsys):
    import meshio

    from femflow.cli import main
    from femflow.imaging import write_image

    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(3):
        write_image(frames / f"img{k:02d}.tif",
                    np.clip(_particles(150, 4, shift=(0.25 * k, -0.3 * k)), 0, 1), bits=16)
    out = tmp_path / "out"
    rc = main(["estimate-sequence", str(frames / "*.tif"), "-o", str(out), "-q"])
    assert rc == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.glob("*.npz")) == ["img00.npz", "img01.npz"]
    f = ff.io.load_flow(out / "img01.npz")
    assert abs(np.median(f.u) - 0.25) < 0.05 and abs(np.median(f.v) + 0.3) < 0.05
    assert "vorticity_predicted" in f.fields
    with meshio.xdmf.TimeSeriesReader(out / "sequence.xdmf") as r:
        r.read_points_cells()
        assert r.num_steps == 2
        t, pd, _ = r.read_data(1)
        assert t == 1.0 and "vorticity" in pd and "u" in pd
        np.testing.assert_allclose(pd["u"], f.u.ravel())
    assert main(["estimate-sequence", str(frames / "nothing*.tif"), "-o", str(out)]) == 2


def test_amg_inner_solves_match_the_factorisation():
    a, b = _particles(80, 5, size=24), _particles(80, 5, shift=(0.5, -0.25), size=24)
    kw = dict(levels=1, scale_space=1, rtol=1e-6)
    fd, _ = VT.estimate_pair(a, b, inner="direct", **kw)
    fa, _ = VT.estimate_pair(a, b, inner="amg", **kw)
    scale = np.abs(fd.u).max()
    assert np.abs(fa.u - fd.u).max() < 1e-4 * scale and np.abs(fa.v - fd.v).max() < 1e-4 * scale
    assert fa.info["steps"][-1]["inner_iterations"] > 0
