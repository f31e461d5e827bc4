"""``export``: ROS 2 bags read back by an independent reader (``mcap`` + its ROS 2 decoder)
and Rerun files read back by Rerun's own reader, message by message against the source."""

import csv
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from ruamel.yaml import YAML
from skimage import data as skdata

from continuum_servo.cli import main
from continuum_servo.recording import Recorder, load_recording

K = 12
START_NS = 1_765_774_800_123_456_000  # 2025-12-15T05:00:00.123456Z


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return info.value.code, out, err


def _source():
    """Per-frame signals of a synthetic run: a real photograph, known values throughout."""
    rng = np.random.default_rng(3)
    photo = skdata.camera()[100:290, 100:300]  # 200 x 190 px
    frames = [np.roll(photo, (k, 2 * k), axis=(0, 1)) for k in range(K)]
    return {
        "t_s": np.arange(K) / 30.0,
        "frames": frames,
        "command_px": rng.normal(0, 3, (K, 2)),
        "q_setpoint_mm": rng.normal(0, 0.5, (K, 4)),
        "q_motor_mm": rng.normal(0, 0.5, (K, 4)),  # measured: not the set-points
        "flow_px": np.vstack([np.full((1, 2), np.nan), rng.normal(0, 2, (K - 1, 2))]),
        "target_px": rng.uniform(0, 190, (K, 2)),
        "seen": np.arange(K) % 3 != 0,
        "theta_hat_rad": np.linspace(0.0, -0.7, K),
        "theta_meas_rad": np.where(np.arange(K) % 2 == 1, -0.8, np.nan),
    }


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    src = _source()
    root = tmp_path_factory.mktemp("rec") / "rec"
    with Recorder(root, n_tendons=4, meta={"source": "synthetic"}) as rec:
        for k in range(K):
            meas = src["theta_meas_rad"][k]
            seen, (tx, ty) = bool(src["seen"][k]), src["target_px"][k]
            h, w = src["frames"][k].shape[:2]
            rec.write_row(
                src["frames"][k],
                {
                    "t_s": src["t_s"][k],
                    "cmd_x_px": src["command_px"][k][0],
                    "cmd_y_px": src["command_px"][k][1],
                    **{f"q{i}_mm": v for i, v in enumerate(src["q_setpoint_mm"][k])},
                    **{f"q{i}_motor_mm": v for i, v in enumerate(src["q_motor_mm"][k])},
                    "flow_x_px": None if k == 0 else src["flow_px"][k][0],
                    "flow_y_px": None if k == 0 else src["flow_px"][k][1],
                    "flow_valid": k > 0,
                    "target_x_px": tx if seen else None,
                    "target_y_px": ty if seen else None,
                    "distance_px": math.hypot(tx - (w - 1) / 2, ty - (h - 1) / 2) if seen else None,
                    "theta_hat_deg": math.degrees(src["theta_hat_rad"][k]),
                    "theta_meas_deg": None if np.isnan(meas) else math.degrees(meas),
                    "held": False,
                    "reason": "",
                },
            )
    meta = json.loads((root / "meta.json").read_text())
    meta["start_unix_ns"] = START_NS  # a known wall clock, to check the stamps exactly
    (root / "meta.json").write_text(json.dumps(meta))
    return root, src


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """``run --record`` in simulation: a trial folder and a recording of the same trial."""
    base = tmp_path_factory.mktemp("sim")
    argv = ["run", "--env", "one-bend", "--seconds", "0.5", "--out", base / "res"]
    argv += ["--no-progress", "--no-figures"]
    code = _run_main([*argv, "--record", base / "rec", "--rerun-save", base / "live.rrd"])
    assert code == 0
    return base


def _run_main(argv):
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    return info.value.code


def _read_mcap(path):
    """Every message as (topic, schema, log_time, decoded), by the mcap package."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [
            (ch.topic, schema.name, msg.log_time, dec)
            for schema, ch, msg, dec in reader.iter_decoded_messages()
        ]


def _stamp_ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _angle(q):
    assert q.x == 0.0 and q.y == 0.0
    return 2.0 * math.atan2(q.z, q.w)


def _recording_stamps(src, start_ns):
    """A recording's frame times: ``start + t_us`` (whole microseconds), ns."""
    return start_ns + np.round(src["t_s"] * 1e6).astype(np.int64) * 1000


def _check_against_source(messages, src, stamps):
    """Each message equals the source signal of its frame, found by its stamp.

    Returns the messages per topic and what the source says they should be.
    """
    frame_of = {int(s): k for k, s in enumerate(stamps)}
    seen = Counter()
    for topic, _, log_time, msg in messages:
        assert _stamp_ns(msg.header) == log_time
        k = frame_of[log_time]
        seen[topic] += 1
        if topic == "/endoscope/image/compressed":
            assert msg.format == "jpeg" and msg.header.frame_id == "endoscope"
            img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
            assert img.shape == src["frames"][k].shape
            assert np.abs(img.astype(float) - src["frames"][k]).mean() < 3.0  # JPEG q 90
        elif topic == "/servo/target":
            assert src["seen"][k] and msg.point.z == 0.0
            np.testing.assert_allclose([msg.point.x, msg.point.y], src["target_px"][k], rtol=1e-5)
        elif topic in ("/servo/flow", "/servo/command"):
            want = src["flow_px" if topic == "/servo/flow" else "command_px"][k]
            v = msg.vector
            np.testing.assert_allclose([v.x, v.y, v.z], [*want, 0.0], rtol=1e-5, atol=1e-9)
        elif topic in ("/servo/theta_hat", "/servo/theta_meas"):
            want = src[topic.split("/")[-1] + "_rad"][k]
            assert _angle(msg.quaternion) == pytest.approx(want, rel=1e-5, abs=1e-9)
        elif topic in ("/tendons/setpoint", "/tendons/position"):
            want = src["q_setpoint_mm" if topic.endswith("setpoint") else "q_motor_mm"][k]
            assert msg.name == ["tendon0", "tendon1", "tendon2", "tendon3"]
            np.testing.assert_allclose(msg.position, want * 1e-3, rtol=1e-5, atol=1e-12)  # m
        else:
            raise AssertionError(f"unexpected topic {topic}")

    def rows(name):
        return int(np.isfinite(src[name].reshape(len(stamps), -1)).all(axis=1).sum())

    want = {
        "/endoscope/image/compressed": len(src.get("frames", [])),
        "/servo/target": int(src["seen"].sum()),
        "/servo/flow": rows("flow_px"),
        "/servo/command": len(stamps),
        "/servo/theta_hat": rows("theta_hat_rad"),
        "/servo/theta_meas": rows("theta_meas_rad"),
        "/tendons/setpoint": len(stamps),
        "/tendons/position": rows("q_motor_mm"),
    }
    return seen, {topic: n for topic, n in want.items() if n}


def test_rosbag2_of_a_recording_reads_back_message_by_message(recording, tmp_path, capsys):
    root, src = recording
    bag = tmp_path / "bag"
    code, out, err = _cli(["export", root, "--format", "rosbag2", "--out", bag], capsys)
    assert code == 0, err
    assert sorted(p.name for p in bag.iterdir()) == ["bag.mcap", "metadata.yaml"]
    stamps = _recording_stamps(src, START_NS)
    seen, want = _check_against_source(_read_mcap(bag / "bag.mcap"), src, stamps)
    assert want["/servo/flow"] == K - 1 and want["/servo/target"] < K  # gaps exercised
    assert seen == want
    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == "mcap"
    assert info["starting_time"]["nanoseconds_since_epoch"] == START_NS
    assert info["message_count"] == sum(want.values())
    types = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["type"]
        for t in info["topics_with_message_count"]
    }
    assert types["/tendons/position"] == "sensor_msgs/msg/JointState"
    assert types["/servo/theta_hat"] == "geometry_msgs/msg/QuaternionStamped"
    assert f"wrote {bag}" in out


def test_mcap_file_holds_the_bags_messages(recording, tmp_path, capsys):
    root, _ = recording
    assert _cli(["export", root, "--format", "rosbag2", "--out", tmp_path / "b"], capsys)[0] == 0
    assert _cli(["export", root, "--format", "mcap", "--out", tmp_path / "r.mcap"], capsys)[0] == 0
    one, bag = _read_mcap(tmp_path / "r.mcap"), _read_mcap(tmp_path / "b" / "b.mcap")
    assert [(t, s, lt) for t, s, lt, _ in one] == [(t, s, lt) for t, s, lt, _ in bag]
    assert [repr(m) for *_, m in one] == [repr(m) for *_, m in bag]


def test_trial_folder_bag_has_no_image_and_the_simulated_motors(sim_run, tmp_path, capsys):
    res = sim_run / "res"
    code, _, err = _cli(["export", res, "--format", "mcap", "--out", tmp_path / "t.mcap"], capsys)
    assert code == 0, err
    messages = _read_mcap(tmp_path / "t.mcap")
    (csv_path,) = (res / "trials").glob("*.csv")
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 15
    start = (res / "study.json").stat().st_mtime_ns  # the folder's time

    def col(name):
        return np.array([float(r[name]) if r[name] else np.nan for r in rows])

    def pair(prefix):
        return np.stack([col(f"{prefix}_x_px"), col(f"{prefix}_y_px")], axis=1)

    src = {
        "t_s": col("t_s"),
        "target_px": pair("target"),
        "seen": np.isfinite(col("target_x_px")),
        "flow_px": np.where(col("flow_valid")[:, None] == 1, pair("flow"), np.nan),
        "command_px": pair("cmd"),
        "theta_hat_rad": np.radians(col("theta_hat_deg")),
        "theta_meas_rad": np.radians(col("theta_meas_deg")),
        "q_setpoint_mm": np.stack([col(f"q{i}_mm") for i in range(4)], axis=1),
        "q_motor_mm": np.stack([col(f"q{i}_motor_mm") for i in range(4)], axis=1),
    }
    stamps = start + np.round(src["t_s"] * 1e9).astype(np.int64)
    seen, want = _check_against_source(messages, src, stamps)  # every message, no image
    assert seen == want and "/endoscope/image/compressed" not in seen
    assert want["/tendons/position"] == 15 and 0 < want["/servo/flow"] < 15
    position = [m for t, _, _, m in messages if t == "/tendons/position"]
    setpoint = [m for t, _, _, m in messages if t == "/tendons/setpoint"]
    for row, pos, sp in zip(rows, position, setpoint, strict=True):
        assert _stamp_ns(pos.header) == start + round(float(row["t_s"]) * 1e9)
        motors = [float(row[f"q{i}_motor_mm"]) * 1e-3 for i in range(4)]
        np.testing.assert_allclose(pos.position, motors, rtol=1e-5, atol=1e-12)
        np.testing.assert_allclose(sp.position, [float(row[f"q{i}_mm"]) * 1e-3 for i in range(4)])
    # measured, not copied: the motors lag the set-points while the robot moves
    pos = np.array([m.position for m in position])
    assert np.abs(pos - np.array([m.position for m in setpoint])).max() > 1e-6


def test_recording_of_a_simulated_run_has_its_motors_and_start_time(sim_run, tmp_path, capsys):
    rec, res = sim_run / "rec", sim_run / "res"
    meta = json.loads((rec / "meta.json").read_text())
    assert abs(meta["start_unix_ns"] * 1e-9 - meta["created_unix_s"]) < 60.0
    code, _, err = _cli(["export", rec, "--format", "mcap", "--out", tmp_path / "r.mcap"], capsys)
    assert code == 0, err
    messages = _read_mcap(tmp_path / "r.mcap")
    position = [m for t, _, _, m in messages if t == "/tendons/position"]
    images = [m for t, _, _, m in messages if t == "/endoscope/image/compressed"]
    (csv_path,) = (res / "trials").glob("*.csv")
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(images) == len(position) == len(rows)
    for row, pos in zip(rows, position, strict=True):  # the recording's motors are the trial's
        motors = [float(row[f"q{i}_motor_mm"]) * 1e-3 for i in range(4)]
        np.testing.assert_allclose(pos.position, motors, rtol=1e-5, atol=1e-12)
        assert (
            _stamp_ns(pos.header) == meta["start_unix_ns"] + round(float(row["t_s"]) * 1e6) * 1000
        )


def test_older_recording_takes_start_time_or_its_creation_time(recording, tmp_path, capsys):
    root, src = recording
    old = tmp_path / "old"
    old.mkdir()
    for name in ("samples.csv", "meta.json"):
        (old / name).write_bytes((root / name).read_bytes())
    (old / "frames").symlink_to(root / "frames")
    meta = json.loads((old / "meta.json").read_text())
    del meta["start_unix_ns"]  # recorded before the start time was
    (old / "meta.json").write_text(json.dumps(meta))
    given = "2026-01-02T03:04:05.5+01:00"
    argv = ["export", old, "--format", "mcap", "--out", tmp_path / "a.mcap", "--start-time", given]
    assert _cli(argv, capsys)[0] == 0
    start = round(datetime.fromisoformat(given).timestamp() * 1e9)
    seen, want = _check_against_source(
        _read_mcap(tmp_path / "a.mcap"), src, _recording_stamps(src, start)
    )
    assert seen == want
    assert _cli(["export", old, "--format", "mcap", "--out", tmp_path / "b.mcap"], capsys)[0] == 0
    first = _read_mcap(tmp_path / "b.mcap")[0][2]
    assert first == round(meta["created_unix_s"] * 1e9)
    assert datetime.fromtimestamp(first * 1e-9, UTC).year >= 2025


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["{empty}", "--format", "mcap", "--out", "{tmp}/x.mcap"], "not a recording"),
        (["{rec}", "--format", "rosbag3", "--out", "{tmp}/x"], "--format: expected one of"),
        (["{rec}", "--format", "mcap", "--out", "{tmp}/x.bag"], "--out: "),
        (["{rec}", "--format", "mcap", "--out", "{tmp}/keep.mcap"], "exists (nothing overwritten)"),
        (["{rec}", "--format", "rerun", "--out", "{tmp}/no/x.rrd"], "does not exist"),
        (
            ["{rec}", "--format", "mcap", "--out", "{tmp}/x.mcap", "--start-time", "soon"],
            "--start-time",
        ),
        (["{res}", "--format", "mcap", "--out", "{tmp}/x.mcap", "--trial", "nope"], "--trial"),
        (["{rec}", "--format", "mcap", "--out", "{tmp}/x.mcap", "--trial", "a"], "is a recording"),
    ],
)
def test_bad_input_exits_2_with_one_line_and_overwrites_nothing(
    recording, sim_run, tmp_path, capsys, argv, needle
):
    (tmp_path / "empty").mkdir()
    keep = tmp_path / "keep.mcap"
    keep.write_bytes(b"user data")
    names = {
        "empty": tmp_path / "empty",
        "tmp": tmp_path,
        "rec": recording[0],
        "res": sim_run / "res",
    }
    code, _, err = _cli(["export", *(a.format(**names) for a in argv)], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err
    assert keep.read_bytes() == b"user data"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "keep.mcap"]


def _rrd_rows(path):
    """Rows per entity (non-static) and the scalar values per entity, by Rerun's reader."""
    from rerun.chunk import RrdReader  # here: Rerun takes ~0.5 s to import in every collection

    rows, values = Counter(), {}
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.is_static:
            continue
        rows[chunk.entity_path] += chunk.num_rows
        batch = chunk.to_record_batch()
        assert chunk.timeline_names == ["log_time", "time"] or "time" in chunk.timeline_names
        if "Scalars:scalars" in batch.schema.names:
            got = [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
            values.setdefault(chunk.entity_path, []).extend(got)
    return rows, values


def test_rerun_export_of_a_recording(recording, tmp_path, capsys):
    root, src = recording
    out = tmp_path / "r.rrd"
    assert _cli(["export", root, "--format", "rerun", "--out", out], capsys)[0] == 0
    rows, values = _rrd_rows(out)
    n_seen, n_meas = int(src["seen"].sum()), int(np.isfinite(src["theta_meas_rad"]).sum())
    assert rows["/camera/image"] == K and rows["/camera/image/target"] == n_seen
    assert rows["/camera/image/flow"] == K - 1 and rows["/camera/image/command"] == K
    assert rows["/plots/theta_meas_deg"] == n_meas and rows["/plots/distance_px"] == n_seen
    assert "/plots/true_correction_deg" not in rows  # not a simulation
    for i in range(4):
        assert rows[f"/tendons/setpoint/q{i}"] == rows[f"/tendons/position/q{i}"] == K
        np.testing.assert_allclose(
            values[f"/tendons/position/q{i}"], src["q_motor_mm"][:, i], rtol=1e-5
        )
    np.testing.assert_allclose(
        values["/plots/theta_hat_deg"], np.degrees(src["theta_hat_rad"]), rtol=1e-5, atol=1e-9
    )


def test_run_rerun_save_logs_every_frame_live(sim_run):
    rows, values = _rrd_rows(sim_run / "live.rrd")
    frames = 15
    assert rows["/camera/image"] == rows["/plots/theta_hat_deg"] == frames
    assert rows["/camera/image/points"] == frames - 1  # tracks: live only, none on frame 0
    assert rows["/plots/true_correction_deg"] == frames
    assert rows["/tendons/setpoint/q0"] == rows["/tendons/position/q3"] == frames
    with (next((sim_run / "res" / "trials").glob("*.csv"))).open() as fh:
        trial = list(csv.DictReader(fh))
    np.testing.assert_allclose(
        values["/plots/theta_hat_deg"],
        [float(r["theta_hat_deg"]) for r in trial],
        rtol=1e-5,
        atol=1e-9,
    )


@pytest.fixture
def fake_robot():
    """A fake-robot process on loopback (simulated motors behind the wire protocol)."""
    argv = ["fake-robot", "--listen", "127.0.0.1:0", "--env", "no-bend", "--seconds", "60"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "continuum_servo.cli", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        event = json.loads(proc.stdout.readline())
        assert event["event"] == "listening" and event["address"].startswith("udp://127.0.0.1:")
        yield event["address"]
    finally:
        proc.kill()
        proc.wait(timeout=5)


def test_servo_records_the_robots_motors_and_saves_the_view(fake_robot, tmp_path, capsys):
    rec_dir, rrd = tmp_path / "rec", tmp_path / "servo.rrd"
    argv = ["servo", "--camera", "robot", "--robot", fake_robot, "--seconds", "2"]
    code, _, err = _cli([*argv, "--record", rec_dir, "--rerun-save", rrd], capsys)
    assert code == 0, err
    rec = load_recording(rec_dir)
    assert len(rec) > 10 and np.isfinite(rec.q_motor_mm).all()
    # The STATE's motor positions: they trail the set-points, within the robot's limit.
    assert np.abs(rec.q_motor_mm - rec.q_setpoint_mm).max() > 1e-6
    assert np.abs(rec.q_motor_mm).max() <= 1.0 + 1e-9
    rows, values = _rrd_rows(rrd)
    assert rows["/camera/image"] == rows["/camera/image/command"] == len(rec)
    assert 0 < rows["/camera/image/points"] <= len(rec)  # the tracked features, live
    for i in range(4):
        np.testing.assert_allclose(
            values[f"/tendons/position/q{i}"], rec.q_motor_mm[:, i], rtol=1e-5, atol=1e-9
        )
        np.testing.assert_allclose(
            values[f"/tendons/setpoint/q{i}"], rec.q_setpoint_mm[:, i], rtol=1e-5, atol=1e-9
        )
    # replay --rerun-save: the recording and each replayed estimate on the same timeline
    out = tmp_path / "replay.rrd"
    code, _, err = _cli(["replay", rec_dir, "--alpha", "0.5", "--rerun-save", out], capsys)
    assert code == 0, err
    rows, values = _rrd_rows(out)
    assert rows["/camera/image"] == rows["/plots/replay_theta_hat_deg/iir_alpha0.5"] == len(rec)
    with (rec_dir / "replay" / "replay.csv").open() as fh:
        replayed = [float(r["theta_hat_deg_iir_alpha0.5"]) for r in csv.DictReader(fh)]
    np.testing.assert_allclose(
        values["/plots/replay_theta_hat_deg/iir_alpha0.5"], replayed, rtol=1e-5, atol=1e-6
    )


def test_rerun_save_refuses_an_existing_file_before_running(tmp_path, capsys):
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"user data")
    argv = ["run", "--env", "no-bend", "--seconds", "0.2", "--out", tmp_path / "res"]
    code, _, err = _cli([*argv, "--rerun-save", keep, "--no-progress"], capsys)
    assert code == 2 and "--rerun-save" in err and len(err.strip().splitlines()) == 1
    assert keep.read_bytes() == b"user data" and not (tmp_path / "res").exists()


@pytest.fixture(scope="module")
def image_folder(tmp_path_factory):
    """Twelve rendered frames of the simulator as a folder source (no robot needed)."""
    from continuum_servo.sim import SimulatedCatheter, load_environment

    sim = SimulatedCatheter(load_environment("no-bend"), seed=3)
    folder = tmp_path_factory.mktemp("frames")
    frame = sim.reset(seed=3)
    for k in range(12):
        assert cv2.imwrite(str(folder / f"{k:03d}.png"), frame)
        frame = sim.step(np.full(4, 0.02 * k))
    return folder


def test_teleop_rerun_save_on_a_terminal(image_folder, tmp_path):
    rrd = tmp_path / "teleop.rrd"
    primary, secondary = os.openpty()  # teleop reads arrow keys from a terminal
    try:
        argv = ["teleop", "--camera", image_folder, "--dry-run", "--rerun-save", rrd]
        proc = subprocess.run(
            [sys.executable, "-m", "continuum_servo.cli", *map(str, argv)],
            stdin=secondary,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        os.close(secondary)
        os.close(primary)
    assert proc.returncode == 0, proc.stderr
    rows, _ = _rrd_rows(rrd)
    assert rows["/camera/image"] == rows["/plots/theta_hat_deg"] == 12  # the folder's frames
    assert rows["/tendons/setpoint/q0"] == 12


@pytest.fixture
def viewer_port(monkeypatch):
    """A free loopback port as the viewer's, so that parallel test runs never meet."""
    from continuum_servo.export import rerun_view

    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    monkeypatch.setattr(rerun_view, "VIEWER_PORT", port)
    return port


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_servo_rerun_streams_to_a_viewer_on_loopback(image_folder, viewer_port, tmp_path, capsys):
    """``--rerun`` connects to the viewer already listening on loopback (here Rerun's own
    headless server, saving what it receives)."""
    import rerun_cli

    viewer = Path(rerun_cli.__file__).parent / "rerun"  # the binary itself, no wrapper
    received = tmp_path / "received.rrd"
    argv = [viewer, "--bind", "127.0.0.1", "--port", viewer_port, "--save", received]
    server = subprocess.Popen(
        [str(a) for a in argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        deadline = time.monotonic() + 20
        while socket.socket().connect_ex(("127.0.0.1", viewer_port)) != 0:
            assert time.monotonic() < deadline and server.poll() is None, "no rerun server"
            time.sleep(0.1)
        argv = ["servo", "--camera", image_folder, "--dry-run", "--rerun"]
        code, _, err = _cli(argv, capsys)
        assert code == 0, err
        # The server writes what it received in its own time: wait for the 12 frames.
        deadline, rows = time.monotonic() + 30, Counter()
        while rows["/camera/image"] < 12 and time.monotonic() < deadline:
            time.sleep(0.2)
            if received.is_file():
                rows, _ = _rrd_rows(received)  # no footer yet: read up to its last message
    finally:
        server.terminate()
        server.wait(timeout=10)
    assert rows["/camera/image"] == rows["/camera/image/command"] == 12


def test_rerun_without_a_viewer_exits_2_before_the_run(viewer_port, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)  # the viewer cannot open a window
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    argv = ["run", "--env", "no-bend", "--seconds", "0.2", "--out", tmp_path / "res", "--rerun"]
    code, _, err = _cli(argv, capsys)
    assert code == 2
    assert err.strip().splitlines() == [
        f"error: --rerun: no Rerun viewer on 127.0.0.1:{viewer_port} and none could be "
        "started (no display?); use --rerun-save FILE.rrd"
    ]
    assert not (tmp_path / "res").exists()


def test_a_viewer_that_listens_then_dies_is_no_viewer(viewer_port, tmp_path, capsys, monkeypatch):
    """A viewer that opens its port and exits a moment later (its window failed) is refused
    before the run, not found missing after ``--out`` was made."""
    from continuum_servo.export import rerun_view

    script = tmp_path / "viewer.py"
    script.write_text(
        "import socket, sys, time\n"
        "port = int(sys.argv[sys.argv.index('--port') + 1])\n"
        "s = socket.socket(); s.bind(('127.0.0.1', port)); s.listen()\n"
        "time.sleep(0.3)\n"
    )
    script.chmod(0o755)
    wrapper = tmp_path / "viewer"
    wrapper.write_text(f'#!/bin/sh\nexec {sys.executable} {script} "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setattr(rerun_view, "_viewer_executable", lambda: str(wrapper))
    monkeypatch.setenv("DISPLAY", ":99")  # a display is claimed, the window still fails
    argv = ["run", "--env", "no-bend", "--seconds", "0.2", "--out", tmp_path / "res", "--rerun"]
    code, _, err = _cli(argv, capsys)
    assert code == 2
    assert err.strip().startswith(f"error: --rerun: no Rerun viewer on 127.0.0.1:{viewer_port}")
    assert not (tmp_path / "res").exists()
