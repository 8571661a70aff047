"""`artrack tracker`: JPDA-IMM multi-target tracking on the bus (paper section IV).

Subscribes ``…/classifier/clusters``; for each clusters message publishes ``…/tracker/verified`` first
(the classifier and background wait for it before the next scan) and then ``…/tracker/tracks``.
Extra stats: dropped NaN clusters, prediction resets, JPDA groups and the largest group, tracks.
"""

from __future__ import annotations

import argparse

from common import keys, schema
from common.runtime import Service, add_common_arguments, service_from_args
from services.tracker.pipeline import TrackerConfig, TrackerStage


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    g = p.add_argument_group("tracker")
    d = TrackerConfig()
    g.add_argument("--clutter-density", type=float, default=d.jpda.clutter_density,
                   help=f"λ, false clusters per m² and scan (default {d.jpda.clutter_density})")
    g.add_argument("--p-detect", type=float, default=d.jpda.p_detect,
                   help=f"P_D, detection probability (default {d.jpda.p_detect})")
    g.add_argument("--max-dt", type=float, default=d.max_dt,
                   help=f"a larger time step between scans resets prediction (default {d.max_dt} s)")


def config_from_args(args: argparse.Namespace) -> TrackerConfig:
    cfg = TrackerConfig(max_dt=args.max_dt)
    cfg.jpda.clutter_density = args.clutter_density
    cfg.jpda.p_detect = args.p_detect
    return cfg


class TrackerService:
    """Wires a :class:`TrackerStage` to the bus (runs in the dispatch thread)."""

    def __init__(self, service: Service, config: TrackerConfig) -> None:
        self.service = service
        self.stage = TrackerStage(config)
        self.publish_verified = service.publisher(keys.VERIFIED)
        self.publish_tracks = service.publisher(keys.TRACKS)

    def on_clusters(self, msg: schema.Clusters) -> None:
        tracks, verified = self.stage.on_clusters(msg)
        self.publish_verified(verified)
        self.publish_tracks(tracks)
        self.service.counters.extra.update(self.stage.stats)


def run(args: argparse.Namespace) -> int:
    with service_from_args("tracker", args) as service:
        node = TrackerService(service, config_from_args(args))
        service.subscribe(service.key(keys.CLUSTERS), schema.Clusters, node.on_clusters)
        service.run()
    return 0
