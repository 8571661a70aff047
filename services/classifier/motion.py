"""Where a category was seen: per category, how many of its verified clusters came from moving tracks and how
many from near-static ones (``classifier.motion``, issue 18).

The votes (voting.py) say how often verified targets fell into a category, not what those targets did: a
category learned from the robot's own false tracks on static structure (a wall end, a door frame that a
pose error makes seem to move) has votes like one learned from people. This record tells them apart, and
it travels with the model (``Model.motion``), so a robot that joins a fleet knows which of the fleet's
categories were seen moving.

**A track's kind**, from its world-frame displacement (the tracker's frame: the clusters' centres of gravity
of one robot are in it): a verified track is *undecided* until either its verified cluster has come at
least ``moving_displacement_m`` from its first verified one (it is *moving*) or it has had ``static_after``
verified clusters without (it is *near-static*). Its clusters' categories wait while it is undecided and
are counted for its kind at the decision; later ones are counted at once. A near-static track that later
moves that far becomes moving: its later clusters count as moving, the earlier ones stay counted as static.
A track deleted while undecided counts nothing. (A confirmed track already moved at least its rule's
``min_displacement_m`` since its birth; a walking person covers ``moving_displacement_m`` = 1 m in about a
second, a false track on static structure wanders within the structure's extent.)

**The counts** ``(c, 2)``: column 0 moving, column 1 near-static. When a category's sum would exceed
``count_max`` both are scaled down together (the share stays, the record stays bounded). A recycled category
(fuzzy_art.py, the cap) is a new shape: its row starts again at 0. A category's record says something once
``min_count`` clusters are counted: it was *seen moving* when the moving share is at least
``moving_share``, *seen on static structure* when it is below ``static_share`` (:func:`seen_moving`,
:func:`seen_static`); in between (people who also stand, say) neither. A person standing for the
``static_after`` clusters (4 s by default) counts as near-static: the share, not a single track, decides.

**The clusters the tracker never verified** (``unverified``, (c,)): the verified counts above say what the
robot's *confirmed* tracks did, and a phantom that drifts with the pose error is confirmed and "moving" like
a person. What tells them apart is what the tracker did with the rest of the category's clusters: a shape
of people is verified nearly whenever it is seen (its tracks are confirmed within a few frames and live on),
a shape of static structure is seen over and over and almost never verified (its tentative tracks are
rejected by the motion and pose-error rules and deleted without travelling), the few phantoms that pass
being the exception. So each cluster of a scan that the tracker did not verify, classified into one of the
robot's own categories, counts one for that category, unless it lies within ``unverified_near_m`` of a
verified cluster of the same scan (a leg of a verified person, a split cluster: part of a verified target).
The *verified share* of a category is verified / (verified + unverified) (:func:`verified_share`). It is
bounded like the verified counts: scaled down with them, and kept at most ``count_max`` on its own. Only
the fleet's word (voting.py, ``fleet_evidence``) reads it: a robot's judgement of its own categories, and so
a lone robot's tracks, do not depend on it.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from common.config import MotionParams

F64 = NDArray[np.float64]
MOVING, NEAR_STATIC, UNDECIDED = 0, 1, -1


def decided(counts: F64, cfg: MotionParams) -> NDArray[np.bool_]:
    """Categories (rows of ``counts``) whose record says something: at least ``min_count`` counted, and some."""
    total = np.asarray(counts, dtype=float).reshape(-1, 2).sum(axis=1)
    return (total >= cfg.min_count) & (total > 0.0)


def moving_share(counts: F64) -> F64:
    """Share of each category's counted clusters that came from moving tracks (0 when none is counted)."""
    c = np.asarray(counts, dtype=float).reshape(-1, 2)
    total = c.sum(axis=1)
    return np.divide(c[:, MOVING], total, out=np.zeros(len(c)), where=total > 0.0)


def seen_moving(counts: F64, cfg: MotionParams) -> NDArray[np.bool_]:
    return decided(counts, cfg) & (moving_share(counts) >= cfg.moving_share)


def seen_static(counts: F64, cfg: MotionParams) -> NDArray[np.bool_]:
    return decided(counts, cfg) & (moving_share(counts) < cfg.static_share)


def verified_share(counts: F64, unverified: F64) -> F64:
    """Share of each category's classified clusters that the tracker verified (module docstring): verified
    / (verified + unverified), 1 when nothing is counted (no word against it)."""
    verified = np.asarray(counts, dtype=float).reshape(-1, 2).sum(axis=1)
    total = verified + np.asarray(unverified, dtype=float).reshape(-1)
    return np.divide(verified, total, out=np.ones(len(total)), where=total > 0.0)


@dataclass
class _Track:
    first: F64  # (2,) its first verified cluster's centre of gravity
    clusters: int = 0
    kind: int = UNDECIDED
    pending: list[int] = field(default_factory=list)  # categories of its clusters while undecided


class MotionRecord:
    """The counts of one robot's own categories (verified ``counts`` (c, 2) and ``unverified`` (c,)) and the
    verified tracks being decided (at most ``max_tracks`` of them: the oldest go first, so memory stays
    bounded)."""

    def __init__(self, cfg: MotionParams | None = None, counts: F64 | None = None, max_tracks: int = 100_000,
                 unverified: F64 | None = None) -> None:
        self.cfg = cfg or MotionParams()
        self.counts = np.zeros((0, 2)) if counts is None else np.asarray(counts, dtype=float).reshape(-1, 2).copy()
        self.unverified = np.zeros(len(self.counts))
        if unverified is not None:
            u = np.asarray(unverified, dtype=float).reshape(-1)[:len(self.counts)]
            self.unverified[:len(u)] = u
        self.max_tracks = max_tracks
        self._tracks: OrderedDict[int, _Track] = OrderedDict()

    def resize(self, n: int) -> None:
        """Make room for ``n`` categories (new ones start at 0, 0 and 0 unverified)."""
        if n > len(self.counts):
            self.counts = np.concatenate([self.counts, np.zeros((n - len(self.counts), 2))])
        if n > len(self.unverified):
            self.unverified = np.concatenate([self.unverified, np.zeros(n - len(self.unverified))])

    def reset(self, category: int) -> None:
        """A recycled category: a new shape, nothing counted yet (pending clusters of it are dropped too)."""
        self.resize(category + 1)
        self.counts[category] = 0.0
        self.unverified[category] = 0.0
        for t in self._tracks.values():
            t.pending = [c for c in t.pending if c != category]

    def add(self, track: int, category: int, cog: F64) -> bool:
        """A verified cluster of ``track`` learned into ``category`` at ``cog`` (world frame). True if a count
        changed."""
        if category < 0:
            return False
        t = self._tracks.get(track)
        if t is None:
            t = self._tracks[track] = _Track(np.asarray(cog, dtype=float).copy())
            if len(self._tracks) > self.max_tracks:
                self._tracks.popitem(last=False)
        t.clusters += 1
        d = np.asarray(cog, dtype=float) - t.first
        moved = float(np.hypot(d[0], d[1])) >= self.cfg.moving_displacement_m
        if t.kind != MOVING and moved:
            t.kind = MOVING
        elif t.kind == UNDECIDED and t.clusters >= self.cfg.static_after:
            t.kind = NEAR_STATIC
        if t.kind == UNDECIDED:
            t.pending.append(category)
            return False
        for c in [*t.pending, category]:
            self._count(c, t.kind)
        t.pending = []
        return True

    def add_unverified(self, categories: NDArray[np.integer], cog: F64, verified_cog: F64) -> bool:
        """The clusters of one scan that the tracker did not verify: ``categories`` (n,) (−1: none of the own
        categories) at ``cog`` (n, 2), the scan's verified clusters at ``verified_cog`` (v, 2). True if a
        count changed."""
        c = np.asarray(categories, dtype=np.int64).reshape(-1)
        keep = c >= 0
        if np.count_nonzero(keep) and len(verified_cog):
            d = np.hypot(*(np.asarray(cog, dtype=float)[:, None, :] - np.asarray(verified_cog, dtype=float)[None]
                           ).transpose(2, 0, 1))
            keep &= d.min(axis=1) > self.cfg.unverified_near_m
        if not np.count_nonzero(keep):
            return False
        self.resize(int(c[keep].max()) + 1)
        np.add.at(self.unverified, c[keep], 1.0)
        np.minimum(self.unverified, self.cfg.count_max, out=self.unverified)
        return True

    def _count(self, category: int, kind: int) -> None:
        self.resize(category + 1)
        row = self.counts[category]
        row[kind] += 1.0
        total = float(row[0]) + float(row[1])  # row.sum() of the two
        if total > self.cfg.count_max:
            self.unverified[category] *= self.cfg.count_max / total
            row *= self.cfg.count_max / total
