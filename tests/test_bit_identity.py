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
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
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
}


def _digest_module():
    spec = importlib.util.spec_from_file_location(
        "bit_identity", ROOT / "benchmarks" / "bit_identity.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


BIT = _digest_module()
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
