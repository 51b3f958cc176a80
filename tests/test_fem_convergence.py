"""Convergence-test suite of the FEM core (manufactured solutions, fitted rates).

Rates are fitted with ``np.polyfit(np.log(h), np.log(err), 1)`` and must lie within
±0.15 of the a-priori orders: P1/Q1 Poisson L2 2, H1 1; P2/Q2 Poisson L2 3; Taylor–Hood
Stokes velocity L2 3, pressure L2 2 — on image grids (quad, tri), jittered 2-D Delaunay
meshes, the fitted annulus mesh of ``meshes/`` (regenerated at edge lengths h; errors
on the polygonal domain) and (P1 Poisson) jittered 3-D Delaunay tetrahedral meshes.  Errors are
integrated with a high-order quadrature (skfem ``Functional``, intorder 8).
"""

from __future__ import annotations

import numpy as np
import pytest
from skfem import Basis, Functional, asm, condense

from femflow.fem import forms, meshes, solvers, spaces

PI = np.pi
TOL = 0.15
ERR_INTORDER = 8


# ------------------------------------------------------------------ mesh families (h)

def grid_mesh(n: int, kind: str):
    """Unit-square image grid with n x n pixels, h = 1/(n-1)."""
    return meshes.image_grid((n, n), kind=kind, spacing=1.0 / (n - 1)), 1.0 / (n - 1)


def jittered_points(n: int, dim: int, seed: int, amp: float = 0.25) -> np.ndarray:
    """n^dim lattice points of the unit cube, spacing h = 1/(n-1), moved by up to amp*h;
    boundary points move only tangentially (the domain stays the unit cube)."""
    rng = np.random.default_rng(seed)
    h = 1.0 / (n - 1)
    axes = [np.linspace(0.0, 1.0, n)] * dim
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    jitter = rng.uniform(-amp * h, amp * h, size=pts.shape)
    on_bnd = (np.isclose(pts, 0.0) | np.isclose(pts, 1.0))
    jitter[on_bnd] = 0.0
    return pts + jitter


def delaunay_mesh(n: int, dim: int = 2, seed: int = 0):
    return meshes.delaunay(jittered_points(n, dim, seed)), 1.0 / (n - 1)


def rate(h, err) -> float:
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


# ------------------------------------------------------------------ Poisson

def u_exact(*x):
    """u = cos(πx) sin(πy) (+ sin(πz) in 3-D) + x y: non-zero Dirichlet data."""
    if len(x) == 2:
        return np.cos(PI * x[0]) * np.sin(PI * x[1]) + x[0] * x[1]
    return np.cos(PI * x[0]) * np.sin(PI * x[1]) * np.sin(PI * x[2]) + x[0] * x[1]


def grad_exact(*x):
    if len(x) == 2:
        return np.array([-PI * np.sin(PI * x[0]) * np.sin(PI * x[1]) + x[1],
                         PI * np.cos(PI * x[0]) * np.cos(PI * x[1]) + x[0]])
    s = np.sin(PI * x[2])
    return np.array([-PI * np.sin(PI * x[0]) * np.sin(PI * x[1]) * s + x[1],
                     PI * np.cos(PI * x[0]) * np.cos(PI * x[1]) * s + x[0],
                     PI * np.cos(PI * x[0]) * np.sin(PI * x[1]) * np.cos(PI * x[2])])


def f_exact(*x):
    d = len(x)
    core = np.cos(PI * x[0]) * np.sin(PI * x[1])
    if d == 3:
        core = core * np.sin(PI * x[2])
    return d * PI**2 * core


@Functional
def l2_error(w):
    """∫ (u_h − u)² dx."""
    return (w["uh"] - u_exact(*w.x)) ** 2


@Functional
def h1_error(w):
    """∫ |∇u_h − ∇u|² dx."""
    return ((w["uh"].grad - grad_exact(*w.x)) ** 2).sum(axis=0)


def poisson_errors(mesh, order: int) -> tuple[float, float]:
    basis = spaces.scalar(mesh, order)
    A = asm(forms.laplace, basis)
    b = asm(forms.source, basis, f=spaces.at_quadrature(basis, f_exact))
    D = basis.get_dofs().all()
    x = np.zeros(basis.N)
    x[D] = u_exact(*basis.doflocs[:, D])
    AII, bI, x, I = condense(A, b, x=x, D=D)
    xI, info = solvers.solve_spd(AII, bI, rtol=1e-12)
    assert info.converged
    x[I] = xI
    eb = Basis(mesh, basis.elem, intorder=ERR_INTORDER)
    uh = eb.interpolate(x)
    return np.sqrt(l2_error.assemble(eb, uh=uh)), np.sqrt(h1_error.assemble(eb, uh=uh))


def annulus_mesh(n: int):
    """Fitted annulus mesh (R1 = 100, R2 = 220, edge length 160/(n-1)) scaled by 1/220."""
    h = 160.0 / (n - 1)
    return meshes.load_mesh("annulus", h=h).scaled(1.0 / 220.0), h / 220.0


FAMILIES_2D = {
    "grid-quad": (lambda n: grid_mesh(n, "quad")),
    "grid-tri": (lambda n: grid_mesh(n, "tri")),
    "delaunay-2d": (lambda n: delaunay_mesh(n, 2, seed=n)),
    "annulus-fitted": annulus_mesh,
}


@pytest.mark.parametrize("family", FAMILIES_2D)
def test_poisson_p1_q1_rates(family):
    hs, l2, h1 = [], [], []
    for n in (9, 17, 33, 65):
        mesh, h = FAMILIES_2D[family](n)
        e0, e1 = poisson_errors(mesh, 1)
        hs.append(h)
        l2.append(e0)
        h1.append(e1)
    assert abs(rate(hs, l2) - 2.0) < TOL, (family, rate(hs, l2), l2)
    assert abs(rate(hs, h1) - 1.0) < TOL, (family, rate(hs, h1), h1)


@pytest.mark.parametrize("family", FAMILIES_2D)
def test_poisson_p2_q2_rates(family):
    hs, l2, h1 = [], [], []
    for n in (5, 9, 17, 33):
        mesh, h = FAMILIES_2D[family](n)
        e0, e1 = poisson_errors(mesh, 2)
        hs.append(h)
        l2.append(e0)
        h1.append(e1)
    assert abs(rate(hs, l2) - 3.0) < TOL, (family, rate(hs, l2), l2)
    assert abs(rate(hs, h1) - 2.0) < TOL, (family, rate(hs, h1), h1)


def test_poisson_p1_tet_delaunay_rate():
    hs, l2, h1 = [], [], []
    for n in (5, 7, 9, 13):
        mesh, h = delaunay_mesh(n, 3, seed=n)
        e0, e1 = poisson_errors(mesh, 1)
        hs.append(h)
        l2.append(e0)
        h1.append(e1)
    assert abs(rate(hs, l2) - 2.0) < TOL, (rate(hs, l2), l2)
    assert abs(rate(hs, h1) - 1.0) < TOL, (rate(hs, h1), h1)


# ------------------------------------------------------------------ Stokes (Taylor–Hood)

MU = 0.5


def stokes_u(x, y):
    """Divergence-free u = (sin πx cos πy, −cos πx sin πy), non-zero on ∂Ω."""
    return np.array([np.sin(PI * x) * np.cos(PI * y), -np.cos(PI * x) * np.sin(PI * y)])


def stokes_p(x, y):
    """p = cos πx cos πy + x² − 1/3 (zero mean on the unit square)."""
    return np.cos(PI * x) * np.cos(PI * y) + x**2 - 1.0 / 3.0


def stokes_f(x, y):
    """f = −μΔu + ∇p."""
    grad_p = np.array([-PI * np.sin(PI * x) * np.cos(PI * y) + 2 * x,
                       -PI * np.cos(PI * x) * np.sin(PI * y)])
    return 2 * PI**2 * MU * stokes_u(x, y) + grad_p


@Functional
def stokes_u_error(w):
    """∫ |u_h − u|² dx."""
    return ((w["uh"] - stokes_u(*w.x)) ** 2).sum(axis=0)


@Functional
def stokes_p_error(w):
    """∫ (p_h − p + p̄)² dx, p̄ = mean of p over the mesh domain (w['pbar'])."""
    return (w["ph"] - stokes_p(*w.x) + w["pbar"]) ** 2


@Functional
def stokes_p_integral(w):
    """∫ p dx."""
    return stokes_p(*w.x)


@Functional
def area(w):
    """∫ 1 dx."""
    return 1.0 + 0.0 * w.x[0]


def stokes_errors(mesh):
    S = solvers.StokesSolver(mesh, mu=MU)
    u, p, info = S.solve(f=stokes_f, g=stokes_u)
    assert info.converged
    bu = Basis(mesh, S.basis_u.elem, intorder=ERR_INTORDER)
    bp = Basis(mesh, S.basis_p.elem, intorder=ERR_INTORDER)
    pbar = stokes_p_integral.assemble(bp) / area.assemble(bp)  # p_h has zero mean
    eu = np.sqrt(stokes_u_error.assemble(bu, uh=bu.interpolate(u)))
    ep = np.sqrt(stokes_p_error.assemble(bp, ph=bp.interpolate(p), pbar=pbar))
    return eu, ep, info.iterations


#: the fitted annulus uses three levels (h = 40, 20, 10) to stay inside the time budget
STOKES_SIZES = {"annulus-fitted": (5, 9, 17)}


@pytest.mark.parametrize("family", FAMILIES_2D)
def test_stokes_taylor_hood_rates(family):
    hs, eu, ep = [], [], []
    for n in STOKES_SIZES.get(family, (5, 9, 17, 33)):
        mesh, h = FAMILIES_2D[family](n)
        a, b, _ = stokes_errors(mesh)
        hs.append(h)
        eu.append(a)
        ep.append(b)
    assert abs(rate(hs, eu) - 3.0) < TOL, (family, rate(hs, eu), eu)
    assert abs(rate(hs, ep) - 2.0) < TOL, (family, rate(hs, ep), ep)
