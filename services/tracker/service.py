"""`artrack tracker`: JPDA-IMM multi-target tracking on the bus (paper section IV).

Subscribes ``…/classifier/clusters``; for each clusters message publishes ``…/tracker/verified`` first
(the classifier and background wait for it before the next scan) and then ``…/tracker/tracks``.
A duplicated or late Clusters (by ``scan_seq``, common/scan_order.py) gives no output.
Extra stats: dropped NaN clusters, prediction resets, JPDA groups and the largest group, tracks, and the
frames dropped by scan order (``dropped_duplicate``, ``dropped_late``, ``sequence_restarts``).
"""

from __future__ import annotations

import argparse

from common import keys, schema
from common.runtime import Service, add_common_arguments, service_from_args
from services.tracker.pipeline import TrackerStage


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)  # the tracker's parameters are the tree's `tracker` table (--params, --set)


class TrackerService:
    """Wires a :class:`TrackerStage` to the bus (runs in the dispatch thread)."""

    def __init__(self, service: Service) -> None:
        self.service = service
        self.stage = TrackerStage(service.params)
        self.publish_verified = service.publisher(keys.VERIFIED)
        self.publish_tracks = service.publisher(keys.TRACKS)

    def on_clusters(self, msg: schema.Clusters) -> None:
        out = self.stage.on_clusters(msg)
        if out is not None:  # None: a duplicated or late frame, dropped (counted in the stats)
            tracks, verified = out
            self.publish_verified(verified)
            self.publish_tracks(tracks)
        self.service.counters.extra.update(self.stage.stats)


def run(args: argparse.Namespace) -> int:
    with service_from_args("tracker", args) as service:
        node = TrackerService(service)
        service.subscribe(service.key(keys.CLUSTERS), schema.Clusters, node.on_clusters)
        service.run()
    return 0
