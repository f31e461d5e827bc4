"""The ``--faults`` grammar: inline specs and TOML files into a fault configuration.

Inline grammar (docs/faults.md)::

    spec     := "none" | item ("," item)*
    item     := key "=" value
    schedule := term ("+" term)*           term := probability | start "-" end
    slack    := tendon "@" time ("+" tendon "@" time)*

for example ``drop=0.05,freeze=0.02,blank=10-11,occlude=20-25+40-41,slack=2@30``. The
configuration models (:mod:`continuum_servo.sim.fault_config`) accept the same
shorthands in environment files through :func:`parse_schedule` and :func:`parse_slack`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

from continuum_servo.config import load_toml, model_from_mapping
from continuum_servo.errors import InputError

if TYPE_CHECKING:
    from continuum_servo.sim.fault_config import FaultConfig

__all__ = ["faults_from_spec", "parse_schedule", "parse_slack"]

_PERIOD = re.compile(r"^\s*([0-9]*\.?[0-9]+)\s*-\s*([0-9]*\.?[0-9]+)\s*$")
_SLACK = re.compile(r"^\s*([0-9]+)\s*@\s*([0-9]*\.?[0-9]+)\s*$")


def parse_schedule(text: str) -> dict[str, Any]:
    """``"0.01+10-11+20-25"`` -> ``{"rate": 0.01, "periods_s": [(10, 11), (20, 25)]}``."""
    out: dict[str, Any] = {}
    periods = []
    for term in text.split("+"):
        m = _PERIOD.match(term)
        if m is not None:
            periods.append((float(m.group(1)), float(m.group(2))))
            continue
        try:
            rate = float(term)
        except ValueError:
            raise ValueError(
                f"expected a probability or a period start-end in seconds, got {term.strip()!r}"
            ) from None
        if "rate" in out:
            raise ValueError(f"two probabilities in {text!r}")
        out["rate"] = rate
    if periods:
        out["periods_s"] = periods
    return out


def parse_slack(text: str) -> dict[str, Any]:
    """``"2@30"`` -> ``{"tendon": 2, "at_s": 30.0}`` (tendon 2 goes slack at 30 s)."""
    m = _SLACK.match(text)
    if m is None:
        raise ValueError(f"expected tendon@time_s such as '2@30', got {text!r}")
    return {"tendon": int(m.group(1)), "at_s": float(m.group(2))}


def _parse_inline(spec: str) -> dict[str, str]:
    data: dict[str, str] = {}
    for item in spec.split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise InputError(f"expected key=value, got {item.strip()!r}", field="faults")
        if key in data:
            raise InputError(f"field '{key}': given twice", field="faults")
        data[key] = value.strip()
    return data


def faults_from_spec(spec: str, base: FaultConfig | None = None) -> FaultConfig:
    """The faults of the CLI's ``--faults`` option, on top of ``base``.

    Parameters
    ----------
    spec : str
        ``"none"`` (no faults at all, ``base`` ignored), the path of a TOML file whose
        top-level keys (or ``[faults]`` table) are fault keys, or an inline spec such as
        ``"drop=0.05,freeze=0.02,blank=10-11,occlude=20-25,slack=2@30"`` (grammar in the
        module docstring and docs/faults.md).
    base : FaultConfig, optional
        Faults already configured (the environment's); the spec's keys replace them.

    Returns
    -------
    FaultConfig

    Raises
    ------
    InputError
        One line naming the field ``faults`` and the key (a file: the field, the file's
        name as the user gave it and the key).
    """
    from continuum_servo.sim.fault_config import FaultConfig  # it parses with this module

    text = spec.strip()
    if not text:
        raise InputError("empty (give key=value pairs, a TOML file, or 'none')", field="faults")
    if text.lower() == "none":
        return FaultConfig()
    path = Path(text)
    if path.suffix == ".toml" or (path.is_file() and "=" not in text):
        value: str | None = str(path)
        try:
            data: dict[str, Any] = load_toml(path)
        except InputError as exc:
            raise InputError(str(exc), field="faults") from None
        if set(data) == {"faults"} and isinstance(data["faults"], dict):
            data = data["faults"]
    else:
        value, data = None, _parse_inline(text)
    # Check the keys as the user wrote them before merging (so the error names them).
    model_from_mapping(FaultConfig, data, field="faults", value=value)
    merged = (base or FaultConfig()).model_dump() | data
    return model_from_mapping(FaultConfig, merged, field="faults", value=value)
