"""Shared fixtures: a real Zenoh router process on a free loopback port, and the shared data folder."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from common.net import free_port, wait_port  # noqa: F401  (used by tests through this module)
from common.processes import stop_process  # noqa: F401  (used by tests through this module)

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT.parent / "shared" / "data").resolve()


def artrack_cmd(*args: str) -> list[str]:
    """The artrack command line, run with this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "services.cli", *args]


class Router:
    def __init__(self, port: int, proc: subprocess.Popen[bytes]) -> None:
        self.port, self.proc = port, proc
        self.endpoint = f"tcp/127.0.0.1:{port}"

    def env(self, **extra: str) -> dict[str, str]:
        """Environment for a child process that should connect to this router."""
        e = dict(os.environ)
        e.update({"ARTRACK_ZENOH_CONNECT": self.endpoint, "PYTHONPATH": str(ROOT), **extra})
        return e


def start_router(port: int | None = None, *extra: str) -> Router:
    port = port or free_port()
    proc = subprocess.Popen(artrack_cmd("router", "--listen", f"tcp/127.0.0.1:{port}", *extra), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wait_port(port)
    return Router(port, proc)


@pytest.fixture
def router() -> Iterator[Router]:
    r = start_router()
    try:
        yield r
    finally:
        stop_process(r.proc)


@pytest.fixture
def zenoh_client(router: Router):  # type: ignore[no-untyped-def]
    """An in-test Zenoh client session connected to the router."""
    from common.zconfig import ZenohSettings, open_session

    s = open_session(ZenohSettings(mode="client", connect=[router.endpoint]))
    try:
        yield s
    finally:
        s.close()


def need_data(name: str) -> Path:
    p = DATA / name
    if not p.exists():
        pytest.skip(f"{p} not found: the shared data folder is missing")
    return p
