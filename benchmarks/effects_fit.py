"""Re-fit the effect model's path coefficients to the physics plant (``PHYSICS_FIT``).

Measured on the physics plant, tendons in coil sheaths (the routing whose behaviour an
effect model of one rotation, one gain and a play can hold; in plain lumens the roll
depends on the tension and the direction, docs/physics.md), for the three fixtures:
the small-signal ``M`` at rest (its rotation and scale, the mean of the two probe
directions) and pair 0's hysteresis loop (width, dead band), by the probes of
``physics_validation.py``. Fitted, one after the other:

- ``roll_per_bend_deg_per_deg``: the rotation of ``M`` at rest is the roll; least squares
  of ``rotation - base_roll`` on the bends' total angle, through the origin;
- ``displacement_wrap_per_bend`` (``k_g``): the scale of ``M`` at rest is the gain times
  a geometric factor (the effect model's own scale over its gain, in no-bend); least
  squares of ``-ln(g) / mu - W_0`` on the bends' angle, through the origin, in [0, 1];
- ``backlash_base_mm``, ``lumen_clearance_mm``, ``hysteresis_per_loss_mm``: a grid,
  minimising the squared misfit of the effect model's loops to the physics' (width in
  units of 0.5 deg, dead band in units of 2 % of the travel: one frame of the sweep).

Then the effect model with ``effects_fit = "physics"`` (the table in
``sim/environment.py``) is measured the same way beside the physics and the published
table.

    PYTHONPATH=src python benchmarks/effects_fit.py [--out FILE.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from dataclasses import replace

import numpy as np

from continuum_servo.sim import (
    PHYSICS,
    FrictionConfig,
    PathPhysics,
    SimulatedCatheter,
    derive_effects,
)
from continuum_servo.sim.physics.probe import small_signal_map
from physics_validation import ENVS, _env, _loop


def _bend_deg(name: str) -> float:
    return sum(b.angle_deg for b in _env(name, "effects").bends)


def measure(sim: SimulatedCatheter) -> dict[str, float]:
    """Rotation and scale of ``M`` at rest (mean of both directions) and the loop."""
    maps = small_signal_map(sim).values()
    return {
        "rotation_deg": float(np.mean([m.rotation_deg for m in maps])),
        "scale": float(np.mean([m.scale for m in maps])),
        **_loop(sim),
    }


def effect_sim(name: str, table: PathPhysics) -> SimulatedCatheter:
    """The effect model of fixture ``name`` with the coefficients ``table`` (as overrides)."""
    env = _env(name, "effects")
    fx = derive_effects(env, table)
    friction = FrictionConfig(
        mu=-math.log(fx.gain) / fx.wrap_rad,  # the gain is exp(-mu W) in the plant
        backlash_mm=fx.backlash_mm,
        hysteresis_mm=fx.hysteresis_mm,
    )
    env = env.model_copy(update={"roll_deg": math.degrees(fx.roll_rad), "friction": friction})
    return SimulatedCatheter(env, seed=0)


def fit(physics: dict[str, dict[str, float]], geometric: float) -> PathPhysics:
    """The re-fitted table (see the module docstring)."""
    bends = np.array([_bend_deg(n) for n in ENVS])
    rot = np.array([physics[n]["rotation_deg"] for n in ENVS]) - PHYSICS.base_roll_deg
    k_roll = float(bends @ rot / (bends @ bends))
    gain = np.array([physics[n]["scale"] for n in ENVS]) / geometric
    extra = -np.log(gain) / PHYSICS.mu - math.radians(PHYSICS.residual_wrap_deg)
    k_g = float(np.clip(np.radians(bends) @ extra / (np.radians(bends) @ np.radians(bends)), 0, 1))
    table = replace(
        PHYSICS,
        roll_per_bend_deg_per_deg=round(k_roll, 3),
        displacement_wrap_per_bend=round(k_g, 2),
    )
    best, best_cost = table, math.inf
    grid = itertools.product(
        np.arange(0.0, 0.0201, 0.005), np.arange(0.0, 0.02001, 0.0025), np.arange(0.0, 0.2001, 0.02)
    )
    for b0, c, h in grid:
        cand = replace(
            table,
            backlash_base_mm=round(float(b0), 4),
            lumen_clearance_mm=round(float(c), 4),
            hysteresis_per_loss_mm=round(float(h), 3),
        )
        cost = 0.0
        for name in ENVS:
            loop = _loop(effect_sim(name, cand))
            cost += ((loop["width_deg"] - physics[name]["width_deg"]) / 0.5) ** 2
            cost += ((loop["dead_band_pct"] - physics[name]["dead_band_pct"]) / 2.0) ** 2
        if cost < best_cost:
            best, best_cost = cand, cost
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write the measurements as JSON here")
    args = parser.parse_args()
    physics = {}
    for name in ENVS:
        sim = SimulatedCatheter(_env(name, "physics", tendon_routing="coil"), seed=0)
        physics[name] = measure(sim)
        print(name, "physics, coil", json.dumps(physics[name]), flush=True)
    nobend = SimulatedCatheter(_env("no-bend", "effects"), seed=0)
    geometric = measure(nobend)["scale"] / nobend.effects.gain
    table = fit(physics, geometric)
    fields = (
        "roll_per_bend_deg_per_deg",
        "displacement_wrap_per_bend",
        "backlash_base_mm",
        "lumen_clearance_mm",
        "hysteresis_per_loss_mm",
    )
    print("fitted:", {f: getattr(table, f) for f in fields})
    print("published:", {f: getattr(PHYSICS, f) for f in fields})
    rows: dict[str, dict[str, float]] = {}
    print("| fixture | plant | rotation (deg) | scale | loop width (deg) | dead band (% of 2A) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name in ENVS:
        fitted_env = _env(name, "effects").model_copy(update={"effects_fit": "physics"})
        for label, sim in (
            ("physics, coil", None),
            ("effect model, published", SimulatedCatheter(_env(name, "effects"), seed=0)),
            ('effect model, effects_fit = "physics"', SimulatedCatheter(fitted_env, seed=0)),
        ):
            r = physics[name] if sim is None else measure(sim)
            rows[f"{name} {label}"] = r
            print(
                f"| {name} | {label} | {r['rotation_deg']:.1f} | {r['scale']:.3f} | "
                f"{r['width_deg']} | {r['dead_band_pct']:.0f} |"
            )
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump({"fitted": {f: getattr(table, f) for f in fields}, "rows": rows}, fh)


if __name__ == "__main__":
    main()
