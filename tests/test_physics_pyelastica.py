"""The stored PyElastica reference is what the installed PyElastica computes.

``tests/test_physics.py`` checks the fused kernels against PyElastica's output stored in
``tests/data/pyelastica_graded_rod.npz`` (so that file's tests need no PyElastica
compile). This file reruns the real PyElastica (``PositionVerlet``, ``OneEndFixedBC``,
``CosseratRod``) on the stored inputs, through ``benchmarks/pyelastica_reference.py``,
and requires the same positions and directors: together the two files check the
kernels against the live library.

The rerun interprets PyElastica's kernels (``NUMBA_DISABLE_JIT=1``, in a process of its
own, as numba reads the flag at import): the same Python source, its numba compile
skipped. That compile takes some 25 s of CPU wherever site-packages hold no numba cache
yet (every fresh environment, `.ci/run`), against about 2 s for the interpreted 400
steps; the interpreted run differed from the compiled one by 1.4e-19 m in position and
1.1e-16 in the directors (session 9), far inside the 1e-12 required.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from benchmark_module import ROOT, load_benchmark

# The child loads the benchmark as the tests do and saves PyElastica's result.
_RERUN = """
import sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from benchmark_module import load_benchmark
ref = load_benchmark("pyelastica_reference")
stored = np.load(ref.OUT)
x, q = ref.pyelastica_run({key: stored[key] for key in ref.INPUTS})
np.savez(sys.argv[2], position=x, directors=q)
"""


def test_live_pyelastica_reproduces_the_stored_reference(tmp_path):
    pytest.importorskip("elastica", reason="PyElastica is the reference (extra physics)")
    ref = load_benchmark("pyelastica_reference")
    stored = np.load(ref.OUT)
    for key, value in ref.INPUTS.items():  # the stored run is the documented one
        np.testing.assert_array_equal(stored[key], value)
    out = tmp_path / "live.npz"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    tests = str(ROOT / "tests")
    proc = subprocess.run(
        [sys.executable, "-c", _RERUN, tests, str(out)], env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    live = np.load(out)
    x, q = live["position"], live["directors"]
    assert np.abs(x[:2]).max() > 1e-6  # the tip torque moved the rod
    np.testing.assert_allclose(x, stored["position"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q, stored["directors"], rtol=0, atol=1e-12)
