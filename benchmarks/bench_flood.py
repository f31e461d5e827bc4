"""The robot's control period under a packet flood from another local process.

Run: ``python benchmarks/bench_flood.py [--seconds S] [--threads N]``. Starts ``continuum-servo
fake-robot --state-only`` on 127.0.0.1 (its own process), drives it from this process
with a real controller (a :class:`NetworkRobotLink` sending a set-point every 33 ms),
and measures the robot's tick rate as the rate of STATE packets arriving here, and the
longest gap between two of them. Then the same while a third process floods the
robot's port as fast as it can, with

- ``garbage``: 40-byte datagrams that are no packet at all (rejected on their magic);
- ``wellformed``: CRC-valid SETPOINT packets from another session (decoded in full,
  then refused: ``busy`` while fresh, answered with at most 10 BUSY replies per
  second; ``out_of_order`` and ``stale`` once the flooder repeats them).

Prints the flood rate (datagrams/s sent, counted by the flooder), the tick rate as a
ratio to the nominal 30 Hz, the robot's counts (rejected by reason, kernel drops from
``SO_RXQ_OVFL``) and how many of the controller's set-points the robot applied. Every
socket is on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

NOMINAL_HZ = 30.0


def _batch_sender(sock, packets: list[bytes]):
    """``send() -> n``: all ``packets`` in one ``sendmmsg`` call (Linux), else a loop.

    One system call per batch, so the flood rate is the kernel's, not Python's.
    """
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    if not sys.platform.startswith("linux") or not hasattr(libc, "sendmmsg"):
        send = sock.send

        def loop() -> int:
            for data in packets:
                send(data)
            return len(packets)

        return loop

    class IoVec(ctypes.Structure):
        _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

    class MsgHdr(ctypes.Structure):
        _fields_ = [
            ("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32),
            ("iov", ctypes.POINTER(IoVec)), ("iovlen", ctypes.c_size_t),
            ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
            ("flags", ctypes.c_int),
        ]  # fmt: skip

    class MMsgHdr(ctypes.Structure):
        _fields_ = [("hdr", MsgHdr), ("len", ctypes.c_uint)]

    buffers = [ctypes.create_string_buffer(data, len(data)) for data in packets]
    iovs = (IoVec * len(packets))(
        *(IoVec(ctypes.cast(b, ctypes.c_void_p), len(b)) for b in buffers)
    )
    msgs = (MMsgHdr * len(packets))()
    for i, msg in enumerate(msgs):
        msg.hdr.iov = ctypes.pointer(iovs[i])
        msg.hdr.iovlen = 1
    fd = sock.fileno()

    def batch(_buffers: list = buffers) -> int:  # the kernel reads them: keep them alive
        n = libc.sendmmsg(fd, msgs, len(_buffers), 0)
        if n < 0:
            raise OSError(ctypes.get_errno(), "sendmmsg")
        return n

    return batch


def _flood(port: int, seconds: float, kind: str, threads: int) -> None:
    """The flooder process: send as fast as possible; print how many went out."""
    import socket
    import threading

    from continuum_servo.hardware.protocol import Setpoint, encode_packet

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    if kind == "garbage":
        packets = [b"\x5a" * 40] * 1024
    else:  # CRC-valid packets: each one is decoded in full before it is refused
        q = np.zeros(4)
        packets = [
            encode_packet(Setpoint(q), session=4242, seq=k, t_s=time.time()) for k in range(1, 1025)
        ]
    counts = [[0, 0] for _ in range(threads)]  # sent, errors per thread

    def run(count: list[int]) -> None:
        send = _batch_sender(sock, packets)
        while time.perf_counter() - start < seconds:
            try:
                count[0] += send()
            except OSError:  # ECONNREFUSED after the robot exits, or ENOBUFS
                count[1] += 1

    start = time.perf_counter()
    # ctypes releases the GIL in sendmmsg: threads of this one process send in parallel.
    workers = [threading.Thread(target=run, args=(c,)) for c in counts]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    elapsed = time.perf_counter() - start
    sent = sum(c[0] for c in counts)
    print(json.dumps({"sent": sent, "errors": sum(c[1] for c in counts), "rate": sent / elapsed}))


def _robot(seconds: float) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "continuum_servo.cli", "fake-robot", "--listen", "127.0.0.1:0",
         "--env", "no-bend", "--state-only", "--seconds", str(seconds)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    listening = json.loads(proc.stdout.readline())
    return proc, int(listening["address"].rsplit(":", 1)[1])


def _measure(seconds: float, kind: str | None, threads: int) -> dict:
    from continuum_servo.hardware.link import Channel, NetworkRobotLink
    from continuum_servo.hardware.transport import Endpoint, UdpTransport

    warmup_s = 1.0
    robot, port = _robot(seconds + warmup_s + 1.0)
    link = NetworkRobotLink(Channel(UdpTransport.client(Endpoint("udp", "127.0.0.1", port))))
    flooder = None
    arrivals: list[float] = []
    sent = 0
    try:
        start = time.monotonic()
        next_send = start
        while (now := time.monotonic()) - start < seconds + warmup_s:
            if flooder is None and kind is not None and now - start >= warmup_s * 0.5:
                command = [sys.executable, __file__, "--flood", str(port), str(seconds + 1.0)]
                flooder = subprocess.Popen(
                    [*command, kind, "--threads", str(threads)],
                    stdout=subprocess.PIPE,
                    text=True,
                )
            if now >= next_send:
                link.send_setpoints(np.full(4, 0.01 * (sent % 10)))
                sent += now - start >= warmup_s
                next_send += 1.0 / NOMINAL_HZ
            before = link.channel.accepted["STATE"]
            link.poll(min(0.005, max(next_send - time.monotonic(), 0.0)))
            if now - start >= warmup_s:
                arrivals += [time.monotonic()] * (link.channel.accepted["STATE"] - before)
        link.close()
        summary = json.loads(robot.communicate(timeout=30)[0].splitlines()[-1])
        flood = {} if flooder is None else json.loads(flooder.communicate(timeout=30)[0])
    finally:
        for proc in (robot, flooder):
            if proc is not None and proc.poll() is None:
                proc.kill()
    gaps = np.diff(arrivals) if len(arrivals) > 1 else np.array([np.inf])
    return {
        "kind": kind or "none",
        "flood_rate": flood.get("rate", 0.0),
        "tick_hz": (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) if len(arrivals) > 1 else 0,
        "max_gap_ms": 1e3 * float(gaps.max()),
        "setpoints_sent": sent,
        "robot": summary,
    }


def _report(row: dict, baseline_hz: float) -> None:
    robot = row["robot"]
    print(
        f"flood {row['kind']:<8s} {row['flood_rate']:>10,.0f} datagrams/s  "
        f"tick {row['tick_hz']:5.1f} Hz ({row['tick_hz'] / NOMINAL_HZ:5.3f} of nominal, "
        f"{row['tick_hz'] / baseline_hz:5.3f} of no flood)  longest gap "
        f"{row['max_gap_ms']:6.1f} ms"
    )
    print(
        f"    robot rejected {robot['rejected']}, dropped {robot.get('dropped', {})}; "
        f"set-points applied {robot['accepted'].get('SETPOINT', 0)} "
        f"(sent after warm-up {row['setpoints_sent']}); owners {robot['owners']}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--threads", type=int, default=1, help="Flooder threads (one process).")
    parser.add_argument("--flood", nargs=3, metavar=("PORT", "SECONDS", "KIND"))
    args = parser.parse_args()
    if args.flood:
        _flood(int(args.flood[0]), float(args.flood[1]), args.flood[2], args.threads)
        return
    base = _measure(args.seconds, None, args.threads)
    _report(base, base["tick_hz"])
    for kind in ("garbage", "wellformed"):
        _report(_measure(args.seconds, kind, args.threads), base["tick_hz"])


if __name__ == "__main__":
    main()
