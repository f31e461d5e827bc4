"""Both ends of a robot link: the controller's :class:`RobotLink` and the robot's receiver.

A :class:`Channel` puts the protocol on a transport: it numbers and stamps what it sends,
and decodes, validates and filters what it receives (rejected packets are counted by
reason and dropped). On top of it:

- :class:`NetworkRobotLink` (controller side) sends set-points, heartbeats, HOLD and
  ESTOP, and receives STATE and FRAME messages. Its watchdog says whether the robot is
  alive: no valid STATE within ``state_timeout_s`` means the controller must hold.
- :class:`RobotReceiver` (robot side, the reference a motor controller can port) applies
  set-points within position limits and holds the motors where they are when no valid
  heartbeat or set-point arrived within ``heartbeat_timeout_s``, after HOLD, or after
  ESTOP (latched).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.hardware.protocol import (
    Body,
    Estop,
    FrameAssembler,
    FrameChunk,
    FrameEncoding,
    Heartbeat,
    Hold,
    Packet,
    PacketFilter,
    ProtocolError,
    Setpoint,
    State,
    StateFlags,
    decode_packet,
    encode_packet,
    frame_chunks,
)
from continuum_servo.hardware.transport import Transport

__all__ = ["Channel", "NetworkRobotLink", "RobotLink", "RobotReceiver", "Watchdog"]


@dataclass
class Watchdog:
    """Expires when not fed for ``timeout_s`` (monotonic clock); counts expirations.

    A watchdog that was never fed is expired: a robot holds until a controller speaks.
    """

    timeout_s: float
    clock: Callable[[], float] = time.monotonic
    expirations: int = 0
    _last_s: float | None = None
    _was_alive: bool = False

    def feed(self) -> None:
        """Record a valid message now."""
        self._last_s = self.clock()

    def age_s(self) -> float:
        """Seconds since the last feed (inf if never fed)."""
        return float("inf") if self._last_s is None else self.clock() - self._last_s

    def expired(self) -> bool:
        """Whether the timeout has passed; an alive -> expired transition is counted."""
        alive = self.age_s() <= self.timeout_s
        if self._was_alive and not alive:
            self.expirations += 1
        self._was_alive = alive
        return not alive


class Channel:
    """Protocol packets over a :class:`~continuum_servo.hardware.transport.Transport`.

    Parameters
    ----------
    transport : Transport
    max_age_s : float or None
        Receive age limit for :class:`~continuum_servo.hardware.protocol.PacketFilter`
        (None: no clock check, for peers without a synchronized clock).
    clock : callable
        Wall clock for timestamps and the age check, UNIX seconds.
    session : int or None
        Session id for sent packets; default derived from the clock and process id so a
        restarted sender starts a new sequence.
    """

    def __init__(
        self,
        transport: Transport,
        *,
        max_age_s: float | None = 0.5,
        clock: Callable[[], float] = time.time,
        session: int | None = None,
    ) -> None:
        self.transport = transport
        self.clock = clock
        self.session = (
            session if session is not None else (time.time_ns() ^ (os.getpid() << 16)) & 0xFFFFFFFF
        )
        self.seq = 0
        self.filter = PacketFilter(max_age_s=max_age_s, clock=clock)
        self.sent: Counter[str] = Counter()

    def send(self, body: Body) -> int:
        """Encode and send ``body``; return its sequence number."""
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        data = encode_packet(body, session=self.session, seq=self.seq, t_s=self.clock())
        self.transport.send(data)
        self.sent[type(body).__name__.upper()] += 1
        return self.seq

    def receive(self, timeout_s: float = 0.0) -> list[Packet]:
        """Packets that arrived and passed every check, in arrival order.

        Waits at most ``timeout_s`` for the first packet. The first valid packet's
        source becomes the transport's peer (a robot learns where its controller is).
        """
        accepted = []
        for data, source in self.transport.recv(timeout_s):
            try:
                packet = decode_packet(data)
            except ProtocolError as exc:
                self.filter.reject(exc.reason)
                continue
            if self.filter.check(packet) is None:
                self.transport.accept_peer(source)
                accepted.append(packet)
        return accepted

    @property
    def rejected_total(self) -> int:
        """Packets rejected so far, all reasons."""
        return sum(self.filter.rejected.values())

    def counters(self) -> dict[str, dict[str, int]]:
        """``{"sent": ..., "accepted": ..., "rejected": ...}`` by message type / reason."""
        return {
            "sent": dict(self.sent),
            "accepted": dict(self.filter.accepted),
            "rejected": dict(self.filter.rejected),
        }

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()


class RobotLink(Protocol):
    """What the servo loop needs from a robot, whatever carries the messages."""

    state: State | None

    def send_setpoints(self, q_mm: ArrayLike) -> None:
        """Command tendon set-points ``q`` (mm, pull positive), shape (n,)."""
        ...

    def keepalive(self) -> None:
        """Send a heartbeat if one is due."""
        ...

    def hold(self) -> None:
        """Ask the robot to hold where it is until the next set-point."""
        ...

    def poll(self, timeout_s: float = 0.0) -> list[tuple[NDArray[np.uint8], float]]:
        """Receive; update :attr:`state`; return completed frames ``(image, capture_t_s)``."""
        ...

    def robot_alive(self) -> bool:
        """Whether a valid STATE arrived within the link's timeout."""
        ...

    def counters(self) -> dict[str, object]:
        """Message and rejection counts, for logs."""
        ...

    def close(self) -> None:
        """Hold the robot and release the link."""
        ...


class NetworkRobotLink:
    """Controller side of a UDP or serial link.

    Parameters
    ----------
    channel : Channel
    heartbeat_period_s : float
        A heartbeat goes out when nothing was sent for this long (set-points count).
    state_timeout_s : float
        The robot is presumed lost when no valid STATE arrived for this long.
    clock : callable
        Monotonic clock for the timers.
    """

    def __init__(
        self,
        channel: Channel,
        *,
        heartbeat_period_s: float = 0.05,
        state_timeout_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.channel = channel
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        self.watchdog = Watchdog(state_timeout_s, clock)
        self.frames = FrameAssembler()
        self.state: State | None = None
        self._last_sent_s = -float("inf")

    def _send(self, body: Body) -> int:
        self._last_sent_s = self.clock()
        return self.channel.send(body)

    def send_setpoints(self, q_mm: ArrayLike) -> None:
        """Send a SETPOINT; it also serves as a heartbeat."""
        self._send(Setpoint(np.asarray(q_mm, dtype=np.float64)))

    def heartbeat(self) -> None:
        """Send a HEARTBEAT now."""
        self._send(Heartbeat())

    def keepalive(self) -> None:
        """Send a HEARTBEAT when nothing went out for ``heartbeat_period_s``."""
        if self.clock() - self._last_sent_s >= self.heartbeat_period_s:
            self.heartbeat()

    def hold(self) -> None:
        """Send HOLD: the robot freezes its motors until the next SETPOINT."""
        self._send(Hold())

    def estop(self) -> None:
        """Send ESTOP: the robot holds and ignores set-points until it restarts."""
        self._send(Estop())

    def poll(self, timeout_s: float = 0.0) -> list[tuple[NDArray[np.uint8], float]]:
        """Receive STATE and FRAME messages; feed the watchdog on each valid STATE."""
        frames = []
        for packet in self.channel.receive(timeout_s):
            if isinstance(packet.body, State):
                self.state = packet.body
                self.watchdog.feed()
            elif isinstance(packet.body, FrameChunk):
                done = self.frames.add(packet.body)
                if done is not None:
                    frames.append(done)
        return frames

    def robot_alive(self) -> bool:
        """Valid STATE within ``state_timeout_s``; a loss is counted in the watchdog."""
        return not self.watchdog.expired()

    def counters(self) -> dict[str, object]:
        """Channel counts plus robot losses and frame reassembly counts."""
        return {
            **self.channel.counters(),
            "robot_lost": self.watchdog.expirations,
            "frames_completed": self.frames.completed,
            "frames_dropped": dict(self.frames.dropped),
        }

    def close(self) -> None:
        """Send HOLD (best effort) and close the transport."""
        try:
            self.hold()
        finally:
            self.channel.close()


@dataclass
class RobotReceiver:
    """Robot side: apply set-points within limits, hold on heartbeat loss, HOLD or ESTOP.

    Parameters
    ----------
    channel : Channel
    n_tendons : int
        Set-points with another tendon count are rejected ("tendon_count").
    q_limit_mm : float
        Set-points are clipped to ``[-q_limit_mm, q_limit_mm]`` (flag LIMITED).
    heartbeat_timeout_s : float
        Hold when no valid HEARTBEAT or SETPOINT arrived for this long.
    clock : callable
        Monotonic clock for the watchdog.

    Notes
    -----
    Holding means commanding the motors to the positions they had when the hold began,
    and forgetting the last set-point: only a *new* SETPOINT resumes motion, so a
    controller that comes back after a loss never replays an old command.
    """

    channel: Channel
    n_tendons: int
    q_limit_mm: float
    heartbeat_timeout_s: float = 0.3
    clock: Callable[[], float] = time.monotonic
    holds: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    limited: int = 0
    estopped: bool = False
    last_setpoint_seq: int = 0
    _setpoint_mm: NDArray[np.float64] | None = None
    _hold_mm: NDArray[np.float64] | None = None
    _hold_requested: bool = False
    _limited_last: bool = False
    _frame_id: int = 0

    def __post_init__(self) -> None:
        self.watchdog = Watchdog(self.heartbeat_timeout_s, self.clock)

    def poll(self, timeout_s: float = 0.0) -> int:
        """Receive and apply messages; return how many were accepted."""
        packets = self.channel.receive(timeout_s)
        for packet in packets:
            body = packet.body
            if isinstance(body, Estop):
                self.estopped = True
            elif isinstance(body, Hold):
                self._hold_requested = True
                self._setpoint_mm = None
            elif isinstance(body, Heartbeat):
                self.watchdog.feed()
            elif isinstance(body, Setpoint):
                self._apply_setpoint(body.q_mm, packet.seq)
            else:  # STATE or FRAME are robot-to-controller only
                self.rejected["direction"] += 1
        return len(packets)

    def _apply_setpoint(self, q_mm: NDArray[np.float64], seq: int) -> None:
        if q_mm.size != self.n_tendons:
            self.rejected["tendon_count"] += 1
            return
        self.watchdog.feed()
        if self.estopped:
            self.rejected["estopped"] += 1
            return
        clipped = np.clip(q_mm, -self.q_limit_mm, self.q_limit_mm)
        self._limited_last = bool(np.any(clipped != q_mm))
        self.limited += int(self._limited_last)
        self._setpoint_mm = clipped
        self._hold_requested = False
        self.last_setpoint_seq = seq

    def holding(self) -> bool:
        """Whether the motors must hold (no controller, heartbeat lost, HOLD, ESTOP)."""
        lost = self.watchdog.expired()
        return self.estopped or self._hold_requested or lost or self._setpoint_mm is None

    def target_mm(self, q_motor_mm: ArrayLike) -> NDArray[np.float64]:
        """Set-point for the motors now, shape (n,) mm.

        Parameters
        ----------
        q_motor_mm : array_like, shape (n,)
            Current measured motor positions; a hold begins at them.
        """
        if self.holding():
            if self._hold_mm is None:
                self._hold_mm = np.clip(
                    np.asarray(q_motor_mm, dtype=np.float64), -self.q_limit_mm, self.q_limit_mm
                )
                self._setpoint_mm = None
                self.holds[self._hold_reason()] += 1
            return self._hold_mm.copy()
        self._hold_mm = None
        assert self._setpoint_mm is not None
        return self._setpoint_mm.copy()

    def _hold_reason(self) -> str:
        if self.estopped:
            return "estop"
        if self._hold_requested:
            return "hold_message"
        if self.watchdog.age_s() == float("inf"):
            return "no_controller"
        return "heartbeat_lost"

    def flags(self) -> StateFlags:
        """STATE flags now."""
        f = StateFlags.NONE
        if self._hold_mm is not None:
            f |= StateFlags.HOLDING
        if self.estopped:
            f |= StateFlags.ESTOP
        if self._limited_last:
            f |= StateFlags.LIMITED
        return f

    def send_state(self, q_motor_mm: ArrayLike, q_applied_mm: ArrayLike) -> None:
        """Send STATE to the controller (nothing goes out before a controller spoke)."""
        self.channel.send(
            State(
                np.asarray(q_motor_mm, dtype=np.float64),
                np.asarray(q_applied_mm, dtype=np.float64),
                self.flags(),
                self.last_setpoint_seq,
                min(self.rejected_total, 0xFFFFFFFF),
            )
        )

    def send_frame(
        self,
        image: NDArray[np.uint8],
        capture_t_s: float,
        encoding: FrameEncoding = FrameEncoding.RAW,
    ) -> None:
        """Send a camera frame as FRAME chunks."""
        self._frame_id = (self._frame_id + 1) & 0xFFFFFFFF
        for chunk in frame_chunks(
            image, frame_id=self._frame_id, capture_t_s=capture_t_s, encoding=encoding
        ):
            self.channel.send(chunk)

    @property
    def rejected_total(self) -> int:
        """Packets rejected by the channel plus set-points rejected here."""
        return self.channel.rejected_total + sum(self.rejected.values())

    def counters(self) -> dict[str, object]:
        """Channel counts, receiver rejections, holds by reason, limited set-points."""
        base = self.channel.counters()
        rejected = Counter(base["rejected"]) + self.rejected
        return {
            **base,
            "rejected": dict(rejected),
            "holds": dict(self.holds),
            "limited": self.limited,
            "heartbeat_lost": self.watchdog.expirations,
        }
