"""The result type every dense estimator returns.

Conventions (stated in every exported file too): images are indexed
``[row, col]``; ``x`` = column, ``y`` = row, pixel centres at integer
coordinates, y pointing *down*.  ``u`` is the displacement along x, ``v``
along y, in pixels per frame interval, at the frame-1 pixel centres: the
material point at pixel (row, col) of frame 1 moves to (row + v, col + u)
in frame 2.  Derived quantities are computed in the same image axes:
``vorticity = ∂v/∂x − ∂u/∂y`` (positive = *clockwise* on screen, because y
points down) and ``divergence = ∂u/∂x + ∂v/∂y``, per frame interval.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Flow", "CONVENTIONS"]

CONVENTIONS = (
    "x = column, y = row (pointing down), pixel centres at integer coordinates; "
    "u = displacement along x, v = displacement along y, px per frame interval, "
    "given at frame-1 pixel centres (pixel (row, col) moves to (row+v, col+u)); "
    "vorticity = dv/dx - du/dy in these axes (positive = clockwise on screen); "
    "divergence = du/dx + dv/dy"
)

#: the writer behind :meth:`Flow.save`, resolved by name when called.  Result files are
#: the business of :mod:`femflow.io`, which imports this module; this module never
#: imports it (dependencies point one way: io -> flow).
WRITER = "femflow.io:save_flow"


@dataclass
class Flow:
    """A dense displacement field on the frame-1 pixel grid.

    Attributes
    ----------
    u, v : (H, W) float64
        Displacement along x (columns) and y (rows) in px/frame.
    fields : dict[str, (H, W) ndarray]
        Extra fields, e.g. ``"brightness"`` (b), ``"vorticity"`` (estimated,
        where a method has one), ``"pressure"``, ``"force_x"``.
    info : dict
        ``method``, ``options``, ``timings`` (s), ``iterations``,
        ``residuals``, ``converged``, ``warnings``.
    mask : (H, W) bool or None
        Pixels where the estimate is supported by data (True = fluid).
    """

    u: np.ndarray
    v: np.ndarray
    fields: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    mask: np.ndarray | None = None

    def __post_init__(self):
        self.u = np.asarray(self.u, dtype=np.float64)
        self.v = np.asarray(self.v, dtype=np.float64)
        if self.u.shape != self.v.shape or self.u.ndim != 2:
            raise ValueError(f"u and v must be 2-D of equal shape, got {self.u.shape}, "
                             f"{self.v.shape}")
        for k, f in self.fields.items():
            if np.shape(f) != self.u.shape:
                raise ValueError(f"field {k!r} has shape {np.shape(f)}, expected {self.u.shape}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.u.shape

    @property
    def magnitude(self) -> np.ndarray:
        """|u| = sqrt(u² + v²), px/frame."""
        return np.hypot(self.u, self.v)

    def vorticity(self) -> np.ndarray:
        """∂v/∂x − ∂u/∂y by second-order central differences (image axes, per frame)."""
        return np.gradient(self.v, axis=1) - np.gradient(self.u, axis=0)

    def divergence(self) -> np.ndarray:
        """∂u/∂x + ∂v/∂y by second-order central differences (per frame)."""
        return np.gradient(self.u, axis=1) + np.gradient(self.v, axis=0)

    def save(self, path: str | Path, **kwargs) -> Path:
        """Write the result; the format follows the suffix (.vtu .xdmf .nc .npz).

        Keywords go to :func:`femflow.io.save_flow` (``compress``, ``scale`` in
        m/px, ``dt`` in s/frame, ``y_up``).
        """
        module, name = WRITER.split(":")
        return getattr(importlib.import_module(module), name)(self, path, **kwargs)

    def save_fem(self, path: str | Path, **kwargs) -> Path:
        """Write an Optical Stokes Flow result in its Taylor–Hood layout (Q2 velocity on
        ``quad9`` cells, Q1 pressure) as .vtu or .xdmf (:func:`femflow.io.save_fem`)."""
        module, _ = WRITER.split(":")
        return importlib.import_module(module).save_fem(self, path, **kwargs)

    def __repr__(self) -> str:
        h, w = self.shape
        m = self.info.get("method", "?")
        return (f"Flow(method={m!r}, shape=({h}, {w}), mean |u|={self.magnitude.mean():.4g} px, "
                f"fields={sorted(self.fields)})")
