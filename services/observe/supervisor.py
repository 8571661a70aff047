"""Run artrack programs under the real supervisord and control it over its XML-RPC unix socket.

:func:`render_config` writes a supervisord configuration for a list of :class:`Program` specs;
:class:`Supervisord` starts ``supervisord -n -c FILE`` as a child process (its own process group, so a
Ctrl-C in the terminal reaches only us and we decide the shutdown order), waits for its socket, and
wraps the calls we need (process info, stop in order, shutdown, kill leftovers).
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
import xmlrpc.client
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
from supervisor.xmlrpc import SupervisorTransport

#: supervisord process states (supervisor.states.ProcessStates) by name.
RUNNING, STARTING, BACKOFF, EXITED, FATAL, STOPPED = "RUNNING", "STARTING", "BACKOFF", "EXITED", "FATAL", \
    "STOPPED"


@dataclass
class Program:
    """One ``[program:x]`` section. ``autorestart``: "true", "false" or "unexpected"."""

    name: str
    command: Sequence[str]
    priority: int = 100
    autostart: bool = True
    autorestart: str = "true"
    startretries: int = 5
    startsecs: int = 1
    stopwaitsecs: int = 5
    exitcodes: str = "0"
    environment: Mapping[str, str] = field(default_factory=dict)
    directory: str | None = None


def _quote_env(value: str) -> str:
    # supervisord's environment= values: quoted, with % doubled (it does %-expansion).
    return '"' + value.replace("%", "%%").replace('"', '\\"') + '"'


def render_config(programs: Sequence[Program], *, socket_path: Path, log_dir: Path,
                  pidfile: Path, environment: Mapping[str, str] | None = None) -> str:
    """The text of a supervisord config running ``programs``; logs go to ``log_dir/<name>.log``."""
    lines = [
        "[unix_http_server]", f"file={socket_path}", "chmod=0700", "",
        "[supervisord]", "nodaemon=true", f"logfile={log_dir / 'supervisord.log'}", "logfile_maxbytes=10MB",
        f"pidfile={pidfile}", f"childlogdir={log_dir}", "loglevel=info", "minfds=1024", "minprocs=200",
    ]
    if environment:
        lines.append("environment=" + ",".join(f"{k}={_quote_env(v)}" for k, v in environment.items()))
    lines += [
        "", "[rpcinterface:supervisor]",
        "supervisor.rpcinterface_factory = supervisor.rpcinterface:make_main_rpcinterface", "",
        "[supervisorctl]", f"serverurl=unix://{socket_path}", "",
    ]
    for p in programs:
        cmd = " ".join(shlex.quote(c).replace("%", "%%") for c in p.command)
        lines += [
            f"[program:{p.name}]", f"command={cmd}", f"priority={p.priority}", f"autostart={str(p.autostart).lower()}",
            f"autorestart={p.autorestart}", f"startretries={p.startretries}", f"startsecs={p.startsecs}",
            f"exitcodes={p.exitcodes}", "stopsignal=TERM", f"stopwaitsecs={p.stopwaitsecs}",
            "stopasgroup=true", "killasgroup=true", "redirect_stderr=true",
            f"stdout_logfile={log_dir / (p.name + '.log')}", "stdout_logfile_maxbytes=20MB",
            "stdout_logfile_backups=1",
        ]
        if p.directory:
            lines.append(f"directory={p.directory}")
        if p.environment:
            lines.append("environment=" + ",".join(f"{k}={_quote_env(v)}" for k, v in p.environment.items()))
        lines.append("")
    return "\n".join(lines)


def supervisord_command(config: Path) -> list[str]:
    """``supervisord -n -c FILE`` with this interpreter (works without the venv's bin on PATH)."""
    return [sys.executable, "-m", "supervisor.supervisord", "-n", "-c", str(config)]


def rpc(socket_path: Path | str) -> Any:
    """An XML-RPC proxy to supervisord on a unix socket (``proxy.supervisor.getAllProcessInfo()``)."""
    return xmlrpc.client.ServerProxy("http://127.0.0.1", transport=SupervisorTransport(
        None, None, f"unix://{socket_path}"))


class Supervisord:
    """A supervisord child process and its control socket."""

    def __init__(self, config: Path, socket_path: Path, *, log_path: Path | None = None,
                 env: Mapping[str, str] | None = None) -> None:
        self.config, self.socket_path = config, socket_path
        out = open(log_path, "ab") if log_path else None
        try:
            self.proc = subprocess.Popen(supervisord_command(config), stdout=out or subprocess.DEVNULL,
                                         stderr=subprocess.STDOUT, env=dict(env) if env is not None else None,
                                         start_new_session=True)
        finally:
            if out:
                out.close()
        self._known: dict[int, psutil.Process] = {}

    @property
    def server(self) -> Any:
        return rpc(self.socket_path).supervisor

    def wait_ready(self, timeout: float = 15.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"supervisord exited with {self.proc.returncode}; see its log")
            try:
                if self.server.getState()["statename"] == "RUNNING":
                    return
            except (OSError, xmlrpc.client.Fault):
                pass
            time.sleep(0.1)
        raise TimeoutError(f"supervisord not ready on {self.socket_path} after {timeout} s")

    def processes(self) -> list[dict[str, Any]]:
        """``getAllProcessInfo()``; [] when supervisord does not answer."""
        try:
            info = list(self.server.getAllProcessInfo())
        except (OSError, xmlrpc.client.Fault, xmlrpc.client.ProtocolError):
            return []
        for p in info:
            pid = int(p.get("pid") or 0)
            if pid and pid not in self._known:
                try:  # a Process object remembers the start time, so a reused pid is never signalled
                    self._known[pid] = psutil.Process(pid)
                except psutil.Error:
                    pass
        return info

    def stop_in_order(self, names: Sequence[str]) -> None:
        """Stop programs one by one (e.g. the source first, the recorder last) so data drains."""
        for name in names:
            try:
                self.server.stopProcess(name, True)
            except (OSError, xmlrpc.client.Fault, xmlrpc.client.ProtocolError):
                pass

    def shutdown(self, timeout: float = 20.0) -> int:
        """supervisorctl shutdown, wait, then kill supervisord and any program process left over."""
        self.processes()
        try:
            self.server.shutdown()
        except (OSError, xmlrpc.client.Fault, xmlrpc.client.ProtocolError):
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        kill_leftovers(list(self._known.values()))
        return int(self.proc.returncode or 0)


def kill_leftovers(known: Sequence[psutil.Process], grace: float = 2.0) -> list[int]:
    """SIGTERM, then SIGKILL, every process of ``known`` still running (and its children).
    Returns the pids that were still there."""
    procs: list[psutil.Process] = []
    for p in known:
        try:
            if p.is_running():
                procs += [p, *p.children(recursive=True)]
        except psutil.Error:
            continue
    for p in procs:
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(procs, timeout=grace)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass
    return [p.pid for p in procs]
