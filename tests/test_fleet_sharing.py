"""Fleet model sharing across robots (issue 10): two robots, each with its full pipeline as real processes
(sim → driver on a pty → background → classifier → tracker) on its own router, both routers on one fleet
router over mutual TLS with access control, everything on loopback and watched from the laptop.

One run for the module: r1 and r2 observe the same simulated world (``fleet_robot_a.toml`` /
``fleet_robot_b.toml``) at twice real time. The people and the robot walk between the two robots for about
34 s of simulated time, then leave through the doors, so learning stops and the fleet model comes to
rest while both robots keep scanning (the frame from which no target is in sight is found by running the
simulator in process). The tests run in file order along that timeline:

1. kill -9 r1's classifier while both robots learn, restart it: it comes back with every category it had
   published, and within 5 s the category counts of both views agree again;
2. once the corridor is empty, both classifiers hold the same fleet view (digest of the set of
   (origin, weights)), which is the merge of both robots' latest models and holds categories of both;
3. kill -9 r1's classifier again during the run (fleet at rest): both views are the same fleet model (the
   merge of both robots' latest models) within 5 s of the restart, and no category is lost.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from common import schema
from common.config import Params
from common.launch import Launcher
from services.eval import fleet as fr

pytestmark = pytest.mark.timeout(240)

SPEED = 2.0  # simulated seconds per wall second
RUN_S = 120.0  # simulated seconds: ample for all tests; the fixture stops the run when they are done
CONVERGE_S = 5.0


@dataclass
class TwoRobots:
    procs: Launcher
    net: fr.FleetNet
    watch: fr.FleetWatch
    pipes: dict[str, fr.RobotPipeline]
    targets_gone_frame: int  # from this frame on no target is in sight of either robot

    def frame(self, robot: str) -> int:
        return int(self.watch.extra(robot, "sim").get("frame", -1))

    def restart_classifier(self, robot: str) -> float:
        """kill -9 the classifier of ``robot`` and start it again; the monotonic time of the restart."""
        self.procs.kill(f"{robot}-classifier")
        self.watch.forget(robot, "classifier")
        t = time.monotonic()
        self.pipes[robot].start_classifier()
        return t

    def views_agree(self) -> bool:
        return bool(fr.same_views(self.watch, ["r1", "r2"]))


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TwoRobots]:
    out = tmp_path_factory.mktemp("fleet-sharing")
    with Launcher(out / "logs", params=Params()) as procs:
        net = fr.FleetNet(out / "fleet", procs, ["r1", "r2"]).make()
        net.start_fleet_router()
        for r in net.robots:
            net.start_robot_router(r)
        # the laptop watches; its certificate may read the fleet, not write
        with net.laptop_session() as laptop, fr.FleetWatch(laptop, net.fleet, track_robots=("r1", "r2")) as watch:
            pipes = {r: fr.RobotPipeline(procs, r, net.endpoint(r), fr.FLEET_SCENARIOS[r], out / "state",
                                         net.fleet, speed=SPEED, lockstep=False, duration_s=RUN_S)
                     for r in net.robots}
            for p in pipes.values():
                p.start_services()
            for p in pipes.values():
                p.wait_services(laptop)
            for p in pipes.values():
                p.start_source()
            gone = fr.targets_gone_frame([fr.FLEET_SCENARIOS[r] for r in net.robots])
            yield TwoRobots(procs, net, watch, pipes, gone)


def _model(origin: str, seed: int, c: int = 3) -> schema.Model:
    w = np.random.default_rng(seed).uniform(0.0, 1.0, (c, 28))
    return schema.Model(robot=origin, seq=1, stamp=0.0, origin=origin, version=1, weights=w,
                        votes=np.arange(c, dtype=float), origins=[origin] * c)


def test_view_digest_is_the_set_of_origin_and_weights_whatever_the_order() -> None:
    from services.classifier.model import merge_models

    models = {"r1": _model("r1", 1), "r2": _model("r2", 2)}
    on_r1, on_r2 = merge_models(models, own="r1"), merge_models(models, own="r2")
    assert on_r1.origins != on_r2.origins  # each robot lists its own categories first
    assert on_r1.digest() == on_r2.digest()
    moved = dict(models, r2=_model("r2", 2))
    moved["r2"].weights[1, 5] -= 1e-9  # one weight of one category, a hair wider
    assert merge_models(moved, own="r2").digest() != on_r1.digest()
    relabelled = {"r1": models["r1"], "r3": _model("r3", 2)}  # the same weights, another origin
    assert merge_models(relabelled).digest() != on_r1.digest()
    assert merge_models({"r1": models["r1"]}).digest() != on_r1.digest()


def _contains(after: schema.Model, before: schema.Model) -> bool:
    """Every category of ``before`` is still in ``after`` at its index, at least as wide: Fuzzy ART's fast
    learning only ever widens a category's box (w ← I ∧ w), so a learned category never shrinks."""
    wb, wa = np.asarray(before.weights), np.asarray(after.weights)
    return bool(len(wa) >= len(wb) and np.all(wa[: len(wb)] <= wb) and after.origins[: len(wb)] == before.origins)


def test_classifier_killed_while_learning_comes_back_with_every_published_category(run: TwoRobots) -> None:
    w = run.watch
    run.procs.wait_for(lambda: all(w.view(r)[1].get(o, 0) >= 2 for r in ("r1", "r2") for o in ("r1", "r2"))
                       and min(run.frame("r1"), run.frame("r2")) >= 100, 60.0,
                       "both robots learning, each with categories of both")
    assert run.frame("r1") < run.targets_gone_frame - 100, "the pipelines were too slow to kill while learning"
    before = w.latest_model("r1")
    assert before is not None and len(before.votes) >= 2
    r2_view_before = w.view("r2")[1]

    t_restart = run.restart_classifier("r1")
    run.procs.wait_for(lambda: "r1" in w.alive_at, 30.0, "the restarted classifier is alive")
    back = w.alive_at["r1"]
    run.procs.wait_for(lambda: bool(w.models_since("r1", t_restart)), 10.0, "a model from the new r1")
    first_after = w.models_since("r1", t_restart)[0]
    assert first_after.version >= before.version
    assert _contains(first_after, before), "a category r1 had published was lost across kill -9"

    # both views hold both robots' categories again, with the counts of their latest models
    def counts_agree() -> bool:
        m1, m2 = w.latest_model("r1"), w.latest_model("r2")
        want = {"r1": len(m1.votes), "r2": len(m2.votes)} if m1 and m2 else None
        return w.view("r1")[1] == want and w.view("r2")[1] == want

    run.procs.wait_for(counts_agree, back + CONVERGE_S - time.monotonic(),
                       "within 5 s of the restart both views count the categories of both robots' models")
    assert all(w.view("r2")[1][o] >= n for o, n in r2_view_before.items()), "r2 lost categories"
    print(f"\nrestart while learning: alive {back - t_restart:.2f} s after the restart, counts agreed "
          f"{time.monotonic() - t_restart:.2f} s after it; r1 model v{before.version} -> v{first_after.version}")


def test_both_robots_end_with_the_same_fleet_view(run: TwoRobots) -> None:
    w = run.watch
    run.procs.wait_for(lambda: min(run.frame("r1"), run.frame("r2")) >= run.targets_gone_frame, 90.0,
                       "the corridor is empty")
    run.procs.wait_for(run.views_agree, 10.0, "the same fleet view on both robots")
    d1, per1 = w.view("r1")
    d2, per2 = w.view("r2")
    m1, m2 = w.latest_model("r1"), w.latest_model("r2")
    assert m1 is not None and m2 is not None
    assert d1 == d2 == w.expected_digest()
    assert per1 == per2 == {"r1": len(m1.votes), "r2": len(m2.votes)}
    assert per1["r1"] >= 2 and per1["r2"] >= 2, "each robot should have learned categories of its own"
    assert set(m1.origins) == {"r1"} and set(m2.origins) == {"r2"}, "a robot's own model holds only its own"
    for r in ("r1", "r2"):  # both pipelines really tracked the people they learned from
        assert "person" in w.first[r].tracked, f"{r} never confirmed a track on a person"
    run.procs.check()
    assert w.errors == 0, "the laptop could not decode what it received"


def test_views_converge_within_5_s_of_a_restart_and_no_learned_category_is_lost(run: TwoRobots) -> None:
    w = run.watch
    run.procs.wait_for(run.views_agree, 10.0, "the fleet at rest before the kill")
    before = {r: w.latest_model(r) for r in ("r1", "r2")}
    frame_before = run.frame("r1")

    t_restart = run.restart_classifier("r1")
    run.procs.wait_for(lambda: "r1" in w.alive_at, 30.0, "the restarted classifier is alive")
    back = w.alive_at["r1"]
    run.procs.wait_for(run.views_agree, back + CONVERGE_S - time.monotonic(),
                       "within 5 s of the restart the same fleet view on both robots")
    converged = time.monotonic()
    # the sim's frame comes in its stats, once a second: a restart that converges sooner is not yet in them
    run.procs.wait_for(lambda: run.frame("r1") > frame_before, 3.0, "the run went on: r1 kept scanning through "
                       "the restart")

    after = {r: w.latest_model(r) for r in ("r1", "r2")}
    for r in ("r1", "r2"):
        b, a = before[r], after[r]
        assert b is not None and a is not None
        # nothing learned is lost across the restart: every category is still there, at least as wide. (The
        # set is not always identical: a verified cluster of the static world, a phantom track, can still
        # widen a category at rest, more often under load; issue 20.)
        assert a.version >= b.version and _contains(a, b), f"{r} lost a category across the restart"
    print(f"\nrestart at rest: alive {back - t_restart:.2f} s after the restart, same views "
          f"{converged - back:.2f} s after that ({converged - t_restart:.2f} s after the restart)")

