"""Issue 18, a fleet of ten, in small: three robots on two linked fleet routers (r1, r2 on ``fleet-router``,
r3 on ``fleet-router-2``; mutual TLS, access control on each), a real robot router and classifier per
robot. r1 and r3 are fed the first frames of their own scenes (the chained stages' Moving and Verified,
services/eval/fleet_scale.py) and learn; every robot's view must come to hold both robots' categories, across
the link. One more robot, m2 (on ``fleet-router-2``), runs only its robot router and tries to publish models
under other robots' prefixes, across the link (r1, r2) and on its side of it (r3).
(A process on a robot's own router is inside that robot: the access control is the fleet routers'.)"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from common import schema
from common.launch import Launcher
from services.eval.fleet import FleetWatch, same_views
from services.eval.fleet_scale import (
    Feed,
    LinkedFleetNet,
    RobotTap,
    build_feed,
    choose_scenes,
    feed_all,
    scene_params,
)

ROBOTS = ["r1", "r2", "r3"]  # with a classifier each
ATTACH = {"r1": "fleet-router", "r2": "fleet-router", "r3": "fleet-router-2", "m2": "fleet-router-2"}
LEARNERS = ("r1", "r3")  # one on each fleet router
QUERY_S = 0.5  # the classifiers' start-up query of the fleet (nothing to find: the learners start later)
FRAMES = 40  # enough for the chained stages to learn categories on both scenes (10 each with this tree)


@dataclass
class LinkedFleet:
    net: LinkedFleetNet
    procs: Launcher
    watch: FleetWatch
    taps: dict[str, RobotTap]
    feeds: dict[str, Feed]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LinkedFleet]:
    out = tmp_path_factory.mktemp("ten")
    scenes = choose_scenes(len(LEARNERS), out / "scenes")
    params = scene_params(scenes[0])
    with Launcher(out / "logs", params=params) as procs:
        net = LinkedFleetNet(out / "fleet", procs, list(ATTACH), routers=2, attach=dict(ATTACH)).make()
        net.start_routers()
        # while the routers start
        feeds = {r: build_feed(s, r, params, max_frames=FRAMES) for r, s in zip(LEARNERS, scenes, strict=True)}
        net.wait_routers()
        for r in ROBOTS:
            procs.start(f"{r}-classifier", "classifier", *("--robot", r, "--fleet", net.fleet),
                        *("--connect", net.endpoint(r), "--state-dir", str(out / "state")),
                        "--fleet-query-s", repr(QUERY_S))
        with net.laptop_session() as laptop, FleetWatch(laptop, net.fleet) as watch:
            for r in ROBOTS:  # the laptop is on fleet-router: r3's token comes over the link
                procs.wait_alive(laptop, net.fleet, r, ("classifier",), 60.0)
            time.sleep(QUERY_S + 0.5)  # the classifiers' start-up queries are over
            taps = {r: RobotTap(net.robot_session(r), net.fleet, r) for r in ATTACH}
            time.sleep(0.5)
            feed_all({r: taps[r] for r in LEARNERS}, feeds, speed=4.0)
            try:
                yield LinkedFleet(net, procs, watch, taps, feeds)
            finally:
                for tap in taps.values():
                    tap.close()


def _categories(fleet: LinkedFleet, robot: str) -> int:
    m = fleet.watch.latest_model(robot)
    return 0 if m is None else int(np.asarray(m.votes).size)


def test_categories_learned_on_either_router_reach_every_robot(fleet: LinkedFleet) -> None:
    def everyone_holds_both() -> bool:
        if not all(_categories(fleet, o) > 0 for o in LEARNERS):
            return False
        return all(fleet.watch.view(r)[1].get(o, 0) == _categories(fleet, o)
                   for r in ROBOTS for o in LEARNERS if r != o)

    fleet.procs.wait_for(everyone_holds_both, 20.0, "every robot's view holds r1's and r3's categories")
    fleet.procs.wait_for(lambda: same_views(fleet.watch, ROBOTS), 10.0, "the same view on every robot")
    learned = {o: _categories(fleet, o) for o in LEARNERS}
    assert all(c >= 1 for c in learned.values())
    for r in ROBOTS:  # r2, on r1's router, holds r3's categories too
        _, per_origin = fleet.watch.view(r)
        assert {o: per_origin.get(o, 0) for o in LEARNERS if o != r} == {o: c for o, c in learned.items() if o != r}


def _forged(origin: str) -> bytes:
    """A model that claims to be ``origin``'s, with a version above anything real: taken if it got through."""
    w = np.full((1, 28), 0.5)
    return schema.encode(schema.Model(robot=origin, seq=1, stamp=0.0, origin=origin, version=10**9, weights=w,
                                      votes=np.array([50.0]), origins=[origin]))


def test_a_robot_cannot_publish_under_another_robots_prefix_across_the_link(fleet: LinkedFleet) -> None:
    fleet.procs.wait_for(lambda: same_views(fleet.watch, ROBOTS), 30.0, "the same view on every robot")
    digest = fleet.watch.view("r1")[0]
    seen: dict[str, list[tuple[str, bytes]]] = {r: [] for r in ROBOTS}

    def collect(r: str) -> zenoh.Subscriber:
        return fleet.taps[r].session.declare_subscriber(
            "artrack/**", lambda s: seen[r].append((str(s.key_expr), s.payload.to_bytes())))

    subs = [collect(r) for r in ROBOTS]
    time.sleep(0.5)
    m2 = fleet.taps["m2"].session
    victims = ROBOTS  # r1, r2 across the link, r3 on m2's side of it
    for _ in range(10):
        for victim in victims:
            m2.put(f"artrack/{victim}/classifier/model", _forged(victim))
        m2.put("artrack/m2/probe", b"m2-own")  # a legitimate put, which must cross the link
        time.sleep(0.05)
    time.sleep(1.0)
    for sub in subs:
        sub.undeclare()
    for r in ROBOTS:
        assert ("artrack/m2/probe", b"m2-own") in seen[r], f"m2's own put did not reach {r}"
    forged = {_forged(v) for v in victims}
    for r in ROBOTS:
        got = sorted({k for k, p in seen[r] if p in forged})
        assert not got, f"{r} received models published under another robot's prefix: {got}"
    time.sleep(0.6)  # the classifiers' stats at least once more
    assert {fleet.watch.view(r)[0] for r in ROBOTS} == {digest}, "a forged model changed a view"
