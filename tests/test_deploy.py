"""deploy/ (issue 4, section 7): every YAML parses, compose and the DaskCluster have the parts a
cluster needs, the Dockerfile installs the package at the locked versions, and the SLURM example
renders a job script of single-threaded workers. No container engine or sbatch is needed."""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
import subprocess
import tempfile
import tomllib
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
IMAGE = "depfusion:0.1.0"


def yaml_docs(path: Path) -> list:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def yaml_files() -> list[Path]:
    return sorted(p for p in DEPLOY.rglob("*") if p.suffix in (".yaml", ".yml"))


def test_every_yaml_under_deploy_parses_to_mappings():
    files = yaml_files()
    names = {p.relative_to(DEPLOY).as_posix() for p in files}
    assert {"compose.yaml", "compose.tls.yaml", "kubernetes/daskcluster.yaml", "kubernetes/run-job.yaml"} <= names
    for path in files:
        docs = yaml_docs(path)
        assert docs, path
        assert all(isinstance(d, dict) for d in docs), path


def _arg_after(args: list, flag: str):
    assert flag in args, (flag, args)
    return args[args.index(flag) + 1]


# ------------------------------------------------------------------------ compose


def test_compose_runs_a_scheduler_workers_and_a_shared_store_volume():
    (compose,) = yaml_docs(DEPLOY / "compose.yaml")
    services = compose["services"]
    assert {"scheduler", "worker", "submit"} <= set(services)
    build = services["scheduler"]["build"]
    assert (DEPLOY / build["context"] / build["dockerfile"]).resolve() == (DEPLOY / "Dockerfile").resolve()
    assert {s["image"] for s in services.values()} == {IMAGE}

    sched = services["scheduler"]
    assert sched["command"][:2] == ["dask", "scheduler"]
    assert _arg_after(sched["command"], "--port") == "8786"
    assert _arg_after(sched["command"], "--dashboard-address") == ":8787"
    # only the dashboard is published, and only on the host's loopback
    assert sched["ports"] == ["127.0.0.1:8787:8787"]
    assert all("8786" not in str(p) for s in services.values() for p in s.get("ports", []))

    worker = services["worker"]
    cmd = worker["command"]
    assert cmd[:3] == ["dask", "worker", "tcp://scheduler:8786"]
    assert _arg_after(cmd, "--nthreads") == "1"
    assert isinstance(worker["deploy"]["replicas"], int) and worker["deploy"]["replicas"] >= 2

    assert set(compose["volumes"]) == {"stores"}
    for name in ("worker", "submit"):
        assert "stores:/data" in services[name]["volumes"], name
    assert "volumes" not in sched  # the scheduler never touches the store

    submit = services["submit"]
    assert submit["profiles"] == ["submit"]  # not started by `up`
    script = submit["command"][-1]
    assert "--scheduler tcp://scheduler:8786" in script and "--out /data/templeRing.zarr" in script
    # the scenes it reads are mounted read-only from the repository
    assert "../scenes:/scenes:ro" in submit["volumes"] and (REPO / "scenes" / "templeRing" / "templeR_par.txt").is_file()


def test_compose_tls_override_switches_every_service_to_tls():
    (tls,) = yaml_docs(DEPLOY / "compose.tls.yaml")
    services = tls["services"]
    sched = services["scheduler"]["command"]
    assert _arg_after(sched, "--protocol") == "tls"
    worker = services["worker"]["command"]
    assert worker[2] == "tls://scheduler:8786" and _arg_after(worker, "--nthreads") == "1"
    for cmd, role in ((sched, "scheduler"), (worker, "worker")):
        assert _arg_after(cmd, "--tls-ca-file") == "/certs/ca.pem"
        assert _arg_after(cmd, "--tls-cert") == f"/certs/{role}-cert.pem"
        assert _arg_after(cmd, "--tls-key") == f"/certs/{role}-key.pem"
    script = services["submit"]["command"][-1]
    assert "--scheduler tls://scheduler:8786 --tls-config /certs/client-tls.json" in script
    for s in services.values():
        assert "./tls/certs:/certs:ro" in s["volumes"]


# --------------------------------------------------------------------- Kubernetes


def _k8s(path: str) -> dict:
    return {d["kind"]: d for d in yaml_docs(DEPLOY / "kubernetes" / path)}


def test_daskcluster_manifest_for_the_dask_operator():
    docs = _k8s("daskcluster.yaml")
    pvc = docs["PersistentVolumeClaim"]
    assert pvc["apiVersion"] == "v1" and pvc["spec"]["accessModes"] == ["ReadWriteMany"]
    dc = docs["DaskCluster"]
    assert dc["apiVersion"] == "kubernetes.dask.org/v1"
    name = dc["metadata"]["name"]
    spec = dc["spec"]
    assert isinstance(spec["worker"]["replicas"], int) and spec["worker"]["replicas"] >= 1

    (wc,) = spec["worker"]["spec"]["containers"]
    assert wc["image"] == IMAGE and wc["args"][:2] == ["dask", "worker"]
    assert _arg_after(wc["args"], "--nthreads") == "1"
    assert "$(DASK_WORKER_NAME)" in wc["args"]  # set by the operator, like DASK_SCHEDULER_ADDRESS
    mounts = {m["name"]: m["mountPath"] for m in wc["volumeMounts"]}
    vols = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in spec["worker"]["spec"]["volumes"]}
    assert vols[next(iter(mounts))] == pvc["metadata"]["name"] and set(mounts.values()) == {"/data"}

    (sc,) = spec["scheduler"]["spec"]["containers"]
    assert sc["image"] == IMAGE and sc["args"][:2] == ["dask", "scheduler"]
    ports = {p["name"]: p["containerPort"] for p in sc["ports"]}
    assert ports == {"tcp-comm": 8786, "http-dashboard": 8787}
    service = spec["scheduler"]["service"]
    assert service["type"] == "ClusterIP"
    assert service["selector"] == {"dask.org/cluster-name": name, "dask.org/component": "scheduler"}
    assert {p["port"] for p in service["ports"]} == {8786, 8787}
    assert {p["targetPort"] for p in service["ports"]} == set(ports)


def test_kubernetes_job_reaches_the_operator_scheduler_service_and_the_store():
    cluster = _k8s("daskcluster.yaml")
    job = _k8s("run-job.yaml")["Job"]
    assert job["apiVersion"] == "batch/v1"
    (c,) = job["spec"]["template"]["spec"]["containers"]
    assert c["image"] == IMAGE and c["args"][:2] == ["depfusion", "run"]
    # the operator names the scheduler Service "<cluster>-scheduler"
    assert _arg_after(c["args"], "--scheduler") == f"tcp://{cluster['DaskCluster']['metadata']['name']}-scheduler:8786"
    assert _arg_after(c["args"], "--out").startswith("/data/")
    (vol,) = job["spec"]["template"]["spec"]["volumes"]
    assert vol["persistentVolumeClaim"]["claimName"] == cluster["PersistentVolumeClaim"]["metadata"]["name"]


# ---------------------------------------------------------------------- Dockerfile


def _dockerfile() -> list[str]:
    """Instructions of deploy/Dockerfile, comments dropped and continuation lines joined."""
    lines = (DEPLOY / "Dockerfile").read_text().splitlines()
    text = re.sub(r"\\\n", " ", "\n".join(ln for ln in lines if not ln.lstrip().startswith("#")))
    return [ln.strip() for ln in text.splitlines() if ln.strip()]


def _pip_installs(lines: list[str]) -> list[list[str]]:
    out = []
    for ln in lines:
        if ln.startswith("RUN "):
            for part in re.split(r"&&|;", ln[4:]):
                words = shlex.split(part)
                if words[:2] == ["pip", "install"] or words[1:4] == ["-m", "pip", "install"]:
                    out.append(words[words.index("install") + 1 :])
    return out


def test_dockerfile_installs_the_package_at_the_locked_versions():
    lines = _dockerfile()
    assert lines[0] == "FROM python:3.11-slim"
    assert SpecifierSet(PYPROJECT["project"]["requires-python"]).contains("3.11")
    copied = {w.rstrip("/") for ln in lines if ln.startswith("COPY ") for w in shlex.split(ln)[1:-1]}
    packages = set(PYPROJECT["tool"]["setuptools"]["package-dir"].values())  # the folders that install
    needed = {"pyproject.toml", "constraints.txt", PYPROJECT["project"]["readme"], *packages}
    assert needed <= copied
    workdir_before_install = [ln for ln in lines if ln.startswith("WORKDIR ")][0]
    assert workdir_before_install == "WORKDIR /src"

    installs = _pip_installs(lines)
    assert len(installs) == 1
    # the package itself with the lock as constraints: pyproject's dependencies at the versions make test
    # installs (tests/test_lock.py checks the lock against pyproject's ranges); nothing else re-pinned
    assert installs[0] == ["-c", "constraints.txt", "."]
    pinned = {canonicalize_name(Requirement(r).name) for r in PYPROJECT["project"]["dependencies"]}
    assert "bokeh" in pinned  # the dashboard
    assert "USER depfusion" in lines and "WORKDIR /data" in lines


def test_dockerignore_keeps_what_the_dockerfile_copies():
    text = (DEPLOY / "Dockerfile.dockerignore").read_text()
    rules = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    assert rules[0] == "*"
    kept = {r[1:].rstrip("/") for r in rules if r.startswith("!")}
    copied = {w.rstrip("/") for ln in _dockerfile() if ln.startswith("COPY ") for w in shlex.split(ln)[1:-1]}
    assert copied <= kept


# --------------------------------------------------------------------------- SLURM


def _slurm_module():
    spec = importlib.util.spec_from_file_location("depfusion_deploy_slurm", DEPLOY / "slurm" / "cluster.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


LOOPBACK = {"host": "127.0.0.1", "dashboard_address": "127.0.0.1:0"}


def test_slurm_cluster_renders_a_job_script_of_single_threaded_workers():
    slurm = _slurm_module()
    s = slurm.SETTINGS
    assert s["cores"] == s["processes"]  # one thread per worker process
    cluster = slurm.make_cluster(security=False, scheduler_options=LOOPBACK)  # plain TCP, explicitly
    try:
        script = cluster.job_script()
        address = cluster.scheduler_address
    finally:
        cluster.close()
    assert script.startswith("#!/usr/bin/env bash")
    assert f"#SBATCH -J {s['job_name']}" in script
    assert f"#SBATCH --cpus-per-task={s['cores']}" in script
    assert f"#SBATCH -t {s['walltime']}" in script
    assert "#SBATCH --mem=" in script
    (worker_line,) = [ln for ln in script.splitlines() if "dask_worker" in ln or "dask worker" in ln]
    assert address.startswith("tcp://127.0.0.1:") and address in worker_line
    assert "--nthreads 1 " in worker_line and f"--nworkers {s['processes']} " in worker_line
    assert "--death-timeout 60" in worker_line and "--local-directory $TMPDIR" in worker_line
    assert slurm.run_command("scene", "/shared/out.zarr", address) == [
        "depfusion", "run", "scene", "--out", "/shared/out.zarr", "--scheduler", address,
    ]  # fmt: skip


def test_slurm_cluster_with_tls_puts_the_certificates_in_the_job_script(tmp_path):
    from depfusion.service.security import load_security

    make_certs = DEPLOY / "tls" / "make-certs.sh"
    subprocess.run(["sh", str(make_certs), str(tmp_path), "worker"], check=True, capture_output=True, timeout=60)
    config = tmp_path / "worker-tls.json"
    slurm = _slurm_module()
    security = load_security(config)
    cluster = slurm.make_cluster(security=security, scheduler_options=LOOPBACK, cores=2, processes=2, queue="short")
    try:
        script = cluster.job_script()
        address = cluster.scheduler_address
    finally:
        cluster.close()
    assert address.startswith("tls://127.0.0.1:")
    assert "#SBATCH -p short" in script and "#SBATCH --cpus-per-task=2" in script
    assert f"{address} " in script and "--nthreads 1 " in script and "--nworkers 2 " in script
    for flag, name in (("--tls-ca-file", "ca.pem"), ("--tls-cert", "worker-cert.pem"), ("--tls-key", "worker-key.pem")):
        assert f"{flag} {tmp_path.resolve() / name}" in script
    cmd = slurm.run_command("scene", "out.zarr", address, tls_config=config, extra=["--iterations", "3"])
    assert cmd[-4:] == ["--tls-config", str(config), "--iterations", "3"]
    with pytest.raises(ValueError, match="multiple of processes"):
        slurm.make_cluster(security=False, cores=3, processes=2)


def test_slurm_print_job_script_submits_nothing(capsys, monkeypatch, tmp_path):
    slurm = _slurm_module()
    monkeypatch.setitem(slurm.SETTINGS, "scheduler_options", LOOPBACK)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert slurm.main(["--print-job-script", "--cores", "4", "--walltime", "00:10:00"]) == 0
    out = capsys.readouterr().out
    assert "#SBATCH --cpus-per-task=4" in out and "#SBATCH -t 00:10:00" in out and "--nworkers 4 " in out
    (worker_line,) = [ln for ln in out.splitlines() if "--nworkers" in ln]
    assert " tls://127.0.0.1:" in worker_line  # TLS unless asked otherwise, with the worker's own certificate
    assert "/worker-cert.pem" in worker_line and "/worker-key.pem" in worker_line and "/ca.pem" in worker_line
    assert not list(tmp_path.glob(".depfusion-tls-*"))  # the run's certificates are gone with it
    assert slurm.main(["--print-job-script", "--no-tls"]) == 0
    assert " tcp://127.0.0.1:" in capsys.readouterr().out


def test_slurm_defaults_to_tls_with_a_certificate_per_role_and_a_loopback_dashboard(tmp_path):
    from distributed import Client

    slurm = _slurm_module()
    assert slurm.SETTINGS["scheduler_options"]["dashboard_address"].startswith("127.0.0.1:")
    security, client_config = slurm.run_certificates(tmp_path / "tls")
    assert not (tmp_path / "tls" / "ca-key.pem").exists()  # nothing can sign another certificate
    certs = {role: (tmp_path / "tls" / f"{role}-cert.pem").read_bytes() for role in ("scheduler", "worker", "client")}
    assert len(set(certs.values())) == 3
    for role in certs:
        subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "tls" / "ca.pem"),
                        str(tmp_path / "tls" / f"{role}-cert.pem")], check=True, capture_output=True)
    assert security.tls_worker_cert.endswith("worker-cert.pem") and security.tls_client_key.endswith("client-key.pem")
    assert json.loads(client_config.read_text())["cert"] == "client-cert.pem"
    cluster = slurm.make_cluster(security=security, scheduler_options={"host": "127.0.0.1",
                                                                       "dashboard_address": "127.0.0.1:0"})
    try:
        assert cluster.scheduler_address.startswith("tls://127.0.0.1:")
        with Client(cluster.scheduler_address, security=security, timeout=30) as client:
            assert client.scheduler_info()["address"] == cluster.scheduler_address
        with pytest.raises(OSError):  # plain TCP is refused
            Client(cluster.scheduler_address.replace("tls://", "tcp://"), timeout=3)
    finally:
        cluster.close()


# ------------------------------------------------------- commands in deploy/ are valid CLI


def _depfusion_commands() -> list[tuple[str, list[str]]]:
    """Every ``depfusion ...`` command line in the compose files, the Kubernetes job, the SLURM
    example and deploy/README.md's code blocks."""
    out = []
    for name in ("compose.yaml", "compose.tls.yaml"):
        (doc,) = yaml_docs(DEPLOY / name)
        for service, spec in doc["services"].items():
            command = spec.get("command") or []
            script = command[-1] if command[:2] == ["sh", "-c"] else ""
            for part in script.split("&&"):
                words = shlex.split(part)
                if words and words[0] == "depfusion":
                    out.append((f"{name}:{service}", words))
    job = _k8s("run-job.yaml")["Job"]
    out.append(("run-job.yaml", job["spec"]["template"]["spec"]["containers"][0]["args"]))
    slurm = _slurm_module()
    out.append(("slurm", slurm.run_command("S", "O.zarr", "tls://h:1", tls_config="t.json", extra=["--iterations", "5"])))
    in_code = False
    for line in (DEPLOY / "README.md").read_text().splitlines():
        if line.strip().startswith("```"):
            in_code = not in_code
        elif in_code and line.strip().startswith("depfusion "):
            out.append(("README.md", shlex.split(line.split("#")[0])))
    return out


def test_every_depfusion_command_in_deploy_parses_with_the_cli():
    from depfusion.service.cli import build_parser

    commands = _depfusion_commands()
    where = {w.split(":")[0] for w, _ in commands}
    assert {"compose.yaml", "compose.tls.yaml", "run-job.yaml", "slurm", "README.md"} <= where
    runs = 0
    for where, argv in commands:
        try:
            args = build_parser().parse_args(argv[1:])
        except SystemExit:
            raise AssertionError(f"{where}: {' '.join(argv)} does not parse") from None
        if args.command == "run":
            runs += 1
            assert args.scheduler and args.scheduler.split("://")[0] in ("tcp", "tls"), (where, argv)
            assert (args.tls_config is not None) == args.scheduler.startswith("tls://"), (where, argv)
    assert runs >= 5


def test_tls_example_config_loads_once_its_certificates_exist(tmp_path):
    """deploy/tls/tls.example.json has the fields load_security reads, with paths under certs/."""
    import json
    import shutil

    from depfusion.service.security import load_security

    example = json.loads((DEPLOY / "tls" / "tls.example.json").read_text())
    assert set(example) == {"ca_file", "cert", "key", "require_encryption"}
    subprocess.run(["sh", str(DEPLOY / "tls" / "make-certs.sh"), str(tmp_path / "certs"), "client"], check=True,
                   capture_output=True, timeout=60)
    shutil.copy(DEPLOY / "tls" / "tls.example.json", tmp_path / "tls.json")
    sec = load_security(tmp_path / "tls.json")
    assert sec.tls_client_cert == str((tmp_path / "certs" / "client-cert.pem").resolve()) and sec.require_encryption
