"""Figures: the only plotting module (pyvista off-screen and matplotlib Agg).

Every figure shows the image the way it is stored: row 0 at the TOP, x
(columns) to the right, y (rows) pointing down, so a displacement with
``v > 0`` is drawn pointing down the picture (see
:data:`femflow.flow.CONVENTIONS`). Nothing here opens a window: pyvista
renders off-screen, matplotlib draws on an Agg canvas without pyplot.
"""

from __future__ import annotations

import functools
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .flow import Flow

__all__ = ["speed_figure", "pressure_figure", "quiver_plot", "error_map", "confidence_figure",
           "offscreen_rendering_available"]

log = logging.getLogger(__name__)

_OFFSCREEN_FIX = (
    "Off-screen rendering with VTK/pyvista is not available on this machine. VTK needs an "
    "OpenGL implementation it can load without a display: install Mesa's EGL (Debian/Ubuntu: "
    "`apt-get install libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri`) or OSMesa "
    "(`apt-get install libosmesa6`), plus `libxrender1 libx11-6` for the X fallback. "
    "Matplotlib figures (femflow.plot.quiver_plot, error_map) work without it."
)

_PROBE = """
import pyvista as pv
p = pv.Plotter(off_screen=True, window_size=(64, 48))
p.add_mesh(pv.Sphere())
img = p.screenshot(return_img=True)
p.close()
assert img.shape[:2] == (48, 64) and img.std() > 0, "blank render"
print(type(p.ren_win).__name__ if hasattr(p, "ren_win") and p.ren_win is not None else "ok")
"""


_VTK_WINDOW = "VTK_DEFAULT_OPENGL_WINDOW"


def _run_probe(env: dict) -> tuple[bool, str]:
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                             timeout=180, env=env, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"probe failed to run: {exc}"
    if res.returncode != 0:
        tail = "\n".join((res.stderr or "").strip().splitlines()[-5:])
        return False, f"probe exited with code {res.returncode}: {tail}"
    return True, res.stdout.strip()


@functools.lru_cache(maxsize=1)
def _probe_offscreen() -> tuple[bool, str]:
    """Render a tiny scene in a child process (a missing GL library segfaults VTK).

    Without a display VTK's default render window is the X one, which first
    prints "bad X server connection" and then falls back to EGL.  So when no
    display is set (and the user chose no backend), EGL is tried first and,
    if it renders, selected for this process through VTK's
    ``VTK_DEFAULT_OPENGL_WINDOW``; otherwise VTK's own fallback order is kept.
    """
    env = dict(os.environ)
    headless = sys.platform.startswith("linux") and not (env.get("DISPLAY")
                                                         or env.get("WAYLAND_DISPLAY"))
    if headless and _VTK_WINDOW not in env:
        ok, detail = _run_probe(dict(env, **{_VTK_WINDOW: "vtkEGLRenderWindow"}))
        if ok:
            os.environ[_VTK_WINDOW] = "vtkEGLRenderWindow"
            return ok, detail
    return _run_probe(env)


def offscreen_rendering_available() -> bool:
    """True if pyvista can render off-screen here (checked once per process, ~2 s)."""
    return _probe_offscreen()[0]


def _check_flow(flow) -> Flow:
    if not isinstance(flow, Flow):
        raise TypeError(f"expected a femflow.Flow, got {type(flow).__name__}")
    if not (np.all(np.isfinite(flow.u)) and np.all(np.isfinite(flow.v))):
        raise ValueError("flow.u/flow.v contain NaN/inf; fill them (e.g. 0 inside solid "
                         "bodies) and set flow.mask to hide those pixels")
    return flow


def _default_stride(shape: tuple[int, int], n_arrows: int = 32) -> int:
    return max(1, int(round(max(shape) / n_arrows)))


def _check_stride(stride, shape) -> int:
    if stride is None:
        return _default_stride(shape)
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be a positive integer (pixels between arrows), got "
                         f"{stride!r}")
    return int(stride)


# --------------------------------------------------------------------------- pyvista
def speed_figure(flow: Flow, path: str | Path, *, glyph_stride: int | None = None,
                 title: str | None = None, window_size: tuple[int, int] | None = None,
                 cmap: str = "viridis", clim: tuple[float, float] | None = None,
                 scalar: str | None = None) -> Path:
    """Render the speed ``|u|`` with arrow glyphs off-screen to a PNG (pyvista).

    The image plane is viewed so that row 0 is at the top and x to the right,
    exactly as the image is stored; arrows follow (u, v) in those axes.

    Parameters
    ----------
    flow : Flow
        Dense result, u, v (H, W) px/frame.
    path : str or Path
        Output ``.png``.
    glyph_stride : int, optional
        Pixels between arrows (default: about 32 arrows along the longer
        side); 0 draws no arrows. Arrows are scaled so the longest is
        ``0.9 · glyph_stride`` px. Masked pixels get no arrow.
    title : str, optional
        Text at the top.
    window_size : (width, height), optional
        PNG size in pixels (default: 900 px wide, height from the aspect ratio).
    cmap : str
        Matplotlib colour map name.
    clim : (lo, hi), optional
        Colour range (default: 0 … max speed; symmetric about 0 for ``scalar``).
    scalar : str, optional
        Colour by ``flow.fields[scalar]`` (e.g. ``"pressure"``) instead of the speed.

    Returns
    -------
    Path

    Raises
    ------
    RuntimeError
        If off-screen rendering is unavailable, with the libraries to install.
    """
    flow = _check_flow(flow)
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"speed_figure writes PNG; give a path ending in .png, got {path.name!r}")
    h, w = flow.shape
    if window_size is None:
        width = 900
        height = int(np.clip(round(width * h / w * 0.9), 200, 1400))
        window_size = (width, height)
    window_size = (int(window_size[0]), int(window_size[1]))
    if min(window_size) < 16:
        raise ValueError(f"window_size {window_size} too small; need at least 16 x 16 pixels")
    stride = 0 if glyph_stride == 0 else _check_stride(glyph_stride, flow.shape)

    ok, detail = _probe_offscreen()
    if not ok:
        raise RuntimeError(f"{_OFFSCREEN_FIX}\n(detail: {detail})")

    import pyvista as pv

    speed = flow.magnitude.copy()
    if flow.mask is not None:
        speed[~np.asarray(flow.mask, dtype=bool)] = np.nan  # drawn gray, no arrows
    smax = float(np.nanmax(speed)) if np.isfinite(speed).any() else 0.0
    grid = pv.ImageData(dimensions=(w, h, 1), spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0))
    grid.point_data["speed"] = speed.ravel()  # ImageData: x (columns) fastest = C order (H, W)
    lim = clim if clim is not None else (0.0, smax if smax > 0 else 1.0)
    bar_title = "px/frame"
    if scalar is not None:
        if scalar not in flow.fields:
            raise ValueError(f"flow has no field {scalar!r}; available: {sorted(flow.fields)}")
        values = np.asarray(flow.fields[scalar], dtype=np.float64)
        grid.point_data["speed"] = values.ravel()
        amax = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 0.0
        lim = clim if clim is not None else (-amax or -1.0, amax or 1.0)
        bar_title = scalar

    p = pv.Plotter(off_screen=True, window_size=window_size)
    try:
        p.set_background("white")
        p.add_mesh(grid, scalars="speed", cmap=cmap, clim=lim, nan_color="lightgray",
                   show_scalar_bar=True, lighting=False,
                   scalar_bar_args={"title": bar_title, "color": "black",
                                    "vertical": True, "position_x": 0.86, "position_y": 0.1,
                                    "height": 0.8, "width": 0.08, "n_labels": 5,
                                    "fmt": "%.3g"})
        if stride and smax > 0:
            rows, cols = np.mgrid[stride // 2:h:stride, stride // 2:w:stride]
            sel = np.ones(rows.shape, dtype=bool)
            if flow.mask is not None:
                sel = np.asarray(flow.mask)[rows, cols]
            rr, cc = rows[sel], cols[sel]
            # in front of the image plane as seen from the camera (on the -z side)
            pts = np.column_stack([cc, rr, np.full(rr.size, -0.2 * stride - 0.1)]).astype(float)
            vec = np.column_stack([flow.u[rr, cc], flow.v[rr, cc], np.zeros(rr.size)])
            if len(pts):
                cloud = pv.PolyData(pts)
                cloud.point_data["vec"] = vec
                arrows = cloud.glyph(orient="vec", scale="vec", factor=0.9 * stride / smax,
                                     geom=pv.Arrow(tip_length=0.3, tip_radius=0.15,
                                                   shaft_radius=0.05))
                p.add_mesh(arrows, color="black", lighting=False)
        if title:
            p.add_text(str(title), position="upper_edge", font_size=12, color="black")
        # Camera on the -z side looking +z with view-up -y: screen right = +x, screen
        # up = -y, i.e. row 0 at the top and no mirror image.
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        aspect = window_size[0] / window_size[1]
        frac = 0.84  # share of the width left for the image (the colour bar sits right)
        top = 0.9 if title else 1.0  # share of the height left below the title
        half_h = max(h / 2.0 / top, (w / 2.0) / (aspect * frac)) * 1.06
        shift = (1 - frac) / 2 * 2 * half_h * aspect  # move the image left of the bar
        lift = (1 - top) / 2 * 2 * half_h  # move the image down, below the title
        p.camera.position = (cx + shift, cy - lift, -10.0 * max(h, w))
        p.camera.focal_point = (cx + shift, cy - lift, 0.0)
        p.camera.up = (0.0, -1.0, 0.0)
        p.enable_parallel_projection()
        p.camera.parallel_scale = half_h
        p.camera.clipping_range = (1.0, 20.0 * max(h, w))
        p.screenshot(str(path), transparent_background=False)
    finally:
        p.close()
    log.info("wrote %s (%d x %d px)", path, *window_size)
    return path


def pressure_figure(flow: Flow, path: str | Path, **options) -> Path:
    """Pressure (Optical Stokes Flow, ``flow.fields["pressure"]``) with velocity glyphs,
    off-screen to a PNG (pyvista); ``options`` as for :func:`speed_figure`."""
    options.setdefault("cmap", "coolwarm")
    return speed_figure(flow, path, scalar="pressure", **options)


# --------------------------------------------------------------------------- matplotlib
def _new_figure(ax, shape, figsize, dpi):
    if ax is not None:
        return ax.figure, ax
    h, w = shape
    if figsize is None:
        figsize = (7.0, float(np.clip(7.0 * h / w, 2.5, 10.0)))
    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot(1, 1, 1)


def _image_axes(ax, shape):
    h, w = shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # row 0 at the top: y points down
    ax.set_aspect("equal")
    ax.set_xlabel("x = column [px]")
    ax.set_ylabel("y = row [px] (down)")


def _save(fig, path, dpi):
    if path is not None:
        path = Path(path)
        fig.savefig(path, dpi=dpi)
        log.info("wrote %s", path)


def quiver_plot(flow: Flow, path: str | Path | None = None, *, ax=None, stride: int | None = None,
                background=None, title: str | None = None, color: str = "k",
                figsize: tuple[float, float] | None = None, dpi: int = 120) -> Figure:
    """Arrow plot of (u, v) over a background, in image orientation.

    ``origin="upper"``: row 0 at the top, y down; arrows are drawn in data
    coordinates (``angles="xy"``), so ``v > 0`` points down the picture.

    Parameters
    ----------
    flow : Flow
        u, v (H, W) px/frame.
    path : str or Path, optional
        Save the figure there (format from the suffix, e.g. .png, .pdf).
    ax : matplotlib Axes, optional
        Draw into this axes instead of a new figure.
    stride : int, optional
        Pixels between arrows (default: about 32 arrows on the longer side).
        Arrows are scaled so the longest is ``0.9 · stride`` px; the scale
        is in the legend key.
    background : None, False or (H, W) array
        None: the speed ``|u|`` with a colour bar; False: nothing; an array
        (e.g. frame 1): shown in gray.
    title : str, optional
    color : str
        Arrow colour.
    figsize : (w, h) inches, optional
    dpi : int
        Resolution when saving.

    Returns
    -------
    matplotlib.figure.Figure
    """
    flow = _check_flow(flow)
    h, w = flow.shape
    stride = _check_stride(stride, flow.shape)
    fig, ax = _new_figure(ax, flow.shape, figsize, dpi)
    extent = (-0.5, w - 0.5, h - 0.5, -0.5)
    if background is None:
        sp = np.where(flow.mask, flow.magnitude, np.nan) if flow.mask is not None \
            else flow.magnitude
        im = ax.imshow(sp, origin="upper", extent=extent, cmap="viridis",
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, label="|u| [px/frame]", shrink=0.9)
    elif background is not False:
        bg = np.asarray(background, dtype=np.float64)
        if bg.shape != flow.shape:
            raise ValueError(f"background has shape {bg.shape}, the flow {flow.shape}")
        ax.imshow(bg, origin="upper", extent=extent, cmap="gray", interpolation="nearest")
    rows, cols = np.mgrid[stride // 2:h:stride, stride // 2:w:stride]
    uu, vv = flow.u[rows, cols], flow.v[rows, cols]
    if flow.mask is not None:
        keep = np.asarray(flow.mask)[rows, cols]
        uu, vv = np.where(keep, uu, np.nan), np.where(keep, vv, np.nan)
    smax = float(np.nanmax(np.hypot(uu, vv))) if np.isfinite(uu).any() else 0.0
    scale = smax / (0.9 * stride) if smax > 0 else 1.0
    q = ax.quiver(cols, rows, uu, vv, angles="xy", scale_units="xy", scale=scale,
                  color=color, width=0.003, pivot="tail")
    if smax > 0:
        ax.quiverkey(q, 0.9, 1.02, smax, f"{smax:.3g} px", labelpos="E", coordinates="axes")
    _image_axes(ax, flow.shape)
    if title:
        ax.set_title(title)
    _save(fig, path, dpi)
    return fig


def error_map(err, path: str | Path | None = None, *, ax=None, title: str | None = None,
              vmax: float | None = None, cmap: str = "magma",
              label: str = "endpoint error [px]", figsize: tuple[float, float] | None = None,
              dpi: int = 120) -> Figure:
    """Show a per-pixel error map (e.g. :func:`femflow.metrics.endpoint_error`).

    NaN (pixels outside the evaluation mask) are drawn light gray.

    Parameters
    ----------
    err : (H, W) array
        Error per pixel (NaN = not evaluated).
    path : str or Path, optional
        Save the figure there.
    ax : matplotlib Axes, optional
    title : str, optional
    vmax : float, optional
        Upper colour limit (default: the 99th percentile of the finite values).
    cmap : str
    label : str
        Colour-bar label.
    figsize, dpi
        As in :func:`quiver_plot`.

    Returns
    -------
    matplotlib.figure.Figure
    """
    e = np.asarray(err, dtype=np.float64)
    if e.ndim != 2:
        raise ValueError(f"err must be a 2-D (H, W) map, got shape {e.shape}")
    finite = np.isfinite(e)
    if not finite.any():
        raise ValueError("err has no finite value to show")
    if vmax is None:
        vmax = float(np.percentile(e[finite], 99))
        vmax = vmax if vmax > 0 else float(e[finite].max()) or 1.0
    fig, ax = _new_figure(ax, e.shape, figsize, dpi)
    import matplotlib as mpl

    cm = mpl.colormaps[cmap].with_extremes(bad="lightgray")
    h, w = e.shape
    im = ax.imshow(np.ma.masked_invalid(e), origin="upper", extent=(-0.5, w - 0.5, h - 0.5, -0.5),
                   cmap=cm, vmin=0.0, vmax=vmax, interpolation="nearest")
    fig.colorbar(im, ax=ax, label=label, shrink=0.9, extend="max")
    _image_axes(ax, e.shape)
    if title:
        ax.set_title(title)
    _save(fig, path, dpi)
    return fig


def confidence_figure(flow: Flow, path: str | Path | None = None, *, ax=None,
                      figsize: tuple[float, float] | None = None, dpi: int = 120) -> Figure:
    """Draw ``flow.fields["confidence"]`` (0 = untrustworthy … 1) with its mean in the title.

    The regions where the estimate fails locally
    (:func:`femflow.estimators.quality.unreliable_mask`) are outlined in red.
    See :mod:`femflow.estimators.quality` for what the map measures.
    """
    flow = _check_flow(flow)
    if "confidence" not in flow.fields:
        raise ValueError("this flow has no 'confidence' field (estimate it with ff.estimate)")
    from .estimators.quality import unreliable_mask

    q = flow.info.get("quality", {})
    title = "confidence"
    if "mean_confidence" in q:
        title += f" (mean {q['mean_confidence']:.2f}" + ("" if q.get("plausible", True)
                                                         else ", implausible") + ")"
    conf = flow.fields["confidence"]
    bad = unreliable_mask(conf, flow.u, flow.v, mask=flow.mask)
    if bad.any():  # the regions the quality check reports, outlined
        title += ", unreliable regions outlined"
    fig = error_map(conf, None, ax=ax, title=title, vmax=1.0, cmap="viridis",
                    label="confidence", figsize=figsize, dpi=dpi)
    if bad.any():
        fig.axes[0].contour(bad.astype(float), levels=[0.5], colors="red", linewidths=1.0)
    _save(fig, path, dpi)
    return fig
