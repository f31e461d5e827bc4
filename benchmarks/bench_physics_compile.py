"""Compile time of the physics plant's numba kernels (docs/physics.md, "Compile time").

Runs a fresh Python process twice with its own empty numba cache
(``NUMBA_CACHE_DIR``): the first compiles every kernel (what a fresh clone, CI, pays
once), the second loads them from the cache the first wrote. Each process imports the
solver, builds the one-bend physics simulator (the rod settled under the pretension)
and renders one frame; the CPU time of the process (``process_time``: on a shared
machine only this process's time counts) is printed per stage, and the compile time is
the difference of the two runs. The kernels in use are the ones ``PYTHONPATH`` imports,
so two trees can be compared on the same machine.

    PYTHONPATH=src python benchmarks/bench_physics_compile.py [--env one-bend] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = """
import json, sys, time
import numpy as np
c0 = time.process_time()
from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.sim.physics import mechanics  # noqa: F401  (the solver's kernels)
c1 = time.process_time()
sim = SimulatedCatheter(load_environment(sys.argv[1]).with_plant("physics"), seed=0)
sim.step(np.zeros(sim.section.n_tendons))
c2 = time.process_time()
print(json.dumps({"import_s": c1 - c0, "first_frame_s": c2 - c1}))
"""


def fresh_process(env: str, cache_dir: str) -> dict[str, float]:
    """CPU seconds of one fresh process: importing the solver, and up to its first frame."""
    child_env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, env], env=child_env, capture_output=True, text=True
    )
    if out.returncode != 0:
        raise SystemExit(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="one-bend", help="fixture (default one-bend)")
    parser.add_argument("--repeat", type=int, default=1, help="cold/warm pairs to run")
    args = parser.parse_args()
    print("run  cache  import (CPU s)  to the first frame (CPU s)  total (CPU s)")
    for r in range(args.repeat):
        with tempfile.TemporaryDirectory(prefix="numba-cache-") as cache:
            cold = fresh_process(args.env, cache)
            warm = fresh_process(args.env, cache)
        for label, t in (("cold", cold), ("warm", warm)):
            total = t["import_s"] + t["first_frame_s"]
            first = t["first_frame_s"]
            print(f"{r:3d}  {label}   {t['import_s']:13.2f}  {first:26.2f}  {total:13.2f}")
        compile_s = sum(cold.values()) - sum(warm.values())
        print(f"     compile (cold - warm): {compile_s:.2f} CPU s")


if __name__ == "__main__":
    main()
