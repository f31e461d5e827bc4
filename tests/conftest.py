"""Test-session set-up shared by every test file.

The suite runs on both cores with pytest-xdist (``-n auto --dist loadgroup
--no-loadscope-reorder`` in pyproject.toml). Each test is put in a group, and a group
runs on one worker:

- a file's tests form one group, because many of them share expensive results cached
  at module level (closed-loop trials, rendered sequences) that a second worker would
  compute again;
- every test that needs a local Ray (a fixture of :data:`RAY_FIXTURES`) joins the group
  ``ray``, so that at most one local Ray cluster runs at a time; the other tests of those
  files (spawned local workers, no Ray) form their file's group;
- the files of :data:`WITH_PHYSICS` join the group of ``test_physics.py``, whose physics
  plants they build too: a process settles a plant (and loads the compiled kernels) once;
- a file that alone takes a large share of the suite would cap the speed-up of two
  workers, so its tests are grouped by test function instead (the parametrized cases of
  a function share their cached trials; a trial two functions share is computed on each
  worker that runs one of them: one trial here and there);
- the tests of a file that share nothing (real processes on loopback, mostly waiting on
  the clock) are not grouped at all.

xdist hands the groups to the workers in collection order (``--no-loadscope-reorder``;
by default it would order them by their number of tests). The groups that take longest
are collected first, so that they start at once and the many short ones fill in at the
end (longest first), instead of one long group starting last while the other worker
idles.

Some groups mostly wait: the group ``ray`` on Ray's daemons and workers, the real-time
servos of ``test_hardware_processes.py`` and ``test_hardware_dynamixel.py`` on the clock
(:data:`WAITING_FILES`). On a worker of their own they wait beside the CPU-bound tests
instead of in their place: ``-n auto`` starts one worker more than xdist would (one a
core); the last worker runs the waiting groups first and then any, the others never run
them. The others also run at a lower priority (``nice`` :data:`CPU_WORKER_NICE`, which
acts between the processes of one session), so that the real-time servos, which need a
fraction of a core but need it on time, are not starved by the suite's own CPU-bound
tests. With fewer than three workers (``-n 2``, say) the groups are scheduled as plain
``loadgroup`` does and no worker is niced.

Every process that runs tests runs OpenCV on one thread, as the trials' pool workers do:
OpenCV's own threads (one a core in each worker) only add CPU when the suite's workers
already take both cores, and the committed results are one-thread runs' (the pool's
workers, ``benchmarks/bit_identity.py``). Ten of the files
(``test_bit_identity.py``, ``test_export.py`` and eight vision and task files), serially
on one core, took 33.7 and 35.3 s of CPU with OpenCV's default and 29.0 and 27.7 s on
one thread (alternated, load average 3 to 4, session 9). For the same reason every process
the suite starts gets :data:`SUITE_ENVIRONMENT` (numpy's BLAS on one thread too).
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import pytest
from xdist.scheduler import LoadGroupScheduling

RAY_FILES = frozenset({"test_executor.py", "test_executor_cluster.py"})
# The fixtures that start Ray, and the local run a Ray test compares its table with.
RAY_FIXTURES = frozenset({"local_ray", "cluster", "local_killed"})
BY_FUNCTION_FILES = frozenset({"test_closed_loop.py", "test_faults_closed_loop.py"})
UNGROUPED_FILES = frozenset({"test_hardware_processes.py", "test_study.py"})
# Files whose tests build a plant that test_physics.py settles, in its group: a process
# settles a plant once (and loads the compiled kernels once), so the one-bend coil
# example's test costs 0.08 s of CPU there against 2.3 s in a process of its own.
WITH_PHYSICS = frozenset({"test_sim_environment.py"})
# The groups that mostly wait (module doc): the Ray group and the real-time servos.
WAITING_FILES = frozenset({"test_hardware_processes.py", "test_hardware_dynamixel.py"})
# 19, not 5: the waiting worker's groups are the suite's critical path (quiet fresh clone
# of main 5c3744a, nice 5: that worker ended at 117 s, the others at 108 s; Ray's group
# took 66 s there against 42 s on -n 2 beside one busy worker), so the CPU-bound workers
# take the cycles it leaves.
CPU_WORKER_NICE = 19
# Longest first: a group's (or an ungrouped file's tests') CPU in a serial run (one
# process each, session 11; the waiting groups, which only the last worker takes, by
# their wall time). The physics kernels compile in some 16 s of CPU on a fresh clone; the
# Ray group is mostly Ray starting up and shutting down. The files not named here (under
# 2.2 s each) follow in file order.
LONGEST_FIRST = (
    "test_physics.py",  # 27 s with the compile
    "ray",
    "test_hardware_processes.py",
    "test_hardware_dynamixel.py",
    "test_sweep.py",  # 10.5 s
    "test_correction_closed_loop.py",  # 9.5 s
    "test_study_cli.py",  # 9.3 s
    "test_closed_loop.py",  # 8.4 s
    "test_study.py",  # 7.8 s
    "test_export.py",  # 6.9 s
    "test_correction.py",  # 5.9 s
    "test_keep_learning.py",  # 5.8 s
    "test_properties.py",  # 4.3 s
    "test_bit_identity.py",  # 4.2 s
    "test_sim_realism.py",  # 4.0 s
    "test_faults_closed_loop.py",  # 3.7 s
    "test_correction_cli.py",  # 3.1 s
    "test_sim_render.py",  # 2.8 s
    "test_hardware_teleop.py",  # 2.4 s
    "test_dither_growth_bound.py",  # 2.4 s
    "test_gym.py",  # 2.3 s
)
_RANK = {name: rank for rank, name in enumerate(LONGEST_FIRST)}
# Set in the environment of every process from the first pytest_configure on (the xdist
# workers start after the controller's, and the tests' servers, CLI runs, trial workers and
# Ray after that); a value the user set is kept.
SUITE_ENVIRONMENT = {
    # OpenBLAS's threads (started with numpy's import) on cores that the suite's workers
    # already fill: a 3 s `run` process took 1.13 s of CPU with one thread against 1.33 s
    # with the default (4 runs each, alternated, load average 3 to 4, session 12)
    "OPENBLAS_NUM_THREADS": "1",
    # numba's type inference raises some 14,500 errors while it compiles the physics
    # kernels, and with colorama installed each message's highlighting re-initialises
    # colorama (0.77 s of a 31.6 s profile of the cold compile); only the messages' escape
    # codes change (numba's own test suite sets it)
    "NUMBA_DISABLE_ERROR_MESSAGE_HIGHLIGHTING": "1",
}


def _uses_ray(item: pytest.Item) -> bool:
    """Whether a test needs a local Ray (module doc)."""
    return item.path.name in RAY_FILES and not RAY_FIXTURES.isdisjoint(item.fixturenames)


def _group(item: pytest.Item) -> str | None:
    """The xdist group of a test (None: any worker)."""
    name = item.path.name
    if _uses_ray(item):
        return "ray"
    if name in UNGROUPED_FILES:
        return None
    if name in BY_FUNCTION_FILES:
        return f"{name}::{getattr(item, 'originalname', item.name)}"
    if name in WITH_PHYSICS:
        return "test_physics.py"
    return name


def _rank(item: pytest.Item) -> int:
    """Where a test's group comes in the schedule (see :data:`LONGEST_FIRST`)."""
    if _uses_ray(item):
        return _RANK["ray"]
    name = "test_physics.py" if item.path.name in WITH_PHYSICS else item.path.name
    return _RANK.get(name, len(LONGEST_FIRST))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every test its xdist group and put the longest groups first (module doc)."""
    for item in items:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=_rank)  # stable: a file's tests keep their order


def _waits(scope: str) -> bool:
    """Whether an xdist scope (a group name, or an ungrouped test's node id) mostly waits."""
    if scope == "ray":
        return True
    return scope.split("::", 1)[0].rsplit("/", 1)[-1] in WAITING_FILES


class WaitingApartScheduling(LoadGroupScheduling):
    """``loadgroup`` with the waiting groups on the last worker (module doc).

    Each worker takes the first group in collection order (longest first) that it may
    run: the last worker a waiting one while any is left, then any; the others only
    groups that do not wait, and they stop when none is left. Should the last worker
    be gone (crashed), any worker takes any group.
    """

    def _apart(self, node) -> bool:
        return node.gateway.id == f"gw{self.numnodes - 1}"

    def _eligible(self, node) -> str | None:
        if not any(self._apart(n) for n in self.nodes):
            return next(iter(self.workqueue))
        if self._apart(node):
            waiting = [scope for scope in self.workqueue if _waits(scope)]
            return waiting[0] if waiting else next(iter(self.workqueue))
        return next((scope for scope in self.workqueue if not _waits(scope)), None)

    def _assign_work_unit(self, node) -> None:
        scope = self._eligible(node)
        if scope is None:
            # Only waiting groups are left at the first distribution (a selection of a
            # few files): this worker has nothing to run.
            node.shutdown()
            return
        self.workqueue.move_to_end(scope, last=False)  # the base class pops the first
        super()._assign_work_unit(node)

    def _reschedule(self, node) -> None:
        if (
            self.workqueue
            and not node.shutting_down
            and node in self.registered_collections
            and self._eligible(node) is None
        ):
            # Only waiting groups are left, the last worker's. A worker runs its last
            # test once it knows no next one comes: tell it now.
            node.shutdown()
            return
        super()._reschedule(node)


@pytest.hookimpl(wrapper=True)
def pytest_xdist_auto_num_workers(config: pytest.Config):
    """``-n auto``: xdist's count (one a core) and one worker for the waiting groups."""
    workers = yield
    return workers + 1


def pytest_xdist_make_scheduler(config: pytest.Config, log):
    """The ``loadgroup`` schedule with three workers or more: waiting groups apart."""
    if config.getvalue("dist") != "loadgroup":
        return None
    scheduler = WaitingApartScheduling(config, log)
    return scheduler if scheduler.numnodes >= 3 else None


def _compile_package() -> None:
    """Write the bytecode of the package under test once, for every test process after it.

    Where Python writes no ``.pyc`` files on import (``PYTHONDONTWRITEBYTECODE``, as in
    this container), every process compiles the package's modules from source again: the
    xdist workers and every process the tests start (servers, spawned trial workers, Ray
    workers). Written once here (what ``pip install`` does for a regular install), they
    load the package's bytecode instead; numba's cache is written beside them in
    ``__pycache__`` already. Only the checkout's own package, and nothing if its folder
    is read-only.
    """
    import compileall
    import importlib.util

    spec = importlib.util.find_spec("continuum_servo")  # found, not imported
    if spec is None or spec.origin is None:
        return
    package = Path(spec.origin).resolve().parent
    if package.parent.parent == Path(__file__).resolve().parent.parent:
        compileall.compile_dir(package, quiet=2)


def _rewrite_test_modules(config: pytest.Config) -> None:
    """Write pytest's cache of the rewritten test modules, in the xdist controller.

    pytest rewrites each test module's asserts as it imports it and caches the result in
    ``tests/__pycache__``, unless Python writes no bytecode (``PYTHONDONTWRITEBYTECODE``,
    as in this container): then each worker rewrites every test module again (1.6 to
    1.9 s of CPU a worker for 64 of them), all of them before its first test. The controller, which
    runs no test, writes the cache while the workers start, in the order they import
    the modules (a worker that gets there first rewrites the module itself, as before;
    a cache file is written whole or not at all). pytest's own functions, so the cache
    is the one it would write; with another pytest whose functions are missing or fail,
    the cache stops there (the workers rewrite what is left, as before).
    """
    try:
        from _pytest.assertion import rewrite

        state = config.stash[rewrite.assertstate_key]
        tail, read, write = rewrite.PYC_TAIL, rewrite._read_pyc, rewrite._write_pyc
        rewrite_module, cache_dir = rewrite._rewrite_test, rewrite.get_cache_dir
    except (ImportError, AttributeError, KeyError):
        return
    folder = Path(__file__).resolve().parent
    cache = cache_dir(folder / "conftest.py")
    try:
        cache.mkdir(exist_ok=True)
    except OSError:
        return  # a read-only checkout: the workers rewrite, as before
    for module in sorted(folder.glob("test_*.py")):
        pyc = cache / (module.name[:-3] + tail)
        try:
            if read(module, pyc) is None:
                source_stat, code = rewrite_module(module, config)
                write(state, code, source_stat, pyc)
        except Exception:  # never fail the suite over its cache: the workers rewrite
            return


def _write_bytecode(config: pytest.Config) -> None:
    """The package's bytecode, then the rewritten test modules (the workers import the
    package as they import the test modules)."""
    _compile_package()
    _rewrite_test_modules(config)


def pytest_configure(config: pytest.Config) -> None:
    """OpenCV on one thread where tests run; on the workers that do not run the waiting
    groups, a lower priority (module doc). Where Python writes no bytecode, the xdist
    controller writes it while the workers start (:func:`_write_bytecode`), a process
    without workers the package's before its tests start processes. Every process started
    from here on gets :data:`SUITE_ENVIRONMENT`."""
    for name, value in SUITE_ENVIRONMENT.items():
        os.environ.setdefault(name, value)
    workerinput = getattr(config, "workerinput", None)
    if workerinput is None and sys.dont_write_bytecode:
        if config.getoption("numprocesses", None):
            writer = threading.Thread(target=_write_bytecode, args=(config,), daemon=True)
            writer.start()
            config.add_cleanup(writer.join)
        else:
            _compile_package()
    if workerinput is not None or not config.getoption("numprocesses", None):
        import cv2  # not in the xdist controller, which runs no test

        cv2.setNumThreads(1)
    if workerinput is None or not getattr(config.option, "loadgroup", False):
        return  # not an xdist worker, or not the loadgroup schedule (a worker's dist is "no")
    count = int(workerinput["workercount"])
    if count >= 3 and workerinput["workerid"] != f"gw{count - 1}":
        os.nice(CPU_WORKER_NICE)
