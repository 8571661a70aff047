"""Track management rules that are easiest to check on a hand-made track table."""

from __future__ import annotations

import numpy as np

from common.config import ManagementParams
from services.tracker import imm, management


def _table(xy: list[tuple[float, float]], confirmed: list[bool], misses: list[int]) -> management.TrackTable:
    cfg = ManagementParams()
    z = np.asarray(xy, float)
    t = management.new_tracks(z, 1, 0.0, np.array([0.5, 0.5]), 0.06, np.zeros(len(xy), np.int64),
                              np.ones(len(xy), bool), cfg)
    t.confirmed = np.asarray(confirmed)
    t.misses = np.asarray(misses, np.int64)
    return t


def _delete(t: management.TrackTable) -> list[bool]:
    xbar, Pbar = imm.combine(t.x, t.P, t.mu)
    return management.to_delete(t, xbar, Pbar, ManagementParams()).tolist()


def test_coalesced_confirmed_tracks_keep_the_older_or_the_one_that_sees_the_target() -> None:
    # ids 1, 2 on one target (0.1 m apart), id 3 alone: the younger duplicate goes
    assert _delete(_table([(0.0, 0.0), (0.1, 0.0), (2.0, 0.0)], [True, True, True], [0, 0, 0])) == [
        False, True, False]
    # the older one is coasting (3 misses), the younger sees the target: the coasting one goes
    assert _delete(_table([(0.0, 0.0), (0.1, 0.0)], [True, True], [3, 0])) == [True, False]
    # farther apart than merge_distance (0.3 m): two targets, both kept
    assert _delete(_table([(0.0, 0.0), (0.35, 0.0)], [True, True], [0, 0])) == [False, False]
    # a tentative track near a confirmed one goes, whatever its id (the rule that was there before)
    assert _delete(_table([(0.0, 0.0), (0.1, 0.0)], [False, True], [0, 0])) == [True, False]
