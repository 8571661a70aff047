"""artrack messages ↔ ROS 2 messages, and ROS 2 messages ↔ CDR bytes (rosbags, no hand-written CDR).

Out: ``Scan`` → ``sensor_msgs/LaserScan``; ``Moving`` → ``sensor_msgs/PointCloud2`` (x, y, z float32);
``Tracks`` → ``visualization_msgs/MarkerArray`` (a cylinder, a velocity arrow and an id/category label per
track, coloured by category) and ``geometry_msgs/PoseArray`` (position, heading of the velocity).
In: ``sensor_msgs/LaserScan`` → ``Scan``; ``nav_msgs/Odometry`` → ``Odom`` (the laser pose: base pose ⊕
mounting). Ranges follow REP 117 outward (+Inf: no return) and artrack inward (NaN: no valid return).

Pure: no Zenoh import, no I/O. Conversions raise :class:`RosMessageError` on content artrack cannot use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import import_module
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys.store import Typestore
from rosbags.typesys.stores import Stores
from rosbags.typesys.stores.ros2_jazzy import (
    builtin_interfaces__msg__Duration as Duration,
)
from rosbags.typesys.stores.ros2_jazzy import (
    builtin_interfaces__msg__Time as Time,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Point as Point,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Pose as Pose,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseArray as PoseArray,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__PoseWithCovariance as PoseWithCovariance,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Quaternion as Quaternion,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Transform as Transform,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__TransformStamped as TransformStamped,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Twist as Twist,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__TwistWithCovariance as TwistWithCovariance,
)
from rosbags.typesys.stores.ros2_jazzy import (
    geometry_msgs__msg__Vector3 as Vector3,
)
from rosbags.typesys.stores.ros2_jazzy import (
    nav_msgs__msg__Odometry as Odometry,
)
from rosbags.typesys.stores.ros2_jazzy import (
    sensor_msgs__msg__CompressedImage as CompressedImage,
)
from rosbags.typesys.stores.ros2_jazzy import (
    sensor_msgs__msg__LaserScan as LaserScan,
)
from rosbags.typesys.stores.ros2_jazzy import (
    sensor_msgs__msg__PointCloud2 as PointCloud2,
)
from rosbags.typesys.stores.ros2_jazzy import (
    sensor_msgs__msg__PointField as PointField,
)
from rosbags.typesys.stores.ros2_jazzy import (
    std_msgs__msg__ColorRGBA as ColorRGBA,
)
from rosbags.typesys.stores.ros2_jazzy import (
    std_msgs__msg__Header as Header,
)
from rosbags.typesys.stores.ros2_jazzy import (
    tf2_msgs__msg__TFMessage as TFMessage,
)
from rosbags.typesys.stores.ros2_jazzy import (
    visualization_msgs__msg__Marker as Marker,
)
from rosbags.typesys.stores.ros2_jazzy import (
    visualization_msgs__msg__MarkerArray as MarkerArray,
)
from rosbags.typesys.stores.ros2_jazzy import (
    visualization_msgs__msg__MeshFile as MeshFile,
)

from common import schema
from common.geometry import compose, wrap_angle

from .conventions import CDR_LE_HEADER, HUMBLE_TYPE_HASH

F64 = NDArray[np.float64]

LASER_SCAN = "sensor_msgs/msg/LaserScan"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ROS_TYPES = (LASER_SCAN, POINT_CLOUD2, MARKER_ARRAY, POSE_ARRAY, ODOMETRY, TF_MESSAGE)

DISTROS = ("humble", "iron", "jazzy", "kilted")
#: Longest sequence a received message may declare: a garbage length must fail fast, not allocate.
MAX_SEQUENCE_LENGTH = 1 << 22


class RosMessageError(ValueError):
    """Bytes that are not CDR of the expected type, or a message artrack cannot use."""


# --------------------------------------------------------------------------- CDR and type hashes


class RosTypes:
    """The message definitions of one ROS 2 distribution: CDR (de)serialisation and type hashes."""

    def __init__(self, distro: str = "jazzy") -> None:
        if distro not in DISTROS:
            raise ValueError(f"ROS 2 distribution {distro!r} not one of {', '.join(DISTROS)}")
        self.distro = distro
        module = import_module(f"rosbags.typesys.stores.{Stores(f'ros2_{distro}').value}")
        self.store = Typestore(module, max_sequence_length=MAX_SEQUENCE_LENGTH)
        self._hashes: dict[str, str] = {}

    def type_hash(self, ros_type: str) -> str:
        """REP-2016 ``RIHS01_…`` hash of a type (Humble's rmw_zenoh has none: ``TypeHashNotSupported``)."""
        if self.distro == "humble":
            return HUMBLE_TYPE_HASH
        if ros_type not in self._hashes:
            self._hashes[ros_type] = self.store.hash_rihs01(ros_type)
        return self._hashes[ros_type]

    def to_cdr(self, msg: Any) -> bytes:
        """Little-endian CDR with the ``00 01 00 00`` encapsulation header."""
        data = bytes(self.store.serialize_cdr(msg, msg.__msgtype__, little_endian=True))
        assert data[:4] == CDR_LE_HEADER
        return data

    def from_cdr(self, data: bytes, ros_type: str) -> Any:
        """Deserialise; anything that is not a whole CDR message of ``ros_type`` raises RosMessageError."""
        if len(data) < 4 or data[:2] not in (b"\x00\x00", b"\x00\x01"):
            raise RosMessageError(f"not a plain CDR payload (header {data[:4].hex()})")
        try:
            return self.store.deserialize_cdr(data, ros_type)
        except Exception as exc:  # rosbags raises SerdeError, but generated code can raise others
            raise RosMessageError(f"{ros_type}: {exc}") from None


# --------------------------------------------------------------------------- small pieces


def stamp_to_time(stamp: float) -> Time:
    sec = math.floor(stamp)
    nanosec = min(int(round((stamp - sec) * 1e9)), 999_999_999)
    return Time(sec=int(sec), nanosec=nanosec)


def time_to_stamp(t: Time) -> float:
    return float(t.sec) + float(t.nanosec) * 1e-9


def header(stamp: float, frame_id: str) -> Header:
    return Header(stamp=stamp_to_time(stamp), frame_id=frame_id)


def yaw_to_quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def quaternion_to_yaw(q: Quaternion) -> float:
    """Yaw (rotation about z) of a unit quaternion (ZYX convention)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _pose(x: float, y: float, yaw: float, z: float = 0.0) -> Pose:
    return Pose(position=Point(x=float(x), y=float(y), z=float(z)), orientation=yaw_to_quaternion(float(yaw)))


# --------------------------------------------------------------------------- out: artrack → ROS 2


def scan_to_laserscan(scan: schema.Scan, frame_id: str, range_min: float = 0.0) -> LaserScan:
    """A ``Scan`` as a LaserScan; no-return beams (NaN) become +Inf (REP 117)."""
    ranges = np.asarray(scan.ranges, dtype=np.float32)
    n = ranges.shape[0]
    return LaserScan(
        header=header(scan.stamp, frame_id),
        angle_min=float(scan.angle_min),
        angle_max=float(scan.angle_min + (n - 1) * scan.angle_increment),
        angle_increment=float(scan.angle_increment),
        time_increment=0.0,
        scan_time=0.0,
        range_min=float(range_min),
        range_max=float(scan.range_max),
        ranges=np.where(np.isnan(ranges), np.float32(np.inf), ranges).astype(np.float32),
        intensities=np.zeros(0, dtype=np.float32),
    )


_XYZ_FIELDS = [PointField(name=c, offset=4 * i, datatype=PointField.FLOAT32, count=1)
               for i, c in enumerate("xyz")]


def points_to_pointcloud2(points: F64, stamp: float, frame_id: str) -> PointCloud2:
    """Planar points (m, 2) as an unorganised cloud of float32 x, y, z (z = 0)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    xyz = np.zeros((pts.shape[0], 3), dtype="<f4")
    xyz[:, :2] = pts
    return PointCloud2(
        header=header(stamp, frame_id), height=1, width=int(pts.shape[0]), fields=list(_XYZ_FIELDS),
        is_bigendian=False, point_step=12, row_step=12 * int(pts.shape[0]),
        data=np.frombuffer(xyz.tobytes(), dtype=np.uint8), is_dense=True,
    )


def moving_to_pointcloud2(moving: schema.Moving, frame_id: str) -> PointCloud2:
    """The moving points of one scan (eq. 5, absolute frame)."""
    return points_to_pointcloud2(moving.points, moving.stamp, frame_id)


_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_xy(cloud: PointCloud2) -> F64:
    """The x, y of every point of a cloud (m, 2), whatever its other fields."""
    names = {f.name: f for f in cloud.fields}
    if "x" not in names or "y" not in names:
        raise RosMessageError("PointCloud2 without x and y fields")
    order = ">" if cloud.is_bigendian else "<"
    n = int(cloud.width) * int(cloud.height)
    if cloud.point_step <= 0 or len(cloud.data) < n * cloud.point_step:
        raise RosMessageError(f"PointCloud2 data of {len(cloud.data)} bytes for {n} points")
    dtype = np.dtype({"names": ["x", "y"],
                      "formats": [order + _POINTFIELD_DTYPES[names[c].datatype] for c in ("x", "y")],
                      "offsets": [names["x"].offset, names["y"].offset], "itemsize": int(cloud.point_step)})
    rec = np.frombuffer(np.asarray(cloud.data, dtype=np.uint8).tobytes()[: n * cloud.point_step], dtype=dtype)
    return np.stack([rec["x"].astype(np.float64), rec["y"].astype(np.float64)], axis=-1).reshape(-1, 2)


#: Category colours (tab10); -1 (no category yet) is grey.
_PALETTE = np.array([
    [0.12, 0.47, 0.71], [1.00, 0.50, 0.05], [0.17, 0.63, 0.17], [0.84, 0.15, 0.16], [0.58, 0.40, 0.74],
    [0.55, 0.34, 0.29], [0.89, 0.47, 0.76], [0.74, 0.74, 0.13], [0.09, 0.75, 0.81], [0.50, 0.50, 0.50],
])
_UNKNOWN = np.array([0.6, 0.6, 0.6])


def category_colours(category: NDArray[np.int32]) -> F64:
    """RGB (t, 3) per category."""
    cat = np.asarray(category, dtype=np.int64)
    rgb = _PALETTE[np.mod(cat, len(_PALETTE))]
    rgb[cat < 0] = _UNKNOWN
    return rgb


@dataclass(frozen=True)
class MarkerStyle:
    """How tracks look in rviz2: a cylinder per target, an arrow of its velocity over ``arrow_s``
    seconds, and a label; tentative tracks are faint."""

    body_diameter_m: float = 0.35
    body_height_m: float = 1.0
    arrow_s: float = 1.0
    text_height_m: float = 0.25
    alpha_confirmed: float = 0.9
    alpha_tentative: float = 0.3
    namespace: str = "artrack"


def _marker(hdr: Header, ns: str, mid: int, mtype: int, pose: Pose, scale: Vector3, colour: ColorRGBA,
            points: Sequence[Point] = (), text: str = "", action: int = Marker.ADD) -> Marker:
    return Marker(
        header=hdr, ns=ns, id=int(mid), type=mtype, action=action, pose=pose, scale=scale, color=colour,
        lifetime=Duration(sec=0, nanosec=0), frame_locked=False, points=list(points), colors=[],
        texture_resource="", texture=CompressedImage(header=hdr, format="", data=np.zeros(0, dtype=np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=MeshFile(filename="", data=np.zeros(0, dtype=np.uint8)), mesh_use_embedded_materials=False,
    )


def track_label(track_id: int, category: int, speed: float, confirmed: bool) -> str:
    cat = f"cat {category}" if category >= 0 else "cat ?"
    return f"{track_id} {cat} {speed:.1f} m/s" + ("" if confirmed else " (tentative)")


def tracks_to_markers(tracks: schema.Tracks, frame_id: str,
                      style: MarkerStyle = MarkerStyle()) -> MarkerArray:
    """One DELETEALL, then per track a cylinder (``<ns>/tracks``), a velocity arrow (``<ns>/velocity``)
    and a text label (``<ns>/labels``), all with the track id as marker id. State is [x, vx, y, vy, ω]."""
    hdr = header(tracks.stamp, frame_id)
    state = np.asarray(tracks.state, dtype=np.float64).reshape(-1, 5)
    x, vx, y, vy = state[:, 0], state[:, 1], state[:, 2], state[:, 3]
    speed = np.hypot(vx, vy)
    heading = np.arctan2(vy, vx)
    confirmed = np.asarray(tracks.confirmed, dtype=bool)
    rgb = category_colours(tracks.category)
    alpha = np.where(confirmed, style.alpha_confirmed, style.alpha_tentative)
    none = _pose(0.0, 0.0, 0.0)
    clear = ColorRGBA(r=0.0, g=0.0, b=0.0, a=0.0)
    out: list[Any] = [_marker(hdr, "", 0, Marker.CUBE, none, Vector3(x=1.0, y=1.0, z=1.0), clear,
                              action=Marker.DELETEALL)]
    h = style.body_height_m
    for i in range(state.shape[0]):  # one ROS object per marker is unavoidable
        tid, cat = int(tracks.ids[i]), int(tracks.category[i])
        colour = ColorRGBA(r=float(rgb[i, 0]), g=float(rgb[i, 1]), b=float(rgb[i, 2]), a=float(alpha[i]))
        out.append(_marker(hdr, f"{style.namespace}/tracks", tid, Marker.CYLINDER,
                           _pose(x[i], y[i], heading[i], h / 2.0),
                           Vector3(x=style.body_diameter_m, y=style.body_diameter_m, z=h), colour))
        tip = Point(x=float(x[i] + vx[i] * style.arrow_s), y=float(y[i] + vy[i] * style.arrow_s), z=h)
        out.append(_marker(hdr, f"{style.namespace}/velocity", tid, Marker.ARROW, _pose(0.0, 0.0, 0.0),
                           Vector3(x=0.05, y=0.1, z=0.1), colour,
                           points=[Point(x=float(x[i]), y=float(y[i]), z=h), tip]))
        out.append(_marker(hdr, f"{style.namespace}/labels", tid, Marker.TEXT_VIEW_FACING,
                           _pose(x[i], y[i], 0.0, h + 0.3), Vector3(x=0.0, y=0.0, z=style.text_height_m),
                           ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0),
                           text=track_label(tid, cat, float(speed[i]), bool(confirmed[i]))))
    return MarkerArray(markers=out)


def tracks_to_pose_array(tracks: schema.Tracks, frame_id: str, confirmed_only: bool = True) -> PoseArray:
    """Track positions, oriented along their velocity."""
    state = np.asarray(tracks.state, dtype=np.float64).reshape(-1, 5)
    keep = np.asarray(tracks.confirmed, dtype=bool) if confirmed_only else np.ones(state.shape[0], dtype=bool)
    s = state[keep]
    heading = np.arctan2(s[:, 3], s[:, 1])
    return PoseArray(header=header(tracks.stamp, frame_id),
                     poses=[_pose(px, py, yaw)
                            for px, py, yaw in zip(s[:, 0], s[:, 2], heading, strict=True)])


def pose_to_tf(pose: F64, stamp: float, parent_frame: str, child_frame: str) -> TFMessage:
    """The planar pose (x, y, θ) of ``child_frame`` in ``parent_frame`` as a /tf message."""
    x, y, theta = (float(v) for v in np.asarray(pose, dtype=np.float64)[:3])
    return TFMessage(transforms=[TransformStamped(
        header=header(stamp, parent_frame), child_frame_id=child_frame,
        transform=Transform(translation=Vector3(x=x, y=y, z=0.0), rotation=yaw_to_quaternion(theta)))])


def odom_to_odometry(odom: schema.Odom, frame_id: str, child_frame_id: str) -> Odometry:
    """An artrack ``Odom`` (laser pose) as nav_msgs/Odometry of ``child_frame_id`` (no covariance)."""
    return Odometry(
        header=header(odom.stamp, frame_id), child_frame_id=child_frame_id,
        pose=PoseWithCovariance(pose=_pose(odom.x, odom.y, odom.theta), covariance=np.zeros(36)),
        twist=TwistWithCovariance(twist=Twist(linear=Vector3(x=float(odom.speed), y=0.0, z=0.0),
                                              angular=Vector3(x=0.0, y=0.0, z=float(odom.turn_rate))),
                                  covariance=np.zeros(36)),
    )


# --------------------------------------------------------------------------- in: ROS 2 → artrack

MAX_BEAMS = 100_000


def laserscan_to_scan(msg: LaserScan, *, robot: str, seq: int, source: str) -> schema.Scan:
    """A LaserScan as an artrack ``Scan``. Beams that are not finite or lie outside
    [range_min, range_max] carry no valid return: NaN."""
    ranges = np.asarray(msg.ranges, dtype=np.float32)
    n = ranges.shape[0]
    if n == 0 or n > MAX_BEAMS:
        raise RosMessageError(f"LaserScan with {n} beams")
    angles_ok = math.isfinite(msg.angle_min) and math.isfinite(msg.angle_increment)
    if not angles_ok or msg.angle_increment == 0.0:
        raise RosMessageError(f"LaserScan angles min={msg.angle_min} increment={msg.angle_increment}")
    range_max = float(msg.range_max)
    if not (math.isfinite(range_max) and range_max > 0.0):
        raise RosMessageError(f"LaserScan range_max={msg.range_max}")
    range_min = float(msg.range_min) if math.isfinite(msg.range_min) else 0.0
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(ranges) & (ranges >= range_min) & (ranges <= range_max)
    return schema.Scan(
        robot=robot, seq=seq, stamp=time_to_stamp(msg.header.stamp),
        ranges=np.where(valid, ranges, np.float32(np.nan)).astype(np.float32),
        angle_min=float(msg.angle_min), angle_increment=float(msg.angle_increment), range_max=range_max,
        scan_number=seq, source=source,
    )


def odometry_to_odom(msg: Odometry, *, robot: str, seq: int,
                     laser_in_base: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> schema.Odom:
    """nav_msgs/Odometry (base pose in the odometry frame) as an artrack ``Odom``: the laser pose
    base ⊕ laser_in_base, forward speed and turn rate from the twist (child frame)."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    values = (p.x, p.y, q.x, q.y, q.z, q.w, msg.twist.twist.linear.x, msg.twist.twist.angular.z)
    if not all(math.isfinite(v) for v in values):
        raise RosMessageError("Odometry with non-finite pose or twist")
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if norm < 1e-6:
        raise RosMessageError("Odometry with a zero quaternion")
    base = np.array([p.x, p.y, quaternion_to_yaw(Quaternion(x=q.x / norm, y=q.y / norm, z=q.z / norm,
                                                             w=q.w / norm))])
    laser = compose(base, np.asarray(laser_in_base, dtype=np.float64))
    return schema.Odom(robot=robot, seq=seq, stamp=time_to_stamp(msg.header.stamp), x=float(laser[0]),
                       y=float(laser[1]), theta=float(wrap_angle(laser[2])),
                       speed=float(msg.twist.twist.linear.x), turn_rate=float(msg.twist.twist.angular.z))


class OdometryGate:
    """Holds each inbound scan until odometry at or after its stamp has gone out (or ``wait_s`` passed),
    so that the background can interpolate the laser pose at the scan stamp instead of falling back to
    ICP alone; ROS scans are stamped at acquisition and often arrive before the odometry that follows.
    Before the first odometry (or with ``wait_s`` = 0) scans pass straight through. Order is kept."""

    def __init__(self, wait_s: float) -> None:
        self.wait_s = wait_s
        self.latest_odom = -math.inf
        self.timeouts = 0
        self._held: list[tuple[float, schema.Scan]] = []

    def on_scan(self, scan: schema.Scan, now: float) -> list[schema.Scan]:
        """The scans to publish now (this one included when it need not wait)."""
        self._held.append((now + self.wait_s, scan))
        return self.release(now)

    def on_odom(self, stamp: float, now: float) -> list[schema.Scan]:
        self.latest_odom = max(self.latest_odom, stamp)
        return self.release(now)

    def release(self, now: float) -> list[schema.Scan]:
        out: list[schema.Scan] = []
        while self._held:
            deadline, scan = self._held[0]
            ready = self.wait_s <= 0 or self.latest_odom == -math.inf or scan.stamp <= self.latest_odom
            if not ready and now < deadline:
                break
            self.timeouts += not ready
            out.append(self._held.pop(0)[1])
        return out

    @property
    def held(self) -> int:
        return len(self._held)
