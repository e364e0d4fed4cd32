"""The named synthetic scenes (:data:`SCENES`) and the spec every synthetic scene is given by.

A :class:`SyntheticSpec` holds an analytic scene (primitives of
:mod:`workers.synthetic.primitives` and :mod:`workers.synthetic.implicit`,
materials of :mod:`workers.synthetic.materials` and
:mod:`workers.synthetic.photo_texture`), where its cameras look from, and how
it is lit and matched. :func:`scene_spec` builds the named scenes "castle"
(buildings with roofs and occluding walls), "relief" (a seeded height field)
and "vase" (a solid of revolution with a handle and a ball on a table);
:func:`spec_cameras` places a spec's cameras; :func:`scene_bounds` is the box
of its primitives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import arc_cameras, orbit_cameras
from .implicit import HeightField, Revolution, Torus
from .materials import Material
from .primitives import Sphere, box, gable_roof, pyramid_roof

__all__ = ["SCENES", "MESH_TOLERANCE", "MATCH_DARK_THRESHOLD", "SyntheticSpec", "scene_spec", "spec_cameras",
           "scene_bounds"]

SCENES = ("castle", "relief", "vase")
MESH_TOLERANCE = 1e-4  # chord deviation of gt/mesh.ply, as a fraction of the camera distance
MATCH_DARK_THRESHOLD = 0.06  # the matcher ignores pixels darker than this: the black background (plus
# noise, < 0.04) but no textured surface (every surface is brighter than 0.08 in some channel)


@dataclass(frozen=True)
class SyntheticSpec:
    """An analytic scene and the cameras that look at it.

    Without ``views`` the cameras sit on a horizontal arc at ``distance`` and
    ``elevation_deg`` (:func:`workers.synthetic.cameras.arc_cameras`, ``num_cameras`` of
    :func:`service.synth.make_synthetic`); with ``views`` (rows ``(azimuth_deg,
    elevation_deg, distance)``) one camera per row
    (:func:`workers.synthetic.cameras.orbit_cameras`). ``distance`` also sets the mesh
    tolerance (``mesh_tolerance`` times it). ``match_dark_threshold`` is the
    matcher's dark mask: 0.06 masks a black background, 0 masks nothing (for
    scenes whose background or surfaces may be dark). ``materials`` may mix
    :class:`workers.synthetic.materials.Material` and
    :class:`workers.synthetic.photo_texture.PhotoMaterial`.
    """

    name: str
    primitives: tuple
    materials: tuple
    target: tuple[float, float, float]
    distance: float
    elevation_deg: float
    baseline_angle_deg: float = 10.0
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # black: "nothing", masked by the matcher
    light: tuple[float, float, float] = (0.45, -0.35, 0.82)
    ambient: float = 0.4
    views: tuple | None = None
    focal_factor: float | None = None
    match_dark_threshold: float = MATCH_DARK_THRESHOLD
    mesh_tolerance: float = MESH_TOLERANCE
    description: str = ""


def _castle(seed: int) -> SyntheticSpec:
    M = (
        Material((0.45, 0.55, 0.3), scale=0.025, contrast=0.65),  # 0 ground
        Material((0.8, 0.74, 0.6), scale=0.018, contrast=0.65),  # 1 stone
        Material((0.75, 0.3, 0.22), scale=0.015, contrast=0.65),  # 2 roof tiles
        Material((0.6, 0.6, 0.65), scale=0.018, contrast=0.65),  # 3 grey stone
    )
    P = [
        box((-3.0, -3.0, -0.1), (3.0, 3.0, 0.0), material=0),
        # keep with a ridged roof
        box((-0.6, -0.4, 0.0), (0.6, 0.5, 0.9), material=1),
        gable_roof((-0.65, -0.45, 0.9), (0.65, 0.55), 0.4, axis=0, material=2),
        # towers with pyramid roofs
        box((-1.35, 0.15, 0.0), (-0.85, 0.65, 1.4), material=3),
        pyramid_roof((-1.4, 0.1, 1.4), (-0.8, 0.7), 0.5, material=2),
        box((0.85, -0.95, 0.0), (1.25, -0.55, 1.1), material=3),
        pyramid_roof((0.8, -1.0, 1.1), (1.3, -0.5), 0.45, material=2),
        # front wall and gate tower: occluders in front of the keep
        box((-1.1, -1.25, 0.0), (0.8, -1.1, 0.45), material=1),
        box((-0.25, -1.35, 0.0), (0.2, -1.0, 0.7), material=3),
        pyramid_roof((-0.3, -1.4, 0.7), (0.25, -0.95), 0.3, material=2),
        # a house with a roof ridge along y
        box((0.9, 0.3, 0.0), (1.6, 0.95, 0.5), material=1),
        gable_roof((0.85, 0.25, 0.5), (1.65, 1.0), 0.35, axis=1, material=2),
    ]
    return SyntheticSpec("castle", tuple(P), M, (0.0, -0.1, 0.5), 6.0, 30.0, 10.0)


def _relief(seed: int) -> SyntheticSpec:
    rng = np.random.default_rng([seed, 101])
    n = 10
    bumps = np.column_stack([
        rng.uniform(-2.0, 2.0, n), rng.uniform(-2.0, 2.0, n), rng.uniform(0.28, 0.6, n),
        rng.choice([-1.0, 1.0], n, p=[0.3, 0.7]) * rng.uniform(0.08, 0.3, n),
    ])
    ang = rng.uniform(0, np.pi, 2)
    k = rng.uniform(2.5, 5.0, 2)
    waves = np.column_stack([k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi, 2), rng.uniform(0.02, 0.04, 2)])
    hf = HeightField((-2.4, 2.4), (-2.4, 2.4), -0.6, 0.0, bumps, waves, material=0)
    M = (Material((0.72, 0.62, 0.48), scale=0.016, contrast=0.65),)
    return SyntheticSpec("relief", (hf,), M, (0.0, 0.0, 0.0), 4.5, 55.0, 10.0)


def _vase(seed: int) -> SyntheticSpec:
    M = (
        Material((0.5, 0.5, 0.45), scale=0.025, contrast=0.65),  # 0 table
        Material((0.3, 0.45, 0.75), scale=0.012, contrast=0.65),  # 1 glaze
        Material((0.85, 0.5, 0.2), scale=0.012, contrast=0.65),  # 2 ball
    )
    body = Revolution((0.0, 0.0), 0.0, 1.4, 0.18, [(0.45, 0.25, 0.30), (1.1, 0.1, -0.06), (1.4, 0.08, 0.08)], material=1)
    a = np.radians(-40.0)  # handle on the side towards the cameras
    radial = np.array([np.cos(a), np.sin(a), 0.0])
    handle = Torus(tuple(0.36 * radial + [0, 0, 0.85]), (-np.sin(a), np.cos(a), 0.0), 0.26, 0.045, material=1)
    ball = Sphere((-0.7, -0.65, 0.22), 0.22, material=2)
    table = box((-2.5, -2.5, -0.1), (2.5, 2.5, 0.0), material=0)
    return SyntheticSpec("vase", (table, body, handle, ball), M, (0.0, 0.0, 0.6), 4.0, 25.0, 10.0)


_BUILDERS = {"castle": _castle, "relief": _relief, "vase": _vase}


def scene_spec(name: str, *, seed: int = 0) -> SyntheticSpec:
    """The analytic scene ``name`` (one of :data:`SCENES`); ``seed`` selects the relief's geometry.

    Raises
    ------
    ValueError
        For a name not in :data:`SCENES`.
    """
    if name not in _BUILDERS:
        raise ValueError(f"synth: name = {name!r}: unknown scene, choose one of {', '.join(SCENES)}")
    return _BUILDERS[name](int(seed))


def spec_cameras(spec, num_cameras, width, height, focal_factor=None):
    """(K, R, C) of every camera of ``spec``: one per row of its ``views``, else ``num_cameras`` on its arc.

    Parameters
    ----------
    spec : SyntheticSpec
    num_cameras : int, cameras on the arc (ignored with ``spec.views``).
    width, height : int, image size in pixels.
    focal_factor : float, optional
        Focal length / ``width`` (default: ``spec.focal_factor``, else 1.2, the
        default of :func:`workers.synthetic.cameras.arc_cameras`).

    Returns
    -------
    cameras : list of (K (3, 3), R (3, 3), C (3,))
    """
    factor = spec.focal_factor if focal_factor is None else focal_factor
    focal = None if factor is None else float(factor) * width
    if spec.views is not None:
        return orbit_cameras(spec.target, spec.views, width=width, height=height, focal=focal)
    return arc_cameras(spec.target, spec.distance, spec.elevation_deg, num_cameras, width=width, height=height,
                       baseline_angle_deg=spec.baseline_angle_deg, focal=focal)


def scene_bounds(primitives):
    """(2, 3) box ``[min; max]`` of all the primitives' boxes."""
    box_ = np.array([p.bounds() for p in primitives])
    return np.stack([box_[:, 0].min(axis=0), box_[:, 1].max(axis=0)])
