"""Recording and offline replay: files round trip, replayed IIR estimate follows its closed form."""

import csv
import json
import math

import cv2
import numpy as np
import pytest
from skimage import data as skdata

from continuum_servo.errors import InputError
from continuum_servo.geometry import rotate
from continuum_servo.recording import Recorder, load_recording
from continuum_servo.replay import estimators_for_replay, replay_recording, write_replay

PSI_RAD = math.radians(40.0)  # actuation roll of the "rig" in the synthetic recording
GAIN = 0.8  # |v| / |c|
K_FRAMES = 30


def _synthetic_run():
    """Frames of a real photograph translated by v_k = GAIN R(PSI) c_{k-1}.

    The commands turn once around the circle, so the view moves on a closed path and
    never leaves the photograph.
    """
    photo = skdata.camera()  # 512 x 512
    angles = 2 * math.pi * np.arange(K_FRAMES) / K_FRAMES
    commands = 3.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    offset = np.zeros(2)
    frames, flows = [], []
    for k in range(K_FRAMES):
        v = GAIN * rotate(commands[k - 1], PSI_RAD) if k > 0 else np.zeros(2)
        offset = offset + v
        m = np.array([[1.0, 0.0, offset[0] - 56.0], [0.0, 1.0, offset[1] - 66.0]])
        frames.append(cv2.warpAffine(photo, m, (400, 380), flags=cv2.INTER_LINEAR))
        flows.append(v)
    return frames, commands, np.array(flows)


def _record(directory, frames, commands, flows):
    with Recorder(directory, n_tendons=4, meta={"alpha": 0.9, "source": "synthetic"}) as rec:
        for k, frame in enumerate(frames):
            target = (250.0, 100.0) if k % 2 else (None, None)
            row = {
                "t_s": k / 30.0,
                "cmd_x_px": commands[k][0],
                "cmd_y_px": commands[k][1],
                **{f"q{i}_mm": 0.01 * k for i in range(4)},
                "flow_x_px": flows[k][0],
                "flow_y_px": flows[k][1],
                "flow_valid": k > 0,
                "target_x_px": target[0],
                "target_y_px": target[1],
                "distance_px": None if k % 2 == 0 else math.hypot(250 - 199.5, 100 - 189.5),
                "theta_hat_deg": math.degrees(-0.01 * k),
            }
            rec.write_row(frame, row)


def test_recording_round_trip(tmp_path):
    frames, commands, flows = _synthetic_run()
    _record(tmp_path / "rec", frames[:5], commands, flows)
    rec = load_recording(tmp_path / "rec")
    assert len(rec) == 5 and rec.meta["frames"] == 5 and rec.meta["frame_shape"] == [380, 400]
    assert rec.meta["alpha"] == 0.9
    np.testing.assert_allclose(rec.t_s, np.arange(5) / 30.0, atol=1e-6)  # whole microseconds
    # the trial CSV keeps 6 significant digits
    np.testing.assert_allclose(rec.command_px, commands[:5], rtol=1e-5)
    np.testing.assert_allclose(rec.q_setpoint_mm[:, 2], 0.01 * np.arange(5), atol=1e-9)
    np.testing.assert_allclose(rec.theta_hat_rad, -0.01 * np.arange(5), rtol=1e-5)
    assert np.isnan(rec.target_px[0]).all() and rec.target_px[1].tolist() == [250.0, 100.0]
    for got, want in zip(rec.frames(), frames[:5], strict=True):
        np.testing.assert_array_equal(got, want)  # PNG is lossless
    with (tmp_path / "rec" / "samples.csv").open() as fh:
        row = list(csv.DictReader(fh))[1]
    # distance to the image centre ((400 - 1) / 2, (380 - 1) / 2)
    assert float(row["distance_px"]) == pytest.approx(
        math.hypot(250 - 199.5, 100 - 189.5), rel=1e-5
    )


def test_recorder_refuses_non_empty_folder(tmp_path):
    (tmp_path / "x.txt").write_text("keep me")
    with pytest.raises(InputError, match=r"^record: folder .* is not empty"):
        Recorder(tmp_path, n_tendons=4)


def test_load_recording_errors_name_file_and_field(tmp_path):
    with pytest.raises(InputError, match="recording folder not found"):
        load_recording(tmp_path / "missing")
    frames, commands, flows = _synthetic_run()
    _record(tmp_path / "rec", frames[:2], commands, flows)
    meta_path = tmp_path / "rec" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "format": "other"}))
    with pytest.raises(InputError, match=r"meta.json: field 'format'"):
        load_recording(tmp_path / "rec")
    meta_path.write_text(json.dumps(meta))
    samples = tmp_path / "rec" / "samples.csv"
    text = samples.read_text().splitlines()
    cells = text[2].split(",")
    cells[text[0].split(",").index("cmd_x_px")] = "abc"
    samples.write_text("\n".join([*text[:2], ",".join(cells)]) + "\n")
    with pytest.raises(InputError, match=r"samples.csv: line 3: field 'cmd_x_px': not a number"):
        load_recording(tmp_path / "rec")


def test_replay_iir_follows_closed_form_on_recomputed_flow(tmp_path):
    frames, commands, flows = _synthetic_run()
    _record(tmp_path / "rec", frames, commands, flows)
    rec = load_recording(tmp_path / "rec")
    estimators = estimators_for_replay("iir", [0.9, 0.5])
    result = replay_recording(rec, estimators)
    assert not result.flow_valid[0] and result.flow_valid[1:].all()
    # The tracker recovers the known translations from the pixels.
    np.testing.assert_allclose(result.flow_px[1:], flows[1:], atol=0.1)
    for label, alpha in (("iir_alpha0.9", 0.9), ("iir_alpha0.5", 0.5)):
        assert result.accepted[label][1:].all()
        m = np.arange(K_FRAMES)  # accepted measurements after frame k
        expected = -PSI_RAD * (1.0 - alpha**m)
        np.testing.assert_allclose(result.theta_hat_rad[label], expected, atol=math.radians(1.5))
    csv_path, png_path = write_replay(result, tmp_path / "out")
    assert png_path.stat().st_size > 1000
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == K_FRAMES
    last = float(rows[-1]["theta_hat_deg_iir_alpha0.5"])
    assert last == pytest.approx(-40.0, abs=1.5)
    assert float(rows[-1]["recorded_theta_hat_deg"]) == pytest.approx(math.degrees(-0.29), rel=1e-4)


def test_replay_estimator_choice_and_alpha_checks():
    assert list(estimators_for_replay("iir", [], meta={"alpha": 0.75})) == ["iir_alpha0.75"]
    assert list(estimators_for_replay("kalman", [])) == ["kalman"]
    with pytest.raises(InputError, match=r"^alphas: only the 'iir' estimator"):
        estimators_for_replay("kalman", [0.9])
    with pytest.raises(InputError, match=r"^alphas: 1.5 not in \[0, 1\]"):
        estimators_for_replay("iir", [1.5])


def test_write_step_records_the_loop_step(tmp_path):
    from continuum_servo.adaptation import make_estimator
    from continuum_servo.camera import PinholeCamera
    from continuum_servo.control import ControllerConfig, ServoController
    from continuum_servo.jacobians import ConstantJacobian
    from continuum_servo.loop import ServoLoop, TargetFix

    class FixedTarget:  # the photograph has no marker: a fixed target pixel
        def locate(self, frame, t_s):
            return TargetFix(np.array([10.0, 20.0]))

        def reset(self):
            pass

    jac = ConstantJacobian(np.array([[200.0, 0.0, -200.0, 0.0], [0.0, 200.0, 0.0, -200.0]]))
    ctrl = ServoController(
        ControllerConfig(), jac, make_estimator("iir"), camera=PinholeCamera(400, 380)
    )
    loop = ServoLoop(ctrl, FixedTarget())
    frames, _, _ = _synthetic_run()
    q = np.zeros(4)
    with Recorder(tmp_path / "r", n_tendons=4) as rec:
        steps = []
        for k, delivery in enumerate([frames[0], None, frames[1]]):
            step = loop.step(0.5 + k / 30, None if delivery is None else (k / 30, delivery), q)
            q = step.q_setpoint_mm
            rec.write_step(step)
            steps.append(step)
    with (tmp_path / "r" / "samples.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["reason"] for r in rows] == ["invalid_motion", "no_frame", "moving"]
    assert (rows[0]["held"], rows[0]["flow_valid"], rows[0]["theta_meas_deg"]) == ("1", "0", "")
    assert float(rows[2]["cmd_x_px"]) == pytest.approx(steps[2].command_px[0], rel=1e-5)
    assert float(rows[2]["q3_mm"]) == pytest.approx(steps[2].q_setpoint_mm[3], rel=1e-5)
    assert float(rows[0]["distance_px"]) == pytest.approx(math.hypot(189.5, 169.5), rel=1e-5)
    assert int(rows[1]["t_us"]) == 533333
    # The period without a frame keeps its row, with a black frame.
    black = cv2.imread(str(tmp_path / "r" / rows[1]["frame"]), cv2.IMREAD_UNCHANGED)
    assert black.shape == (380, 400) and not black.any()
