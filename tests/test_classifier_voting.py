"""The voting vector (eq. 8): dominance margin, forgetting rate, saturation."""

from __future__ import annotations

import numpy as np

from services.classifier.voting import VotingVector, dominant_mask


def test_dominance_margin_eq8() -> None:
    votes = np.array([40.0, 25.0, 24.0, 0.0, 39.0])
    cats = np.array([0, 1, 2, 3, 4, -1])
    np.testing.assert_array_equal(dominant_mask(votes, cats), [True, True, False, False, True, False])
    # the margin is inclusive on both ends: b_max − 15 ≤ b ≤ b_max
    assert dominant_mask(np.array([15.0, 0.0]), np.array([1]))[0]
    assert not dominant_mask(np.array([15.5, 0.0]), np.array([1]))[0]
    assert not dominant_mask(np.zeros(0), np.array([0]))[0]  # no categories, nothing dominant


def test_saturation_at_50() -> None:
    v = VotingVector()
    changed = [v.vote(2) for _ in range(60)]
    assert v.b.tolist() == [0.0, 0.0, 50.0]
    assert sum(changed) == 50 and not changed[-1]
    assert not v.vote(-1)


def test_forgetting_one_count_per_ten_iterations_floor_zero() -> None:
    v = VotingVector()
    for _ in range(5):
        v.vote(0)
    for _ in range(20):
        v.vote(1)
    history = []
    for _ in range(100):
        v.tick()
        history.append(v.b.copy())
    h = np.array(history)
    # after 10·k iterations both lost k counts; between multiples of 10 nothing changes
    np.testing.assert_array_equal(h[9], [4, 19])
    np.testing.assert_array_equal(h[18], [4, 19])
    np.testing.assert_array_equal(h[19], [3, 18])
    np.testing.assert_array_equal(h[49], [0, 15])
    np.testing.assert_array_equal(h[99], [0, 10])
    assert h.min() == 0.0


def test_dominance_follows_votes_and_forgetting() -> None:
    v = VotingVector()
    for _ in range(30):
        v.vote(0)
    for _ in range(14):
        v.vote(1)
    assert v.dominant(np.array([0, 1])).tolist() == [True, False]
    for _ in range(150):  # 15 counts forgotten: b0 = 15, b1 = 0, margin 15 -> both dominant
        v.tick()
    assert v.b.tolist() == [15.0, 0.0]
    assert v.dominant(np.array([0, 1])).tolist() == [True, True]


def test_category_evidence_familiar_novel_outlier() -> None:
    from common.schema import FAMILIAR, NOVEL, OUTLIER, UNFAMILIAR
    from services.classifier.voting import category_evidence

    votes = np.array([30.0, 12.0, 0.0])
    cats = np.array([0, 1, -1, 2, 5])  # dominant, voted but not dominant, fits none, never voted, unknown index
    dom = dominant_mask(votes, cats)
    # a mature vector knows which shapes move: what fits none of them, or only a category nobody voted for
    # (never seen moving), is novel
    assert category_evidence(votes, cats, dom, 15.0).tolist() == [FAMILIAR, OUTLIER, NOVEL, NOVEL, NOVEL]
    # a dominant category below the belief threshold is not familiar: the votes have not seen it often enough
    assert category_evidence(votes, cats, dom, 15.0, familiar_belief=31.0).tolist() == [OUTLIER, OUTLIER, NOVEL,
                                                                                         NOVEL, NOVEL]
    # an immature voting vector (b_higher < 15) says nothing yet: everything is unfamiliar
    assert category_evidence(votes, cats, dom, 31.0).tolist() == [UNFAMILIAR] * 5
    assert category_evidence(np.zeros(0), cats, np.zeros(5, bool), 15.0).tolist() == [UNFAMILIAR] * 5


def test_where_a_category_was_seen_makes_its_clusters_static_or_familiar() -> None:
    """The motion record (motion.py): a voted category whose verified clusters came (almost) only from
    near-static tracks is STATIC whatever its dominance; with moving_is_familiar one seen moving is FAMILIAR
    though eq. 8 does not make it dominant; too few counted, or no record: the votes alone decide."""
    from common.config import MotionParams
    from common.schema import FAMILIAR, NOVEL, OUTLIER, STATIC
    from services.classifier.voting import category_evidence

    votes = np.array([50.0, 50.0, 20.0, 20.0, 0.0])
    cats = np.array([0, 1, 2, 3, 4, -1])
    dom = dominant_mask(votes, cats)
    assert dom.tolist() == [True, True, False, False, False, False]
    motion = np.array([[2.0, 60.0],  # dominant, seen only on static structure
                       [3.0, 4.0],  # dominant, too few counted (min_count 10): no say
                       [40.0, 5.0],  # not dominant, seen moving
                       [9.0, 11.0],  # not dominant, neither (a share of 0.45)
                       [30.0, 0.0]])  # never voted for (forgotten): novel, whatever its record
    cfg = MotionParams()
    assert category_evidence(votes, cats, dom, 15.0).tolist() == [FAMILIAR, FAMILIAR, OUTLIER, OUTLIER, NOVEL,
                                                                  NOVEL]
    assert category_evidence(votes, cats, dom, 15.0, motion=motion, motion_cfg=cfg).tolist() == [
        STATIC, FAMILIAR, OUTLIER, OUTLIER, NOVEL, NOVEL]
    familiar = MotionParams(moving_is_familiar=True)
    assert category_evidence(votes, cats, dom, 15.0, motion=motion, motion_cfg=familiar).tolist() == [
        STATIC, FAMILIAR, FAMILIAR, OUTLIER, NOVEL, NOVEL]
    # the belief threshold still holds for a category seen moving
    assert category_evidence(votes, cats, dom, 15.0, familiar_belief=30.0, motion=motion,
                             motion_cfg=familiar)[2] == OUTLIER


def test_eq8_and_maturity_per_origin_of_a_fleet_view() -> None:
    """A fleet view holds the fleet's saturated votes (robot a, 50) beside a joining robot's own first
    categories (b, 3 and 1 votes): over the whole view b's are outliers (and never confirmed by default);
    per origin b's vector is immature, so its clusters are UNFAMILIAR as they would be alone, and a's
    categories keep their own dominance."""
    from common.schema import FAMILIAR, NOVEL, OUTLIER, UNFAMILIAR
    from services.classifier.voting import category_evidence, higher_belief

    votes = np.array([3.0, 1.0, 50.0, 20.0])  # b's own first, then a's
    groups = np.array([0, 0, 1, 1])
    cats = np.array([0, 1, 2, 3, -1])
    assert higher_belief(votes, groups).tolist() == [3.0, 3.0, 50.0, 50.0]
    whole = dominant_mask(votes, cats)
    assert category_evidence(votes, cats, whole, 15.0).tolist() == [OUTLIER, OUTLIER, FAMILIAR, OUTLIER, NOVEL]
    per = dominant_mask(votes, cats, groups=groups)
    assert per.tolist() == [True, True, True, False, False]
    assert category_evidence(votes, cats, per, 15.0, groups=groups).tolist() == [UNFAMILIAR, UNFAMILIAR,
                                                                                 FAMILIAR, OUTLIER, NOVEL]
    # once b's own votes are mature its categories are judged within its own vector
    votes[0] = 20.0
    per = dominant_mask(votes, cats, groups=groups)
    assert category_evidence(votes, cats, per, 15.0, groups=groups).tolist() == [FAMILIAR, OUTLIER, FAMILIAR,
                                                                                 OUTLIER, NOVEL]


def test_fleet_evidence_judges_only_other_robots_categories() -> None:
    """classifier.fleet (voting.py, "Fleet evidence"): in a view of the own robot's categories (0, 1) and
    another robot's (2–5), a cluster of the other's category seen moving firmly with belief is FLEET_MOVING,
    one seen on static structure FLEET_STATIC, one whose record or belief says too little UNFAMILIAR, and one
    that fits no category FLEET_NOVEL (the other robot's votes are mature); the own categories keep what
    category_evidence said, and with no other robot's category nothing changes."""
    from common.config import FleetEvidenceParams, MotionParams
    from common.schema import FAMILIAR, FLEET_MOVING, FLEET_NOVEL, FLEET_STATIC, NOVEL, OUTLIER, STATIC, UNFAMILIAR
    from services.classifier.voting import category_evidence, fleet_evidence

    votes = np.array([50.0, 50.0, 40.0, 40.0, 40.0, 5.0])
    motion = np.array([[2.0, 60.0], [80.0, 0.0],  # own: seen static, seen moving
                       [60.0, 5.0],  # theirs: moving firmly (share 0.92, 60 ≥ 30)
                       [3.0, 40.0],  # theirs: static (share 0.07)
                       [20.0, 2.0],  # theirs: moving, but only 20 moving clusters counted (< 30)
                       [60.0, 0.0]])  # theirs: moving, but belief 5 (< 15)
    others = np.array([False, False, True, True, True, True])
    groups = others.astype(np.int64)
    cats = np.array([0, 1, 2, 3, 4, 5, -1])
    dom = dominant_mask(votes, cats, groups=groups)
    mcfg, fcfg = MotionParams(), FleetEvidenceParams()
    base = category_evidence(votes, cats, dom, 15.0, motion=motion, motion_cfg=mcfg, groups=groups)
    assert base.tolist() == [STATIC, FAMILIAR, FAMILIAR, STATIC, FAMILIAR, OUTLIER, NOVEL]
    out = fleet_evidence(base, votes, cats, others, motion, mcfg, fcfg)
    assert out.tolist() == [STATIC, FAMILIAR, FLEET_MOVING, FLEET_STATIC, UNFAMILIAR, UNFAMILIAR, FLEET_NOVEL]
    # no other robot's category, or the fleet evidence off: what category_evidence said
    assert fleet_evidence(base, votes, cats, np.zeros(6, bool), motion, mcfg, fcfg).tolist() == base.tolist()
    off = FleetEvidenceParams(enabled=False)
    assert fleet_evidence(base, votes, cats, others, motion, mcfg, off).tolist() == base.tolist()
    # the other robot's votes immature: a cluster that fits nothing is not the fleet's to judge
    young = np.array([50.0, 50.0, 10.0, 10.0, 10.0, 5.0])
    assert fleet_evidence(base, young, cats, others, motion, mcfg, fcfg)[-1] == NOVEL


def test_fleet_evidence_weighs_the_clusters_the_other_robots_tracker_never_verified() -> None:
    """classifier.fleet.moving_verified_share / static_verified_share (motion.py, the unverified counts):
    another robot's category seen moving firmly with belief, whose clusters that robot's tracker verified
    mostly (share 0.95), stays FLEET_MOVING; one with the same verified record but seen ten times as often
    unverified (share 0.09: a phantom's shape, confirmed now and then) is not FLEET_MOVING but FLEET_STATIC;
    one verified half the time is UNFAMILIAR. The own categories keep what category_evidence said whatever
    their unverified counts, and without the counts (a model from before them) nothing changes."""
    from common.config import FleetEvidenceParams, MotionParams
    from common.schema import FAMILIAR, FLEET_MOVING, FLEET_STATIC, UNFAMILIAR
    from services.classifier.voting import category_evidence, fleet_evidence

    votes = np.array([50.0, 40.0, 40.0, 40.0])
    motion = np.array([[80.0, 0.0], [60.0, 5.0], [60.0, 5.0], [60.0, 5.0]])
    unverified = np.array([5000.0, 3.0, 650.0, 65.0])
    others = np.array([False, True, True, True])
    cats = np.array([0, 1, 2, 3])
    groups = others.astype(np.int64)
    mcfg = MotionParams()
    fcfg = FleetEvidenceParams(moving_verified_share=0.6, static_verified_share=0.3)
    base = category_evidence(votes, cats, dominant_mask(votes, cats, groups=groups), 15.0, motion=motion,
                             motion_cfg=mcfg, groups=groups)
    out = fleet_evidence(base, votes, cats, others, motion, mcfg, fcfg, unverified=unverified)
    assert out.tolist() == [FAMILIAR, FLEET_MOVING, FLEET_STATIC, UNFAMILIAR]
    assert fleet_evidence(base, votes, cats, others, motion, mcfg, fcfg).tolist() == [FAMILIAR] + [FLEET_MOVING] * 3
    # by default the verified shares are not asked (docs/fleet.md: what they cost B's targets)
    default = FleetEvidenceParams()
    assert (default.moving_verified_share, default.static_verified_share) == (0.0, 0.0)
    assert fleet_evidence(base, votes, cats, others, motion, mcfg, default, unverified=unverified).tolist() == (
        [FAMILIAR] + [FLEET_MOVING] * 3)


def test_origin_groups_are_the_inverse_of_np_unique_over_the_origins() -> None:
    from services.classifier.pipeline import origin_groups

    rng = np.random.default_rng(3)
    names = ["r1", "r10", "r2", "Robot", "robot-b", "a", "Z", ""]
    for n in (1, 2, 5, 30):
        for _ in range(20):
            origins = [names[i] for i in rng.integers(0, len(names), n)]
            groups = origin_groups(origins)
            expected = np.unique(np.asarray(origins, dtype=object), return_inverse=True)[1].astype(np.int64)
            assert groups.dtype == np.int64 and groups.tolist() == expected.reshape(-1).tolist()
