"""Cost of ``continuum-servo export`` per frame, against the 30 fps camera period.

Run: ``python benchmarks/bench_export.py``. Records a 5 s simulated trial
(``run --record``, 150 frames of 400 x 380 px), then exports it as a rosbag2 folder, one
``.mcap`` file and a Rerun ``.rrd`` file (best of 3 each). Prints the frames per second
of each export, its ratio to real time (30 frames/s) and the output size per frame.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from continuum_servo.cli import app
from continuum_servo.export import export_run

FPS = 30.0
SECONDS = 5.0
REPEATS = 3


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*")) if path.is_dir() else path.stat().st_size


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        rec = base / "rec"
        argv = ["run", "--env", "one-bend", "--seconds", str(SECONDS), "--out", str(base / "res")]
        app(args=[*argv, "--record", str(rec), "--no-progress"], standalone_mode=False)
        frames = round(SECONDS * FPS)
        print(f"export of a {frames}-frame recording (400 x 380 px), best of {REPEATS}")
        for fmt, name in (("rosbag2", "bag"), ("mcap", "run.mcap"), ("rerun", "run.rrd")):
            best = float("inf")
            for i in range(REPEATS):
                out = base / f"{i}_{name}"
                t = time.perf_counter()
                export_run(rec, fmt, out)
                best = min(best, time.perf_counter() - t)
            rate = frames / best
            kb = _size(base / f"0_{name}") / frames / 1024
            print(
                f"  {fmt:8s} {rate:7.0f} frames/s  {rate / FPS:5.1f} x real time  "
                f"{kb:6.1f} KiB/frame"
            )


if __name__ == "__main__":
    main()
