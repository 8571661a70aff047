"""Stopping child processes: SIGTERM, wait, then SIGKILL what did not stop in time."""

from __future__ import annotations

import subprocess
from collections.abc import Iterable
from typing import Any


def stop_processes(procs: Iterable[subprocess.Popen[Any]], timeout: float = 5.0) -> None:
    """SIGTERM every running process first (so they stop in parallel), then wait for each in turn and
    SIGKILL any that is still running ``timeout`` seconds into its wait."""
    procs = list(procs)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def stop_process(proc: subprocess.Popen[Any], timeout: float = 5.0) -> None:
    stop_processes([proc], timeout)
