"""Procedural surface colour of the synthetic scenes: fractal value noise on a base colour.

:func:`albedo` is the colour of world points for any material of a scene:
a :class:`Material` (value noise, this module) or a
:class:`~workers.synthetic.photo_texture.PhotoMaterial` (a photograph,
:mod:`workers.synthetic.photo_texture`). Texture is a function of the world
point only, so it is multi-view consistent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .photo_texture import PhotoMaterial, photo_albedo
from .raycast import CHUNK

__all__ = ["Material", "value_noise", "albedo"]


@dataclass(frozen=True)
class Material:
    """Surface colour: a base RGB in [0, 1] modulated by fractal value noise.

    ``scale`` is the size in world units of the finest noise cell; the texture
    is a function of the world point only, so it is multi-view consistent.
    ``contrast`` in [0, 1] is how much the noise darkens the base colour.
    """

    colour: tuple[float, float, float]
    scale: float = 0.02
    contrast: float = 0.75


def _mix(h):
    h = (h ^ (h >> 13)) * 1274126177
    return (h ^ (h >> 16)) & 4095


def value_noise(points, *, frequency=1.0, seed=0):
    """Smooth 3-D value noise in [0, 1] (hashed lattice values, smoothstep-trilinear).

    Parameters
    ----------
    points : (N, 3) array_like
        World points.
    frequency : float
        Lattice cells per world unit.
    seed : int
        Selects the lattice values.

    Returns
    -------
    noise : (N,) ndarray
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not frequency > 0:
        raise ValueError(f"frequency must be positive, got {frequency}")
    table = np.random.default_rng([int(seed) & 0xFFFFFFFF, 77]).random(4096)
    out = np.empty(len(points))
    salt = (int(seed) & 0xFFFF) * 2654435761
    for c0 in range(0, len(points), CHUNK):
        p = points[c0 : c0 + CHUNK].T * frequency
        i = np.floor(p)
        f = p - i
        s = f * f * (3.0 - 2.0 * f)
        i = i.astype(np.int64)
        hx = (i[0] * 73856093, (i[0] + 1) * 73856093)
        hy = (i[1] * 19349663, (i[1] + 1) * 19349663)
        hz = (i[2] * 83492791 ^ salt, (i[2] + 1) * 83492791 ^ salt)
        sx, sy, sz = s
        planes = []
        for a in (0, 1):
            rows = []
            for b in (0, 1):
                hab = hx[a] ^ hy[b]
                v0 = table[_mix(hab ^ hz[0])]
                v1 = table[_mix(hab ^ hz[1])]
                rows.append(v0 + sz * (v1 - v0))
            planes.append(rows[0] + sy * (rows[1] - rows[0]))
        out[c0 : c0 + CHUNK] = planes[0] + sx * (planes[1] - planes[0])
    return out


def albedo(points, material_index, materials, *, seed=0, normals=None, footprint=None):
    """Surface colour at world points: procedural, or from a photograph.

    A :class:`Material`: three octaves of :func:`value_noise` (cells of 1,
    2.7 and 7 times the material's ``scale``) modulate the base colour; the
    coarsest also shifts the hue a little. A :class:`PhotoMaterial`:
    :func:`workers.synthetic.photo_texture.photo_albedo` (the photo mapped by world
    position, mip-mapped at ``footprint``).

    Parameters
    ----------
    points : (N, 3) array_like
        World points on surfaces.
    material_index : (N,) array_like of int
        Index into ``materials`` per point.
    materials : sequence of Material or PhotoMaterial
    seed : int
    normals : (N, 3) array_like, optional
        Unit surface normals (needed by tri-planar photo materials only).
    footprint : (N,) array_like, optional
        World size of an image sample on the surface (photo materials only).

    Returns
    -------
    rgb : (N, 3) ndarray in [0, 1]
    """
    points = np.asarray(points, dtype=np.float64)
    material_index = np.asarray(material_index).reshape(-1)
    if material_index.shape[0] != points.shape[0]:
        raise ValueError("material_index must have one entry per point")
    out = np.zeros((len(points), 3))
    for m, mat in enumerate(materials):
        sel = np.nonzero(material_index == m)[0]
        if sel.size == 0:
            continue
        X = points[sel]
        if isinstance(mat, PhotoMaterial):
            out[sel] = photo_albedo(X, mat, normals=None if normals is None else np.asarray(normals)[sel],
                                    footprint=None if footprint is None else np.asarray(footprint)[sel])
            continue
        base = 1.0 / mat.scale
        coarse = value_noise(X, frequency=base / 7.0, seed=seed + 11 * m + 2)
        n = (
            0.45 * value_noise(X, frequency=base, seed=seed + 11 * m)
            + 0.35 * value_noise(X, frequency=base / 2.7, seed=seed + 11 * m + 1)
            + 0.20 * coarse
        )
        hue = coarse - 0.5
        colour = np.asarray(mat.colour, dtype=np.float64)[None, :] * (1.0 + 0.35 * hue[:, None] * np.array([1.0, -0.4, -0.8]))
        shade_ = 1.0 - mat.contrast + mat.contrast * np.clip(0.5 + 2.5 * (n - 0.5), 0.0, 1.0)
        out[sel] = np.clip(colour * shade_[:, None], 0.0, 1.0)
    return out
