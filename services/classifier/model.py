"""The category model: its wire form, its file on disk, and the fleet's merged view.

**Model** (``common.schema.Model``): complement-coded weights (c, 28), votes (c,), the robot that made the
model (``origin``), the robot that created each category (``origins``), ``version`` (grows on every
change), ``iteration`` (the voting iteration counter, so forgetting resumes in step after a restart),
``epoch`` (below), ``motion`` (where each category was seen: its verified clusters from moving and from
near-static tracks, motion.py; absent in models from before it, read as nothing counted) and
``unverified`` (its clusters the tracker did not verify, motion.py; absent: none counted).

**Epoch**: the start of a model's history. A classifier that starts without its model file (first start,
file lost, file refused as bad) starts a new epoch, :func:`new_epoch`: the wall-clock time of that start in
nanoseconds since 1970 (UTC, ``time.time_ns``). A restored file keeps its epoch, so the versions of one
epoch count on from each other; a file or message without an epoch (written before epochs) is epoch 0,
older than every started one. The wall clock orders the starts of one robot across restarts even when
nothing of the earlier start survived on the robot. Clock steps: a step *forward* is harmless (the new
epoch is newer still); a robot whose clock is set *back* (no RTC, not yet synchronised) before it starts
without its file gets an epoch older than the one the fleet holds, and the fleet keeps the older model of
that robot until it restarts with a sane clock; the receiving classifiers log the model as not taken
(stats ``fleet_older_epoch``). A robot that restores its file keeps its epoch, so a clock step then
changes nothing. Epochs travel and are bounded like versions: ``0 ≤ epoch ≤ limits.max_model_epoch``.

**ModelStore(path, robot)**: the model file is a small msgpack envelope (:func:`encode_model_file`):
``format`` ("artrack-model"), ``file_version``, ``writer`` (the robot that wrote it), ``sha256`` (of the
model bytes) and ``model`` (the msgpack encoding of that message). ``file_version`` 2 is written (its
models carry ``motion``, and since the unverified counts ``unverified``, an optional field that a reader
from before ignores); files of version 1 (the same envelope, models without ``motion``) are still read.
Saving is atomic: write a temporary
file in the same folder, fsync it, rename it over the file, fsync the folder. A model is checked (encoded
and decoded again) before it is written, so a bad model never replaces a good file. Loading a file that
is corrupt, whose checksum does not match, that another robot wrote or whose model (or one of whose
categories) has another origin, of a foreign schema version or not a valid model raises
:class:`ModelFileError`; the file is first moved aside to ``<name>.rejected-<UTC time>`` so it is never
silently overwritten. A file of the older form (the bare Model message, no checksum) is still read when
its origins are this robot's (``ModelStore.legacy`` is then True) and is rewritten with a checksum on the
next save. A full disk or read-only folder raises :class:`ModelFileError` from :meth:`ModelStore.save` (the
caller logs it and keeps running; the previous file is untouched).

**Bounds** (:func:`check_model`): weights finite in [0, 1] of width 2·14, one finite vote per category
within the voting vector's [b_min, b_max], at most ``max_categories`` categories, ``0 ≤ version ≤
max_version`` (``limits.max_model_version``: a version that cannot be counted on from would stop every
later save), the same for ``iteration``, ``0 ≤ epoch ≤ max_epoch`` (``limits.max_model_epoch``), and a
motion record (if any) of two finite counts in [0, ``max_motion``] per category
(``classifier.motion.count_max``), and as many unverified counts (if any) in the same bounds.

**Fleet merge rule** (:class:`FleetModels`): for each origin robot only its latest model counts: the newer
``epoch`` wins at once, whatever the versions (a robot that lost its file is followed from its first model
on); within one epoch the higher ``version`` wins; equal versions are ordered by the bytes of the encoded
weights, votes, motion record and unverified counts (larger wins), so the choice never depends on arrival
order. The merged
view is then built from the latest model of each origin: the own robot's categories first (in its order, so
local category numbers stay stable), then the other origins in sorted name order, each in its own category
order. A category whose weights are bit-identical to one already in the view is not repeated; the kept
one takes the larger vote and, count by count, the larger motion record and unverified count (a model
without them counts 0), so the view does not depend on which robot's copy came first. The view is therefore a
deterministic function of the set of latest models: offering the same model twice changes nothing and the
order of arrival does not matter.

**Bound to the sender** (:meth:`FleetModels.offer`): a model is taken only from the robot named in the key
that carried it (``<fleet>/<robot>/classifier/model``, which the fleet router's access control lets only
that robot write), and only if its ``origin`` and every category's origin are that robot; each model holds
at most the category cap (``classifier.fuzzy_art.max_categories``) with bounded votes; at most
``limits.max_fleet_robots`` other robots are followed, and the view holds at most
``limits.max_categories`` categories. Anything else raises :class:`FleetModelRefused` (counted by the
service) and leaves the view as it was.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
from numpy.typing import NDArray

from common import schema
from common.durable import move_aside, os_reason, write_durably

F64 = NDArray[np.float64]


class ModelFileError(RuntimeError):
    """A model file that cannot be read or written; the text says what and what was done with it."""


#: The highest ``Model.version`` (and ``iteration``) accepted by default (``limits.max_model_version``).
MAX_VERSION = 2**53 - 1
#: The highest ``Model.epoch`` accepted by default (``limits.max_model_epoch``): ns since 1970, the year 2116.
MAX_EPOCH = 2**62
FILE_FORMAT = "artrack-model"
FILE_VERSION = 2  # 2: models carry the motion record
FILE_VERSIONS = (1, 2)  # read


def check_model(msg: schema.Model, dim: int = 14, *, max_categories: int | None = None,
                votes_range: tuple[float, float] | None = None, max_version: int = MAX_VERSION,
                max_epoch: int = MAX_EPOCH, max_motion: float = float(MAX_VERSION)) -> None:
    """Raise ValueError if a model is not a usable complement-coded Fuzzy ART model of ``dim`` features
    within the bounds (module docstring)."""
    w = np.asarray(msg.weights)
    if w.ndim != 2 or (w.shape[0] and w.shape[1] != 2 * dim):
        raise ValueError(f"weights of shape {w.shape}, expected (c, {2 * dim})")
    if max_categories is not None and w.shape[0] > max_categories:
        raise ValueError(f"{w.shape[0]} categories, over the cap of {max_categories}")
    if w.size and (not np.all(np.isfinite(w)) or w.min() < 0.0 or w.max() > 1.0):
        raise ValueError("weights outside [0, 1]")
    votes = np.asarray(msg.votes)
    if votes.shape != (w.shape[0],) or not np.all(np.isfinite(votes)):
        raise ValueError("votes must be finite, one per category")
    if votes_range is not None and votes.size and (votes.min() < votes_range[0] or votes.max() > votes_range[1]):
        raise ValueError(f"votes outside [{votes_range[0]:g}, {votes_range[1]:g}]")
    if msg.origins and len(msg.origins) != w.shape[0]:
        raise ValueError(f"{len(msg.origins)} category origins for {w.shape[0]} categories")
    if not 0 <= msg.version <= max_version:
        raise ValueError(f"version {msg.version} outside [0, {max_version}]")
    if not 0 <= msg.iteration <= max_version:
        raise ValueError(f"iteration {msg.iteration} outside [0, {max_version}]")
    if not 0 <= msg.epoch <= max_epoch:
        raise ValueError(f"epoch {msg.epoch} outside [0, {max_epoch}]")
    if msg.motion is not None:
        motion = np.asarray(msg.motion)
        if motion.shape != (w.shape[0], 2) or not np.all(np.isfinite(motion)):
            raise ValueError(f"motion record of shape {motion.shape}, expected ({w.shape[0]}, 2) finite counts")
        if motion.size and (motion.min() < 0.0 or motion.max() > max_motion):
            raise ValueError(f"motion counts outside [0, {max_motion:g}]")
    if msg.unverified is not None:
        u = np.asarray(msg.unverified)
        if u.shape != (w.shape[0],) or not np.all(np.isfinite(u)):
            raise ValueError(f"unverified counts of shape {u.shape}, expected ({w.shape[0]},) finite counts")
        if u.size and (u.min() < 0.0 or u.max() > max_motion):
            raise ValueError(f"unverified counts outside [0, {max_motion:g}]")


def new_epoch(clock_ns: int | None = None) -> int:
    """The epoch of a model started now (module docstring): the wall-clock time in ns, at least 1 (so it is
    newer than the epoch-less models, epoch 0)."""
    return max(time.time_ns() if clock_ns is None else int(clock_ns), 1)


def check_origins(msg: schema.Model, robot: str) -> None:
    """Raise ValueError unless the model and each of its categories come from ``robot``."""
    if msg.origin != robot:
        raise ValueError(f"origin {msg.origin!r} is not {robot!r}")
    others = sorted({o for o in msg.origins if o != robot})
    if others:
        raise ValueError(f"categories of {', '.join(map(repr, others[:3]))} in a model of {robot!r}")


def encode_model_file(msg: schema.Model, writer: str) -> bytes:
    """The bytes of a model file (module docstring): the envelope with the writer and the checksum."""
    model = schema.encode(msg)
    return msgpack.packb({"format": FILE_FORMAT, "file_version": FILE_VERSION, "writer": writer,
                          "sha256": hashlib.sha256(model).hexdigest(), "model": model}, use_bin_type=True)


def decode_model_file(data: bytes, robot: str | None = None) -> tuple[schema.Model, bool]:
    """The model of a file's bytes and whether the file was of the older form without a checksum. Raises
    ValueError (schema.SchemaError is one) if it is corrupt, has a bad checksum, was written by another
    robot than ``robot`` (None: any, but the model must be the writer's), or holds an invalid model."""
    try:
        env = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types
        raise ValueError(f"not msgpack: {exc}") from None
    legacy = not (isinstance(env, dict) and env.get("format") == FILE_FORMAT)
    if legacy:  # the older form: the bare Model message
        msg = schema.decode(data, schema.Model)
        writer = msg.origin
    else:
        writer, digest, model = env.get("writer"), env.get("sha256"), env.get("model")
        if env.get("file_version") not in FILE_VERSIONS:
            raise ValueError(f"file version {env.get('file_version')!r}, expected one of {FILE_VERSIONS}")
        if not isinstance(writer, str) or not isinstance(digest, str) or not isinstance(model, bytes):
            raise ValueError("writer, sha256 or model missing")
        if hashlib.sha256(model).hexdigest() != digest:
            raise ValueError("checksum mismatch (the file was changed or damaged)")
        msg = schema.decode(model, schema.Model)
    if robot is not None and writer != robot:
        raise ValueError(f"written by robot {writer!r}, not {robot!r}")
    check_origins(msg, writer)
    check_model(msg)
    return msg, legacy


# --------------------------------------------------------------------------- persistence


class ModelStore:
    """The model file of one robot: atomic save, checked load, bad files moved aside. ``robot``: the robot
    whose file it is (a file written by another is refused); None accepts any writer whose own model it is."""

    def __init__(self, path: str | os.PathLike[str], robot: str | None = None,
                 max_bytes: int = schema.DEFAULT_LIMITS.max_message_bytes) -> None:
        self.path = Path(path).expanduser()
        self.robot, self.max_bytes = robot, max_bytes
        self.legacy = False  # the last file loaded had no checksum (older form)

    def load(self) -> schema.Model | None:
        """The stored model, None if there is no file; ModelFileError (file moved aside) if it is bad."""
        try:
            size = self.path.stat().st_size
            if size > 2 * self.max_bytes:
                raise self.reject(f"{size} bytes, over twice limits.max_message_bytes")
            data = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise ModelFileError(f"cannot read model file {self.path}: {exc}") from exc
        try:
            msg, self.legacy = decode_model_file(data, self.robot)
        except ValueError as exc:
            aside = self._move_aside()
            raise ModelFileError(f"model file {self.path} refused ({exc}); kept aside as {aside}") from exc
        return msg

    def reject(self, reason: str) -> ModelFileError:
        """Move a readable but unusable file aside; returns the error to raise or log."""
        return ModelFileError(f"model file {self.path} refused ({reason}); kept aside as {self._move_aside()}")

    def _move_aside(self) -> Path:
        try:
            return move_aside(self.path)
        except OSError as exc:
            raise ModelFileError(f"model file {self.path} is bad and cannot be moved aside: {exc}") from exc

    def save(self, msg: schema.Model) -> None:
        """Write the model atomically (temp file, fsync, rename, fsync folder)."""
        writer = self.robot if self.robot is not None else msg.origin
        try:
            data = encode_model_file(msg, writer)
            decode_model_file(data, writer)
        except ValueError as exc:  # schema.SchemaError is a ValueError
            raise ModelFileError(f"refusing to save an invalid model: {exc}") from exc
        try:
            write_durably(self.path, data)
        except OSError as exc:
            raise ModelFileError(f"cannot save model to {self.path}: {os_reason(exc)}") from exc


# --------------------------------------------------------------------------- fleet merge


def motion_of(msg: schema.Model) -> F64:
    """A model's motion record (c, 2); zeros (nothing counted) for a model without one."""
    c = len(msg.votes)
    return np.zeros((c, 2)) if msg.motion is None else np.asarray(msg.motion, dtype=float).reshape(c, 2)


def unverified_of(msg: schema.Model) -> F64:
    """A model's unverified counts (c,); zeros (none counted) for a model without them."""
    c = len(msg.votes)
    return np.zeros(c) if msg.unverified is None else np.asarray(msg.unverified, dtype=float).reshape(c)


def _order_key(msg: schema.Model) -> tuple[int, int, bytes]:
    w = np.ascontiguousarray(msg.weights, dtype="<f8").tobytes()
    v = np.ascontiguousarray(msg.votes, dtype="<f8").tobytes()
    m = np.ascontiguousarray(motion_of(msg), dtype="<f8").tobytes()
    u = np.ascontiguousarray(unverified_of(msg), dtype="<f8").tobytes()
    return msg.epoch, msg.version, w + b"|" + v + b"|" + m + b"|" + u


def newer(a: schema.Model, b: schema.Model) -> bool:
    """True if model ``a`` supersedes ``b`` of the same origin (newer epoch, then higher version, then larger
    content)."""
    return _order_key(a) > _order_key(b)


@dataclass
class FleetView:
    """The merged categories the robot classifies with."""

    weights: F64  # (c, 28)
    votes: F64  # (c,)
    origins: list[str]  # robot that created each category
    motion: F64  # (c, 2) where each category was seen: verified clusters from moving, near-static tracks
    unverified: F64  # (c,) its clusters the tracker did not verify (motion.py)

    @property
    def count(self) -> int:
        return len(self.votes)

    def digest(self) -> str:
        """A fingerprint of the set of (origin, weights) pairs, independent of their order (each robot lists
        its own categories first): two robots hold the same fleet categories exactly when digests agree."""
        rows = sorted(hashlib.blake2b(o.encode() + b"|" + np.ascontiguousarray(w, dtype="<f8").tobytes(),
                                      digest_size=16).digest()
                      for o, w in zip(self.origins, self.weights, strict=True))
        return hashlib.blake2b(b"".join(rows), digest_size=8).hexdigest()

    def same_as(self, other: FleetView | None) -> bool:
        return (other is not None and self.origins == other.origins
                and np.array_equal(self.weights, other.weights) and np.array_equal(self.votes, other.votes)
                and np.array_equal(self.motion, other.motion) and np.array_equal(self.unverified, other.unverified))


def merge_models(models: Mapping[str, schema.Model], own: str | None = None, dim: int = 14) -> FleetView:
    """The fleet view from the latest model of each origin (see the module docstring for the rule)."""
    names = sorted(models)
    if own is not None and own in models:
        names.remove(own)
        names.insert(0, own)
    if len(names) == 1:  # one origin (a robot alone): its model as it is, unless two of its rows are equal
        view = _single_view(models[names[0]], dim)
        if view is not None:
            return view
    weights: list[F64] = []
    votes: list[float] = []
    origins: list[str] = []
    motion: list[F64] = []
    unverified: list[float] = []
    index: dict[bytes, int] = {}
    for name in names:
        m = models[name]
        w = np.asarray(m.weights, dtype=float).reshape(-1, 2 * dim)
        rec, unv = motion_of(m), unverified_of(m)
        # row j's key is its little-endian bytes: a slice of the whole array's, taken once
        raw, size = np.ascontiguousarray(w, dtype="<f8").tobytes(), 16 * dim
        vs, us = np.asarray(m.votes, dtype=float).tolist(), unv.tolist()  # float(m.votes[j]), float(unv[j])
        for j in range(len(w)):
            k = raw[j * size:(j + 1) * size]
            v = vs[j]
            if k in index:
                votes[index[k]] = max(votes[index[k]], v)
                motion[index[k]] = np.maximum(motion[index[k]], rec[j])
                unverified[index[k]] = max(unverified[index[k]], us[j])
                continue
            index[k] = len(votes)
            weights.append(w[j])
            votes.append(v)
            motion.append(rec[j].copy())
            unverified.append(us[j])
            origins.append(m.origins[j] if j < len(m.origins) else m.origin)
    return FleetView(np.array(weights).reshape(-1, 2 * dim), np.array(votes, dtype=float), origins,
                     np.array(motion, dtype=float).reshape(-1, 2), np.array(unverified, dtype=float))


def _single_view(m: schema.Model, dim: int) -> FleetView | None:
    """:func:`merge_models` of one model whose weight rows all differ (None when two are equal: the merge
    proper): every row is its own category, so the view is copies of its arrays (the same values, dtypes
    and shapes as the merge loop builds), without the loop."""
    w = np.asarray(m.weights, dtype=float).reshape(-1, 2 * dim)
    c, raw, size = len(w), np.ascontiguousarray(w, dtype="<f8").tobytes(), 16 * dim
    if len({raw[j * size:(j + 1) * size] for j in range(c)}) < c:
        return None
    return FleetView(w.copy(), np.array(np.asarray(m.votes, dtype=float)[:c]),
                     [m.origins[j] if j < len(m.origins) else m.origin for j in range(c)],
                     np.array(motion_of(m)[:c], dtype=float), np.array(unverified_of(m)[:c], dtype=float))


class FleetModelRefused(ValueError):
    """A fleet model that is not taken (the text says why); the view is unchanged."""


class FleetModels:
    """The latest model of each origin robot (own model excluded; it is passed to :meth:`view`), within the
    bounds of the module docstring."""

    def __init__(self, own: str, dim: int = 14, *, max_categories: int = 10,
                 votes_range: tuple[float, float] | None = None, max_robots: int = 100,
                 max_view: int = schema.DEFAULT_LIMITS.max_categories, max_version: int = MAX_VERSION,
                 max_epoch: int = MAX_EPOCH, max_motion: float = float(MAX_VERSION)) -> None:
        self.own, self.dim = own, dim
        self.max_categories, self.votes_range = max_categories, votes_range
        self.max_robots, self.max_view, self.max_version = max_robots, max_view, max_version
        self.max_epoch, self.max_motion = max_epoch, max_motion
        self.older_epoch = 0  # models not taken because their origin's latest is of a newer epoch
        self.latest: dict[str, schema.Model] = {}

    def offer(self, msg: schema.Model, sender: str | None = None) -> bool:
        """Take the model that robot ``sender`` (the robot in the key that carried it; None: trust
        ``msg.origin``, for in-process use) published; True if it became that robot's latest. Raises
        :class:`FleetModelRefused` for a model that is not the sender's or is out of bounds."""
        sender = msg.origin if sender is None else sender
        if sender == self.own and msg.origin == self.own:
            return False  # our own model, come back
        try:
            check_origins(msg, sender)
            check_model(msg, self.dim, max_categories=self.max_categories, votes_range=self.votes_range,
                        max_version=self.max_version, max_epoch=self.max_epoch, max_motion=self.max_motion)
        except ValueError as exc:
            raise FleetModelRefused(f"model on the key of {sender!r} refused: {exc}") from None
        cur = self.latest.get(sender)
        if cur is None and len(self.latest) >= self.max_robots:
            raise FleetModelRefused(f"model of {sender!r} refused: already following {len(self.latest)} robots "
                                    f"(limits.max_fleet_robots)")
        if cur is not None and not newer(msg, cur):
            self.older_epoch += int(msg.epoch < cur.epoch)
            return False
        others = sum(len(m.votes) for o, m in self.latest.items() if o != sender)
        if others + len(msg.votes) + self.max_categories > self.max_view:
            raise FleetModelRefused(f"model of {sender!r} refused: the fleet view would exceed "
                                    f"{self.max_view} categories (limits.max_categories)")
        self.latest[sender] = msg
        return True

    def view(self, own_model: schema.Model | None) -> FleetView:
        models = dict(self.latest)
        if own_model is not None:
            models[self.own] = own_model
        return merge_models(models, self.own, self.dim)
