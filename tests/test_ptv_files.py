"""File front end: csv/npz/images in, VTK out (read back)."""

import numpy as np
import pytest

import femflow as ff
from femflow.imaging.synthetic import render_particles
from femflow.ptv import synthetic as s


@pytest.fixture()
def pair():
    p1 = np.random.default_rng(0).uniform(5, 95, (250, 2))
    return p1, s.rigid_motion(p1, angle=0.02, shift=[0.4, 0.2])


def test_csv_and_npz_points(tmp_path, pair):
    p1, p2 = pair
    f1 = tmp_path / "a.csv"
    np.savetxt(f1, p1, delimiter=",", header="x,y", comments="")
    f2 = tmp_path / "b.npz"
    np.savez(f2, points=p2)
    m = ff.ptv.track_files(f1, f2, inlier_step=0.01)
    np.testing.assert_array_equal(m.target, np.arange(len(p1)))
    np.testing.assert_allclose(m.info["points1"], p1)


def test_images_are_detected_then_tracked(tmp_path):
    import imageio.v3 as iio

    rng = np.random.default_rng(1)
    g = np.arange(12, 116, 10.0)
    X, Y = np.meshgrid(g, g)
    p1 = np.c_[X.ravel(), Y.ravel()] + rng.uniform(-1, 1, (X.size, 2))
    p2 = p1 + [1.3, 0.6]
    for name, p in (("a.png", p1), ("b.png", p2)):
        im = render_particles((128, 128), p[:, 0], p[:, 1], diameter=3.0, intensity=0.9)
        iio.imwrite(tmp_path / name, (np.clip(im, 0, 1) * 65535).astype(np.uint16))
    m = ff.ptv.track_files(tmp_path / "a.png", tmp_path / "b.png", inlier_step=0.01,
                           method="mask-correlation", diameter=3.0)
    ok = m.target >= 0
    assert ok.mean() > 0.95
    np.testing.assert_allclose(m.displacement[ok], np.broadcast_to([1.3, 0.6], (ok.sum(), 2)),
                               atol=0.1)


def test_vtk_export_round_trip(tmp_path, pair):
    p1, p2 = pair
    m = ff.ptv.track(p1, p2, inlier_step=0.01)
    path = ff.ptv.save_tracks(tmp_path / "pair.vtp", p1, m, points2=p2)
    back = ff.io.load_points(path)
    n1 = len(p1)
    np.testing.assert_allclose(back.points[:n1], p1)
    np.testing.assert_allclose(back.vectors[:n1], m.displacement)
    np.testing.assert_array_equal(back.point_data["target"][:n1], m.target)
    assert back.lines.shape == (m.n_matches, 2)


def test_vtk_tracks_of_a_sequence(tmp_path):
    ps = s.jet_shear_3d(n_frames=3, n_particles=400, size=150)
    seq = ff.ptv.track_sequence(ps.frames, inlier_step=0.02)
    path = ff.ptv.save_tracks(tmp_path / "tracks.vtu", ps.frames, seq)
    back = ff.io.load_points(path)
    assert back.points.shape == (sum(len(f) for f in ps.frames), 3)
    assert back.lines is not None and len(back.lines) > 0
    tid = back.point_data["track"]
    assert tid.max() == len(seq.tracks) - 1


def test_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        ff.ptv.load_points_file(tmp_path / "missing.csv")
    bad = tmp_path / "bad.npz"
    np.savez(bad, a=np.zeros((3, 2)), b=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="points"):
        ff.ptv.load_points_file(bad)
