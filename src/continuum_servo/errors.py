"""Errors that reach the user as one line (the CLI prints them and exits with status 2)."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input: a file, a field or an option value.

    The message is one line and names the input (file or option) and, where there is
    one, the field, e.g. ``env.toml: field 'roll_deg': must be <= 180``.
    """
