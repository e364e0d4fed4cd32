"""The scenes of the realistic test bed (``benchmarks/testbed.py``), as ``SyntheticSpec`` objects.

Five scenes built from the renderer's primitives (``workers/synthetic/``) with
photographic textures (``workers.synthetic.PhotoMaterial``) taken from the sample
images that ship inside the scikit-image and matplotlib wheels (no download):

========  =========================================================================  ========  =======  ==============
name      what                                                                       cameras   arc      image
========  =========================================================================  ========  =======  ==============
town      houses of 2.5-7 m with gable, pyramid and flat roofs on kerbed lawns,       10        135 deg  800 x 600
          streets between them; occlusions everywhere
bark      a bark-like height field: 12 fine waves of 2.5-9 cm (5-20 px) on broad      9         90 deg   640 x 480
          swells, furrowed along y, on a gravel ground
blob      a closed blob (an egg of revolution and two spheres grown into it) on a    12        209 deg  640 x 480
          plinth; the egg in low-texture plaster
facade    a brick facade with 6 windows recessed 25 cm (2.5 % of the camera          11        100 deg  800 x 600
          distance), window sills, a balcony with a railing and an eave
interior  a room corner: low-texture plaster walls, a wooden floor, a portrait on     9         90 deg   640 x 480
          the wall, a table with a ball, a ring and a box on it, a cabinet
========  =========================================================================  ========  =======  ==============

Cameras zig-zag between two elevations along their arc (neighbours 15-20
degrees apart), all at about the same distance from the target. Every
scene has a ground or floor and a non-black sky (``background``), so the
matcher's dark mask is off (``match_dark_threshold = 0``).

Photos (``PHOTOS``): ``brick``, ``gravel``, ``grass``, ``moon`` (grey) and
``coffee``, ``chelsea``, ``astronaut``, ``immunohistochemistry`` (colour)
from ``skimage.data``; ``grace_hopper.jpg`` from matplotlib's
``mpl-data/sample_data``. ``wood`` is the wooden table top of ``coffee``
(its right edge, rows 0-400, columns 480-600, beside the cup). Low-texture
plaster is ``moon`` (already a faint photo, grey-level standard deviation
13 of 255) with its contrast further reduced to 0.5 or 0.6
(``PhotoMaterial.contrast``) and tinted cream; window glass is ``moon`` at
contrast 0.3, tinted dark blue.

A photo pixel (``texel``) is 0.3 to 1.1 image pixels at the working
distance (finer detail is mip-filtered away), so the photos' own detail --
brick joints, gravel stones, fur, wood grain -- is what the matcher sees.
"""

from __future__ import annotations

import functools

import numpy as np

from depfusion.workers.synthetic.scenes import SyntheticSpec
from depfusion.workers import synthetic as rd

__all__ = ["SCENES", "PHOTOS", "photo", "testbed_spec", "default_size"]

SKY = (0.62, 0.7, 0.82)
#: name -> (loader, crop (rows, cols) or None)
PHOTOS = {
    "brick": ("skimage", "brick", None),
    "gravel": ("skimage", "gravel", None),
    "grass": ("skimage", "grass", None),
    "moon": ("skimage", "moon", (slice(180, 340), slice(320, 512))),  # a flat part, between the craters
    "coffee": ("skimage", "coffee", None),
    "wood": ("skimage", "coffee", (slice(0, 400), slice(480, 600))),
    "chelsea": ("skimage", "chelsea", None),
    "astronaut": ("skimage", "astronaut", None),
    "ihc": ("skimage", "immunohistochemistry", None),
    "hopper": ("matplotlib", "grace_hopper.jpg", None),
}


@functools.lru_cache(maxsize=None)
def photo(name: str) -> np.ndarray:
    """The photo ``name`` of :data:`PHOTOS` as a read-only (h, w, 3) float64 array in [0, 1]."""
    kind, source, crop = PHOTOS[name]
    if kind == "skimage":
        from skimage import data

        a = getattr(data, source)()
    else:
        from matplotlib import cbook, image

        with cbook.get_sample_data(source) as f:
            a = image.imread(f)
    a = np.asarray(a)
    if crop is not None:
        a = a[crop]
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    a = a[:, :, :3].astype(np.float64) / (255.0 if a.dtype == np.uint8 else 1.0)
    a.setflags(write=False)
    return a


def _mat(name, texel, **kw):
    return rd.PhotoMaterial(photo(name), texel, source=f"{PHOTOS[name][0]}:{PHOTOS[name][1]}", **kw)


def _decal(name, texel, axis, corner):
    """The photo ``name`` projected along world ``axis`` with its top-left texel at world point ``corner``."""
    plain = _mat(name, texel, projection="xyz"[axis])
    u, v = plain.plane_coordinates(np.asarray([corner], dtype=np.float64), axis)
    return _mat(name, texel, projection="xyz"[axis], offset=(-float(u[0]), -float(v[0])))


def _zigzag(first_az, last_az, n, low, high, distance):
    """``n`` views evenly along the azimuths, alternating between two elevations."""
    az = np.linspace(first_az, last_az, n)
    return tuple((float(a), float(low if i % 2 == 0 else high), float(distance)) for i, a in enumerate(az))


def _house(x0, y0, x1, y1, height, wall, roof, kind, roof_height, axis=0):
    parts = [rd.box((x0, y0, 0.05), (x1, y1, 0.05 + height), material=wall)]
    top = 0.05 + height
    if kind == "gable":
        parts.append(rd.gable_roof((x0 - 0.25, y0 - 0.25, top), (x1 + 0.25, y1 + 0.25), roof_height, axis=axis,
                                   material=roof))
    elif kind == "pyramid":
        parts.append(rd.pyramid_roof((x0 - 0.2, y0 - 0.2, top), (x1 + 0.2, y1 + 0.2), roof_height, material=roof))
    else:  # flat roof with a parapet-free slab and a chimney
        parts.append(rd.box((x0 - 0.1, y0 - 0.1, top), (x1 + 0.1, y1 + 0.1, top + 0.15), material=roof))
        cx, cy = x0 + 0.7 * (x1 - x0), y0 + 0.3 * (y1 - y0)
        parts.append(rd.box((cx - 0.25, cy - 0.25, top + 0.15), (cx + 0.25, cy + 0.25, top + roof_height), material=wall))
    return parts


def _town(seed):
    M = (
        _mat("gravel", 0.012, contrast=0.8, tint=(0.62, 0.62, 0.64)),  # 0 streets: asphalt-grey gravel
        _mat("grass", 0.012, tint=(0.55, 0.85, 0.45)),  # 1 lawns
        _mat("brick", 0.006, tint=(1.15, 0.72, 0.55)),  # 2 red brick
        _mat("moon", 0.02, contrast=0.5, tint=(1.75, 1.6, 1.35)),  # 3 cream plaster (low texture)
        _mat("gravel", 0.01, tint=(0.85, 0.45, 0.35), angle_deg=90.0),  # 4 red roof
        _mat("gravel", 0.01, tint=(0.5, 0.5, 0.55), offset=(100.0, 40.0)),  # 5 slate roof
        _mat("brick", 0.007, tint=(0.95, 0.9, 0.8), offset=(50.0, 0.0)),  # 6 yellow brick
    )
    P = [rd.box((-8.5, -8.5, -0.2), (8.5, 8.5, 0.0), material=0)]
    for x0, x1 in ((-7.5, -3.5), (-1.5, 2.5), (4.5, 7.5)):  # lawn blocks with 5 cm kerbs, streets of 2 m
        for y0, y1 in ((-7.5, -3.5), (-1.5, 2.5), (4.5, 7.5)):
            P.append(rd.box((x0, y0, 0.0), (x1, y1, 0.05), material=1))
    houses = [
        (-7.0, -7.0, -4.5, -4.5, 3.0, 2, 4, "gable", 1.2, 0),
        (-1.0, -6.5, 1.5, -4.0, 5.5, 3, 5, "pyramid", 1.0),
        (5.0, -7.0, 7.0, -4.0, 2.5, 6, 4, "gable", 1.0, 1),
        (-7.0, -1.0, -4.0, 2.0, 4.0, 3, 4, "gable", 1.3, 1),
        (-0.5, -0.8, 1.8, 1.5, 7.0, 2, 5, "pyramid", 2.0),
        (5.0, -1.0, 7.0, 2.0, 3.0, 6, 5, "flat", 1.1),
        (-7.0, 5.0, -4.0, 7.0, 6.0, 6, 5, "gable", 1.5, 0),
        (-1.0, 5.0, 2.0, 7.0, 3.5, 3, 4, "gable", 1.2, 0),
        (5.0, 5.0, 7.4, 7.0, 4.5, 2, 4, "pyramid", 1.4),
    ]
    for h in houses:
        P += _house(*h)
    return SyntheticSpec("town", tuple(P), M, (0.0, -0.5, 1.5), 17.0, 36.0, background=SKY,
                         views=_zigzag(-157.5, -22.5, 10, 30.0, 44.0, 17.0), match_dark_threshold=0.0,
                         description="town: 9 houses with gable, pyramid and flat roofs on kerbed lawns, 2 m streets")


def _bark(seed):
    rng = np.random.default_rng([seed, 202])
    n = 8
    bumps = np.column_stack([rng.uniform(-1.4, 1.4, n), rng.uniform(-1.1, 1.1, n), rng.uniform(0.25, 0.5, n),
                             rng.choice([-1.0, 1.0], n) * rng.uniform(0.04, 0.1, n)])
    waves = []
    for k in range(12):  # furrows: wavelengths 2.5-9 cm, mostly across x (ridges along y), 3-9 mm amplitude
        wavelength = rng.uniform(0.025, 0.09)
        ang = rng.normal(0.0, 0.35) if k < 9 else rng.uniform(0, np.pi)
        kk = 2 * np.pi / wavelength
        waves.append((kk * np.cos(ang), kk * np.sin(ang), rng.uniform(0, 2 * np.pi), wavelength * rng.uniform(0.08, 0.12)))
    hf = rd.HeightField((-1.6, 1.6), (-1.3, 1.3), -0.35, 0.0, bumps, np.array(waves), material=0)
    M = (
        _mat("gravel", 0.0045, tint=(0.78, 0.58, 0.42), projection="z"),  # bark-brown
        _mat("gravel", 0.006, contrast=0.8, tint=(0.6, 0.6, 0.58), projection="z", offset=(200.0, 100.0)),  # ground
    )
    ground = rd.box((-4.0, -4.0, -0.45), (4.0, 4.0, -0.35), material=1)
    return SyntheticSpec("bark", (ground, hf), M, (0.0, 0.0, 0.0), 3.5, 52.0, background=SKY,
                         views=_zigzag(-135.0, -45.0, 9, 44.0, 58.0, 3.5), match_dark_threshold=0.0,
                         mesh_tolerance=3e-4,
                         description="bark: a height field with 12 fine waves (2.5-9 cm) and 8 swells on gravel")


def _blob(seed):
    M = (
        _mat("gravel", 0.006, contrast=0.8, tint=(0.75, 0.72, 0.66)),  # 0 floor
        _mat("brick", 0.005, tint=(0.9, 0.85, 0.8)),  # 1 plinth: pale brick
        _mat("moon", 0.006, contrast=0.5, tint=(1.8, 1.75, 1.65)),  # 2 plaster, low texture
        _mat("chelsea", 0.0035),  # 3 fur
        _mat("ihc", 0.004),  # 4 stained colour pattern
    )
    egg = rd.Revolution((0.0, 0.0), 0.8, 2.0, 0.22, [(1.2, 0.28, 0.26), (1.75, 0.16, 0.08)], material=2)
    P = (
        rd.box((-4.5, -4.5, -0.1), (4.5, 4.5, 0.0), material=0),
        rd.box((-0.6, -0.6, 0.0), (0.6, 0.6, 0.8), material=1),
        egg,
        rd.Sphere((0.28, -0.18, 1.35), 0.3, material=3),
        rd.Sphere((-0.25, 0.2, 1.05), 0.27, material=4),
    )
    return SyntheticSpec("blob", P, M, (0.0, 0.0, 1.1), 4.2, 25.0, background=SKY,
                         views=_zigzag(-194.5, 14.5, 12, 26.0, 40.0, 4.2), match_dark_threshold=0.0,
                         description="blob: an egg of revolution with two spheres grown into it, on a brick plinth")


def _facade_parts():
    """Boxes of the facade: piers, spandrels, recessed windows, sills, balcony, railing, eave (materials 1-5)."""
    wall, glass, stone, wood = 1, 2, 3, 4
    cols = ((-3.0, -2.0), (-0.5, 0.5), (2.0, 3.0))
    rows = ((1.0, 2.4), (3.6, 5.0))
    P = []
    edges = [-4.0] + [v for c in cols for v in c] + [4.0]
    for x0, x1 in zip(edges[0::2], edges[1::2]):  # piers between the window columns
        P.append(rd.box((x0, 0.0, 0.0), (x1, 0.4, 6.0), material=wall))
    for x0, x1 in cols:
        zs = [0.0] + [v for r in rows for v in r] + [6.0]
        for z0, z1 in zip(zs[0::2], zs[1::2]):  # spandrels above and below the windows
            P.append(rd.box((x0, 0.0, z0), (x1, 0.4, z1), material=wall))
        for z0, z1 in rows:
            P.append(rd.box((x0, 0.25, z0), (x1, 0.4, z1), material=glass))  # recessed 25 cm
            P.append(rd.box((x0 - 0.1, -0.08, z0 - 0.08), (x1 + 0.1, 0.0, z0), material=stone))  # sill
    P.append(rd.box((-1.3, -1.2, 3.2), (1.3, 0.0, 3.35), material=stone))  # balcony slab
    P.append(rd.box((-1.3, -1.2, 3.35), (1.3, -1.12, 3.45), material=stone))  # railing kerb
    P.append(rd.box((-1.3, -1.2, 4.2), (1.3, -1.1, 4.3), material=wood))  # handrail
    for x in np.linspace(-1.25, 1.2, 8):
        P.append(rd.box((x, -1.18, 3.45), (x + 0.05, -1.13, 4.2), material=wood))  # railing posts
    P.append(rd.box((-4.5, -0.9, 6.0), (4.5, 0.5, 6.2), material=wood))  # eave
    P.append(rd.gable_roof((-4.5, -0.9, 6.2), (4.5, 1.7), 1.3, axis=0, material=5))
    return P


def _facade(seed):
    M = (
        _mat("gravel", 0.008, contrast=0.8, tint=(0.7, 0.7, 0.7)),  # 0 pavement
        _mat("brick", 0.005, tint=(1.2, 0.7, 0.52)),  # 1 brick wall
        _mat("moon", 0.01, contrast=0.3, tint=(0.45, 0.55, 0.75)),  # 2 glass: dark, low texture
        _mat("moon", 0.008, contrast=0.5, tint=(1.3, 1.3, 1.25), offset=(90.0, 60.0)),  # 3 concrete
        _mat("wood", 0.004, tint=(1.2, 1.1, 1.0)),  # 4 wood
        _mat("gravel", 0.01, tint=(0.55, 0.5, 0.5), angle_deg=90.0),  # 5 roof
    )
    P = [rd.box((-7.0, -7.0, -0.1), (7.0, 1.7, 0.0), material=0)] + _facade_parts()
    return SyntheticSpec("facade", tuple(P), M, (0.0, 0.0, 3.0), 10.0, 15.0, background=SKY,
                         views=_zigzag(-140.0, -40.0, 11, 6.0, 24.0, 10.0), match_dark_threshold=0.0,
                         description="facade: brick wall with 6 windows recessed 0.25 m, sills, a balcony "
                                     "with railing 1.2 m deep, an eave 0.9 m deep")


def _interior(seed):
    M = (
        _mat("wood", 0.0035, projection="z", angle_deg=90.0),  # 0 floor boards
        _mat("moon", 0.006, contrast=0.6, tint=(1.75, 1.65, 1.5)),  # 1 plaster walls, low texture
        _decal("hopper", 0.0014, 0, (0.04, 1.2, 1.85)),  # 2 the portrait (512 x 600 texels: 0.72 x 0.84 m)
        _mat("wood", 0.003, tint=(0.8, 0.7, 0.6)),  # 3 dark wood furniture
        _mat("chelsea", 0.002),  # 4 ball
        _mat("astronaut", 0.002),  # 5 ring
        _mat("coffee", 0.002),  # 6 box
    )
    P = (
        rd.box((-0.2, -0.2, -0.1), (4.5, 4.5, 0.0), material=0),
        rd.box((-0.2, -0.2, 0.0), (0.0, 4.5, 2.6), material=1),  # wall along y (faces +x)
        rd.box((0.0, -0.2, 0.0), (4.5, 0.0, 2.6), material=1),  # wall along x (faces +y)
        rd.box((0.0, 1.2, 1.01), (0.04, 1.916, 1.85), material=2),  # portrait on the first wall
        rd.box((0.6, 0.6, 0.72), (1.8, 1.4, 0.78), material=3),  # table top
        *[rd.box((x, y, 0.0), (x + 0.06, y + 0.06, 0.72), material=3) for x in (0.65, 1.69) for y in (0.65, 1.29)],
        rd.Sphere((1.0, 1.0, 0.93), 0.15, material=4),
        rd.Torus((1.45, 0.85, 0.83), (0.3, -0.2, 1.0), 0.14, 0.04, material=5),
        rd.box((1.3, 1.05, 0.78), (1.65, 1.3, 1.05), material=6),
        rd.box((2.2, 0.0, 0.0), (3.2, 0.5, 1.4), material=3),  # cabinet against the second wall
    )
    return SyntheticSpec("interior", P, M, (1.1, 1.1, 0.8), 3.2, 28.0, background=(0.8, 0.8, 0.78),
                         light=(0.5, 0.4, 0.77), views=_zigzag(0.0, 90.0, 9, 22.0, 34.0, 3.2),
                         match_dark_threshold=0.0,
                         description="interior: room corner, plaster walls, wooden floor, a portrait, "
                                     "a table with a ball, a ring and a box, a cabinet")


_BUILDERS = {"town": _town, "bark": _bark, "blob": _blob, "facade": _facade, "interior": _interior}
SCENES = tuple(_BUILDERS)
_SIZES = {"town": (800, 600), "bark": (640, 480), "blob": (640, 480), "facade": (800, 600), "interior": (640, 480)}


def testbed_spec(name: str, *, seed: int = 0) -> SyntheticSpec:
    """The test-bed scene ``name`` (one of :data:`SCENES`)."""
    if name not in _BUILDERS:
        raise KeyError(f"unknown test-bed scene {name!r}; choose from {', '.join(SCENES)}")
    return _BUILDERS[name](int(seed))


def default_size(name: str) -> tuple[int, int]:
    """(width, height) the scene is rendered at by default."""
    return _SIZES[name]
