"""Zenoh configuration.

The embedded default needs no configuration: one router per robot listening on ``tcp/127.0.0.1:7447``;
services connect to it as clients; multicast scouting and gossip are off and endpoints are explicit.
Overrides, weakest first: a JSON5 config file (``--zenoh-config`` or ``ARTRACK_ZENOH_CONFIG``), the
``ARTRACK_ZENOH_CONNECT`` / ``ARTRACK_ZENOH_LISTEN`` environment variables, then command-line flags.

``ARTRACK_ZENOH_LOWLATENCY=1`` (off by default) asks for Zenoh's low-latency unicast transport on every link
of this process: a put is written to the socket by the publishing thread instead of being handed to Zenoh's
transmit thread (a shorter latency tail on a loaded machine, docs/performance.md). Its costs: no
fragmentation, so a payload over ``LOWLATENCY_MAX_MESSAGE_BYTES`` (~49 kB) is not delivered at all;
no QoS priorities. A link is low-latency only when both ends ask for it (set it for the router and the
services alike); a session without it (a laptop watching) still connects over the ordinary transport.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.errors import InputError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: the largest payload the low-latency transport delivers (it does not fragment; zenoh 1.10.2, default
#: batch size, measured: 49 000 bytes arrive, 50 000 do not)
LOWLATENCY_MAX_MESSAGE_BYTES = 49_000
CONNECT_WARN_S = 5.0
log = logging.getLogger("artrack.zenoh")
#: The link protocols of Zenoh endpoints (``PROTO/ADDRESS``).
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "serial", "unixsock-stream", "unixpipe", "vsock")


class ZenohConfigError(InputError):
    """A Zenoh config file or endpoint that cannot be used (one line: which and why)."""


def check_endpoint(endpoint: str, flag: str = "--connect") -> str:
    """``endpoint`` if it reads as a Zenoh endpoint (``PROTO/ADDRESS``, e.g. ``tcp/127.0.0.1:7447``)."""
    proto, sep, address = str(endpoint).partition("/")
    if not sep or proto not in PROTOCOLS or not address.split("?")[0].split("#")[0].strip() or "://" in endpoint:
        raise ZenohConfigError(f"{flag} {endpoint!r}: not a Zenoh endpoint (expected PROTO/ADDRESS, e.g. "
                               f"{DEFAULT_ENDPOINT}; protocols: {', '.join(PROTOCOLS)})")
    return endpoint


def lowlatency_from_env() -> bool:
    """``ARTRACK_ZENOH_LOWLATENCY``: 1 or true asks for the low-latency transport; unset, empty, 0 or false not."""
    flag = os.environ.get("ARTRACK_ZENOH_LOWLATENCY", "").strip().lower()
    if flag not in ("", "0", "1", "true", "false"):
        raise ZenohConfigError(f"ARTRACK_ZENOH_LOWLATENCY={flag!r}: expected 1 or 0")
    return flag in ("1", "true")


@dataclass
class ZenohSettings:
    mode: str = "client"  # "client" for services, "router" for `artrack router`, "peer" for tools
    connect: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    #: Zenoh's low-latency transport (module docstring); every session of the process follows the variable
    lowlatency: bool = field(default_factory=lambda: lowlatency_from_env())

    @classmethod
    def from_env(cls, mode: str = "client", config_file: str | None = None) -> ZenohSettings:
        """The embedded default for ``mode``, unless a config file is given (argument or
        ``ARTRACK_ZENOH_CONFIG``): then its endpoints rule, and only explicit overrides are applied."""
        s = cls(mode=mode, config_file=config_file or os.environ.get("ARTRACK_ZENOH_CONFIG") or None)
        if s.config_file:
            s.connect, s.listen = [], []
        elif mode == "router":
            s.listen, s.connect = [DEFAULT_ENDPOINT], []
        if os.environ.get("ARTRACK_ZENOH_CONNECT"):
            s.connect = [e for e in os.environ["ARTRACK_ZENOH_CONNECT"].split(",") if e]
        if os.environ.get("ARTRACK_ZENOH_LISTEN"):
            s.listen = [e for e in os.environ["ARTRACK_ZENOH_LISTEN"].split(",") if e]
        return s


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """Build a zenoh.Config: the file (if any) first, then the explicit settings on top of it. Raises
    :class:`ZenohConfigError` for a file that cannot be read or an endpoint that is not one."""
    for e in settings.connect:
        check_endpoint(e, "--connect")
    for e in settings.listen:
        check_endpoint(e, "--listen")
    if settings.config_file:
        try:
            conf = zenoh.Config.from_file(settings.config_file)
        except zenoh.ZError as exc:
            why = re.sub(r" at \S+\.rs:\d+\.?", "", " ".join(str(exc).split()))[:300]
            raise ZenohConfigError(f"--zenoh-config {settings.config_file}: cannot be used: {why}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect or not settings.config_file:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if settings.listen or not settings.config_file:
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    if not (settings.config_file and "shared_memory" in Path(settings.config_file).read_text(errors="replace")):
        # No implicit shared-memory pool: Zenoh would give every session a 16 MiB pool for payloads over
        # 3 kB (scans, moving points), mapped by every process that receives from it (+16–80 MB resident
        # memory each), for no measurable latency gain on loopback at these sizes (docs/performance.md).
        # A config file that says anything of shared_memory keeps its own choice.
        conf.insert_json5("transport/shared_memory/transport_optimization/enabled", "false")
    if settings.lowlatency:
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")  # Zenoh: lowlatency requires QoS off
    if not settings.config_file:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
    # Clients keep trying to reach their router rather than failing at start (robot boot order).
    if settings.mode == "client" and not settings.config_file:
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open the session. A client keeps trying to reach its router (robot boot order); while it does, a
    warning names the endpoints every ``CONNECT_WARN_S`` seconds, so a wrong address is not a silent wait."""
    conf = make_config(settings)
    done = threading.Event()

    def warn() -> None:
        waited = 0.0
        while not done.wait(CONNECT_WARN_S):
            waited += CONNECT_WARN_S
            log.warning("still connecting: no router answers yet", extra={"fields": {
                "connect": settings.connect or "(from --zenoh-config)", "waited_s": waited}})

    threading.Thread(target=warn, name="zenoh-connect-warning", daemon=True).start()
    try:
        return zenoh.open(conf)
    finally:
        done.set()
