"""`artrack up [--config FILE]`: the services of one robot (router, driver on a real S300, background,
classifier, tracker) under supervisord, in the foreground.

It fills in the ``ARTRACK_*`` variables that ``deploy/supervisord.conf`` uses (serial port, listen and
connect endpoints, run, log and state folders, the artrack command) with defaults unless they are set,
checks the parameter tree (``--preset``, ``--params FILE``, ``--set KEY=VALUE``, as every service takes them)
and writes it to ``$ARTRACK_RUN_DIR/params.toml``, which every program reads through ``$ARTRACK_PARAMS``,
then becomes ``supervisord -n -c FILE`` (exec, so signals go straight to supervisord: Ctrl-C or SIGTERM
stops every program, SIGKILL after each one's stopwaitsecs). ``--print-env`` shows the values and exits;
``--ctl status`` (or any supervisorctl command) talks to the running supervisord with the same settings.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
from pathlib import Path

from common.config import add_params_arguments, params_from_args
from services.observe.supervisor import supervisord_command

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"


def artrack_bin() -> str:
    """The artrack command next to this interpreter, else ``python -m services.cli``."""
    script = Path(sys.executable).with_name("artrack")
    if script.exists():
        return str(script)
    found = shutil.which("artrack")
    return found or f"{shlex.quote(sys.executable)} -m services.cli"


def robot_environment(base: dict[str, str], args: argparse.Namespace) -> dict[str, str]:
    """``base`` with every ARTRACK_* variable of deploy/supervisord.conf set (flags win, then ``base``)."""
    # The endpoints are explicit flags in the config; generic Zenoh overrides would also reach the router.
    env = {k: v for k, v in base.items()
           if k not in ("ARTRACK_ZENOH_CONNECT", "ARTRACK_ZENOH_LISTEN", "ARTRACK_ZENOH_CONFIG")}
    state = Path(env.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "artrack"
    defaults = {
        "ARTRACK_BIN": artrack_bin(),
        "ARTRACK_DEPLOY": str(DEPLOY),
        "ARTRACK_SERIAL": "/dev/ttyUSB0",
        "ARTRACK_BAUD": "500000",
        "ARTRACK_LISTEN": "tcp/0.0.0.0:7447",
        "ARTRACK_CONNECT": "tcp/127.0.0.1:7447",
        "ARTRACK_RUN_DIR": str(state / "run"),
        "ARTRACK_LOG_DIR": str(state / "log"),
        "ARTRACK_STATE_DIR": str(state),
    }
    for k, v in defaults.items():
        env.setdefault(k, v)
    for flag, var in (("serial", "ARTRACK_SERIAL"), ("baud", "ARTRACK_BAUD"), ("listen", "ARTRACK_LISTEN"),
                      ("connect", "ARTRACK_CONNECT"), ("robot", "ARTRACK_ROBOT"), ("fleet", "ARTRACK_FLEET"),
                      ("run_dir", "ARTRACK_RUN_DIR"), ("log_dir", "ARTRACK_LOG_DIR"),
                      ("state_dir", "ARTRACK_STATE_DIR")):
        value = getattr(args, flag, None)
        if value is not None:
            env[var] = str(value)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=DEPLOY / "supervisord.conf",
                   help="supervisord config (default deploy/supervisord.conf)")
    p.add_argument("--serial", default=None, help="the S300's serial port ($ARTRACK_SERIAL, /dev/ttyUSB0)")
    p.add_argument("--baud", type=int, default=None, help="its baud rate ($ARTRACK_BAUD, 500000)")
    p.add_argument("--listen", default=None, help="router endpoint ($ARTRACK_LISTEN, tcp/0.0.0.0:7447)")
    p.add_argument("--connect", default=None, help="services' router ($ARTRACK_CONNECT, tcp/127.0.0.1:7447)")
    p.add_argument("--robot", default=None, help="robot name on the bus ($ARTRACK_ROBOT, the host name)")
    p.add_argument("--fleet", default=None, help="fleet name ($ARTRACK_FLEET, artrack)")
    p.add_argument("--run-dir", default=None, help="socket and pid file ($ARTRACK_RUN_DIR)")
    p.add_argument("--log-dir", default=None, help="logs ($ARTRACK_LOG_DIR)")
    p.add_argument("--state-dir", default=None, help="learned model ($ARTRACK_STATE_DIR)")
    p.add_argument("--print-env", action="store_true", help="print the ARTRACK_* values and exit")
    p.add_argument("--ctl", nargs=argparse.REMAINDER, metavar="COMMAND",
                   help="run supervisorctl on the running robot instead, e.g. `artrack up --ctl status`")
    add_params_arguments(p)


def run(args: argparse.Namespace) -> int:
    env = robot_environment(dict(os.environ), args)
    if args.print_env:
        for k in sorted(k for k in env if k.startswith("ARTRACK_")):
            print(f"{k}={env[k]}")
        return 0
    if not args.config.exists():
        print(f"artrack up: no such config: {args.config}", file=sys.stderr)
        return 2
    if args.ctl is not None:
        cmd = [sys.executable, "-m", "supervisor.supervisorctl", "-c", str(args.config.resolve()), *args.ctl]
        os.execve(cmd[0], cmd, env)
    for d in ("ARTRACK_RUN_DIR", "ARTRACK_LOG_DIR", "ARTRACK_STATE_DIR"):
        Path(env[d]).mkdir(parents=True, exist_ok=True)
    # the parameter tree, checked now (a bad file or --set stops here, exit 2) and handed to every program
    params_file = Path(env["ARTRACK_RUN_DIR"]) / "params.toml"
    params_file.write_text(params_from_args(args).to_toml(), encoding="utf-8")
    env["ARTRACK_PARAMS"] = str(params_file)
    cmd = supervisord_command(args.config.resolve())
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(cmd[0], cmd, env)  # supervisord in the foreground, in place of this process
    return 0  # not reached
