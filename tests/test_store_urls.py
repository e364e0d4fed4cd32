"""Stores beyond one disk: the store API on zarr's MemoryStore, and a file:// URL store end to end."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import zarr

from depfusion.service.cli import main
from depfusion.service.state import read_state
from depfusion.storage import jobstate
from depfusion.service.ingest import ingest
from depfusion.storage import store as st
from depfusion.storage.copying import copy_store
from tests.conftest import write_tiny_scene


@pytest.fixture
def memory_store(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    zs = zarr.storage.MemoryStore()
    name = ingest(scene.root, zs)
    return scene, zs, name


def test_memory_store_round_trip(memory_store):
    scene, zs, name = memory_store
    assert name.startswith("memory://")
    s = st.open_store(zs, "r+")
    assert s.location == name and not s.local
    assert s.camera_ids == scene.camera_ids and s.pair_names() == ("cam00-cam01", "cam01-cam02")
    assert s.read_image("cam00").shape == (48, 64, 3)
    (a, b), xi, xj, X = s.read_pair("cam00-cam01")
    assert (a, b) == ("cam00", "cam01") and X.shape == (200, 3)
    assert list(s.steps()) == ["ingest"]
    again = st.open_store(name)  # reopened by its name in this process (in-process runs)
    assert again.camera_ids == s.camera_ids


def test_memory_store_steps_write_commit_rerun(memory_store):
    _, zs, _ = memory_store
    s = st.open_store(zs, "r+")
    path = st.state_path(1, "depth", "cam00")
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    s.write_array(path, depth, dims=("y", "x"), step="depth-it001")
    assert s.committed("depth-it001") is None
    with pytest.raises(KeyError, match="not committed"):
        s.read_array(path, step="depth-it001")
    rec = s.commit("depth-it001", {"k": 1}, arrays=[path])
    assert s.committed("depth-it001") == rec and set(s.steps()) == {"ingest", "depth-it001"}
    np.testing.assert_array_equal(s.read_array(path, step="depth-it001"), depth)
    assert s.open_array(path).metadata.dimension_names == ("y", "x")
    s.write_array(path, depth + 1, dims=("y", "x"), step="depth-it001")  # a re-run uncommits first
    assert s.committed("depth-it001") is None
    s.commit("depth-it001", {"k": 2}, arrays=[path])
    np.testing.assert_array_equal(s.read_array(path), depth + 1)
    s.uncommit("depth-it001")
    assert list(s.steps()) == ["ingest"]
    with pytest.raises(ValueError, match="reserved"):
        s.write_array("_job/x", depth, dims=("y", "x"))
    with pytest.raises(ValueError, match="read-only"):
        st.open_store(zs, "r").commit("x", {})


def test_memory_store_job_records(memory_store):
    _, zs, _ = memory_store
    s = st.open_store(zs, "r+")
    lock = {"job_id": "a", "pid": 1, "host": "h", "started": "t"}
    assert jobstate.create_lock(s, lock) and jobstate.read_lock(s) == lock
    assert not jobstate.create_lock(s, dict(lock, job_id="b"))  # exclusive
    assert jobstate.read_lock(s)["job_id"] == "a"
    jobstate.delete_lock(s)
    assert jobstate.read_lock(s) is None and jobstate.create_lock(s, dict(lock, job_id="b"))
    jobstate.write_job(s, {"job_id": "b", "state": "running"})
    assert jobstate.read_job(s)["state"] == "running"
    jobstate.append_log(s, [{"event": "stage", "n": 1}])
    jobstate.append_log(s, [{"event": "stage", "n": 2}, {"event": "job", "n": 3}])
    assert [r["n"] for r in jobstate.read_log(s)] == [1, 2, 3]
    jobstate.write_cancel(s, {"job_id": "b"})
    assert jobstate.read_cancel(s) == {"job_id": "b"}
    jobstate.delete_cancel(s)
    assert jobstate.read_cancel(s) is None


def test_url_errors_name_the_url(tmp_path):
    url = f"file://{tmp_path}/missing.zarr"
    with pytest.raises(st.StoreError, match="missing.zarr"):
        st.open_store(url)
    scene = write_tiny_scene(tmp_path / "scene")
    out = f"file://{tmp_path}/u.zarr"
    ingest(scene.root, out)
    with pytest.raises(st.StoreError, match="--overwrite"):
        ingest(scene.root, out)
    ingest(scene.root, out, overwrite=True)
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "keep.txt").write_text("x")
    with pytest.raises(st.StoreError, match="not a depfusion store"):
        ingest(scene.root, f"file://{tmp_path}/plain", overwrite=True)
    assert (tmp_path / "plain" / "keep.txt").read_text() == "x"


def test_file_url_store_end_to_end(tmp_path, capsys):
    """run, status on a file:// URL (zarr's FsspecStore), equal to the same run on a plain path."""
    from depfusion.service.synth import make_synthetic

    scene = make_synthetic("castle", tmp_path / "castle", width=160, height=120, num_cameras=4)
    url = f"file://{tmp_path}/url.zarr"
    for out in (url, str(tmp_path / "path.zarr")):
        assert main(["run", str(scene.root), "--out", out, "--scheduler", "threads", "--iterations", "1"]) == 0
    assert "fused file://" in capsys.readouterr().out
    assert main(["status", url, "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["state"] == "done" and status["committed_iterations"] == [0, 1] and status["store"] == url
    a, b = st.open_store(url), st.open_store(tmp_path / "path.zarr")
    assert not a.local and a.committed("fusion") and set(a.steps()) == set(b.steps())
    for c in a.committed("fusion")["metadata"]["main_cameras"]:
        np.testing.assert_array_equal(read_state(a, 1, c, "depth"), read_state(b, 1, c, "depth"))
    # the URL store is an ordinary zarr v3 store on disk: the same arrays through a path
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        root = zarr.open_group(tmp_path / "url.zarr", mode="r")
    assert root.attrs["depfusion"]["layout"] == st.LAYOUT
    assert json.loads((tmp_path / "url.zarr" / "_job" / "job.json").read_text())["state"] == "done"
    assert (tmp_path / "url.zarr" / "_job" / "lock.json").exists() is False
    # copies between a path and a URL
    back = copy_store(url, tmp_path / "copy.zarr")
    assert set(st.open_store(back).steps()) == set(a.steps())


def test_a_group_another_task_is_still_writing_is_read_again(tmp_path, monkeypatch):
    """fsspec stores write zarr.json in place: a task creating state/itKKK beside another may read
    it empty (JSONDecodeError); the store reads it again instead of failing the task."""
    scene = write_tiny_scene(tmp_path / "scene")
    url = f"file://{tmp_path}/s.zarr"
    ingest(scene.root, url)
    s = st.open_store(url, "r+")
    s.write_array("state/it001/a", np.zeros(3), dims=("x",))  # the group exists now
    real = zarr.Group.__getitem__
    failures = []

    def half_written(self, key):
        if key == "it001" and len(failures) < 2:
            failures.append(key)
            raise json.JSONDecodeError("Expecting value", "", 0)
        return real(self, key)

    monkeypatch.setattr(zarr.Group, "__getitem__", half_written)
    s.write_array("state/it001/b", np.ones(3), dims=("x",))
    assert failures == ["it001", "it001"]
    np.testing.assert_array_equal(s.read_array("state/it001/b"), np.ones(3))
    monkeypatch.setattr(st, "_HALF_WRITTEN_RETRIES", 1)
    failures.clear()
    with pytest.raises(json.JSONDecodeError):  # still half written after the retries: the error stands
        s.write_array("state/it001/c", np.ones(3), dims=("x",))


def test_export_report_evaluate_read_a_file_url_store(tmp_path, capsys):
    """export, report and evaluate take a URL store like run does, with the same results as its path."""
    from depfusion.service.synth import make_synthetic

    scene = make_synthetic("castle", tmp_path / "castle", width=160, height=120, num_cameras=4)
    url = f"file://{tmp_path}/url.zarr"
    assert main(["run", str(scene.root), "-o", url, "--scheduler", "sync", "--iterations", "1"]) == 0
    copy_store(url, tmp_path / "path.zarr")
    for store, tag in ((url, "url"), (str(tmp_path / "path.zarr"), "path")):
        assert main(["export", store, "-o", str(tmp_path / f"{tag}.ply")]) == 0
        assert main(["report", store, "-o", str(tmp_path / f"{tag}-report"), "--no-3d"]) == 0
        assert main(["evaluate", store, "--scene", str(scene.root), "--json"]) == 0
    out = capsys.readouterr().out
    scores = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert len(scores) == 2 and scores[0]["fscore"] == scores[1]["fscore"] and scores[0]["result"] == url
    assert (tmp_path / "url.ply").read_bytes() == (tmp_path / "path.ply").read_bytes()
    assert "depfusion report: url.zarr" in (tmp_path / "url-report" / "index.html").read_text()


def test_ingest_and_validate_take_a_url(tmp_path, monkeypatch, capsys):
    """`ingest -o file://...` writes the store at the URL (not a folder named 'file:' here), `validate` reads it."""
    monkeypatch.chdir(tmp_path)
    scene = write_tiny_scene(tmp_path / "scene")
    url = f"file://{tmp_path}/u.zarr"
    assert main(["ingest", str(scene.root), "-o", url]) == 0
    assert (tmp_path / "u.zarr" / "zarr.json").is_file() and not (tmp_path / "file:").exists()
    assert main(["validate", url]) == 0
    assert "valid (layout 1)" in capsys.readouterr().out
