"""Jobs in one process: the store's lock, job state and log, status, cancel and resume (dask's sync scheduler)."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import pytest
from dask.utils import key_split

from depfusion.service import jobs, lease
from depfusion.service.cli import main
from depfusion.service.fusion import FusionMonitor, STAGES, run_fusion
from depfusion.service.state import step_name
from depfusion.storage import jobstate
from depfusion.storage.copying import copy_store
from depfusion.storage.store import StoreError, open_store
from depfusion.workers.options import FusionOptions

from tests.fusion_runs import OPTIONS, assert_same_maps, final_maps, ingested, reference  # noqa: F401


@pytest.fixture
def store(ingested, tmp_path):
    return copy_store(ingested, tmp_path / "job.zarr")


def test_task_keys_name_their_stage():
    for stage in STAGES:
        for key in (step_name(stage, 2, "cam03"), step_name(stage, 12), step_name(stage, 1, "cam00-cam01")):
            assert key_split(key) == stage


def test_lock_refuses_a_second_job_and_names_the_first(store, capsys):
    s = open_store(store, "r+")
    held = lease.acquire(s, "job-a")
    lock = jobstate.read_lock(s)
    assert lock["pid"] == os.getpid() and lock["host"] == socket.gethostname() and lock["started"]
    assert lock["lease_s"] == lease.LEASE_S and lease.lock_info(s).state == "live"
    with pytest.raises(jobs.JobLockedError) as exc:
        lease.acquire(s, "job-b")
    msg = str(exc.value)
    assert "job-a" in msg and f"pid {os.getpid()}" in msg and socket.gethostname() in msg and lock["started"] in msg
    with pytest.raises(jobs.JobLockedError):  # a live holder is never broken
        lease.acquire(s, "job-b", take_stale=True)
    # the command line refuses too (exit 2), naming the holder, and leaves the lock alone
    assert main(["run", str(store), "--out", str(store), "--scheduler", "sync", "--iterations", "1"]) == 2
    assert "job-a" in capsys.readouterr().err
    assert jobstate.read_lock(s)["job_id"] == "job-a"
    assert held.release() is True and jobstate.read_lock(s) is None


def age_lock(s, seconds):
    """Make the store's lock look last written ``seconds`` ago (its file's mtime)."""
    path = s.path / jobstate.LOCK
    t = path.stat().st_mtime - seconds
    os.utime(path, (t, t))


def test_stale_lock_is_taken_by_resume_only(store):
    s = open_store(store, "r+")
    old = {"job_id": "old", "token": "t", "pid": 1, "host": "elsewhere.example", "started": "x", "lease_s": 5}
    assert jobstate.create_lock(s, old)
    with pytest.raises(jobs.JobLockedError, match="another job holds"):  # renewed just now: live, any host
        lease.acquire(s, "new", take_stale=True)
    age_lock(s, 6)
    assert lease.lock_info(s).state == "stale"
    with pytest.raises(jobs.JobLockedError, match="resume"):
        lease.acquire(s, "new")
    held = lease.acquire(s, "new", take_stale=True)
    assert jobstate.read_lock(s)["job_id"] == "new" and held.release()


def test_run_fusion_holds_the_lock_as_the_command_line_does(store):
    s = open_store(store, "r+")
    held = lease.acquire(s, "job-a")
    with pytest.raises(jobs.JobLockedError, match="job job-a"):
        run_fusion(store, OPTIONS, scheduler="sync")
    assert s.committed("iteration-it000") is None  # refused before any work
    held.release()
    seen = []

    class Watch(FusionMonitor):
        def begin_iteration(self, iteration, totals):
            seen.append(lease.lock_info(open_store(store, "r+")).state)

    run_fusion(store, FusionOptions(num_iterations=1, min_iterations=1), scheduler="sync", monitor=Watch())
    assert seen == ["live", "live"] and jobstate.read_lock(s) is None


def test_run_records_state_log_and_status(store, reference, capsys):
    assert main(["run", str(store), "--out", str(store), "--scheduler", "sync", "--iterations", "2"]) == 0
    out = capsys.readouterr().out
    assert "iteration  2" in out and "fused" in out
    assert main(["status", str(store), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["state"] == "done" and status["iteration"] == 2 and status["committed_iterations"] == [0, 1, 2]
    assert status["error"] is None and status["lock"] is None and status["elapsed_s"] > 0
    assert set(status) >= {"state", "iteration", "stage", "committed_iterations", "error"}
    assert status["progress"]["depth"] == [1, 1]
    assert main(["status", str(store)]) == 0
    text = capsys.readouterr().out
    assert "done" in text and "committed  iterations [0, 1, 2]" in text
    log = jobstate.read_log(open_store(store))
    stages = [(r["iteration"], r["stage"]) for r in log if r["event"] == "stage"]
    assert stages[0] == (0, "initialise")
    assert {(1, s) for s in STAGES[1:]} <= set(stages) and (2, "visibility") not in stages
    assert all(r["seconds"] >= 0 and r["tasks"] >= 1 for r in log if r["event"] == "stage")
    depth = [r for r in log if r["event"] == "stage" and r["stage"] == "depth"]
    assert len(depth) == 2 and all(sum(r["sweep_threads"].values()) == r["solver_iterations"] for r in depth)
    assert all(set(r["sweep_ms"]) == set(r["sweep_threads"]) for r in depth)
    # the 5.3 schedule, the final solve at solver_tolerance (3.9.1)
    assert [r["tolerance"] for r in depth] == pytest.approx(
        [OPTIONS.solver_tolerance_at(r["iteration"], final=r["iteration"] == OPTIONS.num_iterations) for r in depth])
    assert depth[-1]["tolerance"] == OPTIONS.solver_tolerance
    assert [r["state"] for r in log if r["event"] == "job"] == ["running", "done"]
    assert_same_maps(final_maps(store), reference)


class _Crash(FusionMonitor):
    """Raises (like a killed driver, without any cleanup) after ``n`` tasks of iteration ``k``."""

    def __init__(self, k, n):
        self.k, self.n, self.seen, self.it = k, n, 0, None

    def begin_iteration(self, iteration, totals):
        self.it = iteration

    def task_done(self, key):
        if self.it == self.k:
            self.seen += 1
            if self.seen == self.n:
                raise SystemExit("crash")


def test_resume_after_a_crash_mid_iteration_equals_an_uninterrupted_run(store, reference):
    with pytest.raises(SystemExit):
        run_fusion(store, OPTIONS, scheduler="sync", monitor=_Crash(2, 6))
    s = open_store(store)
    assert s.committed("iteration-it001") and not s.committed("iteration-it002") and not s.committed("fusion")
    assert any("-it002" in name for name in s.steps())  # a part of iteration 2 was done; it is simply run again
    result = run_fusion(store, None, scheduler="sync", resume=True)  # options and cameras from the store
    assert result.resumed_from == 1 and result.iterations == 2 and [e["iteration"] for e in result.log] == [0, 1, 2]
    assert_same_maps(final_maps(store), reference)
    again = run_fusion(store, None, scheduler="sync", resume=True)  # nothing left to do
    assert again.iterations == 2 and again.resumed_from == 2


def test_resume_after_a_crash_between_solve_groups_equals_an_uninterrupted_run(store, ingested, tmp_path):
    """5.2's groups: the crash comes after the first group's depth task of iteration 2 committed."""
    options = FusionOptions(num_iterations=2, min_iterations=2, max_cameras_per_solve=2)
    ref = copy_store(ingested, tmp_path / "ref.zarr")
    run_fusion(ref, options, scheduler="sync")
    class AfterFirstGroup(FusionMonitor):
        def task_done(self, key):
            if key == "depth-it002-group00":
                raise SystemExit("crash")

    with pytest.raises(SystemExit):
        run_fusion(store, options, scheduler="sync", monitor=AfterFirstGroup())
    s = open_store(store)
    assert s.committed("depth-it002-group00") and not s.committed("depth-it002")
    result = run_fusion(store, None, scheduler="sync", resume=True)
    assert result.resumed_from == 1 and result.iterations == 2
    assert_same_maps(final_maps(store), final_maps(ref))


def test_resume_of_a_store_fused_before_an_option_existed(store, reference):
    with pytest.raises(SystemExit):
        run_fusion(store, OPTIONS, scheduler="sync", monitor=_Crash(2, 6))
    s = open_store(store, "r+")
    first = s.committed("iteration-it000")
    plan = first["metadata"]["plan"]
    for name in ("solver_tolerance_start", "solver_tolerance_decay", "max_cameras_per_solve",
                 "coupled_final_solve"):  # as written before these options
        del plan["options"][name]
    s.commit("iteration-it000", first["metadata"], arrays=first["arrays"])
    result = run_fusion(store, None, scheduler="sync", resume=True)  # they take their defaults
    assert result.resumed_from == 1 and result.iterations == 2
    assert_same_maps(final_maps(store), reference)


def test_resume_refuses_other_options(store):
    with pytest.raises(SystemExit):
        run_fusion(store, OPTIONS, scheduler="sync", monitor=_Crash(1, 2))
    with pytest.raises(StoreError, match="other main cameras or options"):
        run_fusion(store, FusionOptions(num_iterations=2, min_iterations=2, beta=0.06), scheduler="sync", resume=True)


def test_cancel_stops_the_job_and_resume_finishes_it(store, reference, monkeypatch):
    s = open_store(store, "r+")
    errors = []
    import depfusion.service.fusion
    discontinuity = depfusion.service.fusion.discontinuity_task

    def held_at_iteration_2(plan, k, *args, **kwargs):  # the job waits for the cancel request in iteration 2
        deadline = time.monotonic() + 60
        while k == 2 and jobstate.read_cancel(open_store(store)) is None and time.monotonic() < deadline:
            time.sleep(0.02)
        return discontinuity(plan, k, *args, **kwargs)

    monkeypatch.setattr(depfusion.service.fusion, "discontinuity_task", held_at_iteration_2)  # (sync: runs in this process)

    def drive():
        try:
            jobs.run_job(store, OPTIONS, cluster=jobs.ClusterSpec("sync"))
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    t = threading.Thread(target=drive)
    t.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and 1 not in ((jobstate.read_job(s) or {}).get("committed_iterations") or []):
        time.sleep(0.05)
    status = jobs.cancel_job(store, wait=60)
    t.join(60)
    assert not t.is_alive()
    assert status["state"] == "cancelled" and status["lock"] is None
    assert len(errors) == 1 and type(errors[0]).__name__ == "FusionStopped"
    assert not s.committed("fusion") and status["committed_iterations"][:2] == [0, 1]
    with pytest.raises(jobs.JobError, match="no queued or running job"):
        jobs.cancel_job(store)
    monkeypatch.setattr(depfusion.service.fusion, "discontinuity_task", discontinuity)
    result, record = jobs.run_job(store, resume=True, cluster=jobs.ClusterSpec("sync"))
    assert record["command"] == "resume" and jobs.job_status(store)["state"] == "done"
    assert_same_maps(final_maps(store), reference)


def test_status_of_a_killed_driver_says_failed_and_how_to_resume(store, capsys):
    s = open_store(store, "r+")
    jobstate.write_job(s, {"job_id": "j1", "state": "running", "iteration": 1, "stage": "depth", "started_ts": time.time(),
                           "pid": 12345, "host": socket.gethostname()})
    jobstate.create_lock(s, {"job_id": "j1", "pid": 12345, "host": socket.gethostname(), "started": "t", "lease_s": 5})
    assert jobs.job_status(store)["state"] == "running"  # its lease has not run out
    age_lock(s, 6)
    status = jobs.job_status(store)
    assert status["state"] == "failed" and "resume" in status["error"] and status["lock_state"] == "stale"
    assert main(["status", str(store)]) == 0
    assert "failed" in capsys.readouterr().out


def test_status_without_a_job(store, capsys):
    assert main(["status", str(store), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["state"] == "none" and status["committed_iterations"] == [] and status["error"] is None
    assert main(["resume", str(store), "--scheduler", "sync"]) == 2
    assert "no job to resume" in capsys.readouterr().err


def test_depth_task_takes_the_normal_blocks_once():
    """The depth task takes the blocks out of the equations results (freed once summed);
    a retry of a failed attempt says that the job must be resumed."""
    from depfusion.service.tasks import _take_normal_blocks

    equations = [{"receipt": {"camera": "a"}, "normal": "block a"}, {"receipt": {"camera": "b"}, "normal": "block b"}]
    assert _take_normal_blocks(equations) == ["block a", "block b"]
    assert all("normal" not in e and "receipt" in e for e in equations)
    with pytest.raises(RuntimeError, match="resume the job"):
        _take_normal_blocks(equations)
