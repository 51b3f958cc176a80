"""Ground-truth velocity fields: analytic flows (and simulated turbulence when available).

All in image axes (x = column, y = row pointing down), px per frame interval.
"""

from __future__ import annotations

import importlib.util

from .analytic import AnalyticFlow, AnnularGap, LambOseen, Poiseuille, Rotation, Sinusoidal, Uniform

__all__ = ["AnalyticFlow", "Uniform", "Rotation", "LambOseen", "Sinusoidal", "Poiseuille",
           "AnnularGap"]

if importlib.util.find_spec(f"{__name__}.turbulence") is not None:
    # simulated turbulence lives in its own module (errors inside it are not hidden)
    from . import turbulence  # noqa: F401
    from .turbulence import *  # noqa: F401,F403
    from .turbulence import __all__ as _turb_all

    __all__ += ["turbulence", *_turb_all]
