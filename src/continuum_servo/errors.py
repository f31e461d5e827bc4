"""Errors that reach the user as one line (the CLI prints them and exits with status 2).

Library messages name library fields, never CLI options; the CLI, which knows which
option sets a field, prints the option instead. The rule, for every message: the CLI's
text is the library's text with each field name replaced by its option, e.g.

- ``record: '/tmp/x' is not empty`` reads ``--record: '/tmp/x' is not empty``;
- ``video out.mkv: expected a .mp4 or .avi file name`` reads ``--video out.mkv: ...``;
- ``host 'h' is not loopback; pass allow_remote to use a remote robot`` reads
  ``... pass --allow-remote to use a remote robot``.

The first names the field at fault (``field=``), the second the field and the value
the user gave it (``value=``), the third mentions a field inside the sentence
(:func:`mention`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

__all__ = ["InputError", "mention"]

# A mentioned field travels inside the message between two NULs: no user input (argv,
# a path, a URL) can hold a NUL, so the marks never meet the user's text.
_MARK = "\0"
_MENTIONED = re.compile(f"{_MARK}([A-Za-z_][A-Za-z0-9_]*){_MARK}")


def mention(field: str) -> str:
    """``field`` named inside an :class:`InputError` message.

    ``str(error)`` reads the field's name, the CLI the option that sets it, e.g.
    ``InputError(f"pass {mention('allow_remote')} to use it")`` reads ``pass
    allow_remote to use it`` in the library and ``pass --allow-remote to use it`` at
    the CLI.
    """
    return f"{_MARK}{field}{_MARK}"


def _same(field: str) -> str:
    return field


class InputError(ValueError):
    """Bad user input: a file, a field or an option value.

    The message is one line and names the input (file or field) and, where there is
    one, the field of a file, e.g. ``env.toml: field 'roll_deg': must be <= 180``.

    Parameters
    ----------
    message : str
        The problem; it may name further fields with :func:`mention`.
    field : str, optional
        The library field the message is about (``record``, ``resume``): the message
        then reads ``"<field>: <message>"``, and the CLI, which knows which option sets
        that field, prints the option instead (``--record: ...``). Library code names
        fields; only the CLI and the application layer name options.
    value : str, optional
        With ``field``, the value the user gave it: ``"<field> <value>: <message>"``
        (``video out.mkv: ...``; the CLI prints ``--video out.mkv: ...``).

    Attributes
    ----------
    field, value : str or None
    detail : str
        The message without the field (mentioned fields by their names).
    """

    def __init__(self, message: str, *, field: str | None = None, value: str | None = None) -> None:
        if value is not None and field is None:
            raise TypeError("InputError: a value needs its field")
        self.template, self.field, self.value = message, field, value
        self.detail = _MENTIONED.sub(lambda m: m[1], message)
        super().__init__(self.render(_same))

    def render(self, name_of: Callable[[str], str]) -> str:
        """The message with every field named by ``name_of(field)``.

        ``str(error)`` is ``render`` with the field names themselves; the CLI passes
        its map from a field to its option.
        """
        text = _MENTIONED.sub(lambda m: name_of(m[1]), self.template)
        if self.field is None:
            return text
        head = name_of(self.field)
        return f"{head}: {text}" if self.value is None else f"{head} {self.value}: {text}"

    def __reduce__(self) -> tuple[type[InputError], tuple[str], dict[str, Any]]:
        # Pickled from a worker process with its field (ValueError's own pickling would
        # rebuild it from the joined text, field lost).
        return (type(self), (self.template,), {"field": self.field, "value": self.value})

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(self.template, field=state["field"], value=state.get("value"))


def checked_by(parse: Callable[[str], object]) -> Callable[[str], str]:
    """A pydantic field validator made from a parser of the field's text.

    The validator returns the text itself when ``parse`` accepts it, else raises
    ValueError with the parser's :class:`InputError` detail (pydantic names the field).
    """

    def check(text: str) -> str:
        try:
            parse(text)
        except InputError as exc:
            raise ValueError(exc.detail) from None
        return text

    check.__doc__ = f"``text`` if :func:`{parse.__name__}` accepts it, else ValueError."
    return check
