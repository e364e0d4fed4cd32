"""Job records inside a store: the lock, the job's state, cancel requests and the JSON-lines log.

Everything lives under ``_job/`` in the store (a zarr group holding plain JSON
objects), so the state of a job is visible from every machine that sees the
store, whatever the store is (a local directory, a shared filesystem, an
fsspec URL):

===================  ==========================================================
``_job/lock.json``   held while a job runs: job id, holder token, pid, host, lease (created exclusively)
``_job/clock``       rewritten to read the store's clock (its mtime) when a lease is judged
``_job/job.json``    the job record: state, stage, iteration, progress, error (rewritten whole)
``_job/cancel.json`` a cancel request for a job id (written by ``depfusion cancel``)
``_job/log.jsonl``   one JSON object per line: each stage's duration and counts
``_job/<id>.log``    output of a detached driver (local stores only)
===================  ==========================================================

These functions only read and write; deciding whether a lock is stale or a
job may start is :mod:`service.lease`'s and :mod:`service.jobs`' business.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from .store import Store

__all__ = [
    "LOCK",
    "JOB",
    "CANCEL",
    "LOG",
    "read_lock",
    "read_lock_bytes",
    "lock_written",
    "store_clock",
    "create_lock",
    "write_lock",
    "delete_lock",
    "read_job",
    "write_job",
    "read_cancel",
    "write_cancel",
    "delete_cancel",
    "append_log",
    "read_log",
    "driver_log_path",
    "open_driver_log",
]

LOCK = "_job/lock.json"
CLOCK = "_job/clock"
JOB = "_job/job.json"
CANCEL = "_job/cancel.json"
LOG = "_job/log.jsonl"


def _dump(obj) -> bytes:
    return (json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode()


def _load(raw: bytes | None) -> dict | None:
    if raw is None:
        return None
    try:
        obj = json.loads(raw)
    except ValueError:
        return None  # being written (non-atomic object stores) or damaged: treated as absent
    return obj if isinstance(obj, dict) else None


def _ensure_group(store: Store) -> None:
    if store.kv.get("_job/zarr.json") is None:  # stores ingested before _job/ existed
        store.kv.put("_job/zarr.json", _dump({"zarr_format": 3, "node_type": "group", "attributes": {}}))


def read_lock(store: Store) -> dict | None:
    return _load(store.kv.get(LOCK))


def read_lock_bytes(store: Store) -> bytes | None:
    """The lock file as it is (None when there is none), to tell a damaged lock from no lock."""
    return store.kv.get(LOCK)


def lock_written(store: Store) -> float | None:
    """When the lock was last written, by the store's clock (its file's mtime), or None."""
    return store.kv.mtime(LOCK)


def store_clock(store: Store) -> float | None:
    """The store's clock now: the mtime the store gives ``_job/clock`` written just now.

    None when the store is open read-only or reports no modification times."""
    if store.mode == "r":
        return None
    _ensure_group(store)
    store.kv.put(CLOCK, b"depfusion: the store's clock, written to read its time\n")
    return store.kv.mtime(CLOCK)


def create_lock(store: Store, record: dict) -> bool:
    """Create the lock only if there is none (atomic on local stores); False if one exists."""
    store._writable()
    _ensure_group(store)
    return store.kv.put_new(LOCK, _dump(record))


def write_lock(store: Store, record: dict) -> None:
    """Replace the lock (only its holder does this, e.g. to record the driver's pid)."""
    store._writable()
    store.kv.put(LOCK, _dump(record))


def delete_lock(store: Store) -> None:
    store._writable()
    store.kv.delete(LOCK)


def read_job(store: Store) -> dict | None:
    return _load(store.kv.get(JOB))


def write_job(store: Store, record: dict) -> None:
    store._writable()
    _ensure_group(store)
    store.kv.put(JOB, _dump(record))


def read_cancel(store: Store) -> dict | None:
    return _load(store.kv.get(CANCEL))


def write_cancel(store: Store, record: dict) -> None:
    store._writable()
    _ensure_group(store)
    store.kv.put(CANCEL, _dump(record))


def delete_cancel(store: Store) -> None:
    store._writable()
    store.kv.delete(CANCEL)


def append_log(store: Store, records: list[dict]) -> None:
    """Append JSON lines (one writer: the job holding the lock). Local stores append in
    place; object stores have no append, so the (small) log is rewritten."""
    store._writable()
    if not records:
        return
    _ensure_group(store)
    text = "".join(json.dumps(r, sort_keys=True, allow_nan=False) + "\n" for r in records).encode()
    if store.local:
        with open(Path(store.path) / LOG, "ab") as f:
            f.write(text)
    else:
        store.kv.put(LOG, (store.kv.get(LOG) or b"") + text)


def read_log(store: Store) -> list[dict]:
    raw = store.kv.get(LOG) or b""
    out = []
    for line in raw.decode().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue  # a line cut by a killed driver
    return out


def driver_log_path(store: Store, job_id: str) -> Path:
    """Where a detached driver's output goes: ``_job/<id>.log`` in a local store, the
    local temporary directory for a URL store."""
    if store.local:
        return Path(store.path) / "_job" / f"{job_id}.log"
    return Path(tempfile.gettempdir()) / f"depfusion-{job_id}.log"


def open_driver_log(store: Store, job_id: str):
    """Open the driver's log file for appending (binary), creating its folder."""
    path = driver_log_path(store, job_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    _ensure_group(store) if store.mode != "r" else None
    return open(path, "ab"), path
