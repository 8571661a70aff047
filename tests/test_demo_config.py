"""The demo's supervisord config (parsed by supervisord itself), its port fallback, and the supervisor helper
on a real supervisord."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import time
from pathlib import Path

import pytest

from common.config import load_params
from services.observe.demo import STOP_ORDER, child_env, make_plan, pick_port, programs
from services.observe.supervisor import Program, Supervisord, render_config


def plan_for(tmp_path: Path, port: int = 0) -> argparse.Namespace:
    return argparse.Namespace(out=str(tmp_path / "rep"), port=port, robot="r1", fleet="artrack",
                              scenario="paper", duration=12.0)


def test_port_7447_taken_falls_back_to_a_free_one() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        other = pick_port(taken)
        assert other != taken and other > 0
    assert pick_port(other) == other  # free: kept


def test_demo_config_is_what_supervisord_reads(tmp_path: Path) -> None:
    from supervisor.datatypes import RestartUnconditionally, RestartWhenExitUnexpected
    from supervisor.options import ServerOptions

    plan = make_plan(plan_for(tmp_path))
    conf = tmp_path / "s.conf"
    conf.write_text(render_config(programs(plan), socket_path=plan.socket_path, log_dir=tmp_path,
                                  pidfile=tmp_path / "s.pid"))
    opts = ServerOptions()
    opts.realize(args=["-c", str(conf)])
    pcs = {g.name: g.process_configs[0] for g in opts.process_group_configs}
    assert set(pcs) == set(STOP_ORDER)
    by_priority = [n for n, _ in sorted(pcs.items(), key=lambda kv: kv[1].priority)]
    assert by_priority[0] == "router" and by_priority[1] == "recorder" and by_priority[-1] == "sim"
    for name, pc in pcs.items():
        assert pc.startretries == 5 and pc.stopasgroup and pc.killasgroup
        env = pc.environment or {}
        if name == "router":
            assert "ARTRACK_ZENOH_CONNECT" not in env
            assert f"--listen {plan.endpoint}" in pc.command
        else:
            assert env["ARTRACK_ZENOH_CONNECT"] == plan.endpoint
        if name == "sim":
            assert pc.autostart is False and pc.autorestart is RestartWhenExitUnexpected
            assert "--duration 12" in pc.command and f"--pty-link {plan.run_dir / 's300'}" in pc.command
        else:
            assert pc.autostart is True and pc.autorestart is RestartUnconditionally
    assert f"--serial {plan.run_dir / 's300'} --clock scan" in pcs["driver"].command
    # every program reads the one parameter tree of the run: the scenario's scanner (12.5 Hz for the clock)
    assert child_env(plan)["ARTRACK_PARAMS"] == str(plan.params_file)
    assert load_params(files=[plan.params_file], environ={}).scanner.rate_hz == 12.5
    assert f"record -o {plan.recording}" in pcs["recorder"].command


def test_supervisord_restarts_a_killed_program_and_shutdown_leaves_nothing(tmp_path: Path) -> None:
    sock = tmp_path / "s.sock"
    conf = tmp_path / "s.conf"
    conf.write_text(render_config([Program("napper", ["sleep", "300"], startsecs=0)], socket_path=sock,
                                  log_dir=tmp_path, pidfile=tmp_path / "s.pid"))
    sup = Supervisord(conf, sock, log_path=tmp_path / "out.log")
    try:
        sup.wait_ready()
        deadline = time.monotonic() + 10
        while not (info := sup.server.getProcessInfo("napper"))["pid"] and time.monotonic() < deadline:
            time.sleep(0.05)
        first = int(info["pid"])
        sup.processes()
        os.kill(first, signal.SIGKILL)
        while (sup.server.getProcessInfo("napper")["pid"] in (0, first)) and time.monotonic() < deadline:
            time.sleep(0.05)
        second = int(sup.server.getProcessInfo("napper")["pid"])
        assert second not in (0, first)
        sup.processes()
    finally:
        assert sup.shutdown() == 0
    with pytest.raises(ProcessLookupError):
        os.kill(second, 0)
