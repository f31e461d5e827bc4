"""Loading validated, frozen configuration models from TOML files.

Every configuration file error (unreadable file, TOML syntax, unknown key, wrong type,
out-of-range value) becomes one :class:`~continuum_servo.errors.InputError` line naming
the file and the field.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

from continuum_servo.errors import InputError

__all__ = ["FrozenModel", "format_validation_error", "load_toml", "model_from_mapping"]

M = TypeVar("M", bound=BaseModel)


class FrozenModel(BaseModel):
    """Base for configuration models: immutable, unknown keys rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid")


def format_validation_error(source: str, err: ValidationError) -> str:
    """One line naming ``source`` and the first offending field of a pydantic error."""
    return f"{source}: {_first_problem(err)}"


def _first_problem(err: ValidationError) -> str:
    """``field 'loc': msg`` of a pydantic error's first problem (and how many more)."""
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first.get("loc", ())) or "(top level)"
    msg = first.get("msg", "invalid value")
    if first.get("type") == "extra_forbidden":
        msg = "unknown key"
    more = len(err.errors()) - 1
    tail = f" (and {more} more error{'s' if more > 1 else ''})" if more else ""
    return f"field '{loc}': {msg}{tail}"


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file into a dict; any I/O or syntax problem is an InputError naming it."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(f"{p}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{p}: is a directory, expected a TOML file") from None
    except PermissionError:
        raise InputError(f"{p}: permission denied") from None
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: invalid TOML: {exc}") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read: {exc.strerror or exc}") from None


def model_from_mapping(
    model: type[M],
    data: dict[str, Any],
    source: str = "",
    *,
    field: str | None = None,
    value: str | None = None,
) -> M:
    """Validate ``data`` into ``model``; errors become one InputError line naming ``source``
    (a file) or, for data a library caller gave, the library ``field`` that held it (and
    the ``value`` the user gave that field, see :class:`~continuum_servo.errors.InputError`)."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        if field is not None:
            raise InputError(_first_problem(exc), field=field, value=value) from None
        raise InputError(format_validation_error(source, exc)) from None
