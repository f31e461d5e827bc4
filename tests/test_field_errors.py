"""Library errors name a field; the CLI prints the option that sets it (one line, exit 2).

Each case calls the library (the error names the field, ``"<field>: ..."`` or ``"<field>
<value>: ..."``, and mentions fields, never options) and then the command line (the same
error, printed with the options, exactly as users read it). A scan of the library's source
keeps option names out of its messages.
"""

import ast
import pickle
import re
from pathlib import Path

import pytest

import continuum_servo
from continuum_servo.cli import _user_message, main
from continuum_servo.errors import InputError, mention

_OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")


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
    value = err.value.value
    assert str(err.value) == f"{field}{'' if value is None else f' {value}'}: {err.value.detail}"
    assert not _OPTION.search(str(err.value)), str(err.value)
    return err.value


def test_an_input_error_keeps_its_field_through_pickling():
    # Worker processes send errors back pickled: the CLI must still find the field.
    back = pickle.loads(pickle.dumps(InputError("bad", field="address")))
    assert (back.field, back.detail, str(back)) == ("address", "bad", "address: bad")
    assert _user_message(back) == "--address: bad"
    said = InputError(f"use {mention('first_seed')} 3", field="video", value="a b.gif")
    back = pickle.loads(pickle.dumps(said))
    assert (back.field, back.value, back.detail) == ("video", "a b.gif", "use first_seed 3")
    assert str(back) == "video a b.gif: use first_seed 3"
    assert _user_message(back) == "--video a b.gif: use --seed 3"  # the CLI's option map
    with pytest.raises(TypeError):
        InputError("bad", value="x")  # a value without its field


# Option-looking text in the library that is not one of its messages, each with why.
_NOT_MESSAGES = {
    ("export/rerun_view.py", "--bind"): "the Rerun viewer's own command line",
    ("export/rerun_view.py", "--port"): "the Rerun viewer's own command line",
    # A logging record: the logging module prints it as it is, the CLI does not see it.
    ("export/rerun_view.py", "--rerun"): "a warning logged while closing a live view",
    # Report documents written for the person who ran the command, telling them the next.
    ("experiments/summary.py", "--resume"): "summary.md's line on the trials not run",
    ("experiments/sweep_report.py", "--resume"): "the sweep report's line on missing rows",
}


def _option_strings(path: Path) -> list[tuple[int, str]]:
    """(line, option) of every string constant in ``path`` that is not a docstring."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    docs = {
        id(node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
    }
    return [
        (node.lineno, option)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs
        for option in _OPTION.findall(node.value)
    ]


def test_no_library_message_names_a_cli_option():
    # Below the CLI and the application layer, messages name fields (errors.mention and
    # InputError's field/value); only cli.py and app.py spell options.
    root = Path(continuum_servo.__file__).parent
    found, allowed = [], set()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel in ("cli.py", "app.py"):
            continue
        for line, option in _option_strings(path):
            if (rel, option) in _NOT_MESSAGES:
                allowed.add((rel, option))
            else:
                found.append(f"{rel}:{line}: {option}")
    assert found == []
    assert allowed == set(_NOT_MESSAGES)  # no stale exemption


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


def test_fields_with_the_value_given(tmp_path, capsys):
    # "<field> <value>: ..." in the library, "--option value: ..." at the CLI.
    import cv2
    import numpy as np

    from continuum_servo.estimate_file import load_estimate
    from continuum_servo.experiments.sweep import environment_for, parse_param
    from continuum_servo.experiments.trial import TrialConfig
    from continuum_servo.experiments.video import OverlayVideoWriter
    from continuum_servo.sim import faults_from_spec

    gif, none, bad = tmp_path / "v.gif", tmp_path / "none.json", tmp_path / "bad.toml"
    bad.write_text("drop = 0.1\nfrezze = 0.2\n")
    dot = tmp_path / "dot.toml"
    dot.write_text('[scene]\nmarker = "dot"\n')
    video = _library_error(lambda: OverlayVideoWriter(gif, 30, (8, 8)), "video")
    estimate = _library_error(lambda: load_estimate(none, "iir"), "load_estimate")
    faults = _library_error(lambda: faults_from_spec(str(bad)), "faults")
    task = _library_error(lambda: TrialConfig(env=str(dot), task="sequence").environment(), "task")
    grid = _library_error(lambda: parse_param("mu=a:b"), "params")
    mu = _library_error(lambda: environment_for("no-bend", {"mu": 5.0}), "params")
    assert [e.value for e in (video, estimate, faults, task, grid, mu)] == [
        str(gif),
        str(none),
        str(bad),
        "sequence",
        "mu=a:b",
        "mu",
    ]
    run = ["run", "--env", "no-bend", "--seconds", "0.2", "--no-progress", "--out", tmp_path / "o"]
    assert _cli_error([*run, "--video", gif], capsys) == (
        f"error: --video {gif}: expected a .mp4 or .avi file name"
    )
    assert _cli_error([*run, "--faults", bad], capsys) == (
        f"error: --faults {bad}: field 'frezze': unknown key"
    )
    run[2] = dot
    assert _cli_error([*run, "--task", "sequence"], capsys) == (
        "error: --task sequence: needs ArUco markers, not 'dot'"
    )
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    servo = ["servo", "--camera", tmp_path / "frames", "--seconds", "1", "--load-estimate", none]
    assert _cli_error(servo, capsys) == f"error: --load-estimate {none}: file not found"
    sweep = ["sweep", "--env", "no-bend", "--out", tmp_path / "s", "--param"]
    assert _cli_error([*sweep, "mu=a:b"], capsys) == "error: --param mu=a:b: 'a' is not a number"
    assert _cli_error([*sweep, "mu=5"], capsys) == f"error: --param mu: {mu.detail}"
    assert mu.detail.startswith("field 'friction.mu': ")


def test_fields_mentioned_in_a_message(tmp_path, capsys, monkeypatch):
    # A field inside the sentence is its name in the library, its option at the CLI.
    import socket

    from continuum_servo.experiments.executor import make_executor
    from continuum_servo.export import export_run
    from continuum_servo.hardware.link import open_channel
    from continuum_servo.hardware.transport import parse_endpoint

    # Every call below, the remote endpoint's parse and refusal included, opens no socket.
    monkeypatch.setattr(socket, "socket", lambda *a, **k: pytest.fail("a socket was opened"))
    two = tmp_path / "two"
    (two / "trials").mkdir(parents=True)
    (two / "study.json").write_text("{}")
    for name in ("a", "b"):
        (two / "trials" / f"{name}.csv").write_text("t_s\n")
    with pytest.raises(InputError) as trials:
        export_run(two, "mcap", tmp_path / "x.mcap")
    assert str(trials.value) == f"{two}: 2 trials, pick one with trial (a, b)"
    address = _library_error(lambda: make_executor("local", address="auto"), "address")
    assert address.detail == "applies to engine ray only"
    remote = parse_endpoint("192.168.1.20:9870", allow_remote=True)
    with pytest.raises(InputError) as key:
        open_channel(remote, server=True)
    assert str(key.value).endswith(
        "needs a key (key FILE on both ends; make one with 'continuum-servo keygen out FILE')"
    )
    assert _cli_error(
        ["export", two, "--format", "mcap", "--out", tmp_path / "x.mcap"], capsys
    ) == (f"error: {two}: 2 trials, pick one with --trial (a, b)")
    argv = ["sweep", "--env", "no-bend", "--param", "roll_deg=0"]
    assert _cli_error([*argv, "--address", "auto", "--out", tmp_path / "s"], capsys) == (
        "error: --address: applies to --engine ray only"
    )
    assert _cli_error(
        ["fake-robot", "--listen", "192.168.1.20:9870", "--allow-remote"], capsys
    ) == (
        "error: key: the link to udp://192.168.1.20:9870 leaves this machine and needs a key "
        "(--key FILE on both ends; make one with 'continuum-servo keygen --out FILE')"
    )
    held = tmp_path / "held"
    held.mkdir()
    (held / "sweep.json").write_text("{}")
    assert _cli_error([*argv, "--out", held], capsys) == (
        f"error: --out: {held} already holds a sweep (add --resume to continue it)"
    )
    (held / "sweep.json").write_text('{"fingerprint": "another"}')
    assert _cli_error([*argv, "--resume", "--out", held], capsys) == (
        f"error: --resume: {held} holds a sweep of another design (use its design or a new --out)"
    )
