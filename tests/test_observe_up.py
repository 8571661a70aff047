"""`artrack up` with deploy/supervisord.conf: the robot's five services under the real supervisord, on the
bus with liveliness and stats while the S300 is not there yet; SIGTERM stops them all. (The driver reading
a serial port that then starts sending is what `artrack demo` does, with the simulator's pty.)"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import psutil

from common import schema
from common.launch import Launcher, alive_nodes
from common.zconfig import ZenohSettings, open_session
from tests.conftest import ROOT, artrack_cmd, free_port

ROBOT = "upbot"
SERVICES = ("router", "driver", "background", "classifier", "tracker")


def test_up_runs_the_robot_services_and_stops_them(tmp_path: Path) -> None:
    port = free_port()
    launcher = Launcher(tmp_path / "logs", env={
        "ARTRACK_LISTEN": f"tcp/127.0.0.1:{port}", "ARTRACK_CONNECT": f"tcp/127.0.0.1:{port}",
        "ARTRACK_SERIAL": str(tmp_path / "s300"), "ARTRACK_ROBOT": ROBOT, "ARTRACK_RUN_DIR": str(tmp_path / "run"),
        "ARTRACK_LOG_DIR": str(tmp_path / "log"), "ARTRACK_STATE_DIR": str(tmp_path / "state")})
    env = launcher.child_env
    up = launcher.start("up", "up")
    session = open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
    stats: dict[str, schema.Stats] = {}
    sub = session.declare_subscriber(f"artrack/{ROBOT}/*/stats", lambda s: stats.__setitem__(
        str(s.key_expr).split("/")[2], schema.decode(s.payload.to_bytes(), schema.Stats)))
    children: list[psutil.Process] = []
    try:
        # every service on the bus, and each but the router (a token only) with stats
        launcher.wait_for(lambda: set(SERVICES) <= alive_nodes(session, "artrack", ROBOT)
                          and set(SERVICES) - {"router"} <= set(stats), 60, "every service alive", period=0.2)
        children = psutil.Process(up.pid).children(recursive=True)
        assert len(children) >= len(SERVICES)
        states: dict[str, str] = {}
        deadline = time.monotonic() + 30  # RUNNING once each has stayed up for its startsecs (5 s)
        while set(states.values()) != {"RUNNING"} and time.monotonic() < deadline:
            ctl = subprocess.run(artrack_cmd("up", "--ctl", "status"), cwd=ROOT, env=env, capture_output=True,
                                 text=True, timeout=30)
            states = dict(ln.split()[:2] for ln in ctl.stdout.splitlines() if ln.strip())
            time.sleep(0.5)
        assert states == dict.fromkeys(SERVICES, "RUNNING"), ctl.stdout + ctl.stderr
        # The driver is up while its serial port does not exist yet; it keeps trying to open it.
        assert not (tmp_path / "s300").exists() and stats["driver"].frames_out == 0
    finally:
        sub.undeclare()
        session.close()
        rc = launcher.stop("up", timeout=40)  # `artrack up` became supervisord: SIGTERM stops every program
    assert rc == 0
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert (tmp_path / "log" / "driver.log").exists()
