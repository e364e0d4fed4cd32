"""Shared fixtures: a tiny valid scene built by construction."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from depfusion.storage import images
from depfusion.storage.scene import Camera, Pair, Scene, write_matches, write_scene
from depfusion.workers import geometry

def _middlebury() -> Path:
    """Middlebury data for the real-data tests: ``$DEPFUSION_MIDDLEBURY`` when set (a folder
    holding ``templeRing/``), else the repository's bundled subset (``scenes/``, views 13-21)."""
    import os

    return Path(os.environ.get("DEPFUSION_MIDDLEBURY") or Path(__file__).resolve().parents[1] / "scenes")


MIDDLEBURY = _middlebury()


def look_at(C, target, up=(0.0, -1.0, 0.0)):
    """Rotation (world to camera) of a camera at C looking at target, y down."""
    C = np.asarray(C, float)
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def tiny_cameras(n=3, width=64, height=48, radius=4.0):
    K = np.array([[60.0, 0, (width - 1) / 2], [0, 60.0, (height - 1) / 2], [0, 0, 1]])
    cams = []
    for i in range(n):
        a = np.radians(-10 + 10 * i)
        C = np.array([radius * np.sin(a), 0.0, -radius * np.cos(a)])
        R = look_at(C, (0, 0, 0))
        cams.append(Camera(f"cam{i:02d}", f"images/cam{i:02d}.png", width, height, K, R, C))
    return cams


def write_tiny_scene(root: Path, n=3, npoints=200, seed=0) -> Scene:
    """A valid scene: n cameras, random RGB images, exact matches of random points."""
    rng = np.random.default_rng(seed)
    cams = tiny_cameras(n)
    for c in cams:
        images.write_image(root / c.image, rng.integers(0, 256, (c.height, c.width, 3), dtype=np.uint8))
    X = rng.uniform(-0.5, 0.5, (npoints, 3))
    pairs = []
    for a, b in zip(cams[:-1], cams[1:]):
        xa, _ = geometry.project(a.K, a.R, a.C, X)
        xb, _ = geometry.project(b.K, b.R, b.C, X)
        rel = f"pairs/{a.id}-{b.id}.npz"
        write_matches(root, rel, xa, xb)
        pairs.append(Pair((a.id, b.id), matches=rel))
    scene = Scene(root, tuple(cams), tuple(pairs), None, np.array([[-1.0, -1, -1], [1, 1, 1]]))
    write_scene(scene, root)
    return scene


@pytest.fixture
def tiny_scene(tmp_path) -> Scene:
    return write_tiny_scene(tmp_path / "scene")
