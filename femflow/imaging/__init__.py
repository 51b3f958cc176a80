"""Everything about gray-value images: I/O, synthetic images, filters, pyramid, warping.

Axes: images are ``[row, col]``; x = column, y = row pointing down, pixel
centres at integer coordinates.
"""

from __future__ import annotations

from .filters import gradient, prefilter, scale_space_cutoffs, sigma_for_cutoff, smooth
from .io import read_image, read_stack, write_image
from .pyramid import build_pyramid, levels_for, prolong, prolong_flow, reduce
from .synthetic import (
    SyntheticPair,
    gaussian_patch,
    make_pair,
    render_particles,
    scalar_texture_pair,
)
from .warp import symmetric_warp, warp

__all__ = [
    "read_image", "read_stack", "write_image",
    "SyntheticPair", "render_particles", "make_pair", "scalar_texture_pair", "gaussian_patch",
    "smooth", "gradient", "scale_space_cutoffs", "prefilter", "sigma_for_cutoff",
    "reduce", "build_pyramid", "prolong", "prolong_flow", "levels_for",
    "warp", "symmetric_warp",
]
