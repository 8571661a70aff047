"""deploy/: the robot's supervisord config, the systemd units and the Zenoh configs are valid, and every
command line in them is one that artrack accepts."""

from __future__ import annotations

import argparse
import configparser
import importlib
import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import zenoh

from services.cli import COMMANDS
from services.observe.up import robot_environment
from tests.conftest import ROOT, Router, artrack_cmd

DEPLOY = ROOT / "deploy"
UNITS = sorted((DEPLOY / "systemd").glob("artrack-*.service"))
ROBOT_SERVICES = {"router", "driver", "background", "classifier", "tracker"}


def parse_artrack(argv: list[str]) -> argparse.Namespace:
    """Parse an artrack command line exactly as `artrack` would (SystemExit on a bad option)."""
    command, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[command][0])
    parser = argparse.ArgumentParser(prog=f"artrack {command}")
    module.add_arguments(parser)
    return parser.parse_args(rest)


def env_file() -> dict[str, str]:
    lines = (DEPLOY / "systemd" / "artrack.env").read_text().splitlines()
    return dict(ln.split("=", 1) for ln in lines if ln.strip() and not ln.startswith("#"))


def test_systemd_units_have_restart_and_memory_limits() -> None:
    assert {u.stem.removeprefix("artrack-") for u in UNITS} == ROBOT_SERVICES
    env = env_file()
    for unit in UNITS:
        cp = configparser.ConfigParser(strict=False, interpolation=None)
        cp.optionxform = str  # type: ignore[assignment,method-assign]
        cp.read(unit)
        assert cp["Service"]["Restart"] == "on-failure", unit
        assert int(cp["Unit"]["StartLimitBurst"]) > 0 and int(cp["Unit"]["StartLimitIntervalSec"]) > 0, unit
        assert re.fullmatch(r"\d+[KMG]", cp["Service"]["MemoryMax"]), unit
        assert cp["Unit"]["PartOf"] == "artrack.target"
        argv = shlex.split(re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], cp["Service"]["ExecStart"]))
        assert argv[0] == "/opt/artrack/.venv/bin/artrack"
        assert argv[1] == unit.stem.removeprefix("artrack-")
        parse_artrack(argv[1:])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_the_units(tmp_path: Path) -> None:
    # Point the units at this checkout's artrack and env file, then let systemd check every setting.
    for f in [*UNITS, DEPLOY / "systemd" / "artrack.target"]:
        text = f.read_text().replace("/opt/artrack/.venv/bin/artrack", str(ROOT / ".venv" / "bin" / "artrack"))
        text = text.replace("/etc/artrack/artrack.env", str(DEPLOY / "systemd" / "artrack.env"))
        (tmp_path / f.name).write_text(text)
    res = subprocess.run(["systemd-analyze", "verify", *map(str, sorted(tmp_path.iterdir()))],
                         capture_output=True, text=True, timeout=60)
    out = res.stdout + res.stderr
    assert res.returncode == 0 and "ignoring" not in out and "Unknown" not in out, out


def test_robot_supervisord_config_runs_the_five_services_with_restart_limits(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from supervisor.datatypes import RestartUnconditionally
    from supervisor.options import ServerOptions

    args = argparse.Namespace(serial="/dev/ttyUSB1", baud=None, listen=None, connect=None, robot="r1",
                              fleet=None, run_dir=str(tmp_path), log_dir=str(tmp_path), state_dir=str(tmp_path))
    env = robot_environment({"HOME": str(tmp_path), "ARTRACK_ZENOH_CONNECT": "tcp/elsewhere:1"}, args)
    assert env["ARTRACK_SERIAL"] == "/dev/ttyUSB1" and env["ARTRACK_LISTEN"] == "tcp/0.0.0.0:7447"
    assert "ARTRACK_ZENOH_CONNECT" not in env  # the config's explicit endpoints rule
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    opts = ServerOptions()
    opts.realize(args=["-c", str(DEPLOY / "supervisord.conf")])
    programs = {g.name: g.process_configs[0] for g in opts.process_group_configs}
    assert set(programs) == ROBOT_SERVICES
    for name, pc in programs.items():
        assert pc.autorestart is RestartUnconditionally and 0 < pc.startretries <= 10 and pc.startsecs >= 1, name
        assert pc.killasgroup and pc.stopasgroup
        argv = shlex.split(pc.command)
        assert argv[0] == env["ARTRACK_BIN"].split()[0]
        cmd = argv[argv.index("-m") + 2:] if "-m" in argv else argv[1:]
        assert cmd[0] == name
        ns = parse_artrack(cmd)
        if name == "driver":
            assert ns.serial == "/dev/ttyUSB1" and ns.baud == 500000
        if name == "router":
            assert ns.listen == ["tcp/0.0.0.0:7447"] and ns.zenoh_config.endswith("deploy/zenoh/robot.json5")
    assert min(programs.values(), key=lambda pc: pc.priority).name == "router"


def test_zenoh_configs_robot_router_and_laptop_client() -> None:
    robot = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "robot.json5"))
    laptop = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "laptop.json5"))

    def get(conf: zenoh.Config, path: str) -> object:
        return json.loads(conf.get_json(path))

    assert get(robot, "mode") == "router" and get(robot, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert get(laptop, "mode") == "client" and get(laptop, "listen/endpoints") == []
    endpoints = get(laptop, "connect/endpoints")
    assert isinstance(endpoints, list) and len(endpoints) == 1
    assert re.fullmatch(r"tcp/[\w.-]+:7447", str(endpoints[0]))
    assert get(robot, "scouting/multicast/enabled") is False
    assert get(laptop, "scouting/multicast/enabled") is False


def test_laptop_watch_reaches_a_router_started_with_the_robot_config(tmp_path: Path) -> None:
    with Router(tmp_path, None, "--zenoh-config", str(DEPLOY / "zenoh" / "robot.json5"), "--robot", "cfgbot") as r:
        res = subprocess.run(artrack_cmd("watch", "--zenoh-config", str(DEPLOY / "zenoh" / "laptop.json5"),
                                         "--connect", r.endpoint, "--once", "--settle", "1.5"),
                             cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    assert "connected" in res.stdout.splitlines()[0] and "service cfgbot/router up" in res.stdout
