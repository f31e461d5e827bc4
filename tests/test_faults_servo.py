"""The hardware servo loop (``continuum-servo servo``) behind the same safety gate.

A dry run (no robot) over a scripted camera: simulator frames with faulty deliveries
(a frozen frame, a stale timestamp, a blank frame, a gap). The loop must hold on exactly
those frames, with the gate's reason, and keep the rest under control.
"""

import numpy as np

from continuum_servo.adaptation import make_estimator
from continuum_servo.hardware.rig import RigConfig
from continuum_servo.hardware.servo import run_servo
from continuum_servo.sim import (
    FaultyCatheter,
    SimulatedCatheter,
    faults_from_spec,
    load_environment,
)


def test_servo_loop_holds_on_rejected_frames():
    env = load_environment("no-bend")
    plant = FaultyCatheter(
        SimulatedCatheter(env, seed=2),
        faults_from_spec("freeze=0.5-0.6,reorder=1-1.05,blank=1.5-1.6"),
        seed=2,
    )
    deliveries = [plant.reset_delivery(seed=2)]
    expected = ["moving"]
    for _ in range(60):
        deliveries.append(plant.step_delivery(np.zeros(env.section.n_tendons)))
        kinds = plant.active
        expected.append(
            {"freeze": "duplicate_frame", "reorder": "out_of_order", "blank": "blank_frame"}.get(
                kinds[0] if kinds else "", "moving"
            )
        )
    frames = iter(deliveries)

    def next_frame(timeout_s: float):
        return next(frames)  # StopIteration at the end ends the run

    steps = []
    summary = run_servo(
        RigConfig(),
        make_estimator("iir", alpha=0.9),
        next_frame,
        None,
        dry_run=True,
        on_step=steps.append,
    )
    reasons = [s.reason for s in steps]
    assert len(reasons) == len(deliveries) == summary.frames
    gate = {"duplicate_frame", "out_of_order", "blank_frame"}
    assert [r if r in gate else "moving" for r in reasons] == [
        e if e in gate else "moving" for e in expected
    ]
    assert {"duplicate_frame", "out_of_order", "blank_frame"} <= set(summary.holds)
    for s in steps:
        if s.reason in gate:
            assert s.output.held and not s.sent  # held, nothing sent
            assert not s.motion.valid and s.target_px is None  # nothing measured
    assert summary.holds["duplicate_frame"] == expected.count("duplicate_frame")
