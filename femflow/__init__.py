"""femflow — variational fluid motion estimation with finite elements.

Quick start::

    import femflow as ff
    im1, im2 = ff.imaging.read_image("a.tif"), ff.imaging.read_image("b.tif")
    flow = ff.estimate(im1, im2, method="horn-schunck")
    flow.save("result.vtu")

Axes: x = column, y = row (down); u along x, v along y, px/frame at the
frame-1 pixel centres (see :data:`femflow.flow.CONVENTIONS`).
"""

from __future__ import annotations

import importlib

from .batch import batch
from .estimators import METHODS, estimate, estimate_sequence
from .flow import CONVENTIONS, Flow

__version__ = "0.1.0"

_SUBMODULES = ("imaging", "flows", "fem", "estimators", "ptv", "metrics", "io", "plot", "datasets",
               "cli")

__all__ = ["estimate", "estimate_sequence", "batch", "Flow", "METHODS", "CONVENTIONS", *_SUBMODULES]


def __getattr__(name):  # lazy sub-packages: `import femflow` stays fast (no pyvista/meshio)
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'femflow' has no attribute {name!r}")
