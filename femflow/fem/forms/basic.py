"""Scalar weak forms: stiffness, mass, weighted variants and load vectors."""

from __future__ import annotations

from skfem import BilinearForm, LinearForm
from skfem.helpers import dot, grad

__all__ = ["laplace", "mass", "source", "weighted_mass", "weighted_laplace", "advection"]


@BilinearForm
def laplace(u, v, w):
    """Stiffness (Laplace) term ``∫_Ω ∇u · ∇v dx`` (smoothness term λ|∇u|², §3.4)."""
    return dot(grad(u), grad(v))


@BilinearForm
def mass(u, v, w):
    """Mass term ``∫_Ω u v dx``."""
    return u * v


@BilinearForm
def weighted_mass(u, v, w):
    """Weighted mass ``∫_Ω c u v dx`` with coefficient ``w['c']`` (e.g. c = I_x², §3.4)."""
    return w["c"] * u * v


@BilinearForm
def weighted_laplace(u, v, w):
    """Weighted stiffness ``∫_Ω k ∇u · ∇v dx`` with coefficient ``w['k']``."""
    return w["k"] * dot(grad(u), grad(v))


@LinearForm
def source(v, w):
    """Load ``∫_Ω f v dx`` with ``w['f']``: a dof vector of the basis (interpolated by
    skfem) or quadrature-point values, e.g. ``f=func(*basis.global_coordinates())``;
    see :func:`femflow.fem.spaces.at_quadrature`."""
    return w["f"] * v


@BilinearForm
def advection(u, v, w):
    """Scalar advection ``∫_Ω (b · ∇u) v dx`` with the velocity ``w['b']``: a field
    ``basis_v.interpolate(dofs)`` of a vector basis on the same quadrature, or values
    ``(d, nelems, nqp)`` (transport of a passive scalar or of vorticity)."""
    return dot(w["b"], grad(u)) * v
