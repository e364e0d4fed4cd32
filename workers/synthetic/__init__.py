"""Synthetic scenes with exact ground truth: analytic solids, cameras, texture, ray casting, rendering.

Pure numpy kernels, arrays in, arrays out, no I/O; ``service/synth.py``
renders, matches and writes a scene with them. Conventions follow the
thesis, section 2.1.1: a camera is ``P = K R [I | -C]`` (eq. (2.10)) and the
optical ray of pixel ``x`` is ``X = C + lambda R^T K^-1 x`` (eq. (2.5)).

Modules:

* :mod:`.primitives` -- closed solids with exact intersections: convex
  polyhedra (:func:`box`, :func:`gable_roof`, :func:`pyramid_roof`) and
  spheres;
* :mod:`.implicit` -- height fields, solids of revolution and tori, found by
  sphere tracing and Newton;
* :mod:`.cameras` -- camera rigs on an arc or at given orbit positions;
* :mod:`.materials` -- procedural texture (value noise) and :func:`albedo`;
* :mod:`.photo_texture` -- photographs mapped onto the surfaces, mip-mapped;
* :mod:`.raycast` -- pixel rays, nearest hits, exact depth maps;
* :mod:`.render` -- shaded, supersampled, noisy images and the coloured
  ground-truth mesh;
* :mod:`.scenes` -- the named scenes (:data:`SCENES`) as :class:`SyntheticSpec`.

Every primitive also triangulates itself (``mesh(tolerance)``) with all
vertices exactly on the surface and chord deviation below ``tolerance`` (a
bound from the curvature). The names below are this package's interface
(``from workers import synthetic as rd``).
"""

from __future__ import annotations

from .cameras import arc_cameras, look_at, orbit_cameras
from .implicit import HeightField, Revolution, Torus
from .materials import Material, albedo, value_noise
from .photo_texture import PhotoMaterial
from .primitives import Polyhedron, Sphere, box, gable_roof, pyramid_roof
from .raycast import cast, depth_map, pixel_rays, surface_normals
from .render import render, sample_footprint, scene_mesh, shade

__all__ = [
    "Material",
    "PhotoMaterial",
    "Polyhedron",
    "Sphere",
    "HeightField",
    "Revolution",
    "Torus",
    "box",
    "gable_roof",
    "pyramid_roof",
    "look_at",
    "arc_cameras",
    "orbit_cameras",
    "pixel_rays",
    "cast",
    "surface_normals",
    "value_noise",
    "albedo",
    "shade",
    "render",
    "sample_footprint",
    "depth_map",
    "scene_mesh",
]
