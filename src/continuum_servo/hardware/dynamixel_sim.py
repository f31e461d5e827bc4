"""A simulated Dynamixel Protocol 2.0 bus on a pty pair, the simulated catheter behind it.

:class:`SimulatedServoBus` opens a pseudo-terminal; its slave end (``bus.device``, e.g.
``/dev/pts/3``) is a serial port that ``dynamixel-sdk``'s own ``PortHandler`` opens like
a U2D2 adapter. A thread on the master end answers PING, READ, WRITE, SYNC_READ and
SYNC_WRITE packets (header ``FF FF FD 00``, byte stuffing, CRC-16 as in the ROBOTIS
e-Manual) for X-series servos: operating mode (address 11), torque enable (64), profile
velocity (112), goal position (116), present position (132), with the servos' rules
(operating mode writable with torque off only, goal range of the mode).

Every camera period the servos' goals, limited by their profile velocity, become the
tendon set-points of a :class:`~continuum_servo.sim.SimulatedCatheter` through a
:class:`~continuum_servo.hardware.dynamixel.MotorMap` (the bus's own truth: zero at the
power-on positions), and the catheter's motor positions become the present positions.
The rendered frames are served by :meth:`SimulatedServoBus.next_frame`, a camera for a
closed loop through the real bus.

Faults: ``reply_crc_error_rate`` corrupts the CRC of that fraction of status packets,
``request_crc_error_rate`` flips a bit in that fraction of received instruction packets
(a unicast instruction then gets a CRC-error status, a broadcast one is dropped), and
:meth:`SimulatedServoBus.silence` makes a servo stop answering (and stop moving), and
:meth:`SimulatedServoBus.overload` trips a servo's protection (torque off, the alert bit
set in its status packets, Hardware Error Status 0x20).
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from continuum_servo.adaptation import make_estimator
from continuum_servo.errors import InputError
from continuum_servo.hardware.dynamixel import (
    ADDR_GOAL_POSITION,
    ADDR_HARDWARE_ERROR,
    ADDR_OPERATING_MODE,
    ADDR_PRESENT_POSITION,
    ADDR_PROFILE_VELOCITY,
    ADDR_TORQUE_ENABLE,
    ALERT_BIT,
    EXTENDED_POSITION_MODE,
    MAX_EXTENDED_TICKS,
    PROFILE_VELOCITY_RPM,
    TICKS_PER_REV,
    DynamixelUrl,
    MotorMap,
    default_rig,
    open_dynamixel_link,
)
from continuum_servo.hardware.rig import RigConfig
from continuum_servo.hardware.servo import ServoSummary, run_servo
from continuum_servo.signals import stop_on_signals
from continuum_servo.sim import SimulatedCatheter, load_environment

__all__ = [
    "SimulatedServo",
    "SimulatedServoBus",
    "crc16",
    "serve_dynamixel_sim",
    "status_packet",
]

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
INST_PING, INST_READ, INST_WRITE = 0x01, 0x02, 0x03
INST_SYNC_READ, INST_SYNC_WRITE, INST_STATUS = 0x82, 0x83, 0x55
ERR_INSTRUCTION, ERR_CRC, ERR_DATA_LIMIT, ERR_ACCESS = 2, 3, 6, 7
MODEL_XM430_W350, FIRMWARE = 1020, 52
TABLE_BYTES = 147  # through Present Temperature (146)
# (address, size) of the writable fields; everything else is read-only here.
WRITABLE = {
    (ADDR_OPERATING_MODE, 1),
    (ADDR_TORQUE_ENABLE, 1),
    (ADDR_PROFILE_VELOCITY, 4),
    (ADDR_GOAL_POSITION, 4),
}


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16 of Protocol 2.0: polynomial 0x8005, initial value 0, no reflection.

    The table is computed from the polynomial (not copied from the SDK), so a test
    that compares the two checks one against the other.
    """
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def _stuff(body: bytes) -> bytes:
    """Insert ``FD`` after every ``FF FF FD`` in instruction + parameters (byte stuffing)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def _unstuff(body: bytes) -> bytes:
    out = bytearray()
    for b in body:
        if b == 0xFD and len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            continue  # the stuffed byte
        out.append(b)
    return bytes(out)


def status_packet(motor_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet: header, id, length, 0x55, error, parameters (stuffed), CRC-16."""
    body = _stuff(bytes([INST_STATUS, error]) + params)
    head = HEADER + bytes([motor_id]) + (len(body) + 2).to_bytes(2, "little")
    packet = head + body
    return packet + crc16(packet).to_bytes(2, "little")


@dataclass
class SimulatedServo:
    """One X-series servo's control table and its profile-limited goal.

    Attributes
    ----------
    id : int
    table : bytearray
        Control table, little-endian fields.
    commanded_ticks : float
        Goal after the profile velocity limit, what the motor is driven to.
    answering : bool
        False after :meth:`SimulatedServoBus.silence`.
    """

    id: int
    table: bytearray = field(default_factory=lambda: bytearray(TABLE_BYTES))
    commanded_ticks: float = 0.0
    answering: bool = True

    def __post_init__(self) -> None:
        self.table[0:2] = MODEL_XM430_W350.to_bytes(2, "little")
        self.table[6] = FIRMWARE
        self.table[7] = self.id
        self.table[ADDR_OPERATING_MODE] = 3  # factory setting: position mode

    def get(self, address: int, size: int) -> int:
        """A signed field of the table."""
        return int.from_bytes(self.table[address : address + size], "little", signed=True)

    def set(self, address: int, size: int, value: int) -> None:
        """Store a signed field."""
        self.table[address : address + size] = int(value).to_bytes(size, "little", signed=True)

    @property
    def torque(self) -> bool:
        """Torque enabled."""
        return self.table[ADDR_TORQUE_ENABLE] == 1

    def write(self, address: int, data: bytes) -> int:
        """Apply a WRITE with the servo's rules; return the status error (0 = done)."""
        if (address, len(data)) not in WRITABLE:
            return ERR_ACCESS
        value = int.from_bytes(data, "little", signed=address == ADDR_GOAL_POSITION)
        if address == ADDR_OPERATING_MODE:
            if self.torque:
                return ERR_ACCESS  # EEPROM area: locked while torque is on
            if value not in (1, 3, 4, 16):
                return ERR_DATA_LIMIT
        elif address == ADDR_TORQUE_ENABLE and value not in (0, 1):
            return ERR_DATA_LIMIT
        elif address == ADDR_GOAL_POSITION:
            extended = self.table[ADDR_OPERATING_MODE] == EXTENDED_POSITION_MODE
            low, high = (-MAX_EXTENDED_TICKS, MAX_EXTENDED_TICKS) if extended else (0, 4095)
            if not low <= value <= high:
                return ERR_DATA_LIMIT
        self.table[address : address + len(data)] = data
        return 0


class SimulatedServoBus:
    """Servos on a pty serial line, answering Protocol 2.0, with the catheter behind them.

    Parameters
    ----------
    ids : sequence of int
        The servos on the bus.
    sim : SimulatedCatheter
        The plant; it is stepped once per camera period (``sim.dt_s``) in real time.
    motors : MotorMap
        The bus's truth: which motor moves which tendon, with ``zero_ticks`` the
        power-on present positions (where every tendon is at zero).
    reply_crc_error_rate, request_crc_error_rate : float
        Fractions of corrupted status packets and received instruction packets.
    seed : int
        Seed of the fault draws.

    Examples
    --------
    >>> with SimulatedServoBus(ids, sim, motors) as bus:  # doctest: +SKIP
    ...     link = open_dynamixel_link(f"dynamixel://{bus.device}?ids=1,2,3,4&mm_per_rev=6", ...)
    """

    def __init__(
        self,
        ids: Sequence[int],
        sim: SimulatedCatheter,
        motors: MotorMap,
        *,
        reply_crc_error_rate: float = 0.0,
        request_crc_error_rate: float = 0.0,
        seed: int = 0,
    ) -> None:
        if tuple(ids) != motors.ids:
            raise ValueError(f"ids {tuple(ids)} differ from the motor map's {motors.ids}")
        self.sim = sim
        self.motors = motors
        self.servos = {i: SimulatedServo(i) for i in ids}
        for servo, zero in zip(self.servos.values(), motors.zero_ticks.tolist(), strict=True):
            servo.set(ADDR_PRESENT_POSITION, 4, zero)
            servo.set(ADDR_GOAL_POSITION, 4, zero)
            servo.commanded_ticks = float(zero)
        self.reply_crc_error_rate = reply_crc_error_rate
        self.request_crc_error_rate = request_crc_error_rate
        self.rng = np.random.default_rng(seed)
        self.counts: Counter[str] = Counter()
        self.served_positions: deque[tuple[int, ...]] = deque(maxlen=100_000)
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.device = os.ttyname(self._slave)
        self._buffer = bytearray()
        self._lock = threading.Lock()
        self._new_frame = threading.Condition(self._lock)
        self._frame: tuple[float, NDArray[np.uint8]] | None = None
        self._frames_taken = 0
        self._frames_made = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="dynamixel-bus", daemon=True)

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> SimulatedServoBus:
        """Start answering and stepping the plant (returns self)."""
        frame = self.sim.reset()
        with self._lock:
            self._publish(frame)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the pty."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            os.close(fd)

    def __enter__(self) -> SimulatedServoBus:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def silence(self, motor_id: int) -> None:
        """The servo stops answering and stops moving (a cut cable, a dead servo)."""
        with self._lock:
            self.servos[motor_id].answering = False

    def overload(self, motor_id: int) -> None:
        """The servo's overload protection trips: torque off, the alert bit in its replies."""
        with self._lock:
            servo = self.servos[motor_id]
            servo.table[ADDR_HARDWARE_ERROR] = 0x20
            servo.table[ADDR_TORQUE_ENABLE] = 0

    # -- the plant ------------------------------------------------------------------------
    def present_ticks(self) -> NDArray[np.int64]:
        """Present positions (m,) ticks, in id order."""
        with self._lock:
            return np.array([s.get(ADDR_PRESENT_POSITION, 4) for s in self.servos.values()])

    def next_frame(self, timeout_s: float) -> tuple[float, NDArray[np.uint8]] | None:
        """The next camera frame rendered after the last one taken, ``(sim t_s, image)``."""
        with self._new_frame:
            if not self._new_frame.wait_for(
                lambda: self._frames_made > self._frames_taken, timeout_s
            ):
                return None
            self._frames_taken = self._frames_made
            assert self._frame is not None
            return self._frame

    def _publish(self, frame: NDArray[np.uint8]) -> None:
        self._frame = (self.sim.t_s, frame)
        self._frames_made += 1
        self._new_frame.notify_all()

    def _tick(self) -> None:
        """One camera period: profile-limited goals -> tendon set-points -> plant -> present."""
        dt = self.sim.dt_s
        with self._lock:
            for servo in self.servos.values():
                if not servo.torque or not servo.answering:
                    servo.commanded_ticks = float(servo.get(ADDR_PRESENT_POSITION, 4))
                    continue
                velocity = servo.get(ADDR_PROFILE_VELOCITY, 4)
                step = np.inf if velocity == 0 else velocity * PROFILE_VELOCITY_RPM / 60.0
                step *= TICKS_PER_REV * dt
                gap = servo.get(ADDR_GOAL_POSITION, 4) - servo.commanded_ticks
                servo.commanded_ticks += float(np.clip(gap, -step, step))
            commanded = np.array([s.commanded_ticks for s in self.servos.values()])
        q_set = self.motors.sign * (commanded - self.motors.zero_ticks)[self.motors.motor_of]
        frame = self.sim.step(q_set * self.motors.mm_per_tick)
        present = self.motors.ticks_from_tendons(self.sim.q_motor_mm)
        with self._lock:
            for servo, ticks in zip(self.servos.values(), present.tolist(), strict=True):
                if servo.answering:
                    servo.set(ADDR_PRESENT_POSITION, 4, ticks)
            self._publish(frame)

    # -- the wire -------------------------------------------------------------------------
    def _serve(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_tick:
                self._tick()
                next_tick = max(next_tick + self.sim.dt_s, now)  # skip missed periods
            self._receive(min(next_tick - now, 0.01))
        # What was written before stop() is still handled: the pty hands bytes to the
        # master end asynchronously, so wait until the line stays quiet for 50 ms.
        while self._receive(0.05):
            pass

    def _receive(self, timeout_s: float) -> bool:
        """Read and handle what arrives within ``timeout_s``; whether anything did."""
        ready, _, _ = select.select([self._master], [], [], timeout_s)
        if not ready:
            return False
        try:
            self._buffer += os.read(self._master, 4096)
        except OSError:  # no client has the slave open right now
            time.sleep(0.005)
            return False
        self._handle_buffer()
        return True

    def _handle_buffer(self) -> None:
        """Take every complete packet out of the buffer (resynchronizing on the header)."""
        while True:
            start = self._buffer.find(HEADER)
            if start < 0:
                del self._buffer[:-3]  # keep a possible partial header
                return
            del self._buffer[:start]
            if len(self._buffer) < 7:
                return
            length = int.from_bytes(self._buffer[5:7], "little")
            if len(self._buffer) < 7 + length:
                return
            packet = bytes(self._buffer[: 7 + length])
            del self._buffer[: 7 + length]
            self._handle_packet(packet)

    def _handle_packet(self, packet: bytes) -> None:
        self.counts["requests"] += 1
        if self.rng.random() < self.request_crc_error_rate:
            i = 7 + int(self.rng.integers(len(packet) - 9))
            packet = packet[:i] + bytes([packet[i] ^ 0x10]) + packet[i + 1 :]
            self.counts["request_corrupted"] += 1
        motor_id = packet[4]
        if crc16(packet[:-2]) != int.from_bytes(packet[-2:], "little"):
            self.counts["request_crc_error"] += 1
            if motor_id in self.servos:  # a broadcast with a bad CRC gets no answer
                self._reply(motor_id, ERR_CRC)
            return
        body = _unstuff(packet[7:-2])
        instruction, params = body[0], body[1:]
        if instruction in (INST_SYNC_READ, INST_SYNC_WRITE):
            self._sync(instruction, params)
        elif motor_id in self.servos:
            self._unicast(motor_id, instruction, params)
        elif motor_id == BROADCAST_ID and instruction == INST_PING:
            for i in self.servos:
                self._unicast(i, INST_PING, params)

    def _unicast(self, motor_id: int, instruction: int, params: bytes) -> None:
        with self._lock:
            servo = self.servos[motor_id]
            if not servo.answering:
                return
            if instruction == INST_PING:
                reply = (0, bytes(servo.table[0:2]) + bytes([FIRMWARE]))
            elif instruction == INST_READ and len(params) == 4:
                address, size = (int.from_bytes(params[k : k + 2], "little") for k in (0, 2))
                ok = address + size <= TABLE_BYTES
                reply = (
                    (0, bytes(servo.table[address : address + size])) if ok else (ERR_ACCESS, b"")
                )
            elif instruction == INST_WRITE and len(params) > 2:
                reply = (servo.write(int.from_bytes(params[:2], "little"), params[2:]), b"")
            else:
                reply = (ERR_INSTRUCTION, b"")
        self._reply(motor_id, *reply)

    def _sync(self, instruction: int, params: bytes) -> None:
        address, size = (int.from_bytes(params[k : k + 2], "little") for k in (0, 2))
        rest = params[4:]
        if instruction == INST_SYNC_READ:
            self.counts["sync_reads"] += 1
            with self._lock:
                listed = [self.servos[i] for i in rest if i in self.servos]
                answers = [
                    (s.id, bytes(s.table[address : address + size])) for s in listed if s.answering
                ]
                if address == ADDR_PRESENT_POSITION and size == 4:
                    self.served_positions.append(tuple(s.get(address, 4) for s in listed))
            for motor_id, data in answers:
                self._reply(motor_id, 0, data)
            return
        self.counts["sync_writes"] += 1
        with self._lock:
            for k in range(0, len(rest) - size, size + 1):
                servo = self.servos.get(rest[k])
                if servo is not None and servo.answering:
                    servo.write(address, rest[k + 1 : k + 1 + size])

    def _reply(self, motor_id: int, error: int, params: bytes = b"") -> None:
        if self.servos[motor_id].table[ADDR_HARDWARE_ERROR]:
            error |= ALERT_BIT
        packet = status_packet(motor_id, error, params)
        if self.rng.random() < self.reply_crc_error_rate:
            packet = packet[:-1] + bytes([packet[-1] ^ 0xFF])
            self.counts["reply_corrupted"] += 1
        self.counts["replies"] += 1
        os.write(self._master, packet)


def serve_dynamixel_sim(
    *,
    ids: Sequence[int],
    mm_per_rev: float,
    rig: RigConfig,
    env: str = "no-bend",
    seed: int = 0,
    baud: int = 1_000_000,
    seconds: float | None = None,
    servo_alpha: float | None = None,
    emit: Callable[[dict[str, Any]], None],
) -> dict[str, Any]:
    """What ``continuum-servo dynamixel-sim`` does: serve a simulated bus until a signal.

    The servos power on at seeded random positions within one turn of tendon zero (so
    homing matters). A ``listening`` event gives the pty device and the ``--robot`` URL
    for ``servo`` / ``teleop``; the ``summary`` gives the packet counts. With
    ``servo_alpha`` the visual servo (IIR estimator of that alpha) also runs here, on
    the catheter's camera, through a :class:`DynamixelLink` on the pty: the whole loop
    through the real SDK in one command; its summary is the ``servo`` event.

    Parameters
    ----------
    ids : sequence of int
        Servo ids on the bus.
    mm_per_rev : float
        Tendon travel per motor turn, mm.
    rig : RigConfig
        Its ``dynamixel`` table maps motors to tendons (default: tendon ``i`` on
        ``ids[i]``); the rest is the servo's nominal model.
    env : str
        Simulator environment behind the servos (preset or TOML file).
    seed : int
        Seed of the scene, the noise, the power-on positions and the fault draws.
    baud : int
        Baud rate written in the URL (a pty has no real line speed).
    seconds : float, optional
        Stop after this long.
    servo_alpha : float, optional
        Run the servo too, with this IIR alpha.
    emit : callable
        Receives the events.
    """
    if seconds is not None and not seconds > 0:
        raise InputError(f"must be > 0, got {seconds}", field="seconds")
    sim = SimulatedCatheter(load_environment(env), seed=seed)
    table = rig.dynamixel or default_rig(ids, sim.section.n_tendons)
    if {t.id for t in table.tendons} != set(ids) or len(table.tendons) != sim.section.n_tendons:
        raise InputError(
            f"the [dynamixel] table does not drive {sim.section.n_tendons} tendons "
            f"with ids {sorted(ids)}",
            field="rig",
        )
    order = tuple(dict.fromkeys(t.id for t in table.tendons))
    power_on = np.random.default_rng(seed).integers(-TICKS_PER_REV, TICKS_PER_REV, len(order))
    motors = MotorMap.build(table, mm_per_rev, dict(zip(order, power_on.tolist(), strict=True)))
    with SimulatedServoBus(order, sim, motors, seed=seed) as bus:
        url = DynamixelUrl(bus.device, tuple(ids), baud, mm_per_rev)
        emit({"event": "listening", "device": bus.device, "robot": str(url)})
        with stop_on_signals() as stopped:
            if servo_alpha is not None:
                done = _servo_on_bus(bus, url, rig, servo_alpha, seconds, stopped)
                emit({**done.as_dict(), "event": "servo"})
            else:
                start = time.monotonic()
                while not stopped() and (seconds is None or time.monotonic() - start < seconds):
                    time.sleep(0.05)
    summary = {  # after stop(): the bus has handled everything it was sent
        "event": "summary",
        "sim_t_s": sim.t_s,
        "present_ticks": bus.present_ticks().tolist(),
        "q_motor_mm": sim.q_motor_mm.tolist(),
        "counts": dict(bus.counts),
    }
    emit(summary)
    return summary


def _servo_on_bus(
    bus: SimulatedServoBus,
    url: DynamixelUrl,
    rig: RigConfig,
    alpha: float,
    seconds: float | None,
    stop: Callable[[], bool],
) -> ServoSummary:
    """The visual servo on the bus's camera through a Dynamixel link; the link is closed."""
    link = open_dynamixel_link(
        url,
        rig.dynamixel,
        n_tendons=rig.n_tendons,
        q_limit_mm=rig.controller.q_limit_mm,
        rate_limit_mm_s=rig.controller.rate_limit_mm_s,
    )
    try:
        estimator = make_estimator("iir", alpha=alpha)
        return run_servo(rig, estimator, bus.next_frame, link, seconds=seconds, stop=stop)
    finally:
        link.close()
