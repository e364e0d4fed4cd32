"""Run ``depfusion run`` on a SLURM cluster: dask-jobqueue starts the workers as batch jobs.

Run this on a login node (or in a small job) from an environment with depfusion
and dask-jobqueue installed, on a file system that the compute nodes share::

    python deploy/slurm/cluster.py SCENE --out /shared/OUT.zarr --jobs 4
    python deploy/slurm/cluster.py SCENE --out /shared/OUT.zarr --jobs 4 --tls-config tls/node-tls.json
    python deploy/slurm/cluster.py --print-job-script        # show the batch script, submit nothing

The scheduler runs in this process; each SLURM job runs ``PROCESSES`` single
threaded dask workers (``--nthreads 1 --nworkers PROCESSES``): the visibility
tasks call PyMaxflow, which holds the GIL, so threads would not run in
parallel. When the workers have joined, ``depfusion run`` is started with
``--scheduler`` set to this scheduler's address; the workers read and write the
store at ``--out`` directly, so it must be on the shared file system.

Edit :data:`SETTINGS` (partition, account, cores, memory, walltime) for your
site, or override single values with ``--queue``, ``--cores``, ``--memory``,
``--walltime``. Workers that lose the scheduler exit after 60 s; the jobs are
cancelled when this script ends (also on Ctrl-C).
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("depfusion.slurm")

#: dask_jobqueue.SLURMCluster keyword arguments, one job = one node share.
SETTINGS = {
    "queue": None,  # SLURM partition (-p); None = the site default
    "account": None,  # SLURM account (-A); None = your default
    "cores": 8,  # CPUs per job (--cpus-per-task)
    "processes": 8,  # worker processes per job: cores / processes = 1 thread each
    "memory": "32GiB",  # per job; each worker gets memory / processes
    "walltime": "04:00:00",
    "job_name": "depfusion-worker",
    "local_directory": "$TMPDIR",  # worker spill space on the node, not the shared store
    "death_timeout": 60,
    "job_extra_directives": [],  # e.g. ["--exclusive", "--constraint=avx2"]
    "job_script_prologue": [],  # e.g. ["source /shared/depfusion/.venv/bin/activate"]
    "scheduler_options": {"dashboard_address": ":8787"},
}


def make_cluster(settings=None, *, security=None, **overrides):
    """A ``dask_jobqueue.SLURMCluster`` from :data:`SETTINGS` (with ``settings`` and ``overrides``).

    Creating it starts the scheduler in this process and submits nothing;
    ``cluster.job_script()`` shows the batch script, ``cluster.scale(jobs=N)`` submits.
    With ``security`` (from ``service.security.load_security``) the scheduler and
    workers talk TLS and the job script carries the certificate options.
    """
    from dask_jobqueue import SLURMCluster

    kwargs = dict(SETTINGS if settings is None else settings)
    kwargs.update({k: v for k, v in overrides.items() if v is not None})
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    cores, processes = kwargs["cores"], kwargs["processes"]
    if cores % processes:
        raise ValueError(f"cores ({cores}) must be a multiple of processes ({processes})")
    if security is not None:
        kwargs["security"] = security
        kwargs["protocol"] = "tls://"
    return SLURMCluster(**kwargs)


def run_command(scene, out, address, *, tls_config=None, extra=()):
    """The ``depfusion run`` command line that fuses ``scene`` into ``out`` on the scheduler ``address``."""
    cmd = ["depfusion", "run", str(scene), "--out", str(out), "--scheduler", address]
    if tls_config is not None:
        cmd += ["--tls-config", str(tls_config)]
    return cmd + list(extra)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], epilog="Options after -- are passed to `depfusion run`."
    )
    parser.add_argument("scene", nargs="?", type=Path, help="scene folder or store (on the shared file system)")
    parser.add_argument("--out", type=Path, help="output store (on the shared file system)")
    parser.add_argument("--jobs", type=int, default=2, help="SLURM jobs to start (default 2)")
    parser.add_argument("--queue", help="SLURM partition")
    parser.add_argument("--account", help="SLURM account")
    parser.add_argument("--cores", type=int, help="CPUs per job (one single-threaded worker each)")
    parser.add_argument("--memory", help="memory per job, e.g. 32GiB")
    parser.add_argument("--walltime", help="per job, e.g. 04:00:00")
    parser.add_argument("--tls-config", type=Path, help="JSON TLS config (see deploy/README.md)")
    parser.add_argument("--wait", type=float, default=600.0, help="seconds to wait for the first worker (default 600)")
    parser.add_argument("--print-job-script", action="store_true", help="print the batch script and exit")
    argv = list(sys.argv[1:] if argv is None else argv)
    run_args = argv[argv.index("--") + 1 :] if "--" in argv else []  # after --: more `depfusion run` options
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if not args.print_job_script and (args.scene is None or args.out is None):
        parser.error("SCENE and --out are needed (or --print-job-script)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    security = None
    if args.tls_config is not None:
        from service.security import load_security

        security = load_security(args.tls_config)
    overrides = {"queue": args.queue, "account": args.account, "memory": args.memory, "walltime": args.walltime}
    if args.cores is not None:
        overrides.update(cores=args.cores, processes=args.cores)
    cluster = make_cluster(security=security, **overrides)
    try:
        if args.print_job_script:
            print(cluster.job_script())
            return 0
        from distributed import Client

        cluster.scale(jobs=args.jobs)
        log.info("scheduler %s, dashboard %s; waiting for workers", cluster.scheduler_address, cluster.dashboard_link)
        with Client(cluster, security=security) as client:
            client.wait_for_workers(1, timeout=args.wait)
        cmd = run_command(args.scene, args.out, cluster.scheduler_address, tls_config=args.tls_config, extra=run_args)
        log.info("running %s", " ".join(cmd))
        return subprocess.call(cmd)
    finally:
        cluster.close()


if __name__ == "__main__":
    sys.exit(main())
