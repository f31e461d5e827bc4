"""Pre-shared keys for authenticated robot links (``--key FILE``, ``keygen --out FILE``).

A key file holds one line: the key in hexadecimal, 32 random bytes (64 hex digits) as
written by :func:`write_new_key`. It must be readable by its owner only (like an SSH
private key): a key file that group or others may read is refused, since anyone who
reads it can command the robot.
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

from continuum_servo.errors import InputError

__all__ = ["KEY_BYTES", "MIN_KEY_BYTES", "load_key", "write_new_key"]

KEY_BYTES = 32  # the HMAC-SHA256 block size is 64 bytes; 32 bytes is 256 bits of secret
MIN_KEY_BYTES = 16


def write_new_key(path: str | os.PathLike[str], *, field: str = "out") -> Path:
    """Write a new random key to ``path`` with mode 0600; never overwrite a file.

    Parameters
    ----------
    path : path-like
        The key file to create.
    field : str
        The library field that holds the path, for error messages (the CLI names its
        option).

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InputError
        The file exists, or its folder does not.
    """
    out = Path(path)
    try:
        # O_EXCL: an existing key (perhaps the one the robot uses) is never replaced.
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise InputError(
            f"'{out}' exists; remove it first to replace the key", field=field
        ) from None
    except OSError as exc:
        raise InputError(f"cannot create '{out}': {exc.strerror or exc}", field=field) from None
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fh.fileno(), 0o600)  # whatever the umask
        fh.write(secrets.token_hex(KEY_BYTES) + "\n")
    return out


def load_key(path: str | os.PathLike[str], *, field: str = "key") -> bytes:
    """Read a key file: one line of hexadecimal, at least :data:`MIN_KEY_BYTES` bytes.

    Parameters
    ----------
    path : path-like
    field : str
        The library field that holds the path, for error messages (the CLI names its
        option).

    Returns
    -------
    bytes
        The key.

    Raises
    ------
    InputError
        Missing or unreadable file, readable by group or others (POSIX), not hexadecimal,
        or too short.
    """
    file = Path(path)
    try:
        mode = file.stat().st_mode
        text = file.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        detail = getattr(exc, "strerror", None) or "not a text file"
        raise InputError(f"cannot read '{file}': {detail}", field=field) from None
    if os.name == "posix" and mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise InputError(
            f"'{file}' is accessible by others (mode {stat.S_IMODE(mode):o}); "
            f"run chmod 600 '{file}'",
            field=field,
        )
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise InputError(f"'{file}' is not a hexadecimal key (use keygen)", field=field) from None
    if len(key) < MIN_KEY_BYTES:
        raise InputError(f"'{file}' holds {len(key)} bytes; at least {MIN_KEY_BYTES}", field=field)
    return key
