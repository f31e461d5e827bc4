"""Test-session set-up shared by every test file.

The suite runs on both cores with pytest-xdist (``-n auto --dist loadgroup`` in
pyproject.toml). Each test is put in a group, and a group runs on one worker:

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
"""

from __future__ import annotations

import pytest

RAY_FILES = frozenset({"test_executor.py", "test_executor_cluster.py", "test_sweep.py"})
BY_FUNCTION_FILES = frozenset({"test_closed_loop.py", "test_faults_closed_loop.py"})
UNGROUPED_FILES = frozenset({"test_hardware_processes.py", "test_study.py"})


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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every test its xdist group (see the module docstring)."""
    for item in items:
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
