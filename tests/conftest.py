"""Test-session set-up shared by every test file.

The suite runs on both cores with pytest-xdist (``-n auto --dist loadgroup`` in
pyproject.toml). Each test is put in a group, and a group runs on one worker:

- a file's tests form one group, because many of them share expensive results cached
  at module level (closed-loop trials, rendered sequences) that a second worker would
  compute again;
- every file that starts a local Ray joins the group ``ray``, so that at most one local
  Ray cluster runs at a time.
"""

from __future__ import annotations

import pytest

RAY_FILES = frozenset({"test_executor.py", "test_executor_cluster.py", "test_sweep.py"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Give every test its xdist group: ``ray`` for the Ray files, else its file's name."""
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("ray" if name in RAY_FILES else name))
