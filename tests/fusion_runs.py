"""What the job and fault tests share: one small fused castle and how to compare its final maps."""

from __future__ import annotations

import numpy as np
import pytest

from service.fusion import run_fusion
from service.state import read_state
from service.synth import make_synthetic
from storage.store import copy_store, ingest, open_store
from workers.options import FusionOptions

ITERATIONS = 2
OPTIONS = FusionOptions(num_iterations=ITERATIONS, min_iterations=ITERATIONS)


def final_maps(location, iteration=ITERATIONS):
    """Depth and visibility of every main camera after ``iteration``."""
    s = open_store(location)
    main_cams = s.committed("fusion")["metadata"]["main_cameras"]
    return {c: (read_state(s, iteration, c, "depth"), read_state(s, iteration, c, "visibility_discontinuity"))
            for c in main_cams}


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
