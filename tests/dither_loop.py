"""A proportional loop to a target through a sharp play per command axis, then the dither.

The closed loop the dither tests of ``test_dither_centred_start.py`` and
``test_dither_noise_debias.py`` run: each command axis through a play operator (a sharp
dead band of half-width ``half_width_px`` px of command, no hysteresis ramp), the tip
``s P(set-point + dither)`` with ``s = gain``, the set-point stepped by the command ``c =
u / s`` for the wanted image step ``u = sat(0.05 (target - observed), 4 px)``; the observed
tip is the true one plus white jitter of rms ``jitter_px`` per axis. For its first
``settled`` frames the dither is kept off (a wanted step above its ``on_below_px``), so the
loop settles with the plays at one edge of their bands; after that the dither runs.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from continuum_servo.control import saturate
from continuum_servo.excitation import Dither, DitherParams
from continuum_servo.sim.plant import PlayHysteresis


def settled_dither_loop(
    params: DitherParams,
    frames: int,
    *,
    gain: float,
    half_width_px: float,
    target_px: np.ndarray,
    settled: int,
    band_px: float = 0.0,
    jitter_px: float = 0.0,
    seed: int = 0,
) -> Iterator[tuple[int, np.ndarray, Dither]]:
    """Run the loop ``frames`` frames; yield ``(k, tip, dither)`` after each frame ``k``.

    ``tip`` is the true tip, shape (2,) px; ``band_px`` is handed to
    :meth:`Dither.offset_step` as the take-up model's width.
    """
    rng = np.random.default_rng(seed)
    play = PlayHysteresis(2, 1.0, 0.0)
    play.set_tendon_scale(np.full(2, 2.0 * half_width_px))  # full widths, px of command
    dither = Dither(params)
    matrix = gain * np.eye(2)
    setpoint, tip, seen = np.zeros(2), np.zeros(2), np.zeros(2)
    for k in range(frames):
        observed = tip + jitter_px * rng.standard_normal(2) if jitter_px > 0 else tip
        dither.observe(observed - seen)  # the flow answering the last command
        seen = observed
        u = saturate(0.05 * (target_px - observed), 4.0)
        c = u / gain
        gate = u if k >= settled else np.ones(2)  # above on_below_px: no dither yet
        step = dither.offset_step(gate, gain, matrix, command_px=c, band_px=band_px)
        setpoint = setpoint + c + step
        tip = gain * play(setpoint)
        yield k, tip, dither
