"""The real-hardware path: wire protocol, transports and both ends of a robot link.

See docs/hardware.md for the protocol, the addresses and the safety behaviour.
"""

from continuum_servo.hardware.link import (
    Channel,
    NetworkRobotLink,
    RobotBusy,
    RobotLink,
    RobotReceiver,
    Watchdog,
    open_channel,
)
from continuum_servo.hardware.protocol import (
    FrameAssembler,
    FrameEncoding,
    MessageType,
    Packet,
    PacketFilter,
    ProtocolError,
    State,
    StateFlags,
    decode_packet,
    encode_packet,
    frame_chunks,
)
from continuum_servo.hardware.transport import (
    Endpoint,
    SerialTransport,
    UdpTransport,
    open_transport,
    parse_endpoint,
)

__all__ = [
    "Channel",
    "Endpoint",
    "FrameAssembler",
    "FrameEncoding",
    "MessageType",
    "NetworkRobotLink",
    "Packet",
    "PacketFilter",
    "ProtocolError",
    "RobotBusy",
    "RobotLink",
    "RobotReceiver",
    "SerialTransport",
    "State",
    "StateFlags",
    "UdpTransport",
    "Watchdog",
    "decode_packet",
    "encode_packet",
    "frame_chunks",
    "open_channel",
    "open_transport",
    "parse_endpoint",
]
