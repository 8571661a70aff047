"""Soak (issue 11, behind ``-m slow``; `make soak`): the distributed pipeline at full speed for
``ARTRACK_SOAK_FRAMES`` frames (default 100,000): ``artrack sim paper --lockstep`` as fast as the pipeline
answers, writing S300 telegrams to a pty read by ``artrack driver --serial``, then background, classifier
and tracker, all as processes on a real router.

Pass: the resident memory of each service grows by less than 20 MB between the end of the warm-up and
the end, not counting its /dev/shm mappings (Zenoh's shared-memory segment, a fixed 16 MiB pool mapped
once some 30 s into the run; raw RSS growth is reported beside it); no frame is lost on the reliable
topics (every ``seq`` of scan, odom, moving, clusters, verified and tracks follows the previous one, and
every scan has its tracks); every process is still up. The figures are printed (run with ``-s``) and
written to ``$ARTRACK_SOAK_REPORT`` if set.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import psutil
import pytest
import zenoh

from common import keys, schema
from tests.conftest import Router
from tests.fault import Pipeline, wait_for

ROBOT = "soak"
FLEET = "artrack"
FRAMES = int(os.environ.get("ARTRACK_SOAK_FRAMES", "100000"))
RATE_HZ = 12.5
WARMUP = min(2000, FRAMES // 10)
RSS_GROWTH_LIMIT_MB = 20.0
RELIABLE = {keys.SCAN: schema.Scan, keys.ODOM: schema.Odom, keys.MOVING: schema.Moving,
            keys.CLUSTERS: schema.Clusters, keys.VERIFIED: schema.Verified, keys.TRACKS: schema.Tracks}


class SeqWatch:
    """Per topic: messages heard, the first and last seq, and every gap (no message is stored)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.count = {t: 0 for t in RELIABLE}
        self.first: dict[tuple[str, str], int] = {}
        self.last: dict[tuple[str, str], int] = {}
        self.gaps: dict[tuple[str, str], list[tuple[int, int]]] = {t: [] for t in RELIABLE}
        self.track_scan_gaps: list[tuple[int, int]] = []
        self.last_track_scan = -1
        self.subs = []
        for topic in RELIABLE:
            self.subs.append(session.declare_subscriber(keys.key(FLEET, ROBOT, *topic),
                                                        lambda s, t=topic: self._on(t, s)))

    def _on(self, topic: tuple[str, str], sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        msg = schema.decode(raw, RELIABLE[topic])
        with self.lock:
            self.count[topic] += 1
            if topic not in self.first:
                self.first[topic] = msg.seq
            elif msg.seq != self.last[topic] + 1:
                self.gaps[topic].append((self.last[topic], msg.seq))
            self.last[topic] = msg.seq
            if topic == keys.TRACKS:
                k = msg.scan_seq  # type: ignore[attr-defined]
                if self.last_track_scan >= 0 and k != self.last_track_scan + 1:
                    self.track_scan_gaps.append((self.last_track_scan, k))
                self.last_track_scan = k

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def _rss_mb(pids: dict[str, int]) -> dict[str, float]:
    return {n: psutil.Process(p).memory_info().rss / 2**20 for n, p in pids.items()}


def _shm_mb(pid: int) -> float:
    """Resident size of the process's /dev/shm mappings: Zenoh's shared-memory segment (a fixed-size pool of
    16 MiB that the transport maps once, some 30 s into a run), not memory the service accumulates."""
    total_kb, in_shm = 0, False
    with open(f"/proc/{pid}/smaps") as f:
        for line in f:
            head = line.split()
            if head and "-" in head[0] and len(head) >= 5:  # a mapping header: range perms offset dev inode [path]
                in_shm = len(head) >= 6 and head[5].startswith("/dev/shm/")
            elif in_shm and head and head[0] == "Rss:":
                total_kb += int(head[1])
    return total_kb / 1024


def _private_mb(pids: dict[str, int]) -> dict[str, float]:
    """RSS without the shared-memory segment of the transport."""
    rss = _rss_mb(pids)
    return {n: rss[n] - _shm_mb(p) for n, p in pids.items()}


@pytest.mark.slow
@pytest.mark.timeout(0)
def test_soak(router: Router, zenoh_client: zenoh.Session, tmp_path: Path) -> None:
    link = tmp_path / "tty-s300"
    watch = SeqWatch(zenoh_client)
    pipe = Pipeline(router, ROBOT, tmp_path)
    pipe.start("driver", "driver", "--robot", ROBOT, "--serial", str(link), "--clock", "scan")
    sim = None
    report: dict[str, object] = {"frames_requested": FRAMES}
    try:
        time.sleep(3.0)  # the services declare their subscriptions after their liveliness tokens
        sim = pipe.start("sim", "sim", "paper", "--robot", ROBOT, "--pty-link", str(link), "--lockstep",
                         "--speed", "1000", "--duration", str(FRAMES / RATE_HZ), "--lockstep-timeout", "5")
        pids = {n: c.proc.pid for n, c in pipe.children.items() if n != "sim"}
        wait_for(lambda: watch.count[keys.TRACKS] >= WARMUP, 600, "the warm-up frames")
        t0, n0 = time.monotonic(), watch.count[keys.TRACKS]
        rss0, priv0 = _rss_mb(pids), _private_mb(pids)
        peak = dict(rss0)
        series: list[dict[str, float]] = []  # RSS of each service now and then, to see the shape of a growth
        next_sample = 0
        while sim.poll() is None:
            time.sleep(2.0)
            assert set(pipe.dead()) <= {"sim"}, f"died: {pipe.dead()}"
            now = _rss_mb(pids)
            for n, v in now.items():
                peak[n] = max(peak[n], v)
            if watch.count[keys.TRACKS] >= next_sample:
                series.append({"frames": watch.count[keys.TRACKS], **{n: round(v, 1) for n, v in now.items()},
                               **{f"{n}_shm": round(_shm_mb(p), 1) for n, p in pids.items()}})
                next_sample += max(1000, FRAMES // 20)
        wait_for(lambda: watch.count[keys.TRACKS] >= watch.count[keys.SCAN], 30, "the last tracks")
        elapsed = time.monotonic() - t0
        rss1, priv1 = _rss_mb(pids), _private_mb(pids)
        assert sim.returncode == 0
        assert pipe.dead() == ["sim"], f"died: {pipe.dead()}"
    finally:
        pipe.stop_all()
        watch.close()
    growth = {n: round(rss1[n] - rss0[n], 2) for n in rss0}
    private_growth = {n: round(priv1[n] - priv0[n], 2) for n in priv0}
    report.update(
        frames_tracked=watch.count[keys.TRACKS], frames_per_s=round((watch.count[keys.TRACKS] - n0) / elapsed, 1),
        counts={"/".join(t): c for t, c in watch.count.items()},
        gaps={"/".join(t): g[:10] for t, g in watch.gaps.items()}, track_scan_gaps=watch.track_scan_gaps[:10],
        rss_start_mb={n: round(v, 1) for n, v in rss0.items()}, rss_end_mb={n: round(v, 1) for n, v in rss1.items()},
        rss_peak_mb={n: round(v, 1) for n, v in peak.items()}, rss_growth_mb=growth, rss_series=series,
        private_growth_mb=private_growth,
        malloc_arena_max=os.environ.get("MALLOC_ARENA_MAX", ""),
    )
    print("soak:", json.dumps(report))
    if os.environ.get("ARTRACK_SOAK_REPORT"):
        Path(os.environ["ARTRACK_SOAK_REPORT"]).write_text(json.dumps(report, indent=1))
    frames = round(FRAMES)
    assert watch.count[keys.SCAN] >= frames - 1  # the simulated frames all reached the bus
    for topic in RELIABLE:
        assert watch.gaps[topic] == [], f"{topic}: frames lost {watch.gaps[topic][:5]}"
    assert watch.track_scan_gaps == []
    assert watch.count[keys.TRACKS] == watch.count[keys.SCAN] == watch.count[keys.MOVING] == \
        watch.count[keys.CLUSTERS]
    for n, g in private_growth.items():
        assert g < RSS_GROWTH_LIMIT_MB, f"{n} grew by {g} MB without shared memory: {private_growth} (RSS: {growth})"
