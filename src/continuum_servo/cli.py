"""The ``continuum-servo`` command: a thin layer over library calls.

Every user error is printed as one line on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import typer

try:  # recent typer vendors click under typer._click; older versions use click itself.
    from typer._click.exceptions import ClickException as _ClickException
except ImportError:  # pragma: no cover - depends on the installed typer
    from click.exceptions import ClickException as _ClickException

from continuum_servo import __version__
from continuum_servo.adaptation import ALL_ESTIMATOR_NAMES, DEFAULT_ALPHA
from continuum_servo.errors import InputError
from continuum_servo.experiments.specs import EXTRA_ESTIMATORS, STUDY_ESTIMATORS
from continuum_servo.export import EXPORT_FORMATS
from continuum_servo.hardware.protocol import FrameEncoding

if TYPE_CHECKING:
    from continuum_servo.export.rerun_view import RerunOptions

app = typer.Typer(
    name="continuum-servo",
    help="Model-free visual control of continuum robots via orientation adaptation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def fail(message: str) -> typer.Exit:
    """Print a one-line error on stderr and return the exit (status 2) to raise."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=2)


# Options shared by run, servo, replay and teleop (docs/integrations.md).
_RERUN_OPTION = typer.Option(
    False, "--rerun", help="Show the run in Rerun (spawn a viewer or connect to the open one)."
)
_RERUN_SAVE_OPTION = typer.Option(None, "--rerun-save", help="Save the Rerun view to FILE.rrd.")


def _rerun(live: bool, save: Path | None) -> RerunOptions | None:
    """The Rerun options asked for (None for none); a bad --rerun-save exits 2 at once."""
    from continuum_servo.export.rerun_view import rerun_options

    return rerun_options(live, save)


def _listed(names: Sequence[str]) -> str:
    """``a, b or c``: a library's own choices, for a help text."""
    return ", ".join(names[:-1]) + f" or {names[-1]}" if len(names) > 1 else "".join(names)


def _choose(option: str, value: str, names: Sequence[str]) -> str:
    """``value`` if it is one of the library's ``names``, else the CLI's one-line error."""
    if value not in names:
        raise fail(f"{option}: '{value}' is not one of {', '.join(names)}")
    return value


_ENCODINGS = tuple(e.name.lower() for e in FrameEncoding)
_EXTRA_HELP = f"Add variants beside the paper's IIR: {', '.join(EXTRA_ESTIMATORS)} (repeatable)."


@app.callback()
def _root() -> None:
    """Model-free visual control of continuum robots via orientation adaptation."""


@app.command()
def version() -> None:
    """Print the installed version."""
    typer.echo(__version__)


@app.command()
def envs(
    env: list[str] | None = typer.Option(  # noqa: B008
        None, "--env", help="Also list this environment file (repeatable)."
    ),
) -> None:
    """List the simulator's environments with their effective parameters."""
    from continuum_servo.sim import PRESETS, load_environment

    for environment in [*PRESETS.values(), *(load_environment(e) for e in env or [])]:
        bends = ", ".join(f"{b.angle_deg:g} deg / R {b.radius_mm:g} mm" for b in environment.bends)
        typer.echo(f"{environment.name}: {environment.description or '(no description)'}")
        typer.echo(f"  bends: {bends or 'none'}")
        for key, value in environment.effects.summary().items():
            typer.echo(f"  {key + ':':<12s}{value}")


_PLANT_OPTION = typer.Option(
    None, "--plant", help="Simulator plant: effects (default) or physics (docs/physics.md)."
)


@app.command()
def snapshot(
    env: str = typer.Option(..., "--env", help="Preset name or environment TOML file."),
    out: Path = typer.Option(..., "--out", help="PNG file to write."),  # noqa: B008
    seed: int = typer.Option(0, "--seed", help="Seed of the scene and the noise."),
    texture: Path | None = typer.Option(  # noqa: B008
        None, "--texture", help="Image file to use as the fixture texture."
    ),
    plant: str | None = _PLANT_OPTION,
) -> None:
    """Write the simulated camera view at rest, as the controller sees it."""
    import cv2

    from continuum_servo.sim import SimulatedCatheter, load_environment

    if out.suffix.lower() != ".png":
        raise InputError(f"--out: '{out}' must end in .png")
    if not out.parent.is_dir():
        raise InputError(f"--out: directory '{out.parent}' does not exist")
    environment = load_environment(env).with_plant(plant)
    if texture is not None:
        environment = environment.with_texture(texture)
    frame = SimulatedCatheter(environment, seed=seed).reset(seed=seed)
    if not cv2.imwrite(str(out), frame):
        raise InputError(f"--out: cannot write '{out}'")
    typer.echo(f"wrote {out} ({frame.shape[1]} x {frame.shape[0]} px, env {environment.name})")


def _emit_json(event: dict) -> None:
    """Print one event as a JSON line and flush it (a supervising process reads it live)."""
    import json

    typer.echo(json.dumps(event, allow_nan=False))


_TARGET_OPTION = typer.Option(
    "marker", "--target", help="marker, patch:X,Y[,SIZE] or patch:auto (docs/vision.md)."
)
_KEY_OPTION = typer.Option(
    None, "--key", help="Pre-shared key file (authenticated link; needed off loopback)."
)


@app.command("fake-robot")
def fake_robot(
    listen: str = typer.Option(
        "127.0.0.1:9870", "--listen", help="HOST:PORT (port 0: a free one) or serial://DEVICE."
    ),
    env: str = typer.Option("no-bend", "--env", help="Simulator preset or environment TOML file."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated scene and noise."),
    state_only: bool = typer.Option(False, "--state-only", help="Stream STATE only, no frames."),
    encoding: str = typer.Option(
        "raw", "--encoding", help=f"Frame encoding: {_listed(_ENCODINGS)}."
    ),
    seconds: float | None = typer.Option(None, "--seconds", help="Stop after this long."),
    heartbeat_timeout: float = typer.Option(
        0.3, "--heartbeat-timeout", help="Hold after this long without a heartbeat, s."
    ),
    allow_remote: bool = typer.Option(
        False, "--allow-remote", help="Allow listening on a non-loopback address."
    ),
    lockstep: bool = typer.Option(
        False, "--lockstep", help="One frame per set-point, stamped with simulated time."
    ),
    key: Path | None = _KEY_OPTION,
    plant: str | None = _PLANT_OPTION,
) -> None:
    """Simulate the catheter behind the robot protocol (docs/hardware.md); JSON events on stdout."""
    from continuum_servo.hardware.fake_robot import serve_fake_robot

    if encoding not in _ENCODINGS:
        raise InputError(f"--encoding: expected one of {', '.join(_ENCODINGS)}, got {encoding!r}")
    serve_fake_robot(
        listen,
        env=env,
        seed=seed,
        send_frames=not state_only,
        encoding=FrameEncoding[encoding.upper()],
        seconds=seconds,
        heartbeat_timeout_s=heartbeat_timeout,
        allow_remote=allow_remote,
        lockstep=lockstep,
        key_file=None if key is None else str(key),
        emit=_emit_json,
        plant=plant,
    )


@app.command("dynamixel-sim")
def dynamixel_sim(
    ids: str = typer.Option("1,2,3,4", "--ids", help="Servo ids on the bus, comma separated."),
    mm_per_rev: float = typer.Option(6.0, "--mm-per-rev", help="Tendon travel per turn, mm."),
    rig: Path | None = typer.Option(  # noqa: B008
        None, "--rig", help="Rig TOML file: its [dynamixel] table maps motors to tendons."
    ),
    env: str = typer.Option("no-bend", "--env", help="Simulator preset or environment TOML file."),
    seed: int = typer.Option(0, "--seed", help="Seed of the scene, noise, power-on positions."),
    seconds: float | None = typer.Option(None, "--seconds", help="Stop after this long."),
    servo: bool = typer.Option(
        False, "--servo", help="Also run the visual servo here, on the catheter's camera."
    ),
    alpha: float = typer.Option(DEFAULT_ALPHA, "--alpha", help="IIR alpha of the servo (--servo)."),
) -> None:
    """Simulated Dynamixel servos on a pty, the catheter behind them; JSON events on stdout."""
    from continuum_servo.hardware.dynamixel import parse_ids
    from continuum_servo.hardware.dynamixel_sim import serve_dynamixel_sim
    from continuum_servo.hardware.rig import load_rig

    if not mm_per_rev > 0:
        raise InputError(f"--mm-per-rev: must be > 0, got {mm_per_rev}")
    serve_dynamixel_sim(
        ids=parse_ids(ids, "--ids"),
        mm_per_rev=mm_per_rev,
        rig=load_rig(None if rig is None else str(rig)),
        env=env,
        seed=seed,
        seconds=seconds,
        servo_alpha=alpha if servo else None,
        emit=_emit_json,
    )


@app.command()
def keygen(
    out: Path = typer.Option(..., "--out", help="Key file to create (never overwritten)."),  # noqa: B008
) -> None:
    """Write a new random key for an authenticated robot link (mode 0600; docs/hardware.md)."""
    from continuum_servo.hardware.keys import write_new_key

    path = write_new_key(out)
    typer.echo(f"wrote {path} (readable by its owner only); use it with --key on both ends")


# Estimator options shared by run, reproduce, servo, replay and teleop.
_ESTIMATOR_HELP = f"{_listed(ALL_ESTIMATOR_NAMES)} (docs/method.md)."
_ESTIMATOR_PARAM_OPTION = typer.Option(
    None,
    "--estimator-param",
    help="Estimator parameter key=value (repeatable; dotted keys nest: dither.period_frames=20).",
)
_SAVE_ESTIMATE_OPTION = typer.Option(
    None, "--save-estimate", help="Write the learned estimate to this JSON file on exit."
)
_LOAD_ESTIMATE_OPTION = typer.Option(
    None, "--load-estimate", help="Start from an estimate saved with --save-estimate."
)


def _estimator_for_session(
    name: str, alpha: float | None, items: list[str] | None, load: Path | None
) -> tuple[object, dict]:
    """The servo's or teleop's estimator and its meta, validated (InputError: exit 2)."""
    from continuum_servo.adaptation import DEFAULT_ALPHA
    from continuum_servo.estimate_file import build_estimator, load_estimate, parse_estimator_params

    if alpha is not None and name != "iir":
        raise InputError(f"--alpha: only the 'iir' estimator has alpha, not {name!r}")
    params = parse_estimator_params(items or [])
    if "alpha" in params:
        raise InputError("--estimator-param: give alpha with --alpha")
    if name == "iir":
        params["alpha"] = DEFAULT_ALPHA if alpha is None else alpha
        _estimator("iir", {"alpha": params["alpha"]})  # a bad alpha names --alpha
    initial = None if load is None else load_estimate(load, name)
    estimator = build_estimator(name, params, initial=initial)
    return estimator, {"estimator": name, **params}


@app.command()
def servo(
    camera: str = typer.Option(
        ..., "--camera", help="Camera index, stream URL, video file, image folder, or 'robot'."
    ),
    robot: str | None = typer.Option(
        None,
        "--robot",
        help="Robot URL: udp://127.0.0.1:9870, serial:///dev/ttyUSB0?baud=N, or "
        "dynamixel:///dev/ttyUSB0?ids=1,2,3,4&baud=N&mm_per_rev=X.",
    ),
    alpha: float | None = typer.Option(None, "--alpha", help="IIR alpha (estimator iir)."),
    estimator: str = typer.Option("iir", "--estimator", help=_ESTIMATOR_HELP),
    estimator_param: list[str] | None = _ESTIMATOR_PARAM_OPTION,
    save_estimate: Path | None = _SAVE_ESTIMATE_OPTION,
    load_estimate: Path | None = _LOAD_ESTIMATE_OPTION,
    rig: Path | None = typer.Option(  # noqa: B008
        None, "--rig", help="TOML file with the rig's nominal model (docs/hardware.md)."
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Compute and log, send no set-points."),
    record: Path | None = typer.Option(  # noqa: B008
        None, "--record", help="Record frames, commands and timestamps to this folder."
    ),
    seconds: float | None = typer.Option(None, "--seconds", help="Stop after this long."),
    allow_remote: bool = typer.Option(
        False, "--allow-remote", help="Allow a non-loopback robot address."
    ),
    verbose: bool = typer.Option(False, "--verbose", help="Print every step as a JSON line."),
    max_age: float = typer.Option(
        0.5, "--max-age", help="Reject robot packets older than this, s (0: robot clock unsynced)."
    ),
    key: Path | None = _KEY_OPTION,
    rerun: bool = _RERUN_OPTION,
    rerun_save: Path | None = _RERUN_SAVE_OPTION,
    target: str = _TARGET_OPTION,
) -> None:
    """Run the visual servo on real frames against a robot link; JSON events on stdout."""
    from continuum_servo.app import servo_session
    from continuum_servo.estimate_file import save_estimate as write_estimate
    from continuum_servo.hardware.rig import load_rig

    est, meta = _estimator_for_session(estimator, alpha, estimator_param, load_estimate)
    if not max_age >= 0 or max_age == float("inf"):  # NaN fails every comparison
        raise InputError(f"--max-age: must be a finite number >= 0 s, got {max_age}")
    from continuum_servo.loop import make_target

    rig_config = load_rig(None if rig is None else str(rig))
    try:
        servo_session(
            camera=camera,
            robot=robot,
            rig=rig_config,
            target=make_target(target, rig_config.marker),
            meta={"target": target},
            estimator=est,
            estimator_meta=meta,
            dry_run=dry_run,
            seconds=seconds,
            record=None if record is None else str(record),
            allow_remote=allow_remote,
            max_age_s=None if max_age == 0 else max_age,
            key_file=None if key is None else str(key),
            verbose=verbose,
            rerun=_rerun(rerun, rerun_save),
            emit=_emit_json,
        )
    finally:  # also after Ctrl-C: what was learnt is kept
        if save_estimate is not None:
            write_estimate(est, estimator, save_estimate)


def _estimator(name: str, params: dict) -> object:
    """``make_estimator(name, **params)``; an error in a field names its option (--alpha)."""
    from continuum_servo.adaptation import make_estimator

    try:
        return make_estimator(name, **params)
    except InputError as exc:
        message = str(exc)
        for key in params:
            _, found, rest = message.partition(f"field '{key}': ")
            if found:
                raise InputError(f"--{key}: {rest}") from None
        raise


@app.command()
def replay(
    directory: Path = typer.Argument(..., help="A folder recorded with --record."),  # noqa: B008
    alpha: list[float] | None = typer.Option(  # noqa: B008
        None, "--alpha", help="IIR alpha to replay (repeatable, to compare)."
    ),
    estimator: str = typer.Option("iir", "--estimator", help=_ESTIMATOR_HELP),
    estimator_param: list[str] | None = _ESTIMATOR_PARAM_OPTION,
    out: Path | None = typer.Option(  # noqa: B008
        None, "--out", help="Output folder (default: DIRECTORY/replay)."
    ),
    rerun: bool = _RERUN_OPTION,
    rerun_save: Path | None = _RERUN_SAVE_OPTION,
) -> None:
    """Re-run the estimators offline on a recording: theta_hat over time (CSV and PNG)."""
    import math

    from continuum_servo.estimate_file import parse_estimator_params
    from continuum_servo.recording import load_recording
    from continuum_servo.replay import estimators_for_replay, replay_recording, write_replay

    view_options = _rerun(rerun, rerun_save)
    params = parse_estimator_params(estimator_param or [])
    recording = load_recording(directory)
    estimators = estimators_for_replay(estimator, alpha or [], meta=recording.meta, params=params)
    result = replay_recording(recording, estimators)
    csv_path, png_path = write_replay(result, directory / "replay" if out is None else out)
    if view_options is not None:
        from continuum_servo.export.rerun_view import show_replay

        show_replay(view_options, recording, result)
    typer.echo(f"replayed {len(recording)} frames from {directory}")
    for label, theta in result.theta_hat_rad.items():
        n_used = int(result.accepted[label].sum())
        typer.echo(
            f"  {label}: final theta_hat {math.degrees(theta[-1]):.2f} deg ({n_used} updates)"
        )
    typer.echo(f"wrote {csv_path} and {png_path}")


@app.command()
def teleop(
    measure: bool = typer.Option(
        False, "--measure", help="Measure pushed-vs-seen angles in simulation and print them."
    ),
    env: list[str] | None = typer.Option(  # noqa: B008
        None, "--env", help="With --measure: environments (repeatable; default: the presets)."
    ),
    camera: str | None = typer.Option(
        None, "--camera", help="Camera index, URL, video, folder, or 'robot'."
    ),
    robot: str | None = typer.Option(
        None, "--robot", help="Robot URL (udp://, serial:// or dynamixel://)."
    ),
    alpha: float = typer.Option(DEFAULT_ALPHA, "--alpha", help="IIR alpha of the correction."),
    estimator: str = typer.Option("iir", "--estimator", help=_ESTIMATOR_HELP),
    estimator_param: list[str] | None = _ESTIMATOR_PARAM_OPTION,
    save_estimate: Path | None = _SAVE_ESTIMATE_OPTION,
    load_estimate: Path | None = _LOAD_ESTIMATE_OPTION,
    speed: float = typer.Option(3.0, "--speed", help="Push per frame, px."),
    look: bool = typer.Option(False, "--look", help="Arrows turn the view (content moves back)."),
    rig: Path | None = typer.Option(None, "--rig", help="Rig TOML file."),  # noqa: B008
    dry_run: bool = typer.Option(False, "--dry-run", help="Compute and log, send no set-points."),
    record: Path | None = typer.Option(None, "--record", help="Record to this folder."),  # noqa: B008
    seconds: float | None = typer.Option(None, "--seconds", help="Stop after this long."),
    allow_remote: bool = typer.Option(False, "--allow-remote", help="Allow a remote robot."),
    key: Path | None = _KEY_OPTION,
    rerun: bool = _RERUN_OPTION,
    rerun_save: Path | None = _RERUN_SAVE_OPTION,
    target: str | None = typer.Option(
        None,
        "--target",
        help="Held while no arrow is: marker, patch:X,Y[,SIZE], patch:auto (key c: centre).",
    ),
) -> None:
    """Teleoperate in image directions (arrow keys), corrected by the estimator.

    Key c takes the patch at the image centre as the target: with no arrow held, the
    servo keeps that feature at the centre (an arrow releases it).
    """
    from continuum_servo.logs import markdown_table

    if measure:
        from continuum_servo.sim import PRESETS

        if seconds is not None and not seconds > 3.0:  # the first 3 s are left out
            raise InputError(f"--seconds: must be > 3 s with --measure, got {seconds}")
        _estimator("iir", {"alpha": alpha})  # a bad --alpha is named before the runs
        from continuum_servo.teleop import measure_teleop_table

        rows = measure_teleop_table(
            env or list(PRESETS), alpha=alpha, seconds=12.0 if seconds is None else seconds
        )
        columns = ["env", "estimator", "median_abs_deg", "p90_abs_deg", "mean_signed_deg"]
        columns += ["frames_used", "theta_hat_deg", "true_roll_deg"]
        typer.echo(markdown_table(rows, columns), nl=False)
        return
    from continuum_servo.app import teleop_session
    from continuum_servo.estimate_file import save_estimate as write_estimate
    from continuum_servo.hardware.rig import load_rig

    if camera is None:
        raise InputError("--camera: required (or --measure)")
    est, meta = _estimator_for_session(
        estimator, alpha if estimator == "iir" else None, estimator_param, load_estimate
    )
    try:
        teleop_session(
            camera=camera,
            robot=robot,
            rig=load_rig(None if rig is None else str(rig)),
            estimator=est,
            estimator_meta=meta,
            speed_px=speed,
            look=look,
            dry_run=dry_run,
            seconds=seconds,
            record=None if record is None else str(record),
            allow_remote=allow_remote,
            key_file=None if key is None else str(key),
            rerun=_rerun(rerun, rerun_save),
            target=target,
            emit=_emit_json,
        )
    finally:  # also after Ctrl-C: what was learnt is kept
        if save_estimate is not None:
            write_estimate(est, estimator, save_estimate)


@app.command()
def export(
    directory: Path = typer.Argument(  # noqa: B008
        ..., help="A recording (--record) or a trial folder (run/reproduce --out)."
    ),
    fmt: str = typer.Option(..., "--format", help=f"{_listed(EXPORT_FORMATS)}."),
    out: Path = typer.Option(  # noqa: B008
        ..., "--out", help="New bag folder, .mcap file or .rrd file (never overwritten)."
    ),
    trial: str | None = typer.Option(None, "--trial", help="Trial id, in a folder of several."),
    start_time: str | None = typer.Option(
        None, "--start-time", help="Wall clock of t = 0: ISO 8601 or Unix s (older recordings)."
    ),
) -> None:
    """Export a run for Foxglove / ROS 2 (rosbag2, mcap) or Rerun (docs/integrations.md)."""
    from continuum_servo.export import export_run

    counts = export_run(directory, fmt, out, trial=trial, start_time=start_time)
    typer.echo(f"wrote {out} ({sum(counts.values())} {'rows' if fmt == 'rerun' else 'messages'})")
    for name, count in counts.items():
        typer.echo(f"  {name}: {count}")


_OPTION_OF_FIELD = {
    "envs": "--env",
    "alphas": "--alpha",
    "estimators": "--estimator",
    "first_seed": "--seed",
    "seeds": "--seeds",
    "dwell_s": "--dwell",
    "params": "--param",
    "tasks": "--task",
    "heartbeat_timeout_s": "--heartbeat-timeout",
}


def _option_of(field: str) -> str:
    """The option that sets a library field (``first_seed`` -> ``--seed``)."""
    return _OPTION_OF_FIELD.get(field, "--" + field.replace("_", "-"))


def _user_message(exc: InputError) -> str:
    """An InputError as the user reads it: every library field named by its option."""
    return exc.render(_option_of)


def _from_options(model: type, data: dict) -> object:
    """Validate option values into ``model``; an error names the option, in one line."""
    from pydantic import ValidationError

    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = str(first["loc"][0]) if first.get("loc") else ""
        option = _OPTION_OF_FIELD.get(field, "--" + field.replace("_", "-"))
        message = str(first.get("msg", "invalid value")).removeprefix("Value error, ")
        raise fail(f"{option}: {message}") from None


def _default_out() -> Path:
    """A new folder under ./results/ named by the local time."""
    import time

    base = Path("results") / time.strftime("%Y%m%d-%H%M%S")
    out, i = base, 1
    while out.exists():
        out, i = Path(f"{base}-{i}"), i + 1
    return out


def _report_study(result: object, out: Path) -> None:
    """Print the summary table and the files written; set the exit status."""
    from continuum_servo.experiments.study import StudyResult

    assert isinstance(result, StudyResult)
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{len(result.records)} trial(s) in {out}")
    cols = {
        "env": "env",
        "estimator": "estimator",
        "alpha": "alpha",
        "seed": "seed",
        "outcome": "outcome",
        "time_to_converge_s": "t_conv (s)",
        "final_distance_px": "final (px)",
        "theta_hat_final_deg": "theta_hat (deg)",
        "true_correction_deg": "-roll (deg)",
    }
    for title in cols.values():
        table.add_column(title, no_wrap=True)
    for r in result.records:
        table.add_row(
            *(
                "-" if r.get(c) is None else f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c])
                for c in cols
            )
        )
    console = Console(width=max(110, Console().width))
    console.print(table)
    fps = result.frames / result.wall_s if result.wall_s > 0 else 0.0
    typer.echo(
        f"{result.frames} frames in {result.wall_s:.1f} s ({fps:.0f} frames/s); "
        f"wrote {out}/summary.json, summary.md, trials/*.csv"
        + "".join(f", {Path(f).name}" for f in result.figures)
    )
    for trial_id, err in result.errors.items():
        typer.echo(f"error: trial {trial_id}: {err}", err=True)
    if result.interrupted:
        typer.echo(
            f"interrupted: rows so far kept; resume with "
            f"'continuum-servo reproduce --resume {out}'",
            err=True,
        )
        raise typer.Exit(code=130)
    if result.errors:
        raise typer.Exit(code=1)


# Options shared by 'run' and 'reproduce' (one definition, the same help text).
_TEXTURE_OPTION = typer.Option(None, "--texture", help="Image file for the fixture's texture.")
_FAULTS_OPTION = typer.Option(
    None, "--faults", help="Fault injection: a TOML file or an inline spec (docs/faults.md)."
)
_OUT_OPTION = typer.Option(
    None, "--out", help="Results folder (default: a new folder under ./results/)."
)
_PROGRESS_OPTION = typer.Option(True, "--progress/--no-progress", help="Show a progress bar.")
_FIGURES_OPTION = typer.Option(
    True, "--figures/--no-figures", help="Draw the PNG figures (or only logs and tables)."
)
_TASK_OPTION = typer.Option(
    "target",
    "--task",
    help="target (the paper's), sequence (5 markers) or track (moving scene), docs/method.md.",
)
_MOTION_OPTION = typer.Option(
    "sine:40:0.25:0",
    "--motion",
    help="Scene motion of --task track: sine:AMPLITUDE_PX:FREQ_HZ[:DIRECTION_DEG].",
)
_DWELL_OPTION = typer.Option(10.0, "--dwell", help="Seconds on each target of a sequence.")

_ENGINE_OPTION = typer.Option("local", "--engine", help="Where trials run: local or ray.")
_ADDRESS_OPTION = typer.Option(
    None, "--address", help="With --engine ray: 'auto' or ray://HOST:PORT (default: a local Ray)."
)


@app.command()
def reproduce(
    out: Path | None = _OUT_OPTION,
    seeds: int = typer.Option(1, "--seeds", min=1, help="Repeat each trial with N seeds."),
    seed: int = typer.Option(0, "--seed", min=0, help="First seed."),
    estimator: list[str] | None = typer.Option(  # noqa: B008
        None,
        "--estimator",
        help=_EXTRA_HELP,
    ),
    estimator_param: list[str] | None = _ESTIMATOR_PARAM_OPTION,
    env: list[str] | None = typer.Option(  # noqa: B008
        None, "--env", help="Environments (default: no-bend, one-bend, two-bend)."
    ),
    alpha: list[float] | None = typer.Option(  # noqa: B008
        None, "--alpha", help="IIR alphas (default: 1, 0.95, 0.75, 0.5)."
    ),
    seconds: float = typer.Option(70.0, "--seconds", help="Length of each trial, s."),
    jobs: int | None = typer.Option(
        None, "--jobs", min=1, help="Parallel trial processes (default: all cores)."
    ),
    texture: Path | None = _TEXTURE_OPTION,
    faults: str | None = _FAULTS_OPTION,
    plant: str | None = _PLANT_OPTION,
    video: Path | None = typer.Option(  # noqa: B008
        None, "--video", help="Camera view with overlays, one FILE_<trial>.mp4 per trial."
    ),
    resume: Path | None = typer.Option(  # noqa: B008
        None, "--resume", help="Rerun only the missing or interrupted trials of this folder."
    ),
    progress: bool = _PROGRESS_OPTION,
    target: str = _TARGET_OPTION,
    task: str = _TASK_OPTION,
    dwell: float = _DWELL_OPTION,
    motion: str = _MOTION_OPTION,
    engine: str = _ENGINE_OPTION,
    address: str | None = _ADDRESS_OPTION,
    figures: bool = _FIGURES_OPTION,
) -> None:
    """Run the paper's study in simulation: 3 environments x 4 alphas, 70 s each."""
    from continuum_servo.estimate_file import build_estimator, parse_estimator_params
    from continuum_servo.experiments.study import (
        PAPER_ALPHAS,
        PAPER_ENVS,
        StudyConfig,
        run_study,
    )

    extra = tuple(_choose("--estimator", e, EXTRA_ESTIMATORS) for e in estimator or ())
    params = parse_estimator_params(estimator_param or [])
    takers = [e for e in extra if e != "broyden"]
    if params and not takers:
        raise InputError("--estimator-param: no --estimator here takes parameters")
    for name in takers:  # every variant must accept every parameter
        build_estimator(name, params)
    if resume is not None:
        cfg = StudyConfig()
        out_dir = resume
    else:
        data = {
            "envs": tuple(env or PAPER_ENVS),
            "alphas": tuple(alpha or PAPER_ALPHAS),
            "estimators": extra,
            "estimator_params": params,
            "seeds": seeds,
            "first_seed": seed,
            "seconds": seconds,
            "texture": None if texture is None else str(texture),
            "faults": faults,
            "plant": plant,
            "target": target,
            "task": task,
            "dwell_s": dwell,
            "motion": motion,
        }
        cfg = _from_options(StudyConfig, data)
        out_dir = out or _default_out()
    from continuum_servo.experiments.executor import make_executor

    kw = {
        "jobs": jobs,
        "resume": resume is not None,
        "video": video,
        "show_progress": progress,
        "figures": figures,
    }
    if engine == "local" and address is None:  # today's process pool
        result = run_study(cfg, out_dir, **kw)
    else:
        with make_executor(engine, jobs=jobs, address=address) as executor:
            result = run_study(cfg, out_dir, executor=executor, **kw)
    _report_study(result, out_dir)


@app.command()
def run(
    env: str = typer.Option(..., "--env", help="Preset name or environment TOML file."),
    alpha: float = typer.Option(DEFAULT_ALPHA, "--alpha", help="IIR alpha (1: no correction)."),
    estimator: str = typer.Option("iir", "--estimator", help=f"{_listed(STUDY_ESTIMATORS)}."),
    estimator_param: list[str] | None = _ESTIMATOR_PARAM_OPTION,
    seconds: float = typer.Option(70.0, "--seconds", help="Length of the trial, s."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the scene and the noise."),
    texture: Path | None = _TEXTURE_OPTION,
    faults: str | None = _FAULTS_OPTION,
    plant: str | None = _PLANT_OPTION,
    out: Path | None = _OUT_OPTION,
    video: Path | None = typer.Option(  # noqa: B008
        None, "--video", help="Camera view with overlays (.mp4)."
    ),
    record: Path | None = typer.Option(  # noqa: B008
        None, "--record", help="Record frames, commands and timestamps for 'replay'."
    ),
    rerun: bool = _RERUN_OPTION,
    rerun_save: Path | None = _RERUN_SAVE_OPTION,
    progress: bool = _PROGRESS_OPTION,
    target: str = _TARGET_OPTION,
    task: str = _TASK_OPTION,
    dwell: float = _DWELL_OPTION,
    motion: str = _MOTION_OPTION,
    figures: bool = _FIGURES_OPTION,
) -> None:
    """Run one closed-loop trial and write the same files as 'reproduce'."""
    from continuum_servo.estimate_file import build_estimator, parse_estimator_params
    from continuum_servo.experiments.study import StudyConfig, TrialSpec, run_study

    _choose("--estimator", estimator, STUDY_ESTIMATORS)
    params = parse_estimator_params(estimator_param or [])
    if params and estimator == "broyden":
        raise InputError("--estimator-param: 'broyden' takes no estimator parameters")
    if "alpha" in params:
        raise InputError("--estimator-param: give alpha with --alpha")
    if estimator == "iir":
        _estimator("iir", {"alpha": alpha})  # a bad alpha names --alpha
    if estimator != "broyden":
        build_estimator(estimator, {**params, **({"alpha": alpha} if estimator == "iir" else {})})
    data = {
        "env": env,
        "estimator": estimator,
        "estimator_params": params,
        "alpha": alpha,
        "seed": seed,
        "seconds": seconds,
        "texture": None if texture is None else str(texture),
        "faults": faults,
        "plant": plant,
        "target": target,
        "task": task,
        "dwell_s": dwell,
        "motion": motion,
    }
    spec = _from_options(TrialSpec, data)
    view = _rerun(rerun, rerun_save)
    cfg = StudyConfig(
        envs=(env,),
        alphas=(alpha,),
        seconds=seconds,
        first_seed=seed,
        texture=spec.texture,
        faults=faults,
        plant=spec.plant,
        target=spec.target,
        task=spec.task,
        dwell_s=spec.dwell_s,
        motion=spec.motion,
    )
    out_dir = out or _default_out()
    result = run_study(
        cfg,
        out_dir,
        jobs=1,
        video=video,
        record=record,
        rerun=view,
        show_progress=progress,
        specs=[spec],
        figures=figures,
    )
    _report_study(result, out_dir)


@app.command()
def sweep(
    sweep_file: Path | None = typer.Argument(  # noqa: B008
        None, help="TOML sweep file (docs/robustness.md); options override its keys."
    ),
    param: list[str] | None = typer.Option(  # noqa: B008
        None, "--param", help="NAME=LO:HI:STEP (grid), NAME=LO:HI (range), NAME=A,B (repeatable)."
    ),
    samples: int | None = typer.Option(None, "--samples", help="Latin-hypercube points."),
    design_seed: int | None = typer.Option(None, "--design-seed", help="Seed of the hypercube."),
    env: str | None = typer.Option(None, "--env", help="Base environment (default one-bend)."),
    estimator: list[str] | None = typer.Option(  # noqa: B008
        None, "--estimator", help="Estimators (repeatable; default iir)."
    ),
    alpha: list[float] | None = typer.Option(  # noqa: B008
        None, "--alpha", help="IIR alphas (repeatable; default 0.95)."
    ),
    task: list[str] | None = typer.Option(  # noqa: B008
        None, "--task", help="Tasks (repeatable; default target)."
    ),
    seconds: float | None = typer.Option(None, "--seconds", help="Length of each trial, s."),
    seeds: int | None = typer.Option(None, "--seeds", help="Repeat each point with N seeds."),
    seed: int | None = typer.Option(None, "--seed", help="First seed."),
    jobs: int | None = typer.Option(None, "--jobs", min=1, help="Parallel trials."),
    out: Path | None = _OUT_OPTION,
    resume: bool = typer.Option(False, "--resume", help="Continue the sweep in --out."),
    only_estimator: list[str] | None = typer.Option(  # noqa: B008
        None, "--only-estimator", help="Run only this estimator's trials now (repeatable)."
    ),
    max_trials: int | None = typer.Option(
        None, "--max-trials", help="Run at most N of the missing trials now."
    ),
    plant: str | None = _PLANT_OPTION,
    engine: str = _ENGINE_OPTION,
    address: str | None = _ADDRESS_OPTION,
    progress: bool = _PROGRESS_OPTION,
    figures: bool = _FIGURES_OPTION,
) -> None:
    """Sweep environment parameters x estimators: one table, success maps (docs/robustness.md)."""
    from continuum_servo.experiments.executor import make_executor
    from continuum_servo.experiments.sweep import (
        design_from_file,
        design_from_options,
        load_design,
        parse_param,
        run_sweep,
    )

    if resume and out is None:
        raise InputError("--resume: give the sweep's folder with --out")
    data = design_from_file(sweep_file) if sweep_file is not None else {}
    data["params"] = {**data.get("params", {}), **dict(parse_param(p) for p in param or [])}
    given = {
        "samples": samples,
        "design_seed": design_seed,
        "env": env,
        "estimators": tuple(estimator) if estimator else None,
        "alphas": tuple(alpha) if alpha else None,
        "tasks": tuple(task) if task else None,
        "seconds": seconds,
        "seeds": seeds,
        "first_seed": seed,
        "plant": plant,
    }
    data.update({k: v for k, v in given.items() if v is not None})
    nothing_given = sweep_file is None and not param and all(v is None for v in given.values())
    if resume and nothing_given:
        design = load_design(out)
    else:
        design = design_from_options(data, "" if sweep_file is None else str(sweep_file))
    out_dir = out or _default_out()
    with make_executor(engine, jobs=jobs, address=address) as executor:
        result = run_sweep(
            design,
            out_dir,
            executor,
            resume=resume,
            only_estimators=only_estimator,
            max_trials=max_trials,
            show_progress=progress,
            figures=figures,
        )
    n = len(result.rows)
    conv = sum(bool(r["converged"]) for r in result.rows)
    per = result.wall_s / result.ran if result.ran else 0.0
    typer.echo(
        f"{n} row(s) ({result.ran} run now, {result.skipped} kept, {result.retried} retried), "
        f"{conv} converged; {result.wall_s:.1f} s wall ({per:.2f} s per trial run, "
        f"{executor.jobs} worker(s), engine {engine}); wrote "
        + ", ".join(Path(f).name for f in result.files)
        + f" in {out_dir}"
    )
    for trial_id, err in result.errors.items():
        typer.echo(f"error: trial {trial_id}: {err}", err=True)
    if result.interrupted:
        typer.echo(
            f"interrupted: rows so far kept; continue with --out {out_dir} --resume", err=True
        )
        raise typer.Exit(code=130)
    if result.errors:
        raise typer.Exit(code=1)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point.

    Bad options (click usage errors) and :class:`InputError` raised anywhere below become
    one line on stderr and exit status 2.
    """
    try:
        rc = app(args=argv, standalone_mode=False)
    except InputError as exc:
        typer.echo(f"error: {_user_message(exc)}", err=True)
        sys.exit(2)
    except _ClickException as exc:
        ctx = getattr(exc, "ctx", None)
        if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
            typer.echo(ctx.get_help())
            sys.exit(0)
        hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        typer.echo(f"error: {exc.format_message()}{hint}", err=True)
        sys.exit(2)
    except typer.Abort:
        typer.echo("error: aborted", err=True)
        sys.exit(130)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
