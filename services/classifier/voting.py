"""The voting vector B_vote(k) = {b_1 … b_r} of the paper (section III, eq. 8).

- b_j counts, from 0 to 50, how often a verified target was classified into category j (+1 each time).
- Category j is dominant when b_higher(k) − 15 ≤ b_j(k) ≤ b_higher(k) (eq. 8), b_higher the largest b.
- Forgetting: every 10 algorithm iterations all beliefs drop by one count, never below 0.

A cluster without a category (-1) is never dominant. With no votes at all (b_higher = 0), eq. 8 as
written makes every existing category dominant; that is kept (nothing has been ruled out yet).

What the votes say of a cluster, for the tracker's confirmation (:func:`category_evidence`): once the voting
vector is mature (b_higher ≥ ``mature_belief``), a cluster of a dominant category whose belief is at least
``familiar_belief`` is ``FAMILIAR`` (a shape that verified targets keep having), one of a category that
verified targets have voted for but that does not dominate (or dominates below ``familiar_belief``) is an
``OUTLIER`` (the paper's outlier clusters), and one that fits no category or is of a category nobody has
voted for is ``NOVEL`` (a shape never seen moving: the votes know shapes, and this is none of them). While
the voting vector is immature every cluster is ``UNFAMILIAR`` (nothing is known yet). A fleet view's votes
are those of the robots that learned them, so a robot that joins a fleet knows from its first frame which
shapes move.

Where a category was seen (motion.py, ``classifier.motion``) refines this once the vector is mature: a
cluster of a voted category whose verified clusters came mostly from near-static tracks is ``STATIC``
(seen on static structure: the robots' own false tracks), whatever its dominance; with
``moving_is_familiar`` a cluster of a category seen moving is ``FAMILIAR`` even when eq. 8 does not make it
dominant (its belief at least ``familiar_belief``). A category without a record (too few counted, or a
model from before the record) is judged by its votes alone, as above.

**A fleet view, per origin** (``classifier.voting.per_origin``): the view's votes are several robots'
voting vectors side by side. Eq. 8 and maturity are then taken within each origin robot's vector
(``groups``: the origin of each category), as that robot took them: b_higher is its robot's largest belief.
Over the whole view instead, a joining robot's own first categories (a few votes) are outliers against the
fleet's saturated beliefs (b_max) for as long as it takes its own votes to come within the margin of them,
and the outlier rule (off by default) never confirms them; per origin they are what they would be alone
(UNFAMILIAR while its own votes are immature). A cluster that fits no category is NOVEL once any origin's
vector is mature.

**Fleet evidence** (``classifier.fleet``): another robot's categories say what that robot learned, and only
that. A cluster of another origin's category is ``FLEET_MOVING`` when that robot's record has it seen moving
firmly (a share of at least ``fleet.moving_share`` from moving tracks, at least ``fleet.min_moving`` such
clusters) and its belief in that robot's votes is at least ``fleet.moving_belief``, and that robot's tracker
verified at least ``fleet.moving_verified_share`` of its classified clusters (motion.py, the unverified
counts: a phantom category is confirmed and "moving" now and then, but seen far more often unverified);
``FLEET_STATIC`` when the record has it mostly on near-static tracks (share below ``fleet.static_share``)
or its verified share is below ``fleet.static_verified_share`` (a shape of clutter); otherwise
``UNFAMILIAR`` (the other robot's word is not clear: neither its eq. 8 nor its maturity say anything about
this robot's targets). A cluster that fits no category, while some other origin's vector is mature, is
``FLEET_NOVEL`` (no robot of the fleet has learned this shape). With ``fleet.second_opinion`` a cluster
of one of the robot's own categories is also classified against the other robots' categories alone, and is
``FLEET_STATIC`` when the best of those is (a robot's own categories learned on its own phantoms are
"familiar" to it; the fleet may know that shape as clutter). Otherwise the robot's own categories are judged
as above, so a robot with no other robot's categories in its view gets exactly the evidence it gets alone,
and the tracker's ``fleet_*`` rules never apply to it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from common.config import FleetEvidenceParams, MotionParams, VotingParams
from common.schema import FAMILIAR, FLEET_MOVING, FLEET_NOVEL, FLEET_STATIC, NOVEL, OUTLIER, STATIC, UNFAMILIAR
from services.classifier.motion import MOVING, decided, moving_share, seen_moving, seen_static, verified_share

F64 = NDArray[np.float64]


def higher_belief(votes: F64, groups: NDArray[np.integer] | None = None) -> F64:
    """b_higher for each category (c,): the largest belief of the whole vector, or (``groups``: a group number
    per category, e.g. its origin robot) of the category's group."""
    b = np.asarray(votes, dtype=float)
    if groups is None or b.size == 0:
        return np.full(b.shape, b.max() if b.size else 0.0)
    g = np.asarray(groups, dtype=np.int64)
    top = np.full(int(g.max()) + 1, -np.inf)
    np.maximum.at(top, g, b)
    return np.asarray(top[g])


def dominant_mask(votes: F64, categories: NDArray[np.integer], margin: float = 15.0,
                  groups: NDArray[np.integer] | None = None) -> NDArray[np.bool_]:
    """Eq. 8 for each cluster's category: b_higher − margin ≤ b_c ≤ b_higher (b_higher of its group when
    ``groups`` is given, :func:`higher_belief`); False for c = -1."""
    b = np.asarray(votes, dtype=float)
    c = np.asarray(categories, dtype=np.int64)
    if b.size == 0:
        return np.zeros(c.shape, dtype=bool)
    known = (c >= 0) & (c < b.size)
    at = np.where(known, c, 0)
    b_higher = higher_belief(b, groups)[at]
    bc = b[at]
    return known & (bc >= b_higher - margin) & (bc <= b_higher)


def category_evidence(votes: F64, categories: NDArray[np.integer], dominant: NDArray[np.bool_],
                      mature_belief: float, familiar_belief: float = 0.0, motion: F64 | None = None,
                      motion_cfg: MotionParams | None = None, groups: NDArray[np.integer] | None = None
                      ) -> NDArray[np.int8]:
    """FAMILIAR, UNFAMILIAR, OUTLIER, NOVEL or STATIC for each cluster (module docstring); ``motion``: the
    (c, 2) record of where each category was seen (motion.py), None: none; ``groups``: the origin of each
    category, for maturity per origin (None: of the whole vector)."""
    b = np.asarray(votes, dtype=float)
    c = np.asarray(categories, dtype=np.int64)
    out = np.full(c.shape, UNFAMILIAR, dtype=np.int8)
    if b.size == 0 or b.max() < mature_belief:
        return out
    known = (c >= 0) & (c < b.size)
    at = np.where(known, c, 0)
    bc = np.where(known, b[at], 0.0)
    voted = known & (bc > 0)
    immature = known & (higher_belief(b, groups)[at] < mature_belief)  # its origin's votes know nothing yet
    familiar = np.asarray(dominant, dtype=bool) & known & (bc >= familiar_belief)
    static = np.zeros(c.shape, dtype=bool)
    if motion is not None and motion_cfg is not None and b.size:
        record = _record(motion, b.size)
        static = voted & seen_static(record, motion_cfg)[at]
        if motion_cfg.moving_is_familiar:
            familiar |= voted & seen_moving(record, motion_cfg)[at] & (bc >= familiar_belief)
    out[~voted] = NOVEL
    out[voted & ~familiar] = OUTLIER
    out[familiar] = FAMILIAR
    out[static] = STATIC
    out[immature] = UNFAMILIAR
    return out


def _record(motion: F64 | None, c: int) -> F64:
    """The (c, 2) motion record of the c categories of a vector: ``motion`` cut or padded with empty rows
    (a category the record does not cover yet is not counted), zeros for None."""
    record = np.zeros((0, 2)) if motion is None else np.asarray(motion, dtype=float).reshape(-1, 2)[:c]
    return record if len(record) == c else np.concatenate([record, np.zeros((c - len(record), 2))])


def fleet_evidence(evidence: NDArray[np.int8], votes: F64, categories: NDArray[np.integer],
                   others: NDArray[np.bool_], motion: F64 | None, motion_cfg: MotionParams,
                   cfg: FleetEvidenceParams, mature_belief: float = 15.0, unverified: F64 | None = None,
                   fleet_categories: NDArray[np.integer] | None = None) -> NDArray[np.int8]:
    """``evidence`` (of :func:`category_evidence`) with the fleet's word on clusters of other robots'
    categories (``others``: per view category, True when another robot created it) and on clusters that fit
    no category of a view with another robot's mature votes (module docstring, "Fleet evidence");
    ``unverified``: the view's unverified counts (c,) (None: none counted); ``fleet_categories``: each
    cluster's best category among the other robots' alone (view indices, −1: none; ``fleet.second_opinion``),
    so that a cluster of an own category whose best fleet category is FLEET_STATIC is FLEET_STATIC. Unchanged
    when ``others`` holds no True or ``cfg.enabled`` is off."""
    out = np.asarray(evidence, dtype=np.int8).copy()
    b = np.asarray(votes, dtype=float)
    fleet = np.asarray(others, dtype=bool).reshape(-1)[:b.size]
    if not cfg.enabled or not np.count_nonzero(fleet):
        return out
    c = np.asarray(categories, dtype=np.int64)
    known = (c >= 0) & (c < b.size)
    at = np.where(known, c, 0)
    theirs = known & fleet[at]
    record = _record(motion, b.size)
    counted, share = decided(record, motion_cfg), moving_share(record)
    unv = np.zeros(b.size) if unverified is None else np.asarray(unverified, dtype=float).reshape(-1)[:b.size]
    ver = verified_share(record, np.concatenate([unv, np.zeros(b.size - len(unv))]))
    moving = (counted & (share >= cfg.moving_share) & (record[:, MOVING] >= cfg.min_moving) & (b >= cfg.moving_belief)
              & (ver >= cfg.moving_verified_share))
    static = counted & ((share < cfg.static_share) | (ver < cfg.static_verified_share))
    out[theirs] = UNFAMILIAR
    out[theirs & moving[at]] = FLEET_MOVING
    out[theirs & static[at]] = FLEET_STATIC
    if fleet_categories is not None:
        f = np.asarray(fleet_categories, dtype=np.int64).reshape(c.shape)
        fk = (f >= 0) & (f < b.size)
        fat = np.where(fk, f, 0)
        out[known & ~theirs & fk & fleet[fat] & static[fat]] = FLEET_STATIC
    mature_other = bool(np.count_nonzero(b[fleet] >= mature_belief))
    if mature_other:
        out[~known] = FLEET_NOVEL
    return out


class VotingVector:
    """Beliefs per category with saturation and the forgetting factor."""

    def __init__(self, config: VotingParams | None = None, votes: F64 | None = None,
                 iteration: int = 0) -> None:
        self.config = config or VotingParams()
        self.b = np.zeros(0) if votes is None else np.asarray(votes, dtype=float).copy()
        self.iteration = int(iteration)

    def resize(self, n: int) -> None:
        """Make room for ``n`` categories (new categories start at b_min)."""
        if n > self.b.size:
            self.b = np.concatenate([self.b, np.full(n - self.b.size, self.config.b_min)])

    def vote(self, category: int) -> bool:
        """+1 for a verified target classified into ``category``, saturating at b_max. True if b changed."""
        if category < 0:
            return False
        self.resize(category + 1)
        old = self.b[category]
        self.b[category] = min(old + 1.0, self.config.b_max)
        return bool(self.b[category] != old)

    def tick(self) -> bool:
        """One algorithm iteration; every ``forget_every``-th forgets one count. True if b changed."""
        self.iteration += 1
        if self.iteration % self.config.forget_every != 0 or self.b.size == 0:
            return False
        old = self.b.copy()
        self.b = np.maximum(self.b - self.config.forget_amount, self.config.b_min)
        return bool(np.any(self.b != old))

    def dominant(self, categories: NDArray[np.integer]) -> NDArray[np.bool_]:
        return dominant_mask(self.b, categories, self.config.dominance_margin)
