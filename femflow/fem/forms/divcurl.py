"""Div-curl weak forms (thesis §5.1, eqs. 5.4–5.6) and their exact image-grid matrices.

Forms (vector Q1 trial/test ``u = (u, v)``, scalar Q1 ``q``):

* :func:`div_div`     ``∫ (div u)(div ũ) dx``                       — first-order α-term (5.4)
* :func:`curl_curl`   ``∫ (curl u)(curl ũ) dx``                     — first-order β-term (5.4)
* :func:`div_scalar`  ``∫ (div u) q̃ dx``  (vector trial, scalar test) — λ(div u − ξ)² (5.6)
* :func:`curl_scalar` ``∫ (curl u) q̃ dx`` (vector trial, scalar test) — λ(curl u − ω)² (5.6)

with ``div u = ∂u/∂x + ∂v/∂y`` and ``curl u = ∂v/∂x − ∂u/∂y`` in image axes
(x = column, y = row pointing down; femflow's vorticity).

On the pixel grid (node ``k = row·W + col``, Q1 = tensor products of 1-D P1
hat functions) the same integrals are Kronecker products of the exact 1-D
matrices ``M₁ = ∫φ_a φ_b``, ``K₁ = ∫φ_a' φ_b'`` and ``G₁ = ∫φ_a φ_b'``
(row factor first).  :func:`grid_divcurl_operators` builds them in
*component-blocked* order ``[u-nodes, v-nodes]`` (skfem-independent and
fast); a test checks them equal to scikit-fem's assembly of the forms above.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from skfem import BilinearForm
from skfem.helpers import curl, div

from ..grid import line_operators

__all__ = ["div_div", "curl_curl", "div_scalar", "curl_scalar", "DivCurlOperators",
           "grid_divcurl_operators", "line_gradient"]


@BilinearForm
def div_div(u, v, w):
    """First-order divergence term ``∫_Ω (div u)(div ũ) dx`` (α-term of eq. 5.4)."""
    return div(u) * div(v)


@BilinearForm
def curl_curl(u, v, w):
    """First-order curl term ``∫_Ω (curl u)(curl ũ) dx`` (β-term of eq. 5.4)."""
    return curl(u) * curl(v)


@BilinearForm
def div_scalar(u, q, w):
    """Mixed term ``∫_Ω (div u) q̃ dx``: vector trial u, scalar test q̃ (ξ-coupling of eq. 5.6)."""
    return div(u) * q


@BilinearForm
def curl_scalar(u, q, w):
    """Mixed term ``∫_Ω (curl u) q̃ dx``: vector trial u, scalar test q̃ (ω-coupling of eq. 5.6)."""
    return curl(u) * q


def line_gradient(n: int) -> sp.csr_matrix:
    """1-D P1 matrix ``G₁[a, b] = ∫ φ_a φ_b' dx`` (n × n; independent of the spacing).

    Interior rows ``[−½, 0, ½]``; the boundary diagonal entries are ``∓½``.
    """
    if n < 2:
        raise ValueError(f"need at least 2 nodes, got {n}")
    e = 0.5 * np.ones(n - 1)
    d = np.zeros(n)
    d[0], d[-1] = -0.5, 0.5
    return sp.diags([-e, d, e], [-1, 0, 1], format="csr")


@dataclass(frozen=True)
class DivCurlOperators:
    """Exact Q1 div/curl matrices of an ``(H, W)`` pixel grid (component-blocked order).

    Attributes
    ----------
    shape : (int, int)
    D : (2N, 2N) csr
        ``∫ (div u)(div ũ)``.
    C : (2N, 2N) csr
        ``∫ (curl u)(curl ũ)``.
    Bd : (N, 2N) csr
        ``∫ (div u) q̃`` (rows = scalar test nodes).
    Bc : (N, 2N) csr
        ``∫ (curl u) q̃``.
    """

    shape: tuple[int, int]
    D: sp.csr_matrix
    C: sp.csr_matrix
    Bd: sp.csr_matrix
    Bc: sp.csr_matrix


@functools.lru_cache(maxsize=16)
def _ops(shape: tuple[int, int], spacing: float) -> DivCurlOperators:
    H, W = shape
    Ky, My = line_operators(H, spacing)
    Kx, Mx = line_operators(W, spacing)
    Gy, Gx = line_gradient(H), line_gradient(W)
    kron = functools.partial(sp.kron, format="csr")
    uu_x = kron(My, Kx)          # ∫ u_x ũ_x
    uu_y = kron(Ky, Mx)          # ∫ u_y ũ_y
    xy = kron(Gy, Gx.T)          # ∫ ∂x(test) ∂y(trial)
    yx = kron(Gy.T, Gx)          # ∫ ∂y(test) ∂x(trial)
    D = sp.bmat([[uu_x, xy], [yx, uu_y]], format="csr")
    C = sp.bmat([[uu_y, -yx], [-xy, uu_x]], format="csr")
    Bd = sp.hstack([kron(My, Gx), kron(Gy, Mx)], format="csr")
    Bc = sp.hstack([-kron(Gy, Mx), kron(My, Gx)], format="csr")
    for A in (D, C, Bd, Bc):
        A.eliminate_zeros()
        A.sort_indices()
    return DivCurlOperators((H, W), D, C, Bd, Bc)


def grid_divcurl_operators(shape: tuple[int, int], *, spacing: float = 1.0) -> DivCurlOperators:
    """Cached exact div/curl matrices on the ``(H, W)`` pixel grid (spacing Δx).

    Unknown order: ``[u_0 … u_{N−1}, v_0 … v_{N−1}]`` with node ``k = row·W + col``.
    """
    try:
        H, W = (int(s) for s in shape)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"shape must be a pair of ints (H, W), got {shape!r}") from exc
    if H < 2 or W < 2:
        raise ValueError(f"grid needs at least 2x2 pixels, got {(H, W)}")
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing!r}")
    return _ops((H, W), float(spacing))
