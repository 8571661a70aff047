"""Track ids that stay unique across restarts of the tracker service (kill -9 included).

The tracker service reserves ids in blocks, in its state file ``<state-dir>/<robot>/track-ids.json``
(:class:`TrackIdStore`): ``{"format": "artrack-track-ids", "robot": ..., "next_free": N}`` says that no id
at or above N has been issued. Before the first frame, and whenever fewer than ``headroom`` ids (the most
one frame can initiate, ``tracker.management.max_tracks``) are left, it writes a new ``next_free`` of the
next id + headroom + ``tracker.id_block``, durably (temp file, fsync, rename, fsync the folder:
``common.durable``), and only then lets the stage issue ids below it (``TrackerStage.set_ids``). A restart
starts at the file's ``next_free``: ids issued before a kill -9 are all below it, so none is issued
again; the ids reserved but not issued are skipped (at most ``id_block`` + headroom per restart).

A fresh state folder (no file) starts at id 1, as the in-process chain does (``artrack eval``): the same
scans give the same ids. Width: ``Tracks.ids`` is int32 (common/schema.py), so ids stay ≤ 2^31 − 1; a
reservation that would pass it starts a new cycle at 1 (logged): ids are unique for 2^31 − 1 issued, about
2^31 / (id_block + headroom) restarts. A bad file (unreadable, another robot's, out of range) is moved
aside as ``track-ids.json.rejected-<UTC time>`` and ids start at 1 again, logged as an error (uniqueness
against the ids before it cannot be known). A failed write (disk full, read-only) leaves the stage without
new ids: no track is initiated (stats ``ids_unreserved``) until a write succeeds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from common.durable import move_aside, os_reason, write_durably

FILE_FORMAT = "artrack-track-ids"
FIRST_ID = 1
ID_MAX = 2**31 - 1  # Tracks.ids and Verified.track_ids are <i4


class TrackIdFileError(RuntimeError):
    """A track-id file that cannot be read or written; the text says what and what was done with it."""


class TrackIdStore:
    """The track-id state file of one robot."""

    def __init__(self, path: str | os.PathLike[str], robot: str) -> None:
        self.path, self.robot = Path(path).expanduser(), robot

    def load(self) -> int | None:
        """``next_free`` of the file, None if there is none; TrackIdFileError (the file moved aside) if bad."""
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except (OSError, UnicodeDecodeError) as exc:
            raise self._reject(f"unreadable: {exc}") from exc
        try:
            obj = json.loads(text)
        except ValueError as exc:
            raise self._reject(f"not JSON: {exc}") from None
        if not isinstance(obj, dict) or obj.get("format") != FILE_FORMAT:
            raise self._reject("not a track-id file")
        if obj.get("robot") != self.robot:
            raise self._reject(f"written by robot {obj.get('robot')!r}, not {self.robot!r}")
        n = obj.get("next_free")
        if isinstance(n, bool) or not isinstance(n, int) or not FIRST_ID <= n <= ID_MAX + 1:
            raise self._reject(f"next_free {n!r} outside [{FIRST_ID}, {ID_MAX + 1}]")
        return n

    def save(self, next_free: int) -> None:
        data = json.dumps({"format": FILE_FORMAT, "robot": self.robot, "next_free": int(next_free)})
        try:
            write_durably(self.path, (data + "\n").encode())
        except OSError as exc:
            raise TrackIdFileError(f"cannot save track ids to {self.path}: {os_reason(exc)}") from exc

    def _reject(self, reason: str) -> TrackIdFileError:
        try:
            aside = move_aside(self.path)
        except OSError as exc:
            return TrackIdFileError(f"track-id file {self.path} refused ({reason}) and cannot be moved aside: {exc}")
        return TrackIdFileError(f"track-id file {self.path} refused ({reason}); kept aside as {aside}")


class TrackIdReservation:
    """The block of ids the stage may issue: ``[next_id, stop)``, with ``stop`` durable in the store."""

    def __init__(self, store: TrackIdStore, block: int, headroom: int) -> None:
        self.store, self.block, self.headroom = store, int(block), int(headroom)
        self.stop = FIRST_ID  # nothing reserved yet
        self.wrapped = 0  # cycles started again at 1

    def first_id(self) -> int:
        """Where ids start: the file's ``next_free``, or 1 without a file (TrackIdFileError for a bad one,
        which is moved aside; the caller logs it and starts at 1)."""
        n = self.store.load()
        return FIRST_ID if n is None else n

    def reserve(self, next_id: int) -> tuple[int, int]:
        """Make ``[next_id, stop)`` durable with room for ``headroom + block`` ids; (next_id, stop), where
        next_id is 1 again when the block would pass ID_MAX. TrackIdFileError if it cannot be written (the
        previous reservation stands)."""
        if next_id + self.headroom + self.block > ID_MAX + 1:
            next_id = FIRST_ID
            self.wrapped += 1
        stop = next_id + self.headroom + self.block
        self.store.save(stop)
        self.stop = stop
        return next_id, stop

    def needs(self, next_id: int) -> bool:
        """Fewer ids than one frame may take are left."""
        return self.stop - next_id < self.headroom
