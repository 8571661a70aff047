"""The dispatch thread of common/runtime.py on a real router: it turns only when work is due (no 50 ms
polling), stop() ends it at once, stats-only work runs once per stats message, and stats carry each
input's handler time (wall and CPU) and each publisher's put time. No assertion on any duration."""

from __future__ import annotations

import threading
import time

from common import keys, schema
from common.config import Params
from common.runtime import Service
from common.zconfig import ZenohSettings
from tests.conftest import Router

ROBOT = "dispatch"


def test_an_idle_dispatch_thread_turns_only_for_stats_and_stop_ends_it_at_once(router: Router) -> None:
    """With nothing to do for 1.5 s, the loop turns for the stats of t = 0 and t = 1 s and for stop(), not
    every 50 ms (30 turns); with idle_wait_s = 30, stop() from another thread still ends run() at once."""
    params = Params().with_overrides({"limits.idle_wait_s": 30.0})
    settings = ZenohSettings(mode="client", connect=[router.endpoint])
    with Service("background", robot=ROBOT, settings=settings, params=params) as svc:
        turns = [0]
        get = svc._inbox.get

        def counted(timeout: float):  # type: ignore[no-untyped-def]
            turns[0] += 1
            return get(timeout)

        svc._inbox.get = counted  # type: ignore[method-assign]
        worker = threading.Thread(target=svc.run, daemon=True)
        worker.start()
        time.sleep(1.5)
        svc.stop()
        worker.join(timeout=5.0)
        assert not worker.is_alive()  # woken by stop(), not by the 30 s idle wait
        assert 2 <= turns[0] <= 6, turns[0]


def test_stats_only_work_runs_once_per_stats_message(router: Router) -> None:
    settings = ZenohSettings(mode="client", connect=[router.endpoint])
    with Service("classifier", robot=ROBOT, settings=settings) as svc:
        calls = [0]

        def summary() -> None:
            calls[0] += 1
            svc.counters.extra["summary"] = calls[0]

        svc.before_stats(summary)
        got: list[schema.Stats] = []
        sub = svc.session.declare_subscriber(keys.stats_key(svc.fleet, ROBOT, "classifier"),
                                             lambda s: got.append(schema.decode(s.payload.to_bytes(),
                                                                                schema.Stats)))
        time.sleep(0.5)  # the subscriber known to the router
        for _ in range(3):
            svc._stats_round()
        deadline = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
        assert calls[0] == 3
    assert [m.extra["summary"] for m in got] == [1, 2, 3]  # each stats message has its own fresh summary


def test_stats_carry_each_inputs_handler_time_and_each_publishers_put_time(router: Router) -> None:
    n = 5
    settings = ZenohSettings(mode="client", connect=[router.endpoint])
    with Service("classifier", robot=ROBOT, settings=settings) as svc:
        publish = svc.publisher(keys.CLUSTERS)
        seen: list[int] = []

        def on_moving(msg: schema.Stats) -> None:  # any message type will do: the timer is named after it
            seen.append(msg.seq)
            publish(schema.Stats(robot=ROBOT, seq=msg.seq, stamp=0.0, node="classifier"))

        svc.subscribe(svc.key(keys.MOVING), schema.Stats, on_moving)
        worker = threading.Thread(target=svc.run, kwargs={"until": lambda: len(seen) >= n}, daemon=True)
        worker.start()
        with Service("background", robot=ROBOT, settings=settings) as sender:
            out = sender.publisher(keys.MOVING)
            assert sender.wait_for_subscribers(keys.MOVING, 10)
            for i in range(n):
                out(schema.Stats(robot=ROBOT, seq=i, stamp=0.0, node="background"))
            worker.join(timeout=30)
        extra = svc.stats().extra
        assert seen == list(range(n))
        for name in ("handle_stats", "handle_stats_cpu", "put_clusters"):
            assert len(svc._timer_ms[f"@{name}"]) == n  # one value per message handled / published
            assert 0.0 <= extra[f"{name}_p50_ms"] <= extra[f"{name}_p99_ms"] <= extra[f"{name}_max_ms"]


def test_a_running_service_leaves_its_start_up_heap_out_of_later_collections(router: Router) -> None:
    import gc
    import signal

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    settings = ZenohSettings(mode="client", connect=[router.endpoint])
    try:
        gc.unfreeze()
        with Service("tracker", robot=ROBOT, settings=settings) as svc:  # on the main thread: owns the process
            deadline = time.monotonic() + 10.0
            svc.run(until=lambda: gc.get_freeze_count() > 0 or time.monotonic() > deadline)
            frozen = gc.get_freeze_count()
        gc.unfreeze()
        assert frozen > 1000  # the start-up objects (modules, the parameter tree, …) are out of the collector's way
        with Service("tracker", robot=ROBOT, settings=settings,
                     params=Params().with_overrides({"limits.gc_freeze": False})) as svc:
            svc.run(until=lambda: True)
            assert gc.get_freeze_count() == 0
        # run in a thread of another program (a test, an embedding): that program's heap is not frozen
        with Service("tracker", robot=ROBOT, settings=settings) as svc:
            ran = threading.Event()
            worker = threading.Thread(target=svc.run, daemon=True,
                                      kwargs={"until": lambda: ran.set() or ran.is_set()})
            worker.start()
            worker.join(timeout=10.0)
            assert ran.is_set() and not worker.is_alive()
            assert gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
