"""Test-session set-up shared by every test file.

The suite runs on both cores with pytest-xdist (``-n auto --dist loadgroup
--no-loadscope-reorder`` in pyproject.toml). Each test is put in a group, and a group
runs on one worker:

- a file's tests form one group, because many of them share expensive results cached
  at module level (closed-loop trials, rendered sequences) that a second worker would
  compute again;
- every file that starts a local Ray joins the group ``ray``, so that at most one local
  Ray cluster runs at a time;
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
"""

from __future__ import annotations

import pytest

RAY_FILES = frozenset({"test_executor.py", "test_executor_cluster.py"})
BY_FUNCTION_FILES = frozenset({"test_closed_loop.py", "test_faults_closed_loop.py"})
UNGROUPED_FILES = frozenset({"test_hardware_processes.py", "test_study.py"})
# Longest first: a group's (or an ungrouped file's tests') wall time in a serial run,
# measured on the shared machine. The physics kernels compile for 30-40 s on a fresh
# clone; the Ray group is mostly Ray starting up and shutting down. The files not named
# here follow in file order.
LONGEST_FIRST = (
    "test_physics.py",
    "test_physics_pyelastica.py",
    "ray",
    "test_study_cli.py",
    "test_correction_closed_loop.py",
    "test_hardware_processes.py",
    "test_hardware_dynamixel.py",
    "test_sweep.py",
    "test_study.py",
    "test_closed_loop.py",
    "test_faults_closed_loop.py",
    "test_export.py",
    "test_sim_render.py",
    "test_hardware_teleop.py",
    "test_sim_realism.py",
)
_RANK = {name: rank for rank, name in enumerate(LONGEST_FIRST)}


def _group(item: pytest.Item) -> str | None:
    """The xdist group of a test (None: any worker)."""
    name = item.path.name
    if name in RAY_FILES:
        return "ray"
    if name in UNGROUPED_FILES:
        return None
    if name in BY_FUNCTION_FILES:
        return f"{name}::{getattr(item, 'originalname', item.name)}"
    return name


def _rank(item: pytest.Item) -> int:
    """Where a test's group comes in the schedule (see :data:`LONGEST_FIRST`)."""
    name = item.path.name
    return _RANK.get("ray" if name in RAY_FILES else name, len(LONGEST_FIRST))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every test its xdist group and put the longest groups first (module doc)."""
    for item in items:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=_rank)  # stable: a file's tests keep their order
