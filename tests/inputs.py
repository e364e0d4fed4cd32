"""Small valid inputs of every kind depfusion reads, for the bad-input and fuzz tests.

Each builder writes into a fresh folder and returns what the command line
takes: a scene (with a matches pair and a disparity pair), a COLMAP model
(text or binary) with its images, a Middlebury par file with its images.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from depfusion.storage import images
from depfusion.storage.scene import Pair, load_scene, write_scene

from tests.conftest import write_tiny_scene
from tests.test_import_colmap import (
    CENTRES,
    RNG_POINTS,
    make_model,
    noise_images,
    write_binary_model,
    write_text_model,
)
from tests.test_import_middlebury import K as PAR_K
from tests.test_import_middlebury import _line, _rig

COLMAP_NAMES = ["a.png", "b.png", "c.png"]


def scene(root: Path) -> Path:
    """The tiny 3-camera scene of ``tests.conftest`` plus a disparity pair (cam00, cam02)."""
    s = write_tiny_scene(root)
    disparity = np.full((48, 64), 2.0, np.float32)
    np.save(root / "pairs" / "cam00-cam02.npy", disparity)
    eye = np.eye(3)
    s = s.with_pairs(s.pairs + (Pair(("cam00", "cam02"), disparity="pairs/cam00-cam02.npy", H1=eye, H2=eye),))
    write_scene(s, root)
    load_scene(root)
    return root


def colmap(root: Path, encoding: str = "text", model: str = "SIMPLE_RADIAL") -> tuple[Path, Path]:
    """A 3-image COLMAP model (one camera of ``model``, 64 x 48) and its images: (model dir, images dir)."""
    params = {"SIMPLE_RADIAL": [66.0, 31.5, 24.5, 0.01], "PINHOLE": [70.0, 72.0, 32.3, 23.9]}[model]
    cams, imgs, pts = make_model([(model, 64, 48, params)], CENTRES, COLMAP_NAMES, RNG_POINTS)
    noise_images(root / "imgs", COLMAP_NAMES, 64, 48)
    (write_text_model if encoding == "text" else write_binary_model)(root / "model", cams, imgs, pts)
    return root / "model", root / "imgs"


def middlebury(root: Path) -> tuple[Path, Path]:
    """A 3-view Middlebury par file and its images in one folder: (par file, images dir)."""
    root.mkdir(parents=True, exist_ok=True)
    rots, ts = _rig(3)
    names = [f"toyR{k:04d}.png" for k in range(1, 4)]
    lines = [str(len(names))] + [_line(n, PAR_K, R, t) for n, R, t in zip(names, rots, ts)]
    (root / "toy_par.txt").write_text("\n".join(lines) + "\n")
    rng = np.random.default_rng(0)
    for name in names:
        images.write_image(root / name, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    return root / "toy_par.txt", root
