"""The coupled sparse least-squares depth system of thesis section 3.5.

One linear system over all main cameras (eqs. (3.15)-(3.19)):

* unknowns (eq. (3.16), :mod:`workers.depth.layout`): for each main camera,
  in the order of ``camera_ids``, its visible pixels (``v >= 1``) tile by
  tile; the centres are constants of the system (resected after the solve,
  3.5.5, :mod:`workers.centres`);
* surface-model rows per main camera (:mod:`workers.depth.surface`, eqs.
  (2.31), (2.37), (2.41) with the order fallback of 3.5.3);
* projective rows per pair (:mod:`workers.depth.projective`, eqs. (2.49), (3.14));
* data rows (:mod:`workers.depth.data`, eq. (2.50)).

Each builder returns an :class:`EquationBlock` (:mod:`workers.depth.rows`)
in camera-local indices. Each equations task reduces its rows to a
:class:`NormalBlock` (:mod:`workers.depth.normal`, ``A_B^T A_B``,
``A_B^T b_B``); the depth task sums them into a :class:`NormalSystem`
(:mod:`workers.depth.reduction`, (3.19)), solves it warm-started
(:mod:`workers.depth.solver`, 3.5.4: CG with an SSOR preconditioner) and
unpacks depth maps and the residual ``Lambda_res`` of eq. (3.25)
(:mod:`workers.depth.results`). :func:`assemble` builds the explicit ``A``
and :func:`solve` solves it (the same solver on ``A^T A``).
"""

from depfusion.workers.depth.assembly import assemble
from depfusion.workers.depth.data import data_equations
from depfusion.workers.depth.layout import UNKNOWN_TILE, UnknownLayout, initial_vector
from depfusion.workers.depth.normal import NormalBlock, normal_block
from depfusion.workers.depth.projective import known_depths, projective_equations
from depfusion.workers.depth.reduction import NormalSystem, normal_system
from depfusion.workers.depth.results import DepthSolution, normal_residual_map, residual_map, unpack
from depfusion.workers.depth.rows import EquationBlock
from depfusion.workers.depth.solver import METHOD, normal_residual, solve, solve_normal
from depfusion.workers.depth.surface import STENCILS, surface_equations

__all__ = [
    "UNKNOWN_TILE",
    "STENCILS",
    "METHOD",
    "UnknownLayout",
    "EquationBlock",
    "DepthSolution",
    "NormalBlock",
    "NormalSystem",
    "surface_equations",
    "projective_equations",
    "data_equations",
    "known_depths",
    "assemble",
    "initial_vector",
    "normal_block",
    "normal_system",
    "solve",
    "solve_normal",
    "normal_residual",
    "residual_map",
    "normal_residual_map",
    "unpack",
]
