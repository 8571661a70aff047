"""`artrack record` then `artrack replay` through a real router: byte-identical payloads, MCAP layout."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import numpy as np
import zenoh
from mcap.reader import make_reader

from common import schema
from services.observe.record import peek
from tests.conftest import ROOT, Router, artrack_cmd


def synthetic_messages(robot: str, n: int, seed: int = 7) -> list[tuple[str, bytes]]:
    """Scans and tracks of a made-up robot, plus one payload that is not msgpack at all."""
    rng = np.random.default_rng(seed)
    out: list[tuple[str, bytes]] = []
    for k in range(n):
        ranges = rng.uniform(0.1, 9.0, 361).astype("<f4")
        scan = schema.Scan(robot=robot, seq=k, stamp=k / 12.5, ranges=ranges,
                           angle_min=-np.pi / 2, angle_increment=np.pi / 360, range_max=9.6, scan_number=k)
        t = 2
        tracks = schema.Tracks(robot=robot, seq=k, stamp=k / 12.5, scan_seq=k, pose=np.zeros(3),
                               ids=np.arange(t, dtype="<i4"), state=rng.normal(size=(t, 5)),
                               cov=np.tile(np.eye(5), (t, 1, 1)), mu=np.full((t, 2), 0.5),
                               category=np.array([0, 1], "<i4"), confirmed=np.array([True, False]))
        out.append((f"artrack/{robot}/driver/scan", schema.encode(scan)))
        out.append((f"artrack/{robot}/tracker/tracks", schema.encode(tracks)))
    out.append((f"artrack/{robot}/driver/junk", b"\xc1 not msgpack"))
    return out


def wait_recorder(session: zenoh.Session, timeout: float = 30.0) -> None:
    """Until the recorder's first stats: its loop runs (and its subscription is declared)."""
    seen: list[bytes] = []
    sub = session.declare_subscriber("artrack/rec/recorder/stats", lambda s: seen.append(b""))
    try:
        deadline = time.monotonic() + timeout
        while not seen and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.undeclare()
    if not seen:
        raise TimeoutError("the recorder published no stats")


def start_recorder(router: Router, out: Path, key: str) -> str:
    """``artrack record`` of ``key`` into ``out`` on the router; its name there."""
    router.start(name := f"record-{out.stem}", "record", "-o", str(out), "--key", key, "--robot", "rec")
    return name


def stop_recorder(router: Router, name: str) -> None:
    assert router.stop(name, timeout=15) == 0, router.tail(name)


def read_mcap(path: Path) -> list[tuple[str, str, str, int, int, bytes]]:
    with open(path, "rb") as f:
        return [(ch.topic, sc.name if sc else "", ch.message_encoding, m.log_time, m.publish_time, m.data)
                for sc, ch, m in make_reader(f).iter_messages(log_time_order=True)]


def test_peek_names_schema_and_stamp() -> None:
    (_, scan), (_, tracks) = synthetic_messages("r", 1)[:2]
    assert peek(scan) == ("artrack.scan", 0)
    assert peek(synthetic_messages("r", 2)[2][1]) == ("artrack.scan", 80_000_000)
    assert peek(tracks)[0] == "artrack.tracks"
    assert peek(b"\xc1 not msgpack") == ("artrack.unknown", None)


def test_record_then_replay_is_byte_identical(router: Router, zenoh_client: zenoh.Session,
                                              tmp_path: Path) -> None:
    robot = "testbot"
    sent = synthetic_messages(robot, 30)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"

    rec = start_recorder(router, first, f"artrack/{robot}/**")
    try:
        wait_recorder(zenoh_client)
        time.sleep(0.3)  # the router has propagated the recorder's subscription
        pubs = {k: zenoh_client.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in {k for k, _ in sent}}
        for k, payload in sent:
            pubs[k].put(payload)
            time.sleep(0.005)
        time.sleep(0.5)
    finally:
        stop_recorder(router, rec)

    recorded = read_mcap(first)
    assert [(t, d) for t, *_, d in recorded] == sent
    names = {t: n for t, n, *_ in recorded}
    assert names == {f"artrack/{robot}/driver/scan": "artrack.scan",
                     f"artrack/{robot}/tracker/tracks": "artrack.tracks",
                     f"artrack/{robot}/driver/junk": "artrack.unknown"}
    assert {enc for _, _, enc, *_ in recorded} == {"msgpack"}
    scan_publish = [pt for t, n, _, _, pt, _ in recorded if n == "artrack.scan"]
    assert scan_publish == [round(k / 12.5 * 1e9) for k in range(30)]
    log_times = [lt for _, _, _, lt, _, _ in recorded]
    assert log_times == sorted(log_times) and log_times[0] > 1.6e18  # receive time, ns since the epoch

    rec2 = start_recorder(router, second, f"artrack/{robot}/**")
    try:
        wait_recorder(zenoh_client)
        replay = subprocess.run(artrack_cmd("replay", str(first), "--speed", "4", "--wait-subscribers", "10"),
                                cwd=ROOT, env=router.env(), capture_output=True, timeout=60)
        assert replay.returncode == 0, replay.stderr.decode()
        time.sleep(0.5)
    finally:
        stop_recorder(router, rec2)
    replayed = read_mcap(second)
    assert [(t, d) for t, *_, d in replayed] == sent
    def stamps(rows: list[tuple[str, str, str, int, int, bytes]]) -> list[int]:
        return [pt for _, name, _, _, pt, _ in rows if name != "artrack.unknown"]

    assert stamps(replayed) == stamps(recorded)


def test_recorder_file_is_valid_after_sigterm_with_no_messages(router: Router, zenoh_client: zenoh.Session,
                                                               tmp_path: Path) -> None:
    out = tmp_path / "empty.mcap"
    rec = start_recorder(router, out, "artrack/nobody/**")
    try:
        wait_recorder(zenoh_client)
    finally:
        stop_recorder(router, rec)
    assert out.exists() and not (tmp_path / "empty.mcap.part").exists()
    assert read_mcap(out) == []
