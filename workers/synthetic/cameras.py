"""Camera rigs of the synthetic scenes: cameras on an arc or at given orbit positions, looking at a target.

Cameras are ``(K, R, C)`` with ``P = K R [I | -C]`` (thesis eq. (2.10)); the
image y axis points down.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["look_at", "arc_cameras", "orbit_cameras"]


def look_at(C, target, *, up=(0.0, 0.0, 1.0)):
    """Rotation ``R`` (world to camera) of a camera at ``C`` looking at ``target``; image y points down.

    Returns
    -------
    R : (3, 3) ndarray, rows = camera x (right), y (down), z (forward) in world coordinates.
    """
    C = np.asarray(C, float).reshape(3)
    z = np.asarray(target, float).reshape(3) - C
    if np.linalg.norm(z) == 0:
        raise ValueError("target must differ from C")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-12:
        raise ValueError("up must not be parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def arc_cameras(target, distance, elevation_deg, num_cameras, *, width=640, height=480, focal=None,
                baseline_angle_deg=10.0, centre_azimuth_deg=-90.0):
    """Cameras on a horizontal arc around ``target``, all looking at it.

    Neighbours are separated so that the angle between their rays at
    ``target`` (the triangulation angle, thesis 3.2) is ``baseline_angle_deg``.

    Returns
    -------
    cameras : list of (K, R, C), K (3, 3), R (3, 3), C (3,)
    """
    if num_cameras < 1:
        raise ValueError(f"num_cameras must be >= 1, got {num_cameras}")
    K = _intrinsics(width, height, focal)
    e = math.radians(elevation_deg)
    half = math.sin(math.radians(baseline_angle_deg) / 2) / math.cos(e)
    if half >= 1:
        raise ValueError(f"baseline_angle_deg {baseline_angle_deg} is impossible at elevation {elevation_deg}")
    step = 2 * math.asin(half)
    target = np.asarray(target, float)
    out = []
    for i in range(num_cameras):
        az = math.radians(centre_azimuth_deg) + (i - (num_cameras - 1) / 2) * step
        C = target + distance * np.array([math.cos(e) * math.cos(az), math.cos(e) * math.sin(az), math.sin(e)])
        out.append((K.copy(), look_at(C, target), C))
    return out


def _intrinsics(width, height, focal):
    """``K`` with the principal point at the image centre; focal length ``1.2 * width`` by default."""
    if width < 2 or height < 2:
        raise ValueError(f"width and height must be >= 2, got {width}x{height}")
    focal = 1.2 * width if focal is None else float(focal)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def orbit_cameras(target, views, *, width=640, height=480, focal=None):
    """Cameras at given azimuths, elevations and distances around ``target``, all looking at it.

    Parameters
    ----------
    target : (3,) point every camera looks at.
    views : sequence of (azimuth_deg, elevation_deg, distance)
        Camera ``i`` sits at ``target + distance (cos e cos a, cos e sin a, sin e)``.
    width, height : int, image size.
    focal : float, focal length in pixels (default ``1.2 * width``).

    Returns
    -------
    cameras : list of (K, R, C), as :func:`arc_cameras`
    """
    views = np.asarray(views, dtype=np.float64).reshape(-1, 3)
    if len(views) < 1 or np.any(views[:, 2] <= 0) or np.any(np.abs(views[:, 1]) >= 90):
        raise ValueError(f"views must be rows (azimuth, elevation in (-90, 90), distance > 0), got {views.tolist()}")
    K = _intrinsics(width, height, focal)
    target = np.asarray(target, float)
    out = []
    for a, e, dist in views.tolist():
        az, el = math.radians(a), math.radians(e)
        C = target + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        out.append((K.copy(), look_at(C, target), C))
    return out
