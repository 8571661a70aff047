"""artrack's own processes on this machine: start them, wait for them, report the one that died, stop them.

A :class:`Launcher` runs each child as ``python -m services.cli <command> …`` (this interpreter, so no
console script is needed on PATH) with its own log file ``<logdir>/<name>.log`` (stdout and stderr), and
the environment of this process minus the variables that would point a child at another bus or robot
(:data:`BUS_ENV`), plus what the launcher is given. With a parameter tree every child gets
``--params <logdir>/params.toml``, so all processes of a run use the same tree as the process that started
them. It waits for a router's port and for liveliness tokens (``…/<node>/alive``) and, while it waits,
raises :class:`ChildDied` with the tail of the log of any child that exited with an error. It stops its
children cleanly, last started first: SIGCONT (a stopped child cannot act on SIGTERM), SIGTERM, wait,
SIGKILL what did not stop in time (:func:`common.processes.stop_processes`).

Used by ``artrack eval --distributed``, the bench's distributed part, the fleet runs and the tests.
``common`` imports no service: the children are commands, not imports.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from common import keys
from common.net import accepts, free_port
from common.processes import stop_processes

if TYPE_CHECKING:
    from common.config import Params

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[1]
#: Variables a child must not inherit from whoever started this process: they would put it on another bus,
#: under another robot or fleet name. A launcher that wants them sets them (``env=``).
BUS_ENV = ("ARTRACK_ZENOH_CONNECT", "ARTRACK_ZENOH_LISTEN", "ARTRACK_ZENOH_CONFIG", "ARTRACK_ROBOT",
           "ARTRACK_FLEET")


def artrack_command(*args: str) -> list[str]:
    """The command line of ``artrack args…`` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def wait_for(cond: Callable[[], T], timeout: float, what: str, *, period: float = 0.05,
             poll: Callable[[], object] | None = None) -> T:
    """Call ``cond`` every ``period`` seconds until it returns something true, and return that. ``poll``, if
    given, runs before each try (a check that the children are alive, a message to send again). TimeoutError
    naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        if poll is not None:
            poll()
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"not within {timeout:g} s: {what}")
        time.sleep(period)


class ChildDied(RuntimeError):
    """A child exited with an error while the launcher waited; the message ends with the tail of its log."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path
    stopping: bool = False  # stopped or killed on purpose: its exit is not a failure


class Launcher:
    """Child processes of one run, by name (see the module docstring). A context manager: leaving it stops
    every child."""

    def __init__(self, logdir: str | Path, *, env: Mapping[str, str] | None = None,
                 params: Params | None = None) -> None:
        self.logdir = Path(logdir)
        self.logdir.mkdir(parents=True, exist_ok=True)
        #: the environment of every child
        self.child_env = {k: v for k, v in os.environ.items() if k not in BUS_ENV}
        self.child_env["PYTHONPATH"] = str(ROOT)
        self.child_env.update(env or {})
        self.children: dict[str, Child] = {}
        self.params_file: Path | None = None
        if params is not None:
            self.params_file = self.logdir / "params.toml"
            self.params_file.write_text(params.to_toml(), encoding="utf-8")

    # ------------------------------------------------------------------ starting

    def start(self, name: str, command: str, *args: str, env: Mapping[str, str] | None = None,
              stdout: Any = None) -> subprocess.Popen[bytes]:
        """``artrack command args…`` as child ``name`` (``--params`` appended when the launcher has a tree).
        A name may be started again once its process has ended; its log goes on in the same file.
        ``stdout=subprocess.PIPE`` gives the caller the child's stdout (stderr still goes to the log)."""
        old = self.children.get(name)
        if old is not None and old.proc.poll() is None:
            raise RuntimeError(f"{name} is already running")
        cmd = artrack_command(command, *args)
        if self.params_file is not None:
            cmd += ["--params", str(self.params_file)]
        log = self.logdir / f"{name}.log"
        with log.open("ab") as fh:
            proc = subprocess.Popen(cmd, cwd=ROOT, env={**self.child_env, **(env or {})}, stdin=subprocess.DEVNULL,
                                    stdout=fh if stdout is None else stdout, stderr=fh)
        self.children[name] = Child(name, proc, log)
        return proc

    def start_router(self, name: str = "router", port: int | None = None, *args: str,
                     zenoh_config: str | Path | None = None, timeout: float = 15.0) -> str:
        """``artrack router`` listening on tcp/127.0.0.1:``port`` (a free port by default), or as
        ``zenoh_config`` says (then ``port`` is the one that file listens on); returns its endpoint once it
        accepts connections."""
        port = port or free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        where = ["--zenoh-config", str(zenoh_config)] if zenoh_config is not None else ["--listen", endpoint]
        self.start(name, "router", *where, *args)
        self.wait_for(lambda: accepts(port), timeout, f"{name} listening on {endpoint}")
        return endpoint

    # ------------------------------------------------------------------ watching

    def process(self, name: str) -> subprocess.Popen[bytes]:
        return self.children[name].proc

    def exited(self, name: str) -> bool:
        """``name`` was started and its process has ended."""
        c = self.children.get(name)
        return c is not None and c.proc.poll() is not None

    def dead(self) -> list[str]:
        """Children that ended without being stopped."""
        return [n for n, c in self.children.items() if not c.stopping and c.proc.poll() is not None]

    def log(self, name: str) -> Path:
        """The log file of ``name`` (stdout and stderr)."""
        return self.logdir / f"{name}.log"

    def tail(self, name: str, n: int = 2000) -> str:
        """The last ``n`` characters of ``name``'s log."""
        log = self.children[name].log
        return log.read_text(errors="replace")[-n:] if log.is_file() else ""

    def check(self, names: list[str] | None = None) -> None:
        """ChildDied for the first child (of ``names``, default all) that exited with an error unasked."""
        for name, c in self.children.items():
            if names is not None and name not in names:
                continue
            rc = c.proc.poll()
            if rc is not None and rc != 0 and not c.stopping:
                raise ChildDied(f"{name} exited with {rc} (log {c.log}):\n{self.tail(name)}")

    def wait_for(self, cond: Callable[[], T], timeout: float, what: str, *, period: float = 0.05) -> T:
        """:func:`wait_for` that fails at once (ChildDied) when a child dies meanwhile."""
        return wait_for(cond, timeout, what, period=period, poll=self.check)

    def wait_path(self, path: Path, timeout: float = 30.0) -> None:
        """Until ``path`` exists (a pseudo-terminal link a child makes)."""
        self.wait_for(path.exists, timeout, f"{path} to appear")

    def wait_alive(self, session: Any, fleet: str, robot: str, nodes: tuple[str, ...] | list[str],
                   timeout: float = 30.0) -> None:
        """Until the liveliness token ``<fleet>/<robot>/<node>/alive`` of each of ``nodes`` is seen."""
        self.wait_for(lambda: set(nodes) <= alive_nodes(session, fleet, robot), timeout,
                      f"{robot}: {', '.join(nodes)} alive", period=0.1)

    # ------------------------------------------------------------------ stopping

    def signal(self, name: str, sig: signal.Signals) -> None:
        p = self.children[name].proc
        if p.poll() is None:
            p.send_signal(sig)

    def kill(self, name: str) -> None:
        """kill -9 ``name`` and reap it."""
        c = self.children[name]
        c.stopping = True
        if c.proc.poll() is None:
            c.proc.kill()
        c.proc.wait()

    def stop(self, name: str, timeout: float = 5.0) -> int:
        """Stop ``name`` cleanly (SIGTERM, then SIGKILL after ``timeout`` s); its exit code."""
        self._stop([self.children[name]], timeout)
        return int(self.children[name].proc.returncode)

    def stop_all(self, timeout: float = 5.0) -> dict[str, int]:
        """Stop every child, last started first; the exit code of each."""
        self._stop(list(reversed(self.children.values())), timeout)
        return {n: int(c.proc.returncode) for n, c in self.children.items()}

    def _stop(self, children: list[Child], timeout: float) -> None:
        for c in children:
            c.stopping = True
            if c.proc.poll() is None:
                c.proc.send_signal(signal.SIGCONT)
        stop_processes([c.proc for c in children], timeout)

    def __enter__(self) -> Launcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def alive_nodes(session: Any, fleet: str, robot: str, timeout: float = 1.0) -> set[str]:
    """The nodes of ``robot`` whose liveliness token is present now."""
    out = set()
    for reply in session.liveliness().get(f"{fleet}/{robot}/*/alive", timeout=timeout):
        ok = getattr(reply, "ok", None)
        if ok is None:
            continue
        try:
            out.add(keys.split(str(ok.key_expr))[2])
        except ValueError:
            continue
    return out
