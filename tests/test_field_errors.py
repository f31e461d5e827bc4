"""Library errors name a field; the CLI prints the option that sets it (one line, exit 2).

Each case calls the library (the error names the field, ``"<field>: ..."``) and then the
command line (the same error, printed with the option, exactly as users read it).
"""

import pickle

import pytest

from continuum_servo.cli import _user_message, main
from continuum_servo.errors import InputError


def _cli_error(argv, capsys):
    """The one stderr line of ``continuum-servo ARGV``, which must exit 2."""
    with pytest.raises(SystemExit) as exit_:
        main([str(a) for a in argv])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    return err.strip()


def _library_error(call, field):
    """The InputError of ``call()``, checked to name ``field`` and no option."""
    with pytest.raises(InputError) as err:
        call()
    assert err.value.field == field
    assert str(err.value) == f"{field}: {err.value.detail}"
    assert "--" not in str(err.value).partition(":")[0]
    return err.value


def test_an_input_error_keeps_its_field_through_pickling():
    # Worker processes send errors back pickled: the CLI must still find the field.
    back = pickle.loads(pickle.dumps(InputError("bad", field="address")))
    assert (back.field, back.detail, str(back)) == ("address", "bad", "address: bad")
    assert _user_message(back) == "--address: bad"


def test_fake_robot(capsys):
    from continuum_servo.hardware.fake_robot import serve_fake_robot

    def serve(**kw):
        return lambda: serve_fake_robot("127.0.0.1:0", emit=lambda event: None, **kw)

    _library_error(serve(seconds=0.0), "seconds")
    _library_error(serve(heartbeat_timeout_s=-1.0), "heartbeat_timeout_s")
    argv = ["fake-robot", "--listen", "127.0.0.1:0"]
    assert _cli_error([*argv, "--seconds", "0"], capsys) == "error: --seconds: must be > 0, got 0.0"
    assert (
        _cli_error([*argv, "--heartbeat-timeout", "-1"], capsys)
        == "error: --heartbeat-timeout: must be > 0 s, got -1.0"
    )


def test_dynamixel_sim(capsys):
    from continuum_servo.hardware.dynamixel_sim import serve_dynamixel_sim
    from continuum_servo.hardware.rig import load_rig

    def serve():
        serve_dynamixel_sim(
            ids=(1, 2, 3, 4), mm_per_rev=6.0, rig=load_rig(None), seconds=-2.0, emit=print
        )

    _library_error(serve, "seconds")
    assert (
        _cli_error(["dynamixel-sim", "--seconds", "-2"], capsys)
        == "error: --seconds: must be > 0, got -2.0"
    )


def test_executor(tmp_path, capsys):
    from continuum_servo.experiments.executor import check_ray_address, make_executor

    _library_error(lambda: make_executor("spark"), "engine")
    _library_error(lambda: make_executor("local", address="auto"), "address")
    _library_error(lambda: check_ray_address("http://127.0.0.1:1"), "address")
    argv = ["sweep", "--env", "no-bend", "--param", "roll_deg=0", "--out", tmp_path / "o"]
    assert (
        _cli_error([*argv, "--engine", "spark"], capsys)
        == "error: --engine: expected one of local, ray, got 'spark'"
    )
    assert (
        _cli_error([*argv, "--engine", "ray", "--address", "http://127.0.0.1:1"], capsys)
        == "error: --address: expected 'auto' or ray://HOST:PORT, got 'http://127.0.0.1:1'"
    )
    assert not (tmp_path / "o").exists()


def test_sweep(tmp_path, capsys):
    from continuum_servo.experiments.sweep import design_from_options, load_design

    (tmp_path / "empty").mkdir()
    _library_error(lambda: load_design(tmp_path / "empty"), "resume")
    tasks = _library_error(lambda: design_from_options({"tasks": ("dance",)}), "tasks")
    assert (
        _cli_error(["sweep", "--resume", "--out", tmp_path / "empty"], capsys)
        == f"error: --resume: {tmp_path / 'empty'} holds no sweep.json (not a sweep folder)"
    )
    argv = ["sweep", "--env", "no-bend", "--param", "roll_deg=0", "--task", "dance"]
    assert _cli_error([*argv, "--out", tmp_path / "o"], capsys) == f"error: --task: {tasks.detail}"


def test_replay():
    from continuum_servo.replay import estimators_for_replay

    other = _library_error(lambda: estimators_for_replay("kalman", [0.5]), "alphas")
    assert _user_message(other) == "--alpha: only the 'iir' estimator has alpha, not 'kalman'"
    outside = _library_error(lambda: estimators_for_replay("iir", [1.5]), "alphas")
    assert _user_message(outside) == "--alpha: 1.5 not in [0, 1]"
    both = _library_error(
        lambda: estimators_for_replay("iir", [], params={"alpha": 1}), "estimator_param"
    )
    assert _user_message(both) == "--estimator-param: give alpha with --alpha"


def test_export(tmp_path, capsys):
    from continuum_servo.export import export_run
    from continuum_servo.export.rerun_view import RerunOptions
    from continuum_servo.export.source import parse_start_time

    _library_error(lambda: export_run(tmp_path, "rosbag3", tmp_path / "x"), "format")
    _library_error(lambda: export_run(tmp_path, "mcap", tmp_path / "x.bag"), "out")
    _library_error(lambda: parse_start_time("soon"), "start_time")
    keep = tmp_path / "keep.rrd"
    keep.write_bytes(b"user data")
    _library_error(lambda: RerunOptions(save=keep), "rerun_save")
    argv = ["export", tmp_path, "--out", tmp_path / "x.mcap"]
    assert (
        _cli_error([*argv, "--format", "rosbag3"], capsys)
        == "error: --format: expected one of rosbag2, mcap, rerun, got 'rosbag3'"
    )
    assert (
        _cli_error(["export", tmp_path, "--format", "mcap", "--out", keep], capsys)
        == f"error: --out: '{keep}' must end in .mcap"
    )
    run = ["run", "--env", "no-bend", "--seconds", "0.2", "--no-progress", "--rerun-save", keep]
    assert (
        _cli_error([*run, "--out", tmp_path / "res"], capsys)
        == f"error: --rerun-save: '{keep}' exists (nothing overwritten)"
    )
    assert keep.read_bytes() == b"user data" and not (tmp_path / "res").exists()


def test_fault_spec(tmp_path, capsys):
    from continuum_servo.sim import Environment, environment_with_faults, faults_from_spec

    _library_error(lambda: faults_from_spec("dorp=0.1"), "faults")
    _library_error(lambda: faults_from_spec(" "), "faults")
    slack = faults_from_spec("slack=5@1")
    missing = _library_error(lambda: environment_with_faults(Environment(), slack), "faults")
    run = ["run", "--env", "no-bend", "--seconds", "0.2", "--no-progress", "--out", tmp_path / "o"]
    assert (
        _cli_error([*run, "--faults", "dorp=0.1"], capsys)
        == "error: --faults: field 'dorp': unknown key"
    )
    cli = _cli_error([*run, "--faults", "slack=5@1"], capsys)
    assert cli == f"error: --faults: {missing.detail}" and "tendon 5 does not exist" in cli
    assert not (tmp_path / "o").exists()


def test_transport_and_keys(tmp_path, capsys, monkeypatch):
    import socket

    from continuum_servo.hardware.keys import load_key, write_new_key
    from continuum_servo.hardware.transport import parse_endpoint

    def no_socket(*args, **kwargs):
        raise AssertionError("a socket was opened")

    monkeypatch.setattr(socket, "socket", no_socket)  # every refusal comes before one

    remote = _library_error(lambda: parse_endpoint("192.168.1.20:9870", field="listen"), "listen")
    _library_error(lambda: parse_endpoint("nope"), "robot")
    missing = _library_error(lambda: load_key(tmp_path / "none.key"), "key")
    key = write_new_key(tmp_path / "robot.key")
    exists = _library_error(lambda: write_new_key(key), "out")
    # Each refused before a socket opens or a file is written.
    assert _cli_error(["fake-robot", "--listen", "192.168.1.20:9870"], capsys) == (
        "error: --listen: host '192.168.1.20' is not loopback; "
        "pass --allow-remote to use a remote robot"
    )
    assert remote.detail.startswith("host '192.168.1.20' is not loopback")
    argv = ["fake-robot", "--listen", "127.0.0.1:0", "--key", tmp_path / "none.key"]
    assert _cli_error(argv, capsys) == f"error: --key: {missing.detail}"
    assert _cli_error(["keygen", "--out", key], capsys) == f"error: --out: {exists.detail}"
    assert (
        _cli_error(["servo", "--camera", "robot", "--robot", "nope"], capsys)
        == "error: --robot: 'nope': expected HOST:PORT (e.g. 127.0.0.1:9870)"
    )


def test_dynamixel(tmp_path, capsys):
    import cv2
    import numpy as np

    from continuum_servo.hardware.dynamixel import open_dynamixel_link, parse_dynamixel_url

    _library_error(lambda: parse_dynamixel_url("dynamixel:///dev/x?mm_per_rev=6"), "robot")
    url = f"dynamixel://{tmp_path / 'ttyUSB9'}?ids=1,1&mm_per_rev=6"
    repeated = _library_error(lambda: parse_dynamixel_url(url), "robot")
    limits = {"n_tendons": 4, "q_limit_mm": 1.0, "rate_limit_mm_s": 4.0}
    missing = url.replace("1,1", "1,2,3,4")
    absent = _library_error(lambda: open_dynamixel_link(missing, None, **limits), "robot")
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    argv = ["servo", "--camera", tmp_path / "frames", "--seconds", "1", "--robot"]
    assert _cli_error([*argv, url], capsys) == f"error: --robot: {repeated.detail}"
    assert repeated.detail == f"'{url}': field 'ids' repeats an id: '1,1'"
    assert _cli_error([*argv, missing], capsys) == f"error: --robot: {absent.detail}"


def test_recording_and_estimate_file(tmp_path, capsys):
    from continuum_servo.estimate_file import build_estimator, parse_estimator_params
    from continuum_servo.recording import Recorder

    full = tmp_path / "full"
    full.mkdir()
    (full / "mine.txt").write_text("user data")
    taken = _library_error(lambda: Recorder(full, n_tendons=4), "record")
    twice = _library_error(lambda: parse_estimator_params(["a=1", "a=2"]), "estimator_param")
    magic = _library_error(lambda: build_estimator("magic", {}), "estimator")
    assert magic.detail.startswith("'magic' is not one of ")
    bad = _library_error(lambda: build_estimator("vector", {"travel_px": -1}), "estimator_param")
    run = ["run", "--env", "no-bend", "--seconds", "0.2", "--no-progress", "--out", tmp_path / "o"]
    assert _cli_error([*run, "--record", full], capsys) == f"error: --record: {taken.detail}"
    assert (full / "mine.txt").read_text() == "user data"
    params = ["--estimator-param", "a=1", "--estimator-param", "a=2"]
    assert _cli_error([*run, *params], capsys) == f"error: --estimator-param: {twice.detail}"
    # (the list of names is the library's own; only its first words are pinned here)
    cli = _cli_error([*run, "--estimator", "magic"], capsys)
    assert cli.startswith("error: --estimator: 'magic' is not one of ")
    vector = ["--estimator", "vector", "--estimator-param", "travel_px=-1"]
    assert _cli_error([*run, *vector], capsys) == f"error: --estimator-param: {bad.detail}"


def test_environment(tmp_path, capsys):
    from continuum_servo.sim import Environment

    plant = _library_error(lambda: Environment().with_plant("bogus"), "plant")
    texture = _library_error(lambda: Environment().with_texture(tmp_path / "no.png"), "texture")
    argv = ["fake-robot", "--listen", "127.0.0.1:0", "--plant", "bogus"]
    assert _cli_error(argv, capsys) == f"error: --plant: {plant.detail}"
    argv = [
        "snapshot",
        "--env",
        "no-bend",
        "--texture",
        tmp_path / "no.png",
        "--out",
        tmp_path / "s.png",
    ]
    assert _cli_error(argv, capsys) == f"error: --texture: {texture.detail}"
    assert not (tmp_path / "s.png").exists()
