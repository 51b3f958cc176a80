"""The femflow command: synth -> estimate -> files read back; demo; errors."""

import json

import numpy as np
import pytest

from femflow import cli, io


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
    assert "horn-schunck" in capsys.readouterr().out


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
