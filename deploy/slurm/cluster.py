"""Run ``depfusion run`` on a SLURM cluster: dask-jobqueue starts the workers as batch jobs.

Run this on a login node (or in a small job) from an environment with depfusion
and dask-jobqueue installed, on a file system that the compute nodes share::

    python deploy/slurm/cluster.py SCENE --out /shared/OUT.zarr --jobs 4
    python deploy/slurm/cluster.py SCENE --out /shared/OUT.zarr --jobs 4 --tls-config tls/worker-tls.json
    python deploy/slurm/cluster.py --print-job-script        # show the batch script, submit nothing

The scheduler runs in this process; each SLURM job runs ``PROCESSES`` single
threaded dask workers (``--nthreads 1 --nworkers PROCESSES``): the visibility
tasks call PyMaxflow, which holds the GIL, so threads would not run in
parallel. When the workers have joined, ``depfusion run`` is started with
``--scheduler`` set to this scheduler's address; the workers read and write the
store at ``--out`` directly, so it must be on the shared file system.

Scheduler, workers and ``depfusion run`` talk TLS (mutual, every party with a
certificate of one CA). Without ``--tls-config`` the certificates are made for
this run by ``deploy/tls/make-certs.sh`` (one per role, openssl) in a private
folder beside ``--out`` on the shared file system, the CA's key is deleted at
once (nothing can sign another certificate), and the folder is removed when
the script ends. ``--tls-config FILE`` uses your own certificate instead;
``--no-tls`` turns TLS off (only on a network you trust: whoever reaches the
scheduler can run code on the workers). The dashboard listens on the login
node's 127.0.0.1:8787 (reach it with ``ssh -L 8787:127.0.0.1:8787 LOGIN``);
``--dashboard-address :8787`` serves it on every interface.

Edit :data:`SETTINGS` (partition, account, cores, memory, walltime) for your
site, or override single values with ``--queue``, ``--cores``, ``--memory``,
``--walltime``. Workers that lose the scheduler exit after 60 s; the jobs are
cancelled when this script ends (also on Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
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
    "scheduler_options": {"dashboard_address": "127.0.0.1:8787"},  # loopback: through `ssh -L` only
}

MAKE_CERTS = Path(__file__).resolve().parents[1] / "tls" / "make-certs.sh"


def make_cluster(settings=None, *, security, **overrides):
    """A ``dask_jobqueue.SLURMCluster`` from :data:`SETTINGS` (with ``settings`` and ``overrides``).

    Creating it starts the scheduler in this process and submits nothing;
    ``cluster.job_script()`` shows the batch script, ``cluster.scale(jobs=N)`` submits.
    ``security`` (a ``distributed.Security``, e.g. from :func:`run_certificates` or
    ``service.security.load_security``): the scheduler and workers talk TLS and the
    job script carries the certificate options; ``False``: plain TCP, said explicitly.
    """
    from dask_jobqueue import SLURMCluster

    kwargs = dict(SETTINGS if settings is None else settings)
    kwargs.update({k: v for k, v in overrides.items() if v is not None})
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    cores, processes = kwargs["cores"], kwargs["processes"]
    if cores % processes:
        raise ValueError(f"cores ({cores}) must be a multiple of processes ({processes})")
    if security is not False:
        kwargs["security"] = security
        kwargs["protocol"] = "tls://"
    return SLURMCluster(**kwargs)


def run_certificates(folder):
    """TLS for one run: a CA and a certificate per role (scheduler, worker, client) made by
    ``deploy/tls/make-certs.sh`` in ``folder`` (private), the CA's key deleted at once.

    Returns ``(distributed.Security, client config path)``: the Security gives the scheduler
    and the workers their own certificates, the config file is ``depfusion run --tls-config``'s.
    """
    from distributed import Security

    folder = Path(folder)
    subprocess.run(["sh", str(MAKE_CERTS), str(folder)], check=True, capture_output=True, timeout=120)
    (folder / "ca-key.pem").unlink()
    f = {name: str((folder / name).resolve()) for name in os.listdir(folder)}
    security = Security(
        tls_ca_file=f["ca.pem"], require_encryption=True,
        tls_scheduler_cert=f["scheduler-cert.pem"], tls_scheduler_key=f["scheduler-key.pem"],
        tls_worker_cert=f["worker-cert.pem"], tls_worker_key=f["worker-key.pem"],
        tls_client_cert=f["client-cert.pem"], tls_client_key=f["client-key.pem"],
    )
    return security, folder / "client-tls.json"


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
    parser.add_argument("--tls-config", type=Path, help="your JSON TLS config (default: certificates made for this run)")
    parser.add_argument("--no-tls", action="store_true", help="plain TCP (only on a network you trust)")
    parser.add_argument("--dashboard-address", help="where the dashboard listens (default 127.0.0.1:8787; :8787 = all)")
    parser.add_argument("--wait", type=float, default=600.0, help="seconds to wait for the first worker (default 600)")
    parser.add_argument("--print-job-script", action="store_true", help="print the batch script and exit")
    argv = list(sys.argv[1:] if argv is None else argv)
    run_args = argv[argv.index("--") + 1 :] if "--" in argv else []  # after --: more `depfusion run` options
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if not args.print_job_script and (args.scene is None or args.out is None):
        parser.error("SCENE and --out are needed (or --print-job-script)")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    overrides = {"queue": args.queue, "account": args.account, "memory": args.memory, "walltime": args.walltime}
    if args.cores is not None:
        overrides.update(cores=args.cores, processes=args.cores)
    if args.dashboard_address is not None:
        overrides["scheduler_options"] = dict(SETTINGS["scheduler_options"], dashboard_address=args.dashboard_address)
    with contextlib.ExitStack() as stack:
        security, tls_config = _security(args, stack)
        cluster = make_cluster(security=security, **overrides)
        stack.callback(cluster.close)
        if args.print_job_script:
            print(cluster.job_script())
            return 0
        from distributed import Client

        cluster.scale(jobs=args.jobs)
        log.info("scheduler %s, dashboard %s; waiting for workers", cluster.scheduler_address, cluster.dashboard_link)
        with Client(cluster, security=security or None) as client:
            client.wait_for_workers(1, timeout=args.wait)
        cmd = run_command(args.scene, args.out, cluster.scheduler_address, tls_config=tls_config, extra=run_args)
        log.info("running %s", " ".join(cmd))
        return subprocess.call(cmd)


def _security(args, stack):
    """(Security or False, client TLS config or None): the user's, none with --no-tls, else made for this run
    in a private folder beside --out (the workers must read theirs), removed when ``stack`` closes."""
    if args.no_tls:
        log.warning("--no-tls: scheduler and workers talk plain TCP; anyone who reaches them can run code")
        return False, None
    if args.tls_config is not None:
        from depfusion.service.security import load_security

        return load_security(args.tls_config), args.tls_config
    where = Path(args.out).absolute().parent if args.out is not None else None
    if where is not None:
        where.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=".depfusion-tls-", dir=where))
    stack.callback(shutil.rmtree, folder, ignore_errors=True)
    return run_certificates(folder)


if __name__ == "__main__":
    sys.exit(main())
