"""Key expressions (DESIGN §2): ``<fleet>/<robot>/<node>/<topic>``, lowercase ``[a-z0-9_-]`` chunks."""

from __future__ import annotations

import re
import socket

DEFAULT_FLEET = "artrack"
_CHUNK = re.compile(r"^[a-z0-9_-]+$")

# (node, topic) of every artrack topic; the table of DESIGN §2.
SCAN = ("driver", "scan")
ODOM = ("base", "odom")
MOVING = ("background", "moving")
CLUSTERS = ("classifier", "clusters")
TRACKS = ("tracker", "tracks")
VERIFIED = ("tracker", "verified")
MODEL = ("classifier", "model")
TRUTH = ("sim", "truth")
DATA_TOPICS = (SCAN, ODOM, MOVING, CLUSTERS, TRACKS, VERIFIED, MODEL, TRUTH)


def sanitize(chunk: str) -> str:
    """Make a host name or label a valid key chunk: lowercase, other characters to ``-``."""
    out = re.sub(r"[^a-z0-9_-]", "-", chunk.lower()).strip("-")
    return out or "robot"


def default_robot() -> str:
    return sanitize(socket.gethostname().split(".")[0])


def check_chunk(chunk: str, what: str = "chunk") -> str:
    if not _CHUNK.match(chunk):
        raise ValueError(f"{what} {chunk!r} must match [a-z0-9_-]+")
    return chunk


def key(fleet: str, robot: str, node: str, topic: str) -> str:
    for c, what in ((fleet, "fleet"), (robot, "robot"), (node, "node"), (topic, "topic")):
        check_chunk(c, what)
    return f"{fleet}/{robot}/{node}/{topic}"


def alive_key(fleet: str, robot: str, node: str) -> str:
    return key(fleet, robot, node, "alive")


def stats_key(fleet: str, robot: str, node: str) -> str:
    return key(fleet, robot, node, "stats")


def fleet_model_selector(fleet: str) -> str:
    """Every robot's model in the fleet: ``<fleet>/*/classifier/model``."""
    return f"{check_chunk(fleet, 'fleet')}/*/{MODEL[0]}/{MODEL[1]}"


def split(key_expr: str) -> tuple[str, str, str, str]:
    parts = str(key_expr).split("/")
    if len(parts) != 4:
        raise ValueError(f"{key_expr!r} is not <fleet>/<robot>/<node>/<topic>")
    return parts[0], parts[1], parts[2], parts[3]
