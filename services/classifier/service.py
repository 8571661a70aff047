"""`artrack classifier`: clustering, features and on-line Fuzzy ART on the bus (paper sections II–III).

Subscribes ``…/background/moving``, ``…/tracker/verified`` and the fleet's models
``<fleet>/*/classifier/model`` (its own is ignored); publishes ``…/classifier/clusters`` for every scan
and its own ``…/classifier/model`` on change (at most 2 Hz), and answers queries on that key.

At start it restores its model file (default ``$ARTRACK_STATE_DIR/<robot>/model.msgpack``, else
``~/.local/state/artrack/<robot>/model.msgpack``), then asks the fleet for its models and merges them.
The file is saved atomically whenever the published model changes and at shutdown; a bad file is refused
and kept aside, and a failing save is logged while the service keeps running. Saving (two fsyncs) runs in
a writer thread of its own, so that a slow disk never holds a scan up in the dispatch thread; the writer
is handed the encoded model, and only the newest one waiting is written.

Determinism with ``artrack eval``: scan k is processed only after the Verified of the scan taken before it
(k−1) arrived, waiting at most ``--feedback-wait-ms``, and only while the tracker is alive and has sent a
Verified before (``common.runtime.FeedbackGate``, which follows a driver restart as the stage does).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import zenoh

from common import keys, schema
from common.runtime import (
    FeedbackGate,
    RateLimitedLog,
    Service,
    add_common_arguments,
    add_state_dir_argument,
    robot_state_path,
    service_from_args,
)
from services.classifier.model import ModelFileError, ModelStore, new_epoch
from services.classifier.pipeline import ClassifierStage, check_moving

MODEL_PERIOD_S = 0.5  # publish and save the model at most at 2 Hz
MAX_PENDING = 100  # scans waiting beyond this are processed without waiting for the tracker


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    add_state_dir_argument(p, "the model is <state-dir>/<robot>/model.msgpack")
    p.add_argument("--model-file", default=None, metavar="PATH",
                   help="the model file (overrides --state-dir)")
    p.add_argument("--feedback-wait-ms", type=float, default=50.0,
                   help="longest wait for the tracker's Verified of the previous scan (default 50)")
    p.add_argument("--fleet-query-s", type=float, default=2.0,
                   help="how long to wait for the fleet's models at start (default 2)")


def model_path(args: argparse.Namespace) -> Path:
    if args.model_file:
        return Path(args.model_file).expanduser()
    return robot_state_path(args, "model.msgpack")


class ModelWriter:
    """Saves models to a :class:`ModelStore` in a thread of its own. :meth:`submit` hands over the encoded
    model of ``version`` (bytes: the model's arrays may change meanwhile); a model not yet written when a
    newer one comes is skipped. :attr:`saved_version` is the last version written; a failed save is counted
    and logged, and that version is submitted again at the next change (``failed``)."""

    def __init__(self, store: ModelStore, counters: dict[str, Any], rlog: RateLimitedLog) -> None:
        self.store, self.counters, self.rlog = store, counters, rlog
        self.saved_version = -1
        self.failed = False
        self._slot: tuple[int, bytes] | None = None
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name="model-writer", daemon=True)
        self._thread.start()

    def submit(self, version: int, model_bytes: bytes) -> None:
        with self._cond:
            self._slot = (version, model_bytes)
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._closing:
                    self._cond.wait()
                if self._slot is None:
                    return
                version, data = self._slot
                self._slot = None
            try:
                self.store.save(schema.decode(data, schema.Model))
                self.saved_version = version
                self.failed = False
            except (ModelFileError, schema.SchemaError) as exc:
                self.failed = True
                self.counters["save_errors"] = self.counters.get("save_errors", 0) + 1
                self.rlog.warning("save_error", str(exc))

    def close(self, timeout: float = 10.0) -> None:
        """Write what is waiting, then stop the thread."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout)


class ClassifierService:
    """Wires a :class:`ClassifierStage` to the bus (all methods run in the dispatch thread)."""

    def __init__(self, service: Service, store: ModelStore, feedback_wait_s: float) -> None:
        self.service, self.store, self.wait_s = service, store, feedback_wait_s
        self.stage = ClassifierStage(service.params, robot=service.robot)
        self.publish_clusters = service.publisher(keys.CLUSTERS)
        self.publish_model = service.publisher(keys.MODEL)
        self.pending: deque[tuple[schema.Moving, float]] = deque()
        self._timer_armed = False
        self.feedback = FeedbackGate(service, self.drain, self.stage.order)  # follows the stage's restarts
        self.published_version = -1
        self.submitted_version = -1  # handed to the writer (saved, or being saved)
        self.writer = ModelWriter(store, service.counters.extra, service.rlog)
        self.last_model_pub = 0.0
        self.model_bytes = schema.encode(self.stage.model())
        self.counters = service.counters.extra
        self.counters.update(feedback_timeouts=0, fleet_models=0, fleet_invalid=0, fleet_refused=0, save_errors=0,
                             clusters_over_limit=0, fleet_older_epoch=0)

    # ---- start

    def restore(self) -> None:
        log = self.service.log
        try:
            msg = self.store.load()
        except ModelFileError as exc:
            log.error(str(exc))
            msg = None
        if msg is not None and self.store.legacy:
            log.warning("model file without checksum (older form); it is rewritten with one on the next save",
                        extra={"fields": {"file": str(self.store.path)}})
        restored = False
        if msg is not None:
            try:
                self.stage.load_model(msg)
                restored = True
                log.info("model restored", extra={"fields": {"file": str(self.store.path),
                                                             "categories": len(msg.votes),
                                                             "version": msg.version, "epoch": msg.epoch}})
            except ValueError as exc:  # e.g. more categories than this classifier's cap
                try:
                    log.error(f"{self.store.reject(str(exc))}; starting empty")
                except ModelFileError as err:
                    log.error(str(err))
        if not restored:  # no file, or one refused: a new epoch, which the fleet takes at once (model.py)
            self.stage.start_epoch(new_epoch())
            log.info("new model epoch", extra={"fields": {"epoch": self.stage.epoch}})
        self.submitted_version = self.writer.saved_version = self.stage.model_version
        if not restored:
            self.submitted_version = -1  # the new epoch is saved at the first model tick, learned or not
        self.model_bytes = schema.encode(self.stage.model())

    def query_fleet(self, timeout_s: float) -> None:
        selector = keys.fleet_model_selector(self.service.fleet)
        for reply in self.service.session.get(selector, timeout=timeout_s):
            if reply.ok is None:
                continue
            self.on_fleet_model(str(reply.ok.key_expr), reply.ok.payload.to_bytes())

    # ---- handlers

    def on_moving(self, msg: schema.Moving) -> None:
        self.pending.append((msg, time.monotonic()))
        self.drain()

    def _must_wait(self) -> bool:
        # the Verified of the last scan taken, which the in-process chain learns before the next scan (so
        # also the first scan after a driver restart, and after a scan lost on the way)
        return bool(self.pending) and self.feedback.waiting_for(self.stage.order.last_seq)

    def _wake_in(self, delay: float) -> None:
        """One timer at a time (a flood of scans must not start a thread each) drains again after ``delay``."""
        if self._timer_armed:
            return
        self._timer_armed = True

        def fire() -> None:
            self._timer_armed = False
            self.drain()

        timer = threading.Timer(delay + 1e-3, lambda: self.service.call_soon(fire))
        timer.daemon = True
        timer.start()

    def drain(self) -> None:
        while self.pending:
            msg, arrived = self.pending[0]
            if self._must_wait():
                left = self.wait_s - (time.monotonic() - arrived)
                if left > 0 and len(self.pending) <= MAX_PENDING:
                    self._wake_in(left)
                    return
                self.counters["feedback_timeouts"] += 1
            self.pending.popleft()
            self.service.record_ms("feedback_wait", (time.monotonic() - arrived) * 1e3)  # held for the gate
            clusters = self.stage.on_moving(msg)
            if clusters is not None:  # None: a duplicated or late scan, dropped
                self.publish_clusters(clusters)
        self.counters.update(self.stage.order.stats)
        self.counters["categories"] = self.stage.art.n_categories
        self.counters["clusters_over_limit"] = self.stage.clusters_over_limit

    def on_verified(self, msg: schema.Verified) -> None:
        self.stage.on_verified(msg)
        self.feedback.verified(msg.scan_seq)
        self.drain()

    def on_fleet_sample(self, key_expr: str, msg: schema.Model) -> None:
        self._merge(key_expr, msg)

    def on_fleet_model(self, key_expr: str, payload: bytes) -> None:
        try:
            msg = schema.decode(payload, schema.Model, self.service.limits)
        except schema.SchemaError as exc:
            self.counters["fleet_invalid"] += 1
            self.service.rlog.warning("fleet_invalid", "invalid fleet model", key=key_expr, error=str(exc))
            return
        self._merge(key_expr, msg)

    def _merge(self, key_expr: str, msg: schema.Model) -> None:
        try:
            robot = keys.split(key_expr)[1]
        except ValueError:
            return
        if robot == self.service.robot and msg.origin == self.service.robot:
            return  # our own model, come back
        try:
            changed = self.stage.on_fleet_model(msg, sender=robot)
        except ValueError as exc:  # FleetModelRefused: not the sender's, or out of bounds
            self.counters["fleet_refused"] += 1
            self.service.rlog.warning("fleet_refused", "fleet model refused", key=key_expr, error=str(exc))
            return
        self.counters["fleet_models"] = len(self.stage.fleet.latest)
        self.counters["fleet_older_epoch"] = self.stage.fleet.older_epoch
        if changed:
            self.service.log.info("fleet view changed", extra={"fields": {
                "from": msg.origin, "version": msg.version, "categories": self.stage.view().count}})

    def answer_query(self, query: zenoh.Query) -> None:
        query.reply(self.service.key(keys.MODEL), self.model_bytes)

    def report_view(self) -> None:
        """The fleet view in stats: categories, categories per origin robot and an order-free digest."""
        view = self.stage.view()
        per_origin: dict[str, int] = {}
        for o in view.origins:
            per_origin[o] = per_origin.get(o, 0) + 1
        self.counters.update(view_categories=view.count, view_origins=per_origin, view_digest=view.digest())

    # ---- model out

    def model_tick(self, force: bool = False) -> None:
        now = time.monotonic()
        version = self.stage.model_version
        if self.writer.failed:
            self.submitted_version = -1  # write it again
        if version == self.published_version and version == self.submitted_version:
            return
        if not force and now - self.last_model_pub < MODEL_PERIOD_S:
            return
        model = self.stage.model()
        self.model_bytes = schema.encode(model)
        if version != self.published_version:
            self.publish_model(model)
            self.published_version = version
            self.last_model_pub = now
        self.counters["model_version"] = version
        if version != self.submitted_version:
            self.writer.submit(version, self.model_bytes)  # saved in the writer thread
            self.submitted_version = version

    def close(self) -> None:
        """The last model out and on disk (at shutdown)."""
        self.model_tick(force=True)
        self.writer.close()


def run(args: argparse.Namespace) -> int:
    with service_from_args("classifier", args) as service:
        store = ModelStore(model_path(args), service.robot, service.limits.max_message_bytes)
        node = ClassifierService(service, store, args.feedback_wait_ms / 1e3)
        node.restore()
        service.subscribe(service.key(keys.MOVING), schema.Moving, node.on_moving, check=check_moving)
        service.subscribe(service.key(keys.VERIFIED), schema.Verified, node.on_verified)
        service.subscribe(keys.fleet_model_selector(service.fleet), schema.Model,
                          node.on_fleet_sample,  # type: ignore[arg-type]  # with_key: (key, msg)
                          counts_as_frame=False, with_key=True)
        service.declare(service.session.declare_queryable(service.key(keys.MODEL), node.answer_query))
        node.feedback.subscribe()
        node.query_fleet(args.fleet_query_s)
        service.every(0.1, node.model_tick)
        service.before_stats(node.report_view)  # the view summary is only read in stats
        try:
            service.run()
        finally:
            node.close()
    return 0
