"""The finite-element core shared by every femflow estimator.

Sub-modules
-----------
meshes   image grids (one node per pixel), Delaunay meshes, fitted domain meshes
grid     pixel <-> node ordering and cached Q1 operators on image grids
spaces   scalar / vector / Taylor–Hood bases
forms    weak forms (module-level scikit-fem forms)
solvers  AMG-preconditioned CG, reusable Stokes solver
multigrid  geometric multigrid + CG for pointwise-coupled Q1 systems on pixel grids
"""

from . import forms, grid, meshes, multigrid, solvers, spaces

__all__ = ["forms", "grid", "meshes", "multigrid", "solvers", "spaces"]
