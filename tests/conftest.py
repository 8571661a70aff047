"""Shared fixtures: a real Zenoh router process on a free loopback port (a launcher for the processes that
connect to it), and the shared data folder."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from common.launch import Launcher, artrack_command, wait_for  # noqa: F401  (used by tests through this module)
from common.net import free_port  # noqa: F401  (used by tests through this module)
from common.processes import stop_process  # noqa: F401  (used by tests through this module)

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT.parent / "shared" / "data").resolve()
artrack_cmd = artrack_command


class Router(Launcher):
    """``artrack router`` on a loopback port, and the launcher of the processes that connect to it: every
    child it starts gets ``ARTRACK_ZENOH_CONNECT`` = its endpoint; logs in ``logdir``."""

    def __init__(self, logdir: str | Path, port: int | None = None, *extra: str) -> None:
        super().__init__(logdir)
        self.port = port or free_port()
        self.endpoint = self.start_router("router", self.port, *extra)
        self.child_env["ARTRACK_ZENOH_CONNECT"] = self.endpoint

    def env(self, **extra: str) -> dict[str, str]:
        """Environment for a child process, started by hand, that should connect to this router."""
        return {**self.child_env, **extra}


@pytest.fixture(autouse=True)
def _state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every service a test starts keeps its state (model file, reserved track ids) in the test's own
    folder, never in the user's ~/.local/state/artrack."""
    monkeypatch.setenv("ARTRACK_STATE_DIR", str(tmp_path / "artrack-state"))


@pytest.fixture
def router(tmp_path: Path) -> Iterator[Router]:
    with Router(tmp_path / "processes") as r:
        yield r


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


def recording_steps(name: str, sets: tuple[str, ...], frames: int) -> Iterator[tuple[Any, Any]]:
    """The first ``frames`` scans of the shared recording ``name`` through the in-process chain with the tree
    ``sets``: (source frame, the chain's output) for each scan that gave one (skips without the data)."""
    from services.eval.chain import Chain
    from services.eval.run import source_params
    from services.eval.sources import open_source

    src = open_source(str(need_data(name)), robot="t", max_frames=frames)
    chain = Chain("t", source_params(src, sets=sets), through_wire=False)
    for f in src.frames:
        out = chain.step(f.scan, f.odom)
        if out is not None:
            yield f, out
