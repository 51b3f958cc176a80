"""The femflow command: synth -> estimate -> files read back; demo; errors."""

import json

import numpy as np
import pytest

from femflow import cli, io
from femflow.imaging.io import write_image


def test_synth_then_estimate_writes_readable_results(tmp_path, capsys):
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    truth = np.load(pair / "truth.npz")
    out = tmp_path / "out.nc"
    assert cli.main(["estimate", str(pair / "frame1.tif"), str(pair / "frame2.tif"),
                     "-o", str(out), "--max-displacement", "4", "-q"]) == 0
    flow = io.load_flow(out)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(flow.u[inner] - truth["u"][inner]).mean() < 0.05
    assert np.abs(flow.v[inner] - truth["v"][inner]).mean() < 0.05
    text = capsys.readouterr().out
    assert "horn-schunck" in text and "confidence: mean" in text
    assert "0 unreliable region(s)" in text


def test_cross_correlation_options(tmp_path):
    pair = tmp_path / "pair"
    cli.main(["synth", "--flow", "uniform", "--size", "128", "--out", str(pair)])
    out = tmp_path / "cc.npz"
    assert cli.main(["estimate", str(pair / "frame1.tif"), str(pair / "frame2.tif"),
                     "--method", "cross-correlation", "--window", "32,16", "--overlap", "16,8",
                     "--peak-fit", "parabolic", "-o", str(out)]) == 0
    flow = io.load_flow(out)
    assert abs(np.median(flow.u) - 2.3) < 0.1 and abs(np.median(flow.v) + 1.4) < 0.1


def test_demo_writes_vtu_png_and_error(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path), "--size", "96", "-q"]) == 0
    assert (tmp_path / "result.vtu").stat().st_size > 0
    assert (tmp_path / "result.png").stat().st_size > 0
    assert (tmp_path / "result_confidence.png").stat().st_size > 0  # the confidence panel
    err = json.loads((tmp_path / "demo_error.json").read_text())
    assert err["interior"]["endpoint_mean"] < 0.1
    assert "mean endpoint error" in capsys.readouterr().out


def test_errors_are_reported_not_raised(tmp_path, capsys):
    assert cli.main(["estimate", str(tmp_path / "missing1.tif"), str(tmp_path / "m2.tif")]) == 2
    assert "error" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["estimate", "a.tif", "b.tif", "--window", "x,y"])


def test_track_pair_and_sequence_from_point_files(tmp_path, capsys):
    rng = np.random.default_rng(3)
    p0 = rng.uniform(0, 100, (400, 2))
    frames = [p0 + k * np.array([1.5, -0.5]) for k in range(3)]
    paths = []
    for k, f in enumerate(frames):
        path = tmp_path / f"p{k}.csv"
        np.savetxt(path, f, delimiter=",", header="x,y", comments="")
        paths.append(str(path))
    out = tmp_path / "pair.vtp"
    assert cli.main(["track", paths[0], paths[1], "-o", str(out), "--inlier-step", "0.01"]) == 0
    assert "100.0 %" in capsys.readouterr().out and out.stat().st_size > 0
    assert cli.main(["track", *paths, "-o", str(tmp_path / "seq.vtu"),
                     "--inlier-step", "0.01"]) == 0
    assert "400 through every frame" in capsys.readouterr().out


def _pair(tmp_path):
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "48", "--out", str(pair)]) == 0
    return pair / "frame1.tif", pair / "frame2.tif"


def test_estimate_in_physical_units(tmp_path):
    f1, f2 = _pair(tmp_path)
    out = tmp_path / "phys.vtu"
    assert cli.main(["estimate", str(f1), str(f2), "-o", str(out), "--max-displacement", "4",
                     "--scale", "1e-4", "--dt", "2e-3", "--y-up", "-q"]) == 0
    import meshio

    mesh = meshio.read(out)
    flow = io.load_flow(out)  # read back in px/frame, image axes
    assert np.allclose(mesh.point_data["u"], flow.u.ravel() * 1e-4 / 2e-3)
    assert np.allclose(mesh.point_data["v"], -flow.v.ravel() * 1e-4 / 2e-3)
    assert "m/s" in out.read_text(errors="replace")[:2000]


BAD_INPUTS = [
    lambda t: ["estimate", str(t / "missing1.tif"), str(t / "m2.tif")],
    lambda t: ["estimate", str(t / "junk.tif"), str(t / "junk.tif")],
    lambda t: ["estimate", str(t / "pair/frame1.tif"), str(t / "pair/frame2.tif"),
               "--method", "no-such-method"],
    lambda t: ["estimate", str(t / "pair/frame1.tif"), str(t / "pair/frame2.tif"),
               "-o", str(t / "out.csv")],
    lambda t: ["estimate", str(t / "pair/frame1.tif"), str(t / "pair/frame2.tif"),
               "--scale", "-1", "-o", str(t / "o.nc")],
    lambda t: ["estimate", str(t / "pair/frame1.tif"), str(t / "pair/frame2.tif"),
               "--smoothness", "-3"],
    lambda t: ["track", str(t / "junk.tif"), str(t / "junk.tif")],
    lambda t: ["track", str(t / "notes.csv"), str(t / "notes.csv")],
    lambda t: ["batch", str(t / "none*.tif"), "-o", str(t / "b")],
    lambda t: ["batch", str(t / "pair/frame*.tif"), "-o", str(t / "b"), "--pairing", "pairs",
               "--workers", "0"],
]


@pytest.mark.parametrize("make", BAD_INPUTS)
def test_bad_input_is_one_line_without_traceback(tmp_path, capsys, make):
    _pair(tmp_path)
    (tmp_path / "junk.tif").write_bytes(b"\x00garbage" * 10)
    (tmp_path / "notes.csv").write_text("hello,world\nthis is not,a point set\n")
    capsys.readouterr()
    code = cli.main(make(tmp_path))
    err = capsys.readouterr().err
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("femflow: error: "), err
    assert "Traceback" not in err


def test_verbose_shows_the_traceback(tmp_path, capsys):
    (tmp_path / "junk.tif").write_bytes(b"\x00garbage" * 10)
    assert cli.main(["-v", "estimate", str(tmp_path / "junk.tif"),
                     str(tmp_path / "junk.tif")]) == 2
    assert "Traceback" in capsys.readouterr().err
    assert cli.main(["estimate", str(tmp_path / "junk.tif"), str(tmp_path / "junk.tif"),
                     "-v"]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_argument_errors_are_one_line(capsys):
    for argv in (["estimate", "a.tif"], ["estimate", "a.tif", "b.tif", "--window", "x,y"],
                 ["nonsense"], ["batch", "x*.tif"], ["synth", "--size", "big"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and err[0].startswith("femflow: error: "), err
def test_track_cli_no_predictor_flag(tmp_path):
    import numpy as _np

    from femflow import cli as _cli

    rng = _np.random.default_rng(3)
    p1 = rng.uniform(0, 100, (300, 2))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    _np.savetxt(a, p1, delimiter=",", header="x,y", comments="")
    _np.savetxt(b, p1 + [1.0, 0.5], delimiter=",", header="x,y", comments="")
    args = _cli.build_parser().parse_args(["track", str(a), str(b), "--no-predictor"])
    assert args.no_predictor is True
    assert _cli.main(["track", str(a), str(b), "--no-predictor"]) == 0


def test_cli_smoothness_auto_and_bad_values(tmp_path):
    """``--smoothness auto`` reaches Horn–Schunck's GCV choice (the λ used is in the
    file's info); a word that is neither a number nor 'auto' is refused by the parser."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    out = tmp_path / "r.npz"
    assert cli.main(["estimate", a, b, "-o", str(out), "--smoothness", "auto", "-q"]) == 0
    lam = io.load_flow(out).info["smoothness"]
    assert isinstance(lam, float) and 1e-3 <= lam <= 0.2, lam
    with pytest.raises(SystemExit):
        cli.main(["estimate", a, b, "-o", str(out), "--smoothness", "lots"])


def test_cli_warps_auto_integer_and_bad_values(tmp_path):
    """``--warps auto`` and ``--warps 2`` reach the driver (recorded in the file's info);
    zero or a word other than 'auto' is refused by the parser."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    out = tmp_path / "r.npz"
    for arg, want in (("auto", "auto"), ("2", 2)):
        assert cli.main(["estimate", a, b, "-o", str(out), "--warps", arg, "-q"]) == 0
        assert io.load_flow(out).info["warps"] == want
    for bad in ("0", "many"):
        with pytest.raises(SystemExit):
            cli.main(["estimate", a, b, "-o", str(out), "--warps", bad])


@pytest.mark.parametrize("flag, key, other", [
    ("--coarse-robust", "coarse_robust", "second-order"),
    ("--robust-data", "robust_data", "cross-correlation")])
def test_cli_robust_options(tmp_path, flag, key, other):
    """``--coarse-robust`` / ``--robust-data`` 1.5 or ``none`` reach H&S (recorded in the
    file's options); other values are refused by the parser, methods without the term
    refuse them."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    out = tmp_path / "r.npz"
    for arg, want in (("1.5", 1.5), ("none", None)):
        assert cli.main(["estimate", a, b, "-o", str(out), flag, arg, "-q"]) == 0
        assert io.load_flow(out).info["options"][key] == want
    for bad in ("0", "-1", "lots"):
        with pytest.raises(SystemExit):
            cli.main(["estimate", a, b, "-o", str(out), flag, bad])
    assert cli.main(["estimate", a, b, "-o", str(out), "--method", other,
                     flag, "1", "-q"]) != 0


def test_cli_no_repair(tmp_path):
    """``--no-repair`` reaches the methods with the local repair (recorded in the file's
    options, ``True`` without the flag); Stokes and cross-correlation refuse it."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    out = tmp_path / "r.npz"
    for method in ("horn-schunck", "second-order"):
        for flags, want in (([], True), (["--no-repair"], False)):
            assert cli.main(["estimate", a, b, "-o", str(out), "--method", method, "-q",
                             *flags]) == 0
            assert io.load_flow(out).info["options"]["repair"] is want
    for method in ("stokes", "cross-correlation"):
        assert cli.main(["estimate", a, b, "-o", str(out), "--method", method,
                         "--no-repair", "-q"]) != 0


def test_cli_integration(tmp_path):
    """``--integration`` reaches H&S (the resolved σ recorded in the file: 2 px by default,
    None for 'none'); the other methods refuse it, and the parser refuses a bad value."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    out = tmp_path / "r.npz"
    for flags, want in (([], 2.0), (["--integration", "none"], None),
                        (["--integration", "3"], 3.0)):
        assert cli.main(["estimate", a, b, "-o", str(out), "-q", *flags]) == 0
        assert io.load_flow(out).info["options"]["integration"] == want
    for method in ("second-order", "cross-correlation"):
        assert cli.main(["estimate", a, b, "-o", str(out), "--method", method,
                         "--integration", "2", "-q"]) != 0
    with pytest.raises(SystemExit):
        cli.main(["estimate", a, b, "--integration", "-1"])


def test_cli_boundary(tmp_path):
    """``--boundary`` reaches H&S, second order and Stokes with the mask (the choice
    recorded in the file); other values are refused by the parser, the method without a
    wall condition (cross-correlation) refuses the option."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    mask = np.ones((64, 64), bool)
    mask[24:40, 24:40] = False
    mpath = tmp_path / "mask.png"
    write_image(mpath, mask.astype(float))
    out = tmp_path / "r.npz"
    for arg in ("natural", "no-slip", "auto"):
        assert cli.main(["estimate", a, b, "-o", str(out), "--mask", str(mpath), "--boundary",
                         arg, "-q"]) == 0
        info = io.load_flow(out).info
        assert info["options"]["boundary"] == arg
        assert info["boundary"]["chosen"] in ("natural", "no-slip")
        if arg != "auto":
            assert info["boundary"]["chosen"] == arg
    for method in ("second-order", "stokes"):
        assert cli.main(["estimate", a, b, "-o", str(out), "--mask", str(mpath), "--method",
                         method, "--boundary", "no-slip", "-q"]) == 0
        info = io.load_flow(out).info
        assert info["options"]["boundary"] == "no-slip"
        assert info["boundary"]["chosen"] == "no-slip"
    with pytest.raises(SystemExit):
        cli.main(["estimate", a, b, "-o", str(out), "--boundary", "slip"])
    assert cli.main(["estimate", a, b, "-o", str(out), "--method", "cross-correlation",
                     "--boundary", "natural", "-q"]) != 0


def test_cli_tikhonov_steps(tmp_path):
    """``--tikhonov-steps 2`` / ``auto`` reach H&S and are recorded in the file; bad values
    are refused by the parser, methods without the option refuse it."""
    pair = tmp_path / "pair"
    assert cli.main(["synth", "--flow", "uniform", "--size", "64", "--out", str(pair)]) == 0
    a, b = str(pair / "frame1.tif"), str(pair / "frame2.tif")
    out = tmp_path / "r.nc"
    for arg, want in (("2", 2), ("auto", "auto")):
        assert cli.main(["estimate", a, b, "-o", str(out), "--tikhonov-steps", arg, "-q"]) == 0
        flow = io.load_flow(out)
        assert flow.info["options"]["tikhonov_steps"] == want
    for bad in ("0", "-1", "many"):
        with pytest.raises(SystemExit):
            cli.main(["estimate", a, b, "-o", str(out), "--tikhonov-steps", bad])
    for method, arg in (("second-order", "2"), ("stokes", "auto")):
        assert cli.main(["estimate", a, b, "-o", str(out), "--method", method,
                         "--tikhonov-steps", arg, "-q"]) != 0
