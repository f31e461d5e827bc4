"""Servoing to a patch target in simulation: truth, accuracy, occlusion, the CLI."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from continuum_servo.cli import main
from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.sim import environment_with_faults, faults_from_spec, load_environment


def test_patch_target_converges_by_its_true_position() -> None:
    rec = run_trial(TrialConfig(env="no-bend", seconds=6.0, target="patch:auto", seed=1))
    seen = np.isfinite(rec.target_px[:, 0])
    assert seen.all()  # noise, flicker and hunting of the preset never lose it
    start = float(np.hypot(*(rec.true_target_px[0] - rec.centre_px)))
    assert 80.0 <= start <= 130.0
    err = np.linalg.norm(rec.target_px - rec.true_target_px, axis=1)
    assert np.sqrt(np.mean(err**2)) <= 1.0
    out = classify_trial(rec.t_s, rec.true_target_px, rec.centre_px)
    assert out.converged


def test_occluded_patch_holds_then_is_reacquired() -> None:
    env = load_environment("no-bend")
    env = environment_with_faults(env, faults_from_spec("occlude=1.5-2,blur=0.2"))
    rec = run_trial(TrialConfig(env=env, seconds=4.0, target="patch:auto", seed=1))
    occluded = np.array(["occlude" in f for f in rec.faults])
    lost = ~np.isfinite(rec.target_px[:, 0])
    assert occluded.sum() == 15
    np.testing.assert_array_equal(lost, occluded)  # lost exactly while covered, blur or not
    assert all(rec.reason[k] == "no_target" for k in np.flatnonzero(occluded))
    back = np.flatnonzero(rec.t_s >= 2.0)
    err = np.linalg.norm(rec.target_px[back] - rec.true_target_px[back], axis=1)
    assert np.sqrt(np.mean(err**2)) <= 1.0 and err.max() < 2.0  # blurred frames included


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


@pytest.mark.parametrize(
    ("target", "needle"),
    [
        ("patch:5,5", "not inside the 400 x 380 image"),
        ("patch:200,190,10", "too small to track"),
        ("patch:200,190", "featureless"),
        ("patch:two", "expected 'marker'"),
    ],
)
@pytest.mark.parametrize("command", ["run", "reproduce"])
def test_bad_target_exits_2_with_one_line(tmp_path, capsys, command, target, needle):
    argv = [command, "--target", target, "--out", str(tmp_path / "o"), "--seconds", "1"]
    argv += ["--env", "no-bend"]
    code, _, err = _cli(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --target: ") and needle in lines[0]
    assert not (tmp_path / "o" / "trials").exists()


def test_run_logs_the_true_target_of_a_patch(tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["run", "--env", "no-bend", "--seconds", "1", "--target", "patch:auto"]
    code, _, _ = _cli([*argv, "--out", str(out), "--no-progress", "--no-figures"], capsys)
    assert code == 0
    (csv_path,) = (out / "trials").glob("*.csv")
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    first = rows[0]
    assert float(first["true_target_x_px"]) == pytest.approx(float(first["target_x_px"]))
    for row in rows[1:]:
        dx = float(row["target_x_px"]) - float(row["true_target_x_px"])
        dy = float(row["target_y_px"]) - float(row["true_target_y_px"])
        assert np.hypot(dx, dy) < 1.0
