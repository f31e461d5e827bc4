"""The ``continuum-servo`` command: a thin layer over library calls.

Every user error is printed as one line on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

try:  # recent typer vendors click under typer._click; older versions use click itself.
    from typer._click.exceptions import ClickException as _ClickException
except ImportError:  # pragma: no cover - depends on the installed typer
    from click.exceptions import ClickException as _ClickException

from continuum_servo import __version__
from continuum_servo.errors import InputError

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


@app.command()
def snapshot(
    env: str = typer.Option(..., "--env", help="Preset name or environment TOML file."),
    out: Path = typer.Option(..., "--out", help="PNG file to write."),  # noqa: B008
    seed: int = typer.Option(0, "--seed", help="Seed of the scene and the noise."),
    texture: Path | None = typer.Option(  # noqa: B008
        None, "--texture", help="Image file to use as the fixture texture."
    ),
) -> None:
    """Write the simulated camera view at rest, as the controller sees it."""
    import cv2

    from continuum_servo.sim import SimulatedCatheter, load_environment

    if out.suffix.lower() != ".png":
        raise InputError(f"--out: '{out}' must end in .png")
    if not out.parent.is_dir():
        raise InputError(f"--out: directory '{out.parent}' does not exist")
    environment = load_environment(env)
    if texture is not None:
        environment = environment.with_texture(texture)
    frame = SimulatedCatheter(environment, seed=seed).reset(seed=seed)
    if not cv2.imwrite(str(out), frame):
        raise InputError(f"--out: cannot write '{out}'")
    typer.echo(f"wrote {out} ({frame.shape[1]} x {frame.shape[0]} px, env {environment.name})")


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point.

    Bad options (click usage errors) and :class:`InputError` raised anywhere below become
    one line on stderr and exit status 2.
    """
    try:
        rc = app(args=argv, standalone_mode=False)
    except InputError as exc:
        typer.echo(f"error: {exc}", err=True)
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
