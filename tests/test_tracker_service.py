"""`artrack tracker` as a real process on a real router: verified before tracks for every clusters
message, a walking target confirmed and verified, bad payloads and NaN clusters survived and counted."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import zenoh

from common import schema
from common.config import Params
from common.launch import alive_nodes
from tests.conftest import Router
from tests.test_tracker_pipeline import clusters, walker

ROBOT = "trk-test"


def test_tracker_service_publishes_verified_then_tracks(router: Router, zenoh_client: zenoh.Session) -> None:
    # a non-default tree: the occluded spans are widened by 3 beams instead of 2
    proc = router.start("tracker", "tracker", "--robot", ROBOT, "--state-dir", str(router.logdir / "state"),
                        "--set", "tracker.occlusion_margin_beams=3",
                        env={"ARTRACK_LOG_FORMAT": "json"})
    received: list[tuple[str, schema.Message]] = []
    stats: list[schema.Stats] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        # one subscriber for all of the tracker's topics: samples arrive in the order they were put
        topic = str(sample.key_expr).rsplit("/", 1)[1]
        cls = {"tracks": schema.Tracks, "verified": schema.Verified, "stats": schema.Stats}.get(topic)
        if cls is None:
            return
        msg = schema.decode(sample.payload.to_bytes(), cls)
        with lock:
            if isinstance(msg, schema.Stats):
                stats.append(msg)
            else:
                received.append((topic, msg))

    subs = [zenoh_client.declare_subscriber(f"artrack/{ROBOT}/tracker/*", on_sample)]
    pub = zenoh_client.declare_publisher(f"artrack/{ROBOT}/classifier/clusters",
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE)
    try:
        router.wait_alive(zenoh_client, "artrack", ROBOT, ("tracker",), 20)
        time.sleep(0.5)  # let its subscription propagate through the router
        n = 40
        for k in range(n):
            if k == 10:
                pub.put(b"\x93garbage")  # not a message: dropped and counted, the service goes on
            cog = np.stack([[np.nan, np.nan], walker(k)])
            stamp = k / 12.5 if k < 30 else k / 12.5 + 3.0  # a 3 s gap: prediction resets
            pub.put(schema.encode(clusters(k, cog, stamp=stamp, spans=np.array([[0, 1], [40, 45]]))))
            time.sleep(0.01)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            with lock:
                if sum(t == "tracks" for t, _ in received) >= n and stats and stats[-1].frames_in >= n:
                    break
            time.sleep(0.1)
        assert proc.poll() is None
    finally:
        for s in subs:
            s.undeclare()
        pub.undeclare()
        router.stop("tracker")
    first_log_line = json.loads(router.log("tracker").read_text().splitlines()[0])
    with lock:
        order = [(t, m.scan_seq) for t, m in received]  # type: ignore[attr-defined]
        last_stats = stats[-1]
    # every scan: verified first, then tracks, in scan order
    assert order == [(t, k) for k in range(n) for t in ("verified", "tracks")]
    tracks = [m for t, m in received if t == "tracks"]
    verified = [m for t, m in received if t == "verified"]
    assert isinstance(tracks[-1], schema.Tracks) and tracks[-1].confirmed.tolist() == [True]
    assert tracks[-1].ids.tolist() == [1]
    assert isinstance(verified[-1], schema.Verified) and verified[-1].clusters.tolist() == [1]
    assert verified[-1].occluded.tolist() == [[37, 48]]
    # the effective tree and its hash: in the first log line and in every stats message
    params = Params().with_overrides({"tracker.occlusion_margin_beams": 3})
    assert first_log_line["msg"] == "started" and first_log_line["params_hash"] == params.hash
    assert first_log_line["params"]["tracker"]["occlusion_margin_beams"] == 3
    assert last_stats.extra["params_hash"] == params.hash
    assert last_stats.extra["params"]["tracker"]["occlusion_margin_beams"] == 3
    assert last_stats.invalid == 1 and last_stats.extra["errors"] == 0
    assert last_stats.extra["dropped_nan"] == n and last_stats.extra["resets"] == 1


def _scene(k: int) -> np.ndarray:
    """Two walkers and two clutter points (seeded per frame): tracks are born and die, ids are issued."""
    clutter = np.random.default_rng(1000 + k).uniform([0.0, -4.0], [8.0, 4.0], (2, 2))
    return np.concatenate([np.stack([walker(k), walker(k, start=(3.0, 1.0), v=(-0.5, 0.4))]), clutter])


def test_tracker_restarted_after_kill_9_issues_no_id_twice(router: Router, zenoh_client: zenoh.Session) -> None:
    """A fresh tracker issues the ids of the in-process stage; killed with SIGKILL and started again on
    the same state folder, it issues none of the ids it issued before."""
    from services.tracker.pipeline import TrackerStage
    from services.tracker.track_ids import TrackIdStore

    state = router.logdir / "state"
    msgs = [clusters(k, _scene(k)) for k in range(60)]
    got: dict[int, schema.Tracks] = {}
    cond = threading.Condition()

    def on_tracks(sample: zenoh.Sample) -> None:
        m = schema.decode(sample.payload.to_bytes(), schema.Tracks)
        with cond:
            got[m.scan_seq] = m
            cond.notify_all()

    sub = zenoh_client.declare_subscriber(f"artrack/{ROBOT}/tracker/tracks", on_tracks)
    pub = zenoh_client.declare_publisher(f"artrack/{ROBOT}/classifier/clusters",
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE)

    def run(frames: range) -> set[int]:
        router.start("tracker", "tracker", "--robot", ROBOT, "--state-dir", str(state))
        router.wait_alive(zenoh_client, "artrack", ROBOT, ("tracker",), 20)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        for k in frames:
            pub.put(schema.encode(msgs[k]))
            with cond:
                assert cond.wait_for(lambda k=k: k in got, 10), f"no tracks of scan {k}"
        return {int(i) for k in frames for i in got[k].ids}

    try:
        first = run(range(30))
        stage = TrackerStage()
        for k in range(30):  # a fresh start: the ids of the in-process stage, frame by frame
            out = stage.on_clusters(msgs[k])
            assert out is not None and got[k].ids.tolist() == out[0].ids.tolist()
        assert len(first) >= 5, "ids issued in the first run"
        reserved = TrackIdStore(state / ROBOT / "track-ids.json", ROBOT).load()
        router.kill("tracker")  # SIGKILL: nothing is written at exit
        # the old token gone first, or the next wait_alive may see it and frame 30 reach no subscriber
        router.wait_for(lambda: "tracker" not in alive_nodes(zenoh_client, "artrack", ROBOT), 10, "old token gone")
        second = run(range(30, 60))
    finally:
        sub.undeclare()
        pub.undeclare()
        router.stop("tracker")
    assert second and not first & second, "an id issued again after the restart"
    assert reserved is not None and min(second) == reserved > max(first)
