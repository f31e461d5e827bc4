"""Short trials give, bit for bit, the per-frame outputs the code gave before its speed-ups.

Each digest (``benchmarks/bit_identity.py``: every array of the
:class:`~continuum_servo.experiments.trial.TrialRecord`, its texts, and the CSV rows of
the study's log, in the study's own columns) was recomputed on main at 54a5c59, whose
outputs for these trials equal those of 4bbdb13, before the per-frame speed-ups of
session 5 (the earlier digests, over the same records and a hand-built column list,
matched there). A change that is meant to keep behaviour must keep them; a change meant to
alter behaviour (a new default, a model change) updates them, says so in its commit
message, and states its measured effect (docs/results.md). The trials exclude the
estimators of :mod:`continuum_servo.correction` (auto, vector, affine), which are still
being tuned; ``benchmarks/bit_identity.py --save/--check`` covers them over 10 s trials.

The ``design/`` digests (session 6, computed on main at 7fb4efa) are trials of the
committed sweep's design built as a sweep builds them, every parameter of the point set
(MJPEG quality, noise, friction, backlash, hysteresis, hunting, roll and its drift):
iir 0.95 and 0.5, none, kalman and broyden. A sweep worker's row is also checked against
the committed ``docs/robustness/rows.jsonl`` (trial 000000, its full 15 s).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from benchmark_module import load_benchmark
from continuum_servo.experiments.trial import Trial

SECONDS = 2.0

EXPECTED = {
    "one-bend/iir": "c6392f1f46a02ea1e4b9fcb1580fdde72423882db18b0d4cce0549f1e3e9960c",
    "two-bend/kalman": "4151926f72ad22530261fc84a62b5c10f223f2c5f0d4bafebe9d723b077dfee9",
    "no-bend/none": "ef43e14d980c1042916ffc9e0193300f65c2073e067ebc4d28bfabb9308d3fd5",
    "two-bend/broyden": "e1d1c08ff1231ae66fa5c9042c2121d9b5f4d158bfc3bb159dcc6052d4fcfb2a",
    "sweep/iir": "6a3f2c6088cf4861d2231b76fd0b58bc488f5c7a120b5b07b388e31a8e430fee",
    "faults/iir": "bc97954e7ec44fcdb83b65a10d0367b2f3f28970b167170c611ece43a84f4abe",
    "patch/iir": "11af77d45cbb7dc99e324adbe32cab3c7f6c022b2c00e46e94696cbd273cb28c",
    "sequence/iir": "5239c6e6262b541e67a31a2ddd67e7a1a91b01a1af0f1d54847ea789f03929b9",
    "track/iir": "f4389dc44729dd330e5ab11a896ef1c1e7abcda946e795d5d12036d1184a1add",
    "design/000000": "b973681057d20ed25163397cf7d592c826affc335eb5491de86d5626b6fc0351",
    "design/001000": "4803b7ea4408de257ef65f9df153bd87acfaa897599a95cac73946c629c7524b",
    "design/001500": "a9a7734fbe168a30ffe883a90224e013d1ad363b7183551c691a31558fedd447",
    "design/002000": "22d177f5d6c9acc8c11ad3a6c72ea9507983cfe677d0c65750a0edfe5aa9692e",
    "design/002500": "52d697b8c97555b77fb4b01a3008ac3424a7a130cfad3fd74715c6640b9123ea",
}


BIT = load_benchmark("bit_identity")
CONFIGS = BIT.trial_configs(SECONDS)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_trial_outputs_are_bit_identical(name: str) -> None:
    assert BIT.trial_digest(CONFIGS[name]) == EXPECTED[name], (
        f"{name}: the per-frame outputs changed; if meant, update EXPECTED with "
        f"benchmarks/bit_identity.py --save --seconds {SECONDS:g} and say so"
    )


def test_the_digest_sees_a_one_frame_change() -> None:
    config = CONFIGS["one-bend/iir"]
    shorter = config.model_copy(update={"seconds": SECONDS - 1.0 / 30.0})
    assert BIT.trial_digest(shorter) != EXPECTED["one-bend/iir"]


def test_a_sweep_worker_gives_the_committed_row() -> None:
    """The committed sweep's first trial, run as a worker runs it, gives its committed row
    (every column but ``wall_s``)."""
    trial = BIT.design_trials()[0]
    assert BIT.committed_differences(trial) == {}


def test_probing_only_the_last_frame_changes_nothing_else() -> None:
    """A sweep trial probes the true ``M`` on its last probe frame only: every other output
    is the same, and so is ``M`` from that frame on (the probes step a copy)."""
    config = CONFIGS["design/002000"].model_copy(update={"seconds": 2.5})  # probes 0, 30, 60
    full = Trial(config).run()
    trial = Trial(config)
    assert trial.last_probe_frame == 60
    last = trial.run(truth_from_frame=trial.last_probe_frame)
    for field in dataclasses.fields(full):
        a, b = getattr(full, field.name), getattr(last, field.name)
        if field.name == "true_matrix":
            np.testing.assert_array_equal(a[60:], b[60:])
            assert np.isnan(b[:60]).all() and np.isfinite(a[:60]).all()
        elif isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=field.name)
        elif field.name not in ("wall_s", "stage_s"):
            assert a == b, field.name
