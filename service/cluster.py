"""Where the fusion's tasks run: dask's in-process schedulers, a LocalCluster, or a remote scheduler.

``depfusion run`` uses, by default, a :class:`distributed.LocalCluster` of
processes bound to 127.0.0.1 (one worker per core, one thread each; thread
counts above one only help where numpy/scipy release the GIL), with its
dashboard. ``--scheduler tcp://HOST:PORT`` (or ``tls://``) connects to an
existing scheduler instead; its workers are plain ``dask worker`` processes
that have depfusion installed and see the store at the same path or URL.
``threads``, ``processes`` and ``sync`` are dask's in-process schedulers
(no dashboard; used by the tests and for debugging).
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass

from depfusion.storage.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["ClusterSpec", "ClusterError", "connect", "LOCAL_SCHEDULERS", "probe_worker"]

LOCAL_SCHEDULERS = ("threads", "processes", "sync")
DASHBOARD = "127.0.0.1:8787"  # taken -> distributed picks a free port and says so

#: dask config for the local cluster's worker processes. distributed's nanny sets
#: MALLOC_TRIM_THRESHOLD_=65536 so freed memory returns to the OS; with glibc that
#: also pins the mmap threshold at its 128 KB default, so every camera-sized numpy
#: array is a fresh mmap that page-faults in (an allocation-heavy numpy loop ran 24%
#: slower with it, with numpy's huge pages still on). Local workers run without
#: it (the tasks trim instead, depfusion.service.memory.trim_in_worker). Left alone, glibc then
#: raises its mmap threshold as it frees mmapped chunks, up to 32 MB, and the arrays
#: below it come from the heap, which fragments: the workers' resident
#: memory grew by about 40 MB an iteration in free pieces malloc_trim cannot return
#: (the final whole solve of a thesis-scale 10-iteration run peaked at 2.9 GB summed).
#: A fixed threshold of 4 MB (MALLOC_MMAP_THRESHOLD_, which also stops the adjustment)
#: keeps the float32 maps of a thesis-size camera (1100 x 850) on the heap and maps
#: every larger array on its own, returned when freed: the peaks were 2.0 to 2.3 GB in
#: iterations 1 and 2 and 2.2 to 2.4 GB in that final iteration, at the same speed
#: (docs/service.md, "Memory").
#: Numpy's huge-page advice is off in the tasks (depfusion.service.memory.small_pages), so an
#: mmapped array faults in 4 KB pages.
MMAP_THRESHOLD = 4 << 20
LOCAL_WORKER_CONFIG = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD),
}


class ClusterError(InputError):
    """A scheduler that cannot be used (unreachable, no workers, workers that cannot run depfusion)."""


@dataclass(frozen=True)
class ClusterSpec:
    """What ``--scheduler``, ``--workers``, ``--threads-per-worker``, ``--memory-limit`` and ``--tls-config`` say."""

    scheduler: str | None = None  # None or "local": a LocalCluster; an address; or a LOCAL_SCHEDULERS name
    workers: int | None = None
    threads_per_worker: int | None = None
    memory_limit: str | None = None
    tls_config: str | None = None
    connect_timeout: float = 30.0
    worker_timeout: float = 60.0

    @property
    def kind(self) -> str:
        if self.scheduler in LOCAL_SCHEDULERS:
            return "inprocess"
        if self.scheduler in (None, "local"):
            return "local"
        return "remote"

    def check(self) -> "ClusterSpec":
        """Validate ``--tls-config`` and a remote ``--scheduler`` address before anything is written.

        Raises the ``InputError`` of ``service.security`` naming the flag and value.
        """
        security = None
        if self.tls_config is not None:
            from depfusion.service.security import load_security

            security = load_security(self.tls_config)
        if self.kind == "remote":
            from depfusion.service.security import address_for

            address_for(self.scheduler, security)
        return self

    def to_args(self) -> list[str]:
        """The command-line options that give this spec (for a detached driver)."""
        out = []
        if self.scheduler is not None:
            out += ["--scheduler", self.scheduler]
        for flag, value in (("--workers", self.workers), ("--threads-per-worker", self.threads_per_worker),
                            ("--memory-limit", self.memory_limit), ("--tls-config", self.tls_config)):
            if value is not None:
                out += [flag, str(value)]
        return out


def probe_worker(location: str) -> dict:
    """Run on each worker before the fusion: can it import depfusion and open the store?"""
    import socket

    from depfusion.storage.store import open_store

    open_store(location, "r")
    import depfusion.service.tasks  # noqa: F401 - the tasks' module must import on the worker

    return {"host": socket.gethostname(), "pid": os.getpid()}


def _check_workers(client, location: str | None, timeout: float) -> None:
    try:
        client.wait_for_workers(1, timeout=timeout)
    except TimeoutError:
        raise ClusterError(
            f"command line: --scheduler = {client.scheduler.address!r}: no worker joined within {timeout:.0f} s; "
            "start workers with `dask worker ADDRESS`"
        ) from None
    if location is None:
        return
    try:
        client.run(probe_worker, location)
    except Exception as exc:  # noqa: BLE001 - reported with the worker's own message
        raise ClusterError(
            f"command line: --scheduler = {client.scheduler.address!r}: a worker cannot run depfusion on "
            f"store {location!r} ({type(exc).__name__}: {exc}); install depfusion on every worker and make "
            "the store reachable at the same path or URL"
        ) from None


@contextmanager
def connect(spec: ClusterSpec, *, location: str | None = None):
    """Yield ``(scheduler, dashboard_link)`` for :func:`service.fusion.run_fusion`.

    ``scheduler`` is a distributed Client (closed, with its LocalCluster, on
    exit) or one of the in-process scheduler names; ``dashboard_link`` is None
    for those. ``location`` (the store) is opened on every worker first, so a
    worker that cannot see it fails early and clearly.
    """
    if spec.kind == "inprocess":
        yield spec.scheduler, None
        return
    import distributed

    security = None
    if spec.tls_config is not None:
        from depfusion.service.security import load_security  # lazy: only with --tls-config

        security = load_security(spec.tls_config)
    if not logging.getLogger().isEnabledFor(logging.INFO):
        logging.getLogger("distributed").setLevel(logging.WARNING)  # the in-process scheduler's INFO chatter
    if spec.kind == "local":
        kwargs = {}
        if security is not None:
            kwargs.update(security=security, protocol="tls://")
        n = spec.workers or os.cpu_count() or 1
        import dask

        with dask.config.set(LOCAL_WORKER_CONFIG):  # read when the nannies start, inside the constructor
            cluster = distributed.LocalCluster(
                n_workers=n,
                threads_per_worker=spec.threads_per_worker or 1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=DASHBOARD,
                memory_limit=spec.memory_limit if spec.memory_limit is not None else "auto",
                silence_logs=logging.ERROR,
                **kwargs,
            )
        try:
            client = distributed.Client(cluster, security=security, set_as_default=False)
            try:
                yield client, client.dashboard_link
            finally:
                client.close()
        finally:
            cluster.close()
        return
    if spec.workers or spec.threads_per_worker or spec.memory_limit:
        log.warning("--workers, --threads-per-worker and --memory-limit are the scheduler's workers' own business "
                    "with --scheduler ADDRESS; ignored")
    address = spec.scheduler
    try:
        from depfusion.service.security import address_for

        address = address_for(address, security)
    except ImportError:
        pass
    try:
        client = distributed.Client(address, security=security, timeout=spec.connect_timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"command line: --scheduler = {spec.scheduler!r}: cannot connect: {exc}") from None
    try:
        _check_workers(client, location, spec.worker_timeout)
        yield client, client.dashboard_link
    finally:
        client.close()
