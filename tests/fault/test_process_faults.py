"""Process faults under the real supervisord (issue 11): during a simulated scenario (sim → pty → driver →
background → classifier → tracker), each service is killed with SIGKILL, one after another. Each must come
back (a new process, its liveliness token declared again), the classifier must restore its model with no
learned category lost, and the tracker must publish tracks again after its restart. How long each took is
printed and written in docs/reliability.md; timing is not asserted (this machine's speed varies 2–3×).

The supervisord configuration is written with ``services.observe.supervisor.render_config`` (the one
`artrack demo` and `artrack up` use), so the restart policy under test is the deployed one.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common import keys, schema
from services.observe.supervisor import Program, Supervisord, render_config
from tests.conftest import ROOT, Router, artrack_cmd
from tests.fault import Collector, log_records, wait_for

ROBOT = "procfault"
FLEET = "artrack"
SERVICES = ("driver", "background", "classifier", "tracker")


class Liveliness:
    """Every PUT / DELETE of the pipeline's liveliness tokens, with the monotonic time it was heard."""

    def __init__(self, session: zenoh.Session) -> None:
        self.events: list[tuple[float, str, bool]] = []
        self.lock = threading.Lock()

        def on_sample(sample: zenoh.Sample) -> None:
            node = str(sample.key_expr).split("/")[2]
            with self.lock:
                self.events.append((time.monotonic(), node, sample.kind == zenoh.SampleKind.PUT))

        self.sub = session.liveliness().declare_subscriber(f"{FLEET}/{ROBOT}/*/alive", on_sample, history=True)

    def first(self, node: str, put: bool, after: float) -> float | None:
        with self.lock:
            return next((t for t, n, p in self.events if n == node and p == put and t > after), None)

    def alive(self, node: str) -> bool:
        with self.lock:
            state = [p for _, n, p in self.events if n == node]
        return bool(state) and state[-1]


@pytest.fixture
def supervised(router: Router, tmp_path: Path) -> Iterator[Supervisord]:
    link = tmp_path / "tty-s300"
    state = tmp_path / "state"
    env = {k: v for k, v in router.env().items() if k in ("ARTRACK_ZENOH_CONNECT", "PYTHONPATH", "PATH", "HOME")}
    env["ARTRACK_LOG_LEVEL"] = "info"

    def prog(name: str, *args: str, priority: int) -> Program:
        return Program(name=name, command=artrack_cmd(*args), priority=priority, startsecs=1, startretries=10,
                       stopwaitsecs=5, directory=str(ROOT))

    programs = [
        prog("sim", "sim", "paper", "--robot", ROBOT, "--pty-link", str(link), "--duration", "600", priority=10),
        prog("driver", "driver", "--robot", ROBOT, "--serial", str(link), "--clock", "scan", priority=20),
        prog("background", "background", "--robot", ROBOT, priority=30),
        prog("classifier", "classifier", "--robot", ROBOT, "--state-dir", str(state), "--fleet-query-s", "0.5",
             priority=40),
        prog("tracker", "tracker", "--robot", ROBOT, "--state-dir", str(state), priority=50),
    ]
    logs = tmp_path / "logs"
    logs.mkdir()
    sock = tmp_path / "supervisor.sock"
    conf = tmp_path / "supervisord.conf"
    conf.write_text(render_config(programs, socket_path=sock, log_dir=logs, pidfile=tmp_path / "supervisord.pid",
                                  environment=env))
    sup = Supervisord(conf, sock, log_path=logs / "supervisord.out", env={**os.environ, **env})
    try:
        sup.wait_ready(30)
        yield sup
    finally:
        sup.shutdown()


def _pid(sup: Supervisord, name: str, states: tuple[str, ...] = ("RUNNING",)) -> int:
    info = sup.server.getProcessInfo(name)
    assert info["statename"] in states, info
    return int(info["pid"])


def _restored_categories(log: Path) -> list[int]:
    return [int(r["categories"]) for r in log_records(log) if r.get("msg") == "model restored"]  # type: ignore[call-overload]


def test_kill_9_each_service_during_a_scenario(router: Router, zenoh_client: zenoh.Session,
                                               supervised: Supervisord, tmp_path: Path) -> None:
    live = Liveliness(zenoh_client)
    bus = Collector(zenoh_client, f"{FLEET}/{ROBOT}/**", {"tracks": schema.Tracks, "model": schema.Model,
                                                          "stats": schema.Stats})
    model_key = keys.key(FLEET, ROBOT, *keys.MODEL)
    try:
        wait_for(lambda: all(live.alive(n) for n in SERVICES), 40, "every service to be alive")
        # let the scenario run until the classifier has learned something worth losing
        bus.wait(lambda: any(m.weights.shape[0] >= 2 for m in bus.of("classifier/model")),  # type: ignore[attr-defined]
                 60, "the classifier to learn two categories")
        results: dict[str, float] = {}
        for name in SERVICES:
            pid = _pid(supervised, name)
            before_models = bus.of("classifier/model")
            n_tracks = len(bus.of("tracker/tracks"))
            bus.wait(lambda n=n_tracks: len(bus.of("tracker/tracks")) > n + 5, 10, "tracks to flow before the kill")
            if name == "classifier":
                time.sleep(0.6)  # past the 2 Hz save period, so the last published model is on disk
                before_models = bus.of("classifier/model")
            n_at_kill = len(bus.of("tracker/tracks"))
            t_kill = time.monotonic()
            os.kill(pid, signal.SIGKILL)
            wait_for(lambda t=t_kill, n=name: live.first(n, False, t) is not None, 5, f"{name}'s token to go")
            wait_for(lambda t=t_kill, n=name: live.first(n, True, t) is not None, 10, f"{name} to come back")
            t_back = live.first(name, True, t_kill)
            assert t_back is not None
            results[name] = t_back - t_kill
            assert _pid(supervised, name, ("STARTING", "RUNNING")) != pid  # a new process, by supervisord
            if name == "tracker":
                # the old process published nothing after the kill; the first Tracks since is the new one's
                bus.wait(lambda n=n_at_kill: len(bus.of("tracker/tracks")) > n, 5, "the tracker to publish again")
                results["tracks_after_restart"] = time.monotonic() - t_back
            if name == "classifier":
                ref = before_models[-1]
                logf = tmp_path / "logs" / "classifier.log"
                wait_for(lambda f=logf: len(_restored_categories(f)) >= 1, 10, "the classifier to restore its model")
                restored = _restored_categories(logf)[-1]
                assert restored >= ref.weights.shape[0], (restored, ref.weights.shape)  # type: ignore[attr-defined]
                reply = next(iter(zenoh_client.get(model_key, timeout=5.0)))
                now = schema.decode(reply.ok.payload.to_bytes(), schema.Model)  # type: ignore[union-attr]
                c = ref.weights.shape[0]  # type: ignore[attr-defined]
                assert now.weights.shape[0] >= c
                # Fuzzy ART with β = 1 only ever shrinks a category's weights: nothing learned was undone
                assert np.all(now.weights[:c] <= ref.weights + 1e-12)  # type: ignore[attr-defined]
        wait_for(lambda: all(p["statename"] == "RUNNING" for p in supervised.processes()), 5, "all RUNNING")
        state = supervised.processes()
        assert {p["name"]: p["statename"] for p in state} == dict.fromkeys(("sim", *SERVICES), "RUNNING")
        print("restart figures (s):", {k: round(v, 2) for k, v in results.items()})
    finally:
        bus.close()
        live.sub.undeclare()
