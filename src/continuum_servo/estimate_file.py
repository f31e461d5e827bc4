"""Estimator choice from the command line, and learned estimates saved across runs.

:func:`parse_estimator_params` turns repeatable ``--estimator-param key=value`` options
into the keyword parameters of :func:`~continuum_servo.adaptation.make_estimator`
(a dotted key sets a nested field: ``dither.period_frames=20``); :func:`build_estimator`
validates them, so a bad name, key or value is one :class:`InputError` line naming the
option and the field (exit 2 in the CLI).

A rig need not relearn at every start: ``servo`` and ``teleop`` write the learned
estimate on exit (``--save-estimate FILE``, :func:`save_estimate`) and start from one
(``--load-estimate FILE``, :func:`load_estimate`). The file is JSON::

    {"format": "continuum-servo-estimate", "version": 1, "estimator": "affine",
     "theta_hat_deg": -79.2, "scale": 0.71, "anisotropy": 1.12,
     "matrix": [[0.13, 0.70], [-0.69, 0.14]]}

Loading gives the initial parameters: ``theta0_rad`` for every estimator, ``scale0``
for ``vector``, ``affine``, ``auto`` (clipped to the estimator's gain bounds), and
``matrix0`` (the full ``M_hat``) for ``affine``. An estimate saved by one estimator
can start another: what the other cannot represent (the gain for ``iir``) is dropped.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from continuum_servo.adaptation import ALL_ESTIMATOR_NAMES, make_estimator
from continuum_servo.correction import CORRECTION_NAMES, CorrectionEstimator, CorrectionParams
from continuum_servo.errors import InputError
from continuum_servo.logs import atomic_write_json

__all__ = [
    "ESTIMATE_FORMAT",
    "build_estimator",
    "load_estimate",
    "parse_estimator_params",
    "save_estimate",
]

ESTIMATE_FORMAT = "continuum-servo-estimate"


def _value(text: str) -> Any:
    """A JSON value (number, true/false, null, list) or else the text itself."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def parse_estimator_params(items: Sequence[str], field: str = "estimator_param") -> dict:
    """``["key=value", "dither.period_frames=20"]`` -> ``{"key": v, "dither": {...}}``.

    Raises
    ------
    InputError
        An item without ``=``, an empty key, or a key given twice (naming ``field``,
        the library field that holds ``items``).
    """
    params: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise InputError(f"expected key=value, got {item!r}", field=field)
        *parents, leaf = key.split(".")
        node = params
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise InputError(f"'{key}' sets a field inside a value", field=field)
        if leaf in node:
            raise InputError(f"'{key}' given twice", field=field)
        node[leaf] = _value(text.strip())
    return params


def build_estimator(
    name: str,
    params: dict[str, Any],
    *,
    initial: dict[str, Any] | None = None,
    field: str = "estimator_param",
) -> Any:
    """Make the estimator; any bad name or parameter is an InputError naming the field.

    Parameters
    ----------
    name : str
    params : dict
        From :func:`parse_estimator_params` (the user's; they win over ``initial``).
    initial : dict, optional
        From :func:`load_estimate`; its ``scale0`` is clipped to the gain bounds.
    field : str
        The library field that holds ``params``, named in a parameter's error (a bad
        ``name``: the field ``estimator``).
    """
    if name not in ALL_ESTIMATOR_NAMES:
        raise InputError(
            f"'{name}' is not one of {', '.join(ALL_ESTIMATOR_NAMES)}", field="estimator"
        )
    merged = {**(initial or {}), **params}
    if "scale0" in (initial or {}) and "scale0" not in params:
        fields = CorrectionParams.model_fields
        lo = merged.get("scale_min", fields["scale_min"].default)
        hi = merged.get("scale_max", fields["scale_max"].default)
        if isinstance(lo, int | float) and isinstance(hi, int | float):
            merged["scale0"] = min(max(merged["scale0"], lo), hi)
    try:
        return make_estimator(name, **merged)
    except InputError as exc:
        raise InputError(str(exc), field=field) from None


def save_estimate(estimator: Any, name: str, path: str | Path) -> None:
    """Write the learned estimate as JSON (atomically: the old file or the new one)."""
    matrix = (
        estimator.matrix
        if isinstance(estimator, CorrectionEstimator)
        else np.array(
            [
                [math.cos(-estimator.theta_hat_rad), -math.sin(-estimator.theta_hat_rad)],
                [math.sin(-estimator.theta_hat_rad), math.cos(-estimator.theta_hat_rad)],
            ]
        )
    )
    atomic_write_json(
        Path(path),
        {
            "format": ESTIMATE_FORMAT,
            "version": 1,
            "estimator": name,
            "theta_hat_deg": math.degrees(estimator.theta_hat_rad),
            "scale": float(estimator.scale),
            "anisotropy": float(estimator.anisotropy),
            "matrix": np.asarray(matrix, dtype=float).tolist(),
        },
    )


def load_estimate(path: str | Path, name: str) -> dict[str, Any]:
    """Initial parameters for estimator ``name`` from a saved estimate.

    Raises
    ------
    InputError
        Unreadable file, not an estimate, or a missing or non-finite field, naming
        the field ``load_estimate``, the file and the field of the file.
    """

    def bad(detail: str) -> InputError:
        return InputError(detail, field="load_estimate", value=str(path))

    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise bad("file not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise bad(f"unreadable: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != ESTIMATE_FORMAT:
        raise bad("field 'format': not a continuum-servo estimate")
    fields: dict[str, float] = {}
    for key in ("theta_hat_deg", "scale"):
        value = data.get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad(f"field '{key}': missing or not a number")
        if not math.isfinite(value) or (key == "scale" and value <= 0):
            raise bad(f"field '{key}': must be finite (and > 0 for scale)")
        fields[key] = float(value)
    params: dict[str, Any] = {"theta0_rad": math.radians(fields["theta_hat_deg"])}
    if name in CORRECTION_NAMES:
        params["scale0"] = fields["scale"]
    if name == "affine":
        matrix = np.asarray(data.get("matrix"), dtype=object)
        try:
            m = np.asarray(matrix, dtype=np.float64)
        except (TypeError, ValueError):
            m = np.full((0,), np.nan)
        if m.shape != (2, 2) or not np.all(np.isfinite(m)):
            raise bad("field 'matrix': must be 2 x 2 finite numbers")
        params["matrix0"] = m.tolist()
    return params
