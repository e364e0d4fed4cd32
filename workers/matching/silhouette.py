"""Object silhouettes on a dark background (the Middlebury multi-view recipe).

The Middlebury multi-view images show the object on a near-black
background. Its evaluation recipe: threshold the colour values (0..1) at
0.19, dilate by 10 px, erode by 7 px. Here a pixel is foreground when its
brightest channel exceeds the threshold, i.e. background pixels are dark in
every channel.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["foreground_mask", "silhouette_mask", "silhouette_consistency", "dark_backdrop"]


def _disk(radius):
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def foreground_mask(image, *, threshold=0.19):
    """Pixels brighter than ``threshold`` (0..1 scale) in at least one channel.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8 ndarray
    threshold : float
        In ``[0, 1)``, relative to 255.

    Returns
    -------
    mask : (H, W) bool ndarray
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image must be a uint8 (H, W[, C]) array, got {image.shape} {image.dtype}")
    if not 0.0 <= threshold < 1.0:
        raise ValueError(f"threshold must be in [0, 1), got {threshold}")
    bright = image if image.ndim == 2 else image.max(axis=2)
    return bright > threshold * 255.0


def dark_backdrop(image, *, threshold=0.22, border=0.04, min_share=0.9, max_median=0.06):
    """Whether an image shows its object on a uniform near-black backdrop (the Middlebury set-up).

    Only the image's border is looked at (a frame ``border`` of the shorter
    side wide, at least 2 px): it is a backdrop when at least ``min_share``
    of its pixels are darker than ``threshold`` in every channel and its
    median brightest channel is at most ``max_median``. On the Middlebury
    temple and dino views the frame is 96.5 to 100 % below 0.22 with a median
    of 0 to 0.01; an ordinary photo whose frame holds a dark but lit surface
    has a median well above 0.06, or a lighter part of the frame.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8 ndarray
    threshold, border, min_share, max_median : float
        On the 0..1 scale of the colour values, except ``border`` (a share of
        the shorter side) and ``min_share`` (a share of the frame's pixels).

    Returns
    -------
    bool
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"image must be a uint8 (H, W[, C]) array, got {image.shape} {image.dtype}")
    bright = (image if image.ndim == 2 else image.max(axis=2)).astype(np.float64) / 255.0
    h, w = bright.shape
    b = max(2, int(border * min(h, w)))
    if 2 * b >= min(h, w):
        return False
    frame = np.concatenate([bright[:b].ravel(), bright[-b:].ravel(), bright[b:-b, :b].ravel(), bright[b:-b, -b:].ravel()])
    return bool(np.mean(frame < threshold) >= min_share and np.median(frame) <= max_median)


def silhouette_mask(image, *, threshold=0.19, dilate=10, erode=7):
    """Middlebury silhouette: threshold, dilate by ``dilate`` px, erode by ``erode`` px (disks).

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8 ndarray
    threshold : float
        See :func:`foreground_mask`.
    dilate, erode : int
        Radii (pixels) of the disk structuring elements, >= 0.

    Returns
    -------
    mask : (H, W) bool ndarray
    """
    if dilate < 0 or erode < 0:
        raise ValueError(f"dilate and erode must be >= 0, got {dilate} and {erode}")
    mask = foreground_mask(image, threshold=threshold).astype(np.uint8)
    if dilate:
        mask = cv2.dilate(mask, _disk(int(dilate)), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    if erode:
        mask = cv2.erode(mask, _disk(int(erode)), borderType=cv2.BORDER_CONSTANT, borderValue=1)
    return mask.astype(bool)


def silhouette_consistency(vertices, cameras, masks):
    """Share of points that lie inside the silhouette in every view that sees them.

    A view "sees" a point when the point is in front of it and projects
    (rounded to the nearest pixel, thesis 3.3.1) inside its image; occlusion
    is not considered. A point seen by no view does not count. Points that
    leave a silhouette somewhere are floaters or background (issue 5, 5).

    Parameters
    ----------
    vertices : (N, 3) array_like
        World points.
    cameras : sequence of (K, R, C)
        ``P = K R [I | -C]``, one per mask; (3, 3), (3, 3), (3,).
    masks : sequence of (H, W) array_like of bool
        Silhouettes (e.g. :func:`silhouette_mask`), True on the object.

    Returns
    -------
    dict
        ``share`` (float, NaN when no point is seen), ``seen`` points seen by
        at least one view, ``inside`` of those inside every silhouette that
        sees them, ``views_per_point`` mean number of views seeing a seen point.
    """
    X = np.asarray(vertices, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"vertices must have shape (N, 3), got {X.shape}")
    cameras, masks = list(cameras), list(masks)
    if len(cameras) != len(masks):
        raise ValueError(f"cameras and masks must pair up, got {len(cameras)} cameras and {len(masks)} masks")
    seen = np.zeros(len(X), np.int32)
    outside = np.zeros(len(X), bool)
    for k, ((K, R, C), mask) in enumerate(zip(cameras, masks)):
        mask = np.asarray(mask, dtype=bool)
        if mask.ndim != 2:
            raise ValueError(f"masks[{k}] must be (H, W), got {mask.shape}")
        H, W = mask.shape
        xc = (X - np.asarray(C, dtype=np.float64).reshape(1, 3)) @ np.asarray(R, dtype=np.float64).T
        front = xc[:, 2] > 0
        x = xc @ np.asarray(K, dtype=np.float64).T
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(x[:, 0] / x[:, 2])
            v = np.rint(x[:, 1] / x[:, 2])
        inside_image = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        ui = u[inside_image].astype(np.int64)
        vi = v[inside_image].astype(np.int64)
        seen[inside_image] += 1
        out_k = np.zeros(len(X), bool)
        out_k[inside_image] = ~mask[vi, ui]
        outside |= out_k
    n_seen = int(np.count_nonzero(seen))
    inside = int(np.count_nonzero((seen > 0) & ~outside))
    return {
        "share": inside / n_seen if n_seen else float("nan"),
        "seen": n_seen,
        "inside": inside,
        "views_per_point": float(seen[seen > 0].mean()) if n_seen else 0.0,
    }
