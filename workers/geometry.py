"""Projective geometry of the thesis, section 2.1.1.

Conventions (thesis eq. (2.10)): a camera is ``P = K R [I | -C]``. A world
point ``X`` projects to ``lambda * (u, v, 1)^T = P (X, 1)^T`` (eq. (2.1)), so
``lambda`` is the z-depth of ``X`` in the camera frame. Pixel coordinates run
x right, y down, with the centre of the top-left pixel at (0, 0).

Every function here is a pure array kernel: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "projection_matrix",
    "project",
    "back_project",
    "triangulate",
    "fundamental_matrix",
    "epipolar_distance",
    "triangulation_angle",
    "camera_centre_from_extrinsics",
    "up_rotation",
]


def _as_points(points, dim, name):
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {points.shape}")
    return points


def projection_matrix(K, R, C):
    """Camera matrix ``P = K R [I | -C]``, eq. (2.10).

    Parameters
    ----------
    K : (3, 3) array_like
        Internal parameters.
    R : (3, 3) array_like
        Rotation, world to camera.
    C : (3,) array_like
        Camera centre in world coordinates.

    Returns
    -------
    P : (3, 4) ndarray
    """
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64).reshape(3)
    return K @ R @ np.hstack([np.eye(3), -C[:, None]])


def camera_centre_from_extrinsics(R, t):
    """Centre ``C = -R^T t`` of a camera given as ``P = K [R | t]``."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return -R.T @ t


def project(K, R, C, points):
    """Project world points into a camera, eq. (2.1).

    Parameters
    ----------
    K, R, C : camera, see :func:`projection_matrix`.
    points : (N, 3) array_like
        World points.

    Returns
    -------
    pixels : (N, 2) ndarray
        Image coordinates (x right, y down).
    depth : (N,) ndarray
        z-depth ``lambda`` in the camera frame; negative behind the camera.
    """
    points = _as_points(points, 3, "points")
    R = np.asarray(R, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64).reshape(3)
    cam = (points - C) @ R.T  # camera-frame coordinates
    depth = cam[:, 2]
    homog = cam @ np.asarray(K, dtype=np.float64).T  # lambda (u, v, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = homog[:, :2] / depth[:, None]
    return pixels, depth


def back_project(K, R, C, pixels, depth):
    """Back-projection ``X = C + lambda R^T K^-1 x``, eq. (2.5).

    Parameters
    ----------
    K, R, C : camera, see :func:`projection_matrix`.
    pixels : (N, 2) array_like
        Image coordinates.
    depth : (N,) array_like
        z-depths ``lambda``.

    Returns
    -------
    points : (N, 3) ndarray
        World points.
    """
    pixels = _as_points(pixels, 2, "pixels")
    depth = np.asarray(depth, dtype=np.float64).reshape(-1)
    if depth.shape[0] != pixels.shape[0]:
        raise ValueError(
            f"depth must have one value per pixel: {depth.shape[0]} != {pixels.shape[0]}"
        )
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64).reshape(3)
    homog = np.hstack([pixels, np.ones((pixels.shape[0], 1))])
    rays = np.linalg.solve(K, homog.T).T @ R  # rows: (R^T K^-1 x)^T, z-component 1 in camera frame
    return C + depth[:, None] * rays


def triangulate(P1, P2, x1, x2):
    """Linear (DLT) triangulation of matched pixels in two cameras.

    Each point solves the homogeneous system of eq. (2.1) for both cameras
    in the least-squares sense, after normalising every row.

    Parameters
    ----------
    P1, P2 : (3, 4) array_like
        Camera matrices.
    x1, x2 : (N, 2) array_like
        Matched pixel coordinates.

    Returns
    -------
    points : (N, 3) ndarray
    """
    x1 = _as_points(x1, 2, "x1")
    x2 = _as_points(x2, 2, "x2")
    if x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must have the same shape: {x1.shape} != {x2.shape}")
    P1 = np.asarray(P1, dtype=np.float64)
    P2 = np.asarray(P2, dtype=np.float64)
    A = np.stack(
        [
            x1[:, 0, None] * P1[2] - P1[0],
            x1[:, 1, None] * P1[2] - P1[1],
            x2[:, 0, None] * P2[2] - P2[0],
            x2[:, 1, None] * P2[2] - P2[1],
        ],
        axis=1,
    )  # (N, 4, 4)
    A /= np.linalg.norm(A, axis=2, keepdims=True)
    # inhomogeneous least squares: A[:, :, :3] X = -A[:, :, 3], via the 3x3 normal
    # equations solved in closed form (vectorised Cramer's rule: far faster than a
    # batched SVD, and as exact for points in front of both cameras)
    M = np.einsum("nki,nkj->nij", A[:, :, :3], A[:, :, :3])
    r = -np.einsum("nki,nk->ni", A[:, :, :3], A[:, :, 3])
    c0 = np.cross(M[:, 1], M[:, 2])
    det = np.einsum("ni,ni->n", M[:, 0], c0)
    c1 = np.cross(M[:, 2], M[:, 0])
    c2 = np.cross(M[:, 0], M[:, 1])
    # M is symmetric, so its inverse is [c0 c1 c2] / det
    with np.errstate(divide="ignore", invalid="ignore"):
        return (c0 * r[:, :1] + c1 * r[:, 1:2] + c2 * r[:, 2:3]) / det[:, None]


def fundamental_matrix(K1, R1, C1, K2, R2, C2):
    """Fundamental matrix ``F`` with ``x2^T F x1 = 0`` for cameras 1 and 2."""
    P1 = projection_matrix(K1, R1, C1)
    P2 = projection_matrix(K2, R2, C2)
    e2 = P2 @ np.append(np.asarray(C1, dtype=np.float64), 1.0)
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    F = ex @ P2 @ np.linalg.pinv(P1)
    return F / np.linalg.norm(F)


def epipolar_distance(F, x1, x2):
    """Symmetric epipolar distance in pixels of matches ``x1 <-> x2``.

    The mean of the distance of ``x2`` to the line ``F x1`` and of ``x1`` to
    the line ``F^T x2``.

    Returns
    -------
    distance : (N,) ndarray
    """
    x1 = _as_points(x1, 2, "x1")
    x2 = _as_points(x2, 2, "x2")
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    l2 = h1 @ np.asarray(F).T  # lines in image 2
    l1 = h2 @ np.asarray(F)  # lines in image 1
    num = np.abs(np.sum(h2 * l2, axis=1))
    d2 = num / np.hypot(l2[:, 0], l2[:, 1])
    d1 = num / np.hypot(l1[:, 0], l1[:, 1])
    return 0.5 * (d1 + d2)


def triangulation_angle(C1, C2, points):
    """Angle in degrees at each point between the rays to centres C1 and C2."""
    points = _as_points(points, 3, "points")
    a = np.asarray(C1, dtype=np.float64).reshape(3) - points
    b = np.asarray(C2, dtype=np.float64).reshape(3) - points
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def up_rotation(camera_rotations) -> np.ndarray:
    """Rotation taking the mean camera up vector to +y (glTF's up axis).

    A camera ``P = K R [I | -C]`` has image y down, so its up vector in the
    world is ``-R[1]`` (minus the second row of ``R``). The result is the
    smallest rotation taking the normalised mean of these to ``(0, 1, 0)``
    (Rodrigues' formula; a half turn about x if they point straight down).
    Not a thesis step: it orients exported meshes for glTF's up axis
    (thesis 3.8.5, mesh output).

    Parameters
    ----------
    camera_rotations : (N, 3, 3) array_like
        World-to-camera rotations ``R`` of the cameras, N >= 1.

    Returns
    -------
    rotation : (3, 3) ndarray, float64
        Proper rotation, ``rotation @ up_mean = (0, 1, 0)``.
    """
    R = np.asarray(camera_rotations, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) == 0 or not np.all(np.isfinite(R)):
        raise ValueError(f"camera_rotations must be a finite (N, 3, 3) array with N >= 1, got {R.shape}")
    up = -R[:, 1, :].mean(axis=0)
    norm = np.linalg.norm(up)
    if norm < 1e-9:
        raise ValueError("camera_rotations: the cameras' up vectors cancel out, no mean up direction")
    a, b = up / norm, np.array([0.0, 1.0, 0.0])
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])  # half turn about x
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)
