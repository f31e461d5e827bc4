"""Errors that reach the user as one line (the CLI prints them and exits with status 2)."""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input: a file, a field or an option value.

    The message is one line and names the input (file or option) and, where there is
    one, the field, e.g. ``env.toml: field 'roll_deg': must be <= 180``.

    Parameters
    ----------
    message : str
    field : str, optional
        The library field the message is about (``record``, ``resume``): the message
        then reads ``"<field>: <message>"``, and the CLI, which knows which option sets
        that field, prints the option instead (``--record: ...``). Library code names
        fields; only the CLI and the application layer name options.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message if field is None else f"{field}: {message}")
        self.field = field
        self.detail = message

    def __reduce__(self) -> tuple[type[InputError], tuple[str], dict[str, str | None]]:
        # Pickled from a worker process with its field (ValueError's own pickling would
        # rebuild it from the joined text, field lost).
        return (type(self), (self.detail,), {"field": self.field})

    def __setstate__(self, state: dict[str, str | None]) -> None:
        self.__init__(self.detail, field=state["field"])
