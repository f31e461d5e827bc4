"""``--estimator``, ``--estimator-param``, ``--save-estimate`` / ``--load-estimate``.

Bad parameters exit 2 with one line naming the option and the field, on every command
that chooses an estimator; a learned estimate saved by ``servo`` starts the next run
(its first frame already uses it); the new estimators run from ``run`` end to end.
"""

import json
import math

import cv2
import numpy as np
import pytest

from continuum_servo.cli import main
from continuum_servo.errors import InputError
from continuum_servo.estimate_file import (
    build_estimator,
    load_estimate,
    parse_estimator_params,
    save_estimate,
)
from continuum_servo.geometry import rotation_matrix
from continuum_servo.sim import SimulatedCatheter, load_environment


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    """20 rendered frames of a slow bend: a folder the servo reads as its camera."""
    folder = tmp_path_factory.mktemp("frames")
    sim = SimulatedCatheter(load_environment("no-bend"), seed=0)
    sim.reset(seed=0)
    for k in range(20):
        frame = sim.step(np.array([0.002 * k, 0.0, -0.002 * k, 0.0]))
        cv2.imwrite(str(folder / f"{k:03d}.png"), frame)
    return folder


BAD = [
    (
        ["--estimator-param", "travel_px=-1"],
        "--estimator-param: estimator 'vector': field 'travel_px'",
    ),
    (["--estimator-param", "nokey=1"], "field 'nokey': unknown key"),
    (["--estimator-param", "dither.period_frames=2"], "field 'dither.period_frames'"),
    (["--estimator-param", "travel_px"], "--estimator-param: expected key=value"),
]


@pytest.mark.parametrize(("extra", "needle"), BAD)
@pytest.mark.parametrize("command", ["run", "reproduce", "servo", "teleop", "replay"])
def test_bad_parameters_exit_2_with_one_line(tmp_path, capsys, frames_dir, command, extra, needle):
    argv = {
        "run": ["run", "--env", "no-bend", "--out", str(tmp_path / "o")],
        "reproduce": ["reproduce", "--out", str(tmp_path / "o")],
        "servo": ["servo", "--camera", str(frames_dir), "--dry-run"],
        "teleop": ["teleop", "--camera", str(frames_dir), "--dry-run"],
        "replay": ["replay", str(tmp_path / "rec")],
    }[command]
    if command == "replay":
        _record(tmp_path / "rec", frames_dir, capsys)
    code, _, err = _cli([*argv, "--estimator", "vector", *extra], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "o").exists()  # nothing started


def _record(folder, frames_dir, capsys):
    argv = ["servo", "--camera", str(frames_dir), "--dry-run", "--record", str(folder)]
    code, _, _ = _cli(argv, capsys)
    assert code == 0


def test_unknown_estimator_names_the_choices(capsys, frames_dir):
    code, _, err = _cli(["servo", "--camera", str(frames_dir), "--estimator", "magic"], capsys)
    assert code == 2 and "--estimator: 'magic' is not one of" in err and "affine" in err


def test_parse_nested_and_typed_values():
    params = parse_estimator_params(
        ["travel_px=200", "dither.period_frames=20", "excitation=false"]
    )
    assert params == {"travel_px": 200, "dither": {"period_frames": 20}, "excitation": False}
    with pytest.raises(InputError, match="given twice"):
        parse_estimator_params(["a=1", "a=2"])


def test_saved_estimate_round_trips_into_every_estimator(tmp_path):
    est = build_estimator("affine", {"excitation": False, "window_frames": 1})
    m = 0.6 * rotation_matrix(-1.0) @ np.diag([1.0, 0.7])
    rng = np.random.default_rng(2)
    for _ in range(300):
        c = 3.0 * rng.standard_normal(2)
        est.update(command_px=c, flow_px=m @ c)
    path = tmp_path / "est.json"
    save_estimate(est, "affine", path)
    again = build_estimator("affine", {}, initial=load_estimate(path, "affine"))
    np.testing.assert_allclose(again.matrix, est.matrix, atol=1e-12)
    iir = build_estimator("iir", {"alpha": 0.9}, initial=load_estimate(path, "iir"))
    assert iir.theta_hat_rad == pytest.approx(est.theta_hat_rad)
    vec = build_estimator("vector", {}, initial=load_estimate(path, "vector"))
    assert vec.scale == pytest.approx(est.scale)
    assert vec.theta_hat_rad == pytest.approx(est.theta_hat_rad)


def test_servo_saves_and_starts_from_the_estimate(tmp_path, capsys, frames_dir):
    path = tmp_path / "est.json"
    base = ["servo", "--camera", str(frames_dir), "--dry-run", "--estimator", "vector"]
    # a dry run moves nothing: the frames' motion answers no command, so the windows
    # would all read as eaten by a dead band (min_gain); 0 lets it learn from them
    base += ["--estimator-param", "min_gain=0"]
    code, out, _ = _cli([*base, "--save-estimate", str(path)], capsys)
    assert code == 0
    saved = json.loads(path.read_text())
    summary = json.loads(out.strip().splitlines()[-1])
    assert saved["theta_hat_deg"] == pytest.approx(summary["theta_hat_deg"])
    assert saved["theta_hat_deg"] != 0.0  # it learnt something from the 20 frames
    code, out, _ = _cli([*base, "--load-estimate", str(path)], capsys)
    assert code == 0
    events = [json.loads(line) for line in out.strip().splitlines()]
    first = next(e for e in events if e["event"] == "step")
    assert first["k"] == 0 and first["theta_hat_deg"] == pytest.approx(saved["theta_hat_deg"])


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{}", "field 'format'"),
        ('{"format": "continuum-servo-estimate", "scale": 1}', "field 'theta_hat_deg'"),
        (
            '{"format": "continuum-servo-estimate", "theta_hat_deg": 1, "scale": 0}',
            "field 'scale'",
        ),
        ("not json", "unreadable"),
    ],
)
def test_bad_estimate_file_exits_2(tmp_path, capsys, frames_dir, text, needle):
    path = tmp_path / "bad.json"
    path.write_text(text)
    argv = ["servo", "--camera", str(frames_dir), "--load-estimate", str(path)]
    code, _, err = _cli(argv, capsys)
    assert code == 2 and "--load-estimate" in err and needle in err


def test_run_with_a_new_estimator_logs_gain_and_truth(tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["run", "--env", "one-bend", "--estimator", "affine", "--seconds", "1.5"]
    argv += ["--estimator-param", "travel_px=200", "--no-figures"]
    code, _, _ = _cli([*argv, "--out", str(out)], capsys)
    assert code == 0
    (csv_path,) = (out / "trials").glob("*.csv")
    import csv

    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert {"scale_hat", "anisotropy_hat", "true_rotation_deg", "true_scale"} <= set(rows[0])
    true_rot = [float(r["true_rotation_deg"]) for r in rows if r["true_rotation_deg"]]
    # one-bend's actuation roll is 80 deg; the probed M's rotation is close to it
    assert len(true_rot) == len(rows) and abs(true_rot[0] - 80.0) < 5.0
    assert all(math.isfinite(float(r["scale_hat"])) for r in rows)
    config = json.loads((out / "trials" / (csv_path.stem + ".json")).read_text())
    assert "travel_px" in json.dumps(config)
    summary = json.loads((out / "summary.json").read_text())["trials"][0]
    # the signed error against minus the last probe's polar rotation, wrapped
    last_truth = -true_rot[-1]
    expected = (summary["theta_hat_final_deg"] - last_truth + 180.0) % 360.0 - 180.0
    assert summary["true_rotation_correction_deg"] == pytest.approx(last_truth, abs=1e-3)
    assert summary["theta_hat_error_final_deg"] == pytest.approx(expected, abs=1e-3)


def test_replay_runs_a_new_estimator_on_a_recording(tmp_path, capsys, frames_dir):
    _record(tmp_path / "rec", frames_dir, capsys)
    argv = ["replay", str(tmp_path / "rec"), "--estimator", "auto"]
    code, out, _ = _cli([*argv, "--estimator-param", "window_frames=2"], capsys)
    assert code == 0 and "auto: final theta_hat" in out
    import csv

    with (tmp_path / "rec" / "replay" / "replay.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert "theta_hat_deg_auto" in rows[0]
    assert all(math.isfinite(float(r["theta_hat_deg_auto"])) for r in rows)
