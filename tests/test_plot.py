"""Figures: files written, sizes, not blank, and image orientation (row 0 at top, v>0 down)."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

import femflow as ff
from femflow import plot


def _read_png(path):
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))


def _uniform(shape, u, v):
    return ff.Flow(np.full(shape, float(u)), np.full(shape, float(v)))


def _arrow_pixels(fig, ax):
    """Rendered RGBA of a figure and the dark pixels inside the axes (the arrows only)."""
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    dark = rgba[..., :3].max(axis=-1) < 60
    bb = ax.get_window_extent()  # display coords, y up
    h_img = rgba.shape[0]
    inside = np.zeros_like(dark)
    inside[int(h_img - bb.y1) + 4:int(h_img - bb.y0) - 4, int(bb.x0) + 4:int(bb.x1) - 4] = True
    return rgba, dark & inside


# --------------------------------------------------------------------------- matplotlib
@pytest.mark.parametrize("uv, expect", [((2.0, 0.0), "right"), ((0.0, 2.0), "down"),
                                        ((0.0, -2.0), "up"), ((-2.0, 0.0), "left")])
def test_quiver_arrow_directions_in_image_orientation(uv, expect):
    f = _uniform((40, 40), *uv)
    fig = plot.quiver_plot(f, stride=40, background=False)  # one arrow, at pixel (20, 20)
    ax = fig.axes[0]
    assert ax.yaxis_inverted() and not ax.xaxis_inverted()  # origin upper: row 0 on top
    q = ax.collections[0]
    assert q.angles == "xy" and q.scale_units == "xy"
    (x0, y0), = q.get_offsets()
    assert (x0, y0) == (20, 20)
    # tail and tip in display coordinates (origin bottom-left of the canvas)
    tail = ax.transData.transform((x0, y0))
    tip = ax.transData.transform((x0 + q.U[0], y0 + q.V[0]))
    dx, dy = tip - tail
    direction = {"right": dx > 0 and abs(dy) < 1e-6, "left": dx < 0 and abs(dy) < 1e-6,
                 "down": dy < 0 and abs(dx) < 1e-6, "up": dy > 0 and abs(dx) < 1e-6}
    assert direction[expect], (dx, dy)
    # and in the rendered pixels: the arrow's ink lies on the expected side of its tail
    rgba, dark = _arrow_pixels(fig, ax)
    rows, cols = np.nonzero(dark)
    h_img = rgba.shape[0]
    tail_row, tail_col = h_img - tail[1], tail[0]  # display y is up, image rows go down
    d_row, d_col = rows.mean() - tail_row, cols.mean() - tail_col
    side = {"right": d_col > 5, "left": d_col < -5, "down": d_row > 5, "up": d_row < -5}
    assert side[expect], (d_row, d_col)


def test_quiver_with_speed_background_and_mask_writes_png(tmp_path):
    h, w = 30, 50
    r, c = np.mgrid[0:h, 0:w]
    mask = np.ones((h, w), dtype=bool)
    mask[10:20, 20:30] = False
    f = ff.Flow(0.1 * (c - w / 2), 0.1 * (r - h / 2), mask=mask)
    p = tmp_path / "q.png"
    plot.quiver_plot(f, p, stride=5, title="radial", figsize=(6, 4), dpi=50)
    assert p.stat().st_size > 1000
    img = _read_png(p)
    assert img.shape[:2] == (200, 300)
    assert img[..., :3].std() > 20  # not blank
    fig = plot.quiver_plot(f, stride=5)
    q = fig.axes[0].collections[0]
    # no arrow inside the masked block
    offs = q.get_offsets()
    inside = (offs[:, 0] >= 20) & (offs[:, 0] < 30) & (offs[:, 1] >= 10) & (offs[:, 1] < 20)
    umask = np.broadcast_to(q.Umask, offs[:, 0].shape)  # matplotlib keeps NaN arrows masked
    assert inside.any() and np.all(umask[inside]) and not umask[~inside].any()


def test_quiver_into_given_axes_and_gray_background():
    from matplotlib.figure import Figure

    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2, 2)
    f = _uniform((20, 30), 1, 1)
    out = plot.quiver_plot(f, ax=ax, background=np.random.default_rng(0).random((20, 30)))
    assert out is fig and len(ax.images) == 1
    with pytest.raises(ValueError, match="background has shape"):
        plot.quiver_plot(f, background=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="stride"):
        plot.quiver_plot(f, stride=0)


def test_error_map_png_and_nan_gray(tmp_path):
    e = np.abs(np.random.default_rng(1).normal(size=(40, 60)))
    e[:10, :10] = np.nan
    p = tmp_path / "e.png"
    fig = plot.error_map(e, p, title="endpoint", figsize=(7, 5), dpi=60)
    img = _read_png(p)
    assert img.shape[:2] == (300, 420)
    assert img[..., :3].std() > 20
    ax = fig.axes[0]
    assert ax.yaxis_inverted()
    # the NaN block (rows 0-9, cols 0-9) is drawn light gray at the TOP-left of the axes
    x0, y0 = ax.transData.transform((4.5, 4.5))
    pix = img[img.shape[0] - int(round(y0)), int(round(x0)), :3].astype(int)
    assert np.all(np.abs(pix - 211) <= 3), pix  # lightgray = (211, 211, 211)
    with pytest.raises(ValueError, match="no finite"):
        plot.error_map(np.full((4, 4), np.nan))


# --------------------------------------------------------------------------- pyvista
def test_speed_figure_png_size_content_and_orientation(tmp_path):
    if not plot.offscreen_rendering_available():  # an environment defect, not a skip
        with pytest.raises(RuntimeError, match="apt-get install"):
            plot.speed_figure(_uniform((8, 8), 1, 0), tmp_path / "s.png")
        pytest.fail("off-screen rendering unavailable: install the GL libraries (see .ci/run)")
    h, w = 60, 90
    u = np.zeros((h, w))
    u[: h // 3, : w // 3] = 2.0  # fast only in the TOP-LEFT block (row 0 = top)
    f = ff.Flow(u, np.zeros((h, w)))
    size = (600, 400)
    p = plot.speed_figure(f, tmp_path / "s.png", glyph_stride=0, window_size=size,
                          title="orientation")
    img = _read_png(p)[..., :3].astype(float)
    assert img.shape[:2] == (size[1], size[0])
    assert img.std() > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 10
    # viridis: fast = yellow (R + G high), zero = dark purple (R + G low)
    rg = img[..., 0] + img[..., 1]
    non_white = img.min(axis=-1) < 240
    region = non_white[:, : int(0.8 * size[0])]  # the image and title, not the colour bar
    rows = np.nonzero(region.mean(axis=1) > 0.5)[0]  # mostly coloured rows: not the title
    cols = np.nonzero(region[rows].mean(axis=0) > 0.5)[0]
    top, bottom, left, right = rows.min(), rows.max(), cols.min(), cols.max()
    assert (bottom - top) / (right - left) == pytest.approx(h / w, abs=0.03)  # aspect kept

    def block(fr, fc):  # mean R+G at fractional image position (row, col)
        r = int(top + fr * (bottom - top))
        c = int(left + fc * (right - left))
        return rg[r - 2:r + 3, c - 2:c + 3].mean()

    assert block(0.15, 0.15) > 350  # yellow, top-left
    assert block(0.85, 0.15) < 200  # purple, bottom-left (would be yellow if y were up)
    assert block(0.15, 0.85) < 200  # purple, top-right (would be yellow if mirrored)


def test_speed_figure_glyphs_and_bad_input(tmp_path):
    if not plot.offscreen_rendering_available():
        pytest.fail("off-screen rendering unavailable: install the GL libraries (see .ci/run)")
    f = _uniform((30, 40), 1.0, 0.5)
    f.mask = np.ones((30, 40), dtype=bool)
    f.mask[:5] = False
    p = plot.speed_figure(f, tmp_path / "g.png", glyph_stride=5)
    img = _read_png(p)[..., :3].astype(int)
    assert img.shape[1] == 900 and p.stat().st_size > 2000
    left = img[:, : int(0.8 * img.shape[1])]  # the image; the colour bar sits to the right
    non_white = left.min(axis=-1) < 240
    rows = np.nonzero(non_white.mean(axis=1) > 0.5)[0]
    top, bottom = rows.min(), rows.max()
    # uniform speed: the only dark pixels over the image are the black arrows ...
    dark = left.max(axis=-1) < 40
    assert dark.sum() > 100
    # ... and none in the masked top rows (0-4 of 30), which are light gray
    band = slice(top + 2, top + int(4 / 30 * (bottom - top)))
    assert not dark[band].any()
    gray = np.all(np.abs(left[band][non_white[band]] - 211) <= 3, axis=-1)
    assert gray.mean() > 0.95
    with pytest.raises(ValueError, match=".png"):
        plot.speed_figure(f, tmp_path / "g.jpg")
    with pytest.raises(TypeError, match="femflow.Flow"):
        plot.speed_figure(np.zeros((3, 3)), tmp_path / "g.png")
    bad = _uniform((5, 5), 1, 0)
    bad.u[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        plot.speed_figure(bad, tmp_path / "n.png")


def test_missing_offscreen_support_raises_runtime_error_with_fix(tmp_path, monkeypatch):
    monkeypatch.setattr(plot, "_probe_offscreen", lambda: (False, "no EGL"))
    with pytest.raises(RuntimeError, match="libegl") as exc:
        plot.speed_figure(_uniform((8, 8), 1, 0), tmp_path / "s.png")
    assert "libosmesa6" in str(exc.value) and "no EGL" in str(exc.value)


def test_no_x_server_warning_without_a_display(tmp_path):
    """Off-screen without DISPLAY: VTK must not try (and complain about) an X connection."""
    import os
    import subprocess
    import sys

    if not plot.offscreen_rendering_available():
        pytest.skip("no off-screen rendering on this machine")
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "VTK_DEFAULT_OPENGL_WINDOW")}
    code = ("import numpy as np, femflow as ff\n"
            "from femflow import plot\n"
            "f = ff.Flow(np.ones((24, 24)), np.zeros((24, 24)))\n"
            f"plot.speed_figure(f, {str(tmp_path / 's.png')!r}, window_size=(64, 64))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=300, check=False)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "s.png").stat().st_size > 0
    assert "X server" not in res.stderr and "WARN" not in res.stderr, res.stderr


def test_y_up_vtu_in_a_default_paraview_view_shows_the_camera_image(tmp_path):
    """ParaView's default 2-D view (looking along -z, y up) = pyvista's view_xy."""
    if not plot.offscreen_rendering_available():
        pytest.skip("no off-screen rendering on this machine")
    import pyvista as pv

    h, w = 40, 60
    u = np.zeros((h, w))
    u[: h // 4, : w // 4] = 1.0  # a top-left block of the camera image
    path = ff.Flow(u, np.zeros((h, w))).save(tmp_path / "up.vtu", scale=1e-3, y_up=True)
    p = pv.Plotter(off_screen=True, window_size=(300, 200))
    try:
        p.add_mesh(pv.read(path), scalars="u", cmap="gray", clim=(0, 1e-3), lighting=False,
                   show_scalar_bar=False)
        p.view_xy()
        p.enable_parallel_projection()
        img = np.asarray(p.screenshot(return_img=True))[..., :3].mean(axis=-1)
    finally:
        p.close()
    bright = img > 200
    rows, cols = np.nonzero(bright)
    assert rows.size > 0
    assert rows.mean() < img.shape[0] / 2 and cols.mean() < img.shape[1] / 2  # top left
