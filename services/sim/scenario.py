"""Scenario files (DESIGN §5): the TOML format of a simulated run, parsed into frozen dataclasses and
validated with messages that name the offending field.

Every field, with its default (units in the name):

Top level
    ``name`` (str, default: the file stem, or ``"scenario"`` for inline text) — label of the run.
    ``duration_s`` (float in (0, 1e6], default 60.0) — simulated time; the run has
    ``round(duration_s * rate_hz)`` frames (at least one).
    ``seed`` (int ≥ 0, default 0) — seeds the one numpy Generator of the run (range noise, odometry
    noise): the same seed gives byte-identical telegrams.

``[scanner]`` — the simulated laser scanner; ``model`` sets the defaults of the other keys, which still
override them.
    ``model`` (``"s300"``, ``"lms1xx"`` or ``"urg-04lx"``, default ``"s300"``) — defaults per model
    (rate_hz, fov_deg, resolution_deg, max_range_m, range_sigma_m): the SICK S300 as set up in the paper
    (12.5, 180, 0.5, 9.6, 0.05; section II-A), a SICK LMS1xx (25, 270, 0.5, 20, 0.012: its 25 Hz mode at
    0.5°, 12 mm statistical error), a Hokuyo URG-04LX (10, 239.4140625, 360/1024 = 0.3515625, 5.6, 0.01:
    its 682 steps 44–725, "240°"; 10 mm below 1 m, 1 % of the range beyond it with
    ``[effects] range_sigma_per_m = 0.01``). Only the S300 has
    a telegram (the driver's codec); for the other models the simulator gives the scan itself.
    ``rate_hz`` (float in (0, 100]) — frames per second.
    ``fov_deg`` (float in (0, 270] for the S300, (0, 360] otherwise) — S300: the central span the pipeline
    uses (beam_hit covers it; the telegram always carries the full 270° S300 span); other models: the span
    of the scan, ``floor(fov_deg / resolution_deg) + 1`` beams centred on the scanner's x axis.
    ``resolution_deg`` (float > 0) — angular step; for the S300, 270 and ``fov_deg`` must be whole
    multiples of it (0.5° gives 541 readings, 361 of them in the central 180°), and a telegram carries at
    most 2048 readings; other models carry at most 4096 beams.
    ``max_range_m`` (float in (0, 81.9]) — beyond it the scanner reports no return.
    ``range_sigma_m`` (float in [0, 1]) — standard deviation of the Gaussian range noise (30–70 mm in the
    paper for the S300).

``[effects]`` — real sensor effects, each off by default (``services/sim/effects.py``).
    ``range_sigma_per_m`` (float in [0, 1], default 0) — the range noise grows with range:
    σ(r) = ``range_sigma_m + range_sigma_per_m · r``.
    ``mixed_pixels`` (probability in [0, 1], default 0) — a beam whose footprint (± half a beam step)
    straddles a depth edge returns, with this probability, a range strictly between the two surfaces.
    ``mixed_pixel_jump_m`` (float > 0, default 0.1) — neighbouring beams whose ranges differ by more than
    this are a depth edge.
    ``dropouts`` (probability in [0, 1], default 0) — each beam returns nothing with this probability.
    ``angle_jitter_deg`` (float in [0, 5], default 0) — standard deviation of each beam's angle error (the
    beam is measured along the jittered direction, reported at its nominal angle).
    ``time_skew`` (bool, default false) — the beams are measured over the sweep (``span / 360°`` of the
    period, beam 0 first, the last beam at the scan stamp), each from the laser pose at its own time.

``[world]`` — the static world: simulated walls and boxes, or a real recording.
    ``walls`` (list of [x1, y1, x2, y2] m, default []) — line segments of non-zero length.
    ``boxes`` (list of [cx, cy, w, h, yaw_deg], default []) — oriented rectangles; ``w`` along the box's
    own x axis (rotated by ``yaw_deg``), ``h`` across it; both > 0.
    ``glass`` (list of [x1, y1, x2, y2] m, default []) — dark or glass surfaces: segments that stop a beam
    and return nothing (``beam_hit`` -1), hiding what lies behind them.

    A real recording as the world (an *augmented* scenario; ``services/sim/augment.py`` builds its scans):
    ``recording`` (str) — a ``.npz`` in the format of ``data/README.md`` or a CARMEN log (``.clf``,
    ``.clf.gz``, ``.log``, ``.log.gz``). A relative path is looked up in the scenario file's folder, then
    in the current directory; a missing file is an error. The scans are the recording's: beam geometry,
    ``range_max``, stamps and odometry as recorded, each beam the nearer of the real range and the
    targets' (the targets occlude the real background exactly). So ``[scanner]`` and ``[observer]`` are
    refused, and so are ``walls`` and ``boxes``. ``duration_s`` (default: the whole recording) keeps the
    scans within that many seconds of the first; ``seed`` seeds the range noise of the target beams.
    The offline world (trajectory, occupancy grid) is that of the scans within ``duration_s``;
    ``--max-frames`` of ``artrack eval`` cuts the run, not the world.
    Targets move in a world frame that agrees with the real background: the recording's trajectory
    registered offline (``services/sim/recording_world.py``; the first scan at its odometry pose, or at
    the origin without odometry), or the fixed ``pose``. The pipeline is fed the recording's own
    odometry, never this trajectory. Target paths must keep clear of the recording's occupied cells (by
    the target's half-size: person ``leg_separation / 2 + leg_radius``, robot half its diagonal, disc its
    radius) and stay in the space its beams observed; a path that does not names the target and the
    waypoint segment.
    ``pose`` ([x, y, yaw_deg], default: none) — the scanner stood still at this pose for the whole
    recording (no registration). Only then is the recording's own traffic found, against the per-beam
    background (the median reading of each beam over the file; readings more than 0.3 m nearer are
    traffic), and ``traffic`` applies.
    ``traffic`` (``"keep"`` or ``"remove"``, default ``"keep"``) — ``"keep"``: the recording's moving
    people stay in the scans; they are targets of kind ``"unknown"`` in the truth (neither a hit nor a
    false positive when tracked) and their beams are not scored (``beam_hit`` −2). ``"remove"`` (needs
    ``pose``): each traffic reading is replaced by the same beam's reading in the nearest scan in which it
    saw the background; the recording's people, labelled or not, go with it. Without ``pose`` (a moving
    scanner) the labelled people of the file (``gt_*`` person tracks, ``legs_*`` leg labels) are the
    "unknown" targets, and unlabelled ones stay unlabelled (a track on one is a false track).
    ``range_sigma_m`` (float in [0, 1], default 0.01) — Gaussian noise on the ranges of beams that hit a
    target (the real beams keep their own noise).

``[observer]`` — the robot carrying the scanner; the laser sits at its pose (x forward, y left).
    ``start`` ([x, y, yaw_deg], default [0, 0, 0]) — initial pose; the odometry frame equals the world
    frame at t = 0.
    ``waypoints`` (list of [x, y], default: none, the observer stands still) — visited in order; the
    observer stops at the last one. If the key is given, the list must not be empty.
    ``max_speed_mps`` (float in [0, 3], default 0.3) and ``max_turn_dps`` (float in [0, 360], default
    10.0) — the paper's limits (section IV).
    ``odom_noise`` ([translation, rotation], each in [0, 1], default [0.02, 0.01]) — fractional
    odometry error: per frame the travelled distance d gets noise of standard deviation
    ``translation * |d|`` and the heading change Δθ gets ``rotation * (|Δθ| + |d| * 1 rad/m)``, so the
    odometry drifts also on straight runs.
    ``dwell_s`` (list of seconds ≥ 0, one per waypoint, default: none) — the observer stops this long at
    each waypoint once it reaches it.
    ``odom_scale`` (float in [0.5, 1.5], default 1.0) — scale bias: the odometry reports ``d · scale``.
    ``odom_drift_dps`` (float in [-10, 10], default 0) — heading drift (°/s) added while the base moves.
    ``odom_slip`` (float in [-0.5, 0.5], default 0) — wheel slip on turns: the odometry reports a heading
    change of ``Δθ · (1 + slip)``.
    ``odom_rate_hz`` (float in (0, 200], default: the scan rate) — odometry is sampled at its own rate,
    stamps ``j / odom_rate_hz`` (poses between two frames along the step).
    ``odom_latency_s`` (float in [0, 5], default 0) — each odometry message arrives this late: it is
    delivered just before the first scan at or after ``stamp + latency`` (so 0, 1 or several per scan).

``[[targets]]`` — moving objects, numbered 1, 2, … in file order (the truth ids).
    ``kind`` (``"person"``, ``"robot"``, ``"cart"`` or ``"disc"``, default ``"person"``) — a person is two
    legs with a walking gait, a robot an oriented rectangle heading along its path, a cart a rectangle
    open at its back (front and two sides, as a pushed trolley), a disc a circle.
    ``waypoints`` (list of [x, y], required, not empty) — the target starts at the first one.
    ``speed_mps`` (float in [0, 3], default 1.0) — along the path.
    ``start_s`` (float ≥ 0, default 0.0) — the target appears at this time (absent before).
    ``loop`` (bool, default true) — after the last waypoint go back to the first and repeat (two
    waypoints: back and forth); false: stop at the last waypoint and stay there.
    ``size`` ([a, b] > 0) — robot: [length, width] m, default [0.6, 0.45]; cart: [length, width],
    default [0.9, 0.6]; person: [leg_radius, leg_separation] m (leg radius and the distance between the
    two leg centres), default [0.06, 0.2]. Not allowed for discs.
    ``radius`` (float > 0, default 0.2) — discs only.
    ``dwell_s`` (list of seconds ≥ 0, one per waypoint, default: none) — stop-and-go: the target slows to a
    stop at waypoint i and stands there ``dwell_s[i]`` seconds (at the first waypoint: it appears standing
    and waits that long; on a loop, also each time it comes back). Without the key, nothing changes.
    ``follow`` (int, id of an earlier target that follows nobody) and ``offset`` ([along, left] m, default
    [0, 0.7]) — walk with that target, as a group: at its arc length, displaced by ``offset`` in the frame
    of its path's heading averaged over ±0.5 m of path (so the group turns smoothly at corners, and round
    its leader at a U-turn). A
    follower takes the leader's path, speed, start, loop and dwell: ``waypoints``, ``speed_mps``,
    ``start_s``, ``loop`` and ``dwell_s`` are not allowed with ``follow``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.errors import InputError

#: The full S300 span (section II-A of the paper): the telegram always covers it.
S300_SPAN_DEG = 270.0
#: No target or observer may be faster than this (m/s).
MAX_SPEED_MPS = 3.0
#: Largest range an S300 word can carry below the "no return" code 0x1FFF (81.91 m).
MAX_RANGE_LIMIT_M = 81.9
#: Readings one S300 telegram can carry (the driver's codec limit).
MAX_READINGS = 2048
#: Longest scenario (s): about 11.6 days.
MAX_DURATION_S = 1e6
KINDS = ("person", "robot", "cart", "disc")
#: The scanner models of ``[scanner] model`` and their defaults (see the module docstring).
SCANNER_MODELS: dict[str, dict[str, float]] = {
    "s300": {"rate_hz": 12.5, "fov_deg": 180.0, "resolution_deg": 0.5, "max_range_m": 9.6, "range_sigma_m": 0.05},
    "lms1xx": {"rate_hz": 25.0, "fov_deg": 270.0, "resolution_deg": 0.5, "max_range_m": 20.0,
               "range_sigma_m": 0.012},
    "urg-04lx": {"rate_hz": 10.0, "fov_deg": 681 * 360.0 / 1024.0, "resolution_deg": 360.0 / 1024.0,
                 "max_range_m": 5.6, "range_sigma_m": 0.01},
}

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(InputError):
    """A scenario that cannot be used; the text names the file and field and says what is wrong."""


@dataclass(frozen=True)
class ScannerSpec:
    rate_hz: float = 12.5
    fov_deg: float = 180.0
    resolution_deg: float = 0.5
    max_range_m: float = 9.6
    range_sigma_m: float = 0.05
    model: str = "s300"

    @property
    def has_telegram(self) -> bool:
        """Only the S300 is simulated down to its telegram; other models give the scan itself."""
        return self.model == "s300"

    @property
    def n_span(self) -> int:
        """Readings of one scan: for the S300 the full 270° telegram span (541 at 0.5°), else the beams
        of the field of view."""
        if not self.has_telegram:
            return self.n_fov
        return round(S300_SPAN_DEG / self.resolution_deg) + 1

    @property
    def n_fov(self) -> int:
        """Readings in the (central) field of view (361 for 180° at 0.5°)."""
        if not self.has_telegram:
            return math.floor(self.fov_deg / self.resolution_deg + 1e-6) + 1
        return round(self.fov_deg / self.resolution_deg) + 1

    @property
    def span_deg(self) -> float:
        """The angle from the first reading of a scan to its last (270° for the S300 telegram)."""
        return S300_SPAN_DEG if self.has_telegram else (self.n_span - 1) * self.resolution_deg


@dataclass(frozen=True)
class EffectsSpec:
    """Real sensor effects (``[effects]``); all off by default."""

    range_sigma_per_m: float = 0.0
    mixed_pixels: float = 0.0
    mixed_pixel_jump_m: float = 0.1
    dropouts: float = 0.0
    angle_jitter_deg: float = 0.0
    time_skew: bool = False

    @property
    def any(self) -> bool:
        return self != EffectsSpec()


TRAFFIC = ("keep", "remove")
#: Kind of the recording's own people in the truth of an augmented scenario: scored as "don't care".
UNKNOWN_KIND = "unknown"
#: Suffixes of recordings a scenario can take as its world (those of services.driver.recordings).
RECORDING_SUFFIXES = (".npz", ".clf", ".clf.gz", ".log", ".log.gz")


@dataclass(frozen=True)
class WorldSpec:
    walls: tuple[tuple[float, float, float, float], ...] = ()
    boxes: tuple[tuple[float, float, float, float, float], ...] = ()
    glass: tuple[tuple[float, float, float, float], ...] = ()
    recording: str = ""  # resolved path of the recording that is the world ("" = simulated walls and boxes)
    pose: tuple[float, float, float] | None = None  # fixed laser pose x, y, yaw_deg of a stationary recording
    traffic: str = "keep"
    range_sigma_m: float = 0.01


@dataclass(frozen=True)
class ObserverSpec:
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    waypoints: tuple[tuple[float, float], ...] = ()
    max_speed_mps: float = 0.3
    max_turn_dps: float = 10.0
    odom_noise: tuple[float, float] = (0.02, 0.01)
    dwell_s: tuple[float, ...] = ()
    odom_scale: float = 1.0
    odom_drift_dps: float = 0.0
    odom_slip: float = 0.0
    odom_rate_hz: float | None = None  # None: the scan rate
    odom_latency_s: float = 0.0


DEFAULT_SIZE = {"person": (0.06, 0.2), "robot": (0.6, 0.45), "cart": (0.9, 0.6)}
DEFAULT_OFFSET = (0.0, 0.7)
DEFAULT_RADIUS = 0.2


@dataclass(frozen=True)
class TargetSpec:
    waypoints: tuple[tuple[float, float], ...]
    kind: str = "person"
    speed_mps: float = 1.0
    start_s: float = 0.0
    loop: bool = True
    size: tuple[float, float] = DEFAULT_SIZE["person"]
    radius: float = DEFAULT_RADIUS
    dwell_s: tuple[float, ...] = ()
    follow: int = 0  # id of the target this one walks with (0: none)
    offset: tuple[float, float] = DEFAULT_OFFSET


@dataclass(frozen=True)
class Scenario:
    name: str = "scenario"
    duration_s: float = 60.0
    seed: int = 0
    scanner: ScannerSpec = ScannerSpec()
    world: WorldSpec = WorldSpec()
    observer: ObserverSpec = ObserverSpec()
    targets: tuple[TargetSpec, ...] = ()
    effects: EffectsSpec = EffectsSpec()

    @property
    def n_frames(self) -> int:
        return round(self.duration_s * self.scanner.rate_hz)


# --------------------------------------------------------------------------- checking helpers


class _Checker:
    """Type checks that raise ScenarioError with the source and field in the text."""

    def __init__(self, source: str, limits: Any = None) -> None:
        self.source = source
        self.limits = _limits(limits)

    def count(self, lists: tuple[Any, ...], where: str, bound: str) -> None:
        """Lists holding together no more entries than the ``limits`` bound (checked before any entry is)."""
        cap, n = int(getattr(self.limits, bound)), sum(len(v) for v in lists if isinstance(v, list))
        if n > cap:
            raise self.fail(where, f"{n} entries, over the bound limits.{bound} = {cap}")

    def fail(self, where: str, what: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {where}: {what}")

    def keys(self, table: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
        if not isinstance(table, dict):
            raise self.fail(where, f"expected a table, got {_tname(table)}")
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            raise self.fail(where, f"unknown key{'s' if len(unknown) > 1 else ''} "
                            f"{', '.join(repr(k) for k in unknown)} (allowed: {', '.join(allowed)})")
        return table

    def number(self, v: Any, where: str, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False, what: str = "") -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(where, f"expected a number, got {_tname(v)} {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise self.fail(where, f"must be finite, got {x}")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            rel = ">" if lo_open else "≥"
            raise self.fail(where, f"{what or 'value'} {x:g} must be {rel} {lo:g}")
        if hi is not None and x > hi:
            raise self.fail(where, f"{what or 'value'} {x:g} is above the limit {hi:g}")
        return x

    def speed(self, v: Any, where: str) -> float:
        x = self.number(v, where, lo=0.0, what="speed")
        if x > MAX_SPEED_MPS:
            raise self.fail(where, f"speed {x:g} m/s is above the {MAX_SPEED_MPS:g} m/s limit")
        return x

    def integer(self, v: Any, where: str, *, lo: int = 0) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(where, f"expected an integer, got {_tname(v)} {v!r}")
        if v < lo:
            raise self.fail(where, f"must be ≥ {lo}, got {v}")
        return v

    def string(self, v: Any, where: str) -> str:
        if not isinstance(v, str):
            raise self.fail(where, f"expected a string, got {_tname(v)} {v!r}")
        if not v.strip():
            raise self.fail(where, "must not be empty")
        return v

    def boolean(self, v: Any, where: str) -> bool:
        if not isinstance(v, bool):
            raise self.fail(where, f"expected true or false, got {_tname(v)} {v!r}")
        return v

    def vector(self, v: Any, n: int, where: str) -> tuple[float, ...]:
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(where, f"expected a list of {n} numbers, got {_show(v)}")
        return tuple(self.number(x, f"{where}[{i}]") for i, x in enumerate(v))

    def vectors(self, v: Any, n: int, where: str, *, allow_empty: bool) -> tuple[tuple[float, ...], ...]:
        if not isinstance(v, list):
            raise self.fail(where, f"expected a list of [{n} numbers] entries, got {_tname(v)}")
        if not v and not allow_empty:
            raise self.fail(where, "the waypoint list is empty; give at least one [x, y]")
        return tuple(self.vector(x, n, f"{where}[{i}]") for i, x in enumerate(v))

    def positive_size(self, v: Any, where: str) -> tuple[float, float]:
        a, b = self.vector(v, 2, where)
        for i, x in enumerate((a, b)):
            if x <= 0:
                raise self.fail(f"{where}[{i}]", f"size {x:g} must be > 0")
        return a, b


def _tname(v: Any) -> str:
    return {bool: "bool", int: "integer", float: "number", str: "string", list: "list",
            dict: "table"}.get(type(v), type(v).__name__)


def _show(v: Any) -> str:
    return f"{_tname(v)} {v!r}" if not isinstance(v, list) else f"a list of {len(v)}"


def _multiple(c: _Checker, value: float, step: float, where: str, what: str) -> None:
    q = value / step
    if not math.isfinite(q) or abs(q - round(q)) > 1e-6:  # a subnormal step overflows q to inf
        raise c.fail(where, f"{what} {value:g}° is not a whole multiple of resolution_deg {step:g}°")


# --------------------------------------------------------------------------- sections


def _scanner(c: _Checker, t: Any) -> ScannerSpec:
    t = c.keys(t, ("model", "rate_hz", "fov_deg", "resolution_deg", "max_range_m", "range_sigma_m"),
               "[scanner]")
    model = c.string(t.get("model", "s300"), "[scanner] model")
    if model not in SCANNER_MODELS:
        raise c.fail("[scanner] model", f"unknown model {model!r} (allowed: {', '.join(SCANNER_MODELS)})")
    d = SCANNER_MODELS[model]
    span = S300_SPAN_DEG if model == "s300" else 360.0
    rate = c.number(t.get("rate_hz", d["rate_hz"]), "[scanner] rate_hz", lo=0.0, lo_open=True, hi=100.0)
    res = c.number(t.get("resolution_deg", d["resolution_deg"]), "[scanner] resolution_deg", lo=0.0,
                   lo_open=True, hi=span)
    fov = c.number(t.get("fov_deg", d["fov_deg"]), "[scanner] fov_deg", lo=0.0, lo_open=True, hi=span)
    if model == "s300":
        _multiple(c, S300_SPAN_DEG, res, "[scanner] resolution_deg", "the S300 span")
        if round(S300_SPAN_DEG / res) + 1 > MAX_READINGS:
            raise c.fail("[scanner] resolution_deg", f"{res:g}° gives {round(S300_SPAN_DEG / res) + 1} "
                         f"readings per telegram; an S300 telegram carries at most {MAX_READINGS}")
        _multiple(c, fov, res, "[scanner] fov_deg", "fov_deg")
    elif fov / res + 1 > c.limits.max_beams:
        raise c.fail("[scanner] resolution_deg", f"{res:g}° over fov_deg {fov:g}° gives more than "
                     f"limits.max_beams = {c.limits.max_beams} beams")
    max_range = c.number(t.get("max_range_m", d["max_range_m"]), "[scanner] max_range_m", lo=0.0, lo_open=True,
                         hi=MAX_RANGE_LIMIT_M)
    sigma = c.number(t.get("range_sigma_m", d["range_sigma_m"]), "[scanner] range_sigma_m", lo=0.0, hi=1.0)
    return ScannerSpec(rate, fov, res, max_range, sigma, model)


def _effects(c: _Checker, t: Any) -> EffectsSpec:
    d = EffectsSpec()
    t = c.keys(t, ("range_sigma_per_m", "mixed_pixels", "mixed_pixel_jump_m", "dropouts", "angle_jitter_deg",
                   "time_skew"), "[effects]")

    def prob(key: str) -> float:
        return c.number(t.get(key, getattr(d, key)), f"[effects] {key}", lo=0.0, hi=1.0, what="probability")

    return EffectsSpec(
        range_sigma_per_m=c.number(t.get("range_sigma_per_m", d.range_sigma_per_m), "[effects] range_sigma_per_m",
                                   lo=0.0, hi=1.0),
        mixed_pixels=prob("mixed_pixels"),
        mixed_pixel_jump_m=c.number(t.get("mixed_pixel_jump_m", d.mixed_pixel_jump_m),
                                    "[effects] mixed_pixel_jump_m", lo=0.0, lo_open=True, hi=100.0),
        dropouts=prob("dropouts"),
        angle_jitter_deg=c.number(t.get("angle_jitter_deg", d.angle_jitter_deg), "[effects] angle_jitter_deg",
                                  lo=0.0, hi=5.0),
        time_skew=c.boolean(t.get("time_skew", d.time_skew), "[effects] time_skew"),
    )


def _dwell(c: _Checker, v: Any, n_waypoints: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, list):
        raise c.fail(where, f"expected a list of seconds, one per waypoint, got {_tname(v)}")
    if len(v) != n_waypoints:
        raise c.fail(where, f"has {len(v)} entries for {n_waypoints} waypoints; give one per waypoint")
    return tuple(c.number(x, f"{where}[{i}]", lo=0.0, hi=MAX_DURATION_S, what="dwell time")
                 for i, x in enumerate(v))


def _segments(c: _Checker, v: Any, where: str) -> tuple[tuple[float, ...], ...]:
    segs = c.vectors(v, 4, where, allow_empty=True)
    for i, (x1, y1, x2, y2) in enumerate(segs):
        if x1 == x2 and y1 == y2:
            raise c.fail(f"{where}[{i}]", "a segment has zero length")
    return segs


def _limits(limits: Any) -> Any:
    """The parameter tree's ``limits`` (its defaults when none is given)."""
    if limits is not None:
        return limits
    from common.config import LimitsParams

    return LimitsParams()


def _world(c: _Checker, t: Any, base_dir: Path | None = None) -> WorldSpec:
    t = c.keys(t, ("walls", "boxes", "glass", "recording", "pose", "traffic", "range_sigma_m"), "[world]")
    if "recording" in t:
        return _recording_world(c, t, base_dir)
    for key in ("pose", "traffic", "range_sigma_m"):
        if key in t:
            raise c.fail(f"[world] {key}", "applies only to a recording world (give [world] recording)")
    c.count((t.get("walls"), t.get("boxes"), t.get("glass")), "[world] walls + boxes + glass", "max_scenario_walls")
    walls = c.vectors(t.get("walls", []), 4, "[world] walls", allow_empty=True)
    for i, (x1, y1, x2, y2) in enumerate(walls):
        if x1 == x2 and y1 == y2:
            raise c.fail(f"[world] walls[{i}]", "a wall has zero length")
    boxes = c.vectors(t.get("boxes", []), 5, "[world] boxes", allow_empty=True)
    for i, b in enumerate(boxes):
        for j, name in ((2, "w"), (3, "h")):
            if b[j] <= 0:
                raise c.fail(f"[world] boxes[{i}]", f"size {name} = {b[j]:g} must be > 0")
    glass = _segments(c, t.get("glass", []), "[world] glass")
    return WorldSpec(walls=walls, boxes=boxes, glass=glass)  # type: ignore[arg-type]


def _recording_world(c: _Checker, t: dict[str, Any], base_dir: Path | None) -> WorldSpec:
    for key in ("walls", "boxes", "glass"):
        if key in t:
            raise c.fail(f"[world] {key}", "a recording is the whole static world; walls, boxes and glass "
                         "cannot be added to it")
    name = c.string(t["recording"], "[world] recording")
    if not name.lower().endswith(RECORDING_SUFFIXES):
        raise c.fail("[world] recording", f"{name!r} is not a recording (want {', '.join(RECORDING_SUFFIXES)})")
    path = resolve_recording(name, base_dir)
    if path is None:
        places = [str(d) for d in (base_dir, Path.cwd()) if d is not None]
        raise c.fail("[world] recording", f"no such file {name!r} (looked in {' and '.join(places)})"
                     if not Path(name).is_absolute() else f"no such file {name!r}")
    pose = c.vector(t["pose"], 3, "[world] pose") if "pose" in t else None
    traffic = c.string(t.get("traffic", "keep"), "[world] traffic")
    if traffic not in TRAFFIC:
        raise c.fail("[world] traffic", f"unknown value {traffic!r} (allowed: {', '.join(TRAFFIC)})")
    if traffic == "remove" and pose is None:
        raise c.fail("[world] traffic", "\"remove\" needs a stationary scanner: give [world] pose = [x, y, yaw_deg]")
    sigma = c.number(t.get("range_sigma_m", WorldSpec.range_sigma_m), "[world] range_sigma_m", lo=0.0, hi=1.0)
    return WorldSpec(recording=str(path), pose=pose, traffic=traffic, range_sigma_m=sigma)  # type: ignore[arg-type]


def resolve_recording(name: str, base_dir: Path | None) -> Path | None:
    """The recording a scenario names: an absolute path as it is; a relative one in ``base_dir`` (the
    scenario file's folder), then in the current directory. None when it is in neither."""
    p = Path(name)
    candidates = [p] if p.is_absolute() else [d / p for d in (base_dir, Path.cwd()) if d is not None]
    for q in candidates:
        try:
            if q.is_file():
                return q.resolve()
        except (OSError, ValueError):
            continue
    return None


def _observer(c: _Checker, t: Any) -> ObserverSpec:
    d = ObserverSpec()
    t = c.keys(t, ("start", "waypoints", "max_speed_mps", "max_turn_dps", "odom_noise", "dwell_s", "odom_scale",
                   "odom_drift_dps", "odom_slip", "odom_rate_hz", "odom_latency_s"), "[observer]")
    start = c.vector(t.get("start", list(d.start)), 3, "[observer] start")
    waypoints = c.vectors(t["waypoints"], 2, "[observer] waypoints", allow_empty=False) \
        if "waypoints" in t else ()
    speed = c.speed(t.get("max_speed_mps", d.max_speed_mps), "[observer] max_speed_mps")
    turn = c.number(t.get("max_turn_dps", d.max_turn_dps), "[observer] max_turn_dps", lo=0.0, hi=360.0,
                    what="turn rate")
    noise = c.vector(t.get("odom_noise", list(d.odom_noise)), 2, "[observer] odom_noise")
    for i, x in enumerate(noise):
        c.number(x, f"[observer] odom_noise[{i}]", lo=0.0, hi=1.0, what="fractional noise")
    dwell = _dwell(c, t["dwell_s"], len(waypoints), "[observer] dwell_s") if "dwell_s" in t else ()
    scale = c.number(t.get("odom_scale", d.odom_scale), "[observer] odom_scale", lo=0.5, hi=1.5, what="scale")
    drift = c.number(t.get("odom_drift_dps", d.odom_drift_dps), "[observer] odom_drift_dps", lo=-10.0, hi=10.0,
                     what="drift")
    slip = c.number(t.get("odom_slip", d.odom_slip), "[observer] odom_slip", lo=-0.5, hi=0.5, what="slip")
    rate = c.number(t["odom_rate_hz"], "[observer] odom_rate_hz", lo=0.0, lo_open=True, hi=200.0,
                    what="rate") if "odom_rate_hz" in t else None
    latency = c.number(t.get("odom_latency_s", d.odom_latency_s), "[observer] odom_latency_s", lo=0.0, hi=5.0,
                       what="latency")
    return ObserverSpec(start, waypoints, speed, turn, noise, dwell, scale, drift, slip,  # type: ignore[arg-type]
                        rate, latency)


TARGET_KEYS = ("kind", "waypoints", "speed_mps", "start_s", "loop", "size", "radius", "dwell_s", "follow",
               "offset")
#: What a follower takes from its leader (not allowed in its own table).
LEADER_KEYS = ("waypoints", "speed_mps", "start_s", "loop", "dwell_s")


def _target(c: _Checker, t: Any, i: int, earlier: tuple[TargetSpec, ...] = ()) -> TargetSpec:
    where = f"targets[{i}]"
    t = c.keys(t, TARGET_KEYS, where)
    kind = c.string(t.get("kind", "person"), f"{where}.kind")
    if kind not in KINDS:
        raise c.fail(f"{where}.kind", f"unknown kind {kind!r} (allowed: {', '.join(KINDS)})")
    if "follow" in t:
        follow = c.integer(t["follow"], f"{where}.follow", lo=1)
        if follow > len(earlier):
            raise c.fail(f"{where}.follow", f"target {follow} is not an earlier target (this is target {i + 1})")
        leader = earlier[follow - 1]
        if leader.follow:
            raise c.fail(f"{where}.follow", f"target {follow} follows target {leader.follow} itself; follow "
                         "the group's leader")
        given = [k for k in LEADER_KEYS if k in t]
        if given:
            raise c.fail(f"{where}.{given[0]}", f"a follower takes {', '.join(LEADER_KEYS)} from its leader "
                         f"(target {follow})")
        offset: tuple[float, ...] = c.vector(t.get("offset", list(DEFAULT_OFFSET)), 2, f"{where}.offset")
        waypoints: tuple[tuple[float, ...], ...] = leader.waypoints
        speed, start_s = leader.speed_mps, leader.start_s
        loop, dwell = leader.loop, leader.dwell_s
    else:
        follow = 0
        if "offset" in t:
            raise c.fail(f"{where}.offset", "offset applies to followers only (give follow = <target id>)")
        offset = DEFAULT_OFFSET
        if "waypoints" not in t:
            raise c.fail(f"{where}.waypoints", "missing; every target needs at least one [x, y]")
        waypoints = c.vectors(t["waypoints"], 2, f"{where}.waypoints", allow_empty=False)
        speed = c.speed(t.get("speed_mps", 1.0), f"{where}.speed_mps")
        start_s = c.number(t.get("start_s", 0.0), f"{where}.start_s", lo=0.0, what="start time")
        loop = c.boolean(t.get("loop", True), f"{where}.loop")
        dwell = _dwell(c, t["dwell_s"], len(waypoints), f"{where}.dwell_s") if "dwell_s" in t else ()
    if kind == "disc":
        if "size" in t:
            raise c.fail(f"{where}.size", "a disc has no size; give its radius")
        radius = c.number(t.get("radius", DEFAULT_RADIUS), f"{where}.radius", lo=0.0, lo_open=True,
                          what="radius")
        size = (2 * radius, 2 * radius)
    else:
        if "radius" in t:
            raise c.fail(f"{where}.radius", f"radius applies to discs only; a {kind} takes size = [a, b]")
        size = c.positive_size(t.get("size", list(DEFAULT_SIZE[kind])), f"{where}.size")
        radius = DEFAULT_RADIUS
    return TargetSpec(waypoints=waypoints, kind=kind, speed_mps=speed, start_s=start_s,  # type: ignore[arg-type]
                      loop=loop, size=size, radius=radius, dwell_s=dwell, follow=follow,
                      offset=offset)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- loading


def scenario_path(name: str) -> Path:
    """The file of a bundled scenario (``"paper"``, ``"static"``, ``"crowded_lab"``, ``"new_shape"``, ``"zigzag"``)."""
    p = SCENARIO_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    try:
        is_file = p.is_file()
    except (OSError, ValueError):
        is_file = False
    if not is_file:
        known = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(f"no bundled scenario {name!r} (bundled: {known})")
    return p


def bundled_scenarios() -> list[str]:
    return sorted(q.stem for q in SCENARIO_DIR.glob("*.toml"))


def load_scenario(path_or_toml_text: str | Path, limits: Any = None) -> Scenario:
    """Parse and validate a scenario from a file path, a bundled name or TOML text (a string containing a
    newline or ``=``), within the parameter tree's ``limits`` (default: its defaults). Raises
    :class:`ScenarioError` on anything wrong."""
    src = path_or_toml_text
    default_name = "scenario"
    base_dir: Path | None = None
    if isinstance(src, Path) or ("\n" not in src and "=" not in src):
        p = Path(src)
        try:
            is_file = p.is_file()
        except (OSError, ValueError):  # a name too long, a NUL byte
            is_file = False
        if not is_file:
            if isinstance(src, str) and not src.endswith(".toml") and "/" not in src:
                p = scenario_path(src)
            else:
                raise ScenarioError(f"{src}: no such scenario file")
        source, default_name, base_dir = str(p), p.stem, p.parent
        try:
            cap = int(_limits(limits).max_scenario_bytes)
            if p.stat().st_size > cap:
                raise ScenarioError(f"{p}: {p.stat().st_size} bytes, over the bound limits.max_scenario_bytes = {cap}")
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"{p}: not UTF-8 text: {exc}") from None
        except OSError as exc:
            raise ScenarioError(f"{p}: cannot read: {exc}") from None
    else:
        source, text = "<scenario text>", src
    return parse_scenario(text, source=source, default_name=default_name, base_dir=base_dir, limits=limits)


def parse_scenario(text: str, *, source: str = "<scenario text>", default_name: str = "scenario",
                   base_dir: Path | None = None, limits: Any = None) -> Scenario:
    """Parse and validate scenario text within the parameter tree's ``limits`` (default: its defaults);
    ``base_dir`` is where a relative ``[world] recording`` is looked up first (the scenario file's folder),
    then the current directory."""
    c = _Checker(source, limits)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    c.keys(doc, ("name", "duration_s", "seed", "scanner", "effects", "world", "observer", "targets"), "top level")
    name = c.string(doc.get("name", default_name), "name")
    duration = c.number(doc.get("duration_s", 60.0), "duration_s", lo=0.0, lo_open=True, hi=MAX_DURATION_S,
                        what="duration")
    if duration > c.limits.max_duration_s:
        raise c.fail("duration_s", f"{duration:g} s, over the bound limits.max_duration_s = "
                                   f"{c.limits.max_duration_s:g}")
    seed = c.integer(doc.get("seed", 0), "seed")
    scanner = _scanner(c, doc.get("scanner", {}))
    world = _world(c, doc.get("world", {}), base_dir)
    if world.recording:
        for table in ("scanner", "observer", "effects"):
            if table in doc:
                raise c.fail(f"[{table}]", f"a recording world takes the {table} from the recording (as "
                             "recorded); remove this table")
        if "duration_s" not in doc:
            duration = MAX_DURATION_S  # the whole recording
    observer = _observer(c, doc.get("observer", {}))
    raw_targets = doc.get("targets", [])
    if not isinstance(raw_targets, list):
        raise c.fail("targets", "expected an array of tables ([[targets]]), got a single table"
                     if isinstance(raw_targets, dict) else f"expected [[targets]] tables, got {_tname(raw_targets)}")
    c.count((raw_targets,), "targets", "max_targets")
    targets: tuple[TargetSpec, ...] = ()
    for i, t in enumerate(raw_targets):
        targets += (_target(c, t, i, targets),)
    effects = _effects(c, doc.get("effects", {}))
    sc = Scenario(name, duration, seed, scanner, world, observer, targets, effects)
    if sc.n_frames < 1:
        raise c.fail("duration_s", f"{duration:g} s at {scanner.rate_hz:g} Hz gives no frame")
    if sc.n_frames > c.limits.max_frames and not world.recording:  # a recording world: the reader bounds it
        raise c.fail("duration_s", f"{sc.n_frames} frames, over the bound limits.max_frames = {c.limits.max_frames}")
    return sc
