"""Photographic surface texture for the synthetic renderer (:mod:`workers.synthetic.render`).

A :class:`PhotoMaterial` takes its albedo from a photograph handed in by the
caller (an array; reading the file is the caller's business). The photo is
attached to the world, not to a view: a world point ``X`` on a surface with
normal ``n`` has texture coordinates that depend on ``X`` (and, for the
tri-planar blend, on ``n``) only, so every camera sees the same albedo there
(multi-view consistent, as a painted surface). Pure numpy kernels, no I/O.

Mapping. For the plane normal to world axis ``k`` the two other axes
``(a, b)`` are ``(y, z)``, ``(x, z)`` and ``(x, y)`` for ``k = 0, 1, 2``;
texture coordinates in texels are ``(u, v) = Rot(angle) (X_a, -X_b) / texel
+ offset + shift_k`` (``-X_b``: on walls image rows run down as z goes up;
``shift_k`` decorrelates the three planes). ``projection="x"``, ``"y"`` or
``"z"`` uses one plane for every point (planar projection); ``"triplanar"``
blends the three planes with weights ``|n_k|^sharpness`` (normalised), so an
axis-aligned face takes one plane exactly and a curved surface blends
smoothly. The photo repeats mirrored (period twice its size, continuous at
the seams), so any extent is covered.

Sampling. Bilinear between the four nearest texels. Against aliasing the
photo is kept as a mip pyramid (each level the 2 x 2 box mean of the one
below); with a sample footprint ``s`` (world units per image sample on the
surface) the level ``log2(s / texel)`` is sampled, trilinearly between the
two nearest levels. ``footprint=None`` samples the full-resolution photo.

Contrast. ``contrast`` scales the photo's deviation from its mean colour
(``1`` keeps the photo, ``0.2`` gives a low-texture surface), ``tint``
multiplies the result per channel; the albedo is clipped to ``[0, 1]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["PhotoMaterial", "photo_albedo", "mip_pyramid", "sample_mirrored"]

#: Per-plane texel shifts (fractions of the photo's width and height) for the planes normal to x, y, z.
_PLANE_SHIFT = ((0.37, 0.61), (0.71, 0.29), (0.0, 0.0))
#: In-plane world axes (a, b) of the planes normal to x, y and z.
_PLANE_AXES = ((1, 2), (0, 2), (0, 1))
_PROJECTIONS = {"x": 0, "y": 1, "z": 2}


def mip_pyramid(photo, *, min_size=4):
    """Levels of a mip pyramid: level 0 the photo, each next the 2 x 2 box mean of the one before.

    An odd row or column count drops the last row or column before averaging.
    Levels stop before either side would fall below ``min_size``.

    Parameters
    ----------
    photo : (h, w, 3) array_like of float
    min_size : int

    Returns
    -------
    levels : tuple of (h_l, w_l, 3) float64 ndarrays
    """
    level = np.asarray(photo, dtype=np.float64)
    levels = [level]
    while min(level.shape[:2]) // 2 >= min_size:
        h, w = (level.shape[0] // 2) * 2, (level.shape[1] // 2) * 2
        level = level[:h, :w].reshape(h // 2, 2, w // 2, 2, -1).mean(axis=(1, 3))
        levels.append(level)
    return tuple(levels)


def _mirror(i, n):
    """Mirrored-repeat index: ``0..n-1, n-1..0, 0..`` (period ``2 n``)."""
    i = np.mod(i, 2 * n)
    return np.where(i >= n, 2 * n - 1 - i, i)


def sample_mirrored(image, u, v):
    """Bilinear samples of ``image`` at texel coordinates (u = column, v = row), mirrored repeat.

    Texel ``(i, j)`` has its centre at ``(u, v) = (j, i)``.

    Parameters
    ----------
    image : (h, w, c) ndarray
    u, v : (N,) array_like of float

    Returns
    -------
    values : (N, c) ndarray
    """
    h, w = image.shape[:2]
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    j0 = np.floor(u)
    i0 = np.floor(v)
    fu = (u - j0)[:, None]
    fv = (v - i0)[:, None]
    j0 = j0.astype(np.int64)
    i0 = i0.astype(np.int64)
    ja, jb = _mirror(j0, w), _mirror(j0 + 1, w)
    ia, ib = _mirror(i0, h), _mirror(i0 + 1, h)
    top = image[ia, ja] * (1.0 - fu) + image[ia, jb] * fu
    bottom = image[ib, ja] * (1.0 - fu) + image[ib, jb] * fu
    return top * (1.0 - fv) + bottom * fv


@dataclass(frozen=True, eq=False)
class PhotoMaterial:
    """A surface whose albedo is a photograph mapped onto the world (module docstring).

    Parameters
    ----------
    photo : (h, w, 3) or (h, w) array_like of float in [0, 1]
        The photograph (grey photos are repeated into three channels).
    texel : float
        World units per photo pixel.
    projection : {"triplanar", "x", "y", "z"}
    contrast : float >= 0
        Scale of the deviation from the photo's mean colour.
    tint : (3,) float
        Per-channel factor.
    offset : (2,) float
        Texels added to ``(u, v)``.
    angle_deg : float
        Rotation of the texture within its planes.
    sharpness : float > 0
        Exponent of the tri-planar blend weights.
    source : str
        Where the photo came from (for the record only).
    """

    photo: np.ndarray
    texel: float
    projection: str = "triplanar"
    contrast: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset: tuple[float, float] = (0.0, 0.0)
    angle_deg: float = 0.0
    sharpness: float = 8.0
    source: str = ""
    levels: tuple = field(init=False, repr=False)

    def __post_init__(self):
        photo = np.asarray(self.photo, dtype=np.float64)
        if photo.ndim == 2:
            photo = np.repeat(photo[:, :, None], 3, axis=2)
        if photo.ndim != 3 or photo.shape[2] != 3 or min(photo.shape[:2]) < 2:
            raise ValueError(f"photo must be (h, w, 3) or (h, w) with h, w >= 2, got {np.shape(self.photo)}")
        if not np.all(np.isfinite(photo)) or photo.min() < 0 or photo.max() > 1:
            raise ValueError("photo values must be finite and in [0, 1]")
        if not (math.isfinite(self.texel) and self.texel > 0):
            raise ValueError(f"texel must be a positive world size, got {self.texel}")
        if self.projection not in ("triplanar", *_PROJECTIONS):
            raise ValueError(f"projection must be 'triplanar', 'x', 'y' or 'z', got {self.projection!r}")
        if not (self.contrast >= 0 and self.sharpness > 0):
            raise ValueError(f"contrast must be >= 0 and sharpness > 0, got {self.contrast}, {self.sharpness}")
        mean = photo.reshape(-1, 3).mean(axis=0)
        adjusted = (mean + self.contrast * (photo - mean)) * np.asarray(self.tint, dtype=np.float64)
        object.__setattr__(self, "photo", photo)
        object.__setattr__(self, "levels", mip_pyramid(np.clip(adjusted, 0.0, 1.0)))

    def plane_coordinates(self, points, axis):
        """Texture coordinates (u, v) in texels of world ``points`` (N, 3) on the plane normal to ``axis``."""
        a, b = _PLANE_AXES[axis]
        h, w = self.photo.shape[:2]
        c, s = math.cos(math.radians(self.angle_deg)), math.sin(math.radians(self.angle_deg))
        pa, pb = points[:, a] / self.texel, -points[:, b] / self.texel
        du, dv = _PLANE_SHIFT[axis]
        u = c * pa - s * pb + self.offset[0] + du * w
        v = s * pa + c * pb + self.offset[1] + dv * h
        return u, v

    def sample(self, u, v, level):
        """Trilinear sample at texel coordinates of level 0 and fractional mip ``level`` (N,)."""
        level = np.clip(level, 0.0, len(self.levels) - 1)
        lo = np.floor(level).astype(np.int64)
        out = np.zeros((len(u), 3))
        for k in np.unique(lo):
            sel = np.nonzero(lo == k)[0]
            frac = (level[sel] - k)[:, None]
            value = _sample_level(self.levels, int(k), u[sel], v[sel])
            if k + 1 < len(self.levels) and np.any(frac > 0):
                value = value * (1.0 - frac) + _sample_level(self.levels, int(k) + 1, u[sel], v[sel]) * frac
            out[sel] = value
        return out


def _sample_level(levels, k, u, v):
    """Bilinear sample of pyramid level ``k`` at level-0 texel coordinates (texel centres kept aligned)."""
    scale = 2.0**k
    return sample_mirrored(levels[k], (u + 0.5) / scale - 0.5, (v + 0.5) / scale - 0.5)


def photo_albedo(points, material, *, normals=None, footprint=None):
    """Albedo of a :class:`PhotoMaterial` at world points.

    Parameters
    ----------
    points : (N, 3) array_like
        World points on the surface.
    material : PhotoMaterial
    normals : (N, 3) array_like, optional
        Unit surface normals; required by the tri-planar projection.
    footprint : (N,) array_like, optional
        World size of one image sample on the surface at each point; selects
        the mip level (``log2(footprint / texel)``). ``None``: level 0.

    Returns
    -------
    rgb : (N, 3) ndarray in [0, 1]
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if footprint is None:
        level = np.zeros(len(points))
    else:
        fp = np.asarray(footprint, dtype=np.float64).reshape(-1)
        if fp.shape[0] != len(points):
            raise ValueError("footprint must have one value per point")
        with np.errstate(divide="ignore"):
            level = np.log2(np.maximum(fp, 1e-300) / material.texel)
    if material.projection != "triplanar":
        axis = _PROJECTIONS[material.projection]
        return material.sample(*material.plane_coordinates(points, axis), level)
    if normals is None:
        raise ValueError("the tri-planar projection needs the surface normals")
    weights = np.abs(np.asarray(normals, dtype=np.float64)) ** material.sharpness
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
    out = np.zeros((len(points), 3))
    for axis in range(3):
        sel = np.nonzero(weights[:, axis] > 1e-6)[0]
        if sel.size:
            value = material.sample(*material.plane_coordinates(points[sel], axis), level[sel])
            out[sel] += weights[sel, axis, None] * value
    return np.clip(out, 0.0, 1.0)
