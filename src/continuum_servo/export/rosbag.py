"""A run as ROS 2 messages: a rosbag2 folder (MCAP storage) or one ``.mcap`` file.

Written with the `rosbags <https://gitlab.com/ternaris/rosbags>`_ library (no ROS
install needed); Foxglove, ``ros2 bag info`` and ``ros2 bag play`` open the result.
Every message's header stamp and log time are the frame's absolute time (UTC ns,
:attr:`RigLog.stamps_ns <continuum_servo.export.source.RigLog.stamps_ns>`). Topics
(docs/integrations.md)::

    /endoscope/image/compressed  sensor_msgs/CompressedImage   JPEG; recordings only
    /servo/target                geometry_msgs/PointStamped     marker, px (z = 0); when seen
    /servo/flow                  geometry_msgs/Vector3Stamped   image motion, px/frame
    /servo/command               geometry_msgs/Vector3Stamped   command c, px/frame
    /servo/theta_hat             geometry_msgs/QuaternionStamped  R(theta_hat) about z
    /servo/theta_meas            geometry_msgs/QuaternionStamped  accepted measurement
    /tendons/setpoint            sensor_msgs/JointState         set-points, m
    /tendons/position            sensor_msgs/JointState         measured motors, m

The image-plane messages are in the frame ``endoscope`` (x right, y down, z along the
optical axis). An in-plane angle ``theta`` is the rotation about z,
``q = (0, 0, sin(theta / 2), cos(theta / 2))``, so ``theta = 2 atan2(q_z, q_w)``.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from continuum_servo.export import check_new_output
from continuum_servo.export.source import RigLog

__all__ = ["CAMERA_FRAME", "TOPICS", "bag_messages", "tendon_names", "write_bag"]

CAMERA_FRAME = "endoscope"
TOPICS: dict[str, str] = {
    "/endoscope/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/servo/target": "geometry_msgs/msg/PointStamped",
    "/servo/flow": "geometry_msgs/msg/Vector3Stamped",
    "/servo/command": "geometry_msgs/msg/Vector3Stamped",
    "/servo/theta_hat": "geometry_msgs/msg/QuaternionStamped",
    "/servo/theta_meas": "geometry_msgs/msg/QuaternionStamped",
    "/tendons/setpoint": "sensor_msgs/msg/JointState",
    "/tendons/position": "sensor_msgs/msg/JointState",
}
_JPEG_QUALITY = 90


def tendon_names(n_tendons: int) -> list[str]:
    """JointState names, one per tendon: ``tendon0 .. tendon{n-1}``."""
    return [f"tendon{i}" for i in range(n_tendons)]


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class _Messages:
    """Builders of the standard messages, stamped (the types come from the typestore)."""

    def __init__(self, typestore: Any) -> None:
        self.t = typestore.types

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        stamp = self.t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def image(self, stamp_ns: int, frame: NDArray[np.uint8]) -> Any:
        ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
        if not ok:
            raise OSError("cannot encode a frame as JPEG")
        return self.t["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, CAMERA_FRAME), format="jpeg", data=jpeg.reshape(-1)
        )

    def point(self, stamp_ns: int, xy: NDArray[np.float64]) -> Any:
        p = self.t["geometry_msgs/msg/Point"](x=float(xy[0]), y=float(xy[1]), z=0.0)
        return self.t["geometry_msgs/msg/PointStamped"](
            header=self.header(stamp_ns, CAMERA_FRAME), point=p
        )

    def vector(self, stamp_ns: int, xy: NDArray[np.float64]) -> Any:
        v = self.t["geometry_msgs/msg/Vector3"](x=float(xy[0]), y=float(xy[1]), z=0.0)
        return self.t["geometry_msgs/msg/Vector3Stamped"](
            header=self.header(stamp_ns, CAMERA_FRAME), vector=v
        )

    def rotation(self, stamp_ns: int, theta_rad: float) -> Any:
        """``R(theta)`` of the image plane as the quaternion of a rotation about z."""
        half = 0.5 * float(theta_rad)
        q = self.t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))
        return self.t["geometry_msgs/msg/QuaternionStamped"](
            header=self.header(stamp_ns, CAMERA_FRAME), quaternion=q
        )

    def joints(self, stamp_ns: int, q_mm: NDArray[np.float64]) -> Any:
        empty = np.zeros(0, dtype=np.float64)
        return self.t["sensor_msgs/msg/JointState"](
            header=self.header(stamp_ns, ""),
            name=tendon_names(q_mm.shape[0]),
            position=np.asarray(q_mm, dtype=np.float64) * 1e-3,  # mm -> m
            velocity=empty,
            effort=empty,
        )


def bag_messages(log: RigLog, typestore: Any) -> Iterator[tuple[str, int, Any]]:
    """``(topic, stamp_ns, message)`` of every frame, in time order.

    A message is left out where its signal is missing on the frame (marker not seen,
    no flow, no accepted measurement, motor positions unknown).
    """
    make = _Messages(typestore)
    frames = log.frames()
    for k, stamp in enumerate(int(s) for s in log.stamps_ns):
        if log.has_frames:
            yield "/endoscope/image/compressed", stamp, make.image(stamp, next(frames))
        if np.isfinite(log.target_px[k]).all():
            yield "/servo/target", stamp, make.point(stamp, log.target_px[k])
        if np.isfinite(log.flow_px[k]).all():
            yield "/servo/flow", stamp, make.vector(stamp, log.flow_px[k])
        yield "/servo/command", stamp, make.vector(stamp, log.command_px[k])
        if math.isfinite(log.theta_hat_rad[k]):
            yield "/servo/theta_hat", stamp, make.rotation(stamp, log.theta_hat_rad[k])
        if math.isfinite(log.theta_meas_rad[k]):
            yield "/servo/theta_meas", stamp, make.rotation(stamp, log.theta_meas_rad[k])
        yield "/tendons/setpoint", stamp, make.joints(stamp, log.q_setpoint_mm[k])
        if np.isfinite(log.q_motor_mm[k]).all():
            yield "/tendons/position", stamp, make.joints(stamp, log.q_motor_mm[k])


def write_bag(log: RigLog, out: str | Path, *, single_file: bool = False) -> dict[str, int]:
    """Write ``log`` as a rosbag2 folder with MCAP storage, or as one ``.mcap`` file.

    The bag is written next to ``out`` under a temporary name and renamed into place
    when complete, so an error leaves no partial output.

    Parameters
    ----------
    log : RigLog
    out : str or Path
        New folder (rosbag2: ``metadata.yaml`` and ``<name>.mcap`` in it), or new
        ``.mcap`` file with ``single_file``.
    single_file : bool
        Write the MCAP file alone.

    Returns
    -------
    dict of str to int
        Messages written per topic.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    target = Path(out)
    check_new_output(target, ".mcap" if single_file else None)
    typestore = _typestore()
    counts: dict[str, int] = {}
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        bag = tmp / (target.stem if single_file else target.name)
        with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
            connections: dict[str, Any] = {}
            for topic, stamp, msg in bag_messages(log, typestore):
                if topic not in connections:
                    connections[topic] = writer.add_connection(
                        topic, TOPICS[topic], typestore=typestore
                    )
                data = typestore.serialize_cdr(msg, TOPICS[topic])
                writer.write(connections[topic], stamp, data)
                counts[topic] = counts.get(topic, 0) + 1
        if single_file:
            (bag / f"{bag.name}.mcap").replace(target)
        else:
            bag.replace(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return counts
