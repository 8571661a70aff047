"""Track ids reserved in the tracker's state file (services/tracker/track_ids.py) and the stage's cap."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.tracker.pipeline import TrackerStage
from services.tracker.track_ids import ID_MAX, TrackIdFileError, TrackIdReservation, TrackIdStore
from tests.test_tracker_pipeline import clusters


def test_reservations_are_durable_and_a_restart_starts_beyond_them(tmp_path: Path) -> None:
    store = TrackIdStore(tmp_path / "r1" / "track-ids.json", "r1")
    ids = TrackIdReservation(store, block=100, headroom=10)
    assert ids.first_id() == 1  # no file: from 1, as the in-process chain
    assert ids.reserve(1) == (1, 111) and store.load() == 111
    assert not ids.needs(100) and ids.needs(102)  # fewer than headroom left
    assert ids.reserve(102) == (102, 212)
    again = TrackIdReservation(TrackIdStore(store.path, "r1"), block=100, headroom=10)
    assert again.first_id() == 212  # after a restart: beyond every id that may have been issued
    # the int32 range used up: a new cycle at 1
    assert ids.reserve(ID_MAX - 50) == (1, 111) and ids.wrapped == 1


@pytest.mark.parametrize("content", ["{", json.dumps({"format": "artrack-track-ids", "robot": "r2", "next_free": 9}),
                                     json.dumps({"format": "artrack-track-ids", "robot": "r1", "next_free": 2**31 + 1}),
                                     json.dumps({"format": "artrack-track-ids", "robot": "r1", "next_free": True})])
def test_a_bad_file_is_moved_aside(tmp_path: Path, content: str) -> None:
    path = tmp_path / "track-ids.json"
    path.write_text(content)
    with pytest.raises(TrackIdFileError, match="kept aside"):
        TrackIdStore(path, "r1").load()
    assert not path.exists() and len(list(tmp_path.glob("track-ids.json.rejected-*"))) == 1


def test_the_stage_issues_no_id_beyond_its_reservation() -> None:
    stage = TrackerStage()
    stage.set_ids(500, 502)
    out = stage.on_clusters(clusters(0, np.array([[1.0, 0.0], [3.0, 1.0], [5.0, -1.0]])))
    assert out is not None and out[0].ids.tolist() == [500, 501]
    assert stage.stats["ids_unreserved"] == 1 and stage.next_id == 502
