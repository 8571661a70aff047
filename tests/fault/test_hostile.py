"""Hostile input (issue 22): one message must not take a service down, no robot may speak for another, and
no file or flag may cost unbounded memory or a traceback.

Each test here failed before the change it holds (the issue's breaks, one by one). Memory is the peak RSS
of this test process while the call runs: ``/proc/self/clear_refs`` resets the kernel's high-water mark
(VmHWM) and the peak is read back after the call, less the RSS before it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import io
import json
import math
import os
import re
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from common import keys, schema
from common.config import Params
from common.runtime import Inbox, Service
from common.zconfig import ZenohSettings
from services.background.pipeline import BackgroundStage
from services.classifier.model import (
    FleetModelRefused,
    ModelFileError,
    ModelStore,
    decode_model_file,
    encode_model_file,
)
from services.classifier.pipeline import ClassifierStage
from services.driver.recordings import RecordingError, read_recording
from services.sim.scenario import ScenarioError, load_scenario
from services.tracker.pipeline import TrackerStage
from tests.conftest import ROOT, Router, artrack_cmd, stop_process
from tests.fault import wait_for
from tests.test_classifier_model import arc_scan, verified

LIMITS = Params().limits


# --------------------------------------------------------------------------- helpers


def _status_mb(field: str) -> float:
    m = re.search(rf"{field}:\s+(\d+) kB", Path("/proc/self/status").read_text())
    assert m is not None
    return int(m.group(1)) / 1024


@contextlib.contextmanager
def peak_rss() -> Iterator[dict[str, float]]:
    """``box["mb"]``: the peak resident memory of this process during the block, less its RSS at the start."""
    Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
    box = {"start": _status_mb("VmRSS")}
    yield box
    box["mb"] = _status_mb("VmHWM") - box["start"]


def make_model(origin: str, version: int, c: int, seed: int = 0, origins: list[str] | None = None,
               votes: float | None = None) -> schema.Model:
    rng = np.random.default_rng(seed)
    x = rng.random((c, 14))
    return schema.Model(robot=origin, seq=version, stamp=0.0, origin=origin, version=version,
                        weights=np.concatenate([x, 1 - x], axis=1).reshape(c, 28),
                        votes=np.full(c, 5.0) if votes is None else np.full(c, votes),
                        origins=origins if origins is not None else [origin] * c, iteration=3)


def clusters_msg(seq: int, q: int, spacing: float = 1.0) -> schema.Clusters:
    """``q`` one-point clusters ``spacing`` apart along x."""
    cog = np.stack([np.arange(q) * spacing, np.ones(q)], axis=1)
    return schema.Clusters(robot="r", seq=seq, stamp=seq * 0.08, scan_seq=seq, pose=np.zeros(3), points=cog.copy(),
                           offsets=np.arange(q + 1, dtype=np.int32), cog=cog, features=np.zeros((q, 14)),
                           category=np.full(q, -1, np.int32), dominant=np.zeros(q, bool),
                           beam_span=np.stack([np.arange(q), np.arange(q)], axis=1).astype(np.int32),
                           votes=np.zeros(0))


def moving_msg(seq: int, n: int, m: int) -> schema.Moving:
    """A scan of ``n`` beams over 360° whose ranges ripple (a local minimum every 4 beams, one object), and
    ``m`` moving points 2 m apart from one to the next (each its own cluster): the classifier's worst case."""
    inc = 2 * np.pi / n
    ranges = np.resize(np.array([1.0, 1.2, 1.4, 1.2], np.float32), n)
    beams = np.arange(m, dtype=np.int32)
    pts = np.stack([1.0 + 2.0 * (beams % 2), beams * 1e-3], axis=1)
    return schema.Moving(robot="r", seq=seq, stamp=seq * 0.08, scan_seq=seq, ranges=ranges, angle_min=-np.pi,
                         angle_increment=inc, moving=np.arange(n) < m, points=pts, beams=beams, pose=np.zeros(3))


def scan_msg(seq: int, n: int) -> schema.Scan:
    ranges = (1.0 + 4.0 * (np.arange(n) % 2) + 0.01 * seq).astype(np.float32)
    return schema.Scan(robot="r", seq=seq, stamp=seq * 0.08, ranges=ranges, angle_min=-np.pi,
                       angle_increment=2 * np.pi / n, range_max=30.0)


def wire(msg: schema.Message) -> schema.Message:
    """Through the wire with the default limits, as a service receives it."""
    return schema.decode(schema.encode(msg), type(msg), LIMITS)


# --------------------------------------------------------------------------- one message, one stage


def test_tracker_30000_clusters_refused_before_any_work() -> None:
    """The issue's 30,000-cluster message (4.6 MB; 20 GB through the all-pairs initiation matrix) is refused
    by the decoder and by the stage's entry, in bounded memory."""
    msg = clusters_msg(0, 30_000)
    payload = schema.encode(msg)  # 4.6 MiB: over the byte bound already
    smaller = schema.encode(clusters_msg(0, 5_000))  # under the byte bound, over the cluster bound
    stage = TrackerStage()
    with peak_rss() as mem:
        with pytest.raises(schema.LimitError, match="limits.max_message_bytes"):
            schema.decode(payload, schema.Clusters, LIMITS)
        with pytest.raises(schema.LimitError, match="limits.max_clusters"):
            schema.decode(smaller, schema.Clusters, LIMITS)
        with pytest.raises(schema.LimitError, match="limits.max_points|limits.max_clusters"):
            stage.on_clusters(msg)
    assert mem["mb"] < 20, mem
    assert stage.tracks.count == 0


def test_tracker_at_the_cluster_bound_stays_bounded() -> None:
    """At the bound (1,000 clusters a frame, far apart: each one starts a track until max_tracks), three
    frames cost tens of MB, not the gigabytes of an all-pairs matrix; the track table stays capped."""
    stage = TrackerStage()
    with peak_rss() as mem:
        for k in range(3):
            tracks, _ = stage.on_clusters(wire(clusters_msg(k, LIMITS.max_clusters)))  # type: ignore[arg-type]
    assert mem["mb"] < 150, mem
    assert tracks.ids.size == Params().tracker.management.max_tracks
    assert stage.stats["initiation_refused"] > 0


def test_classifier_50000_points_over_100000_beams_refused() -> None:
    """The issue's Verified for scan 10 then one Moving for scan 20 with 50,000 points over 100,000 beams
    (1.4 MB; 6.3 GiB in the local-minima filter): refused at decode and at the stage, nothing learned."""
    stage = ClassifierStage(robot="r")
    stage.on_verified(schema.Verified(robot="r", seq=0, stamp=0.0, scan_seq=10, clusters=np.zeros(0, np.int32),
                                      track_ids=np.zeros(0, np.int32), occluded=np.zeros((0, 2), np.int32)))
    msg = moving_msg(20, 100_000, 50_000)
    with peak_rss() as mem:
        with pytest.raises(schema.LimitError, match="limits.max_beams"):
            schema.decode(schema.encode(msg), schema.Moving, LIMITS)
        with pytest.raises(schema.LimitError, match="limits.max_beams"):
            stage.on_moving(msg)
    assert mem["mb"] < 30, mem
    assert stage.model_version == 0


def test_classifier_at_the_bound_stays_bounded_and_fits_the_tracker() -> None:
    """At the bound (10,000 beams, 10,000 moving points, every point its own cluster, a minimum every four
    beams): the (points × minima) and (clusters × categories) matrices are built in blocks, and what is
    published fits the tracker's bound (the first max_clusters clusters, the rest counted)."""
    stage = ClassifierStage(robot="r")
    with peak_rss() as mem:
        out = stage.on_moving(wire(moving_msg(0, LIMITS.max_beams, LIMITS.max_points)))  # type: ignore[arg-type]
    assert mem["mb"] < 200, mem
    assert out.cog.shape[0] == LIMITS.max_clusters
    assert stage.clusters_over_limit > 0
    schema.decode(schema.encode(out), schema.Clusters, LIMITS)  # the next service takes it


def _beams_moved(msg: schema.Moving, by: int) -> schema.Moving:
    m = wire(msg)
    m.beams = m.beams + by  # type: ignore[attr-defined]
    return m  # type: ignore[return-value]


def test_classifier_moving_with_beams_outside_its_scan_is_refused_before_any_state() -> None:
    """A Moving whose beam indices lie outside its 361-beam scan (+10,000; −1, which numpy would have read
    as the last beam): refused with a SchemaError at the entry, before the scan ordering and the forgetting
    tick (before: IndexError after both, the votes one tick lower than a run that lost the frame, and the
    same scan sent again intact dropped as a duplicate). The intact scan sent after it gives the clusters of
    a run that never saw the bad one, and so do the scans after it."""
    ref, hit = ClassifierStage(robot="r"), ClassifierStage(robot="r")
    for k in range(45):
        good = arc_scan(k, (2.0, 0.3 + 0.01 * k))
        if k == 40:
            iteration, stats, history = hit.voting.iteration, dict(hit.order.stats), list(hit._history)
            for by in (10_000, -int(good.beams.max()) - 1):
                with pytest.raises(schema.SchemaError, match="beam outside the scan's 361"):
                    hit.on_moving(_beams_moved(good, by))
            assert (hit.voting.iteration, hit.order.stats, list(hit._history)) == (iteration, stats, history)
        a, b = ref.on_moving(good), hit.on_moving(wire(good))  # type: ignore[arg-type]
        assert a is not None and b is not None and b.scan_seq == k
        for f in ("category", "dominant", "evidence", "votes", "features"):
            assert np.asarray(getattr(a, f)).tobytes() == np.asarray(getattr(b, f)).tobytes(), (k, f)
        for st in (ref, hit):
            st.on_verified(verified(k, [0], [1]))
    assert hit.voting.iteration == ref.voting.iteration == 45
    assert hit.order.stats == {"dropped_duplicate": 0, "dropped_late": 0, "sequence_restarts": 0}


def test_running_classifier_counts_a_moving_with_beams_outside_its_scan_as_invalid(
        router: Router, zenoh_client: zenoh.Session, tmp_path: Path) -> None:
    """Through a real classifier: the Moving of scan 3 with its beams 10,000 off is dropped at decode,
    counted ``invalid`` (not ``errors``) and logged with the reason; the intact scan 3 sent after it gives
    its clusters (before: an IndexError counted in ``errors``, then the intact scan dropped as a
    duplicate)."""
    router.start("classifier-r5", "classifier", "--robot", "r5", "--model-file", str(tmp_path / "m.msgpack"),
                 "--fleet-query-s", "0.5")  # JSON log lines: the reason is a field
    stats: list[schema.Stats] = []
    clusters: list[int] = []
    subs = [zenoh_client.declare_subscriber("artrack/r5/classifier/stats", lambda s: stats.append(
                schema.decode(s.payload.to_bytes(), schema.Stats))),
            zenoh_client.declare_subscriber("artrack/r5/classifier/clusters", lambda s: clusters.append(
                schema.decode(s.payload.to_bytes(), schema.Clusters).scan_seq))]
    try:
        wait_for(lambda: bool(stats), 30, "the classifier's stats")
        pub = zenoh_client.declare_publisher("artrack/r5/background/moving")
        wait_for(lambda: pub.matching_status.matching, 10, "the classifier's subscriber")
        for k in range(3):
            pub.put(schema.encode(arc_scan(k, (2.0, 0.3))))
        pub.put(schema.encode(_beams_moved(arc_scan(3, (2.0, 0.3)), 10_000)))
        pub.put(schema.encode(arc_scan(3, (2.0, 0.3))))
        wait_for(lambda: clusters == [0, 1, 2, 3], 10, "the clusters of scans 0-3")
        wait_for(lambda: stats[-1].invalid == 1 and stats[-1].frames_in == 4, 10, "the bad Moving counted invalid")
        assert stats[-1].extra["errors"] == 0 and stats[-1].extra["dropped_duplicate"] == 0
    finally:
        for sub in subs:
            sub.undeclare()
        router.stop("classifier-r5")
    dropped = [json.loads(x) for x in router.log("classifier-r5").read_text().splitlines()
               if "invalid message dropped" in x]
    assert len(dropped) == 1 and "beam outside the scan's 361 (first 10" in json.dumps(dropped[0]), dropped


def test_background_4_million_beams_refused_and_the_bound_fits_the_next_service() -> None:
    """A 4-million-beam scan (15 MB: 6 s and 500 MB before) is refused; a scan at the bound gives a Moving
    that the classifier's decoder takes (before, the Moving of a large scan was over the next limit and the
    frame was lost without a word)."""
    stage = BackgroundStage()
    big = scan_msg(0, 4_000_000)
    with peak_rss() as mem:
        with pytest.raises(schema.LimitError):  # bytes or beams, whichever the decoder meets first
            schema.decode(schema.encode(big), schema.Scan, LIMITS)
        with pytest.raises(schema.LimitError, match="limits.max_beams"):
            stage.on_scan(big)
    assert mem["mb"] < 60, mem
    for k in range(2):
        moving = stage.on_scan(wire(scan_msg(k, LIMITS.max_beams)))  # type: ignore[arg-type]
        schema.decode(schema.encode(moving), schema.Moving, LIMITS)


def test_background_keeps_odometry_for_queued_scans() -> None:
    """While scans queue up behind odometry (the issue's 200 scans/s burst: 5094 of 5123 scans on ICP
    alone), the odometry they need is still buffered: 150 Odoms (12 s, more than buffer_s) arrive before
    the first of their scans, and every scan pairs with its own."""
    from services.eval.sources import scenario_source

    frames = scenario_source("paper", robot="r", max_frames=150).frames
    stage = BackgroundStage()
    for f in frames:
        assert f.odom, "every paper frame carries its odometry"
        for o in f.odom:
            stage.on_odom(o)
    for f in frames:
        stage.on_scan(f.scan)
    assert stage.odom_sources["odom"] == len(frames), dict(stage.odom_sources)


def test_running_background_pairs_odometry_in_a_burst(router: Router, tmp_path: Path) -> None:
    """The issue's burst at service level: a real background process gets the odometry of 150 frames and
    then their 150 scans as fast as they can be put; every scan runs on its own odometry (stats
    ``odom_source``), none on ICP alone, and nothing is dropped."""
    from services.eval.sources import scenario_source
    from tests.fault import Collector

    frames = scenario_source("paper", robot="burst", max_frames=150).frames
    router.start("background", "background", "--robot", "burst")
    session = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{router.port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}})))
    bus = Collector(session, "artrack/burst/**", {"stats": schema.Stats, "moving": schema.Moving})
    try:
        block = {"congestion_control": zenoh.CongestionControl.BLOCK, "reliability": zenoh.Reliability.RELIABLE}
        scan_pub = session.declare_publisher(keys.key("artrack", "burst", *keys.SCAN), **block)
        odom_pub = session.declare_publisher(keys.key("artrack", "burst", *keys.ODOM), **block)
        # its stats come from the dispatch loop, after its subscriptions (the collector's own ** subscriber
        # would make the publishers "match" at once)
        bus.wait(lambda: bus.last_stats("background") is not None, 30, "the background's first stats")
        for f in frames:
            for o in f.odom:
                odom_pub.put(schema.encode(o))
        # the odometry is 12 s of stamps ahead of every scan (more than buffer_s); Zenoh calls each
        # subscriber from its own thread, so the scans are held back until the odometry is surely in
        time.sleep(1.0)
        for f in frames:
            scan_pub.put(schema.encode(f.scan))
        bus.wait(lambda: len(bus.of("background/moving")) == len(frames), 60, "the Moving of every scan")

        def sources() -> dict[str, int]:
            st = bus.last_stats("background")
            return st.extra.get("odom_source", {}) if st is not None else {}  # type: ignore[return-value]

        bus.wait(lambda: sum(sources().values()) == len(frames), 10, "the stats of every scan")
        last = bus.last_stats("background")
        assert sources() == {"odom": len(frames), "interpolated": 0, "extrapolated": 0, "icp_only": 0}
        assert last is not None and last.dropped == 0 and last.extra["odometry_dropped"] == 0
    finally:
        bus.close()
        session.close()


def test_background_odometry_buffer_is_bounded() -> None:
    params = Params().with_overrides({"limits.max_odometry": 50})
    stage = BackgroundStage(params)
    for k in range(500):
        stage.on_odom(schema.Odom(robot="r", seq=k, stamp=k * 0.01, x=0.0, y=0.0, theta=0.0))
    assert len(stage.odometry._stamps) == 50 and stage.odometry.dropped == 450


# --------------------------------------------------------------------------- the fleet


def _stage_with_r2(robot: str = "r3") -> ClassifierStage:
    stage = ClassifierStage(robot=robot)
    assert stage.on_fleet_model(make_model("r2", 5, 4, seed=1), sender="r2")
    return stage


def test_spoofed_origin_is_refused_and_the_victims_view_unchanged() -> None:
    """r1, on its own key, publishes a model whose origin is r2 with version 2^63−1: refused; r2's
    categories stay in the view, and r2's later genuine model is still taken."""
    stage = _stage_with_r2()
    before = stage.view().digest()
    forged = make_model("r2", 2**63 - 1, 4, seed=9)
    with pytest.raises(FleetModelRefused, match="origin 'r2' is not 'r1'"):
        stage.on_fleet_model(forged, sender="r1")
    sneaky = make_model("r1", 3, 2, seed=7, origins=["r1", "r2"])  # r1's model carrying a category "of r2"
    with pytest.raises(FleetModelRefused, match="categories of 'r2'"):
        stage.on_fleet_model(sneaky, sender="r1")
    assert stage.view().digest() == before
    assert stage.on_fleet_model(make_model("r2", 6, 4, seed=2), sender="r2")  # genuine: taken
    assert stage.fleet.latest["r2"].version == 6


def test_fleet_model_bounds() -> None:
    """The category cap holds for fleet models (70,000 categories: refused by the decoder; 11: by the cap),
    votes are within [b_min, b_max] (1e308 refused), versions within limits.max_model_version, epochs within
    [0, limits.max_model_epoch]."""
    stage = _stage_with_r2()
    before = stage.view().digest()
    huge = make_model("r1", 1, 70_000)  # 16 MB: over the byte bound; 2,000 categories: under it
    with pytest.raises(schema.LimitError, match="limits.max_message_bytes"):
        schema.decode(schema.encode(huge), schema.Model, LIMITS)
    with pytest.raises(schema.LimitError, match="limits.max_categories"):
        schema.decode(schema.encode(make_model("r1", 1, 2_000)), schema.Model, LIMITS)
    for bad, why in ((make_model("r1", 1, 11), "over the cap of 10"),
                     (make_model("r1", 1, 3, votes=1e308), "votes outside"),
                     (make_model("r1", 2**62, 3), "version"),
                     (dataclasses.replace(make_model("r1", 1, 3), epoch=2**62 + 1), "epoch"),
                     (dataclasses.replace(make_model("r1", 1, 3), epoch=-1), "epoch")):
        with pytest.raises(FleetModelRefused, match=why):
            stage.on_fleet_model(bad, sender="r1")
    assert stage.view().digest() == before


def test_fleet_follows_at_most_max_fleet_robots() -> None:
    params = Params().with_overrides({"limits.max_fleet_robots": 3})
    stage = ClassifierStage(params, robot="own")
    for k in range(3):
        stage.on_fleet_model(make_model(f"r{k}", 1, 2, seed=k), sender=f"r{k}")
    with pytest.raises(FleetModelRefused, match="max_fleet_robots"):
        stage.on_fleet_model(make_model("r9", 1, 2), sender="r9")
    assert sorted(stage.fleet.latest) == ["r0", "r1", "r2"]


def _classifier(router: Router, robot: str, model_file: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(artrack_cmd("classifier", "--robot", robot, "--model-file", str(model_file),
                                        "--fleet-query-s", "0.5"),
                            cwd=ROOT, env=router.env(ARTRACK_LOG_FORMAT="text"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def test_running_classifier_refuses_and_counts_a_spoofed_model(router: Router, tmp_path: Path) -> None:
    """A real classifier (robot r3) on a real router: r2's genuine model is merged; r1's forgery of r2 on
    r1's own key is counted in stats ``fleet_refused`` and the view (digest, categories per origin) is as
    before; a model of 2,000 categories is counted ``invalid`` (over limits.max_categories)."""
    proc = _classifier(router, "r3", tmp_path / "model.msgpack")
    session = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{router.port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}})))
    stats: list[schema.Stats] = []
    sub = session.declare_subscriber("artrack/r3/classifier/stats",
                                     lambda s: stats.append(schema.decode(s.payload.to_bytes(), schema.Stats)))
    try:
        wait_for(lambda: bool(stats), 30, "the classifier's stats")
        # blocking, as the classifier's own model publisher: the huge model is fragmented, and a put that may
        # be dropped under congestion (Zenoh's default for data) would be lost in a full transmission queue
        block = zenoh.CongestionControl.BLOCK
        r1 = session.declare_publisher("artrack/r1/classifier/model", congestion_control=block)
        r2 = session.declare_publisher("artrack/r2/classifier/model", congestion_control=block)
        wait_for(lambda: r2.matching_status.matching and r1.matching_status.matching, 10, "the fleet subscriber")
        r2.put(schema.encode(make_model("r2", 5, 4, seed=1)))
        wait_for(lambda: stats[-1].extra.get("view_origins") == {"r2": 4}, 10, "r2's model in the view")
        digest = stats[-1].extra["view_digest"]
        r1.put(schema.encode(make_model("r2", 2**63 - 1, 4, seed=9)))
        r1.put(schema.encode(make_model("r1", 1, 2_000)))
        wait_for(lambda: stats[-1].extra.get("fleet_refused") == 1 and stats[-1].invalid == 1, 10,
                 "the forgery refused and the huge model counted")
        last = stats[-1]
        assert last.extra["view_origins"] == {"r2": 4} and last.extra["view_digest"] == digest
        assert last.extra["over_limit"] == 1 and last.extra["errors"] == 0
        assert proc.poll() is None
    finally:
        sub.undeclare()
        session.close()
        stop_process(proc)


# --------------------------------------------------------------------------- model files


def test_model_file_of_another_robot_is_set_aside(tmp_path: Path) -> None:
    """A restored file whose model is r2's is not adopted by r1: set aside as a rejected file is."""
    path = tmp_path / "model.msgpack"
    ModelStore(path, "r2").save(make_model("r2", 3, 2))
    with pytest.raises(ModelFileError, match="written by robot 'r2', not 'r1'"):
        ModelStore(path, "r1").load()
    assert not path.exists() and len(list(tmp_path.glob("model.msgpack.rejected-*"))) == 1
    path.write_bytes(schema.encode(make_model("r2", 3, 2)))  # the older form, origin r2
    with pytest.raises(ModelFileError, match="not 'r1'"):
        ModelStore(path, "r1").load()
    stage = ClassifierStage(robot="r1")
    with pytest.raises(ValueError, match="origin 'r2' is not 'r1'"):
        stage.load_model(make_model("r2", 3, 2))


def test_model_file_bit_flip_is_caught_by_the_checksum(tmp_path: Path) -> None:
    """A bit flip that keeps a weight inside [0, 1] (restored without complaint before) fails the checksum."""
    path = tmp_path / "model.msgpack"
    store = ModelStore(path, "r1")
    store.save(make_model("r1", 3, 2))
    data = bytearray(path.read_bytes())
    w = np.ascontiguousarray(make_model("r1", 3, 2).weights, "<f8").tobytes()
    at = bytes(data).index(w[:8])  # the first weight's bytes; flip a low mantissa bit (still in [0, 1])
    data[at] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="checksum"):
        store.load()
    assert len(list(tmp_path.glob("model.msgpack.rejected-*"))) == 1


def test_model_file_with_an_unusable_version_is_refused(tmp_path: Path) -> None:
    """Version 2^64−1 loaded before, and then every save failed ("Integer value out of range")."""
    obj = msgpack.unpackb(schema.encode(make_model("r1", 1, 2)), raw=False)
    obj["version"] = 2**64 - 1
    path = tmp_path / "model.msgpack"
    path.write_bytes(msgpack.packb(obj, use_bin_type=True))
    with pytest.raises(ModelFileError, match="64-bit"):
        ModelStore(path, "r1").load()
    ModelStore(path, "r1").save(make_model("r1", 2**53 - 1, 2))  # the highest accepted still saves
    with pytest.raises(ModelFileError, match="version"):
        ModelStore(path, "r1").save(make_model("r1", 2**53, 2))


def test_model_file_older_form_is_read_and_rewritten(tmp_path: Path) -> None:
    path = tmp_path / "model.msgpack"
    m = make_model("r1", 4, 3)
    path.write_bytes(schema.encode(m))
    store = ModelStore(path, "r1")
    got = store.load()
    assert got is not None and schema.messages_equal(got, m) and store.legacy
    store.save(got)
    assert decode_model_file(path.read_bytes(), "r1")[1] is False
    assert encode_model_file(m, "r1") == path.read_bytes()


# --------------------------------------------------------------------------- files


def _bomb_npz(path: Path, zeros_mb: int) -> None:
    """A small npz whose ``ranges`` inflates to ``zeros_mb`` MB of zeros."""
    n = zeros_mb * 2**20 // (8 * 1000)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (n, 1000)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("ranges.npy", "w", force_zip64=True) as f:
            f.write(header.getvalue())
            block = bytes(2**20)
            for _ in range(zeros_mb):
                f.write(block)
        for k, v in (("angle_min", -1.0), ("angle_increment", 0.01)):
            buf = io.BytesIO()
            np.save(buf, np.array(v))
            z.writestr(f"{k}.npy", buf.getvalue())


def test_npz_zip_bomb_refused_in_bounded_memory(tmp_path: Path) -> None:
    """The issue's 778 KB zip bomb took 4.2 GB even with --max-frames 5: the zip directory's sizes are checked
    before anything is inflated (here 96 MB of zeros in a 100 KB file against a 64 MiB bound)."""
    path = tmp_path / "bomb.npz"
    _bomb_npz(path, 96)
    assert path.stat().st_size < 200_000
    limits = Params().with_overrides({"limits.max_decompressed_bytes": 64 * 2**20}).limits
    with peak_rss() as mem, pytest.raises(RecordingError, match="limits.max_decompressed_bytes"):
        read_recording(path, limits)
    assert mem["mb"] < 10, mem
    few_frames = Params().with_overrides({"limits.max_frames": 100}).limits  # the header alone says too many
    with peak_rss() as mem, pytest.raises(RecordingError, match="limits.max_frames"):
        read_recording(path, few_frames)
    assert mem["mb"] < 10, mem


def test_carmen_gzip_with_one_huge_line_refused_in_bounded_memory(tmp_path: Path) -> None:
    """A small gzip CARMEN log holding one 64 MB line (the issue's: 3.2 GB from 1 MB) stops at
    limits.max_line_bytes; the whole text at limits.max_decompressed_bytes."""
    path = tmp_path / "huge.clf.gz"
    with gzip.open(path, "wb", compresslevel=1) as f:
        f.write(b"FLASER 2 ")
        chunk = b"1.0 " * (2**18)
        for _ in range(64):
            f.write(chunk)
        f.write(b"\n")
    with peak_rss() as mem, pytest.raises(RecordingError, match=r"huge.clf.gz:1: .*limits.max_line_bytes"):
        read_recording(path)
    assert mem["mb"] < 20, mem
    many = tmp_path / "many.clf.gz"
    with gzip.open(many, "wb", compresslevel=1) as f:
        f.write(b"# a comment line of the log\n" * 200_000)
    small = Params().with_overrides({"limits.max_decompressed_bytes": 2**20}).limits
    with pytest.raises(RecordingError, match="limits.max_decompressed_bytes"):
        read_recording(many, small)


def test_npz_label_arrays_must_agree(tmp_path: Path) -> None:
    base = {"ranges": np.ones((3, 4)), "angle_min": np.array(-1.0), "angle_increment": np.array(0.5)}
    cases = {"gt_disagree": dict(gt_scan_index=np.arange(3), gt_id=np.arange(2), gt_xy=np.zeros((3, 2))),
             "unique_vector": dict(gt_unique_people=np.array([1, 2])),
             "legs_shape": dict(legs_scan_index=np.arange(2), legs_xy=np.zeros((2, 3)))}
    for name, extra in cases.items():
        p = tmp_path / f"{name}.npz"
        np.savez(p, **base, **extra)  # type: ignore[arg-type]
        with pytest.raises(RecordingError, match=str(p)):
            read_recording(p)


def _walls_toml(n: int) -> str:
    return "[world]\nwalls = [" + ", ".join(f"[{k}.0, 0.0, {k}.0, 1.0]" for k in range(n)) + "]\n"


def test_scenario_size_bounds(tmp_path: Path) -> None:
    """200,000 walls (4.6 GB before), 1,000,000 targets and duration_s = 1e6 (eval grew 26 MB/s) are refused,
    each with the key of its bound, before the world or the frames are built (the first two by the file's
    size before it is parsed; 20,000 walls in a file under that bound by their count)."""
    walls = tmp_path / "walls.toml"
    walls.write_text(_walls_toml(200_000))
    with peak_rss() as mem, pytest.raises(ScenarioError, match="limits.max_scenario_bytes"):
        load_scenario(walls)
    assert mem["mb"] < 20, mem
    walls.write_text(_walls_toml(20_000))
    with peak_rss() as mem, pytest.raises(ScenarioError, match="limits.max_scenario_walls"):
        load_scenario(walls)
    assert mem["mb"] < 200, mem
    targets = tmp_path / "targets.toml"
    targets.write_text('[[targets]]\nkind = "disc"\nwaypoints = [[1.0, 1.0]]\n' * 1_000_000)
    with peak_rss() as mem, pytest.raises(ScenarioError, match="limits.max_scenario_bytes"):
        load_scenario(targets)
    assert mem["mb"] < 20, mem
    few = Params().with_overrides({"limits.max_targets": 3}).limits
    with pytest.raises(ScenarioError, match="limits.max_targets"):
        load_scenario('[[targets]]\nkind = "disc"\nwaypoints = [[1.0, 1.0]]\n' * 4, few)
    with pytest.raises(ScenarioError, match="1e\\+06 s, over the bound limits.max_duration_s = 3600"):
        load_scenario("duration_s = 1e6\n")


# --------------------------------------------------------------------------- the service runtime


def test_inbox_drops_the_oldest_of_the_flooded_key_only() -> None:
    """A flood of scans drops the oldest scans (counted), never another key's messages (odometry), and
    the rest come out in arrival order."""
    box = Inbox(max_messages=100, max_bytes=10**9)
    order = []
    for k in range(1000):
        box.put("scan", order.append, ("scan", k), 10)
        if k % 10 == 0:
            box.put("odom", order.append, ("odom", k), 10)
    assert box.dropped_by() == {"scan": 900}
    assert box.backlog() == {"scan": 100, "odom": 100}
    while (item := box.get(0.0)) is not None:
        item[0](item[1])
    assert [k for t, k in order if t == "odom"] == list(range(0, 1000, 10))
    assert [k for t, k in order if t == "scan"] == list(range(900, 1000))
    box = Inbox(max_messages=10**6, max_bytes=1000)
    for k in range(20):
        box.put("big", lambda _: None, k, 300)
    assert box.backlog() == {"big": 3} and box.dropped_by() == {"big": 17}


@pytest.fixture()
def service(router: Router) -> Iterator[Service]:
    params = Params().with_overrides({"limits.alive_stall_s": 0.5})
    settings = ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{router.port}"])
    with Service("hostile", robot="hostile", settings=settings, params=params) as svc:
        yield svc


def test_deferred_and_periodic_work_run_under_the_guard(service: Service) -> None:
    """Work deferred with call_soon (the classifier's feedback drain) and periodic work that raises is
    counted and logged; the service goes on (before, call_soon work escaped and ended the process)."""
    done: list[int] = []

    def boom() -> None:
        raise MemoryError("as the local-minima filter did")

    service.call_soon(boom)
    service.every(0.01, lambda: 1 / 0)
    service.call_soon(lambda: done.append(1))
    service.run(until=lambda: bool(done) and service.counters.errors >= 2)
    assert done == [1] and service.counters.errors >= 2


def test_liveliness_token_withdrawn_while_wedged(service: Service, router: Router) -> None:
    """A dispatch thread stuck in one piece of work longer than limits.alive_stall_s withdraws the token,
    and declares it again when the work returns."""
    watcher = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{router.port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}})))
    events: list[str] = []
    sub = watcher.liveliness().declare_subscriber(keys.alive_key("artrack", "hostile", "hostile"),
                                                  lambda s: events.append(str(s.kind)), history=True)
    try:
        released = []
        service.call_soon(lambda: time.sleep(2.5))
        service.call_soon(lambda: released.append(1))
        service.run(until=lambda: bool(released) and len(events) >= 3)
        wait_for(lambda: len(events) >= 3, 5, "the token to come back")
        assert ["PUT" in e for e in events[:3]] == [True, False, True], events
        assert service.counters.extra["stalls"] == 1
    finally:
        sub.undeclare()
        watcher.close()


# --------------------------------------------------------------------------- the command line


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, list[str]]:
    from services.cli import main

    rc = main(list(argv))
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return rc, err


def _one_line(rc: int, err: list[str], *needles: str) -> None:
    assert rc == 2, (rc, err)
    assert len(err) == 1 and "Traceback" not in err[0], err
    for n in needles:
        assert n in err[0], (n, err)


@pytest.fixture()
def mcaps(tmp_path: Path) -> dict[str, Path]:
    out = {"garbage": tmp_path / "garbage.mcap", "empty": tmp_path / "empty.mcap",
           "truncated": tmp_path / "truncated.mcap", "folder": tmp_path / "folder.mcap"}
    out["garbage"].write_bytes(os.urandom(5000))
    out["empty"].write_bytes(b"")
    from services.observe.record import McapRecorder

    buf = io.BytesIO()
    rec = McapRecorder(buf)
    rec.write("artrack/r/driver/scan", schema.encode(scan_msg(0, 361)), 1)
    rec.finish()
    out["truncated"].write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    out["folder"].mkdir()
    return out


def test_eval_and_replay_on_bad_mcap_files_say_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                                        mcaps: dict[str, Path]) -> None:
    for name, path in mcaps.items():
        rc, err = _cli(capsys, "eval", str(path), "--out", str(tmp_path / f"out-{name}"), "--no-figures")
        _one_line(rc, err, str(path))
    for path in mcaps.values():
        rc, err = _cli(capsys, "replay", str(path), "--connect", "tcp/127.0.0.1:1")
        _one_line(rc, err, str(path))


def test_eval_bad_npz_and_out_onto_a_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    np.savez(bad, ranges=np.ones((3, 4)), angle_min=np.array(-1.0), angle_increment=np.array(0.5),
             gt_unique_people=np.array([1, 2]))
    rc, err = _cli(capsys, "eval", str(bad), "--out", str(tmp_path / "o"), "--no-figures")
    _one_line(rc, err, str(bad), "gt_unique_people")
    target = tmp_path / "a-file"
    target.write_text("keep me")
    rc, err = _cli(capsys, "eval", "paper", "--out", str(target), "--max-frames", "3", "--no-figures")
    _one_line(rc, err, str(target), "not a folder")
    assert target.read_text() == "keep me"
    rc, err = _cli(capsys, "eval", "static", "--out", str(tmp_path / "ok"), "--max-frames", "3", "--no-figures")
    assert rc == 0 and not list((tmp_path / "ok").glob("*.part"))


def test_bad_flags_say_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    bad_conf = tmp_path / "bad.json5"
    bad_conf.write_text("{ not json5")
    cases = [
        (("classifier", "--zenoh-config", str(bad_conf)), (str(bad_conf),)),
        (("classifier", "--robot", "a/b"), ("'a/b'",)),
        (("tracker", "--connect", "garbage://x"), ("garbage://x", "not a Zenoh endpoint")),
        (("driver", "--serial", "/dev/null", "--baud", "-5"), ("--baud -5",)),
    ]
    for argv, needles in cases:
        rc, err = _cli(capsys, *argv)
        _one_line(rc, err, *needles)


def test_record_onto_a_folder_is_refused_and_leaves_no_part(capsys: pytest.CaptureFixture[str],
                                                            tmp_path: Path) -> None:
    folder = tmp_path / "run.mcap"
    folder.mkdir()
    rc, err = _cli(capsys, "record", "-o", str(folder), "--connect", "tcp/127.0.0.1:1")
    _one_line(rc, err, str(folder), "folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]


def test_the_console_script_itself_exits_2_with_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "x.mcap"
    folder.mkdir()
    r = subprocess.run(artrack_cmd("eval", str(folder), "--out", str(tmp_path / "o")), cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and str(folder) in lines[0], r.stderr


def test_watch_json_is_strict_json() -> None:
    from services.observe.watch import Snapshot, snapshot_json

    snap = Snapshot(connected=True, age_s=math.inf, scan_hz=math.nan, scans=1, tracks_msgs=1, robot="r",
                    tracks=[{"id": 1, "x": math.nan, "y": -math.inf}], categories=0,
                    nodes=[{"latency_ms": math.nan}], nis=math.nan, rms=math.inf)
    text = snapshot_json(snap, 1.0)

    def refuse(c: str) -> Any:
        raise ValueError(f"not JSON: {c}")

    d = json.loads(text, parse_constant=refuse)
    assert d["age_s"] is None and d["tracks"][0]["x"] is None and d["nodes"][0]["latency_ms"] is None


# --------------------------------------------------------------------------- driver and simulator


def _small_npz(path: Path, n: int) -> None:
    rng = np.random.default_rng(0)
    np.savez(path, ranges=rng.uniform(1, 5, (n, 181)), angle_min=np.array(-np.pi / 2),
             angle_increment=np.array(np.pi / 180), stamp=np.arange(n) * 0.1)


def test_driver_replay_waits_for_a_subscriber_before_its_first_scan(router: Router, tmp_path: Path) -> None:
    """The replay's first scans were lost when nothing had matched yet: now the first scan a late subscriber
    hears is scan 0."""
    rec = tmp_path / "r.npz"
    _small_npz(rec, 20)
    proc = subprocess.Popen(artrack_cmd("driver", "--robot", "late", "--recording", str(rec), "--speed", "fast"),
                            cwd=ROOT, env=router.env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    session = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{router.port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}})))
    try:
        got: list[int] = []
        time.sleep(3.0)  # the driver starts and declares its publisher, with nobody listening yet
        sub = session.declare_subscriber("artrack/late/driver/scan",
                                         lambda s: got.append(schema.decode(s.payload.to_bytes(), schema.Scan).seq))
        wait_for(lambda: len(got) >= 20, 20, "the replayed scans")
        assert got == list(range(20))
        sub.undeclare()
    finally:
        session.close()
        stop_process(proc)


def test_stale_simulator_pty_link_is_not_opened_and_is_replaced(tmp_path: Path) -> None:
    """After a kill -9 the simulator's link stays and its /dev/pts number may be another program's terminal:
    the driver does not open a link whose simulator is gone, and a new simulator replaces it."""
    from services.driver.serial_reader import check_pty_link, owner_path, pty_link_owner
    from services.sim.service import PtyLink

    victim_master, victim_slave = os.openpty()  # "someone else's terminal" now behind the old number
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    link = tmp_path / "s300"
    os.symlink(os.ttyname(victim_slave), link)
    owner_path(link).write_text(json.dumps({"pid": dead.pid, "started": 1.0, "slave": os.ttyname(victim_slave)}))
    try:
        assert pty_link_owner(link) is None
        with pytest.raises(OSError, match="stale pty link"):
            check_pty_link(str(link))
        pty = PtyLink(link)  # a new simulator: the stale link is replaced, with this process as its owner
        try:
            assert os.readlink(link) == pty.slave_name != os.ttyname(victim_slave)
            assert pty_link_owner(link) == os.getpid()
            check_pty_link(str(link))  # a live simulator's link opens
            code = f"from pathlib import Path; from services.sim.service import PtyLink; PtyLink(Path({str(link)!r}))"
            other = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert other.returncode != 0 and "running simulator" in other.stderr  # a second sim may not take it
        finally:
            pty.close(drain_s=0.0)
        assert not link.exists() and not owner_path(link).exists()
    finally:
        os.close(victim_master)
        os.close(victim_slave)

