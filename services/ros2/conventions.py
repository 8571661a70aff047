"""The rmw_zenoh conventions (ros2/rmw_zenoh ``docs/design.md``), as plain functions and small dataclasses.

What a ROS 2 node on rmw_zenoh expects to find on Zenoh:

- data on ``<domain_id>/<fully qualified name>/<DDS type name>/<type hash>``, e.g.
  ``0/scan/sensor_msgs::msg::dds_::LaserScan_/RIHS01_64c1…``; Humble puts ``TypeHashNotSupported``
  where later distributions put the REP-2016 ``RIHS01_`` hash;
- a CDR payload (``00 01 00 00`` encapsulation header: little-endian CDR) and a 33-byte attachment:
  int64 sequence number, int64 source timestamp (ns since the UNIX epoch), one byte GID length (16)
  and the 16-byte publisher GID, all little-endian;
- a liveliness token per node and per publisher/subscription under the hermetic ``@ros2_lv`` prefix:
  ``@ros2_lv/<domain>/<zid>/<node_id>/<node_id>/NN/<enclave>/<namespace>/<node>`` and
  ``@ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>``
  with names mangled (``/`` → ``%``, empty → ``%``) and the QoS in the compact ``qos_to_keyexpr`` form.

Pure: no Zenoh import, no I/O. The bridge configuration lives here too, in one typed dataclass whose
defaults match a stock rmw_zenoh setup (router ``tcp/localhost:7447``, domain 0, default QoS).
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass, field
from enum import Enum, StrEnum

ADMIN_SPACE = "@ros2_lv"
#: CDR encapsulation header of a little-endian plain CDR payload (representation id 0x0001, options 0).
CDR_LE_HEADER = b"\x00\x01\x00\x00"
#: Humble's rmw_zenoh has no type hashes and puts this in their place.
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
GID_LENGTH = 16
_ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_LENGTH = _ATTACHMENT.size  # 33

_NAME_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class ConventionError(ValueError):
    """A name, key expression or attachment that does not follow the rmw_zenoh conventions."""


# --------------------------------------------------------------------------- names


def _check_tokens(name: str, what: str) -> None:
    for token in name.strip("/").split("/"):
        if not _NAME_TOKEN.match(token):
            raise ConventionError(f"{what} {name!r}: token {token!r} must match [A-Za-z_][A-Za-z0-9_]*")


def normalize_namespace(namespace: str) -> str:
    """``""``, ``"/"`` → ``"/"``; ``"robot1"``, ``"/robot1/"`` → ``"/robot1"``."""
    ns = "/" + namespace.strip("/")
    if ns != "/":
        _check_tokens(ns, "namespace")
    return ns


def qualify(namespace: str, topic: str) -> str:
    """The fully qualified name of ``topic``: absolute names stay, relative ones go under the namespace."""
    if not topic.strip("/"):
        raise ConventionError("empty topic name")
    if topic.startswith("~"):
        raise ConventionError(f"private topic names are not supported: {topic!r}")
    _check_tokens(topic, "topic")
    if topic.startswith("/"):
        return "/" + topic.strip("/")
    ns = normalize_namespace(namespace)
    return f"{ns.rstrip('/')}/{topic.strip('/')}"


def mangle(name: str) -> str:
    """Liveliness-token form of a name: every ``/`` becomes ``%``; an empty name or ``/`` is ``%``."""
    return "%" if name in ("", "/") else name.replace("/", "%")


def demangle(mangled: str) -> str:
    return "/" if mangled == "%" else mangled.replace("%", "/")


def dds_type_name(ros_type: str) -> str:
    """``sensor_msgs/msg/LaserScan`` → ``sensor_msgs::msg::dds_::LaserScan_`` (the CDR type name)."""
    parts = ros_type.split("/")
    if len(parts) != 3 or not all(parts):
        raise ConventionError(f"ROS type {ros_type!r} must be <package>/msg/<Name>")
    package, kind, name = parts
    return f"{package}::{kind}::dds_::{name}_"


def ros_type_name(dds_type: str) -> str:
    """Inverse of :func:`dds_type_name`."""
    parts = dds_type.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise ConventionError(f"{dds_type!r} is not a DDS type name <package>::msg::dds_::<Name>_")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


# --------------------------------------------------------------------------- key expressions


def topic_key(domain_id: int, fqn: str, ros_type: str, type_hash: str) -> str:
    """Data key expression ``<domain>/<fqn>/<type>/<hash>``."""
    return f"{domain_id}/{fqn.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def topic_selector(domain_id: int, fqn: str) -> str:
    """Every type and hash on one topic: ``<domain>/<fqn>/*/*``, so that a sample of the wrong type or
    hash still reaches us and can be counted rather than silently missed."""
    return f"{domain_id}/{fqn.strip('/')}/*/*"


def split_topic_key(key: str, domain_id: int, fqn: str) -> tuple[str, str]:
    """``(dds type name, type hash)`` of a data key on topic ``fqn``; raises ConventionError."""
    prefix = f"{domain_id}/{fqn.strip('/')}/"
    if not key.startswith(prefix):
        raise ConventionError(f"{key!r} is not on {domain_id}/{fqn}")
    rest = key[len(prefix):].split("/")
    if len(rest) != 2:
        raise ConventionError(f"{key!r}: expected <type>/<hash> after the topic")
    return rest[0], rest[1]


class EntityKind(StrEnum):
    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


@dataclass(frozen=True)
class Node:
    domain_id: int
    zid: str  # the Zenoh session id, as str(session.info.zid())
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "%"

    def token(self) -> str:
        """Liveliness token of the node (kind NN)."""
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{self.node_id}/"
                f"{EntityKind.NODE.value}/{mangle(self.enclave)}/{mangle(normalize_namespace(self.namespace))}/"
                f"{self.name}")


@dataclass(frozen=True)
class Endpoint:
    node: Node
    entity_id: int
    kind: EntityKind
    fqn: str
    ros_type: str
    type_hash: str
    qos: Qos

    def token(self) -> str:
        """Liveliness token of a publisher (MP) or subscription (MS)."""
        n = self.node
        return (f"{ADMIN_SPACE}/{n.domain_id}/{n.zid}/{n.node_id}/{self.entity_id}/{self.kind.value}/"
                f"{mangle(n.enclave)}/{mangle(normalize_namespace(n.namespace))}/{n.name}/{mangle(self.fqn)}/"
                f"{dds_type_name(self.ros_type)}/{self.type_hash}/{self.qos.to_keyexpr()}")

    def key(self) -> str:
        return topic_key(self.node.domain_id, self.fqn, self.ros_type, self.type_hash)

    def gid(self) -> bytes:
        """A 16-byte GID unique to this entity (rmw_zenoh also derives it from the entity's identity)."""
        return make_gid(self.token())


def make_gid(identity: str) -> bytes:
    return hashlib.sha256(identity.encode()).digest()[:GID_LENGTH]


# --------------------------------------------------------------------------- QoS


class Reliability(Enum):
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(Enum):
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(Enum):
    KEEP_LAST = 1
    KEEP_ALL = 2


@dataclass(frozen=True)
class Qos:
    """The QoS fields rmw_zenoh encodes in a liveliness token. Defaults: ``rmw_qos_profile_default``
    (reliable, volatile, keep last 10); deadline, lifespan and liveliness stay at their defaults
    (rmw_zenoh implements none of them)."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 10

    def to_keyexpr(self) -> str:
        """``<reliability>:<durability>:<history>,<depth>:<deadline>:<lifespan>:<liveliness>``, with every
        field equal to the default profile left empty (rmw_zenoh ``qos_to_keyexpr``): ``::,10:,:,:,,``."""
        default = Qos()
        rel = "" if self.reliability == default.reliability else str(self.reliability.value)
        dur = "" if self.durability == default.durability else str(self.durability.value)
        if self.history == History.KEEP_LAST:
            hist = f",{self.depth}"
        else:
            hist = f"{self.history.value},"
        return f"{rel}:{dur}:{hist}:,:,:,,"

    @staticmethod
    def from_keyexpr(text: str) -> Qos:
        parts = text.split(":")
        if len(parts) != 6:
            raise ConventionError(f"QoS {text!r}: expected 6 ':'-separated fields")
        rel = Reliability(int(parts[0])) if parts[0] else Reliability.RELIABLE
        dur = Durability(int(parts[1])) if parts[1] else Durability.VOLATILE
        kind, _, depth = parts[2].partition(",")
        hist = History(int(kind)) if kind else History.KEEP_LAST
        if hist == History.KEEP_ALL:
            return Qos(rel, dur, hist, 0)
        return Qos(rel, dur, hist, int(depth) if depth else 10)


# --------------------------------------------------------------------------- attachment


@dataclass(frozen=True)
class Attachment:
    """The per-sample attachment: sequence number, source timestamp (ns) and the publisher GID."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_LENGTH:
            raise ConventionError(f"GID must be {GID_LENGTH} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence_number, self.source_timestamp_ns, GID_LENGTH, self.gid)

    @staticmethod
    def decode(data: bytes | None) -> Attachment:
        """Parse an attachment; a missing, short or malformed one raises ConventionError."""
        if data is None:
            raise ConventionError("sample has no attachment")
        if len(data) < ATTACHMENT_LENGTH:
            raise ConventionError(f"attachment of {len(data)} bytes, expected {ATTACHMENT_LENGTH}")
        seq, ts, gid_len, gid = _ATTACHMENT.unpack_from(data)
        if gid_len != GID_LENGTH:
            raise ConventionError(f"attachment GID length {gid_len}, expected {GID_LENGTH}")
        return Attachment(seq, ts, gid)


# --------------------------------------------------------------------------- bridge configuration


@dataclass(frozen=True)
class Topics:
    """ROS 2 topic names (relative names resolve under the namespace). Empty disables a direction."""

    scan_out: str = "artrack/scan"          # sensor_msgs/LaserScan   from …/driver/scan
    moving_out: str = "artrack/moving"      # sensor_msgs/PointCloud2 from …/background/moving
    markers_out: str = "artrack/tracks"     # visualization_msgs/MarkerArray from …/tracker/tracks
    poses_out: str = "artrack/track_poses"  # geometry_msgs/PoseArray from …/tracker/tracks
    scan_in: str = "scan"                   # sensor_msgs/LaserScan → …/driver/scan (with --input)
    odom_in: str = "odom"                   # nav_msgs/Odometry     → …/base/odom  (with --input)
    tf_out: str = "/tf"                     # tf2_msgs/TFMessage world → laser from …/background/moving (--tf)


@dataclass(frozen=True)
class BridgeConfig:
    """Everything `artrack ros2` can be told; defaults match a stock rmw_zenoh setup."""

    domain_id: int = 0
    namespace: str = "/"
    node_name: str = "artrack"
    distro: str = "jazzy"                   # humble: no type hashes (TypeHashNotSupported)
    topics: Topics = field(default_factory=Topics)
    laser_frame: str = "laser"              # frame_id of the LaserScan artrack publishes
    world_frame: str = "odom"               # frame_id of points, markers and poses (artrack's absolute frame)
    qos: Qos = field(default_factory=Qos)
    inbound: bool = False                   # republish ROS scans and odometry onto the artrack bus
    #: Publish world_frame → laser_frame on /tf from artrack's own pose estimate (Moving.pose), for rviz2
    #: on a robot without a ROS TF tree; leave off when ROS already publishes a transform to the laser.
    tf: bool = False
    #: Pose of the laser in the base frame (x, y, yaw): artrack's Odom is the laser pose, ROS odometry
    #: is the base pose.
    laser_in_base: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Longest an inbound scan waits for odometry at or after its stamp (0: never waits).
    odom_wait_s: float = 0.1
    confirmed_only: bool = True             # PoseArray: confirmed tracks only (markers show all)
    range_min: float = 0.0                  # LaserScan.range_min of artrack's scans

    def __post_init__(self) -> None:
        if self.domain_id < 0 or self.domain_id > 232:
            raise ConventionError(f"domain id {self.domain_id} outside 0..232")
        normalize_namespace(self.namespace)
        if not _NAME_TOKEN.match(self.node_name):
            raise ConventionError(f"node name {self.node_name!r} must match [A-Za-z_][A-Za-z0-9_]*")
        for name in (self.topics.scan_out, self.topics.moving_out, self.topics.markers_out,
                     self.topics.poses_out, self.topics.scan_in, self.topics.odom_in, self.topics.tf_out):
            if name:
                qualify(self.namespace, name)

    def fqn(self, topic: str) -> str:
        return qualify(self.namespace, topic)
