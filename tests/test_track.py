"""The track task: a scene that moves as tissue does, the metric, and the loop following it.

The motion spec parses (bad values: one line naming ``--motion``, exit 2 at the CLI);
the simulator's true target follows the sine in closed form, and the rendered marker
with it; the rms metric matches synthetic paths with known rms; and one short closed
loop runs end to end through ``run --task track``.
"""

import csv
import json
import math

import numpy as np
import pytest

from continuum_servo.cli import main
from continuum_servo.errors import InputError
from continuum_servo.sim import Environment, FrictionConfig, SimulatedCatheter
from continuum_servo.tasks import SineMotion, parse_motion, tracking_error_rms
from continuum_servo.vision.markers import ArucoMarkerDetector

CENTRE = np.array([199.5, 189.5])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("sine:40:0.25:0", SineMotion(40.0, 0.25, 0.0)),
        ("sine:40:0.25", SineMotion(40.0, 0.25, 0.0)),
        ("sine:12.5:1.2:-30", SineMotion(12.5, 1.2, -30.0)),
        ("sine:0:15", SineMotion(0.0, 15.0, 0.0)),
    ],
)
def test_motion_spec_parses(text, expected):
    assert parse_motion(text) == expected


@pytest.mark.parametrize(
    "text",
    ["", "sine", "sine:40", "cosine:40:0.25", "sine:40:0.25:0:1", "sine:a:0.25", "sine:-1:0.25",
     "sine:40:0", "sine:40:16", "sine:nan:0.25", "sine:40:0.25:inf"],
)  # fmt: skip
def test_bad_motion_specs_name_the_field(text):
    with pytest.raises(InputError, match=r"^motion: ") as info:
        parse_motion(text)
    assert "\n" not in str(info.value) and info.value.field == "motion"


def test_bad_motion_exits_2_with_one_line_at_the_cli(capsys, tmp_path):
    argv = ["run", "--env", "no-bend", "--task", "track", "--motion", "sine:40:-2"]
    with pytest.raises(SystemExit) as info:
        main([*argv, "--out", str(tmp_path / "out"), "--no-progress"])
    err = capsys.readouterr().err
    assert info.value.code == 2
    assert err.startswith("error: --motion: ") and err.count("\n") == 1
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def _ideal():
    return Environment(
        name="ideal",
        roll_deg=0.0,
        roll_drift_deg_per_s=0.0,
        friction=FrictionConfig(mu=0.0, backlash_mm=0.0, hysteresis_mm=0.0),
        robot={"hunting_mm": 0.0},
    )


def test_true_target_follows_the_sine_at_rest_and_the_rendered_marker_with_it():
    env = _ideal()
    motion = SineMotion(40.0, 0.5, 30.0)
    rest = SimulatedCatheter(env, seed=2).target_px()
    sim = SimulatedCatheter(env, seed=2, motion=motion.offset_px)
    detector = ArucoMarkerDetector(marker_id=env.scene.marker_id)
    frame = sim.reset(seed=2)
    d = math.radians(30.0)
    for k in range(31):  # half a period: the whole swing, both extremes' neighbourhoods
        if k:
            frame = sim.step(np.zeros(sim.section.n_tendons))
        t = k / env.camera.fps
        assert sim.t_s == pytest.approx(t)
        want = rest + 40.0 * math.sin(2 * math.pi * 0.5 * t) * np.array([math.cos(d), math.sin(d)])
        np.testing.assert_allclose(sim.target_px(), want, atol=0.5)
        if k % 5 == 0:  # the image moves with it: the detector finds the marker there
            np.testing.assert_allclose(detector.detect(frame), want, atol=1.0)


def test_tracking_error_of_synthetic_paths():
    t = np.arange(300) / 30.0  # 10 s
    offset = np.zeros((300, 2))
    offset[t < 5.0] = [500.0, 0.0]  # the first 5 s never count
    # constant (3, 4) px off the centre: rms 5
    assert tracking_error_rms(t, CENTRE + offset + [3.0, 4.0], CENTRE) == pytest.approx(5.0)
    # a sine of amplitude A over whole periods (1 Hz, 5 s): rms A / sqrt(2)
    sine = np.stack([12.0 * np.sin(2 * np.pi * t), np.zeros_like(t)], 1)
    assert tracking_error_rms(t, CENTRE + offset + sine, CENTRE) == pytest.approx(12 / 2**0.5)
    # frames out of view (NaN) do not count; a short trial has no frame that does
    gone = CENTRE + offset + [3.0, 4.0]
    gone[200:210] = np.nan
    assert tracking_error_rms(t, gone, CENTRE) == pytest.approx(5.0)
    assert tracking_error_rms(t[:150], gone[:150], CENTRE) is None


def test_track_closed_loop_through_run(tmp_path, capsys):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as info:
        main(
            ["run", "--env", "no-bend", "--seconds", "8", "--task", "track",
             "--motion", "sine:20:0.1:90", "--out", str(out), "--no-progress"]
        )  # fmt: skip
    assert info.value.code == 0, capsys.readouterr().err
    (record,) = json.loads((out / "summary.json").read_text())["trials"]
    assert record["task"] == "track" and record["id"].endswith("_track_s0")
    with (out / record["csv"]).open() as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([float(r["t_s"]) for r in rows])
    xy = np.array([[float(r["true_target_x_px"]), float(r["true_target_y_px"])] for r in rows])
    rms = record["tracking_error_rms_px"]
    assert rms == pytest.approx(tracking_error_rms(t, xy, CENTRE), abs=0.01)  # CSV rounding
    # the loop follows: well below the 14.1 px rms (A / sqrt 2) of a tip that held still
    # on the target's mean position, and within the 10 px that make a track trial converge
    assert rms < 10.0 and record["converged"] and record["outcome"] == "converged"
    assert (out / "fig_tracking_error.png").stat().st_size > 5000


def test_gym_track_task_moves_the_scene():
    from continuum_servo.gym import ContinuumServoEnv

    gym_env = ContinuumServoEnv(env="no-bend", task="track", action="image")
    _, info = gym_env.reset(seed=0)
    rest = np.asarray(info["true_target_px"], dtype=np.float64)
    for _ in range(30):  # 1 s without a command: the scene's motion alone, 40 sin(pi / 2)
        _, _, _, _, info = gym_env.step(np.zeros(2, dtype=np.float32))
    moved = np.asarray(info["true_target_px"], dtype=np.float64) - rest
    np.testing.assert_allclose(
        moved, [40.0 * math.sin(2 * math.pi * 0.25 * info["t_s"]), 0.0], atol=2.0
    )
