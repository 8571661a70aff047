"""`artrack tracker`: JPDA-IMM multi-target tracking on the bus (paper section IV).

Subscribes ``…/classifier/clusters``; for each clusters message publishes ``…/tracker/verified`` first
(the classifier and background wait for it before the next scan) and then ``…/tracker/tracks``.
Track ids go on across restarts: they are reserved in blocks in ``<state-dir>/<robot>/track-ids.json``
before they are issued (track_ids.py); a fresh state folder starts at 1, as ``artrack eval`` does.
A duplicated or late Clusters (by ``scan_seq``, common/scan_order.py) gives no output.
Extra stats: dropped NaN clusters, prediction resets, JPDA groups and the largest group, tracks, and the
frames dropped by scan order (``dropped_duplicate``, ``dropped_late``, ``sequence_restarts``).
"""

from __future__ import annotations

import argparse

from common import keys, schema
from common.runtime import Service, add_common_arguments, add_state_dir_argument, robot_state_path, service_from_args
from services.tracker.pipeline import TrackerStage
from services.tracker.track_ids import TrackIdFileError, TrackIdReservation, TrackIdStore

ID_FILE = "track-ids.json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)  # the tracker's parameters are the tree's `tracker` table (--params, --set)
    add_state_dir_argument(p, f"the track ids reserved are in <state-dir>/<robot>/{ID_FILE}")


class TrackerService:
    """Wires a :class:`TrackerStage` to the bus (runs in the dispatch thread)."""

    def __init__(self, service: Service, ids: TrackIdReservation) -> None:
        self.service, self.ids = service, ids
        self.stage = TrackerStage(service.params)
        self.publish_verified = service.publisher(keys.VERIFIED)
        self.publish_tracks = service.publisher(keys.TRACKS)
        self.service.counters.extra.update(id_reservations=0, id_save_errors=0)

    def start_ids(self) -> None:
        """Before any frame: where the ids of this run start (track_ids.py), and their first reservation."""
        try:
            first = self.ids.first_id()
        except TrackIdFileError as exc:
            self.service.log.error(f"{exc}; track ids start at 1 again and may repeat earlier ones")
            first = 1
        self.stage.set_ids(first, first)  # nothing may be issued until the reservation is on disk
        self.reserve()
        self.service.log.info("track ids", extra={"fields": {"first": first, "file": str(self.ids.store.path)}})

    def reserve(self) -> None:
        try:
            next_id, stop = self.ids.reserve(self.stage.next_id)
        except TrackIdFileError as exc:
            self.service.counters.extra["id_save_errors"] += 1
            self.service.rlog.warning("id_save_error", str(exc))
            return
        if next_id != self.stage.next_id:
            self.service.log.warning("track ids start a new cycle at 1 (int32 range used up)")
        self.stage.set_ids(next_id, stop)
        self.service.counters.extra["id_reservations"] += 1

    def on_clusters(self, msg: schema.Clusters) -> None:
        if self.ids.needs(self.stage.next_id):
            self.reserve()
        out = self.stage.on_clusters(msg)
        if out is not None:  # None: a duplicated or late frame, dropped (counted in the stats)
            tracks, verified = out
            self.publish_verified(verified)
            self.publish_tracks(tracks)
        self.service.counters.extra.update(self.stage.stats)


def run(args: argparse.Namespace) -> int:
    with service_from_args("tracker", args) as service:
        ids = TrackIdReservation(TrackIdStore(robot_state_path(args, ID_FILE), service.robot),
                                 service.params.tracker.id_block, service.params.tracker.management.max_tracks)
        node = TrackerService(service, ids)
        node.start_ids()  # before the subscription: no frame is processed before the ids are reserved
        service.subscribe(service.key(keys.CLUSTERS), schema.Clusters, node.on_clusters)
        service.run()
    return 0
