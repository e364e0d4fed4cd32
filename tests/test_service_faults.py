"""Faults with real processes: ``dask scheduler`` and ``dask worker`` on 127.0.0.1, a detached driver.

Each test kills something mid-iteration (the driver, a worker, the
scheduler), lets the job finish or resumes it, and compares the final depth
maps with an uninterrupted run at the solver's tolerance. Every process the
tests start is killed in teardown; every wait has a timeout.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from depfusion.service import jobs
from depfusion.service.cli import main
from depfusion.storage import jobstate
from depfusion.storage.copying import copy_store
from depfusion.storage.store import open_store

from tests.fusion_runs import ITERATIONS, assert_same_maps, final_maps, ingested, reference  # noqa: F401
TIMEOUT = 90  # seconds for any one wait


class Procs:
    """Processes started by a test: each in its own session, killed by pid (group) at the end."""

    def __init__(self, tmp):
        self.tmp, self.procs = tmp, []

    def start(self, *args, name):
        log = open(self.tmp / f"{name}.log", "ab")
        proc = subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True, cwd=self.tmp)
        log.close()
        self.procs.append(proc)
        return proc

    def scheduler(self, name="scheduler"):
        file = self.tmp / f"{name}.json"
        file.unlink(missing_ok=True)
        proc = self.start("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                          "--scheduler-file", str(file), name=name)
        wait_for(lambda: file.exists() and json.loads(file.read_text() or "{}").get("address"), what="scheduler")
        return proc, json.loads(file.read_text())["address"]

    def worker(self, address, name):
        return self.start("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
                          "--name", name, "--host", "127.0.0.1", "--death-timeout", "20", name=name)

    def kill_all(self):
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            proc.wait(10)


def wait_for(condition, *, what, timeout=TIMEOUT, every=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(every)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def workers_up(address, n):
    from distributed import Client

    with Client(address, timeout=30) as client:
        client.wait_for_workers(n, timeout=TIMEOUT)
        return {w["name"]: (addr, w.get("pid")) for addr, w in client.scheduler_info(n_workers=-1)["workers"].items()}


def assert_clean(location):
    s = open_store(location)
    assert [f"iteration-it{k:03d}" for k in range(ITERATIONS + 1)] == [n for n in s.steps() if n.startswith("iteration-")]
    assert s.committed("fusion") is not None and jobstate.read_lock(s) is None
    assert sorted(p.name for p in (s.path / "_staging").iterdir()) == ["zarr.json"]
    assert jobs.job_status(location)["state"] == "done"


def kill_at_iteration_1(address, flag, pid=None, *, group=False):
    """Register a worker plugin that, when the first task of iteration 1 starts on any worker, kills
    ``pid`` (its process group with ``group``; None: that worker itself) once, and writes ``flag``
    (killed pid and task key). A known point of the job whatever the machine's speed."""
    from distributed import Client
    from distributed.diagnostics.plugin import WorkerPlugin

    class KillAtIteration1(WorkerPlugin):  # (defined here: cloudpickle sends it by value to the workers)
        def transition(self, key, start, finish, **kwargs):
            if finish == "executing" and "-it001" in str(key) and not os.path.exists(flag):
                victim = os.getpid() if pid is None else pid
                with open(flag, "w") as f:
                    f.write(f"{victim} {key}")
                (os.killpg if group else os.kill)(victim, signal.SIGKILL)

    with Client(address, timeout=30) as client:
        client.register_plugin(KillAtIteration1(), name="kill-at-iteration-1")


def killed(flag):
    """The pid the plugin of :func:`kill_at_iteration_1` killed, once it has."""
    text = open(flag).read() if os.path.exists(flag) else ""
    return int(text.split()[0]) if text else None


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.kill_all()


def submit(store, address, capsys):
    assert main(["submit", str(store), "--out", str(store), "--scheduler", address, "--iterations", str(ITERATIONS)]) == 0
    job_id = capsys.readouterr().out.strip()
    lock = jobstate.read_lock(open_store(store))
    assert lock["job_id"] == job_id
    return job_id, lock["pid"]


def test_driver_sigkill_mid_iteration_then_resume(ingested, reference, procs, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DEPFUSION_LOCK_LEASE_S", "3")  # the detached driver's lease: stale 3 s after the kill
    _, address = procs.scheduler()
    procs.worker(address, "w1")
    workers_up(address, 1)
    store = copy_store(ingested, tmp_path / "job.zarr")
    flag = str(tmp_path / "killed")
    job_id, pid = submit(store, address, capsys)
    kill_at_iteration_1(address, flag, pid)  # (the driver starts iteration 1 only after a few seconds' setup)
    # a second job on the same store is refused, naming the first
    assert main(["submit", str(store), "--out", str(store), "--scheduler", address]) == 2
    assert job_id in capsys.readouterr().err
    assert wait_for(lambda: killed(flag), what="the driver killed in iteration 1") == pid
    wait_for(lambda: jobs.job_status(store)["state"] == "failed", what="the dead driver seen", timeout=30)
    status = jobs.job_status(store)
    assert status["lock_state"] == "stale" and "resume" in status["error"] and status["committed_iterations"] == [0]
    assert main(["run", str(store), "--out", str(store), "--scheduler", address]) == 2  # stale lock: resume only
    assert "resume" in capsys.readouterr().err
    assert main(["resume", str(store), "--scheduler", address]) == 0
    assert "resumed after iteration 0" in capsys.readouterr().out
    assert_clean(store)
    assert_same_maps(final_maps(store), reference)


def test_worker_sigkill_mid_task_job_completes(ingested, reference, procs, tmp_path, capsys):
    """The first worker to start a task of iteration 1 is killed in it; the job completes on the
    other worker and a late one."""
    _, address = procs.scheduler()
    w1, w2 = procs.worker(address, "w1"), procs.worker(address, "w2")
    workers_up(address, 2)
    flag = str(tmp_path / "killed")
    kill_at_iteration_1(address, flag)
    store = copy_store(ingested, tmp_path / "job.zarr")
    submit(store, address, capsys)
    assert wait_for(lambda: killed(flag), what="a worker killed in a task of iteration 1") in (w1.pid, w2.pid)
    procs.worker(address, "w3")  # a second worker started after, as a cluster would
    wait_for(lambda: jobs.job_status(store)["state"] in ("done", "failed"), what="the job to end")
    status = jobs.job_status(store)
    assert status["state"] == "done", status
    assert_clean(store)
    assert_same_maps(final_maps(store), reference)


def test_scheduler_restart_then_resume(ingested, reference, procs, tmp_path, capsys):
    sched, address = procs.scheduler()
    worker = procs.worker(address, "w1")
    workers_up(address, 1)
    store = copy_store(ingested, tmp_path / "job.zarr")
    flag = str(tmp_path / "killed")
    kill_at_iteration_1(address, flag, sched.pid, group=True)
    submit(store, address, capsys)
    assert wait_for(lambda: killed(flag), what="the scheduler killed in iteration 1") == sched.pid
    # the driver notices, marks the job failed and releases the lock
    wait_for(lambda: jobs.job_status(store)["state"] == "failed" and jobstate.read_lock(open_store(store)) is None,
             what="the driver to give up", timeout=60)
    assert "scheduler" in (jobs.job_status(store)["error"] or "").lower()
    if worker.poll() is None:
        os.killpg(worker.pid, signal.SIGKILL)
    _, address2 = procs.scheduler("scheduler2")
    procs.worker(address2, "w2")
    workers_up(address2, 1)
    assert main(["resume", str(store), "--scheduler", address2]) == 0
    assert_clean(store)
    assert_same_maps(final_maps(store), reference)


def test_tasks_run_without_numpys_huge_page_advice():
    from depfusion.service import memory, tasks

    switch = memory._SET_HUGEPAGE  # numpy's flag behind NUMPY_MADVISE_HUGEPAGE; returns its previous state
    before = switch(True)  # on, as numpy starts on Linux
    try:
        seen = []
        tasks._task_resources(lambda: seen.append(switch(True)))()  # inside the task: the advice was off
        assert seen == [False]
        assert memory.small_pages() is True  # (the probe above turned it on again)
        assert memory.small_pages() is False
    finally:
        switch(before)


def test_tasks_trim_freed_memory_only_in_distributed_workers(monkeypatch):
    import distributed

    from depfusion.service import memory, tasks

    calls = []

    class FakeLibc:
        def malloc_trim(self, pad):
            calls.append(pad)
            return 1

    monkeypatch.setattr(memory, "_LIBC", FakeLibc())
    task = tasks._task_resources(lambda x: x + 1)
    assert task(1) == 2 and calls == []  # in-process: the process is shared, nothing trimmed

    def in_worker():
        return object()

    monkeypatch.setattr(distributed, "get_worker", in_worker)
    assert task(2) == 3 and calls == [0]

    def failing(x):
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        tasks._task_resources(failing)(0)
    assert calls == [0, 0]  # trimmed after a failed task too
