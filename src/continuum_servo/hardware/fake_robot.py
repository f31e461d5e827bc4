"""A fake robot: the simulated catheter behind the robot end of the link.

``continuum-servo fake-robot --listen 127.0.0.1:9870`` runs :class:`FakeRobot`: every
camera period it receives what the controller sent (:class:`RobotReceiver`: limits,
heartbeat watchdog, HOLD, ESTOP), steps the simulator to the resulting set-point, and
sends back a STATE and, unless disabled, the rendered frame. It is the reference a
motor-controller firmware can be checked against, and lets the whole hardware path run
on one machine.

Events (listening, hold, resume, summary) are reported through a callback as dicts;
the CLI prints them as JSON lines.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from continuum_servo.errors import InputError
from continuum_servo.hardware.link import RobotReceiver, open_channel
from continuum_servo.hardware.protocol import FrameEncoding, StateFlags
from continuum_servo.hardware.transport import Endpoint, UdpTransport, parse_endpoint
from continuum_servo.signals import stop_on_signals
from continuum_servo.sim import SimulatedCatheter, load_environment

__all__ = ["FakeRobot", "open_fake_robot", "serve_fake_robot"]

EventSink = Callable[[dict[str, Any]], None]


class FakeRobot:
    """The simulated catheter serving the robot side of the protocol.

    Parameters
    ----------
    receiver : RobotReceiver
        Built with the simulator's tendon count and position limit.
    sim : SimulatedCatheter
    send_frames : bool
        Stream the rendered camera frames (FRAME) as well as STATE.
    encoding : FrameEncoding
        How frames are encoded: RAW (default; 0.15 ms per 400 x 380 frame, 4.6 MB/s at 30
        fps), PNG (lossless, ~5 ms per frame, for slower links) or JPEG (lossy).
    on_event : callable, optional
        Receives ``{"event": "hold", "reason": ..., "t_s": ...}``, ``"resume"`` events.
    """

    def __init__(
        self,
        receiver: RobotReceiver,
        sim: SimulatedCatheter,
        *,
        send_frames: bool = True,
        encoding: FrameEncoding = FrameEncoding.RAW,
        on_event: EventSink | None = None,
    ) -> None:
        self.receiver = receiver
        self.sim = sim
        self.send_frames = send_frames
        self.encoding = encoding
        self.on_event = on_event
        self.ticks = 0
        self.max_abs_applied_mm = 0.0
        self._was_holding: bool | None = None
        self._holds_seen: dict[str, int] = {}

    def tick(self, *, sim_time: bool = False) -> None:
        """One camera period: apply the current target, step the simulator, report.

        The frame is stamped with the wall clock, or with the simulated time.
        """
        target = self.receiver.target_mm(self.sim.q_motor_mm)
        self._report_hold_changes()
        frame = self.sim.step(target)
        self.ticks += 1
        self.max_abs_applied_mm = max(self.max_abs_applied_mm, float(np.max(np.abs(target))))
        self._report(frame, target, self.sim.t_s if sim_time else time.time())

    def _report(self, frame: np.ndarray, target: np.ndarray, capture_t_s: float) -> None:
        self.receiver.send_state(self.sim.q_motor_mm, target)
        if self.send_frames:
            self.receiver.send_frame(frame, capture_t_s=capture_t_s, encoding=self.encoding)

    def run_lockstep(
        self,
        *,
        seed: int = 0,
        seconds: float | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Serve in lockstep: one simulator frame per new SETPOINT, stamped with simulated time.

        Once the controller has spoken, the frame at rest (``sim.reset(seed)``) goes out;
        each new set-point then steps the simulator once and answers with the next
        frame. The controller sees exactly the frames a simulated trial with the same
        seed renders, whatever the wall clock does (tests/test_lockstep.py).

        Returns
        -------
        dict
            :meth:`summary`.
        """
        frame = self.sim.reset(seed=seed)
        start = time.monotonic()
        seen: int | None = None
        while (seconds is None or time.monotonic() - start < seconds) and not (stop and stop()):
            self.receiver.poll(0.01)
            if seen is None and self.receiver.watchdog.age_s() < float("inf"):
                seen = self.receiver.last_setpoint_seq
                self._report(frame, self.sim.q_motor_mm, self.sim.t_s)
            elif seen is not None and self.receiver.last_setpoint_seq != seen:
                seen = self.receiver.last_setpoint_seq
                self.tick(sim_time=True)
        return self.summary()

    def _report_hold_changes(self) -> None:
        holding = bool(self.receiver.flags() & StateFlags.HOLDING)
        if self.on_event is None:
            self._was_holding = holding
            return
        for reason, count in self.receiver.holds.items():
            if count > self._holds_seen.get(reason, 0):
                self.on_event({"event": "hold", "reason": reason, "t_s": self.sim.t_s})
        self._holds_seen = dict(self.receiver.holds)
        if self._was_holding and not holding:
            self.on_event({"event": "resume", "t_s": self.sim.t_s})
        self._was_holding = holding

    def run(
        self,
        *,
        seconds: float | None = None,
        stop: Callable[[], bool] | None = None,
    ) -> dict[str, Any]:
        """Serve in real time, one tick per camera period, until ``seconds`` or ``stop()``.

        Between ticks the receiver polls, so set-points are taken as they arrive.

        Returns
        -------
        dict
            :meth:`summary`.
        """
        period_s = self.sim.dt_s
        start = time.monotonic()
        next_tick = start
        while (seconds is None or time.monotonic() - start < seconds) and not (stop and stop()):
            now = time.monotonic()
            if now >= next_tick:
                self.receiver.poll(0.0)
                self.tick()
                # Skip missed periods instead of bursting to catch up.
                next_tick = max(next_tick + period_s, now)
            self.receiver.poll(max(0.0, min(next_tick - time.monotonic(), 0.01)))
        return self.summary()

    def summary(self) -> dict[str, Any]:
        """Ticks, simulated time, largest applied set-point, and the receiver's counters."""
        return {
            "event": "summary",
            "ticks": self.ticks,
            "sim_t_s": self.sim.t_s,
            "q_limit_mm": self.receiver.q_limit_mm,
            "max_abs_applied_mm": self.max_abs_applied_mm,
            **self.receiver.counters(),
        }

    def close(self) -> None:
        """Close the link."""
        self.receiver.channel.close()


def open_fake_robot(
    listen: Endpoint,
    sim: SimulatedCatheter,
    *,
    send_frames: bool = True,
    encoding: FrameEncoding = FrameEncoding.RAW,
    heartbeat_timeout_s: float = 0.3,
    max_age_s: float | None = 0.5,
    key_file: str | None = None,
    on_event: EventSink | None = None,
) -> FakeRobot:
    """Bind ``listen`` (UDP or serial) and build the fake robot around ``sim``.

    A ``listening`` event gives the bound address (useful with port 0) and whether the
    link is authenticated (``key_file``: see
    :func:`~continuum_servo.hardware.link.open_channel`).
    """
    channel = open_channel(listen, server=True, key_file=key_file, max_age_s=max_age_s)
    transport = channel.transport
    receiver = RobotReceiver(
        channel,
        n_tendons=sim.section.n_tendons,
        q_limit_mm=sim.q_limit_mm,
        heartbeat_timeout_s=heartbeat_timeout_s,
    )
    if on_event is not None:
        if isinstance(transport, UdpTransport):
            host, port = transport.local_address
            address = str(Endpoint("udp", host=host, port=port))
        else:
            address = str(listen)
        on_event(
            {
                "event": "listening",
                "address": address,
                "frames": send_frames,
                "authenticated": channel.key is not None,
            }
        )
    return FakeRobot(receiver, sim, send_frames=send_frames, encoding=encoding, on_event=on_event)


def serve_fake_robot(
    listen: str,
    *,
    env: str = "no-bend",
    seed: int = 0,
    send_frames: bool = True,
    encoding: FrameEncoding = FrameEncoding.RAW,
    seconds: float | None = None,
    heartbeat_timeout_s: float = 0.3,
    allow_remote: bool = False,
    lockstep: bool = False,
    key_file: str | None = None,
    emit: EventSink,
    plant: str | None = None,
) -> dict[str, Any]:
    """What ``continuum-servo fake-robot`` does: serve until ``seconds`` or a signal.

    Parameters
    ----------
    listen : str
        ``HOST:PORT``, ``udp://HOST:PORT`` (port 0: a free one, reported in the
        ``listening`` event) or ``serial://DEVICE``; loopback unless ``allow_remote``.
    env : str
        Simulator environment: preset name or TOML file.
    lockstep : bool
        One frame per set-point, stamped with simulated time (:meth:`FakeRobot.run_lockstep`),
        instead of real time.
    key_file : str, optional
        Pre-shared key file; required for a non-loopback ``listen``.
    emit : callable
        Receives the events (listening, hold, resume, summary).
    plant : {"effects", "physics"}, optional
        Overrides the environment's plant (``--plant``; docs/physics.md).

    Returns
    -------
    dict
        The summary (also emitted).
    """
    if seconds is not None and not seconds > 0:
        raise InputError(f"must be > 0, got {seconds}", field="seconds")
    if not heartbeat_timeout_s > 0:
        raise InputError(f"must be > 0 s, got {heartbeat_timeout_s}", field="heartbeat_timeout_s")
    endpoint = parse_endpoint(
        listen, field="listen", allow_remote=allow_remote, allow_port_zero=True
    )
    sim = SimulatedCatheter(load_environment(env).with_plant(plant), seed=seed)
    robot = open_fake_robot(
        endpoint,
        sim,
        send_frames=send_frames,
        encoding=encoding,
        heartbeat_timeout_s=heartbeat_timeout_s,
        key_file=key_file,
        on_event=emit,
    )
    summary: dict[str, Any] = {}
    try:
        with stop_on_signals() as stopped:
            if lockstep:
                summary = robot.run_lockstep(seed=seed, seconds=seconds, stop=stopped)
            else:
                summary = robot.run(seconds=seconds, stop=stopped)
    finally:
        robot.close()
        emit(summary or robot.summary())
    return summary
