"""The ``continuum-servo`` command: a thin layer over library calls.

Every user error is printed as one line on stderr with exit status 2, never a traceback.
"""

from __future__ import annotations

import sys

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
