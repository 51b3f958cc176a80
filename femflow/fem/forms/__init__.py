"""Weak forms of femflow: module-level scikit-fem forms, one per term.

Every form is a ``@BilinearForm``/``@LinearForm`` function whose docstring states
the integral it assembles.  Coefficients enter through ``w`` (keyword arguments to
``assemble``), never through closures or globals.

Scalar forms (:mod:`femflow.fem.forms.basic`): :func:`laplace`, :func:`mass`,
:func:`source`, :func:`weighted_mass`, :func:`weighted_laplace`, :func:`advection`.
Vector / Stokes forms (:mod:`femflow.fem.forms.stokes`): :func:`vector_laplace`,
:func:`vector_mass`, :func:`divergence`, :func:`vector_source`, :func:`viscous`,
:func:`convection`; Optical Stokes Flow control terms :func:`tangential_stiffness`,
:func:`force_penalty_mass`.
Div-curl forms (:mod:`femflow.fem.forms.divcurl`): :func:`div_div`, :func:`curl_curl`,
:func:`div_scalar`, :func:`curl_scalar`.
"""

from .basic import advection, laplace, mass, source, weighted_laplace, weighted_mass
from .divcurl import curl_curl, curl_scalar, div_div, div_scalar
from .stokes import (
    convection,
    divergence,
    force_penalty_mass,
    tangential_stiffness,
    vector_laplace,
    vector_mass,
    vector_source,
    viscous,
)

__all__ = [
    "laplace",
    "mass",
    "source",
    "weighted_mass",
    "weighted_laplace",
    "advection",
    "vector_laplace",
    "vector_mass",
    "divergence",
    "vector_source",
    "viscous",
    "convection",
    "tangential_stiffness",
    "force_penalty_mass",
    "div_div",
    "curl_curl",
    "div_scalar",
    "curl_scalar",
]
