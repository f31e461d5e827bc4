"""Executors on real processes and a real local Ray (127.0.0.1 only, 2 CPUs).

A worker killed mid-sweep (a local worker process, a Ray worker process) costs a retry
of its trial: the table still has every trial exactly once, and the same rows as on
the other engine.

Ray is imported by the executor, not by this file, which every xdist worker collects
without needing Ray. The local executor's own tests run built-in functions (``abs``;
``math.sqrt``, which raises on a negative number), so that their spawned workers import
no test module (this one imports the sweep, and with it the whole trial).
"""

import ipaddress
import math
import os
import signal
import threading
import time

import psutil
import pytest

from continuum_servo.experiments.executor import LocalExecutor, RayExecutor, loopback_ray
from continuum_servo.experiments.sweep import SweepDesign, parse_param, run_sweep

DESIGN = SweepDesign(
    env="no-bend",
    params={"roll_deg": parse_param("roll_deg=-90:90:90")[1]},
    estimators=("iir", "broyden"),
    seconds=1.0,
)  # 2 rolls x 2 estimators = 4 trials


def _table(result):
    return sorted(({k: v for k, v in r.items() if k != "wall_s"} for r in result.rows), key=str)


def _run_and_kill(executor, out, find_victim):
    """Run DESIGN on ``executor`` in a thread; SIGKILL the first worker found mid-trial."""
    box = {}
    thread = threading.Thread(
        target=lambda: box.update(
            result=run_sweep(DESIGN, out, executor, show_progress=False, figures=False)
        )
    )
    thread.start()
    killed = None
    deadline = time.monotonic() + 120.0
    while killed is None and thread.is_alive() and time.monotonic() < deadline:
        pid = find_victim()
        if pid is not None:
            os.kill(pid, signal.SIGKILL)
            killed = pid
        time.sleep(0.02)
    thread.join(timeout=300.0)
    assert killed is not None, "no worker was seen running a trial"
    return box["result"]


@pytest.fixture(scope="module")
def local_killed(tmp_path_factory):
    with LocalExecutor(2) as ex:
        out = tmp_path_factory.mktemp("local")
        return _run_and_kill(ex, out, lambda: next(iter(ex.busy_pids), None))


def test_local_worker_killed_mid_sweep_costs_a_retry_not_a_row(local_killed):
    result = local_killed
    assert result.retried == 1 and not result.errors
    ids = [r["trial_id"] for r in result.rows]
    assert sorted(ids) == [f"{i:06d}" for i in range(4)]


def test_local_workers_serve_every_call_until_closed():
    with LocalExecutor(2) as ex:
        first = sorted(c.value for c in ex.imap_unordered(abs, range(-2, 2)))
        pids = list(ex.worker_pids)
        second = sorted(c.value for c in ex.imap_unordered(math.sqrt, [0, 1, 4]))
        assert ex.worker_pids == pids and len(pids) == 2  # the same two processes
        procs = [psutil.Process(pid) for pid in pids]
        assert all(p.is_running() for p in procs)
    assert (first, second) == ([0, 1, 1, 2], [0, 1, 2])
    _, alive = psutil.wait_procs(procs, timeout=10.0)
    assert alive == []  # close() ended them


def test_local_executor_reports_errors_without_retrying():
    with LocalExecutor(2) as ex:
        done = sorted(ex.imap_unordered(math.sqrt, [0, 1, 4, -1, 16]), key=lambda c: c.index)
    assert [c.value for c in done] == [0, 1, 2, None, 4]
    assert done[3].error == "ValueError: math domain error" and done[3].attempts == 1


@pytest.fixture(scope="module")
def local_ray():
    ex = RayExecutor(2)
    yield ex
    ex.close()


def _ray_trial_worker():
    """A process of this test's Ray that runs a trial (Ray names it by the task)."""
    for proc in psutil.Process().children(recursive=True):
        try:
            if proc.cmdline() and proc.cmdline()[0].startswith("ray::_ray_call"):
                return proc.pid
        except psutil.Error:
            continue
    return None


def _loopback(text: str) -> bool:
    ip = ipaddress.ip_address(text)
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


def test_local_ray_listens_on_loopback_only_without_dashboard(local_ray):
    assert local_ray.jobs == 2
    assert loopback_ray().util.get_node_ip_address() == "127.0.0.1"
    pids = {p.pid for p in psutil.Process().children(recursive=True)}
    listening = [
        c.laddr.ip
        for c in psutil.net_connections(kind="inet")
        if c.status == psutil.CONN_LISTEN and c.pid in pids
    ]
    assert listening and all(_loopback(ip) for ip in listening), listening
    assert local_ray.dashboard_url == ""  # no web UI: nothing on the dashboard's port
    assert 8265 not in {c.laddr.port for c in psutil.net_connections(kind="inet") if c.pid in pids}
    done = sorted(local_ray.imap_unordered(abs, range(-3, 3)), key=lambda c: c.index)
    assert [(c.value, c.error) for c in done] == [(v, None) for v in (3, 2, 1, 0, 1, 2)]


def test_ray_worker_killed_mid_sweep_same_table_as_local(local_ray, local_killed, tmp_path):
    result = _run_and_kill(local_ray, tmp_path / "ray", _ray_trial_worker)
    assert not result.errors
    assert sorted(r["trial_id"] for r in result.rows) == [f"{i:06d}" for i in range(4)]
    assert _table(result) == _table(local_killed)


def test_reproduce_on_ray_gives_the_records_of_the_process_pool(local_ray, tmp_path):
    from continuum_servo.experiments.study import StudyConfig, run_study

    cfg = StudyConfig(envs=("no-bend",), alphas=(0.95, 1.0), seconds=1.0)
    kw = {"show_progress": False, "figures": False}  # the records are compared, not drawn
    pool = run_study(cfg, tmp_path / "pool", jobs=1, **kw)
    remote = run_study(cfg, tmp_path / "ray", executor=local_ray, **kw)
    strip = ("wall_s",)
    assert [{k: v for k, v in r.items() if k not in strip} for r in remote.records] == [
        {k: v for k, v in r.items() if k not in strip} for r in pool.records
    ]
    assert sorted(remote.ran) == sorted(pool.ran) and len(remote.records) == 2
    assert (tmp_path / "ray" / "trials" / "no-bend_iir_a0.95_s0.csv").is_file()
