"""Model-free visual control of continuum robots via orientation adaptation.

The small public API, for a loop of your own::

    from continuum_servo import (
        ConstantJacobian, ControllerConfig, FeatureTracker, ModelJacobian,
        ServoController, ServoLoop, make_estimator, rotate,
    )

Names are imported on first use, so ``import continuum_servo`` stays cheap (the CLI
reads ``__version__`` before it knows what it will run).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_API = {
    "make_estimator": "continuum_servo.adaptation",
    "rotate": "continuum_servo.geometry",
    "ServoController": "continuum_servo.control",
    "ControllerConfig": "continuum_servo.control",
    "ModelJacobian": "continuum_servo.jacobians",
    "ConstantJacobian": "continuum_servo.jacobians",
    "FeatureTracker": "continuum_servo.vision",
    "ServoLoop": "continuum_servo.loop",
}

__all__ = [
    "ConstantJacobian",
    "ControllerConfig",
    "FeatureTracker",
    "ModelJacobian",
    "ServoController",
    "ServoLoop",
    "__version__",
    "make_estimator",
    "rotate",
]

if TYPE_CHECKING:
    from continuum_servo.adaptation import make_estimator
    from continuum_servo.control import ControllerConfig, ServoController
    from continuum_servo.geometry import rotate
    from continuum_servo.jacobians import ConstantJacobian, ModelJacobian
    from continuum_servo.loop import ServoLoop
    from continuum_servo.vision import FeatureTracker


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'continuum_servo' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
