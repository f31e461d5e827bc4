"""Byte transports for protocol packets: UDP datagrams and COBS-framed serial lines.

Addresses are URLs (docs/hardware.md)::

    udp://127.0.0.1:9870                 UDP, loopback
    udp://192.168.1.20:9870              UDP to a remote robot: needs allow_remote=True
    serial:///dev/ttyUSB0?baud=115200    serial port (pyserial); COM3 on Windows
    serial://loop://                     pyserial's in-process loopback
    serial://socket://127.0.0.1:7000     pyserial network URLs: loopback only by default

A remote (non-loopback) host is refused unless the caller passes ``allow_remote=True``
(the CLI's ``--allow-remote``): commands to a real catheter go only where the user said.
For serial, only local device paths (and ``loop://``) are local; a pyserial URL that can
open a network connection (``socket://``, ``rfc2217://``, ``spy://`` around one, ...)
counts as remote unless its host is loopback. The refusal happens while parsing, before
any socket or port is opened.

Receiving is bounded: one :meth:`UdpTransport.recv` call returns at most ``max_packets``
datagrams, so a flood costs counted drops (in the kernel's socket buffer, reported on
Linux through ``SO_RXQ_OVFL``) and never the caller's control period.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

from continuum_servo.errors import InputError, mention
from continuum_servo.hardware.protocol import MAX_PACKET_BYTES

__all__ = [
    "MAX_PACKETS_PER_RECV",
    "Endpoint",
    "LinkDown",
    "SerialTransport",
    "Transport",
    "UdpTransport",
    "cobs_decode",
    "cobs_encode",
    "open_transport",
    "parse_endpoint",
]

DEFAULT_PORT = 9870
DEFAULT_BAUD = 115_200
# Datagrams taken per recv call: a 30 Hz loop needs a handful; a flood waits in the kernel.
MAX_PACKETS_PER_RECV = 64
# Serial bytes taken per recv call (about 5 ms of a 115200-baud line is 64 bytes; a USB
# CDC link is faster): bounded like the datagrams.
MAX_SERIAL_BYTES_PER_RECV = 65536
# SO_RXQ_OVFL (Linux, asm-generic/socket.h): ancillary uint32, datagrams dropped so far.
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_LOCAL_SERIAL_URLS = ("loop://",)  # pyserial URL handlers that never leave the process


class LinkDown(InputError):
    """The link's port went away (a serial adapter unplugged): one line, exit status 2."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed link address.

    Attributes
    ----------
    scheme : {"udp", "serial"}
    host, port : UDP host (IP address or name) and port; unused for serial.
    device : pyserial port name or URL; unused for UDP.
    baud : serial baud rate.
    local : whether the link stays on this machine (loopback host, local serial device):
        only a local link may run without a key.
    """

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD
    local: bool = True

    def __str__(self) -> str:
        if self.scheme == "udp":
            host = f"[{self.host}]" if ":" in self.host else self.host
            return f"udp://{host}:{self.port}"
        return f"serial://{self.device}?baud={self.baud}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _serial_is_local(device: str) -> bool:
    """A local device path or name, ``loop://``, or a pyserial URL to a loopback host."""
    if "://" not in device:
        return True
    if device.startswith(_LOCAL_SERIAL_URLS):
        return True
    parts = urlsplit(device)
    if parts.scheme in ("socket", "rfc2217"):
        try:
            return parts.hostname is not None and _is_loopback(parts.hostname)
        except ValueError:
            return False
    return False  # spy://, hwgrep:// and others may wrap a network URL


def _parse_host_port(text: str, field: str, *, allow_port_zero: bool) -> tuple[str, int]:
    if text.startswith("["):  # [IPv6]:port
        host, sep, rest = text[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else ""
        if not sep or not rest.startswith(":"):
            raise InputError(f"'{text}': expected [IPV6]:PORT", field=field)
    else:
        host, sep, port_text = text.rpartition(":")
        if not sep:
            raise InputError(
                f"'{text}': expected HOST:PORT (e.g. 127.0.0.1:{DEFAULT_PORT})", field=field
            )
    if not host:
        raise InputError(f"'{text}': the host is missing (e.g. 127.0.0.1)", field=field)
    lowest = 0 if allow_port_zero else 1
    if not port_text.isdigit() or not lowest <= int(port_text) <= 65535:
        raise InputError(f"'{text}': port must be an integer in [{lowest}, 65535]", field=field)
    return host, int(port_text)


def parse_endpoint(
    text: str, *, field: str = "robot", allow_remote: bool = False, allow_port_zero: bool = False
) -> Endpoint:
    """Parse ``udp://HOST:PORT``, ``HOST:PORT`` (UDP) or ``serial://DEVICE[?baud=N]``.

    Parameters
    ----------
    text : str
        The address as the user typed it.
    field : str
        The library field that holds ``text`` (``robot``, ``listen``), for error messages.
    allow_remote : bool
        Permit a non-loopback UDP host or a serial URL that may reach another machine.
        Without it only 127.0.0.0/8, ::1 and ``localhost``, local serial devices and
        pyserial URLs to loopback hosts are accepted.
    allow_port_zero : bool
        Accept port 0 (a listening socket then picks a free port).

    Returns
    -------
    Endpoint

    Raises
    ------
    InputError
        One line naming ``field`` and what is wrong.
    """
    text = text.strip()
    if text.startswith("serial://"):
        rest = text[len("serial://") :]
        device, _, query = rest.partition("?")
        if not device:
            raise InputError(f"'{text}': the serial device is missing", field=field)
        baud = DEFAULT_BAUD
        if query:
            fields = parse_qs(query, keep_blank_values=True)
            unknown = set(fields) - {"baud"}
            if unknown:
                raise InputError(
                    f"'{text}': unknown query field '{sorted(unknown)[0]}'", field=field
                )
            value = fields["baud"][-1]
            if not value.isdigit() or int(value) <= 0:
                raise InputError(f"'{text}': field 'baud' must be a positive integer", field=field)
            baud = int(value)
        local = _serial_is_local(device)
        if not local and not allow_remote:
            raise InputError(
                f"serial URL '{device}' may reach another machine; "
                f"pass {mention('allow_remote')} to use it",
                field=field,
            )
        return Endpoint("serial", device=device, baud=baud, local=local)
    if "://" in text and not text.startswith("udp://"):
        scheme = text.split("://", 1)[0]
        raise InputError(
            f"'{text}': scheme '{scheme}' unknown (use udp:// or serial://)", field=field
        )
    host, port = _parse_host_port(
        text.removeprefix("udp://"), field, allow_port_zero=allow_port_zero
    )
    local = _is_loopback(host)
    if not allow_remote and not local:
        raise InputError(
            f"host '{host}' is not loopback; pass {mention('allow_remote')} to use a remote robot",
            field=field,
        )
    return Endpoint("udp", host=host, port=port, local=local)


class Transport(Protocol):
    """Moves whole packets. ``recv`` waits at most ``timeout_s`` for the first one.

    ``rejected`` counts what the transport itself refused (``framing``: a malformed
    serial frame; ``foreign``: a datagram from another address than the peer a client
    talks to); ``dropped`` counts what was lost without being read (``kernel``: socket
    buffer overflows; ``write_timeout``: a serial write the peer did not take in time).
    """

    rejected: Counter[str]
    dropped: Counter[str]

    @property
    def stalled(self) -> bool:
        """Whether the peer stopped taking what is sent (a serial write timed out)."""
        ...

    def send(self, data: bytes, to: Any = None) -> bool:
        """Send one packet to ``to`` or the current peer; False if it did not go out."""
        ...

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """Return the packets that arrived (boundedly many), each with its source (None
        for serial)."""
        ...

    def accept_peer(self, source: Any) -> None:
        """Reply to ``source`` from now on (a robot learns its controller's address)."""
        ...

    def close(self) -> None:
        """Release the socket or port."""
        ...


class UdpTransport:
    """UDP datagram transport.

    Parameters
    ----------
    bind : (host, port)
        Local address; port 0 picks a free one (see :attr:`local_address`).
    peer : (host, port) or None
        Where :meth:`send` goes. A server (the robot) starts without a peer and is told
        its controller's address via :meth:`accept_peer`.
    only_from_peer : bool
        Drop (and count as ``foreign``) every datagram whose source is not ``peer``: a
        controller listens to the robot it connected to and nobody else.
    max_packets : int
        Datagrams returned per :meth:`recv` call at most.
    rcvbuf_bytes : int
        Kernel receive buffer asked for (frames arrive in bursts of chunks: 4 MiB
        avoids drops; Linux caps it at ``net.core.rmem_max``).
    """

    def __init__(
        self,
        bind: tuple[str, int],
        peer: tuple[str, int] | None = None,
        *,
        only_from_peer: bool = False,
        max_packets: int = MAX_PACKETS_PER_RECV,
        rcvbuf_bytes: int = 4 * 1024 * 1024,
    ) -> None:
        family = socket.AF_INET6 if ":" in bind[0] else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
            self._sock.bind(bind)
        except OSError as exc:
            self._sock.close()
            raise InputError(
                f"cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror or exc}"
            ) from None
        self._sock.setblocking(False)
        self._overflow = _enable_overflow_count(self._sock)
        self._overflow_seen = 0
        self.peer = peer
        self.only_from_peer = only_from_peer
        self.max_packets = max_packets
        self.send_errors = 0
        self.rejected: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()

    @classmethod
    def client(cls, endpoint: Endpoint) -> UdpTransport:
        """A controller-side transport that talks to ``endpoint`` only, from a free port.

        Raises
        ------
        InputError
            The host name does not resolve.
        """
        try:
            infos = socket.getaddrinfo(endpoint.host, endpoint.port, type=socket.SOCK_DGRAM)
        except OSError as exc:  # socket.gaierror: unknown host, no network
            raise InputError(
                f"robot: cannot resolve host '{endpoint.host}': {exc.strerror or exc}"
            ) from None
        peer = infos[0][4][:2]
        if ":" in peer[0]:
            bind_host = "::1" if _is_loopback(peer[0]) else "::"
        else:
            # Loopback peers get a loopback-only socket; a remote one (allowed) any interface.
            bind_host = "127.0.0.1" if _is_loopback(peer[0]) else "0.0.0.0"
        return cls((bind_host, 0), peer=(peer[0], int(peer[1])), only_from_peer=True)

    @classmethod
    def server(cls, endpoint: Endpoint) -> UdpTransport:
        """A robot-side transport listening on ``endpoint``."""
        return cls((endpoint.host, endpoint.port))

    @property
    def stalled(self) -> bool:
        """A datagram socket never blocks on its peer."""
        return False

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        host, port = self._sock.getsockname()[:2]
        return host, int(port)

    def send(self, data: bytes, to: Any = None) -> bool:
        dest = self.peer if to is None else to
        if dest is None:
            return False
        try:
            self._sock.sendto(data, dest)
        except OSError:
            # ICMP port unreachable (peer not up yet) or a full buffer: UDP is lossy anyway.
            self.send_errors += 1
            return False
        return True

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        out: list[tuple[bytes, Any]] = []
        ready, _, _ = select.select([self._sock], [], [], max(timeout_s, 0.0))
        reads = 0
        while ready and reads < self.max_packets:
            reads += 1
            try:
                data, ancdata, _, source = self._sock.recvmsg(
                    MAX_PACKET_BYTES + 1024, socket.CMSG_SPACE(4) if self._overflow else 0
                )
            except BlockingIOError:
                break
            except OSError:  # ICMP error from an earlier send on Linux
                continue
            self._count_overflow(ancdata)
            source = (source[0], int(source[1]))
            if self.only_from_peer and source != self.peer:
                self.rejected["foreign"] += 1
                continue
            out.append((data, source))
        return out

    def _count_overflow(self, ancdata: list[tuple[int, int, bytes]]) -> None:
        for level, kind, value in ancdata:
            if level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(value) >= 4:
                # The kernel reports the socket's running total of dropped datagrams.
                (total,) = struct.unpack_from("=I", value)
                self.dropped["kernel"] += (total - self._overflow_seen) & 0xFFFFFFFF
                self._overflow_seen = total

    def accept_peer(self, source: Any) -> None:
        if source is not None:
            self.peer = (source[0], int(source[1]))

    def close(self) -> None:
        self._sock.close()


def _enable_overflow_count(sock: socket.socket) -> bool:
    """Ask the kernel to report its receive-buffer drops (Linux); False where unsupported."""
    if _SO_RXQ_OVFL is None:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
    except OSError:
        return False
    return True


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing (Cheshire and Baker 1999), without the delimiter.

    The output contains no zero byte, so ``0x00`` delimits frames on a serial line.
    """
    out = bytearray()
    block = bytearray()
    for byte in data:
        if byte == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(byte)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises ValueError on a malformed frame."""
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        end = i + code
        if code == 0 or end > len(data) or 0 in data[i + 1 : end]:
            raise ValueError("malformed COBS frame")
        out += data[i + 1 : end]
        i = end
        # A block shorter than 254 bytes stood before a zero, except at the very end.
        if code < 255 and i < len(data):
            out.append(0)
    return bytes(out)


class SerialTransport:
    """Packets over a serial line, each COBS-encoded and terminated by ``0x00``.

    Parameters
    ----------
    port : serial.Serial-like
        An open pyserial port (``read``, ``write``, ``in_waiting``); open it with a
        ``write_timeout`` (:meth:`open` uses :data:`WRITE_TIMEOUT_S`) so that a peer that
        stops reading cannot block the caller.
    name : str
        The port's name, for messages.
    retry_s : float
        After a write timeout, further writes are skipped (counted as dropped
        ``write_timeout``) and one is tried every ``retry_s``: each try may block up to
        the write timeout, the skipped ones do not.
    clock : callable
        Monotonic clock for ``retry_s``.
    """

    WRITE_TIMEOUT_S = 0.02

    def __init__(
        self,
        port: Any,
        *,
        name: str = "serial",
        retry_s: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._port = port
        self._clock = clock
        self._name = name
        self._buffer = bytearray()
        self._resync = False
        self._stalled_since: float | None = None
        self.retry_s = retry_s
        self.rejected: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()

    @property
    def framing_errors(self) -> int:
        """Malformed COBS frames received so far."""
        return self.rejected["framing"]

    @property
    def stalled(self) -> bool:
        """Whether the last write timed out (the peer is not reading)."""
        return self._stalled_since is not None

    @classmethod
    def open(cls, endpoint: Endpoint) -> SerialTransport:
        """Open ``endpoint.device`` (a port name or a pyserial URL) at ``endpoint.baud``."""
        try:
            import serial
        except ImportError:  # pragma: no cover - pyserial is an optional extra
            raise InputError(
                "serial links need pyserial: pip install 'continuum-servo[serial]'"
            ) from None
        try:
            port = serial.serial_for_url(
                endpoint.device,
                baudrate=endpoint.baud,
                timeout=0,
                write_timeout=cls.WRITE_TIMEOUT_S,
            )
        except (serial.SerialException, ValueError) as exc:
            raise InputError(f"serial port '{endpoint.device}': {exc}") from None
        return cls(port, name=endpoint.device)

    def send(self, data: bytes, to: Any = None) -> bool:
        import serial

        now = self._clock()
        if self._stalled_since is not None and now - self._stalled_since < self.retry_s:
            self.dropped["write_timeout"] += 1
            return False
        # After a partial write, a leading zero ends the broken frame at the receiver.
        frame = (b"\x00" if self._resync else b"") + cobs_encode(data) + b"\x00"
        try:
            self._port.write(frame)
        except serial.SerialTimeoutException:
            self.dropped["write_timeout"] += 1
            self._stalled_since = now
            self._resync = True
            return False
        except (serial.SerialException, OSError) as exc:
            raise LinkDown(f"serial port '{self._name}' failed: {exc}") from None
        self._stalled_since = None
        self._resync = False
        return True

    def _frames(self) -> Iterator[bytes]:
        while (end := self._buffer.find(0)) >= 0:
            frame = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if frame:
                yield frame
        if len(self._buffer) > 2 * MAX_PACKET_BYTES:
            # No delimiter in far more than a packet's worth: noise; resynchronise.
            self._buffer.clear()
            self.rejected["framing"] += 1

    def _read(self) -> None:
        import serial

        try:
            waiting = self._port.in_waiting
            if waiting:
                self._buffer += self._port.read(min(waiting, MAX_SERIAL_BYTES_PER_RECV))
        except (serial.SerialException, OSError) as exc:
            raise LinkDown(f"serial port '{self._name}' failed: {exc}") from None

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        deadline = time.monotonic() + max(timeout_s, 0.0)
        out: list[tuple[bytes, Any]] = []
        while True:
            self._read()
            for frame in self._frames():
                try:
                    out.append((cobs_decode(frame), None))
                except ValueError:
                    self.rejected["framing"] += 1
            if out or time.monotonic() >= deadline:
                return out
            time.sleep(min(0.001, max(deadline - time.monotonic(), 0.0)))

    def accept_peer(self, source: Any) -> None:
        """A serial line has exactly one peer: nothing to learn."""

    def close(self) -> None:
        self._port.close()


def open_transport(endpoint: Endpoint, *, server: bool) -> UdpTransport | SerialTransport:
    """Open the transport for ``endpoint``: the robot side listens (``server=True``)."""
    if endpoint.scheme == "serial":
        return SerialTransport.open(endpoint)
    return UdpTransport.server(endpoint) if server else UdpTransport.client(endpoint)
