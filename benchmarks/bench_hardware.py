"""Cost of the hardware path (target: a 30 fps loop spends well under 1 ms per frame on it).

Run: ``python benchmarks/bench_hardware.py``. Prints per-operation times and rates for
the wire protocol (encode + decode of a SETPOINT, with and without an HMAC tag, and of a
STATE), a 400 x 380 gray frame as FRAME chunks (raw and PNG: split + reassemble), and
the loopback round trip SETPOINT -> STATE between a :class:`NetworkRobotLink` and a
:class:`RobotReceiver` in one process (127.0.0.1 only). Ratios are against the 33.3 ms frame period.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from skimage import data as skdata

from continuum_servo.hardware.link import Channel, NetworkRobotLink, RobotReceiver
from continuum_servo.hardware.protocol import (
    FrameAssembler,
    FrameEncoding,
    Setpoint,
    State,
    decode_packet,
    encode_packet,
    frame_chunks,
)
from continuum_servo.hardware.transport import Endpoint, UdpTransport

FRAME_PERIOD_S = 1.0 / 30.0


def _time(label: str, fn, n: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    per = (time.perf_counter() - start) / n
    print(
        f"{label:<46s} {1e6 * per:9.1f} us  {1.0 / per:10.0f} /s  "
        f"{100 * per / FRAME_PERIOD_S:6.2f} % of a 30 fps frame"
    )
    return per


def main() -> None:
    q = np.array([0.1, -0.2, 0.3, -0.4])
    key = bytes(range(32))
    plain = _time(
        "SETPOINT encode + decode",
        lambda: decode_packet(encode_packet(Setpoint(q), session=1, seq=2, t_s=3.0)),
        20_000,
    )
    keyed = _time(
        "SETPOINT encode + decode, HMAC-SHA256 tag",
        lambda: decode_packet(encode_packet(Setpoint(q), session=1, seq=2, t_s=3.0, key=key), key),
        20_000,
    )
    print(f"{'authentication cost (ratio, same run)':<46s} {keyed / plain:9.2f} x")
    state = State(q, q)
    _time(
        "STATE encode + decode",
        lambda: decode_packet(encode_packet(state, session=1, seq=2, t_s=3.0)),
        20_000,
    )
    image = cv2.resize(skdata.camera(), (400, 380), interpolation=cv2.INTER_AREA)
    for encoding in (FrameEncoding.RAW, FrameEncoding.PNG):
        chunks = frame_chunks(image, frame_id=1, capture_t_s=0.0, encoding=encoding)
        size = sum(len(c.data) for c in chunks)

        def frame_round_trip(encoding=encoding) -> None:
            asm = FrameAssembler()
            for i, c in enumerate(
                frame_chunks(image, frame_id=1, capture_t_s=0.0, encoding=encoding)
            ):
                asm.add(decode_packet(encode_packet(c, session=1, seq=i + 1, t_s=0.0)).body)

        _time(
            f"FRAME {encoding.name} ({len(chunks)} chunks, {size // 1000} kB) split+join",
            frame_round_trip,
            200,
        )

    server = UdpTransport(("127.0.0.1", 0))
    host, port = server.local_address
    robot = RobotReceiver(Channel(server), n_tendons=4, q_limit_mm=2.0)
    link = NetworkRobotLink(Channel(UdpTransport.client(Endpoint("udp", host=host, port=port))))
    try:
        accepted = link.channel.accepted

        def round_trip() -> None:
            states = accepted["STATE"]
            link.send_setpoints(q)
            while not robot.poll(0.01):
                pass
            robot.send_state(q, robot.target_mm(q))
            while accepted["STATE"] == states:
                link.poll(0.01)

        _time("loopback SETPOINT -> STATE round trip", round_trip, 2_000)
    finally:
        link.channel.close()
        robot.channel.close()


if __name__ == "__main__":
    main()
