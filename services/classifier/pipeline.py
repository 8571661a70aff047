"""The classifier stage (paper sections II–III), one scan at a time, messages in and out.

    on_moving(Moving k)   -> Clusters k:  forgetting tick, distance clusters, eq. 7 filter, 14 features,
                                          Fuzzy ART classification with the current (fleet) model, no
                                          learning; category and dominance (eq. 8) per cluster
    on_verified(Verified) -> None:        the clusters of scan ``scan_seq`` that the tracker verified are
                                          learned by Fuzzy ART and voted for; per-track histograms; where
                                          each category was seen (motion.py: moving or near-static tracks),
                                          and its clusters the tracker did not verify
    on_fleet_model(Model) -> bool:        another robot's model; the fleet view is re-merged (model.py)

A duplicated or late Moving (by its ``scan_seq``, common/scan_order.py) gives None and changes nothing. A
Moving whose moving points name beams outside its scan (:func:`check_moving`) is refused with a
``schema.SchemaError`` before it touches any state, so the same scan sent again intact is taken.

Learning changes only this robot's own model (at most 10 categories). Classification uses the fleet view:
the own categories first (so their numbers are the own model's), then the other robots' categories
(``model.merge_models``). Without other robots the view is the own model.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.blocks import row_blocks
from common.config import FuzzyARTParams, Params
from common.scan_order import DROPPED, RESTART, ScanOrder
from services.classifier.clustering import cluster_moving_points, select_clusters
from services.classifier.features import (
    N_FEATURES,
    align_previous_scan,
    compute_features,
    feature_bounds,
    neutral_mask,
    normalise_features,
    viewpoint_free_features,
)
from services.classifier.fuzzy_art import (
    FuzzyART,
    choice_and_match,
    complement_code,
    l1_rows,
)
from services.classifier.model import FleetModels, FleetView, check_model, check_origins, motion_of, unverified_of
from services.classifier.motion import MotionRecord
from services.classifier.voting import VotingVector, category_evidence, dominant_mask, fleet_evidence

F64 = NDArray[np.float64]
#: Per-track category histograms kept: this many times ``limits.max_tracks`` (the oldest tracks' go first).
HISTOGRAMS_PER_TRACK_LIMIT = 100


def classify_with(view_w: F64, view_norm: F64, x: F64, cfg: FuzzyARTParams) -> NDArray[np.int32]:
    """Fuzzy ART classification (no learning) of each row of normalised features against the view."""
    if len(view_w) == 0 or len(x) == 0:
        return np.full(len(x), -1, dtype=np.int32)
    out = np.empty(len(x), dtype=np.int32)
    for rows in row_blocks(len(x), view_w.size):  # (q, c, 2d) in bounded blocks (common.blocks)
        # clusters × categories: T, M of shape (q, c), the same arithmetic as FuzzyART.classify
        t, m = choice_and_match(complement_code(x[rows])[:, None, :], view_w[None], view_norm[None], cfg.alpha,
                                x.shape[1])
        passing = m >= cfg.rho
        best = np.argmax(np.where(passing, t, -np.inf), axis=1)  # largest T, lowest index on ties
        out[rows] = np.where(passing.any(axis=1), best, -1)
    return out


def check_moving(msg: schema.Moving) -> None:
    """Raise ``schema.SchemaError`` if a Moving cannot be clustered: a moving point's beam index outside
    [0, n) of its n-beam scan (the schema types ``beams`` as any int32; clustering and the features index
    ``ranges`` with it). The service runs this at decode (invalid input) and the stage at its entry, before
    the scan ordering and the forgetting tick."""
    beams = np.asarray(msg.beams)
    n = len(msg.ranges)
    if beams.size and (int(beams.min()) < 0 or int(beams.max()) >= n):
        bad = beams[(beams < 0) | (beams >= n)]
        raise schema.SchemaError(f"beams: {bad.size} of {beams.size} moving points name a beam outside the "
                                 f"scan's {n} (first {int(bad[0])})")


def origin_groups(origins: list[str]) -> NDArray[np.int64]:
    """The group of each category (n,): the index of its origin among the sorted distinct origins, what
    ``np.unique(origins, return_inverse=True)`` gives (by a dict: np.unique sorts an object array slowly)."""
    index = {o: i for i, o in enumerate(sorted(set(origins)))}
    return np.array([index[o] for o in origins], dtype=np.int64)


def marked_clusters(marked: NDArray[np.bool_], beams: NDArray[np.int64], offsets: NDArray[np.int64],
                    fraction: float) -> NDArray[np.bool_]:
    """Per cluster (q,): at least ``fraction`` (and some) of its points are on beams ``marked`` (n,)
    (``Moving.on_structure``); a beam beyond ``marked`` is not."""
    q = offsets.shape[0] - 1
    if q <= 0:
        return np.zeros(0, dtype=bool)
    hit = np.zeros(beams.shape[0], dtype=np.float64)
    inside = (beams >= 0) & (beams < marked.shape[0])
    hit[inside] = marked[beams[inside]]
    size = np.diff(offsets)
    count = np.add.reduceat(np.append(hit, 0.0), offsets[:-1])[:q] * (size > 0)
    return (count > 0) & (count >= fraction * np.maximum(size, 1))


class ClassifierStage:
    def __init__(self, params: Params | None = None, robot: str = "robot") -> None:
        self.params = params or Params()
        self.config = self.params.classifier
        self._bounds = feature_bounds(self.config.features)
        self._neutral_columns = neutral_mask(self.config.features).nonzero()[0]  # the features set to 0
        self.robot = robot
        self.art = FuzzyART.from_config(self.config.fuzzy_art, N_FEATURES)
        self.voting = VotingVector(self.config.voting)
        self.category_origins: list[str] = []
        lim, vote = self.params.limits, self.config.voting
        self.motion = self._motion_record()
        self.fleet = FleetModels(robot, N_FEATURES, max_categories=self.config.fuzzy_art.max_categories,
                                 votes_range=(vote.b_min, vote.b_max), max_robots=lim.max_fleet_robots,
                                 max_view=lim.max_categories, max_version=lim.max_model_version,
                                 max_epoch=lim.max_model_epoch, max_motion=self.config.motion.count_max)
        #: the own model's epoch (model.py): 0 until the service starts one (model.new_epoch) or a file is loaded
        self.epoch = 0
        self._version = 0
        self._seq = -1
        self._stamp = 0.0
        self._prev: schema.Moving | None = None
        # scan → (features, centres of gravity, own category of each cluster or −1: motion.py, unverified)
        self._history: OrderedDict[int, tuple[F64, F64, NDArray[np.int32]]] = OrderedDict()
        self._histograms: dict[int, NDArray[np.float64]] = {}
        self._view: FleetView | None = None
        self._view_norm = np.zeros(0)
        self._view_others: NDArray[np.bool_] = np.zeros(0, bool)  # view categories of other robots (fleet evidence)
        self._view_groups: NDArray[np.int64] | None = None  # origin of each view category (voting.per_origin)
        self.missing_verified = 0
        self.duplicate_verified = 0
        self.clusters_over_limit = 0  # clusters beyond limits.max_clusters in one scan, not published
        self._learned: set[int] = set()  # scans of the feature history already learned (a Verified counts once)
        self.order = ScanOrder(self.params.limits.max_late_frames)

    # ---- model

    @property
    def model_version(self) -> int:
        return self._version

    def _changed(self) -> None:
        self._version += 1
        self._view = None

    def _motion_record(self, counts: F64 | None = None, unverified: F64 | None = None) -> MotionRecord:
        return MotionRecord(self.config.motion, counts,
                            max_tracks=HISTOGRAMS_PER_TRACK_LIMIT * self.params.limits.max_tracks,
                            unverified=unverified)

    def model(self) -> schema.Model:
        c = self.art.n_categories
        self.voting.resize(c)
        self.motion.resize(c)
        return schema.Model(robot=self.robot, seq=self._version, stamp=self._stamp, origin=self.robot,
                            version=self._version, weights=self.art.weights.reshape(c, 2 * N_FEATURES),
                            votes=self.voting.b[:c].copy(), origins=list(self.category_origins),
                            iteration=self.voting.iteration, epoch=self.epoch, motion=self.motion.counts[:c].copy(),
                            unverified=self.motion.unverified[:c].copy())

    def load_model(self, msg: schema.Model) -> None:
        """Restore this robot's own model (e.g. from its file); ValueError if it is another robot's or out of
        bounds."""
        check_origins(msg, self.robot)
        check_model(msg, N_FEATURES, max_categories=self.config.fuzzy_art.max_categories,
                    votes_range=(self.config.voting.b_min, self.config.voting.b_max),
                    max_version=self.params.limits.max_model_version, max_epoch=self.params.limits.max_model_epoch,
                    max_motion=self.config.motion.count_max)
        self.art.set_weights(msg.weights)
        c = self.art.n_categories
        self.voting = VotingVector(self.config.voting, np.asarray(msg.votes, dtype=float), msg.iteration)
        self.motion = self._motion_record(motion_of(msg), unverified_of(msg))
        self.category_origins = list(msg.origins) if msg.origins else [msg.origin] * c
        self._version = int(msg.version)
        self.epoch = int(msg.epoch)
        self._stamp = float(msg.stamp)
        self._view = None

    def start_epoch(self, epoch: int) -> None:
        """Begin a new epoch of the own model (the service, when it starts without a model file)."""
        self.epoch = int(epoch)
        self._view = None

    def on_fleet_model(self, msg: schema.Model, sender: str | None = None) -> bool:
        """Merge the model robot ``sender`` published (None: its origin, in process); True if the fleet view
        changed. Raises ``FleetModelRefused`` (a ValueError) for a model that is not the sender's or is out of
        bounds (model.py)."""
        before = self.view()
        if not self.fleet.offer(msg, sender):
            return False
        self._view = None
        return not self.view().same_as(before)

    def view(self) -> FleetView:
        if self._view is None:
            self._view = self.fleet.view(self.model())
            self._view_norm = l1_rows(self._view.weights)
            self._view_others = np.array([o != self.robot for o in self._view.origins], dtype=bool)
            self._view_groups = (origin_groups(self._view.origins)
                                 if self.config.voting.per_origin and self._view.count else None)
        return self._view

    # ---- one iteration

    def on_moving(self, msg: schema.Moving) -> schema.Clusters | None:
        schema.check_bounds(msg, self.params.limits)  # LimitError before any work
        check_moving(msg)  # SchemaError before any work: nothing admitted, no forgetting tick
        verdict = self.order.admit(msg.scan_seq, msg.stamp)
        if verdict in DROPPED:
            return None  # a duplicated or late scan: its features and the forgetting tick are not done again
        if verdict == RESTART:  # the driver numbers scans anew: the feature history follows (scan_order.py)
            d = self.order.shift
            self._history = OrderedDict((k + d, x) for k, x in self._history.items())
            self._learned = {k + d for k in self._learned}
        cfg = self.config
        self._stamp = float(msg.stamp)
        if self.voting.tick():  # forgetting: one count every 10 iterations
            self._changed()
        ranges = np.asarray(msg.ranges, dtype=float)
        finite = ranges[np.isfinite(ranges)]
        no_return = max(self.params.scanner.max_range_m, float(finite.max()) if finite.size else 0.0)
        cs = cluster_moving_points(msg.points, msg.beams, ranges, no_return, cfg.clustering,
                                   angle_increment=float(msg.angle_increment))
        if cs.count > self.params.limits.max_clusters:  # what is published must fit the tracker's bound
            self.clusters_over_limit += cs.count - self.params.limits.max_clusters
            cs = select_clusters(cs.points, cs.beams, cs.offsets, np.arange(cs.count) < self.params.limits.max_clusters)
        prev_aligned = None
        dt = self.params.scanner.scan_period_s
        if self._prev is not None:
            p = self._prev
            prev_aligned = align_previous_scan(p.ranges, p.angle_min, p.angle_increment, p.pose, len(ranges),
                                               msg.angle_min, msg.angle_increment, msg.pose)
            if msg.stamp > p.stamp:
                dt = float(msg.stamp - p.stamp)
        raw = compute_features(cs.points, cs.offsets, cs.beams, ranges, msg.angle_min, msg.angle_increment,
                               prev_aligned, dt)
        if cfg.features.viewpoint_free:
            raw = viewpoint_free_features(raw, cs.offsets, cs.beams, ranges, msg.angle_increment)
        x = normalise_features(raw, self._bounds)
        if self._neutral_columns.size:
            x[:, self._neutral_columns] = 0.0
        view = self.view()
        category = classify_with(view.weights, self._view_norm, x, cfg.fuzzy_art)
        dominant = dominant_mask(view.votes, category, cfg.voting.dominance_margin, self._view_groups)
        evidence = category_evidence(view.votes, category, dominant, cfg.voting.mature_belief,
                                     cfg.voting.familiar_belief, view.motion, cfg.motion, self._view_groups)
        second = None
        if cfg.fleet.enabled and cfg.fleet.second_opinion and np.count_nonzero(self._view_others):
            theirs = np.flatnonzero(self._view_others)
            f = classify_with(view.weights[theirs], self._view_norm[theirs], x, cfg.fuzzy_art)
            second = np.where(f >= 0, theirs[np.maximum(f, 0)], -1)
        evidence = fleet_evidence(evidence, view.votes, category, self._view_others, view.motion, cfg.motion,
                                  cfg.fleet, cfg.voting.mature_belief, view.unverified, second)
        self._prev = msg
        own = np.where(category < self.art.n_categories, category, -1).astype(np.int32)  # own come first
        self._history[int(msg.scan_seq)] = (x, cs.cog, own)
        while len(self._history) > cfg.feature_history:
            old, _ = self._history.popitem(last=False)
            self._learned.discard(old)
        self._seq += 1
        on_structure = (None if msg.on_structure is None else
                        marked_clusters(np.asarray(msg.on_structure, dtype=bool), cs.beams, cs.offsets,
                                        self.params.background.static_memory.cluster_fraction))
        return schema.Clusters(
            robot=self.robot, seq=self._seq, stamp=float(msg.stamp), scan_seq=int(msg.scan_seq),
            pose=np.asarray(msg.pose, dtype=float), points=cs.points, offsets=cs.offsets.astype(np.int32),
            cog=cs.cog, features=x, category=category, dominant=dominant,
            beam_span=cs.beam_span.astype(np.int32), votes=view.votes.copy(), evidence=evidence,
            pose_sigma=None if msg.pose_sigma is None else np.asarray(msg.pose_sigma, dtype=float),
            on_structure=on_structure,
        )

    def on_verified(self, msg: schema.Verified) -> None:
        """Learn the verified clusters of scan ``msg.scan_seq`` and vote for their categories."""
        schema.check_bounds(msg, self.params.limits)
        seq = int(msg.scan_seq)
        if seq in self._learned:  # a duplicated Verified (a retransmission, a replay) is learned once
            self.duplicate_verified += 1
            return
        scan = self._history.get(seq)
        if scan is None:
            if len(msg.clusters):
                self.missing_verified += 1
            return
        x, cog, own = scan
        self._learned.add(seq)
        changed = False
        verified = np.zeros(len(x), bool)
        # Python ints (tolist), the rows by compress: what int() of each entry and boolean indexing give
        for idx, track in zip(np.asarray(msg.clusters).tolist(), np.asarray(msg.track_ids).tolist(), strict=True):
            if not 0 <= idx < len(x):
                continue
            verified[idx] = True
            c = self._learn(x[idx])
            self.voting.resize(self.art.n_categories)
            self.voting.vote(c)
            self.motion.add(track, c, cog[idx])
            changed = True
            h = self._histograms.get(track)
            if h is None:
                h = self._histograms[track] = np.zeros(self.config.fuzzy_art.max_categories)
            h[c] += 1.0
            if len(self._histograms) > HISTOGRAMS_PER_TRACK_LIMIT * self.params.limits.max_tracks:
                del self._histograms[next(iter(self._histograms))]  # the oldest track's: memory stays bounded
        if self.motion.add_unverified(own[~verified], cog.compress(~verified, axis=0), cog.compress(verified, axis=0)):
            changed = True
        if changed:
            self._changed()

    def _recyclable(self) -> int:
        """An own category whose belief has been forgotten to b_min, to give a new shape its place at the cap
        (the lowest such index), or -1."""
        if not self.config.fuzzy_art.recycle_forgotten:
            return -1
        c = self.art.n_categories
        self.voting.resize(c)
        idle = np.flatnonzero(self.voting.b[:c] <= self.config.voting.b_min)
        return int(idle[0]) if idle.size else -1

    def _learn(self, x: F64) -> int:
        """Fuzzy ART learning of one verified cluster; at the cap, a shape that fits no category takes the
        place of a forgotten one (fuzzy_art.py, the cap)."""
        c = self.art.learn(x, self._recyclable)
        if self.art.last_recycled:
            self.category_origins[c] = self.robot
            self.motion.reset(c)
        elif self.art.last_created:
            self.category_origins.append(self.robot)
        return c

    def track_histograms(self) -> dict[int, NDArray[np.float64]]:
        """Per-track counts of the categories its verified clusters were learned into (Fig. 3)."""
        return {k: v.copy() for k, v in self._histograms.items()}
