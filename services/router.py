"""`artrack router`: a Zenoh session in router mode (no extra binary), listening on tcp/127.0.0.1:7447.

With ``--zenoh-config`` it applies a full Zenoh configuration file (TLS, access control, fleet
connections: see deploy/). It publishes its own liveliness token and stays up until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

import zenoh

from common import keys
from common.runtime import add_common_arguments, settings_from_args, setup_logging
from common.zconfig import make_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)


def run(args: argparse.Namespace) -> int:
    setup_logging(args.log_level)
    log = logging.getLogger("artrack.router")
    settings = settings_from_args(args, mode="router")
    session = zenoh.open(make_config(settings))
    token = session.liveliness().declare_token(keys.alive_key(args.fleet, args.robot, "router"))
    log.info("router up", extra={"fields": {"listen": settings.listen, "connect": settings.connect,
                                             "config": settings.config_file, "zid": str(session.zid())}})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()
    token.undeclare()
    session.close()
    log.info("router down")
    return 0
