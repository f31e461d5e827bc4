"""Where the target is in a frame: the fix every target provider returns.

:class:`TargetFix` lives in the vision layer so that the providers written there (the
patch tracker, :mod:`continuum_servo.vision.patch`) and the loop above it
(:mod:`continuum_servo.loop`, which also re-exports it) share one type.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["TargetFix"]


@dataclass(frozen=True)
class TargetFix:
    """Where the target is in one frame.

    Attributes
    ----------
    px : ndarray, shape (2,), or None
        Target ``(x, y)`` in image px; None when not seen (lost).
    index : int
        Which target of a task is active (a sequence task); 0 for a single target.
    confidence : float
        In ``[0, 1]``; 0 when lost.
    """

    px: NDArray[np.float64] | None
    index: int = 0
    confidence: float = 1.0

    @classmethod
    def lost(cls, index: int = 0) -> TargetFix:
        """No target in this frame (``px`` None, confidence 0)."""
        return cls(None, index, 0.0)
