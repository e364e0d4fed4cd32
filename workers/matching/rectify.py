"""Rectification of a calibrated view pair (the first step of :mod:`.stereo`).

:func:`rectify_pair` returns the rectifying homographies ``H1``, ``H2`` (original -> rectified
pixel coordinates) from ``cv2.stereoRectify``, turned so the baseline runs along the rectified x
axis with ``x2 = x1 - d``, ``d > 0``; :func:`warp_to_rectified` resamples an image onto that grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

__all__ = ["Rectification", "apply_homography", "rectify_pair", "shift_second_view", "warp_to_rectified"]


@dataclass(frozen=True)
class Rectification:
    """A rectified stereo pair.

    Attributes
    ----------
    H1, H2 : (3, 3) ndarray
        Homographies from original to rectified pixel coordinates of the two
        views (same convention as ``storage.scene.Pair.H1/H2``).
    size : (int, int)
        ``(width, height)`` of both rectified images.
    R : (3, 3) ndarray
        World -> rectified camera rotation shared by both rectified views.
    K1, K2 : (3, 3) ndarray
        Rectified internal matrices (``H_i = K_i R R_i^T K_i_orig^-1``); they
        share the focal length and the principal point's y, and differ in x
        only, so ``d = f * B / z + (K1[0, 2] - K2[0, 2])`` for a point at
        rectified depth ``z``.
    baseline : float
        Distance of the camera centres, world units.
    vertical : bool
        True when cv2.stereoRectify chose a vertical rectification that was
        turned by 90 degrees here.
    """

    H1: np.ndarray = field(repr=False)
    H2: np.ndarray = field(repr=False)
    size: tuple[int, int]
    R: np.ndarray = field(repr=False)
    K1: np.ndarray = field(repr=False)
    K2: np.ndarray = field(repr=False)
    baseline: float
    vertical: bool = False

    def disparity_of_depth(self, z):
        """Rectified disparity of points at rectified depth ``z`` (array_like)."""
        z = np.asarray(z, dtype=np.float64)
        return self.K1[0, 0] * self.baseline / z + (self.K1[0, 2] - self.K2[0, 2])


def _translation(tx, ty):
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def apply_homography(H, points):
    """Map ``(N, 2)`` points by the ``(3, 3)`` homography ``H``; returns ``(N, 2)`` float64."""
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3):
        raise ValueError(f"H must have shape (3, 3), got {H.shape}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {points.shape}")
    x, y = points[:, 0], points[:, 1]
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    out = np.empty_like(points)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[:, 0] = (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w
        out[:, 1] = (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w
    return out


def _check_camera(K, R, C, name):
    K = np.asarray(K, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    C = np.asarray(C, dtype=np.float64).reshape(-1)
    if K.shape != (3, 3) or R.shape != (3, 3) or C.shape != (3,):
        raise ValueError(f"{name}: K, R must be (3, 3) and C (3,), got {K.shape}, {R.shape}, {C.shape}")
    return K, R, C


def _check_size(size, name):
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (width, height), got {size!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"{name} must be positive, got {size!r}")
    return w, h


def rectify_pair(K1, R1, C1, K2, R2, C2, size1, size2, *, max_area_ratio=2.0):
    """Rectifying homographies for two calibrated views, any baseline direction.

    ``cv2.stereoRectify`` gets the pose of camera 2 relative to camera 1,
    ``X_2 = R_rel X_1 + t`` with ``R_rel = R2 R1^T`` and
    ``t = -R2 (C2 - C1)`` (cameras ``P = K R [I | -C]``, eq. (2.10)). It
    returns rotations that make both image planes parallel to the baseline,
    aligning the baseline with the x axis or -- when the baseline runs
    vertically in the images -- with the y axis. The shared rectified
    orientation is then turned about the optical axis by a multiple of
    90 degrees so that the baseline ``R (C2 - C1)`` points along +x: a
    point then appears at ``x2 = x1 - d`` with ``d = f B / z > 0``. Images
    are rotated, never mirrored.

    The rectified focal length is the mean of the original ones, reduced if
    the rectified canvas would exceed ``max_area_ratio`` times the larger
    original image. Rows are cropped to those both views see; each view
    gets its own x offset (tight canvas), which shifts all disparities by
    the constant ``K1[0, 2] - K2[0, 2]``.

    Parameters
    ----------
    K1, R1, C1, K2, R2, C2 : (3, 3), (3, 3), (3,) array_like
        The two cameras.
    size1, size2 : (int, int)
        ``(width, height)`` of the original images.
    max_area_ratio : float, optional
        Bound on the rectified canvas area relative to the original.

    Returns
    -------
    Rectification

    Raises
    ------
    ValueError
        On bad shapes, coincident centres, or views that cannot be rectified
        to a common plane with both images in front (e.g. a baseline along
        the viewing direction, or cameras facing each other).
    """
    K1, R1, C1 = _check_camera(K1, R1, C1, "camera 1")
    K2, R2, C2 = _check_camera(K2, R2, C2, "camera 2")
    w1, h1 = _check_size(size1, "size1")
    w2, h2 = _check_size(size2, "size2")
    if max_area_ratio <= 0:
        raise ValueError(f"max_area_ratio must be positive, got {max_area_ratio}")
    baseline = float(np.linalg.norm(C2 - C1))
    if not baseline > 0:
        raise ValueError("camera centres C1 and C2 coincide: no baseline to rectify")
    R, vertical = _baseline_along_x(_common_orientation(K1, R1, C1, K2, R2, C2, (w1, h1)), C2 - C1)
    Ks, size = _rectified_intrinsics(R, ((K1, R1, (w1, h1)), (K2, R2, (w2, h2))), max_area_ratio)
    Ko = (K1, K2)
    Rs = (R1, R2)
    H = [Ks[i] @ R @ Rs[i].T @ np.linalg.inv(Ko[i]) for i in range(2)]
    return Rectification(H[0], H[1], size, R, Ks[0], Ks[1], baseline, bool(vertical))


def _common_orientation(K1, R1, C1, K2, R2, C2, size1):
    """World -> rectified rotation shared by both views, from ``cv2.stereoRectify``.

    The pose of camera 2 relative to camera 1 is ``X_2 = R_rel X_1 + t``,
    ``R_rel = R2 R1^T``, ``t = -R2 (C2 - C1)``; the two rotations it returns
    must agree (same plane, same axes), else their nearest common rotation is
    taken.
    """
    R_rel = R2 @ R1.T
    t = -R2 @ (C2 - C1)
    zero = np.zeros(5)
    r1, r2, _, _, _, _, _ = cv2.stereoRectify(K1, zero, K2, zero, size1, R_rel, t.reshape(3, 1), flags=0, alpha=-1)
    Rw = r1 @ R1
    Rw2 = r2 @ R2
    if np.max(np.abs(Rw - Rw2)) > 1e-6:
        u, _, vt = np.linalg.svd(Rw + Rw2)
        Rw = u @ vt
    return Rw


def _baseline_along_x(Rw, baseline_vector):
    """``Rw`` turned about the optical axis by a multiple of 90 degrees so that ``R (C2 - C1)`` points
    along +x; returns ``(R, vertical)``, ``vertical`` when the turn is +-90 degrees."""
    b = Rw @ baseline_vector
    vertical = abs(b[1]) > abs(b[0])
    if vertical:
        s = np.sign(b[1])
        M = np.array([[0.0, s, 0.0], [-s, 0.0, 0.0], [0.0, 0.0, 1.0]])  # +-90 deg about z
    else:
        s = np.sign(b[0])
        M = np.diag([s, s, 1.0])  # identity or 180 deg about z
    R = M @ Rw
    if np.linalg.det(R) < 0:  # pragma: no cover - stereoRectify returns rotations
        raise ValueError("rectification is not a rotation")
    return R, vertical


def _rectified_intrinsics(R, views, max_area_ratio):
    """Rectified ``K1``, ``K2`` and the canvas ``(width, height)`` for the rectified orientation ``R``.

    ``views`` are ``(K, R_i, (w, h))`` of the two cameras. The focal length is
    the mean of the original ones, reduced if the canvas would exceed
    ``max_area_ratio`` times the larger original image; rows are cropped to
    those both views see, each view gets its own x offset.
    """
    (K1, _, (w1, h1)), (K2, _, (w2, h2)) = views
    f = float(np.mean([K1[0, 0], K1[1, 1], K2[0, 0], K2[1, 1]]))
    corners = []
    for (K, Ri, (w, h)), name in zip(views, ("camera 1", "camera 2")):
        A = R @ Ri.T @ np.linalg.inv(K)  # original pixel -> rectified ray
        c = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [w - 0.5, h - 0.5, 1], [-0.5, h - 0.5, 1]]).T
        rays = A @ c
        if np.any(rays[2] <= 1e-9 * np.abs(rays).max()):
            raise ValueError(f"{name}: image does not lie in front of the rectified plane (views too verged)")
        corners.append(rays[:2] / rays[2])  # normalised rectified coords of the image corners
    lo = [c.min(axis=1) for c in corners]
    hi = [c.max(axis=1) for c in corners]
    y_lo = max(lo[0][1], lo[1][1])
    y_hi = min(hi[0][1], hi[1][1])
    if not y_hi > y_lo:
        raise ValueError("the two views share no rectified rows")
    width_n = max(hi[0][0] - lo[0][0], hi[1][0] - lo[1][0])
    area = (f * width_n) * (f * (y_hi - y_lo))
    limit = max_area_ratio * max(w1 * h1, w2 * h2)
    if area > limit:
        f *= float(np.sqrt(limit / area))
    width = int(np.ceil(f * width_n))
    height = int(np.ceil(f * (y_hi - y_lo)))
    # rectified pixel u = f x_n - f lo_x - 0.5, so the extreme corner sits on a pixel border
    Ks = [np.array([[f, 0.0, -f * lo[i][0] - 0.5], [0.0, f, -f * y_lo - 0.5], [0.0, 0.0, 1.0]]) for i in range(2)]
    return Ks, (width, height)


def shift_second_view(rect, shift):
    """Translate the second rectified view by ``shift`` px in x.

    Disparities ``d = u1 - u2`` become ``d - shift``; matches in original
    pixels are unchanged. Used to bring a disparity range near zero.
    """
    shift = float(shift)
    T = _translation(shift, 0.0)
    K2 = T @ rect.K2
    return replace(rect, H2=T @ rect.H2, K2=K2)


def warp_to_rectified(image, H, size, *, interpolation="linear"):
    """Resample an image onto the rectified grid: ``cv2.warpPerspective(image, H, size)``.

    Parameters
    ----------
    image : (H, W) or (H, W, C) ndarray
    H : (3, 3) array_like
        Original -> rectified pixel homography.
    size : (int, int)
        Rectified ``(width, height)``.
    interpolation : {"linear", "nearest"}

    Returns
    -------
    rectified : (height, width[, C]) ndarray, zero outside the source image.
    """
    flags = {"linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST}.get(interpolation)
    if flags is None:
        raise ValueError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    image = np.asarray(image)
    src = image.astype(np.uint8) if image.dtype == bool else image
    out = cv2.warpPerspective(src, np.asarray(H, dtype=np.float64), _check_size(size, "size"), flags=flags,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(bool) if image.dtype == bool else out
