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

__all__ = ["foreground_mask", "silhouette_mask"]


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
