"""The realistic test bed (benchmarks/testbed.py, benchmarks/testbed_scenes.py): scene specs, the perturbed
copy of a scene, and the ground-truth check of the matches."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from depfusion.service.synth import make_synthetic
from depfusion.storage.scene import load_scene
from depfusion.workers import geometry
from depfusion.workers import synthetic as rd

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import testbed  # noqa: E402
import testbed_scenes  # noqa: E402


@pytest.fixture(scope="module")
def specs():
    return {name: testbed_scenes.testbed_spec(name) for name in testbed_scenes.SCENES}


def test_every_scene_meets_the_test_bed_brief(specs):
    assert len(specs) >= 5
    for name, spec in specs.items():
        views = np.array(spec.views)
        assert 8 <= len(views) <= 12, name
        assert 90.0 <= views[:, 0].max() - views[:, 0].min() <= 240.0, name
        assert len(np.unique(views[:, 1])) >= 2, name  # several elevations
        w, h = testbed_scenes.default_size(name)
        assert w >= 640 and h >= 480, name
        assert max(spec.background) > 0.5 and spec.match_dark_threshold == 0.0, name  # a sky, nothing masked
        photos = [m for m in spec.materials if isinstance(m, rd.PhotoMaterial)]
        assert photos and all(m.source for m in photos), name
    low = [m for s in specs.values() for m in s.materials if isinstance(m, rd.PhotoMaterial) and m.contrast <= 0.5]
    assert len(low) >= 3  # low-texture surfaces in several scenes


def test_every_camera_sees_the_scene_and_the_ground(specs):
    for name, spec in specs.items():
        for K, R, C in rd.orbit_cameras(spec.target, spec.views, width=64, height=48):
            depth = rd.depth_map(spec.primitives, K, R, C, 64, 48)
            assert (depth > 0).mean() > 0.4, name


def test_perturbed_copy_is_the_scene_make_synthetic_perturbs(tmp_path):
    exact = make_synthetic("castle", tmp_path / "exact", width=64, height=48, num_cameras=3, match=False, seed=4)
    direct = make_synthetic("castle", tmp_path / "direct", width=64, height=48, num_cameras=3, match=False, seed=4,
                            perturb_centres=0.003)
    testbed.perturbed_copy(exact.root, tmp_path / "copy", 0.003, 4)
    copy = load_scene(tmp_path / "copy")
    for a, b in zip(copy.cameras, direct.cameras):
        assert np.array_equal(a.C, b.C) and np.array_equal(a.R, b.R)
    assert not np.allclose(copy.cameras[0].C, exact.cameras[0].C)
    info = json.loads((tmp_path / "copy" / "gt" / "info.json").read_text())
    assert info == json.loads((tmp_path / "direct" / "gt" / "info.json").read_text())


def test_match_errors_are_zero_for_true_matches_and_the_shift_otherwise():
    spec_prims = [rd.box((-2.0, -2.0, -0.1), (2.0, 2.0, 0.0)), rd.Sphere((0.0, 0.0, 0.5), 0.5)]
    cams = rd.orbit_cameras((0.0, 0.0, 0.3), [(-100.0, 30.0, 4.0), (-85.0, 35.0, 4.0)], width=80, height=60)

    class Cam:
        def __init__(self, K, R, C):
            self.K, self.R, self.C = K, R, C

    a, b = Cam(*cams[0]), Cam(*cams[1])
    depth = rd.depth_map(spec_prims, a.K, a.R, a.C, 80, 60)
    ys, xs = np.nonzero(depth > 0)
    xa = np.column_stack([xs, ys]).astype(np.float32)
    X = geometry.back_project(a.K, a.R, a.C, xa, depth[ys, xs])
    xb, _ = geometry.project(b.K, b.R, b.C, X)
    err = testbed.match_errors(spec_prims, a, b, xa, xb.astype(np.float32))
    assert np.max(err) < 1e-3  # float32 coordinates
    shifted = testbed.match_errors(spec_prims, a, b, xa, (xb + [2.0, 0.0]).astype(np.float32))
    assert np.allclose(shifted, 2.0, atol=1e-3)
    miss = np.argwhere(depth == 0)[:, ::-1].astype(np.float32)  # pixels (x, y) that see the sky
    assert len(miss) > 0
    assert np.all(np.isinf(testbed.match_errors(spec_prims, a, b, miss, miss)))
