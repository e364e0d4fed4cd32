"""Security (issue 4, section 8): TLS configs, a real TLS scheduler and worker on loopback,
and scene files read as data (no pickles)."""

from __future__ import annotations

import ast
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from depfusion.service.security import TLSConfigError, address_for, is_secure, load_security, protocol_for
from depfusion.storage.errors import InputError
from depfusion.storage.scene import SceneError, load_scene, read_matches
from tests.conftest import write_tiny_scene

REPO = Path(__file__).resolve().parents[1]
MAKE_CERTS = REPO / "deploy" / "tls" / "make-certs.sh"
START_TIMEOUT = 60.0  # seconds for a subprocess scheduler/worker to come up on a loaded machine


def make_certs(folder: Path, name: str, san: str = "DNS:localhost,IP:127.0.0.1") -> Path:
    """Run deploy/tls/make-certs.sh (openssl) and return the TLS config JSON it wrote."""
    subprocess.run(["sh", str(MAKE_CERTS), str(folder), name, san], check=True, capture_output=True, timeout=60)
    config = folder / f"{name}-tls.json"
    assert config.is_file()
    return config


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """One cluster CA with scheduler, worker and client certificates, plus a foreign CA's client."""
    root = tmp_path_factory.mktemp("certs")
    ours = root / "cluster"
    out = {name: make_certs(ours, name) for name in ("scheduler", "worker", "client")}
    out["rogue"] = make_certs(root / "rogue", "client")
    out["dir"] = ours
    return out


# ---------------------------------------------------------------- load_security


def test_load_security_reads_the_config_and_resolves_paths(certs, monkeypatch):
    monkeypatch.chdir("/")  # relative paths in the file are relative to the file, not the cwd
    sec = load_security(certs["client"])
    folder = certs["dir"].resolve()
    assert sec.require_encryption is True
    assert sec.tls_ca_file == str(folder / "ca.pem")
    for role in ("client", "scheduler", "worker"):
        assert getattr(sec, f"tls_{role}_cert") == str(folder / "client-cert.pem")
        assert getattr(sec, f"tls_{role}_key") == str(folder / "client-key.pem")
    assert is_secure(sec) and protocol_for(sec) == "tls://"
    assert not is_secure(None) and protocol_for(None) == "tcp://"


def _write(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return path


@pytest.mark.parametrize(
    "change, field, words",
    [
        (lambda d: d.pop("key"), "key", "required"),
        (lambda d: d.update(cert="nowhere/cert.pem"), "cert", "does not exist"),
        (lambda d: d.update(ca_file=7), "ca_file", "path string"),
        (lambda d: d.update(require_encryption="yes"), "require_encryption", "true or false"),
        (lambda d: d.update(certfile="x.pem"), "certfile", "unknown field"),
        (lambda d: d.update(key="worker-key.pem"), "cert/key", "does not match"),  # key of another cert
        (lambda d: d.update(cert="client-tls.json"), "cert/key", "not PEM"),
        (lambda d: d.update(ca_file="client-key.pem"), "ca_file", "not a PEM CA"),
    ],
)
def test_bad_tls_configs_name_file_field_and_value(certs, change, field, words):
    base = json.loads(certs["client"].read_text())
    change(base)
    bad = _write(certs["dir"] / "bad-tls.json", base)
    with pytest.raises(TLSConfigError) as err:
        load_security(bad)
    msg = str(err.value)
    assert isinstance(err.value, InputError)
    assert msg.startswith(f"{bad}: {field} = ") and words in msg


def test_missing_or_non_json_or_non_object_config(tmp_path):
    with pytest.raises(TLSConfigError, match="TLS config file is missing"):
        load_security(tmp_path / "none.json")
    with pytest.raises(TLSConfigError, match="not valid JSON"):
        load_security(_write(tmp_path / "a.json", "{ca_file: 1"))
    with pytest.raises(TLSConfigError, match=r"\(top level\) = list"):
        load_security(_write(tmp_path / "b.json", ["ca.pem"]))


def test_address_for_adds_or_switches_the_scheme(certs):
    sec = load_security(certs["client"])
    assert address_for("10.0.0.5:8786") == "tcp://10.0.0.5:8786"
    assert address_for("10.0.0.5:8786", sec) == "tls://10.0.0.5:8786"
    assert address_for("tcp://sched:8786", sec) == "tls://sched:8786"
    assert address_for("tcp://sched:8786") == "tcp://sched:8786"
    assert address_for("tls://sched:8786", sec) == "tls://sched:8786"
    with pytest.raises(TLSConfigError, match="--scheduler = 'tls://sched:8786': a tls:// scheduler needs --tls-config"):
        address_for("tls://sched:8786")
    with pytest.raises(TLSConfigError, match="--scheduler"):
        address_for("  ")


# ------------------------------------------------- a TLS scheduler and worker on loopback


def _start(args, log: Path) -> subprocess.Popen:
    with open(log, "wb") as fh:
        return subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    """End the process group this test started (the worker's nanny has a child)."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=15)
    except ProcessLookupError:
        pass


def _wait_for_file(path: Path, proc: subprocess.Popen, log: Path) -> dict:
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"scheduler exited with {proc.returncode}:\n{log.read_text()}")
        if path.is_file():
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError:  # being written
                pass
        time.sleep(0.1)
    raise AssertionError(f"no scheduler file after {START_TIMEOUT} s:\n{log.read_text()}")


@pytest.fixture(scope="module")
def tls_cluster(certs, tmp_path_factory):
    """``dask scheduler`` and ``dask worker`` subprocesses with TLS on 127.0.0.1."""
    run = tmp_path_factory.mktemp("tls-cluster")
    d = certs["dir"]
    dask = [sys.executable, "-m", "dask"]
    sched_file = run / "scheduler.json"
    procs = []
    try:
        sched_log = run / "scheduler.log"
        sched = _start(
            dask
            + ["scheduler", "--host", "127.0.0.1", "--port", "0", "--protocol", "tls", "--no-dashboard"]
            + ["--tls-ca-file", str(d / "ca.pem"), "--tls-cert", str(d / "scheduler-cert.pem")]
            + ["--tls-key", str(d / "scheduler-key.pem"), "--scheduler-file", str(sched_file)],
            sched_log,
        )
        procs.append(sched)
        address = _wait_for_file(sched_file, sched, sched_log)["address"]
        worker = _start(
            dask
            + ["worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1", "--no-dashboard"]
            + ["--tls-ca-file", str(d / "ca.pem"), "--tls-cert", str(d / "worker-cert.pem")]
            + ["--tls-key", str(d / "worker-key.pem"), "--death-timeout", "30"],
            run / "worker.log",
        )
        procs.append(worker)
        yield {"address": address, "logs": run}
    finally:
        for p in reversed(procs):
            _stop(p)


def test_tls_scheduler_and_worker_run_a_task_for_a_client_with_certificates(certs, tls_cluster):
    from distributed import Client

    address = tls_cluster["address"]
    assert address.startswith("tls://127.0.0.1:")
    sec = load_security(certs["client"])
    with Client(address_for(address.replace("tls://", "tcp://"), sec), security=sec, timeout=START_TIMEOUT) as client:
        client.wait_for_workers(1, timeout=START_TIMEOUT)
        workers = list(client.scheduler_info()["workers"])
        assert len(workers) == 1 and workers[0].startswith("tls://127.0.0.1:")
        total = client.submit(sum, range(10)).result(timeout=START_TIMEOUT)
        squares = client.gather(client.map(lambda x: x * x, range(4)))
    assert total == 45 and squares == [0, 1, 4, 9]


def test_tls_scheduler_refuses_plain_tcp_and_foreign_certificates(certs, tls_cluster):
    from distributed import Client

    address = tls_cluster["address"]
    plain = address.replace("tls://", "tcp://")
    with pytest.raises(OSError):  # CommClosedError / TimeoutError are OSErrors
        Client(plain, timeout=3)
    # A client that trusts the cluster CA but shows a certificate from another CA:
    # the scheduler does not accept it (mutual TLS).
    from distributed import Security

    rogue = load_security(certs["rogue"])
    half = Security(
        require_encryption=True,
        tls_ca_file=str(certs["dir"] / "ca.pem"),
        tls_client_cert=rogue.tls_client_cert,
        tls_client_key=rogue.tls_client_key,
    )
    with pytest.raises(OSError):
        Client(address, security=half, timeout=3)
    with pytest.raises(OSError):  # and one that trusts only its own CA refuses the scheduler
        Client(address, security=rogue, timeout=3)
    # And a client without any TLS config cannot even form a tls:// connection.
    with pytest.raises(TLSConfigError):
        address_for(address)


def test_depfusion_run_fuses_on_the_tls_cluster(certs, tls_cluster, tmp_path):
    """The deployment story end to end: the store on a path the worker sees, the run on a TLS scheduler."""
    from depfusion.storage.store import open_store

    write_tiny_scene(tmp_path / "scene", npoints=300)
    plain = tls_cluster["address"].replace("tls://", "tcp://")  # --tls-config turns it into tls://
    cmd = [str(Path(sys.executable).parent / "depfusion"), "run", str(tmp_path / "scene"), "--out", str(tmp_path / "out.zarr")]
    cmd += ["--iterations", "1", "--scheduler", plain, "--tls-config", str(certs["client"])]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "fused " in result.stdout and "after 1 iterations" in result.stdout
    open_store(tmp_path / "out.zarr", "r")  # a readable store
    # a tls:// scheduler without --tls-config: exit 2 and a message naming the option, before connecting
    bad = cmd[:-4] + ["--scheduler", tls_cluster["address"]]
    bad[bad.index("--out") + 1] = str(tmp_path / "other.zarr")
    refused = subprocess.run(bad, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr[-3000:]
    assert f"--scheduler = '{tls_cluster['address']}': a tls:// scheduler needs --tls-config" in refused.stderr
    assert not (tmp_path / "other.zarr").exists()  # refused before anything was written


# ------------------------------------------------------------- scene files are data


def test_storage_loads_numpy_files_without_pickles():
    """Every np.load in storage/ passes allow_pickle=False; storage/ never unpickles; pair files and
    .npy rasters are read by storage/arrays.py (headers first, then raw bytes, never an object dtype)."""
    readers = set()
    for path in sorted((REPO / "storage").glob("*.py")):
        if "load_npz(" in path.read_text() or "load_npy(" in path.read_text():
            readers.add(path.name)
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                owner = node.func.value
                name = owner.id if isinstance(owner, ast.Name) else None
                if node.func.attr == "load" and name in ("np", "numpy"):
                    kw = {k.arg: k.value for k in node.keywords}
                    assert isinstance(kw.get("allow_pickle"), ast.Constant) and kw["allow_pickle"].value is False, (
                        f"{path.name}:{node.lineno}: np.load without allow_pickle=False"
                    )
                if name in ("pickle", "cPickle", "dill", "joblib") and node.func.attr in ("load", "loads"):
                    raise AssertionError(f"{path.name}:{node.lineno}: {name}.{node.func.attr}")
    assert {"scene.py", "images.py"} <= readers  # scene pairs and .npy rasters
    assert "hasobject" in (REPO / "storage" / "arrays.py").read_text()


class _Payload:
    """Unpickling this would create a file: proof that no pickle is run."""

    def __init__(self, sentinel):
        self.sentinel = str(sentinel)

    def __reduce__(self):
        return (open, (self.sentinel, "w"))


def test_a_pickled_object_array_in_a_pairs_file_is_rejected_unrun(tmp_path):
    scene = write_tiny_scene(tmp_path / "scene")
    pair = scene.pairs[0]
    sentinel = tmp_path / "pickle-ran"
    xi, xj = read_matches(scene.root, pair)
    evil = np.empty(len(xi), dtype=object)
    evil[:] = [_Payload(sentinel)] * len(xi)
    np.savez(scene.root / pair.matches, xi=evil, xj=xj)  # savez pickles object arrays
    with pytest.raises(SceneError) as err:
        read_matches(scene.root, pair)
    assert isinstance(err.value, InputError)
    msg = str(err.value)
    assert str(scene.root / pair.matches) in msg and "without pickles" in msg
    assert not sentinel.exists()
    with pytest.raises(SceneError, match="dtype object: holds Python objects"):
        load_scene(scene.root)  # validating the scene reads the pair file the same way
    assert not sentinel.exists()


# ------------------------------------------------- the service's LocalCluster: loopback only


def _listening(pid: int) -> set[str]:
    import psutil

    return {c.laddr.ip for c in psutil.Process(pid).net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}


def _served_hosts(client) -> dict:
    """Every address the scheduler, nannies and workers serve on, and the worker processes' pids."""

    def on_scheduler(dask_scheduler):
        http = getattr(dask_scheduler, "http_server", None)
        socks = [s.getsockname()[0] for s in (http._sockets.values() if http is not None else ())]
        return {"listeners": [ln.listen_address for ln in dask_scheduler.listeners], "http": socks}

    info = client.run_on_scheduler(on_scheduler)
    workers = client.scheduler_info()["workers"]
    addresses = info["listeners"] + list(workers) + [w["nanny"] for w in workers.values() if w.get("nanny")]
    return {"addresses": addresses, "http": info["http"], "pids": list(client.run(os.getpid).values())}


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_the_service_local_cluster_listens_on_loopback_only(certs, tls):
    from depfusion.service.cluster import ClusterSpec, connect

    spec = ClusterSpec(workers=1, threads_per_worker=1, tls_config=str(certs["client"]) if tls else None)
    with connect(spec) as (client, dashboard):
        served = _served_hosts(client)
        worker_sockets = {pid: _listening(pid) for pid in served["pids"]}
        assert client.submit(pow, 2, 10).result(timeout=START_TIMEOUT) == 1024
        # the workers run without the nanny's MALLOC_TRIM_THRESHOLD_ and with a fixed mmap threshold
        # (depfusion.service.cluster.LOCAL_WORKER_CONFIG)
        env = client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_")
        assert list(env.values()) == [None], env
        env = client.run(os.environ.get, "MALLOC_MMAP_THRESHOLD_")
        assert list(env.values()) == [str(4 << 20)], env
    scheme = "tls" if tls else "tcp"
    assert len(served["addresses"]) == 3 and all(a.startswith(f"{scheme}://127.0.0.1:") for a in served["addresses"])
    assert served["http"] and set(served["http"]) == {"127.0.0.1"}  # dashboard / health endpoint
    assert dashboard.startswith("http://127.0.0.1:")
    # the worker processes (not this one) listen, and on no other interface
    assert len(worker_sockets) == 1 and os.getpid() not in worker_sockets
    assert all(ips == {"127.0.0.1"} for ips in worker_sockets.values()), worker_sockets
