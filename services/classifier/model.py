"""The category model: its wire form, its file on disk, and the fleet's merged view.

**Model** (``common.schema.Model``): complement-coded weights (c, 28), votes (c,), the robot that made the
model (``origin``), the robot that created each category (``origins``), ``version`` (grows on every
change) and ``iteration`` (the voting iteration counter, so forgetting resumes in step after a restart).

**ModelStore(path)**: the model file is the msgpack encoding of that message. Saving is atomic: write a
temporary file in the same folder, fsync it, rename it over the file, fsync the folder. A model is checked
(encoded and decoded again) before it is written, so a bad model never replaces a good file. Loading a
file that is corrupt, of a foreign schema version or not a valid model raises :class:`ModelFileError`;
the file is first moved aside to ``<name>.rejected-<UTC time>`` so it is never silently overwritten.
A full disk or read-only folder raises :class:`ModelFileError` from :meth:`ModelStore.save` (the caller
logs it and keeps running; the previous file is untouched).

**Fleet merge rule** (:class:`FleetModels`): for each origin robot only its latest model counts: higher
``version`` wins; equal versions are ordered by the bytes of the encoded weights and votes (larger wins),
so the choice never depends on arrival order. The merged view is then built from the latest model of each
origin: the own robot's categories first (in its order, so local category numbers stay stable), then the
other origins in sorted name order, each in its own category order. A category whose weights are
bit-identical to one already in the view is not repeated; the kept one takes the larger vote. The view is
therefore a deterministic function of the set of latest models: offering the same model twice changes
nothing and the order of arrival does not matter. The view is not capped (each model is capped at 10).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from common import schema

F64 = NDArray[np.float64]


class ModelFileError(RuntimeError):
    """A model file that cannot be read or written; the text says what and what was done with it."""


def check_model(msg: schema.Model, dim: int = 14) -> None:
    """Raise ValueError if a model is not a usable complement-coded Fuzzy ART model of ``dim`` features."""
    w = np.asarray(msg.weights)
    if w.ndim != 2 or (w.shape[0] and w.shape[1] != 2 * dim):
        raise ValueError(f"weights of shape {w.shape}, expected (c, {2 * dim})")
    if w.size and (not np.all(np.isfinite(w)) or w.min() < 0.0 or w.max() > 1.0):
        raise ValueError("weights outside [0, 1]")
    if np.asarray(msg.votes).shape != (w.shape[0],) or not np.all(np.isfinite(msg.votes)):
        raise ValueError("votes must be finite, one per category")
    if msg.origins and len(msg.origins) != w.shape[0]:
        raise ValueError(f"{len(msg.origins)} category origins for {w.shape[0]} categories")
    if msg.version < 0:
        raise ValueError("negative version")


# --------------------------------------------------------------------------- persistence


class ModelStore:
    """The model file of one robot: atomic save, checked load, bad files moved aside."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path).expanduser()

    def load(self) -> schema.Model | None:
        """The stored model, None if there is no file; ModelFileError (file moved aside) if it is bad."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise ModelFileError(f"cannot read model file {self.path}: {exc}") from exc
        try:
            msg = schema.decode(data, schema.Model)
            check_model(msg)
        except (schema.SchemaError, ValueError) as exc:
            aside = self._move_aside()
            raise ModelFileError(f"model file {self.path} refused ({exc}); kept aside as {aside}") from exc
        return msg

    def reject(self, reason: str) -> ModelFileError:
        """Move a readable but unusable file aside; returns the error to raise or log."""
        return ModelFileError(f"model file {self.path} refused ({reason}); kept aside as {self._move_aside()}")

    def _move_aside(self) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        aside = self.path.with_name(f"{self.path.name}.rejected-{stamp}")
        n = 1
        while aside.exists():
            aside = self.path.with_name(f"{self.path.name}.rejected-{stamp}-{n}")
            n += 1
        try:
            os.replace(self.path, aside)
        except OSError as exc:
            raise ModelFileError(f"model file {self.path} is bad and cannot be moved aside: {exc}") from exc
        return aside

    def save(self, msg: schema.Model) -> None:
        """Write the model atomically (temp file, fsync, rename, fsync folder)."""
        try:
            data = schema.encode(msg)
            check_model(schema.decode(data, schema.Model))
        except (schema.SchemaError, ValueError) as exc:
            raise ModelFileError(f"refusing to save an invalid model: {exc}") from exc
        folder = self.path.parent
        tmp: str | None = None
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=folder)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            tmp = None
            dir_fd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError as exc:
            why = {errno.ENOSPC: "disk full", errno.EROFS: "read-only file system",
                   errno.EACCES: "permission denied"}.get(exc.errno or 0, exc.strerror or str(exc))
            raise ModelFileError(f"cannot save model to {self.path}: {why}") from exc
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)


# --------------------------------------------------------------------------- fleet merge


def _order_key(msg: schema.Model) -> tuple[int, bytes]:
    w = np.ascontiguousarray(msg.weights, dtype="<f8").tobytes()
    v = np.ascontiguousarray(msg.votes, dtype="<f8").tobytes()
    return msg.version, w + b"|" + v


def newer(a: schema.Model, b: schema.Model) -> bool:
    """True if model ``a`` supersedes ``b`` of the same origin (higher version, then larger content)."""
    return _order_key(a) > _order_key(b)


@dataclass
class FleetView:
    """The merged categories the robot classifies with."""

    weights: F64  # (c, 28)
    votes: F64  # (c,)
    origins: list[str]  # robot that created each category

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
                and np.array_equal(self.weights, other.weights) and np.array_equal(self.votes, other.votes))


def merge_models(models: Mapping[str, schema.Model], own: str | None = None, dim: int = 14) -> FleetView:
    """The fleet view from the latest model of each origin (see the module docstring for the rule)."""
    names = sorted(models)
    if own is not None and own in models:
        names.remove(own)
        names.insert(0, own)
    weights: list[F64] = []
    votes: list[float] = []
    origins: list[str] = []
    index: dict[bytes, int] = {}
    for name in names:
        m = models[name]
        w = np.asarray(m.weights, dtype=float).reshape(-1, 2 * dim)
        for j in range(len(w)):
            k = np.ascontiguousarray(w[j], dtype="<f8").tobytes()
            v = float(m.votes[j])
            if k in index:
                votes[index[k]] = max(votes[index[k]], v)
                continue
            index[k] = len(votes)
            weights.append(w[j])
            votes.append(v)
            origins.append(m.origins[j] if j < len(m.origins) else m.origin)
    return FleetView(np.array(weights).reshape(-1, 2 * dim), np.array(votes, dtype=float), origins)


class FleetModels:
    """The latest model of each origin robot (own model excluded; it is passed to :meth:`view`)."""

    def __init__(self, own: str, dim: int = 14) -> None:
        self.own, self.dim = own, dim
        self.latest: dict[str, schema.Model] = {}

    def offer(self, msg: schema.Model) -> bool:
        """Take another robot's model; True if it became that origin's latest."""
        if msg.origin == self.own:
            return False
        check_model(msg, self.dim)
        cur = self.latest.get(msg.origin)
        if cur is not None and not newer(msg, cur):
            return False
        self.latest[msg.origin] = msg
        return True

    def view(self, own_model: schema.Model | None) -> FleetView:
        models = dict(self.latest)
        if own_model is not None:
            models[self.own] = own_model
        return merge_models(models, self.own, self.dim)
