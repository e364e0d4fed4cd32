"""Results of the depth solve: depth maps and centres (3.5.5), the residual map of eq. (3.25) (3.6.2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from depfusion.workers.depth.solver import normal_residual
from depfusion.workers.geometry import projection_matrix

__all__ = ["DepthSolution", "unpack", "residual_map", "normal_residual_map"]


@dataclass
class DepthSolution:
    """Per-camera results of the depth solve.

    Attributes
    ----------
    depths : list of (H, W) float32
        Depth ``lambda`` per main camera, 0 where invisible.
    centres : (n_main, 3) float64
        The centres (constants of the solve: the layout's; the resection
        after the solve, 3.5.5, updates them in place).
    centre_shift : (n_main,) float64
        ``||C_new - C_old||`` per main camera (0 until the centres are updated).
    P : list of (3, 4) ndarray or None
        ``K R [I | -C]`` (eq. (3.20)) when cameras were given.
    """

    depths: list
    centres: np.ndarray
    centre_shift: np.ndarray
    P: list | None = None


def unpack(x, layout, *, cameras=None):
    """Depth maps (and the centres) from the solution vector (3.5.5).

    Parameters
    ----------
    x : (n_unknowns,) array
    layout : UnknownLayout
    cameras : sequence of Camera-like, optional
        Main cameras in layout order (``K``, ``R``); when given the camera
        matrices ``P = K R [I | -C]`` (eq. (3.20)) are returned too.

    Returns
    -------
    DepthSolution
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if x.shape[0] != layout.n_unknowns:
        raise ValueError(f"x must have {layout.n_unknowns} entries, got {x.shape[0]}")
    depths = layout.to_maps(x)
    centres = layout.centres.copy()
    shift = np.linalg.norm(centres - layout.centres, axis=1)
    P = None
    if cameras is not None:
        if len(cameras) != layout.n_cameras:
            raise ValueError(f"cameras must list the {layout.n_cameras} main cameras, got {len(cameras)}")
        P = [projection_matrix(c.K, c.R, centres[k]) for k, c in enumerate(cameras)]
    return DepthSolution(depths, centres, shift, P)


def residual_map(A, x, b, layout):
    """Per-pixel residual ``Lambda_res`` of eq. (3.25), for eq. (3.26).

    Our reading of (3.25): in terms of the normal equations (3.19),
    ``Lambda_res = |A^T (A x - b)| / Lambda_rel`` element-wise, with the
    total relative residual ``Lambda_rel = ||A^T (A x - b)|| / ||A^T b||``.
    So ``||Lambda_res||_2 = ||A^T b||``: the map shows how the remaining
    residual is distributed over the unknowns, independent of how far the
    solver went; it is large where the data and the surface model disagree
    (Figure 3.8, lower). Eq. (3.26) then uses ``Sigma_lambda =
    sigma_lambda0^2 / Lambda_res``. When the residual is exactly zero the map
    is 0.

    Parameters
    ----------
    A : (n_rows, n_unknowns) sparse matrix
    x : (n_unknowns,) array
    b : (n_rows,) array
    layout : UnknownLayout

    Returns
    -------
    maps : list of (H, W) float32
        ``Lambda_res`` per main camera, 0 where invisible.
    relative_residual : float
        ``Lambda_rel``.
    """
    r, rel = normal_residual(A, np.asarray(x, dtype=np.float64), np.asarray(b, dtype=np.float64))
    scaled = np.abs(r) / rel if rel > 0 else np.zeros_like(r)
    return layout.to_maps(scaled), rel


def normal_residual_map(system, x):
    """:func:`residual_map` from a :class:`workers.depth.reduction.NormalSystem`:
    ``|N x - A^T b| / Lambda_rel`` per pixel (3.25).

    Returns
    -------
    maps : list of (H, W) float32
    relative_residual : float
    """
    r, rel = system.residual(np.asarray(x, dtype=np.float64))
    scaled = np.abs(r) / rel if rel > 0 else np.zeros_like(r)
    return system.layout.to_maps(scaled), rel
