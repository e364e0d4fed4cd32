"""Every per-camera task opens the images of its camera and of the cameras it shares a pair with,
never every camera's (docs/service.md: no process holds all images); counted on 8 cameras."""

from __future__ import annotations

import collections

import numpy as np
from dask.callbacks import Callback
from dask.utils import key_split

from depfusion.service.tasks import discontinuity as discontinuity_tasks
from depfusion.service.fusion import run_fusion
from depfusion.service.match import match_scene
from depfusion.service.plan import make_plan
from depfusion.service.state import read_state
from depfusion.service.synth import make_synthetic
from depfusion.service.ingest import ingest
from depfusion.storage.copying import copy_store
from depfusion.storage.store import Store, open_store
from depfusion.workers.options import FusionOptions

# every test that compares colours runs: the far side (default) and the released lines (from iteration 2)
OPTIONS = FusionOptions(num_iterations=2, min_iterations=2, keep_discontinuity_from=1)


def images_opened(store, options) -> dict[str, list[str]]:
    """The camera ids whose images each task of a fusion of ``store`` read (sync scheduler)."""
    opened = collections.defaultdict(list)
    current = {}
    real = Store.read_image

    def counting(self, camera_id):
        opened[current["key"]].append(camera_id)
        return real(self, camera_id)

    def pretask(key, dsk, state):
        current["key"] = key

    Store.read_image = counting
    try:
        with Callback(pretask=pretask):
            run_fusion(store, options, scheduler="sync")
    finally:
        Store.read_image = real
    return opened


def test_each_task_opens_its_camera_and_its_partners_images(tmp_path):
    scene = make_synthetic("castle", tmp_path / "castle", width=96, height=72, num_cameras=8)
    store = ingest(scene.root, tmp_path / "castle.zarr")
    plan = make_plan(open_store(store), OPTIONS)
    assert len(plan.camera_ids) == 8
    assert max(len(plan.partners(c)) for c in plan.main) < 7  # so the bound below says something
    opened = images_opened(store, OPTIONS)
    discontinuity = {k: v for k, v in opened.items() if key_split(k) == "discontinuity"}
    assert len(discontinuity) == OPTIONS.num_iterations * len(plan.main)
    for key, ids in opened.items():
        stage, camera = key_split(key), key.rsplit("-", 1)[1]
        assert stage in ("initialise", "discontinuity", "visibility"), key  # no other task opens an image
        allowed = {camera} | set(plan.partners(camera))
        assert set(ids) <= allowed, (key, ids, sorted(allowed))
        if stage == "discontinuity":
            assert len(ids) == len(set(ids)) <= 1 + len(plan.partners(camera))  # each image once


def test_partners_that_are_all_other_cameras_fuse_as_every_camera_did(tmp_path, monkeypatch):
    """With every pair matched, a camera's partners are all the others: the colour tests compare with
    the same images as when they compared with every camera, and the fused maps are the same."""
    scene = make_synthetic("castle", tmp_path / "castle", width=96, height=72, num_cameras=4, match=False)
    match_scene(scene.root, max_pairs_per_camera=3)
    store = ingest(scene.root, tmp_path / "castle.zarr")
    plan = make_plan(open_store(store), OPTIONS)
    assert all(set(plan.partners(c)) == set(plan.camera_ids) - {c} for c in plan.main)
    partners = copy_store(store, tmp_path / "partners.zarr")
    run_fusion(partners, OPTIONS, scheduler="sync")
    monkeypatch.setattr(discontinuity_tasks, "colour_partners", lambda plan, camera: set(plan.camera_ids) - {camera})
    every = copy_store(store, tmp_path / "every.zarr")
    run_fusion(every, OPTIONS, scheduler="sync")
    a, b = open_store(partners), open_store(every)
    for c in plan.main:
        for name in ("depth", "visibility_discontinuity"):
            np.testing.assert_array_equal(read_state(a, 2, c, name), read_state(b, 2, c, name), err_msg=f"{c} {name}")
