"""Byte transports for protocol packets: UDP datagrams and COBS-framed serial lines.

Addresses are URLs (docs/hardware.md)::

    udp://127.0.0.1:9870                 UDP, loopback
    udp://192.168.1.20:9870              UDP to a remote robot: needs allow_remote=True
    serial:///dev/ttyUSB0?baud=115200    serial port (pyserial); COM3 on Windows
    serial://loop://                     any pyserial URL after "serial://"

A remote (non-loopback) host is refused unless the caller passes ``allow_remote=True``
(the CLI's ``--allow-remote``): commands to a real catheter go only where the user said.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import parse_qs

from continuum_servo.errors import InputError
from continuum_servo.hardware.protocol import MAX_PACKET_BYTES

__all__ = [
    "Endpoint",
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


@dataclass(frozen=True)
class Endpoint:
    """A parsed link address.

    Attributes
    ----------
    scheme : {"udp", "serial"}
    host, port : UDP host (IP address or name) and port; unused for serial.
    device : pyserial port name or URL; unused for UDP.
    baud : serial baud rate.
    """

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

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


def _parse_host_port(text: str, option: str, *, allow_port_zero: bool) -> tuple[str, int]:
    if text.startswith("["):  # [IPv6]:port
        host, sep, rest = text[1:].partition("]")
        port_text = rest[1:] if rest.startswith(":") else ""
        if not sep or not rest.startswith(":"):
            raise InputError(f"{option}: '{text}': expected [IPV6]:PORT")
    else:
        host, sep, port_text = text.rpartition(":")
        if not sep:
            raise InputError(
                f"{option}: '{text}': expected HOST:PORT (e.g. 127.0.0.1:{DEFAULT_PORT})"
            )
    if not host:
        raise InputError(f"{option}: '{text}': the host is missing (e.g. 127.0.0.1)")
    lowest = 0 if allow_port_zero else 1
    if not port_text.isdigit() or not lowest <= int(port_text) <= 65535:
        raise InputError(f"{option}: '{text}': port must be an integer in [{lowest}, 65535]")
    return host, int(port_text)


def parse_endpoint(
    text: str, *, option: str = "--robot", allow_remote: bool = False, allow_port_zero: bool = False
) -> Endpoint:
    """Parse ``udp://HOST:PORT``, ``HOST:PORT`` (UDP) or ``serial://DEVICE[?baud=N]``.

    Parameters
    ----------
    text : str
        The address as the user typed it.
    option : str
        Name of the option or field, for error messages.
    allow_remote : bool
        Permit a non-loopback UDP host. Without it only 127.0.0.0/8, ::1 and
        ``localhost`` are accepted.
    allow_port_zero : bool
        Accept port 0 (a listening socket then picks a free port).

    Returns
    -------
    Endpoint

    Raises
    ------
    InputError
        One line naming ``option`` and what is wrong.
    """
    text = text.strip()
    if text.startswith("serial://"):
        rest = text[len("serial://") :]
        device, _, query = rest.partition("?")
        if not device:
            raise InputError(f"{option}: '{text}': the serial device is missing")
        baud = DEFAULT_BAUD
        if query:
            fields = parse_qs(query, keep_blank_values=True)
            unknown = set(fields) - {"baud"}
            if unknown:
                raise InputError(f"{option}: '{text}': unknown query field '{sorted(unknown)[0]}'")
            value = fields["baud"][-1]
            if not value.isdigit() or int(value) <= 0:
                raise InputError(f"{option}: '{text}': field 'baud' must be a positive integer")
            baud = int(value)
        return Endpoint("serial", device=device, baud=baud)
    if "://" in text and not text.startswith("udp://"):
        scheme = text.split("://", 1)[0]
        raise InputError(f"{option}: '{text}': scheme '{scheme}' unknown (use udp:// or serial://)")
    host, port = _parse_host_port(
        text.removeprefix("udp://"), option, allow_port_zero=allow_port_zero
    )
    if not allow_remote and not _is_loopback(host):
        raise InputError(
            f"{option}: host '{host}' is not loopback; pass --allow-remote to use a remote robot"
        )
    return Endpoint("udp", host=host, port=port)


class Transport(Protocol):
    """Moves whole packets. ``recv`` waits at most ``timeout_s`` for the first one."""

    def send(self, data: bytes) -> None:
        """Send one packet to the current peer (dropped silently when there is none)."""
        ...

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """Return the packets that arrived, each with its source (None for serial)."""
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
        Where :meth:`send` goes. A server (the robot) starts without a peer and learns
        it from the first valid packet via :meth:`accept_peer`.
    """

    def __init__(self, bind: tuple[str, int], peer: tuple[str, int] | None = None) -> None:
        family = socket.AF_INET6 if ":" in bind[0] else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            # Frames arrive in bursts of chunks: a larger buffer avoids kernel drops.
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
            self._sock.bind(bind)
        except OSError as exc:
            self._sock.close()
            raise InputError(
                f"cannot bind UDP {bind[0]}:{bind[1]}: {exc.strerror or exc}"
            ) from None
        self._sock.setblocking(False)
        self.peer = peer
        self.send_errors = 0

    @classmethod
    def client(cls, endpoint: Endpoint) -> UdpTransport:
        """A controller-side transport that sends to ``endpoint`` from a free local port."""
        infos = socket.getaddrinfo(endpoint.host, endpoint.port, type=socket.SOCK_DGRAM)
        peer = infos[0][4][:2]
        if ":" in peer[0]:
            bind_host = "::1" if _is_loopback(peer[0]) else "::"
        else:
            # Loopback peers get a loopback-only socket; a remote one (allowed) any interface.
            bind_host = "127.0.0.1" if _is_loopback(peer[0]) else "0.0.0.0"
        return cls((bind_host, 0), peer=(peer[0], int(peer[1])))

    @classmethod
    def server(cls, endpoint: Endpoint) -> UdpTransport:
        """A robot-side transport listening on ``endpoint``."""
        return cls((endpoint.host, endpoint.port))

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound ``(host, port)``."""
        host, port = self._sock.getsockname()[:2]
        return host, int(port)

    def send(self, data: bytes) -> None:
        if self.peer is None:
            return
        try:
            self._sock.sendto(data, self.peer)
        except OSError:
            # ICMP port unreachable (peer not up yet) or a full buffer: UDP is lossy anyway.
            self.send_errors += 1

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        out: list[tuple[bytes, Any]] = []
        ready, _, _ = select.select([self._sock], [], [], max(timeout_s, 0.0))
        while ready:
            try:
                data, source = self._sock.recvfrom(MAX_PACKET_BYTES + 1024)
            except BlockingIOError:
                break
            except OSError:  # ICMP error from an earlier send on Linux
                continue
            out.append((data, source[:2]))
        return out

    def accept_peer(self, source: Any) -> None:
        if source is not None:
            self.peer = (source[0], int(source[1]))

    def close(self) -> None:
        self._sock.close()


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
        An open pyserial port (``read``, ``write``, ``in_waiting``, ``timeout``).
    """

    def __init__(self, port: Any) -> None:
        self._port = port
        self._buffer = bytearray()
        self.framing_errors = 0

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
            port = serial.serial_for_url(endpoint.device, baudrate=endpoint.baud, timeout=0)
        except (serial.SerialException, ValueError) as exc:
            raise InputError(f"serial port '{endpoint.device}': {exc}") from None
        return cls(port)

    def send(self, data: bytes) -> None:
        self._port.write(cobs_encode(data) + b"\x00")

    def _frames(self) -> Iterator[bytes]:
        while (end := self._buffer.find(0)) >= 0:
            frame = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if frame:
                yield frame

    def recv(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        deadline = time.monotonic() + max(timeout_s, 0.0)
        out: list[tuple[bytes, Any]] = []
        while True:
            waiting = self._port.in_waiting
            if waiting:
                self._buffer += self._port.read(waiting)
            for frame in self._frames():
                try:
                    out.append((cobs_decode(frame), None))
                except ValueError:
                    self.framing_errors += 1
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
