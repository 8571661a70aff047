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
from tests.conftest import Router
from tests.test_tracker_pipeline import clusters, walker

ROBOT = "trk-test"


def test_tracker_service_publishes_verified_then_tracks(router: Router, zenoh_client: zenoh.Session) -> None:
    # a non-default tree: the occluded spans are widened by 3 beams instead of 2
    proc = router.start("tracker", "tracker", "--robot", ROBOT, "--set", "tracker.occlusion_margin_beams=3",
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
