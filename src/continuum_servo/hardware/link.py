"""Both ends of a robot link: the controller's :class:`RobotLink` and the robot's receiver.

A :class:`Channel` puts the protocol on a transport: it numbers, stamps and (with a key)
authenticates what it sends, and decodes, authenticates, validates and filters what it
receives (rejected packets are counted by reason and dropped). On top of it:

- :class:`NetworkRobotLink` (controller side) sends set-points, heartbeats, HOLD and
  ESTOP, and receives STATE and FRAME messages from the robot it connected to only
  (other sources are dropped by the transport; a replaced robot session is rejected, and
  a new one, a restarted robot, resets the frame reassembler). Its watchdog says whether
  the robot is alive: no valid STATE within ``state_timeout_s`` means the controller
  must hold. A BUSY answer raises :class:`RobotBusy`.
- :class:`RobotReceiver` (robot side, the reference a motor controller can port) obeys
  one controller at a time: the first session to send a SETPOINT or HEARTBEAT owns the
  link, bound to its source address, until it sends HOLD or its heartbeat is lost for
  ``heartbeat_timeout_s``; any other session gets BUSY. HOLD and ESTOP are obeyed from
  any peer that passed the channel's checks (stopping must always be possible). The
  receiver applies the owner's set-points within position limits and holds the motors
  where they are when no valid heartbeat or set-point arrived in time, after HOLD, or
  after ESTOP (latched).
"""

from __future__ import annotations

import os
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError, mention
from continuum_servo.hardware.keys import load_key
from continuum_servo.hardware.protocol import (
    Body,
    Busy,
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
from continuum_servo.hardware.transport import Endpoint, Transport, open_transport

__all__ = [
    "Channel",
    "NetworkRobotLink",
    "RobotBusy",
    "RobotLink",
    "RobotReceiver",
    "Watchdog",
    "open_channel",
]

Received = tuple[Packet, Any]
"""A packet that passed the channel's checks, with its source address (None for serial)."""


class RobotBusy(InputError):
    """The robot answered BUSY: another controller owns the link (one line, exit 2)."""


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
        (None: no clock check, for peers without a synchronized clock; replays are
        still rejected by session and sequence number).
    clock : callable
        Wall clock for timestamps and the age check, UNIX seconds.
    session : int or None
        Session id for sent packets; default derived from the clock and process id so a
        restarted sender starts a new sequence.
    key : bytes, optional
        Pre-shared key: every packet sent carries an HMAC-SHA256 tag, and every packet
        received must carry a valid one (checked before anything else is parsed).

    Notes
    -----
    What the layer above does with a packet is counted here too: :meth:`accept` and
    :meth:`reject` (a set-point for the wrong tendon count is rejected, never accepted).
    """

    def __init__(
        self,
        transport: Transport,
        *,
        max_age_s: float | None = 0.5,
        clock: Callable[[], float] = time.time,
        session: int | None = None,
        key: bytes | None = None,
    ) -> None:
        self.transport = transport
        self.clock = clock
        self.key = key
        self.session = (
            session if session is not None else (time.time_ns() ^ (os.getpid() << 16)) & 0xFFFFFFFF
        )
        self.seq = 0
        self.filter = PacketFilter(max_age_s=max_age_s, clock=clock)
        self.sent: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()

    def send(self, body: Body, to: Any = None) -> int:
        """Encode and send ``body`` to ``to`` (default: the transport's peer); return its
        sequence number."""
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        data = encode_packet(
            body, session=self.session, seq=self.seq, t_s=self.clock(), key=self.key
        )
        if self.transport.send(data, to):
            self.sent[type(body).__name__.upper()] += 1
        return self.seq

    def receive(self, timeout_s: float = 0.0) -> list[Received]:
        """Packets that arrived and passed every check, in arrival order, with sources.

        Waits at most ``timeout_s`` for the first packet; returns at most the
        transport's bound per call.
        """
        passed = []
        for data, source in self.transport.recv(timeout_s):
            try:
                packet = decode_packet(data, self.key)
            except ProtocolError as exc:
                self.filter.reject(exc.reason)
                continue
            if self.filter.check(packet) is None:
                passed.append((packet, source))
        return passed

    def accept(self, packet: Packet) -> None:
        """Count ``packet`` as accepted (applied by the layer above)."""
        self.accepted[packet.type.name] += 1

    def reject(self, reason: str) -> None:
        """Count a packet the layer above refused, under ``reason``."""
        self.filter.reject(reason)

    @property
    def rejected(self) -> Counter[str]:
        """Packets rejected by the transport (framing, foreign source) and the checks."""
        return self.transport.rejected + self.filter.rejected

    @property
    def rejected_total(self) -> int:
        """Packets rejected so far, all reasons."""
        return sum(self.rejected.values())

    def counters(self) -> dict[str, dict[str, int]]:
        """``{"sent", "accepted", "rejected", "dropped"}`` by message type / reason.

        ``dropped``: lost without being read (kernel buffer overflow, serial write
        timeouts).
        """
        return {
            "sent": dict(self.sent),
            "accepted": dict(self.accepted),
            "rejected": dict(self.rejected),
            "dropped": dict(self.transport.dropped),
        }

    def close(self) -> None:
        """Close the transport."""
        self.transport.close()


def open_channel(
    endpoint: Endpoint,
    *,
    server: bool,
    key_file: str | None = None,
    max_age_s: float | None = 0.5,
) -> Channel:
    """Open the transport for ``endpoint`` with the key in ``key_file``, as a Channel.

    A link that leaves the machine (``not endpoint.local``: a remote host, or a serial URL
    to one) needs a key, since anyone on that network could otherwise command the
    robot; the refusal comes before any socket or port is opened.

    Raises
    ------
    InputError
        Non-local link without ``key_file``; or a key file that
        :func:`~continuum_servo.hardware.keys.load_key` refuses.
    """
    if not endpoint.local and key_file is None:
        raise InputError(
            f"key: the link to {endpoint} leaves this machine and needs a key "
            f"({mention('key')} FILE on both ends; make one with "
            f"'continuum-servo keygen {mention('out')} FILE')"
        )
    key = None if key_file is None else load_key(key_file)
    return Channel(open_transport(endpoint, server=server), max_age_s=max_age_s, key=key)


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
        On a client transport that accepts datagrams from the robot's address only.
    heartbeat_period_s : float
        A heartbeat goes out when nothing was sent for this long (set-points count).
    state_timeout_s : float
        The robot is presumed lost when no valid STATE arrived for this long.
    clock : callable
        Monotonic clock for the timers.
    name : str
        The robot's address, for messages.

    Notes
    -----
    The first robot session heard is the robot. A packet from another session of the
    same address is a restarted robot: it replaces the session (counted in
    ``robot_restarts``), and the frame reassembler starts afresh, since the new robot
    numbers its frames from 1 again. Late packets of a replaced session are rejected
    ("old_session").
    """

    def __init__(
        self,
        channel: Channel,
        *,
        heartbeat_period_s: float = 0.05,
        state_timeout_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        name: str = "robot",
    ) -> None:
        self.channel = channel
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        self.name = name
        self.watchdog = Watchdog(state_timeout_s, clock)
        self.frames = FrameAssembler()
        self.state: State | None = None
        self.robot_restarts = 0
        self.refused = False
        self._robot_session: int | None = None
        self._replaced: deque[int] = deque(maxlen=16)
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

    def _from_robot(self, packet: Packet) -> bool:
        """Whether ``packet`` is from the current robot session (a new one replaces it)."""
        if packet.session == self._robot_session:
            return True
        if packet.session in self._replaced:
            self.channel.reject("old_session")
            return False
        if self._robot_session is not None:
            self._replaced.append(self._robot_session)
            self.robot_restarts += 1
            self.frames.reset()
        self._robot_session = packet.session
        return True

    def poll(self, timeout_s: float = 0.0) -> list[tuple[NDArray[np.uint8], float]]:
        """Receive STATE and FRAME messages; feed the watchdog on each valid STATE.

        Raises
        ------
        RobotBusy
            The robot refused this controller (another one owns the link).
        """
        frames = []
        for packet, _ in self.channel.receive(timeout_s):
            if not self._from_robot(packet):
                continue
            body = packet.body
            if isinstance(body, Busy):
                self.channel.accept(packet)
                self.refused = True
                raise RobotBusy(
                    f"{self.name}: the robot is in use by another controller "
                    "(it answered busy); stop that one first"
                )
            if isinstance(body, State):
                self.state = body
                self.watchdog.feed()
            elif isinstance(body, FrameChunk):
                done = self.frames.add(body)
                if done is not None:
                    frames.append(done)
            else:  # SETPOINT, HEARTBEAT, HOLD, ESTOP go to the robot, not from it
                self.channel.reject("direction")
                continue
            self.channel.accept(packet)
        return frames

    def robot_alive(self) -> bool:
        """Valid STATE within ``state_timeout_s``; a loss is counted in the watchdog."""
        return not self.watchdog.expired()

    def counters(self) -> dict[str, object]:
        """Channel counts plus robot losses, restarts and frame reassembly counts."""
        return {
            **self.channel.counters(),
            "robot_lost": self.watchdog.expirations,
            "robot_restarts": self.robot_restarts,
            "frames_completed": self.frames.completed,
            "frames_dropped": dict(self.frames.dropped),
        }

    def close(self) -> None:
        """Send HOLD (best effort; not when the robot refused us) and close the transport."""
        try:
            if not self.refused:
                self.hold()
        finally:
            self.channel.close()


@dataclass
class RobotReceiver:
    """Robot side: one controller at a time; set-points within limits; hold on heartbeat
    loss, HOLD or ESTOP.

    Parameters
    ----------
    channel : Channel
    n_tendons : int
        Set-points with another tendon count are rejected ("tendon_count").
    q_limit_mm : float
        Set-points are clipped to ``[-q_limit_mm, q_limit_mm]`` (flag LIMITED).
    heartbeat_timeout_s : float
        Hold, and free the link for another controller, when no valid HEARTBEAT or
        SETPOINT arrived from the owner for this long.
    clock : callable
        Monotonic clock for the watchdog.

    Notes
    -----
    Ownership: the first session to send a SETPOINT or HEARTBEAT while the link is free
    owns it, bound to the address it sent from; STATE and FRAME go to that address.
    Another session (or the owner's session from another address) is refused: a BUSY
    reply (at most one per source every ``busy_interval_s``) and a "busy" rejection.
    The owner frees the link with HOLD or by going silent for ``heartbeat_timeout_s``.
    HOLD and ESTOP from a non-owner are obeyed but leave the ownership as it is: only
    the owner moves the robot again.

    Holding means commanding the motors to the positions they had when the hold began,
    and forgetting the last set-point: only a *new* SETPOINT resumes motion, so a
    controller that comes back after a loss never replays an old command.
    """

    channel: Channel
    n_tendons: int
    q_limit_mm: float
    heartbeat_timeout_s: float = 0.3
    clock: Callable[[], float] = time.monotonic
    busy_interval_s: float = 0.1
    holds: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    limited: int = 0
    estopped: bool = False
    last_setpoint_seq: int = 0
    owners: int = 0
    _owner: tuple[int, Any] | None = None
    _busy_sent_s: dict[Any, float] = field(default_factory=dict)
    _setpoint_mm: NDArray[np.float64] | None = None
    _hold_mm: NDArray[np.float64] | None = None
    _hold_requested: bool = False
    _limited_last: bool = False
    _output_stalled: bool = False
    _frame_id: int = 0

    def __post_init__(self) -> None:
        self.watchdog = Watchdog(self.heartbeat_timeout_s, self.clock)

    def poll(self, timeout_s: float = 0.0) -> int:
        """Receive and apply messages (boundedly many); return how many were accepted."""
        return sum(self._handle(p, source) for p, source in self.channel.receive(timeout_s))

    def _handle(self, packet: Packet, source: Any) -> bool:
        body = packet.body
        if isinstance(body, State | FrameChunk | Busy):  # robot-to-controller only
            return self._refuse("direction")
        if isinstance(body, Estop):
            self.estopped = True
        elif isinstance(body, Hold):
            self._hold_requested = True
            self._setpoint_mm = None
            if self._owner == (packet.session, source):
                self._owner = None  # the owner's HOLD is its goodbye: the link is free
        elif isinstance(body, Setpoint) and body.q_mm.size != self.n_tendons:
            return self._refuse("tendon_count")
        elif not self._claim(packet.session, source):
            self._reply_busy(source)
            return self._refuse("busy")
        elif isinstance(body, Heartbeat):
            self.watchdog.feed()
        elif not self._apply_setpoint(body.q_mm, packet.seq):
            return self._refuse("estopped")
        self.channel.accept(packet)
        return True

    def _refuse(self, reason: str) -> bool:
        self.rejected[reason] += 1
        return False

    def _claim(self, session: int, source: Any) -> bool:
        """Whether ``(session, source)`` owns the link, taking it if it is free."""
        if self._owner is not None and self.watchdog.age_s() > self.heartbeat_timeout_s:
            self._owner = None  # the owner went silent: free
        if self._owner is None:
            self._owner = (session, source)
            self.owners += 1
            self.channel.transport.accept_peer(source)
            return True
        return self._owner == (session, source)

    def _reply_busy(self, source: Any) -> None:
        now = self.clock()
        if now - self._busy_sent_s.get(source, -float("inf")) < self.busy_interval_s:
            return
        if len(self._busy_sent_s) > 256:  # many refused peers: forget the oldest replies
            self._busy_sent_s.clear()
        self._busy_sent_s[source] = now
        self.channel.send(Busy(), to=source)

    def _apply_setpoint(self, q_mm: NDArray[np.float64], seq: int) -> bool:
        self.watchdog.feed()
        if self.estopped:
            return False
        clipped = np.clip(q_mm, -self.q_limit_mm, self.q_limit_mm)
        self._limited_last = bool(np.any(clipped != q_mm))
        self.limited += int(self._limited_last)
        self._setpoint_mm = clipped
        self._hold_requested = False
        self._output_stalled = False
        self.last_setpoint_seq = seq
        return True

    def holding(self) -> bool:
        """Whether the motors must hold (no controller, heartbeat lost, HOLD, ESTOP, or
        the link to the controller blocked)."""
        lost = self.watchdog.expired()
        return (
            self.estopped
            or self._hold_requested
            or self._output_stalled
            or lost
            or self._setpoint_mm is None
        )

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
        if self._output_stalled:
            return "write_timeout"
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
        """Send STATE to the controller (nothing goes out before a controller spoke).

        A STATE the transport could not write (a serial peer that stopped reading) makes
        the robot hold (reason ``write_timeout``) until the next SETPOINT.
        """
        self.channel.send(
            State(
                np.asarray(q_motor_mm, dtype=np.float64),
                np.asarray(q_applied_mm, dtype=np.float64),
                self.flags(),
                self.last_setpoint_seq,
                min(self.rejected_total, 0xFFFFFFFF),
            )
        )
        if self.channel.transport.stalled and not self._output_stalled:
            self._output_stalled = True
            self._setpoint_mm = None
            if self._hold_mm is not None:  # already holding: count the reason all the same
                self.holds["write_timeout"] += 1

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
        """Packets rejected by the transport and the channel plus those refused here."""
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
            "owners": self.owners,
        }
