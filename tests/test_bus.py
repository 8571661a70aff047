"""The foundation on the real bus: a router process and client processes on loopback (issue 2)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from common import keys, schema
from tests.conftest import ROOT, Router, stop_process

PEER = str(Path(__file__).with_name("bus_peer.py"))


def peer(router: Router, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, PEER, *args], cwd=ROOT, env=router.env(), stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL)


def wait_token(session: zenoh.Session, key: str, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness token {key}")


def test_two_clients_exchange_2000_scan_frames_without_loss(router: Router) -> None:
    receiver = peer(router, "receive", "2000")
    sender = peer(router, "send", "2000")
    out, _ = receiver.communicate(timeout=90)
    assert sender.wait(timeout=30) == 0
    summary = json.loads(out.decode().strip().splitlines()[-1])
    assert summary == {"received": 2000, "in_order": True, "bad": 0, "missing": []}


def _malformed_payloads(rng: np.random.Generator) -> list[bytes]:
    good = msgpack.unpackb(schema.encode(schema.Scan(
        robot="x", seq=0, stamp=0.0, ranges=np.ones(361, np.float32), angle_min=0.0, angle_increment=0.01,
        range_max=9.6)))
    out: list[bytes] = [rng.bytes(int(rng.integers(1, 400))) for _ in range(25)]           # random bytes
    out += [msgpack.packb({**good, "seq": "x"}) for _ in range(25)]                          # wrong types
    bad_shape = {**good["ranges"], "shape": [360]}
    out += [msgpack.packb({**good, "ranges": bad_shape}) for _ in range(25)]                 # wrong shapes
    out += [msgpack.packb({**good, "v": "2.0"}) for _ in range(25)]                          # newer version
    return out


def test_service_survives_100_malformed_payloads_and_counts_exactly_100(router: Router,
                                                                        zenoh_client: zenoh.Session) -> None:
    proc = peer(router, "idle")
    try:
        wait_token(zenoh_client, "artrack/peer/background/alive")
        stats: list[schema.Stats] = []
        sub = zenoh_client.declare_subscriber(
            keys.stats_key("artrack", "peer", "background"),
            lambda s: stats.append(schema.decode(s.payload.to_bytes(), schema.Stats)))
        pub = zenoh_client.declare_publisher("artrack/peer/driver/scan")
        deadline = time.monotonic() + 10
        while not stats and time.monotonic() < deadline:  # stats flow once it is subscribed and running
            time.sleep(0.05)
        time.sleep(0.3)
        for payload in _malformed_payloads(np.random.default_rng(7)):
            pub.put(payload)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (stats and stats[-1].invalid >= 100):
            time.sleep(0.1)
        time.sleep(1.2)  # one more stats period: the count must stay exactly 100
        assert proc.poll() is None, "the service died on malformed input"
        assert stats[-1].invalid == 100
        assert stats[-1].frames_in == 0
        sub.undeclare()
    finally:
        stop_process(proc)


def test_liveliness_token_disappears_within_1s_of_kill_9(router: Router, zenoh_client: zenoh.Session) -> None:
    proc = peer(router, "idle")
    key = "artrack/peer/background/alive"
    gone = threading.Event()
    sub = zenoh_client.liveliness().declare_subscriber(
        key, lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)
    try:
        wait_token(zenoh_client, key)
        t0 = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        assert gone.wait(5.0)
        assert time.monotonic() - t0 < 1.0
    finally:
        sub.undeclare()
        stop_process(proc)


def test_sigterm_stops_a_service_cleanly(router: Router, zenoh_client: zenoh.Session) -> None:
    proc = peer(router, "idle")
    wait_token(zenoh_client, "artrack/peer/background/alive")
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0


def test_samples_of_two_keys_reach_the_handlers_in_the_order_they_were_published(router: Router) -> None:
    """An Odom published just before its Scan must reach the background before it: the dispatch thread
    serves all subscriptions in arrival order. With Zenoh's default (each subscription's callback in its own
    thread) the two keys' samples interleave at random."""
    from common.runtime import Service
    from common.zconfig import ZenohSettings

    n = 1500
    seen: list[tuple[str, int]] = []
    settings = ZenohSettings(mode="client", connect=[router.endpoint])
    with Service("background", robot="order", settings=settings) as svc:
        for topic in (keys.ODOM, keys.SCAN):
            svc.subscribe(svc.key(topic), schema.Stats,
                          lambda m, t=topic[1]: seen.append((t, m.frames_in)), counts_as_frame=False)
        worker = threading.Thread(target=svc.run, kwargs={"until": lambda: len(seen) >= 2 * n}, daemon=True)
        worker.start()
        with Service("sim", robot="order", settings=settings) as sender:
            pubs = {t[1]: sender.publisher(t) for t in (keys.ODOM, keys.SCAN)}
            assert sender.wait_for_subscribers(keys.SCAN, 10) and sender.wait_for_subscribers(keys.ODOM, 10)
            for i in range(n):
                for t in ("odom", "scan"):
                    pubs[t](schema.Stats(robot="order", seq=i, stamp=float(i), node="sim", frames_in=i))
            worker.join(timeout=30)
        svc.stop()
    assert len(seen) == 2 * n
    assert seen == [(t, i) for i in range(n) for t in ("odom", "scan")]
