"""Short trials give, bit for bit, the per-frame outputs the code gave before its speed-ups.

Each digest (``benchmarks/bit_identity.py``: every array of the
:class:`~continuum_servo.experiments.trial.TrialRecord`, its texts, and the CSV rows of
the study's log) was computed on main at 4bbdb13, before the per-frame speed-ups of
session 5. A change that is meant to keep behaviour must keep them; a change meant to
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
    "one-bend/iir": "a8571d8ad44e8591bb7645c371710d19970bf46af4a4f0bccf3fa3754f37b141",
    "two-bend/kalman": "88f238dc2301ccc0f7c5daf5ec6b8095963ea1dfb2322c34ec38266dfa3a6d80",
    "no-bend/none": "792203a8ca0567366dded6df2be3cd083f7bcc71c3973906f97decf079921416",
    "two-bend/broyden": "9329c7ebc18b4f8f58499cd6cf475b6027e940b613b0b47f250c2bd71352b2a0",
    "sweep/iir": "1b28560001d66b1dba7392fe09c8031ab3fb4c6dd38a596977dd4cad9b135cb2",
    "faults/iir": "917cfef09c7825367d1a2a00e5726fb2d7dc5d75debfab3e3b7efb4e07d992eb",
    "patch/iir": "5d217dfac0a154847a555c22987f0969fe7325a0d12eabae19ebb11a78d825ac",
    "sequence/iir": "04cbe46aac5236d9a1adb0b4b34816e390a3472cad877b25eff75bdb62d20b4e",
    "track/iir": "a8492f22560c9385968df09edb5c76a017842b7d11c7fd2ae9e6cb6ca8a38c01",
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
