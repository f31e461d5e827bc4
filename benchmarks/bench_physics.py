"""Real-time factor of the physics plant (docs/physics.md), on one core.

Prints, for the three fixtures and both tendon routings: the simulated seconds per
second of CPU time of this process (``process_time``: on a shared machine it counts only
the time this process ran) and of wall time, and the cost of one fused step. Then one
step of PyElastica's own ``CosseratRod`` + ``PositionVerlet`` on a rod of the same size
(no contact, no tendons), to show what the fused step saves.

    PYTHONPATH=src python benchmarks/bench_physics.py [--seconds 1.0] [--physics KEY=VALUE ...]
    PYTHONPATH=src python benchmarks/bench_physics.py --against OTHER/src [--rounds 2]

``--physics`` overrides fields of the ``[physics]`` table for every case (for example
``--physics tendon_stick_n_per_m2=1e5 --physics dt_s=1.4e-5``, the defaults before
session 6), to time another setting beside the defaults in the same run.

``--against DIR`` times another tree's code (``DIR`` its ``src``, e.g. a ``git archive``
of main) beside this one: each case runs in a fresh process per tree (its kernels
compiled and cached beforehand), the two trees alternated case by case and their order
swapped every round, and prints the CPU time per fused step of each and their ratio
(this tree's over the other's), so that the machine's drift counts alike for both.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from continuum_servo.sim import load_environment
from continuum_servo.sim.physics.plant import PhysicsPlant


def plant_rate(
    env_name: str, routing: str, seconds: float, physics: dict[str, float] | None = None
) -> tuple[float, float, float, int]:
    """(sim s per CPU s, sim s per wall s, us per fused step, elements) over a pull."""
    env = load_environment(env_name).with_plant("physics")
    update = {"tendon_routing": routing, **(physics or {})}
    # Validated (model_copy would not): a bad --physics value fails here, naming the field.
    physics_cfg = type(env.physics).model_validate(env.physics.model_dump() | update)
    env = env.model_copy(update={"physics": physics_cfg})
    plant = PhysicsPlant(env)
    frames = round(seconds * 30)
    sub = env.robot.substeps
    target = plant.clip_setpoint(np.array([0.6, 0.3, -0.6, -0.3]))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(frames):  # as SimulatedCatheter.step: a frame's sub-steps in one call
        plant.substeps(target, 1.0 / 30 / sub, sub)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    steps = frames * sub * round(1.0 / 30 / sub / plant.model.dt_s)
    return seconds / cpu, seconds / wall, 1e6 * cpu / steps, plant.model.rod.n_elements


def pyelastica_step_us(n_elements: int, steps: int = 300) -> float:
    """CPU time of one PyElastica PositionVerlet step on a free rod of ``n_elements``."""
    import elastica

    class Sim(elastica.BaseSystemCollection, elastica.Constraints):
        pass

    rod = elastica.CosseratRod.straight_rod(
        n_elements, np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]),
        0.3, 1.1e-3, 1200.0, youngs_modulus=200e6, shear_modulus=69e6,
    )  # fmt: skip
    sim = Sim()
    sim.append(rod)
    sim.constrain(rod).using(
        elastica.OneEndFixedBC, constrained_position_idx=(0,), constrained_director_idx=(0,)
    )
    sim.finalize()
    stepper = elastica.PositionVerlet()
    t = stepper.step(sim, 0.0, 1e-6)  # compile
    cpu0 = time.process_time()
    for _ in range(steps):
        t = stepper.step(sim, t, 1e-6)
    return 1e6 * (time.process_time() - cpu0) / steps


CASES = [(e, r) for e in ("no-bend", "one-bend", "two-bend") for r in ("coil", "lumen")]


def _case_in(src: str, env_name: str, routing: str, seconds: float) -> dict[str, float]:
    """:func:`plant_rate` of one case in a fresh process on the code under ``src``."""
    cmd = [sys.executable, __file__, "--case", env_name, routing, "--seconds", str(seconds)]
    env = {**os.environ, "PYTHONPATH": src}
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def compare(other: str, seconds: float, rounds: int) -> None:
    """This tree against ``other`` (a ``src`` folder), interleaved (module doc)."""
    here = str(Path(__file__).resolve().parents[1] / "src")
    trees = {"this": here, "other": str(Path(other).resolve())}
    for src in trees.values():  # compile both trees' kernels into their caches first
        _case_in(src, "one-bend", "coil", 0.1)
    us: dict[tuple[str, str, str], list[float]] = {}
    for k in range(rounds):
        for env_name, routing in CASES:
            swap = (k + CASES.index((env_name, routing))) % 2
            order = ("other", "this") if swap else ("this", "other")
            for name in order:
                res = _case_in(trees[name], env_name, routing, seconds)
                us.setdefault((env_name, routing, name), []).append(res["us_per_step"])
                row = f"round {k + 1} {env_name:<9} {routing:<6} {name:<6}"
                rate = f"RTF(cpu) {res['rtf_cpu']:.3f} {res['us_per_step']:.1f} us/step"
                print(row, rate, flush=True)
    print(f"this: {here}\nother: {trees['other']}")
    print("env        routing  us/step this (per round)   other (per round)   this / other")
    for env_name, routing in CASES:
        a, b = us[(env_name, routing, "this")], us[(env_name, routing, "other")]
        ra = " ".join(f"{v:.1f}" for v in a)
        rb = " ".join(f"{v:.1f}" for v in b)
        print(f"{env_name:<10} {routing:<8} {ra:<26} {rb:<19} {sum(a) / sum(b):.3f}")
    print("(this / other below 1: this tree's fused step costs less CPU)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="simulated time per case")
    parser.add_argument(
        "--physics", action="append", default=[], help="KEY=VALUE of [physics] (repeatable)"
    )
    parser.add_argument("--against", default=None, help="another tree's src, timed alongside")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of --against")
    parser.add_argument("--case", nargs=2, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:  # one case, as JSON (what --against runs per tree)
        cpu_rate, wall_rate, us, _ = plant_rate(*args.case, args.seconds)
        print(json.dumps({"rtf_cpu": cpu_rate, "rtf_wall": wall_rate, "us_per_step": us}))
        return
    if args.against:
        compare(args.against, args.seconds, args.rounds)
        return
    physics = {k: float(v) for k, v in (item.split("=", 1) for item in args.physics)}
    if physics:
        print("physics overrides:", physics)
    print("env        routing  elements  RTF(cpu)  RTF(wall)  us/step")
    n_el = 0
    for env_name in ("no-bend", "one-bend", "two-bend"):
        for routing in ("coil", "lumen"):
            cpu_rate, wall_rate, us, n_el = plant_rate(env_name, routing, args.seconds, physics)
            row = f"{env_name:<10} {routing:<8} {n_el:>8}  {cpu_rate:8.2f}  {wall_rate:9.2f}"
            print(f"{row}  {us:7.1f}")
    print("(RTF: simulated seconds per second; 1.0 is real time, 0.25 is 4 x slower)")
    ref = pyelastica_step_us(n_el)
    print(f"PyElastica 1.0 step, {n_el} elements, no contact or tendons: {ref:.1f} us (CPU)")


if __name__ == "__main__":
    main()
