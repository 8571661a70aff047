"""`artrack demo --duration 20` end to end under the real supervisord: kill -9 of the tracker mid-run is
restarted and tracks flow again within 3 s; the report folder, every service's stats in the recording,
and confirmed tracks of the simulated people in tracks.jsonl."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest
import zenoh
from mcap.reader import make_reader

from common.launch import Launcher, wait_for
from common.net import free_port
from common.zconfig import ZenohSettings, open_session
from services.observe.supervisor import rpc

ROBOT = "demobot"
STATS_NODES = ("sim", "driver", "background", "classifier", "tracker", "recorder")


class DemoRun:
    """``artrack demo`` as a child process; its output in ``<out>/../logs/demo.log``."""

    def __init__(self, out: Path, duration: float, *extra: str) -> None:
        self.out, self.port = out, free_port()
        self.launcher = Launcher(out.parent / "logs")
        self.proc = self.launcher.start("demo", "demo", "--duration", f"{duration:g}", "--out", str(out),
                                        "--port", str(self.port), "--robot", ROBOT, *extra)

    @property
    def lines(self) -> list[str]:
        log = self.launcher.log("demo")
        return log.read_text(errors="replace").splitlines() if log.is_file() else []

    def wait_line(self, pattern: str, timeout: float) -> re.Match[str]:
        def match() -> re.Match[str] | None:
            ended = self.proc.poll() is not None  # before reading: a line written just before the end counts
            found = next((m for ln in self.lines if (m := re.search(pattern, ln))), None)
            if found is None and ended:
                raise AssertionError(f"the demo ended without a line matching {pattern!r}")
            return found

        try:
            return wait_for(match, timeout, f"a line matching {pattern!r}", period=0.1)
        except (TimeoutError, AssertionError) as exc:
            raise AssertionError(f"{exc}; output:\n" + "\n".join(self.lines[-30:])) from None

    @property
    def socket(self) -> str:
        return self.wait_line(r"supervisor unix://(\S+)", 30).group(1)

    def finish(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(30)
            raise


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoRun]:
    run = DemoRun(tmp_path_factory.mktemp("demo") / "report", 20)
    try:
        yield run
    finally:
        if run.proc.poll() is None:
            run.proc.send_signal(signal.SIGINT)
            run.proc.wait(60)


def test_kill_9_of_the_tracker_is_restarted_and_tracks_flow_again_within_3_s(demo: DemoRun) -> None:
    demo.wait_line(r"sim=RUNNING", 90)
    session = open_session(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{demo.port}"]))
    arrivals: list[float] = []
    token_back: list[float] = []
    subs = [session.declare_subscriber(f"artrack/{ROBOT}/tracker/tracks", lambda _s: arrivals.append(time.monotonic())),
            session.liveliness().declare_subscriber(
                f"artrack/{ROBOT}/tracker/alive",
                lambda s: token_back.append(time.monotonic()) if s.kind == zenoh.SampleKind.PUT else None)]
    try:
        deadline = time.monotonic() + 20
        while len(arrivals) < 10 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert len(arrivals) >= 10, "tracks were not flowing before the kill"
        server = rpc(demo.socket).supervisor
        old = server.getProcessInfo("tracker")
        assert old["statename"] == "RUNNING"
        os.kill(int(old["pid"]), signal.SIGKILL)
        killed_at = time.monotonic()
        deadline = killed_at + 10
        while time.monotonic() < deadline:
            back = [t for t in arrivals if token_back and t > token_back[-1] > killed_at]
            if len(back) >= 5:
                break
            time.sleep(0.05)
        new = server.getProcessInfo("tracker")
        # supervisord calls a program RUNNING only after startsecs (1 s); tracks may flow before that
        assert new["pid"] != old["pid"] and new["statename"] in ("STARTING", "RUNNING")
        assert token_back and token_back[-1] > killed_at, "the tracker's liveliness token did not come back"
        back = [t for t in arrivals if t > token_back[-1]]
        assert len(back) >= 5, "tracks did not flow again after the restart"
        print(f"kill -9 of the tracker: token back after {token_back[-1] - killed_at:.2f} s, tracks after "
              f"{back[0] - killed_at:.2f} s")
        assert back[0] - killed_at <= 3.0, f"tracks flowed again only {back[0] - killed_at:.2f} s after kill -9"
    finally:
        for s in subs:
            s.undeclare()
        session.close()


def test_demo_writes_the_report_with_stats_of_every_service_and_tracks_of_the_people(demo: DemoRun) -> None:
    assert demo.finish(240) == 0, "\n".join(demo.lines[-40:])
    report = demo.out
    assert demo.wait_line(r"^report: (\S+)", 5).group(1) == str(report)
    metrics = json.loads((report / "metrics.json").read_text())
    assert metrics["frames"] > 150  # 20 s at 12.5 Hz, minus what the killed tracker missed
    for key in ("duration_s", "processing_fps", "tracks_confirmed", "rms_pred_error_m", "nis", "categories",
                "votes", "moving_points_per_frame"):
        assert key in metrics, key
    assert any(report.glob("*.png")) or any(report.glob("**/*.png"))

    # Every service published stats (in the recording, and as the demo saw them on the bus).
    with open(report / "run" / "run.mcap", "rb") as f:
        counts: dict[str, int] = {}
        for _sc, ch, _m in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    for node in STATS_NODES:
        assert counts.get(f"artrack/{ROBOT}/{node}/stats", 0) >= 5, (node, counts)
    seen = json.loads((report / "services.json").read_text())["stats_seen"]
    assert set(STATS_NODES) <= set(seen)

    # tracks.jsonl holds confirmed tracks of the simulated people (truth.jsonl): for each person, one
    # confirmed track stays within 0.5 m of them for at least 2 s of frames.
    truth = {r["frame"]: r for r in map(json.loads, (report / "truth.jsonl").read_text().splitlines())}
    tracks = {r["frame"]: r for r in map(json.loads, (report / "tracks.jsonl").read_text().splitlines())}
    people = {t["id"] for r in truth.values() for t in r["targets"] if t["kind"] == "person"}
    assert len(people) >= 2
    for pid in people:
        following: dict[int, int] = {}  # track id -> frames within 0.5 m of this person
        for f, r in truth.items():
            here = [(t["x"], t["y"]) for t in r["targets"] if t["id"] == pid]
            for t in tracks.get(f, {"tracks": []})["tracks"]:
                if here and t["confirmed"] and np.hypot(t["x"] - here[0][0], t["y"] - here[0][1]) <= 0.5:
                    following[t["id"]] = following.get(t["id"], 0) + 1
        assert max(following.values(), default=0) >= 25, (pid, sorted(following.items()))


def test_ctrl_c_stops_the_demo_and_every_process(tmp_path: Path) -> None:
    run = DemoRun(tmp_path / "report", 60, "--no-report")
    run.wait_line(r"sim=RUNNING", 90)
    procs = psutil.Process(run.proc.pid).children(recursive=True)
    assert len(procs) >= 8  # supervisord and its seven programs
    run.proc.send_signal(signal.SIGINT)
    assert run.finish(60) == 0
    assert not [p for p in procs if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
    assert (tmp_path / "report" / "run" / "run.mcap").exists()  # the recorder finished its file
