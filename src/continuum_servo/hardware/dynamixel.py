r"""Dynamixel motors (Protocol 2.0) as a robot link: ``--robot dynamixel://DEVICE?ids=...``.

:class:`DynamixelLink` is a :class:`~continuum_servo.hardware.link.RobotLink` over the
ROBOTIS ``dynamixel-sdk`` (``PortHandler``, ``PacketHandler(2.0)``, ``GroupSyncWrite``,
``GroupSyncRead``): X-series servos in extended position mode (operating mode 4), one
sync write of the goal positions per set-point and one sync read of the present
positions per poll. The rules are the other links' (docs/hardware.md, "Dynamixel"):

- set-points are clipped to ``+-q_limit_mm`` and rate limited to ``rate_limit_mm_s``
  here, and the servos' profile velocity is set to the same rate, so the motors never
  move faster even if a goal jumps;
- ``robot_alive()`` is false when no sync read succeeded for ``state_timeout_s`` (a
  servo that stops answering, a cable pulled, CRC errors on every reply, a servo
  reporting a hardware error): the servo loop then holds and the motors stay at their
  last goal;
- :meth:`DynamixelLink.hold` sets every goal to the last present position;
- on close (and on any error during start-up) the motors hold, then keep torque on
  (``on_exit = "hold"``, the default) or are released (``on_exit = "release"``).

Tendon and motor coordinates (per tendon ``i`` on motor ``m(i)``, sign ``s_i``, zero
``z_m`` ticks, ``mm_per_rev`` of tendon travel per motor turn, 4096 ticks per turn):

.. math::
    q_i = s_i \, \frac{p_{m(i)} - z_{m(i)}}{4096} \, \text{mm\_per\_rev}, \qquad
    p_m = z_m + \frac{4096}{\text{mm\_per\_rev}} \,
          \frac{1}{|T_m|} \sum_{i \in T_m} s_i q_i

with ``T_m`` the tendons on motor ``m``: one (``drive = "tendon"``) or an antagonistic
pair on a shared pulley (``drive = "pair"``, opposite signs), for which the goal is the
least-squares motor angle of the two tendon set-points.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from continuum_servo.config import FrozenModel
from continuum_servo.errors import InputError
from continuum_servo.hardware.link import Watchdog
from continuum_servo.hardware.protocol import State, StateFlags

__all__ = [
    "ADDR_GOAL_POSITION",
    "ADDR_HARDWARE_ERROR",
    "ADDR_OPERATING_MODE",
    "ADDR_PRESENT_POSITION",
    "ADDR_PROFILE_VELOCITY",
    "ADDR_TORQUE_ENABLE",
    "ALERT_BIT",
    "EXTENDED_POSITION_MODE",
    "MAX_EXTENDED_TICKS",
    "TICKS_PER_REV",
    "DynamixelBus",
    "DynamixelLink",
    "DynamixelRig",
    "DynamixelUrl",
    "MotorMap",
    "TendonMotor",
    "default_rig",
    "open_dynamixel_link",
    "parse_dynamixel_url",
    "parse_ids",
    "profile_velocity_units",
]

# X-series control table (XM430, XL430, XC430, XM540, ...), Protocol 2.0.
ADDR_MODEL_NUMBER = 0  # 2 bytes
ADDR_OPERATING_MODE = 11  # 1 byte, EEPROM: writable with torque off only
ADDR_TORQUE_ENABLE = 64  # 1 byte
ADDR_HARDWARE_ERROR = 70  # 1 byte, read-only: bit 5 overload, 2 overheating, 0 voltage
ADDR_PROFILE_VELOCITY = 112  # 4 bytes, 0.229 rev/min per unit, 0 = unlimited
ADDR_GOAL_POSITION = 116  # 4 bytes, signed
ADDR_PRESENT_POSITION = 132  # 4 bytes, signed
EXTENDED_POSITION_MODE = 4
ALERT_BIT = 0x80  # status packet error byte: the servo has a hardware error
TICKS_PER_REV = 4096
MAX_EXTENDED_TICKS = 1_048_575  # +-256 turns in extended position mode
PROFILE_VELOCITY_RPM = 0.229  # rev/min per profile-velocity unit
DEFAULT_BAUD = 57_600  # the servos' factory setting


@dataclass(frozen=True)
class DynamixelUrl:
    """A parsed ``dynamixel://DEVICE?ids=1,2&baud=N&mm_per_rev=X`` address.

    Attributes
    ----------
    device : str
        Serial port of the U2D2 / USB adapter (``/dev/ttyUSB0``, ``COM3``).
    ids : tuple of int
        The servos on the bus, each in [0, 252].
    baud : int
        Bus baud rate (the servos' Baud Rate setting), default 57600.
    mm_per_rev : float
        Tendon travel per motor turn, mm (pi times the pulley diameter).
    """

    device: str
    ids: tuple[int, ...]
    baud: int
    mm_per_rev: float

    def __str__(self) -> str:
        ids = ",".join(str(i) for i in self.ids)
        return (
            f"dynamixel://{self.device}?ids={ids}&baud={self.baud}&mm_per_rev={self.mm_per_rev:g}"
        )


def _query_fields(text: str, query: str, field: str) -> dict[str, str]:
    fields: dict[str, str] = {}
    for part in filter(None, query.split("&")):
        key, sep, value = part.partition("=")
        if not sep or key not in {"ids", "baud", "mm_per_rev"}:
            raise InputError(f"'{text}': unknown query field '{key}'", field=field)
        fields[key] = value
    return fields


def parse_ids(text: str, source: str, *, field: str | None = None) -> tuple[int, ...]:
    """``"1,2,3,4"`` -> ``(1, 2, 3, 4)``: distinct servo ids in [0, 252]; errors name ``source``
    (and the library ``field`` that holds it, if any)."""
    parts = text.split(",")
    if not all(p.strip().isdigit() and int(p) <= 252 for p in parts):
        raise InputError(f"{source} must be integers in [0, 252], got '{text}'", field=field)
    ids = tuple(int(p) for p in parts)
    if len(set(ids)) != len(ids):
        raise InputError(f"{source} repeats an id: '{text}'", field=field)
    return ids


def parse_dynamixel_url(text: str, *, field: str = "robot") -> DynamixelUrl:
    """Parse ``dynamixel://DEVICE?ids=1,2,3,4&baud=1000000&mm_per_rev=6.28``.

    ``ids`` and ``mm_per_rev`` are required, ``baud`` defaults to 57600.

    Raises
    ------
    InputError
        One line naming ``field`` (the library field that holds ``text``) and the URL's
        query field.
    """
    text = text.strip()
    if not text.startswith("dynamixel://"):
        raise InputError(f"'{text}': expected dynamixel://DEVICE?ids=...", field=field)
    device, _, query = text[len("dynamixel://") :].partition("?")
    if not device:
        raise InputError(f"'{text}': the serial device is missing", field=field)
    fields = _query_fields(text, query, field)
    if "ids" not in fields or "mm_per_rev" not in fields:
        missing = "ids" if "ids" not in fields else "mm_per_rev"
        raise InputError(f"'{text}': field '{missing}' is required", field=field)
    ids = parse_ids(fields["ids"], f"'{text}': field 'ids'", field=field)
    baud_text = fields.get("baud", str(DEFAULT_BAUD))
    if not baud_text.isdigit() or int(baud_text) <= 0:
        raise InputError(f"'{text}': field 'baud' must be a positive integer", field=field)
    try:
        mm_per_rev = float(fields["mm_per_rev"])
    except ValueError:
        mm_per_rev = math.nan
    if not (math.isfinite(mm_per_rev) and mm_per_rev > 0):
        raise InputError(f"'{text}': field 'mm_per_rev' must be a number > 0", field=field)
    return DynamixelUrl(device, ids, int(baud_text), mm_per_rev)


class TendonMotor(FrozenModel):
    """One tendon's motor in the rig file's ``[dynamixel]`` table.

    Parameters
    ----------
    id : int
        The servo's id on the bus (one of the URL's ``ids``).
    sign : {1, -1}
        +1 when a positive motor turn pulls the tendon.
    zero : "start" or int
        Homing: ``"start"`` takes the position at start-up as tendon zero; an integer is
        a stored offset, the present position (ticks) at which the tendon is at zero.
    drive : {"tendon", "pair"}
        One motor for this tendon, or one motor shared with the antagonistic tendon on a
        common pulley (the two then have the same id and zero and opposite signs).
    """

    id: int = Field(ge=0, le=252)
    sign: Literal[1, -1] = 1
    zero: Literal["start"] | int = "start"
    drive: Literal["tendon", "pair"] = "tendon"

    @model_validator(mode="after")
    def _zero_in_range(self) -> TendonMotor:
        if isinstance(self.zero, int) and abs(self.zero) > MAX_EXTENDED_TICKS:
            raise ValueError(f"zero must be within +-{MAX_EXTENDED_TICKS} ticks")
        return self


class DynamixelRig(FrozenModel):
    """The rig file's ``[dynamixel]`` table: which motor drives which tendon, and how.

    Parameters
    ----------
    tendons : list of TendonMotor
        One entry per tendon, in tendon order (tendon ``i`` at ``beta_i = 2 pi i / n``).
    on_exit : {"hold", "release"}
        After the last goal (exit, error): keep torque on at the held position, or
        switch torque off.
    """

    tendons: tuple[TendonMotor, ...]
    on_exit: Literal["hold", "release"] = "hold"

    @model_validator(mode="after")
    def _drives_consistent(self) -> DynamixelRig:
        by_id: dict[int, list[TendonMotor]] = {}
        for t in self.tendons:
            by_id.setdefault(t.id, []).append(t)
        for motor_id, group in by_id.items():
            drives = {t.drive for t in group}
            if drives == {"tendon"} and len(group) == 1:
                continue
            if drives != {"pair"} or len(group) != 2:
                raise ValueError(
                    f"motor id {motor_id}: one 'tendon' drive or exactly two 'pair' tendons"
                )
            a, b = group
            if a.sign == b.sign or a.zero != b.zero:
                raise ValueError(f"motor id {motor_id}: a pair needs opposite signs, one zero")
        return self


def default_rig(ids: Sequence[int], n_tendons: int) -> DynamixelRig:
    """Tendon ``i`` on motor ``ids[i]``, sign +1, zero at start (the rig file's default)."""
    if len(ids) != n_tendons:
        raise InputError(
            f"{len(ids)} ids for {n_tendons} tendons; give a [dynamixel] table in "
            "the rig file for a pair drive",
            field="robot",
        )
    return DynamixelRig(tendons=tuple(TendonMotor(id=i) for i in ids))


@dataclass(frozen=True)
class MotorMap:
    """Tendon displacements (mm) <-> motor positions (ticks), the module's equation.

    Attributes
    ----------
    motor_of : ndarray of int, shape (n,)
        Index into ``ids`` of each tendon's motor.
    sign : ndarray, shape (n,)
        +-1 per tendon.
    ids : tuple of int, length m
        Motor ids, in bus order.
    zero_ticks : ndarray of int, shape (m,)
        Present position at tendon zero, per motor.
    mm_per_rev : float
    """

    motor_of: NDArray[np.intp]
    sign: NDArray[np.float64]
    ids: tuple[int, ...]
    zero_ticks: NDArray[np.int64]
    mm_per_rev: float

    @classmethod
    def build(cls, rig: DynamixelRig, mm_per_rev: float, zero_ticks: Mapping[int, int]) -> MotorMap:
        """From the rig, with each motor's zero (ticks) already resolved."""
        ids = tuple(dict.fromkeys(t.id for t in rig.tendons))
        return cls(
            motor_of=np.array([ids.index(t.id) for t in rig.tendons], dtype=np.intp),
            sign=np.array([t.sign for t in rig.tendons], dtype=np.float64),
            ids=ids,
            zero_ticks=np.array([zero_ticks[i] for i in ids], dtype=np.int64),
            mm_per_rev=mm_per_rev,
        )

    @property
    def mm_per_tick(self) -> float:
        """Tendon travel per tick, mm (``mm_per_rev / 4096``)."""
        return self.mm_per_rev / TICKS_PER_REV

    def ticks_from_tendons(self, q_mm: ArrayLike) -> NDArray[np.int64]:
        """Goal positions ``p`` (m,) ticks for tendon set-points ``q`` (n,) mm, rounded."""
        signed = np.asarray(q_mm, dtype=np.float64) * self.sign
        m = len(self.ids)
        mean_mm = np.bincount(self.motor_of, signed, m) / np.bincount(self.motor_of, None, m)
        return self.zero_ticks + np.rint(mean_mm / self.mm_per_tick).astype(np.int64)

    def tendons_from_ticks(self, ticks: ArrayLike) -> NDArray[np.float64]:
        """Tendon displacements ``q`` (n,) mm for motor positions ``p`` (m,) ticks."""
        rel = np.asarray(ticks, dtype=np.int64) - self.zero_ticks
        return self.sign * rel[self.motor_of] * self.mm_per_tick


def profile_velocity_units(rate_limit_mm_s: float, mm_per_rev: float) -> int:
    r"""Profile Velocity (0.229 rev/min units) for a tendon speed limit, rounded down (>= 1).

    .. math:: v = \left\lfloor \frac{60\, \dot q_{max}}{0.229\, \text{mm\_per\_rev}}
              \right\rfloor
    """
    return max(1, math.floor(60.0 * rate_limit_mm_s / mm_per_rev / PROFILE_VELOCITY_RPM))


def _le32(value: int) -> list[int]:
    return list((int(value) & 0xFFFFFFFF).to_bytes(4, "little"))


class DynamixelBus:
    """The SDK objects of one bus: port, Protocol 2.0 handler, sync read and sync write.

    Every method returns its problem rather than raising; :class:`DynamixelLink` decides what an
    error means. ``reason(result)`` names an SDK communication result for counters.

    Raises
    ------
    InputError
        ``dynamixel-sdk`` missing, the device cannot be opened, or the baud rate is not
        one the SDK supports.
    """

    TRIES = 3

    def __init__(self, url: DynamixelUrl, *, field: str = "robot") -> None:
        try:
            import dynamixel_sdk as sdk
        except ImportError:
            raise InputError(
                "dynamixel needs dynamixel-sdk: pip install 'continuum-servo[dynamixel]'",
                field=field,
            ) from None
        self.sdk = sdk
        self.url = url
        self.port = sdk.PortHandler(url.device)
        try:
            self.port.openPort()
        except OSError as exc:  # pyserial's SerialException is an OSError
            # pyserial nests the OS error in its message; its errno is the useful part.
            errno = exc.errno if isinstance(exc.errno, int) else None
            detail = os.strerror(errno) if errno else "not a serial port"
            raise InputError(f"cannot open '{url.device}': {detail}", field=field) from None
        if not self.port.setBaudRate(url.baud):
            self.port.closePort()
            raise InputError(f"baud {url.baud} is not supported by dynamixel-sdk", field=field)
        self.packet = sdk.PacketHandler(2.0)
        self.reader = sdk.GroupSyncRead(self.port, self.packet, ADDR_PRESENT_POSITION, 4)
        self.writer = sdk.GroupSyncWrite(self.port, self.packet, ADDR_GOAL_POSITION, 4)
        self.ids: tuple[int, ...] = ()

    def use(self, ids: Sequence[int]) -> None:
        """Sync-read and sync-write these motors from now on."""
        self.ids = tuple(ids)
        self.reader.clearParam()
        for i in self.ids:
            self.reader.addParam(i)

    def reason(self, result: int) -> str:
        """Counter name of an SDK result (``rx_timeout``, ``rx_corrupt``, ...)."""
        names = {
            self.sdk.COMM_RX_TIMEOUT: "rx_timeout",
            self.sdk.COMM_RX_CORRUPT: "rx_corrupt",
            self.sdk.COMM_TX_FAIL: "tx_fail",
            self.sdk.COMM_PORT_BUSY: "port_busy",
            self.sdk.COMM_TX_ERROR: "tx_error",
        }
        return names.get(result, f"comm_{result}")

    def _exchange(self, call: Callable[[], tuple[Any, ...]]) -> tuple[Any, int, int]:
        """``call()`` -> ``(..., result, error)``, retried on a communication failure.

        A lost or corrupt status packet is retried up to :attr:`TRIES` times in all (the
        instructions used here are idempotent); an error the servo reports is not.
        """
        for _ in range(self.TRIES):
            *value, result, error = call()
            if result == self.sdk.COMM_SUCCESS:
                break
        return (value[0] if value else None), result, error

    def ping(self, motor_id: int) -> tuple[bool, str | None]:
        """Whether the servo answers, and the problem it reports or why it does not."""
        _, result, error = self._exchange(lambda: self.packet.ping(self.port, motor_id))
        return result == self.sdk.COMM_SUCCESS, self._problem(result, error)

    def write(self, motor_id: int, address: int, size: Literal[1, 4], value: int) -> str | None:
        """Write and wait for the status packet; None on success, else the problem."""
        if size == 1:
            _, result, error = self._exchange(
                lambda: self.packet.write1ByteTxRx(self.port, motor_id, address, value)
            )
        else:
            _, result, error = self._exchange(
                lambda: self.packet.write4ByteTxRx(
                    self.port, motor_id, address, int(value) & 0xFFFFFFFF
                )
            )
        return self._problem(result, error)

    def read_byte(self, motor_id: int, address: int) -> int | str:
        """One byte of the control table, or the problem."""
        value, result, error = self._exchange(
            lambda: self.packet.read1ByteTxRx(self.port, motor_id, address)
        )
        problem = self._problem(result, error)
        return int(value) if problem is None else problem

    def _problem(self, result: int, error: int) -> str | None:
        if result != self.sdk.COMM_SUCCESS:
            return self.packet.getTxRxResult(result).removeprefix("[TxRxResult] ")
        if error:
            return self.packet.getRxPacketError(error).removeprefix("[RxPacketError] ")
        return None

    def read_positions(self) -> NDArray[np.int64] | str:
        """Present positions (m,) ticks of :attr:`ids` by one sync read, or the failure reason.

        ``GroupSyncRead.txPacket`` sends the SYNC_READ; the replies are read with the
        packet handler's ``readRx``, as ``GroupSyncRead.rxPacket`` does, but keeping
        each reply's error byte: a servo whose alert bit is set (overload, overheating,
        voltage: it has switched its own torque off) fails the read as
        ``hardware_alert``.
        """
        result = self.reader.txPacket()
        if result != self.sdk.COMM_SUCCESS:
            return self.reason(result)
        values = []
        for motor_id in self.ids:
            data, result, error = self.packet.readRx(self.port, motor_id, 4)
            if result != self.sdk.COMM_SUCCESS:
                return self.reason(result)
            if error & ALERT_BIT:
                return "hardware_alert"
            values.append(int.from_bytes(bytes(data[:4]), "little", signed=True))
        return np.array(values, dtype=np.int64)

    def write_goals(self, ticks: ArrayLike) -> str | None:
        """Goal positions (m,) ticks of :attr:`ids` by one sync write; None or the reason."""
        self.writer.clearParam()
        for motor_id, value in zip(self.ids, np.asarray(ticks).tolist(), strict=True):
            self.writer.addParam(motor_id, _le32(value))
        result = self.writer.txPacket()
        return None if result == self.sdk.COMM_SUCCESS else self.reason(result)

    def close(self) -> None:
        """Close the port."""
        self.port.closePort()


class DynamixelLink:
    """A :class:`~continuum_servo.hardware.link.RobotLink` on Dynamixel servos.

    Build it with :func:`open_dynamixel_link` (which homes and enables the motors).

    Parameters
    ----------
    bus : DynamixelBus
        Opened, with :meth:`DynamixelBus.use` set to ``motors.ids``.
    motors : MotorMap
    q_limit_mm, rate_limit_mm_s : float
        Position and speed limits of the tendon set-points, mm and mm/s.
    q_start_mm : array_like, shape (n,)
        Measured tendon positions at start-up (the rate limiter starts there).
    on_exit : {"hold", "release"}
    state_timeout_s : float
        The robot is lost when no sync read succeeded for this long.
    heartbeat_period_s : float
        :meth:`keepalive` reads the positions when the bus was idle this long.
    clock : callable
        Monotonic clock, s.
    """

    def __init__(
        self,
        bus: DynamixelBus,
        motors: MotorMap,
        *,
        q_limit_mm: float,
        rate_limit_mm_s: float,
        q_start_mm: ArrayLike,
        on_exit: Literal["hold", "release"] = "hold",
        state_timeout_s: float = 0.5,
        heartbeat_period_s: float = 0.05,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bus = bus
        self.motors = motors
        self.q_limit_mm = q_limit_mm
        self.rate_limit_mm_s = rate_limit_mm_s
        self.on_exit = on_exit
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        self.watchdog = Watchdog(state_timeout_s, clock)
        self.state: State | None = None
        self.errors: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.limited = 0
        self._seq = 0
        self._flags = StateFlags.HOLDING  # no set-point yet: the motors hold where they are
        self._command_mm = np.asarray(q_start_mm, dtype=np.float64).copy()
        self._present_ticks: NDArray[np.int64] | None = None
        self._last_send_s: float | None = None
        self._last_bus_s = -math.inf

    @property
    def n_tendons(self) -> int:
        """Number of tendons."""
        return int(self.motors.motor_of.size)

    def limit(self, q_mm: ArrayLike) -> NDArray[np.float64]:
        r"""Clip ``q`` (n,) mm to ``+-q_limit_mm`` and to ``rate_limit_mm_s`` since the last send.

        .. math:: q' = \operatorname{clip}(q_{prev} + \operatorname{clip}(q - q_{prev},
                  \pm \dot q_{max} \Delta t), \pm q_{max})
        """
        q = np.asarray(q_mm, dtype=np.float64)
        if q.shape != (self.n_tendons,) or not np.all(np.isfinite(q)):
            raise ValueError(f"set-points must be {self.n_tendons} finite values, got {q!r}")
        now = self.clock()
        dt = self.heartbeat_period_s if self._last_send_s is None else now - self._last_send_s
        step = self.rate_limit_mm_s * max(dt, 0.0)
        wanted = np.clip(q, -self.q_limit_mm, self.q_limit_mm)
        limited = np.clip(wanted, self._command_mm - step, self._command_mm + step)
        limited = np.clip(limited, -self.q_limit_mm, self.q_limit_mm)
        if np.any(limited != q):
            self.limited += 1
            self._flags |= StateFlags.LIMITED
        else:
            self._flags &= ~StateFlags.LIMITED
        return limited

    def send_setpoints(self, q_mm: ArrayLike) -> None:
        """Limit ``q`` (n,) mm and sync-write the goal positions."""
        q = self.limit(q_mm)
        self._last_send_s = self.clock()
        problem = self.bus.write_goals(self.motors.ticks_from_tendons(q))
        self._last_bus_s = self._last_send_s
        if problem is not None:
            self.errors[f"write_{problem}"] += 1
            return
        self._command_mm = q
        self._seq += 1
        self.sent["SETPOINT"] += 1
        self._flags &= ~StateFlags.HOLDING

    def keepalive(self) -> None:
        """Read the positions when the bus was idle for ``heartbeat_period_s``."""
        if self.clock() - self._last_bus_s >= self.heartbeat_period_s:
            self.poll()

    def hold(self) -> None:
        """Set every goal to the last present position (the motors stop where they are)."""
        if self._present_ticks is None:
            return  # never read: the goals are still the positions found at start-up
        problem = self.bus.write_goals(self._present_ticks)
        self._last_bus_s = self.clock()
        if problem is not None:
            self.errors[f"write_{problem}"] += 1
            return
        self._command_mm = self.motors.tendons_from_ticks(self._present_ticks)
        self.sent["HOLD"] += 1
        self._flags |= StateFlags.HOLDING

    def poll(self, timeout_s: float = 0.0) -> list[tuple[NDArray[np.uint8], float]]:
        """One sync read of the present positions; a success updates :attr:`state`.

        A Dynamixel bus carries no camera: the list of frames is always empty, and
        ``timeout_s`` is not waited (the read itself takes the bus's round trip).
        """
        got = self.bus.read_positions()
        self._last_bus_s = self.clock()
        if isinstance(got, str):
            self.errors[f"read_{got}"] += 1
            return []
        self._present_ticks = got
        self.watchdog.feed()
        self.state = State(
            self.motors.tendons_from_ticks(got),
            self._command_mm.copy(),
            self._flags,
            self._seq,
            sum(self.errors.values()),
        )
        return []

    def robot_alive(self) -> bool:
        """A sync read succeeded within ``state_timeout_s``."""
        return not self.watchdog.expired()

    def counters(self) -> dict[str, object]:
        """Goals written, holds, bus errors by reason, robot losses, limited set-points."""
        return {
            "sent": dict(self.sent),
            "errors": dict(self.errors),
            "robot_lost": self.watchdog.expirations,
            "limited": self.limited,
        }

    def close(self) -> None:
        """Hold (best effort), release torque if ``on_exit = "release"``, close the port."""
        try:
            self.poll()
            self.hold()
            if self.on_exit == "release":
                for motor_id in self.motors.ids:
                    self.bus.write(motor_id, ADDR_TORQUE_ENABLE, 1, 0)
        finally:
            self.bus.close()


def _resolve_zeros(
    rig: DynamixelRig, start_ticks: NDArray[np.int64], ids: Sequence[int]
) -> dict[int, int]:
    stored = {t.id: t.zero for t in rig.tendons}
    return {
        i: int(start_ticks[k]) if stored[i] == "start" else int(stored[i])
        for k, i in enumerate(ids)
    }


def _configure(bus: DynamixelBus, ids: Sequence[int], profile_units: int) -> str | None:
    """Torque off, extended position mode, profile velocity; the first problem or None.

    The operating mode lives in EEPROM: it is written only when it differs.
    """
    for motor_id in ids:
        problem = bus.write(motor_id, ADDR_TORQUE_ENABLE, 1, 0)
        mode = bus.read_byte(motor_id, ADDR_OPERATING_MODE) if problem is None else problem
        if isinstance(mode, str):
            return f"servo id {motor_id}: {mode}"
        if mode != EXTENDED_POSITION_MODE:
            problem = bus.write(motor_id, ADDR_OPERATING_MODE, 1, EXTENDED_POSITION_MODE)
        if problem is None:
            problem = bus.write(motor_id, ADDR_PROFILE_VELOCITY, 4, profile_units)
        if problem is not None:
            return f"servo id {motor_id}: {problem}"
    return None


def _start(
    bus: DynamixelBus, rig: DynamixelRig, url: DynamixelUrl, rate_limit_mm_s: float
) -> tuple[MotorMap, NDArray[np.int64]]:
    """Configure, home and enable the motors; a problem raises a one-line message."""
    ids = tuple(dict.fromkeys(t.id for t in rig.tendons))
    problem = _configure(bus, ids, profile_velocity_units(rate_limit_mm_s, url.mm_per_rev))
    if problem is not None:
        raise RuntimeError(problem)
    bus.use(ids)
    for _ in range(bus.TRIES):
        start = bus.read_positions()
        if not isinstance(start, str):
            break
    if isinstance(start, str):
        raise RuntimeError(f"reading the present positions: {start}")
    motors = MotorMap.build(rig, url.mm_per_rev, _resolve_zeros(rig, start, ids))
    # Goal = present before torque on: enabling torque never moves a motor.
    problem = bus.write_goals(start)
    if problem is not None:
        raise RuntimeError(f"writing the goal positions: {problem}")
    for motor_id in ids:
        problem = bus.write(motor_id, ADDR_TORQUE_ENABLE, 1, 1)
        if problem is not None:
            raise RuntimeError(f"servo id {motor_id}: torque on: {problem}")
    return motors, start


def open_dynamixel_link(
    url: DynamixelUrl | str,
    rig: DynamixelRig | None,
    *,
    n_tendons: int,
    q_limit_mm: float,
    rate_limit_mm_s: float,
    state_timeout_s: float = 0.5,
    field: str = "robot",
) -> DynamixelLink:
    """Open the bus, check every servo answers, home, enable torque: a ready link.

    Parameters
    ----------
    url : DynamixelUrl or str
        ``dynamixel://DEVICE?ids=...&baud=...&mm_per_rev=...``.
    rig : DynamixelRig or None
        The rig file's ``[dynamixel]`` table; None: tendon ``i`` on ``ids[i]``, sign +1,
        zero at start.
    n_tendons : int
        Tendons of the rig; the table must have one entry each.
    q_limit_mm, rate_limit_mm_s : float
        The controller's limits (the rig's ``[controller]``), enforced again here.
    state_timeout_s : float
        See :class:`DynamixelLink`.
    field : str
        The library field that holds ``url``, named in error messages.

    Raises
    ------
    InputError
        One line: the device is missing, a servo does not answer (PING), the rig table
        does not match the URL's ids or the tendon count, or start-up failed (the motors
        are then released again, as they were found).
    """
    if isinstance(url, str):
        url = parse_dynamixel_url(url, field=field)
    rig = default_rig(url.ids, n_tendons) if rig is None else rig
    used = {t.id for t in rig.tendons}
    if len(rig.tendons) != n_tendons or used != set(url.ids):
        raise InputError(
            f"the rig's [dynamixel] table has {len(rig.tendons)} tendons on ids "
            f"{sorted(used)}; expected {n_tendons} tendons on ids {sorted(url.ids)}",
            field=field,
        )
    bus = DynamixelBus(url, field=field)
    try:
        for motor_id in url.ids:
            answered, problem = bus.ping(motor_id)
            if not answered:
                raise InputError(
                    f"servo id {motor_id} on {url.device} does not answer at "
                    f"{url.baud} baud: {problem}",
                    field=field,
                )
            if problem is not None:
                raise InputError(f"servo id {motor_id} on {url.device}: {problem}", field=field)
        try:
            motors, start = _start(bus, rig, url, rate_limit_mm_s)
        except RuntimeError as exc:
            for motor_id in url.ids:
                bus.write(motor_id, ADDR_TORQUE_ENABLE, 1, 0)
            raise InputError(f"{url.device}: {exc}", field=field) from None
    except BaseException:
        bus.close()
        raise
    return DynamixelLink(
        bus,
        motors,
        q_limit_mm=q_limit_mm,
        rate_limit_mm_s=rate_limit_mm_s,
        q_start_mm=motors.tendons_from_ticks(start),
        on_exit=rig.on_exit,
        state_timeout_s=state_timeout_s,
    )
