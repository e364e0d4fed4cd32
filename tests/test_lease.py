"""The store's lock is a lease: live while its holder renews it, stale by the store's clock once it
stops, taken over only by ``resume``, cleared by ``unlock --yes``; whatever the holders' hosts."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zarr

from depfusion.service import lease
from depfusion.service.cli import main
from depfusion.storage import jobstate
from depfusion.service.ingest import ingest
from depfusion.storage.store import open_store

from tests.conftest import write_tiny_scene

REPO = Path(__file__).resolve().parents[1]
TIMEOUT = 60


@pytest.fixture
def store(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    location = ingest(scene.root, tmp_path / "s.zarr")
    jobstate.write_job(open_store(location, "r+"), {"job_id": "job-a", "state": "running", "command": "run"})
    return location


def _env(host: str, lease_s: float = 2.0) -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO), DEPFUSION_HOST=host, DEPFUSION_LOCK_LEASE_S=str(lease_s))


def holder(store, job_id, host, *extra):
    """A driver in another process (``tests/lease_holder.py``) that has taken the lock, or said why not."""
    proc = subprocess.Popen([sys.executable, "-m", "tests.lease_holder", str(store), job_id, *extra],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO, env=_env(host))
    first = proc.stdout.readline().strip()
    return proc, first


def finish(proc) -> tuple[int, str]:
    out, _ = proc.communicate("", timeout=TIMEOUT)
    return proc.returncode, out.strip()


def cli(argv, host="beta"):
    return subprocess.run([sys.executable, "-m", "depfusion.service.cli", *map(str, argv)], capture_output=True, text=True,
                          cwd=REPO, env=_env(host), timeout=120)


def wait_for(condition, what):
    deadline = time.monotonic() + TIMEOUT
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.1)
    raise TimeoutError(what)


def test_two_drivers_on_two_hosts(store):
    a, first = holder(store, "job-a", "alpha")
    try:
        assert first == "held"
        lock = jobstate.read_lock(open_store(store))
        assert lock["host"] == "alpha" and lock["lease_s"] == 2.0
        r = cli(["run", store, "--out", store, "--scheduler", "sync"])
        assert r.returncode == 2 and "job job-a (pid" in r.stderr and "on alpha" in r.stderr, r.stderr
        time.sleep(3.0)  # longer than the lease: the holder renews it meanwhile
        r = cli(["resume", store, "--scheduler", "sync"])
        assert r.returncode == 2 and "another job holds this store" in r.stderr, r.stderr
        status = json.loads(cli(["status", store, "--json"]).stdout)
        assert status["lock_state"] == "live" and status["lock"]["host"] == "alpha" and "token" not in status["lock"]
        assert jobstate.read_lock(open_store(store))["renewals"] >= 1  # (renewed, so still live after a lease)
    finally:
        code, out = finish(a)
    assert (code, out) == (0, "released") and jobstate.read_lock(open_store(store)) is None


def test_a_stopped_holder_loses_its_lease_to_resume(store):
    a, first = holder(store, "job-a", "alpha")
    assert first == "held"
    os.kill(a.pid, signal.SIGSTOP)
    try:
        wait_for(lambda: lease.lock_info(open_store(store, "r+")).state == "stale", "the stopped holder's lease to run out")
        r = cli(["run", store, "--out", store, "--scheduler", "sync"])
        assert r.returncode == 2 and "its lease ran out" in r.stderr and "depfusion resume" in r.stderr, r.stderr
        b, first = holder(store, "job-a", "beta", "take-stale")  # what `depfusion resume` does
        assert first == "held"
    finally:
        os.kill(a.pid, signal.SIGCONT)
    code, out = finish(a)
    assert code == 3 and out.startswith("lost: ") and "lost the store's lock" in out
    assert jobstate.read_lock(open_store(store))["host"] == "beta"  # the stopped holder wrote nothing more
    assert finish(b) == (0, "released")


def test_a_corrupt_lock_is_reported_and_cleared_by_unlock(store, capsys):
    s = open_store(store, "r+")
    (Path(store) / jobstate.LOCK).write_bytes(b'{"job_id": "jo')  # cut off mid-write
    for argv in (["run", store, "--out", store, "--scheduler", "sync"], ["resume", store, "--scheduler", "sync"]):
        assert main(list(map(str, argv))) == 2
        err = capsys.readouterr().err
        assert "the lock file is damaged" in err and f"depfusion unlock {store} --yes" in err
    assert main(["status", str(store)]) == 0
    assert "lock       damaged" in capsys.readouterr().out
    assert main(["unlock", str(store)]) == 2
    assert "pass --yes" in capsys.readouterr().err and jobstate.read_lock_bytes(s) is not None
    assert main(["unlock", str(store), "--yes"]) == 0
    assert "removed the damaged lock of an unreadable lock file (14 bytes" in capsys.readouterr().out
    assert jobstate.read_lock_bytes(s) is None
    lease.acquire(s, "job-b").release()


def test_unlock_says_whose_stale_lock_it_removes_and_keeps_a_live_one(store, capsys):
    s = open_store(store, "r+")
    held = lease.acquire(s, "job-a")
    assert main(["unlock", str(store), "--yes"]) == 2
    assert "the lock is live" in capsys.readouterr().err and jobstate.read_lock(s)["job_id"] == "job-a"
    held._stop.set()  # the holder stops renewing, as a killed one
    path = Path(store) / jobstate.LOCK
    t = path.stat().st_mtime - 60
    os.utime(path, (t, t))
    assert main(["unlock", str(store), "--yes"]) == 0
    out = capsys.readouterr().out
    assert "removed the stale (its lease ran out) lock of job job-a (pid" in out and re.search(r"renewed 6\d s ago", out)
    assert jobstate.read_lock(s) is None


def test_the_detached_driver_never_takes_a_live_lock(store, capsys, monkeypatch):
    s = open_store(store, "r+")
    held = lease.acquire(s, "job-a")
    monkeypatch.setenv("DEPFUSION_LOCK_TOKEN", held.record["token"])  # even with the holder's own token
    assert main(["run", str(store), "--out", str(store), "--job-id", "job-a", "--scheduler", "sync"]) == 2
    assert "another job holds this store" in capsys.readouterr().err
    assert jobstate.read_lock(s)["token"] == held.record["token"]
    held.release()
    handed = lease.acquire(s, "job-a", handover=True)  # what `submit` leaves for its driver
    with pytest.raises(lease.JobLockedError):
        lease.acquire(s, "job-a", adopt_token="not-the-token")
    adopted = lease.acquire(s, "job-a", adopt_token=handed.record["token"])
    assert jobstate.read_lock(s)["token"] == adopted.record["token"] != handed.record["token"]
    with pytest.raises(lease.JobLockedError):  # a token is adopted once
        lease.acquire(s, "job-a", adopt_token=handed.record["token"])
    adopted.release()


def test_a_lease_in_a_store_without_modification_times(tmp_path):
    """zarr's MemoryStore has no mtimes: the holder's own renewal time stands in."""
    from depfusion.storage.store import _memory_name

    zs = zarr.storage.MemoryStore()
    scene = write_tiny_scene(tmp_path / "scene")
    name = ingest(scene.root, zs)
    s = open_store(_memory_name(zs) if not isinstance(name, str) else name, "r+")
    held = lease.acquire(s, "job-m")
    info = lease.lock_info(s)
    assert info.state == "live" and info.age_s < 5
    held._stop.set()
    record = dict(jobstate.read_lock(s), renewed_ts=time.time() - 100)
    jobstate.write_lock(s, record)
    assert lease.lock_info(s).state == "stale"
    assert lease.acquire(s, "job-n", take_stale=True).release()


def test_a_lease_in_a_file_url_store_is_judged_by_its_modification_times(tmp_path):
    """Through fsspec (``file://``), as on a shared filesystem or an object store: the lock's mtime."""
    scene = write_tiny_scene(tmp_path / "scene")
    url = f"file://{tmp_path}/u.zarr"
    ingest(scene.root, url)
    s = open_store(url, "r+")
    held = lease.acquire(s, "job-u")
    assert lease.lock_info(s).state == "live" and not s.local
    held._stop.set()
    path = tmp_path / "u.zarr" / jobstate.LOCK
    t = path.stat().st_mtime - 60
    os.utime(path, (t, t))
    info = lease.lock_info(s)
    assert info.state == "stale" and info.age_s >= 59
    assert lease.acquire(s, "job-v", take_stale=True).release()
