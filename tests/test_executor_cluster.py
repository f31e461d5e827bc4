"""A local multi-node Ray (head and a second node, both on 127.0.0.1) runs a sweep, also
from another process through Ray Client (``--address ray://127.0.0.1:PORT``).

Ray is imported where a test uses it, not at import: every xdist worker collects this
file, and only the one that runs it needs Ray (some 0.4 s of CPU to import).
"""

import json
import os
import shutil
import socket
import subprocess
import sys
import time

import pytest

from continuum_servo.cli import main
from continuum_servo.experiments.executor import RayExecutor, loopback_ray
from continuum_servo.experiments.sweep import SweepDesign, parse_param, run_sweep


def _node_of(x: int) -> tuple[int, str]:
    import ray

    time.sleep(1.0)  # overlap, so both 1-CPU nodes take tasks
    return x, ray.get_runtime_context().get_node_id()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


CLIENT_PORT = _free_port()


# Ray Client's proxier (on the head) starts a server for each new client with fork and
# exec; gRPC's fork handlers, run in that child between the two, can kill it (a gRPC
# poller race, ray-project/ray#63202: "Starting Ray client server failed"). A child that
# execs needs no fork handlers, and GRPC_ENABLE_FORK_SUPPORT=0 turns them off in the
# cluster's processes, which take this environment when they start. Measured here on
# fresh clusters, one client join each, beside a busy core (session 9): 3 of 9 joins
# lost without it, 0 of 10 with it; a lost join cost 44 s before the client's error
# (the proxier waits 30 s for the dead server's channel, then retries its log stream).
_CLUSTER_ENV = {"GRPC_ENABLE_FORK_SUPPORT": "0"}


@pytest.fixture(scope="module")
def cluster():
    ray = loopback_ray()
    from ray.cluster_utils import Cluster

    head = {"num_cpus": 1, "include_dashboard": False, "ray_client_server_port": CLIENT_PORT}
    with pytest.MonkeyPatch.context() as env:
        for key, value in _CLUSTER_ENV.items():
            env.setenv(key, value)
        c = Cluster(initialize_head=True, head_node_args=head)
        c.add_node(num_cpus=1)
    ray.init(address=c.address, log_to_driver=False)
    c.wait_for_nodes()
    # tests/ is not on the nodes' path: send this module by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield c
    ray.shutdown()
    c.shutdown()


def test_two_local_nodes_share_the_trials(cluster, tmp_path):
    ray = loopback_ray()
    nodes = [n for n in ray.nodes() if n["Alive"]]
    assert len(nodes) == 2
    assert {n["NodeManagerAddress"] for n in nodes} == {"127.0.0.1"}
    ex = RayExecutor()  # joins the connected cluster
    assert ex.jobs == 2
    done = list(ex.imap_unordered(_node_of, range(4)))
    assert sorted(c.value[0] for c in done) == [0, 1, 2, 3]
    assert len({c.value[1] for c in done}) == 2  # both nodes ran tasks
    design = SweepDesign(
        env="no-bend",
        params={"roll_deg": parse_param("roll_deg=-90:90:90")[1]},
        seconds=1.0,
    )
    result = run_sweep(design, tmp_path / "sw", ex, show_progress=False, figures=False)
    assert not result.errors and sorted(r["trial_id"] for r in result.rows) == [
        "000000",
        "000001",
    ]
    ex.close()  # not ours: the cluster stays up
    assert ray.is_initialized()


def _trials_on(node) -> int:
    """Trials running in worker processes of ``node`` (children of its raylet)."""
    import psutil

    raylet = psutil.Process(node.all_processes["raylet"][0].process.pid)
    count = 0
    for proc in raylet.children(recursive=True):
        try:
            count += bool(proc.cmdline()) and proc.cmdline()[0].startswith("ray::_ray_call")
        except psutil.Error:
            continue
    return count


_SWEEP_ARGS = ["sweep", "--env", "no-bend", "--param", "roll_deg=-90:90:90"]
_SWEEP_ARGS += ["--estimator", "iir", "--estimator", "kalman", "--seconds", "1", "--no-progress"]
_SWEEP_ARGS += ["--no-figures"]  # the tables are compared; the figures are test_sweep.py's


# Should the fork race strike all the same (_CLUSTER_ENV), the join fails before anything
# runs: it is tried again.
_CLIENT_SERVER_DIED = ("Starting Ray client server failed", "ZombieProcess")


def _cli_sweep(out, *extra):
    args = [sys.executable, "-m", "continuum_servo.cli", *_SWEEP_ARGS, "--out", str(out), *extra]
    return subprocess.run(args, capture_output=True, text=True, timeout=600, env=dict(os.environ))


def _client_sweep(out, address):
    """The sweep through Ray Client; a join lost to Ray's fork race is tried again (6 in all)."""
    for _ in range(6):  # at one in two under load, six joins all lost is 1 in 64
        proc = _cli_sweep(out, "--engine", "ray", "--address", address)
        if proc.returncode != 2 or not any(s in proc.stderr for s in _CLIENT_SERVER_DIED):
            return proc
        assert not (out / "rows.jsonl").exists()  # refused before the sweep: nothing ran
        shutil.rmtree(out, ignore_errors=True)
    return proc


def test_a_sweep_through_ray_client_gives_the_local_engines_table(cluster, tmp_path):
    import psutil

    listening = {
        c.laddr.ip
        for c in psutil.net_connections(kind="inet")
        if c.status == psutil.CONN_LISTEN and c.laddr.port == CLIENT_PORT
    }
    assert listening and all(ip.removeprefix("::ffff:").startswith("127.") for ip in listening)
    address = f"ray://127.0.0.1:{CLIENT_PORT}"
    client = _client_sweep(tmp_path / "client", address)
    assert client.returncode == 0, client.stderr
    assert "engine ray" in client.stdout and "2 worker(s)" in client.stdout  # the cluster's CPUs
    # The local engine's table, through the same entry point in-process (the client
    # sweep above is the one that needs its own process).
    with pytest.raises(SystemExit) as local:
        main([*_SWEEP_ARGS, "--out", str(tmp_path / "local"), "--jobs", "1"])
    assert local.value.code == 0

    def table(out):
        rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]
        return sorted(({k: v for k, v in r.items() if k != "wall_s"} for r in rows), key=str)

    assert len(table(tmp_path / "client")) == 4  # 2 rolls x (iir, kalman)
    assert table(tmp_path / "client") == table(tmp_path / "local")


def test_a_node_lost_mid_sweep_costs_retries_not_rows(cluster, tmp_path):
    import threading

    # Last in this file: it takes the cluster's second node away (adding a third node to
    # lose instead would cost another Ray node's start-up).
    (node,) = cluster.worker_nodes
    design = SweepDesign(
        env="no-bend",
        params={"roll_deg": parse_param("roll_deg=-90:90:60")[1]},
        seconds=10.0,
    )  # 3 trials on two 1-CPU nodes; long enough that each node has one before any ends
    ex = RayExecutor()
    box = {}

    def sweep() -> None:
        box["result"] = run_sweep(design, tmp_path / "sw", ex, show_progress=False, figures=False)

    thread = threading.Thread(target=sweep)
    thread.start()
    deadline = time.monotonic() + 120.0
    while not _trials_on(node) and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _trials_on(node) == 1, "no trial ran on the node to be removed"
    cluster.remove_node(node)  # its raylet and workers die with their trial
    thread.join(timeout=300.0)
    result = box["result"]
    assert not result.errors
    assert sorted(r["trial_id"] for r in result.rows) == ["000000", "000001", "000002"]
