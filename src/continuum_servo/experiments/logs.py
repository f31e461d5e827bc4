"""The log format, kept importable under its old name: it lives in :mod:`continuum_servo.logs`.

It moved below :mod:`continuum_servo.recording` and :mod:`continuum_servo.replay`, which
must not import the experiment layer.
"""

from continuum_servo.logs import (
    BASE_COLUMNS,
    TrialCsvWriter,
    atomic_write_json,
    atomic_write_text,
    finite_or_none,
    markdown_table,
    trial_csv_columns,
)

__all__ = [
    "BASE_COLUMNS",
    "TrialCsvWriter",
    "atomic_write_json",
    "atomic_write_text",
    "finite_or_none",
    "markdown_table",
    "trial_csv_columns",
]
