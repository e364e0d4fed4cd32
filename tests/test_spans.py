"""The fusion's tasks on the dask dashboard, grouped by iteration and stage (distributed spans)."""

from __future__ import annotations

import dask
from distributed import Client, LocalCluster

from depfusion.service.fusion import STAGES, run_fusion
from depfusion.service.spans import IterationSpans
from depfusion.service.ingest import ingest
from tests.conftest import write_tiny_scene
from depfusion.workers.options import FusionOptions


def test_one_span_per_stage_of_an_iteration():
    spans = IterationSpans(3)
    a, b = spans.annotation("repair"), spans.annotation("repair")
    assert a == b and a["span"]["name"] == ("iteration 3", "repair")
    assert spans.annotation("depth")["span"]["ids"][0] == a["span"]["ids"][0]  # one iteration span
    assert spans.annotation("depth")["span"]["ids"][1] != a["span"]["ids"][1]  # a child per stage
    task = spans.task("depth", lambda x: x + 1)(1, dask_key_name="depth-it003")
    assert task.dask.layers["depth-it003"].annotations == spans.annotation("depth")
    assert dask.compute(task, scheduler="sync") == (2,)


def test_a_distributed_run_groups_its_tasks_by_iteration_and_stage(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    store = ingest(scene.root, tmp_path / "s.zarr")
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        run_fusion(store, FusionOptions(num_iterations=2, min_iterations=2), scheduler=client)
        spans = cluster.scheduler.extensions["spans"].spans.values()
        named = {}
        for s in spans:
            named.setdefault(s.name, set()).update(g.name for g in s.groups)
    for k in (1, 2):
        stages = [st for st in STAGES if st != "initialise" and (k == 1 or st != "visibility")]
        for stage in stages:
            groups = named.get((f"iteration {k}", stage), set())
            assert groups == {stage}, (k, stage, groups)  # the task group of the stage's keys
    assert ("iteration 1",) in named  # the parent of the stages
