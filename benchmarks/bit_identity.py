"""Digests of trials' every per-frame output, to show a change leaves behaviour bit for bit.

Run before and after a change meant to preserve behaviour (a speed-up), on the same
machine::

    python benchmarks/bit_identity.py --save /tmp/before.json   # on the old code
    python benchmarks/bit_identity.py --check /tmp/before.json  # on the new code
    python benchmarks/bit_identity.py --committed 9             # against docs/robustness/

Each trial (every estimator on the three presets, Broyden's Jacobian, a sweep-style
environment with JPEG, noise and anisotropy set, trials of the committed sweep's design
built the sweep's way with all of its parameters, MJPEG quality 30 to 95 included,
injected faults, a patch target, the sequence and track tasks) is run once; its digest
is the SHA-256 of every array of its
:class:`~continuum_servo.experiments.trial.TrialRecord` (bytes, dtype and shape; every
NaN as one NaN), its ``reason`` and ``faults`` texts, and the CSV rows the study's log
writes (the study's columns, :func:`~continuum_servo.logs.step_row` through
:class:`~continuum_servo.logs.TrialCsvWriter`). ``--check`` prints each trial's verdict
and exits 1 if any digest differs. ``tests/test_bit_identity.py`` holds a few short trials'
digests against which the suite checks the same.

``--committed N`` runs N trials of the committed sweep's design at their full 15 s
(:data:`COMMITTED_TRIALS`, one per estimator variant, in turn) through
:func:`~continuum_servo.experiments.sweep.run_sweep_trial`, as a sweep worker does, and
compares each row with the committed ``docs/robustness/rows.jsonl`` in every column but
``wall_s``: the check that the committed sweep is still what the code computes.
``--folder DIR`` compares every row of a sweep run into ``DIR`` (``continuum-servo sweep
docs/robustness/robustness.toml --max-trials N --out DIR``) with the committed one.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from continuum_servo.experiments.study import EXTRA_CSV_COLUMNS
from continuum_servo.experiments.sweep import (
    SweepDesign,
    SweepTrial,
    design_from_file,
    environment_for,
    read_rows,
    run_sweep_trial,
    sweep_trial_config,
    sweep_trials,
)
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.logs import TrialCsvWriter, motor_columns, step_row, trial_csv_columns
from continuum_servo.sim import faults_from_spec, load_environment

SECONDS = 10.0
ROBUSTNESS = Path(__file__).resolve().parents[1] / "docs" / "robustness"
DESIGN_TRIALS = (0, 1000, 1500, 2000, 2500)
"""Trials of the committed design in the digests: iir 0.95 and 0.5, none, kalman, broyden."""
COMMITTED_TRIALS = (0, 480, 960, 1440, 1920, 2400, 2880, 3360, 3840)
"""``--committed``: the first trial of each of the design's nine variants, in order."""


def design_trials() -> list[SweepTrial]:
    """Every trial of the committed sweep's design (``docs/robustness/robustness.toml``)."""
    design = SweepDesign.model_validate(design_from_file(ROBUSTNESS / "robustness.toml"))
    return sweep_trials(design)


def trial_configs(seconds: float = SECONDS) -> dict[str, TrialConfig]:
    """The trials checked, by name."""
    configs: dict[str, TrialConfig] = {}
    for env in ("one-bend", "two-bend", "no-bend"):
        for est in ("iir", "none", "kalman", "auto", "vector", "affine"):
            configs[f"{env}/{est}"] = TrialConfig(env=env, estimator=est, seconds=seconds, seed=3)
        configs[f"{env}/broyden"] = TrialConfig(
            env=env, jacobian="broyden", seconds=seconds, seed=4
        )
    point = {"jpeg_quality": 60, "noise_std": 4.0, "anisotropy": 0.3, "roll_deg": -120.0}
    sweep_env = environment_for("one-bend", point)
    for est in ("iir", "auto", "kalman"):
        configs[f"sweep/{est}"] = TrialConfig(env=sweep_env, estimator=est, seconds=seconds, seed=5)
    every = design_trials()
    for index in DESIGN_TRIALS:  # the sweep's own path: every parameter, its MJPEG quality
        trial = every[index]
        cfg = sweep_trial_config(trial)[1].model_copy(update={"seconds": seconds})
        configs[f"design/{trial.trial_id}"] = cfg
    base = load_environment("two-bend")
    faulty = base.model_copy(
        update={"faults": faults_from_spec("drop=0.05,freeze=0.02,blank=3-3.3,occlude=5-6")}
    )
    configs["faults/iir"] = TrialConfig(env=faulty, seconds=seconds, seed=6)
    configs["patch/iir"] = TrialConfig(env="no-bend", target="patch:auto", seconds=seconds, seed=1)
    configs["sequence/iir"] = TrialConfig(
        env="one-bend", task="sequence", dwell_s=2.0, seconds=seconds, seed=2
    )
    configs["track/iir"] = TrialConfig(env="one-bend", task="track", seconds=seconds, seed=2)
    return configs


def trial_digest(config: TrialConfig) -> str:
    """SHA-256 of a trial's record (every array and text) and of its CSV log."""
    trial = Trial(config)
    n = trial.env.section.n_tendons
    columns = trial_csv_columns(n, (*EXTRA_CSV_COLUMNS, *motor_columns(n)))  # the study's
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.csv"
        with TrialCsvWriter(path, columns) as log:
            record = trial.run(lambda step, truth: log.write(step_row(step, truth)))
        log_bytes = path.read_bytes()
    digest = hashlib.sha256()
    for field in dataclasses.fields(record):
        value = getattr(record, field.name)
        if isinstance(value, np.ndarray):
            if value.dtype.kind == "f":  # one NaN: its sign bit is no output (numpy's
                value = np.where(np.isnan(value), np.nan, value)  # SIMD paths differ)
            digest.update(f"{field.name}:{value.dtype}:{value.shape}".encode())
            digest.update(np.ascontiguousarray(value).tobytes())
        elif field.name in ("reason", "faults", "env_name", "alpha", "image_size_px"):
            digest.update(f"{field.name}:{value!r}".encode())
    digest.update(log_bytes)
    return digest.hexdigest()


def committed_differences(trial: SweepTrial) -> dict[str, tuple[object, object]]:
    """The columns (but ``wall_s``) where the trial's row differs from the committed one."""
    committed = read_rows(ROBUSTNESS)[trial.trial_id]
    row = run_sweep_trial(trial)
    return {
        c: (committed.get(c), row[c])
        for c in row
        if c != "wall_s" and json.dumps(row[c]) != json.dumps(committed.get(c))
    }


def check_committed(n: int) -> int:
    """Run ``n`` of :data:`COMMITTED_TRIALS`; 1 if any row differs from the committed one."""
    every = design_trials()
    bad = 0
    for index in COMMITTED_TRIALS[:n]:
        trial = every[index]
        diff = committed_differences(trial)
        bad += bool(diff)
        label = f"{trial.trial_id} {trial.estimator} {trial.alpha:g}"
        print(f"{label:<22s} {'identical' if not diff else f'DIFFERENT {diff}'}")
    print(f"{min(n, len(COMMITTED_TRIALS)) - bad} rows identical to docs/robustness/rows.jsonl")
    return 1 if bad else 0


def check_folder(folder: Path) -> int:
    """Compare every row of a sweep folder's ``rows.jsonl`` with the committed one."""
    committed = read_rows(ROBUSTNESS)
    rows = read_rows(folder)
    differ = [
        trial_id
        for trial_id, row in rows.items()
        if {k: v for k, v in row.items() if k != "wall_s"}
        != {k: v for k, v in committed.get(trial_id, {}).items() if k != "wall_s"}
    ]
    for trial_id in differ[:10]:
        print(f"{trial_id} DIFFERENT")
    print(f"{len(rows) - len(differ)} of {len(rows)} rows identical to docs/robustness/rows.jsonl")
    return 1 if differ or not rows else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--save", type=Path, help="write the digests to this JSON file")
    group.add_argument("--check", type=Path, help="compare with the digests of this JSON file")
    group.add_argument("--committed", type=int, help="compare N committed sweep rows (15 s each)")
    group.add_argument("--folder", type=Path, help="compare a sweep folder's rows with docs'")
    parser.add_argument("--seconds", type=float, default=SECONDS)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.committed is not None:
        return check_committed(args.committed)
    if args.folder is not None:
        return check_folder(args.folder)
    start = time.process_time()
    digests = {name: trial_digest(cfg) for name, cfg in trial_configs(args.seconds).items()}
    print(f"{len(digests)} trials of {args.seconds:g} s in {time.process_time() - start:.1f} s CPU")
    if args.save is not None:
        args.save.write_text(json.dumps(digests, indent=2) + "\n")
        return 0
    expected = json.loads(args.check.read_text())
    bad = 0
    for name, value in digests.items():
        same = expected.get(name) == value
        bad += not same
        print(f"{name:<20s} {'identical' if same else 'DIFFERENT'}")
    print(f"{len(digests) - bad} of {len(digests)} identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
