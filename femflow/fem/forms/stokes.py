"""Vector and Stokes weak forms (Taylor–Hood velocity/pressure, §5.3, App. B)."""

from __future__ import annotations

from skfem import BilinearForm, LinearForm
from skfem.helpers import ddot, div, dot, grad, mul, sym_grad

__all__ = ["vector_laplace", "vector_mass", "divergence", "vector_source", "viscous", "convection",
           "tangential_stiffness", "force_penalty_mass", "force_smoothness",
           "force_tangential_smoothness"]


@BilinearForm
def vector_laplace(u, v, w):
    """Vector Laplacian ``∫_Ω ∇u : ∇v dx`` (Stokes viscous term for μ = 1; sum of the
    component stiffness terms |∇u1|² + |∇u2|² of Horn–Schunck, §3.4)."""
    return ddot(grad(u), grad(v))


@BilinearForm
def vector_mass(u, v, w):
    """Vector mass ``∫_Ω u · v dx``."""
    return dot(u, v)


@BilinearForm
def viscous(u, v, w):
    """Symmetric-gradient viscous term ``∫_Ω 2 ε(u) : ε(v) dx`` (equals the vector
    Laplacian on divergence-free fields with Dirichlet data)."""
    return 2.0 * ddot(sym_grad(u), sym_grad(v))


@BilinearForm
def divergence(u, q, w):
    """Divergence (pressure–velocity coupling) ``∫_Ω q div u dx``; trial u vector, test q
    scalar.  The Stokes saddle point uses ``B = -asm(divergence, basis_u, basis_p)``."""
    return div(u) * q


@LinearForm
def vector_source(v, w):
    """Vector load ``∫_Ω f · v dx`` (body force f, §5.3) with ``w['f']``: a dof vector of
    the vector basis or quadrature values of shape ``(d, nelems, nqp)``."""
    return dot(w["f"], v)


@BilinearForm
def convection(u, v, w):
    """Linearised (Oseen) convection ``∫_Ω ((b · ∇) u) · v dx`` with the advecting field
    ``w['b']`` (vector dofs or quadrature values ``(d, nelems, nqp)``), e.g. the
    previous iterate of a Navier–Stokes / vorticity-transport prior."""
    return dot(mul(grad(u), w["b"]), v)


@BilinearForm
def tangential_stiffness(u, v, w):
    """Tangential smoothness of boundary data ``∫_Γ ∂_t u · ∂_t v dΓ`` (the
    ``γ/2 ∫_Γ |∇_T g|² dΓ`` term of Optical Stokes Flow, eq. 5.15; its first variation
    gives the ``−γ Δ_Γ g`` part of the boundary gradient, eq. 5.23b).  Assemble on a
    facet basis of the vector velocity space; ``t = (−n_y, n_x)`` is the unit tangent."""
    t = [-w.n[1], w.n[0]]
    return dot(mul(grad(u), t), mul(grad(v), t))


@BilinearForm
def force_penalty_mass(u, v, w):
    """Weighted vector mass ``∫_Ω χ f · g dx`` with the indicator (or weight) ``w['chi']``
    of Ω ∖ Ω₀: the body-force penalty ``α/2 ∫_{Ω∖Ω₀} |f|² dx`` of eq. 5.15 for α = 1."""
    return w["chi"] * dot(u, v)


@BilinearForm
def force_smoothness(u, v, w):
    """Weighted vector stiffness ``∫_Ω χ₀ ∇f : ∇g dx`` with the indicator (or weight)
    ``w['chi']`` of Ω₀: the smoothness penalty ``κ/2 ∫_{Ω₀} |∇f|² dx`` of the force in
    the no-penalty region for κ = 1 (a force distributed along the wall, like a wall
    shear stress, instead of a free pointwise one)."""
    return w["chi"] * ddot(grad(u), grad(v))


@BilinearForm
def force_tangential_smoothness(u, v, w):
    """Weighted tangential stiffness ``∫_Ω χ₀ ∂_t f · ∂_t g dx`` with the indicator
    ``w['chi']`` of Ω₀ and the unit tangent ``w['t']`` of its bands (quadrature values
    ``(2, nelems, nqp)``): only the force's variation *along* the wall is penalised."""
    t = w["t"]
    return w["chi"] * dot(mul(grad(u), t), mul(grad(v), t))
