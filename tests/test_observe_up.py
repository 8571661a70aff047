"""`artrack up` with deploy/supervisord.conf: the robot's five services under the real supervisord, on the
bus with liveliness and stats while the S300 is not there yet; SIGTERM stops them all. (The driver reading
a serial port that then starts sending is what `artrack demo` does, with the simulator's pty.)"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import psutil
import zenoh

from common import schema
from common.zconfig import ZenohSettings, open_session
from tests.conftest import ROOT, artrack_cmd, free_port

ROBOT = "upbot"
SERVICES = ("router", "driver", "background", "classifier", "tracker")


def alive_nodes(session: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr).split("/")[2] for r in session.liveliness().get(f"artrack/{ROBOT}/*/alive",
                                                                              timeout=1.0) if r.ok}


def test_up_runs_the_robot_services_and_stops_them(tmp_path: Path) -> None:
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), ARTRACK_LISTEN=f"tcp/127.0.0.1:{port}",
               ARTRACK_CONNECT=f"tcp/127.0.0.1:{port}", ARTRACK_SERIAL=str(tmp_path / "s300"),
               ARTRACK_ROBOT=ROBOT, ARTRACK_RUN_DIR=str(tmp_path / "run"), ARTRACK_LOG_DIR=str(tmp_path / "log"),
               ARTRACK_STATE_DIR=str(tmp_path / "state"))
    up = subprocess.Popen(artrack_cmd("up"), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    session = open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
    stats: dict[str, schema.Stats] = {}
    sub = session.declare_subscriber(f"artrack/{ROBOT}/*/stats", lambda s: stats.__setitem__(
        str(s.key_expr).split("/")[2], schema.decode(s.payload.to_bytes(), schema.Stats)))
    children: list[psutil.Process] = []
    try:
        deadline = time.monotonic() + 60
        while (set(SERVICES) - alive_nodes(session) or set(SERVICES) - {"router"} - set(stats)) \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        assert alive_nodes(session) >= set(SERVICES)
        assert set(stats) >= set(SERVICES) - {"router"}  # the router publishes a token only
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
        up.send_signal(signal.SIGTERM)  # `artrack up` became supervisord: it stops every program
        rc = up.wait(40)
    assert rc == 0
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    assert (tmp_path / "log" / "driver.log").exists()
