"""Readers for recorded scans: the `.npz` format of ../shared/data/README.md and CARMEN logs (pure).

``read_recording(path)`` dispatches on the suffix (``.npz``, ``.clf``, ``.clf.gz``, ``.log``, ``.log.gz``)
and returns a :class:`Recording`: one :class:`ScanRecord` per scan and the raw label arrays. Reading a
file is the only I/O here; everything after is plain numpy.

Conventions kept from the files, so that a scan means the same thing everywhere in the pipeline:

- ranges are float32 metres, NaN where the beam returned nothing (CARMEN readings at or beyond the
  laser's maximum range, 81.9 m for ``FLASER``, zero or negative readings);
- ``angle_min`` and ``angle_increment`` are kept **as stored**, including the negative increment of the
  ``mir_*`` files (beam i at ``angle_min + i·angle_increment``; every stage accepts either sign), so the
  beam index of a scan stays the row of the labels;
- ``odom`` is the pose (x, y, θ) of the **laser** in the odometry frame: for npz files the base odometry
  interpolated to the scan stamp (θ unwrapped before interpolating) composed with
  ``base_to_laser_x_y_yaw``; for ``FLASER`` the ``odom_x odom_y odom_theta`` fields; for
  ``ROBOTLASER1`` its laser pose; for ``RAWLASER1`` the ``ODOM`` lines of the log interpolated to the
  scan stamps (if there are any).

Anything malformed raises :class:`RecordingError` (a ``ValueError``) with the file and, for text logs,
the line number; nothing else escapes.

Bounds (the parameter tree's ``limits``, docs/reliability.md), each checked before the memory it guards is
taken: an npz's members may hold at most ``max_decompressed_bytes`` together, as their zip entries declare
them (the zip reader never inflates past a declared size, so a zip bomb is refused before anything is
inflated), and its ``ranges`` header at most ``max_frames`` scans of ``max_beams`` beams; a CARMEN log is read
line by line, each line at most ``max_line_bytes`` and all of them at most ``max_decompressed_bytes``, with at
most ``max_frames`` scans of at most ``max_beams`` readings.
"""

from __future__ import annotations

import gzip
import math
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from common import schema
from common.errors import InputError
from common.geometry import wrap_angle

#: Label arrays passed through from npz files when present.
LABEL_KEYS = ("gt_scan_index", "gt_id", "gt_xy", "annotated_scan", "legs_scan_index", "legs_xy",
              "gt_unique_people")
#: Maximum range of the SICK LMS behind CARMEN ``FLASER`` lines; readings at or beyond it are no return.
FLASER_MAX_RANGE_M = 81.9
SUFFIXES = (".npz", ".clf", ".clf.gz", ".log", ".log.gz")


class RecordingError(InputError):
    """A recording that cannot be read; the message names the file and what is wrong."""


@dataclass
class ScanRecord:
    index: int
    stamp: float
    ranges: NDArray[np.float32]  # NaN = no return
    angle_min: float
    angle_increment: float
    range_max: float
    odom: NDArray[np.float64] | None = None  # laser pose x, y, θ in the odometry frame
    #: Speed and turn rate (v, w) of the base at this scan, when the source carries them.
    velocity: tuple[float, float] | None = None


@dataclass
class Recording:
    path: str
    scans: list[ScanRecord]
    labels: dict[str, NDArray[np.generic]] = field(default_factory=dict)

    @property
    def has_odom(self) -> bool:
        return any(s.odom is not None for s in self.scans)


def read_recording(path: str | Path, limits: Any = None) -> Recording:
    """Read a recording, choosing the reader by suffix, within ``limits`` (the parameter tree's ``limits``
    table; default: its defaults). Raises :class:`RecordingError`."""
    if limits is None:
        from common.config import LimitsParams

        limits = LimitsParams()
    p = Path(path)
    name = p.name.lower()
    if not any(name.endswith(s) for s in SUFFIXES):
        raise RecordingError(f"{p}: unknown recording type (expected one of {', '.join(SUFFIXES)})")
    if not p.is_file():
        raise RecordingError(f"{p}: no such file")
    if name.endswith(".npz"):
        return read_npz(p, limits)
    return read_carmen(p, limits)


# --------------------------------------------------------------------------- npz


def _check_npz_sizes(path: Path, limits: Any) -> None:
    """Refuse an npz whose members would inflate past ``max_decompressed_bytes`` or whose ``ranges`` holds
    more than ``max_frames`` × ``max_beams``, from the zip directory and the npy header alone."""
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        total = sum(i.file_size for i in infos)
        if total > limits.max_decompressed_bytes:
            raise RecordingError(f"{path}: its arrays inflate to {total} bytes, over the bound "
                                 f"limits.max_decompressed_bytes = {limits.max_decompressed_bytes}")
        member = next((i for i in infos if i.filename == "ranges.npy"), None)
        if member is None:
            return
        with zf.open(member) as f:
            version = np.lib.format.read_magic(f)
            shape = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                     else np.lib.format.read_array_header_2_0(f))[0]
    if len(shape) == 2 and shape[0] > limits.max_frames:
        raise RecordingError(f"{path}: {shape[0]} scans, over the bound limits.max_frames = {limits.max_frames}")
    if len(shape) == 2 and shape[1] > limits.max_beams:
        raise RecordingError(f"{path}: {shape[1]} beams per scan, over the bound limits.max_beams = "
                             f"{limits.max_beams}")


def read_npz(path: Path, limits: Any = None) -> Recording:
    if limits is None:
        from common.config import LimitsParams

        limits = LimitsParams()
    try:
        _check_npz_sizes(path, limits)
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except RecordingError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError, NotImplementedError,
            RuntimeError, MemoryError) as exc:  # damaged zips: unknown methods, 'encrypted', huge headers
        raise RecordingError(f"{path}: not a readable npz file: {exc}") from None
    for k in ("ranges", "angle_min", "angle_increment"):
        if k not in arrays:
            raise RecordingError(f"{path}: missing array {k!r}")
    ranges = _float_array(path, arrays, "ranges")
    if ranges.ndim != 2 or ranges.shape[0] == 0 or ranges.shape[1] < 2:
        raise RecordingError(f"{path}: ranges must be (scans, beams) with at least 2 beams, "
                             f"got {ranges.shape}")
    n = ranges.shape[0]
    angle_min = _scalar(path, arrays, "angle_min")
    angle_increment = _scalar(path, arrays, "angle_increment")
    if angle_increment == 0.0:
        raise RecordingError(f"{path}: angle_increment is zero")
    range_max = _scalar(path, arrays, "range_max") if "range_max" in arrays else float(np.nanmax(
        np.where(np.isfinite(ranges), ranges, np.nan), initial=0.0))
    stamps = _float_array(path, arrays, "stamp") if "stamp" in arrays else np.arange(n, dtype=float) * 0.1
    if stamps.shape != (n,):
        raise RecordingError(f"{path}: stamp has shape {stamps.shape}, expected ({n},)")
    r32 = ranges.astype(np.float32)
    r32[~np.isfinite(r32) | (r32 <= 0.0)] = np.nan
    odom, velocity = _npz_laser_odometry(path, arrays, stamps)
    scans = [ScanRecord(index=i, stamp=float(stamps[i]), ranges=r32[i], angle_min=angle_min,
                        angle_increment=angle_increment, range_max=range_max,
                        odom=None if odom is None else odom[i],
                        velocity=None if velocity is None else (float(velocity[i, 0]), float(velocity[i, 1])))
             for i in range(n)]
    labels = {k: arrays[k] for k in LABEL_KEYS if k in arrays}
    _check_labels(path, labels)
    return Recording(path=str(path), scans=scans, labels=labels)


def _check_labels(path: Path, labels: dict[str, NDArray[np.generic]]) -> None:
    """The label arrays of data/README.md agree: per-label rows of one length, points (K, 2), numbers."""
    for group in (("gt_scan_index", "gt_id", "gt_xy"), ("legs_scan_index", "legs_xy")):
        present = [k for k in group if k in labels]
        for k in present:
            a = labels[k]
            if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
                raise RecordingError(f"{path}: {k} must be numeric, got dtype {a.dtype}")
            want = 2 if k.endswith("_xy") else 1
            if a.ndim != want or (want == 2 and a.shape[1] != 2):
                raise RecordingError(f"{path}: {k} must be {'(K, 2)' if want == 2 else '(K,)'}, got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise RecordingError(f"{path}: {k} holds values that are not finite")
        lengths = {k: labels[k].shape[0] for k in present}
        if len(set(lengths.values())) > 1:
            raise RecordingError(f"{path}: label arrays disagree in length: "
                                 + ", ".join(f"{k} {n}" for k, n in lengths.items()))
    if "annotated_scan" in labels and labels["annotated_scan"].ndim != 1:
        raise RecordingError(f"{path}: annotated_scan must be one flag per scan, got {labels['annotated_scan'].shape}")
    if "gt_unique_people" in labels:
        u = labels["gt_unique_people"]
        if (u.size != 1 or not np.issubdtype(u.dtype, np.number) or np.issubdtype(u.dtype, np.complexfloating)
                or not np.isfinite(u).all() or float(u.reshape(())) != int(u.reshape(())) or float(u.reshape(())) < 0):
            raise RecordingError(f"{path}: gt_unique_people must be one whole number ≥ 0, got {u!r}")


def _float_array(path: Path, arrays: dict[str, np.ndarray], key: str) -> NDArray[np.float64]:
    a = arrays[key]
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise RecordingError(f"{path}: {key} must be numeric, got dtype {a.dtype}")
    return a.astype(np.float64)


def _scalar(path: Path, arrays: dict[str, np.ndarray], key: str) -> float:
    a = _float_array(path, arrays, key)
    if a.size != 1 or not np.isfinite(a).all():
        raise RecordingError(f"{path}: {key} must be one finite number")
    return float(a.reshape(()))


def _npz_laser_odometry(path: Path, arrays: dict[str, np.ndarray], stamps: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """Base odometry interpolated to the scan stamps, composed with the laser's mounting."""
    if "odom_x_y_yaw_v_w" not in arrays or "odom_stamp" not in arrays:
        return None, None
    od = _float_array(path, arrays, "odom_x_y_yaw_v_w")
    ts = _float_array(path, arrays, "odom_stamp")
    if od.ndim != 2 or od.shape[1] != 5 or ts.shape != (od.shape[0],) or od.shape[0] == 0:
        raise RecordingError(f"{path}: odom_x_y_yaw_v_w must be (M, 5) with odom_stamp (M,), got "
                             f"{od.shape} and {ts.shape}")
    order = np.argsort(ts, kind="stable")
    ts, od = ts[order], od[order]
    base = interpolate_poses(ts, od[:, :3], stamps)
    vw = np.stack([np.interp(stamps, ts, od[:, 3]), np.interp(stamps, ts, od[:, 4])], axis=1)
    mount = np.zeros(3)
    if "base_to_laser_x_y_yaw" in arrays:
        mount = _float_array(path, arrays, "base_to_laser_x_y_yaw").reshape(-1)
        if mount.shape != (3,):
            raise RecordingError(f"{path}: base_to_laser_x_y_yaw must have 3 values, got {mount.shape}")
    return compose_batch(base, mount), vw


def interpolate_poses(t: NDArray[np.float64], poses: NDArray[np.float64], at: NDArray[np.float64]
                      ) -> NDArray[np.float64]:
    """Poses (M, 3) at sorted times t, linearly interpolated to ``at`` (held constant outside), with
    θ unwrapped first so that a step across ±π turns the short way."""
    theta = np.unwrap(poses[:, 2])
    out = np.stack([np.interp(at, t, poses[:, 0]), np.interp(at, t, poses[:, 1]), np.interp(at, t, theta)],
                   axis=1)
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def compose_batch(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses a (N, 3) ⊕ one fixed pose b (3,)."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.stack([a[:, 0] + c * b[0] - s * b[1], a[:, 1] + s * b[0] + c * b[1],
                     wrap_angle(a[:, 2] + b[2])], axis=1)


# --------------------------------------------------------------------------- CARMEN


def _carmen_lines(path: Path, limits: Any) -> Iterator[tuple[int, str]]:
    """(line number, text) of a CARMEN log, gzipped or not, within ``max_line_bytes`` per line and
    ``max_decompressed_bytes`` in all."""
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    total = 0
    with opener(path, "rb") as f:
        lineno = 0
        while True:
            line = f.readline(limits.max_line_bytes + 1)
            if not line:
                return
            lineno += 1
            total += len(line)
            if len(line) > limits.max_line_bytes:
                raise RecordingError(f"{path}:{lineno}: a line longer than the bound limits.max_line_bytes = "
                                     f"{limits.max_line_bytes}")
            if total > limits.max_decompressed_bytes:
                raise RecordingError(f"{path}: more than the bound limits.max_decompressed_bytes = "
                                     f"{limits.max_decompressed_bytes} bytes of text")
            yield lineno, line.decode("utf-8", errors="replace")


def read_carmen(path: Path, limits: Any = None) -> Recording:
    if limits is None:
        from common.config import LimitsParams

        limits = LimitsParams()
    scans: list[ScanRecord] = []
    odom_lines: list[tuple[float, float, float, float, float, float]] = []  # stamp, x, y, θ, v, w
    raw_without_odom: list[int] = []
    max_beams = int(limits.max_beams)
    try:
        for lineno, line in _carmen_lines(path, limits):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            kind = parts[0]
            if kind in ("FLASER", "ROBOTLASER1", "RAWLASER1") and len(scans) >= limits.max_frames:
                raise RecordingError(f"{path}:{lineno}: more scans than the bound limits.max_frames = "
                                     f"{limits.max_frames}")
            try:
                if kind == "FLASER":
                    scans.append(_flaser(parts, len(scans), max_beams))
                elif kind == "ROBOTLASER1":
                    scans.append(_robotlaser1(parts, len(scans), max_beams))
                elif kind == "RAWLASER1":
                    raw_without_odom.append(len(scans))
                    scans.append(_rawlaser1(parts, len(scans), max_beams))
                elif kind == "ODOM":
                    if len(odom_lines) >= limits.max_frames:
                        raise ValueError(f"more ODOM lines than the bound limits.max_frames = {limits.max_frames}")
                    x, y, th, v, w = (_num(p) for p in parts[1:6])
                    odom_lines.append((_num(parts[7]), x, y, th, v, w))
            except (ValueError, IndexError) as exc:
                raise RecordingError(f"{path}:{lineno}: malformed {kind} line: {exc}") from None
    except (OSError, EOFError, zlib.error) as exc:
        raise RecordingError(f"{path}: cannot read: {exc}") from None
    if not scans:
        raise RecordingError(f"{path}: no FLASER, ROBOTLASER1 or RAWLASER1 lines")
    if raw_without_odom and odom_lines:
        od = np.array(sorted(odom_lines))
        at = np.array([scans[i].stamp for i in raw_without_odom])
        poses = interpolate_poses(od[:, 0], od[:, 1:4], at)
        for k, i in enumerate(raw_without_odom):
            scans[i].odom = poses[k]
            scans[i].velocity = (float(np.interp(at[k], od[:, 0], od[:, 4])),
                                 float(np.interp(at[k], od[:, 0], od[:, 5])))
    return Recording(path=str(path), scans=scans, labels={})


def _num(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"non-finite number {s!r}")
    return v


def _count(s: str, max_beams: int) -> int:
    n = int(s)
    if n < 2:
        raise ValueError(f"implausible number of readings {n}")
    if n > max_beams:
        raise ValueError(f"{n} readings, over the bound limits.max_beams = {max_beams}")
    return n


def _ranges(parts: list[str], first: int, n: int, range_max: float) -> NDArray[np.float32]:
    if len(parts) < first + n:
        raise ValueError(f"{n} readings announced, {max(0, len(parts) - first)} present")
    r = np.array([float(p) for p in parts[first:first + n]], dtype=np.float64)
    valid = np.isfinite(r) & (r > 0.0) & (r < range_max - 1e-6)
    return np.where(valid, r, np.nan).astype(np.float32)


def _flaser(parts: list[str], index: int, max_beams: int) -> ScanRecord:
    # FLASER n r1 … rn x y theta odom_x odom_y odom_theta ipc_timestamp host logger_timestamp
    n = _count(parts[1], max_beams)
    ranges = _ranges(parts, 2, n, FLASER_MAX_RANGE_M)
    tail = parts[2 + n:]
    if len(tail) < 7:
        raise ValueError("missing poses or timestamp after the readings")
    odom = np.array([_num(tail[3]), _num(tail[4]), _num(tail[5])])
    odom[2] = float(wrap_angle(odom[2]))
    return ScanRecord(index=index, stamp=_num(tail[6]), ranges=ranges, angle_min=-math.pi / 2,
                      angle_increment=math.pi / (n - 1), range_max=FLASER_MAX_RANGE_M, odom=odom)


def _laser_config(parts: list[str], max_beams: int) -> tuple[float, float, float, int, int]:
    # <type> start_angle field_of_view angular_resolution maximum_range accuracy remission_mode n
    start, fov, res, rmax = (_num(p) for p in parts[2:6])
    n = _count(parts[8], max_beams)
    if rmax <= 0.0:
        raise ValueError(f"maximum range {rmax} must be positive")
    increment = res if res != 0.0 else fov / (n - 1)
    return start, increment, rmax, n, 9


def _after_remissions(parts: list[str], at: int, need: int, what: str) -> list[str]:
    """The fields after the remission block ``m [rem]`` that starts at ``parts[at]``; at least ``need`` of them."""
    m = int(parts[at])
    if m < 0:
        raise ValueError(f"negative remission count {m}")
    tail = parts[at + 1 + m:]
    if len(tail) < need:
        raise ValueError(f"missing {what} after the readings")
    return tail


def _robotlaser1(parts: list[str], index: int, max_beams: int) -> ScanRecord:
    # ROBOTLASER1 type start fov res max_range accuracy remission_mode n [r] m [rem] laser_x laser_y
    #   laser_theta robot_x robot_y robot_theta tv rv forward_safety side_safety turn_axis timestamp host …
    start, increment, rmax, n, first = _laser_config(parts, max_beams)
    ranges = _ranges(parts, first, n, rmax)
    tail = _after_remissions(parts, first + n, 12, "poses or timestamp")
    odom = np.array([_num(tail[0]), _num(tail[1]), float(wrap_angle(_num(tail[2])))])
    return ScanRecord(index=index, stamp=_num(tail[11]), ranges=ranges, angle_min=start,
                      angle_increment=increment, range_max=rmax, odom=odom,
                      velocity=(_num(tail[6]), _num(tail[7])))


def _rawlaser1(parts: list[str], index: int, max_beams: int) -> ScanRecord:
    # RAWLASER1 type start fov res max_range accuracy remission_mode n [r] m [rem] timestamp host …
    start, increment, rmax, n, first = _laser_config(parts, max_beams)
    ranges = _ranges(parts, first, n, rmax)
    tail = _after_remissions(parts, first + n, 1, "timestamp")
    return ScanRecord(index=index, stamp=_num(tail[0]), ranges=ranges, angle_min=start,
                      angle_increment=increment, range_max=rmax)


# --------------------------------------------------------------------------- to the wire


def record_to_scan(rec: ScanRecord, *, robot: str, seq: int) -> schema.Scan:
    """A recorded scan as the ``Scan`` message the driver publishes (``artrack eval`` uses the same)."""
    return schema.Scan(robot=robot, seq=seq, stamp=float(rec.stamp),
                       ranges=np.asarray(rec.ranges, np.float32),
                       angle_min=float(rec.angle_min), angle_increment=float(rec.angle_increment),
                       range_max=float(rec.range_max), source="recording",
                       odom=None if rec.odom is None else np.asarray(rec.odom, dtype=np.float64))


def record_to_odom(rec: ScanRecord, *, robot: str, seq: int) -> schema.Odom | None:
    """The laser's odometry pose at a recorded scan as an ``Odom`` message (None without odometry)."""
    if rec.odom is None:
        return None
    v, w = rec.velocity if rec.velocity is not None else (0.0, 0.0)
    return schema.Odom(robot=robot, seq=seq, stamp=float(rec.stamp), x=float(rec.odom[0]),
                       y=float(rec.odom[1]), theta=float(rec.odom[2]), speed=float(v), turn_rate=float(w))
