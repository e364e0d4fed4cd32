"""Images and coloured meshes of the synthetic scenes: texture, Lambertian shading, supersampling, noise.

:func:`render` casts the sub-samples of every pixel
(:func:`workers.synthetic.raycast.cast_image`), colours the hits
(:func:`workers.synthetic.materials.albedo`), shades them (:func:`shade`),
averages the sub-samples and adds Gaussian noise. :func:`scene_mesh`
triangulates the primitives for the ground-truth mesh, coloured by the same
albedo.
"""

from __future__ import annotations

import math

import numpy as np

from .materials import albedo
from .photo_texture import PhotoMaterial
from .raycast import CHUNK, cast_image, surface_normals

__all__ = ["shade", "render", "sample_footprint", "scene_mesh"]


def shade(albedo_rgb, normals, *, light=(0.45, -0.35, 0.82), ambient=0.3):
    """Lambertian shading ``albedo * (ambient + (1 - ambient) * max(0, n . l))``.

    Parameters
    ----------
    albedo_rgb : (N, 3) array_like in [0, 1]
    normals : (N, 3) array_like, unit
    light : (3,) direction towards the light (normalised here)
    ambient : float in [0, 1]

    Returns
    -------
    rgb : (N, 3) ndarray in [0, 1]
    """
    if not 0 <= ambient <= 1:
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    l = np.asarray(light, float)
    l = l / np.linalg.norm(l)
    lam = np.clip(np.asarray(normals, float) @ l, 0.0, None)
    return np.asarray(albedo_rgb, float) * (ambient + (1 - ambient) * lam)[:, None]


def render(primitives, materials, K, R, C, width, height, *, samples=2, seed=0, noise_seed=None, noise_sigma=2.0 / 255.0,
           background=(0.55, 0.65, 0.8), light=(0.45, -0.35, 0.82), ambient=0.3):
    """Render an RGB image: ray casting, texture, Lambertian shading, supersampling, noise.

    Photo materials (:class:`PhotoMaterial`) are sampled at the footprint of
    one sub-sample (:func:`sample_footprint`), i.e. pre-filtered against
    aliasing before the ``samples x samples`` average.

    Parameters
    ----------
    primitives, materials : the scene (materials: :class:`Material` or :class:`PhotoMaterial`).
    K, R, C : camera (eq. (2.10)).
    width, height : int, image size in pixels.
    samples : int, sub-samples per pixel side (2 = 2x2 supersampling).
    seed : int, selects the texture.
    noise_seed : int or sequence of int, selects the image noise (default: ``seed``).
    noise_sigma : float, standard deviation of the additive Gaussian noise, in [0, 1] units.
    background : (3,) colour of pixels that see no surface.

    Returns
    -------
    image : (height, width, 3) uint8 RGB
    """
    C = np.asarray(C, float).reshape(3)
    dirs, t, idx = cast_image(primitives, K, R, C, width, height, samples)
    rgb = np.empty((len(dirs), 3))
    rgb[:] = np.asarray(background, float)
    hits = np.nonzero(idx >= 0)[0]
    mats = np.array([p.material for p in primitives])
    photo = any(isinstance(m, PhotoMaterial) for m in materials)
    for c0 in range(0, len(hits), CHUNK):
        hit = hits[c0 : c0 + CHUNK]
        X = C + t[hit, None] * dirs[hit]
        nrm = surface_normals(primitives, X, idx[hit])
        extra = {"normals": nrm, "footprint": sample_footprint(K, t[hit], dirs[hit], nrm, samples=samples)} if photo else {}
        rgb[hit] = shade(albedo(X, mats[idx[hit]], materials, seed=seed, **extra), nrm, light=light, ambient=ambient)
    rgb = rgb.reshape(height, samples, width, samples, 3).mean(axis=(1, 3))
    rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
    rgb = rgb + rng.normal(0.0, noise_sigma, rgb.shape)
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def sample_footprint(K, depth, dirs, normals, *, samples=1, max_stretch=4.0):
    """World size of one image sample on the surface, for texture pre-filtering.

    The sample grid's spacing on the plane at z-depth ``depth`` is
    ``depth / (f * samples)`` (``f`` the geometric mean of the focal
    lengths); a surface inclined to the ray stretches it by ``1 / |n . d|``
    (``d`` the unit ray), at most ``max_stretch`` times: the longer axis of
    the footprint, as an isotropic mip-map filter uses.

    Parameters
    ----------
    K : (3, 3) intrinsics.
    depth : (N,) z-depths of the hits.
    dirs : (N, 3) ray directions (any length).
    normals : (N, 3) unit surface normals.
    samples : int, sub-samples per pixel side.
    max_stretch : float >= 1.

    Returns
    -------
    footprint : (N,) ndarray
    """
    K = np.asarray(K, float)
    f = math.sqrt(abs(K[0, 0] * K[1, 1]))
    d = np.asarray(dirs, float)
    cos = np.abs(np.einsum("ij,ij->i", np.asarray(normals, float), d)) / np.linalg.norm(d, axis=1)
    return np.asarray(depth, float) / (f * samples) / np.maximum(cos, 1.0 / max_stretch)


def scene_mesh(primitives, materials, *, tolerance, seed=0):
    """Triangulate every primitive (vertices on the surface, chord deviation < ``tolerance``).

    Returns
    -------
    vertices : (V, 3) ndarray
    faces : (F, 3) ndarray of int, counter-clockwise seen from outside
    colours : (V, 3) uint8, the texture albedo at each vertex
    """
    if not tolerance > 0:
        raise ValueError(f"tolerance must be positive, got {tolerance}")
    Vs, Fs, Ms = [], [], []
    n = 0
    for p in primitives:
        V, F = p.mesh(tolerance)
        Vs.append(V)
        Fs.append(F + n)
        Ms.append(np.full(len(V), p.material))
        n += len(V)
    V = np.vstack(Vs)
    normals = None
    if any(isinstance(m, PhotoMaterial) for m in materials):  # tri-planar photos need the normals
        normals = np.vstack([p.normal(v) for p, v in zip(primitives, Vs)])
    cols = albedo(V, np.concatenate(Ms), materials, seed=seed, normals=normals)
    return V, np.vstack(Fs), np.clip(np.rint(cols * 255), 0, 255).astype(np.uint8)
