"""The stored PyElastica reference is what the installed PyElastica computes.

``tests/test_physics.py`` checks the fused kernels against PyElastica's output stored in
``tests/data/pyelastica_graded_rod.npz`` (so that file's tests need no PyElastica
compile). This file reruns the real PyElastica (``PositionVerlet``, ``OneEndFixedBC``,
``CosseratRod``) on the stored inputs, through ``benchmarks/pyelastica_reference.py``,
and requires the same positions and directors: together the two files check the
kernels against the live library. Its own xdist group, since PyElastica's numba kernels
take some 25 s of CPU to compile in a fresh process.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmark_module import load_benchmark


def test_live_pyelastica_reproduces_the_stored_reference():
    pytest.importorskip("elastica", reason="PyElastica is the reference (extra physics)")
    ref = load_benchmark("pyelastica_reference")
    stored = np.load(ref.OUT)
    inputs = {key: stored[key] for key in ref.INPUTS}
    for key, value in ref.INPUTS.items():  # the stored run is the documented one
        np.testing.assert_array_equal(inputs[key], value)
    x, q = ref.pyelastica_run(inputs)
    assert np.abs(x[:2]).max() > 1e-6  # the tip torque moved the rod
    np.testing.assert_allclose(x, stored["position"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q, stored["directors"], rtol=0, atol=1e-12)
