"""Dense two-view stereo: rectification, SGBM disparity, filtering, matches.

The pipeline for one pair of calibrated views (cameras ``P = K R [I | -C]``,
thesis eq. (2.10)) is

1. :func:`rectify_pair` -- rectifying homographies ``H1``, ``H2`` (original
   -> rectified pixel coordinates) from ``cv2.stereoRectify``, turned so the
   baseline always runs along the rectified x axis with ``x2 = x1 - d``,
   ``d > 0`` (any baseline direction in the original images works),
2. :func:`disparity_range_from_box` (scene bounds known) or
   :func:`coarse_disparity_range` (a downsampled pass with a wide range
   derived from where the optical axes converge) -- the SGBM search range,
3. :func:`sgbm_disparity` in both directions, :func:`left_right_check`,
   :func:`filter_speckles`,
4. :func:`disparity_to_matches` -- back to original pixel coordinates.

:func:`match_views` runs all of it. These matches are the pairwise input of
the fusion (thesis section 3.1, the "disparity maps" ``D_ij``).

Disparity convention everywhere: a rectified disparity map ``d`` lives on the
rectified grid of the first camera; pixel ``(u, v)`` matches ``(u - d, v)`` in
the rectified second view; NaN or ``d <= 0`` is invalid (in
:func:`disparity_to_matches`; the raw SGBM maps here may hold any sign since
the rectified canvases are shifted).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

__all__ = [
    "Rectification",
    "apply_homography",
    "rectify_pair",
    "shift_second_view",
    "warp_to_rectified",
    "disparity_range_from_box",
    "optical_axes_convergence",
    "coarse_disparity_range",
    "sgbm_disparity",
    "sgbm_left_right",
    "left_right_check",
    "filter_speckles",
    "disparity_to_matches",
    "points_in_box",
    "ViewMatches",
    "match_views",
]

_MODES = {
    "sgbm": cv2.StereoSGBM_MODE_SGBM,
    "3way": cv2.StereoSGBM_MODE_SGBM_3WAY,
    "hh": cv2.StereoSGBM_MODE_HH,
    "hh4": cv2.StereoSGBM_MODE_HH4,
}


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


def _rectified_depths_and_disparities(rect, C1, points):
    cam = (np.asarray(points, dtype=np.float64) - np.asarray(C1, dtype=np.float64).reshape(3)) @ rect.R.T
    z = cam[:, 2]
    return z, rect.disparity_of_depth(z)


def disparity_range_from_box(rect, C1, bounds):
    """Disparity range of an axis-aligned world box in a rectified pair.

    Rectified disparity ``d = f B / z + const`` is monotone in the rectified
    depth ``z``, which is affine in the world point, so its extremes over
    the box are at the box corners.

    Parameters
    ----------
    rect : Rectification
    C1 : (3,) array_like
        Centre of the first camera.
    bounds : (2, 3) array_like
        World box ``[min; max]``.

    Returns
    -------
    (dmin, dmax) : tuple of float, or None when part of the box lies behind
    the rectified cameras (the range is then unbounded).
    """
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3), got {bounds.shape}")
    idx = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    corners = bounds[idx, [0, 1, 2]]
    z, d = _rectified_depths_and_disparities(rect, C1, corners)
    if np.any(z <= 0):
        return None
    return float(d.min()), float(d.max())


def optical_axes_convergence(C1, z1, C2, z2):
    """Point nearest to both optical axes ``C_i + s z_i`` (midpoint of the common perpendicular).

    Parameters
    ----------
    C1, C2 : (3,) array_like
        Camera centres.
    z1, z2 : (3,) array_like
        Viewing directions (third rows of ``R``).

    Returns
    -------
    X : (3,) ndarray or None
        None when the axes are (nearly) parallel or meet behind a camera.
    """
    C1 = np.asarray(C1, dtype=np.float64).reshape(3)
    C2 = np.asarray(C2, dtype=np.float64).reshape(3)
    a = np.asarray(z1, dtype=np.float64).reshape(3)
    b = np.asarray(z2, dtype=np.float64).reshape(3)
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    w = C1 - C2
    ab = a @ b
    den = 1.0 - ab * ab
    if den < 1e-8:
        return None
    s = (ab * (b @ w) - (a @ w)) / den
    t = ((b @ w) - ab * (a @ w)) / den
    if s <= 0 or t <= 0:
        return None
    return 0.5 * ((C1 + s * a) + (C2 + t * b))


def _num_disparities(dmin, dmax):
    lo = int(np.floor(dmin))
    n = int(np.ceil(dmax)) - lo + 1
    n = max(16, 16 * int(np.ceil(n / 16)))
    return lo, n


def sgbm_disparity(left, right, *, min_disparity, num_disparities, block_size=5, uniqueness_ratio=10,
                   mode="3way", disp12_max_diff=-1, pre_filter_cap=63):
    """Sub-pixel SGBM disparity of a rectified pair (``cv2.StereoSGBM``).

    ``P1 = 8 c b^2`` and ``P2 = 32 c b^2`` for ``c`` channels and block size
    ``b``. No speckle filtering inside (see :func:`filter_speckles`). The
    images are padded so that no column is lost to the search range.

    Parameters
    ----------
    left, right : (H, W) or (H, W, 3) uint8 ndarray
        Rectified images; ``left[v, u]`` matches ``right[v, u - d]``.
    min_disparity : int
        Smallest disparity searched (may be negative).
    num_disparities : int
        Size of the search range, a positive multiple of 16.
    block_size : int
        Odd matching window size.
    uniqueness_ratio : int
        Percent margin of the best over the second best cost.
    mode : {"3way", "sgbm", "hh", "hh4"}
    disp12_max_diff : int
        cv2's internal left-right check (-1: off).

    Returns
    -------
    disparity : (H, W) float32 ndarray
        Disparity with 1/16 px resolution, NaN where invalid.
    """
    left = np.asarray(left)
    right = np.asarray(right)
    if left.shape != right.shape or left.ndim not in (2, 3) or left.dtype != np.uint8 or right.dtype != np.uint8:
        raise ValueError(f"left and right must be uint8 images of one shape, got {left.shape} {left.dtype} "
                         f"and {right.shape} {right.dtype}")
    num_disparities = int(num_disparities)
    if num_disparities <= 0 or num_disparities % 16:
        raise ValueError(f"num_disparities must be a positive multiple of 16, got {num_disparities}")
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size must be odd and positive, got {block_size}")
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {sorted(_MODES)}, got {mode!r}")
    min_disparity = int(min_disparity)
    channels = 1 if left.ndim == 2 else left.shape[2]
    matcher = cv2.StereoSGBM_create(
        minDisparity=min_disparity,
        numDisparities=num_disparities,
        blockSize=int(block_size),
        P1=8 * channels * block_size**2,
        P2=32 * channels * block_size**2,
        disp12MaxDiff=int(disp12_max_diff),
        preFilterCap=int(pre_filter_cap),
        uniquenessRatio=int(uniqueness_ratio),
        speckleWindowSize=0,
        speckleRange=0,
        mode=_MODES[mode],
    )
    max_d = min_disparity + num_disparities - 1
    pad = max(max_d, -min_disparity, 0) + block_size
    width = left.shape[1]
    pads = ((0, 0), (pad, pad)) + (((0, 0),) if left.ndim == 3 else ())
    raw = matcher.compute(np.pad(left, pads), np.pad(right, pads))[:, pad:pad + width]
    disp = raw.astype(np.float32) / 16.0
    disp[raw < min_disparity * 16] = np.nan
    return disp


def sgbm_left_right(left, right, **kwargs):
    """SGBM disparities of both views of a rectified pair.

    The right view's map comes from matching the mirrored images
    (``right`` flipped as the left image): pixel ``(u, v)`` of ``right``
    matches ``(u + dR, v)`` of ``left``.

    Returns
    -------
    dL, dR : (H, W) float32 ndarray
        Same disparity sign convention, NaN invalid. ``kwargs`` go to
        :func:`sgbm_disparity`.
    """
    dL = sgbm_disparity(left, right, **kwargs)
    dR = sgbm_disparity(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), **kwargs)
    return dL, np.ascontiguousarray(dR[:, ::-1])


def left_right_check(disp_left, disp_right, *, max_diff=1.0):
    """Keep disparities the right view confirms (left-right consistency).

    Pixel ``(u, v)`` with disparity ``d`` is kept when the right view's
    disparity at ``(round(u - d), v)`` differs from ``d`` by at most
    ``max_diff``.

    Parameters
    ----------
    disp_left, disp_right : (H, W) array_like
        Disparities of the left and right rectified views (NaN invalid),
        both with ``u_right = u_left - d``.
    max_diff : float
        Tolerance in pixels.

    Returns
    -------
    disparity : (H, W) float32 ndarray
        ``disp_left`` with inconsistent pixels set to NaN.
    """
    dl = np.asarray(disp_left, dtype=np.float32)
    dr = np.asarray(disp_right, dtype=np.float32)
    if dl.ndim != 2 or dl.shape != dr.shape:
        raise ValueError(f"disp_left and disp_right must be 2-D of one shape, got {dl.shape} and {dr.shape}")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    h, w = dl.shape
    u = np.arange(w, dtype=np.float32)[None, :]
    with np.errstate(invalid="ignore"):
        ur = np.rint(u - dl)
    inside = np.isfinite(ur) & (ur >= 0) & (ur <= w - 1)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    other = np.full((h, w), np.nan, dtype=np.float32)
    other[inside] = dr[rows[inside], ur[inside].astype(np.intp)]
    with np.errstate(invalid="ignore"):
        ok = inside & (np.abs(dl - other) <= max_diff)
    return np.where(ok, dl, np.float32(np.nan)).astype(np.float32)


def filter_speckles(disparity, *, max_size=100, max_diff=1.0):
    """Remove small connected blobs of disparity (``cv2.filterSpeckles``).

    Neighbouring pixels belong to one blob when their disparities differ by
    at most ``max_diff``; blobs of at most ``max_size`` pixels become NaN.

    Parameters
    ----------
    disparity : (H, W) array_like
        NaN invalid; values must lie within +-2047.
    max_size : int
        Largest blob (pixels) that is removed.
    max_diff : float
        Disparity step (pixels) that still connects neighbours.

    Returns
    -------
    disparity : (H, W) float32 ndarray
    """
    d = np.asarray(disparity, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D, got shape {d.shape}")
    if max_size < 0:
        raise ValueError(f"max_size must be >= 0, got {max_size}")
    valid = np.isfinite(d)
    if valid.any() and np.abs(d[valid]).max() > 2047:
        raise ValueError("disparity values must lie within +-2047 for filter_speckles")
    sentinel = -32768
    fixed = np.full(d.shape, sentinel, dtype=np.int16)
    fixed[valid] = np.rint(d[valid] * 16).astype(np.int16)
    cv2.filterSpeckles(fixed, sentinel, int(max_size), int(round(max_diff * 16)))
    return np.where(fixed == sentinel, np.float32(np.nan), d).astype(np.float32)


def disparity_to_matches(disparity, H1, H2, *, shape1=None, shape2=None, mask=None):
    """Turn a rectified disparity map into matches in original pixel coordinates.

    Rectified pixel ``(u, v)`` of view 1 with disparity ``d`` matches
    ``(u - d, v)`` of view 2; both are mapped back with ``H1^-1`` and
    ``H2^-1``.

    Parameters
    ----------
    disparity : (h, w) array_like
        On the rectified grid of view 1; NaN or ``d <= 0`` is invalid.
    H1, H2 : (3, 3) array_like
        Original -> rectified pixel homographies of views 1 and 2.
    shape1, shape2 : (int, int), optional
        ``(height, width)`` of the original images; matches falling outside
        either image (beyond the pixel borders) are dropped.
    mask : (h, w) bool array_like, optional
        Only pixels where True are used.

    Returns
    -------
    x1, x2 : (N, 2) float64 ndarray
        Matched pixels in the original images, row-major order of ``(v, u)``.
    """
    d = np.asarray(disparity, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D, got shape {d.shape}")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != d.shape:
            raise ValueError(f"mask must have the disparity's shape {d.shape}, got {mask.shape}")
        valid &= mask
    v, u = np.nonzero(valid)
    dv = d[v, u]
    r1 = np.stack([u, v], axis=1).astype(np.float64)
    r2 = np.stack([u - dv, v], axis=1)
    x1 = apply_homography(np.linalg.inv(np.asarray(H1, dtype=np.float64)), r1)
    x2 = apply_homography(np.linalg.inv(np.asarray(H2, dtype=np.float64)), r2)
    keep = np.all(np.isfinite(x1), axis=1) & np.all(np.isfinite(x2), axis=1)
    for x, shape, name in ((x1, shape1, "shape1"), (x2, shape2, "shape2")):
        if shape is None:
            continue
        if len(shape) < 2:
            raise ValueError(f"{name} must be (height, width), got {shape!r}")
        hh, ww = int(shape[0]), int(shape[1])
        keep &= (x[:, 0] >= -0.5) & (x[:, 1] >= -0.5) & (x[:, 0] <= ww - 0.5) & (x[:, 1] <= hh - 0.5)
    return x1[keep], x2[keep]


def points_in_box(points, bounds, *, margin=0.0):
    """Which ``(N, 3)`` points lie in the ``(2, 3)`` box ``[min; max]`` grown by ``margin`` x its size."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    bounds = np.asarray(bounds, dtype=np.float64)
    if bounds.shape != (2, 3):
        raise ValueError(f"bounds must have shape (2, 3), got {bounds.shape}")
    grow = margin * (bounds[1] - bounds[0])
    return np.all((points >= bounds[0] - grow) & (points <= bounds[1] + grow), axis=1)


def _rectified_points(rect, C1, u, v, d):
    """World points of rectified pixels ``(u, v)`` of view 1 with disparities ``d``.

    In the rectified pair ``z = f B / (d - (K1[0, 2] - K2[0, 2]))`` and
    ``X = C1 + z R^T K1^-1 (u, v, 1)^T`` (eq. (2.5) for the rectified camera).
    """
    dd = np.asarray(d, dtype=np.float64) - (rect.K1[0, 2] - rect.K2[0, 2])
    with np.errstate(divide="ignore"):
        z = rect.K1[0, 0] * rect.baseline / dd
    K = rect.K1
    xn = (u - K[0, 2]) / K[0, 0] * z  # rectified camera frame (x, y, z); K1 has no skew
    yn = (v - K[1, 2]) / K[1, 1] * z
    R = rect.R
    C1 = np.asarray(C1, dtype=np.float64).reshape(3)
    return np.stack([C1[k] + R[0, k] * xn + R[1, k] * yn + R[2, k] * z for k in range(3)], axis=1)


def _inside_images(disparity, rect, shape1, shape2):
    """Pixels with a positive disparity whose both ends map inside the original images."""
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(disparity) & (disparity > 0)
    v, u = np.nonzero(ok)
    good = np.ones(len(u), dtype=bool)
    for H, du, (hh, ww) in ((rect.H1, 0.0, shape1), (rect.H2, disparity[v, u], shape2)):
        x = apply_homography(np.linalg.inv(H), np.stack([u - du, v], axis=1).astype(np.float64))
        good &= (x[:, 0] >= -0.5) & (x[:, 1] >= -0.5) & (x[:, 0] <= ww - 0.5) & (x[:, 1] <= hh - 0.5)
    ok[v[~good], u[~good]] = False
    return ok


def _sample_mask(mask, x):
    """mask[round(y), round(x)] for (N, 2) points, False outside."""
    h, w = mask.shape
    c = np.rint(x).astype(np.intp)
    inside = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < w) & (c[:, 1] < h)
    out = np.zeros(len(x), dtype=bool)
    out[inside] = mask[c[inside, 1], c[inside, 0]]
    return out


def _filtered_disparity(left, right, dmin, dmax, *, block_size, uniqueness_ratio, mode, lr_max_diff,
                        speckle_size, speckle_diff):
    lo, n = _num_disparities(dmin, dmax)
    dL, dR = sgbm_left_right(left, right, min_disparity=lo, num_disparities=n, block_size=block_size,
                             uniqueness_ratio=uniqueness_ratio, mode=mode)
    d = left_right_check(dL, dR, max_diff=lr_max_diff)
    if speckle_size > 0:
        d = filter_speckles(d, max_size=speckle_size, max_diff=speckle_diff)
    return d, (lo, lo + n - 1)


def coarse_disparity_range(left, right, wide_range, *, mask=None, scale=4, block_size=5,
                           uniqueness_ratio=10, mode="3way", percentiles=(1.0, 99.0), min_valid=0.002):
    """Disparity range from a downsampled SGBM pass over a wide range.

    Parameters
    ----------
    left, right : (h, w[, 3]) uint8 ndarray
        Rectified images.
    wide_range : (float, float)
        Full-resolution disparity interval to search at coarse scale.
    mask : (h, w) bool ndarray, optional
        Rectified foreground of the left view; only its pixels vote.
    scale : int
        Downsampling factor.
    percentiles : (float, float)
        Robust extremes of the coarse disparities that are kept.
    min_valid : float
        Fraction of coarse pixels that must be valid; else None is returned.

    Returns
    -------
    (dmin, dmax) in full-resolution pixels, or None.
    """
    if scale < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    lo, hi = wide_range
    if not hi > lo:
        raise ValueError(f"wide_range must be increasing, got {wide_range!r}")
    h, w = left.shape[:2]
    size = (max(1, int(round(w / scale))), max(1, int(round(h / scale))))
    sl = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
    sr = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
    sx = size[0] / w
    d, _ = _filtered_disparity(sl, sr, lo * sx, hi * sx, block_size=block_size, uniqueness_ratio=uniqueness_ratio,
                               mode=mode, lr_max_diff=1.0, speckle_size=max(4, (size[0] * size[1]) // 2000),
                               speckle_diff=1.0)
    valid = np.isfinite(d)
    if mask is not None:
        m = cv2.resize(np.asarray(mask, dtype=np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
        valid &= m
    if valid.sum() < max(10, min_valid * d.size):
        return None
    p_lo, p_hi = np.percentile(d[valid], percentiles)
    return float(p_lo / sx), float(p_hi / sx)


@dataclass(frozen=True)
class ViewMatches:
    """Result of :func:`match_views`.

    Attributes
    ----------
    x1, x2 : (N, 2) float64 ndarray
        Matches in original pixel coordinates.
    rect : Rectification
        Rectification used (``H2`` includes the disparity shift).
    disparity : (h, w) float32 ndarray
        Final rectified disparity of view 1 (NaN invalid), ``u2 = u1 - d``.
    disparity_range : (int, int)
        Range searched by SGBM, in the disparity of ``rect``.
    range_source : str
        "bounds", "coarse" or "wide".
    """

    x1: np.ndarray = field(repr=False)
    x2: np.ndarray = field(repr=False)
    rect: Rectification
    disparity: np.ndarray = field(repr=False)
    disparity_range: tuple[int, int]
    range_source: str


def match_views(image1, image2, K1, R1, C1, K2, R2, C2, *, bounds=None, foreground1=None, foreground2=None,
                block_size=5, uniqueness_ratio=10, mode="3way", lr_max_diff=1.0, speckle_size=None,
                speckle_diff=1.0, margin=8.0, coarse_scale=4, wide_depth_factor=2.0, box_margin=0.05):
    """Dense matches between two calibrated views (rectify, SGBM, LR check, speckles, map back).

    Parameters
    ----------
    image1, image2 : (H_i, W_i, 3) or (H_i, W_i) uint8 ndarray
    K1, R1, C1, K2, R2, C2 : cameras ``P = K R [I | -C]``.
    bounds : (2, 3) array_like, optional
        World box of the scene; sets the disparity search range. Without it
        a coarse pass at ``1/coarse_scale`` resolution searches the
        disparities of depths ``z0 / wide_depth_factor .. z0 *
        wide_depth_factor`` around the optical axes' convergence ``z0``.
    foreground1, foreground2 : (H_i, W_i) bool ndarray, optional
        Only matches with both ends on foreground pixels are kept (e.g. not
        on Middlebury's black background).
    block_size, uniqueness_ratio, mode : see :func:`sgbm_disparity`.
    lr_max_diff : float
        Left-right tolerance (pixels).
    speckle_size : int, optional
        Largest speckle removed; default ``area / 3000`` of the rectified image.
    speckle_diff : float
        Speckle connectivity step, pixels.
    margin : float
        Pixels added on both ends of the disparity range.
    box_margin : float or None
        With ``bounds``: matches whose triangulated point lies outside the
        box grown by this fraction of its size on every side are dropped
        (None: keep them).

    Returns
    -------
    ViewMatches
    """
    image1, image2 = _check_images(image1, image2, foreground1, foreground2)
    size1 = (image1.shape[1], image1.shape[0])
    size2 = (image2.shape[1], image2.shape[0])
    rect = rectify_pair(K1, R1, C1, K2, R2, C2, size1, size2)
    C1 = np.asarray(C1, dtype=np.float64).reshape(3)
    C2 = np.asarray(C2, dtype=np.float64).reshape(3)
    sgbm = {"block_size": block_size, "uniqueness_ratio": uniqueness_ratio, "mode": mode}
    drange = None if bounds is None else disparity_range_from_box(rect, C1, bounds)
    source = "bounds"
    if drange is None:
        wide = _wide_disparity_range(rect, C1, R1, C2, R2, wide_depth_factor)
        drange = _coarse_or_wide_range(rect, image1, image2, foreground1, wide, coarse_scale, sgbm)
        source = "coarse" if drange is not None else "wide"
        drange = wide if drange is None else drange
    dmin, dmax = drange[0] - margin, drange[1] + margin
    # shift so the search starts at 0 (the canvas of view 2 moves; matches do not)
    shift = float(np.floor(dmin)) - 1.0
    rect = shift_second_view(rect, shift)
    left = warp_to_rectified(image1, rect.H1, rect.size)
    right = warp_to_rectified(image2, rect.H2, rect.size)
    if speckle_size is None:
        speckle_size = max(10, (rect.size[0] * rect.size[1]) // 3000)
    d, searched = _filtered_disparity(left, right, dmin - shift, dmax - shift, lr_max_diff=lr_max_diff,
                                      speckle_size=speckle_size, speckle_diff=speckle_diff, **sgbm)
    d = _valid_disparity(d, rect, C1, image1.shape[:2], image2.shape[:2], bounds, box_margin)
    x1, x2 = disparity_to_matches(d, rect.H1, rect.H2)
    keep = np.ones(len(x1), dtype=bool)
    if foreground1 is not None:
        keep &= _sample_mask(np.asarray(foreground1, bool), x1)
    if foreground2 is not None:
        keep &= _sample_mask(np.asarray(foreground2, bool), x2)
    return ViewMatches(x1[keep], x2[keep], rect, d, (int(searched[0] + shift), int(searched[1] + shift)), source)


def _check_images(image1, image2, foreground1, foreground2):
    """The two images as arrays, after checking dtypes and shapes (foreground masks: the images' shape)."""
    image1 = np.asarray(image1)
    image2 = np.asarray(image2)
    for name, img in (("image1", image1), ("image2", image2)):
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise ValueError(f"{name} must be a uint8 (H, W[, 3]) image, got {img.shape} {img.dtype}")
    if image1.ndim != image2.ndim:
        raise ValueError("image1 and image2 must both be colour or both grey")
    for name, fg, img in (("foreground1", foreground1, image1), ("foreground2", foreground2, image2)):
        if fg is not None and np.shape(fg) != img.shape[:2]:
            raise ValueError(f"{name} must have shape {img.shape[:2]}, got {np.shape(fg)}")
    return image1, image2


def _wide_disparity_range(rect, C1, R1, C2, R2, wide_depth_factor):
    """Disparities of the depths ``z0 / wide_depth_factor .. z0 * wide_depth_factor`` around the optical
    axes' convergence ``z0``; from 2 baselines to infinity when the axes do not converge in front."""
    X0 = optical_axes_convergence(C1, np.asarray(R1)[2], C2, np.asarray(R2)[2])
    if X0 is not None:
        z0 = float(((X0 - C1) @ rect.R.T)[2])
    if X0 is None or not z0 > 0:
        return (float(rect.disparity_of_depth(1e12)), float(rect.disparity_of_depth(2.0 * rect.baseline)))
    return (float(rect.disparity_of_depth(z0 * wide_depth_factor)), float(rect.disparity_of_depth(z0 / wide_depth_factor)))


def _coarse_or_wide_range(rect, image1, image2, foreground1, wide, coarse_scale, sgbm):
    """The disparity range a coarse pass over ``wide`` finds (widened by 10 % on both ends), or None."""
    # bring the wide range near zero to keep the padded canvases small
    r0 = shift_second_view(rect, wide[0])
    left = warp_to_rectified(image1, r0.H1, r0.size)
    right = warp_to_rectified(image2, r0.H2, r0.size)
    fgr = None if foreground1 is None else warp_to_rectified(np.asarray(foreground1, bool), r0.H1, r0.size,
                                                             interpolation="nearest")
    coarse = coarse_disparity_range(left, right, (0.0, wide[1] - wide[0]), mask=fgr, scale=coarse_scale, **sgbm)
    if coarse is None:
        return None
    drange = (coarse[0] + wide[0], coarse[1] + wide[0])
    extra = 0.1 * (drange[1] - drange[0])
    return (drange[0] - extra, drange[1] + extra)


def _valid_disparity(d, rect, C1, shape1, shape2, bounds, box_margin):
    """``d`` with NaN where a match leaves an image or (with ``bounds`` and ``box_margin``) its
    triangulated point leaves the box grown by ``box_margin``."""
    valid = _inside_images(d, rect, shape1, shape2)
    if bounds is not None and box_margin is not None:
        v, u = np.nonzero(valid)
        out = ~points_in_box(_rectified_points(rect, C1, u, v, d[v, u]), bounds, margin=box_margin)
        valid[v[out], u[out]] = False
    return np.where(valid, d, np.float32(np.nan))
