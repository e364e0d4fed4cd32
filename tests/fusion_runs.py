"""What the job and fault tests share: one small fused castle and how to compare its final maps."""

from __future__ import annotations

import numpy as np
import pytest

from depfusion.service.fusion import run_fusion
from depfusion.service.state import read_state
from depfusion.service.synth import make_synthetic
from depfusion.service.ingest import ingest
from depfusion.storage.copying import copy_store
from depfusion.storage.store import open_store
from depfusion.workers.evaluation import depth_quality
from depfusion.workers.options import FusionOptions

ITERATIONS = 2
OPTIONS = FusionOptions(num_iterations=ITERATIONS, min_iterations=ITERATIONS)


def final_maps(location, iteration=ITERATIONS):
    """Depth and visibility of every main camera after ``iteration``."""
    s = open_store(location)
    main_cams = s.committed("fusion")["metadata"]["main_cameras"]
    return {c: (read_state(s, iteration, c, "depth"), read_state(s, iteration, c, "visibility_discontinuity"))
            for c in main_cams}


def fuse_small_castle(root, options):
    """The 160x120, 4-camera synthetic castle fused with ``options`` (sync scheduler) under ``root``:
    the scene, the store, the FusionResult and the iteration logs."""
    scene = make_synthetic("castle", root / "castle", width=160, height=120, num_cameras=4)
    store = ingest(scene.root, root / "castle.zarr")
    log = []
    result = run_fusion(store, options, scheduler="sync", progress=log.append)
    return scene, store, result, log


def quality_against_mean(scene, location, cameras, iteration):
    """Mean over ``cameras`` of :func:`workers.evaluation.depth_quality` for the per-pixel mean
    depths (3.3.3) and for the fused depths of ``iteration``: two dicts, and the per-camera rows."""
    s = open_store(location)
    before, after = [], []
    for c in cameras:
        gt = np.load(scene.root / "gt" / "depth" / f"{c}.npy")
        d0 = read_state(s, 0, c, "depth")
        before.append(depth_quality(d0, d0 > 0, gt))
        after.append(depth_quality(read_state(s, iteration, c, "depth"),
                                   read_state(s, iteration, c, "visibility_discontinuity") >= 1, gt))
    mean = lambda rows: {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}  # noqa: E731
    return mean(before), mean(after), before, after


def assert_same_maps(got, want):
    assert got.keys() == want.keys()
    for c in want:
        np.testing.assert_allclose(got[c][0], want[c][0], rtol=1e-5, atol=0, err_msg=c)  # solver tolerance 1e-6
        np.testing.assert_array_equal(got[c][1], want[c][1], err_msg=c)


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """A 160x120, 4-camera synthetic castle, ingested."""
    root = tmp_path_factory.mktemp("castle")
    scene = make_synthetic("castle", root / "castle", width=160, height=120, num_cameras=4)
    return ingest(scene.root, root / "ingested.zarr")


@pytest.fixture(scope="module")
def reference(ingested, tmp_path_factory):
    """The final maps of an uninterrupted run with ``OPTIONS`` (sync scheduler)."""
    out = copy_store(ingested, tmp_path_factory.mktemp("ref") / "ref.zarr")
    run_fusion(out, OPTIONS, scheduler="sync")
    return final_maps(out)
