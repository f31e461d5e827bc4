"""Cost of the Dynamixel link per frame: the real dynamixel-sdk on the simulated pty bus.

Run: ``python benchmarks/bench_dynamixel.py``. Prints the time of one sync read of four
present positions, one sync write of four goals and one servo frame's link work (write
+ read), through :class:`DynamixelLink` and the SDK's PortHandler on a pty, against
:class:`SimulatedServoBus` in a thread of the same process (so the two share the
interpreter). Ratios are against the 33.3 ms frame period. A real bus adds the wire
time (docs/hardware.md, "Wiring") and the adapter's latency.
"""

from __future__ import annotations

import time

import numpy as np

from continuum_servo.hardware.dynamixel import MotorMap, default_rig, open_dynamixel_link
from continuum_servo.hardware.dynamixel_sim import SimulatedServoBus
from continuum_servo.sim import SimulatedCatheter, load_environment

FRAME_PERIOD_S = 1.0 / 30.0
IDS = (1, 2, 3, 4)


def _time(label: str, fn, n: int) -> None:
    times = []
    for _ in range(n):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    median = float(np.median(times))
    print(
        f"{label:<34s} median {1e3 * median:7.3f} ms  p95 {1e3 * np.quantile(times, 0.95):7.3f} ms"
        f"  {median / FRAME_PERIOD_S:6.1%} of a frame"
    )


def main() -> None:
    """Time the link's operations on the simulated bus."""
    rig = default_rig(IDS, 4)
    truth = MotorMap.build(rig, 6.0, dict.fromkeys(IDS, 0))
    sim = SimulatedCatheter(load_environment("no-bend"), seed=0)
    with SimulatedServoBus(IDS, sim, truth) as bus:
        url = f"dynamixel://{bus.device}?ids=1,2,3,4&baud=1000000&mm_per_rev=6"
        link = open_dynamixel_link(url, None, n_tendons=4, q_limit_mm=1.0, rate_limit_mm_s=4.0)
        q = np.array([0.1, 0.0, -0.1, 0.0])
        try:
            _time("sync read (4 present positions)", link.poll, 300)
            _time("sync write (4 goals)", lambda: link.send_setpoints(q), 300)
            _time("frame: write + read", lambda: (link.send_setpoints(q), link.poll()), 300)
        finally:
            link.close()
        print(f"read errors: {link.errors}")


if __name__ == "__main__":
    main()
