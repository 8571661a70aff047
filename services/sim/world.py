"""The simulated world: static walls and boxes, moving targets (people, robots, discs) on waypoint paths,
and the observer robot with its drifting odometry. Pure: numpy in and out, no I/O, no clock.

Geometry handed to the ray caster is two arrays, :class:`Shapes`: line segments (walls, box sides, robot
sides) and circles (legs, discs), each with an owner id (0 the static world, k > 0 target k).

Targets move along their waypoint polyline from ``start_s``, looping (closed polygon; two waypoints = back
and forth) or stopping at the last waypoint. Robots and discs head along the current path segment. They
walk or drive at ``speed`` but, like real people and robots, do not turn sharply at full speed: at a
waypoint where the path turns by Δ they slow to the corner speed ``speed · (1 + cos Δ) / 2`` (a U-turn,
Δ = 180°, comes to rest and turns on the spot; a 90° corner is taken at half speed) and at the end of a
non-looping path they stop, with at most ``TURN_ACCEL_MPS2`` of deceleration and acceleration
(:class:`SpeedProfile`). A target appears at ``start_s`` already moving at its speed.

A target with ``dwell_s`` slows to a stop at each waypoint with a dwell time (the same deceleration) and
stands there that long before it accelerates again (stop-and-go, people standing still for a while). A
follower (``follow``) walks with its leader: at the leader's arc length, displaced by ``offset`` (along,
left) in the frame of the leader's path heading averaged over ±``FOLLOW_CHORD_M`` of path, so the group
turns smoothly at corners (and round its leader at a U-turn). Carts are rectangles open at the back
(front and two sides).

Dark and glass surfaces (``[world] glass``) are segments owned by ``GLASS_OWNER``: a beam that hits one
first returns nothing.

People are two legs (discs of ``leg_radius``, centres ``leg_separation`` apart across the walking
direction). The walking gait swings the legs alternately along the heading, in anti-phase:
``offset_left = +A sin φ``, ``offset_right = −A sin φ`` with phase ``φ = 2π s / STRIDE_M`` tied to the
distance walked, so a standing person does not swing. With ``A = STRIDE_M / 2π`` the leg at the rear
extreme is momentarily at rest in the world (stance) while the other swings forward at twice the body
speed, as in human walking.

The observer follows its waypoints like a differential-drive base: it turns towards the next waypoint at
up to ``max_turn_dps``, drives at up to ``max_speed_mps`` (slowing with the heading error so that the arc
it can turn on passes through the waypoint, turning on the spot when the error exceeds 30°, never
overshooting the waypoint), stands ``dwell_s`` at each waypoint that has one, and stops at the last one.
Odometry integrates the true motion increments with fractional noise and the systematic errors of
``services.sim.effects.odometry_increment`` (see ``scenario`` docs).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.sim.effects import odometry_increment
from services.sim.scenario import ObserverSpec, TargetSpec, WorldSpec

F64 = NDArray[np.float64]
I32 = NDArray[np.int32]

#: Largest along-path acceleration and deceleration of a target slowing for a corner (m/s²): a walking
#: person slows from 1 m/s to a standstill in about a metre and a second.
TURN_ACCEL_MPS2 = 0.8
#: One full gait cycle (two steps) in metres walked.
STRIDE_M = 1.2
#: Fore-aft swing amplitude of each leg about the body centre: the stance leg is at rest in the world.
SWING_AMPLITUDE_M = STRIDE_M / (2.0 * math.pi)
#: The observer turns on the spot when its heading error exceeds this.
TURN_ON_SPOT_RAD = math.radians(30.0)
#: A waypoint counts as reached within this distance (m), or within PASSED_M once it is behind the robot.
REACH_M = 0.05
PASSED_M = 0.3
#: Owner id of dark or glass surfaces: the ray stops there and nothing returns.
GLASS_OWNER = -2
#: Half-length (m of path) of the window over which a group's heading is averaged.
FOLLOW_CHORD_M = 0.5
#: A follower's gait runs this far (m walked) ahead of its leader's, so their legs do not swing in step.
FOLLOW_GAIT_PHASE_M = 0.3


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Shapes:
    """What the rays can hit. ``segments`` (m, 4) x1, y1, x2, y2 and ``circles`` (c, 3) x, y, r, in the
    world frame; ``*_owner`` the id of what each belongs to (0 static world, k > 0 target k)."""

    segments: F64
    segment_owner: I32
    circles: F64
    circle_owner: I32

    @staticmethod
    def empty() -> Shapes:
        return Shapes(np.zeros((0, 4)), np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros(0, np.int32))

    @staticmethod
    def concat(parts: list[Shapes]) -> Shapes:
        if not parts:
            return Shapes.empty()
        return Shapes(np.concatenate([p.segments for p in parts]),
                      np.concatenate([p.segment_owner for p in parts]),
                      np.concatenate([p.circles for p in parts]),
                      np.concatenate([p.circle_owner for p in parts]))


def rectangle_corners(cx: float, cy: float, length: float, width: float,
                      yaw: float) -> list[tuple[float, float]]:
    """The 4 corners of a rectangle centred at (cx, cy), ``length`` along its heading ``yaw`` (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = 0.5 * length, 0.5 * width
    return [(cx + c * u - s * v, cy + s * u + c * v) for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]


def rectangle_sides(cx: float, cy: float, length: float, width: float,
                    yaw: float) -> list[tuple[float, float, float, float]]:
    """The 4 sides x1, y1, x2, y2 of a rectangle (see :func:`rectangle_corners`)."""
    p = rectangle_corners(cx, cy, length, width, yaw)
    return [(*p[i], *p[(i + 1) % 4]) for i in range(4)]


def rectangle_segments(cx: float, cy: float, length: float, width: float, yaw: float) -> F64:
    """The 4 sides (4, 4) of a rectangle as an array."""
    return np.array(rectangle_sides(cx, cy, length, width, yaw), dtype=float)


def static_shapes(world: WorldSpec) -> Shapes:
    """Walls and the sides of the boxes, all owned by the static world (0)."""
    segs = [np.asarray(world.walls, dtype=float).reshape(-1, 4)]
    segs += [rectangle_segments(cx, cy, w, h, math.radians(yaw)) for cx, cy, w, h, yaw in world.boxes]
    seg = np.concatenate(segs)
    owner = np.zeros(len(seg), np.int32)
    if world.glass:
        glass = np.asarray(world.glass, dtype=float).reshape(-1, 4)
        seg = np.concatenate([seg, glass])
        owner = np.concatenate([owner, np.full(len(glass), GLASS_OWNER, np.int32)])
    return Shapes(seg, owner, np.zeros((0, 3)), np.zeros(0, np.int32))


# --------------------------------------------------------------------------- paths and targets


class WaypointPath:
    """Constant-speed motion along a polyline; ``at(s)`` gives (x, y, heading) after arc length s."""

    def __init__(self, waypoints: tuple[tuple[float, float], ...], loop: bool) -> None:
        pts = np.asarray(waypoints, dtype=float).reshape(-1, 2)
        keep = np.ones(len(pts), bool)
        keep[1:] = np.any(np.diff(pts, axis=0) != 0.0, axis=1)  # drop repeated points
        #: for each point of the path, the index of its waypoint (the closing point of a loop: 0)
        self.waypoint_index = np.flatnonzero(keep)
        pts = pts[keep]
        if loop and len(pts) > 1 and np.any(pts[0] != pts[-1]):
            pts = np.vstack([pts, pts[:1]])
            self.waypoint_index = np.append(self.waypoint_index, 0)
        self.points = pts
        self.loop = loop
        d = np.diff(pts, axis=0)
        self.headings = np.arctan2(d[:, 1], d[:, 0]) if len(d) else np.zeros(1)
        self.cum = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        self.length = float(self.cum[-1])
        self._pts = [(float(p[0]), float(p[1])) for p in pts]
        self._cum = [float(c) for c in self.cum]
        self._headings = [float(h) for h in self.headings]
        self._start = (self._pts[0][0], self._pts[0][1], 0.0)

    def arc(self, s: float) -> float:
        """Arc length along the polyline actually reached after travelling s (wrapped or clipped)."""
        if self.length == 0.0:
            return 0.0
        return s % self.length if self.loop else min(s, self.length)

    def at(self, s: float) -> tuple[float, float, float]:
        # scalar math: called per target per frame, where numpy's per-call overhead would dominate
        if self.length == 0.0:
            return self._start
        a = self.arc(s)
        i = min(bisect.bisect_right(self._cum, a) - 1, len(self._headings) - 1)
        (x0, y0), (x1, y1) = self._pts[i], self._pts[i + 1]
        f = (a - self._cum[i]) / (self._cum[i + 1] - self._cum[i])
        return x0 + f * (x1 - x0), y0 + f * (y1 - y0), self._headings[i]

    def smooth_heading(self, s: float, half: float = FOLLOW_CHORD_M) -> float:
        """The path's heading averaged over the arc lengths max(s − half, 0) … s + half (``s`` as walked:
        it grows lap after lap, and the window does not reach back before the start), with the heading
        unwrapped along the path (a corner of Δ turns it by Δ, a U-turn by ±180°): continuous in s, so a
        group turns around its leader smoothly, also at a U-turn. Beyond the end of a path that does not
        loop the heading is that of its last segment."""
        if self.length == 0.0:
            return self._start[2]
        lo, hi = max(s - half, 0.0), s + half
        return (self._heading_integral(hi) - self._heading_integral(lo)) / (hi - lo)

    def _heading_integral(self, x: float) -> float:
        """∫_0^x of the unwrapped heading over arc length (see :meth:`smooth_heading`)."""
        if not hasattr(self, "_unwrapped"):
            h = self.headings
            turns = (np.diff(h) + math.pi) % (2.0 * math.pi) - math.pi
            u = np.concatenate([[h[0]], h[0] + np.cumsum(turns)])
            seg = np.diff(self.cum)
            self._unwrapped = u
            self._prefix = np.concatenate([[0.0], np.cumsum(u * seg)])
            closing = (h[0] - h[-1] + math.pi) % (2.0 * math.pi) - math.pi
            self._lap_turn = float(u[-1] + closing - u[0])  # rotation over one lap (loops)
        u, prefix, length = self._unwrapped, self._prefix, self.length

        def within(r: float) -> float:
            i = min(max(bisect.bisect_right(self._cum, r) - 1, 0), len(u) - 1)
            return float(prefix[i] + u[i] * (r - self._cum[i]))

        if not self.loop:
            if x < 0.0:
                return float(u[0]) * x
            if x > length:
                return float(prefix[-1]) + float(u[-1]) * (x - length)
            return within(x)
        lap = math.floor(x / length)
        r = x - lap * length
        turn = self._lap_turn
        return lap * float(prefix[-1]) + turn * length * lap * (lap - 1) / 2.0 + within(r) + lap * turn * r


class SpeedProfile:
    """Arc length walked along a :class:`WaypointPath` after t seconds, for a target that cruises at
    ``speed`` and slows to ``speed · (1 + cos Δ) / 2`` at each corner turning by Δ (0 at a U-turn, and at the
    end of a non-looping path), accelerating and decelerating at ``accel`` (see the module docstring).

    The motion is a list of phases of constant acceleration (t0, s0, v0, a, duration): one lap, plus the
    first lap separately since the target appears moving at full speed at the first waypoint."""

    def __init__(self, path: WaypointPath, speed: float, accel: float = TURN_ACCEL_MPS2,
                 dwell_s: tuple[float, ...] = ()) -> None:
        self.speed, self.accel = float(speed), float(accel)
        #: dwell (s) at the end of each segment (at path point i + 1); None without dwell times
        self._dwell: F64 | None = None
        self.length = path.length
        self.loop = path.loop
        seg = np.diff(path.cum)
        n = len(seg)
        if speed <= 0.0 or n == 0 or self.length == 0.0:
            self._first: list[tuple[float, float, float, float, float]] = []
            self._lap: list[tuple[float, float, float, float, float]] = []
            self._first_t = self._lap_t = math.inf
            return
        h = path.headings
        # corner speed at the end of each segment (at waypoint i + 1)
        if self.loop:
            turn = np.abs((np.roll(h, -1) - h + math.pi) % (2.0 * math.pi) - math.pi)
        else:
            turn = np.abs((h[1:] - h[:-1] + math.pi) % (2.0 * math.pi) - math.pi)
            turn = np.append(turn, math.pi)  # the end: stop
        v_end = speed * 0.5 * (1.0 + np.cos(turn))
        v_end[v_end < 1e-12] = 0.0
        dwell_first = 0.0
        if dwell_s:
            at_point = np.asarray(dwell_s, dtype=float)[path.waypoint_index]
            self._dwell = at_point[1:]
            dwell_first = float(at_point[0])
            v_end[self._dwell > 0.0] = 0.0  # come to rest where the target dwells
        # slow down in time: corner i + 1 follows segment i + 1 (cyclic for loops; a path ends at rest)
        for _ in range(n + 1):
            nxt = np.roll(v_end, -1) if self.loop else np.append(v_end[1:], 0.0)
            after = np.roll(seg, -1) if self.loop else np.append(seg[1:], 0.0)
            reach = np.sqrt(nxt**2 + 2.0 * accel * after)
            if not self.loop:
                reach[-1] = 0.0
            if np.all(v_end <= reach):
                break
            v_end = np.minimum(v_end, reach)
        v_start_lap = float(v_end[-1]) if self.loop else 0.0
        if dwell_first > 0.0:  # appears standing at the first waypoint, and waits there
            self._first, self._first_t = self._phases(seg, 0.0, v_end, start_dwell=dwell_first)
        else:
            self._first, self._first_t = self._phases(seg, speed, v_end)
        self._lap, self._lap_t = self._phases(seg, v_start_lap, v_end) if self.loop else ([], math.inf)
        self._first_starts = [p[0] for p in self._first]
        self._lap_starts = [p[0] for p in self._lap]

    def _phases(self, seg: F64, v0: float, v_end: F64, start_dwell: float = 0.0
                ) -> tuple[list[tuple[float, float, float, float, float]], float]:
        out: list[tuple[float, float, float, float, float]] = []
        t = s = 0.0
        if start_dwell > 0.0:
            out.append((0.0, 0.0, 0.0, 0.0, start_dwell))
            t = start_dwell
        v_in = v0
        vmax, a = self.speed, self.accel
        for i, (L, v_out) in enumerate(zip(seg, v_end, strict=True)):
            L, v_out = float(L), float(v_out)
            v_out = min(v_out, math.sqrt(v_in**2 + 2.0 * a * L))  # what acceleration reaches
            if abs(v_in**2 - v_out**2) >= 2.0 * a * L:  # one ramp fills the segment (a ≥ accel if forced)
                a_seg = (v_out**2 - v_in**2) / (2.0 * L)
                parts = [(v_in, a_seg, (v_out - v_in) / a_seg if a_seg else L / max(v_in, 1e-12))]
            else:
                v_peak = min(vmax, math.sqrt(0.5 * (2.0 * a * L + v_in**2 + v_out**2)))
                d_up = (v_peak**2 - v_in**2) / (2.0 * a)
                d_down = (v_peak**2 - v_out**2) / (2.0 * a)
                cruise = L - d_up - d_down
                parts = [(v_in, a, (v_peak - v_in) / a), (v_peak, 0.0, max(cruise, 0.0) / v_peak),
                         (v_peak, -a, (v_peak - v_out) / a)]
            if self._dwell is not None and self._dwell[i] > 0.0:
                parts.append((0.0, 0.0, float(self._dwell[i])))
            for pv, pa, pd in parts:
                if pd > 0.0:
                    out.append((t, s, pv, pa, pd))
                    t += pd
                    s += pv * pd + 0.5 * pa * pd * pd
            v_in = v_out
        return out, t

    @staticmethod
    def _eval(phases: list[tuple[float, float, float, float, float]], starts: list[float], t: float) -> float:
        i = max(bisect.bisect_right(starts, t) - 1, 0)
        t0, s0, v0, a, d = phases[i]
        dt = min(max(t - t0, 0.0), d)
        return s0 + v0 * dt + 0.5 * a * dt * dt

    def arc_at(self, t: float) -> float:
        """Arc length walked t seconds after the start (t ≤ 0: 0). For loops it keeps growing lap after
        lap (``WaypointPath.arc`` wraps it); without a loop it stops at the path's length."""
        if t <= 0.0 or not self._first:
            return 0.0
        if t < self._first_t:
            return self._eval(self._first, self._first_starts, t)
        if not self.loop:
            return self.length
        laps, rest = divmod(t - self._first_t, self._lap_t)
        return self.length * (1.0 + laps) + self._eval(self._lap, self._lap_starts, rest)

    def speed_at(self, t: float) -> float:
        """Speed along the path at t (m/s)."""
        eps = 1e-4
        return (self.arc_at(t + eps) - self.arc_at(max(t - eps, 0.0))) / (t + eps - max(t - eps, 0.0))


def leg_centres(x: float, y: float, heading: float, walked: float,
                leg_separation: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Left and right leg centres of a person at (x, y, heading) who has walked ``walked`` metres: the
    legs swing in anti-phase along the heading (the gait), ``leg_separation`` apart across it."""
    swing = SWING_AMPLITUDE_M * math.sin(2.0 * math.pi * walked / STRIDE_M)
    fx, fy = math.cos(heading), math.sin(heading)  # forward; left is (-fy, fx)
    half = 0.5 * leg_separation
    left = (x - half * fy + swing * fx, y + half * fx + swing * fy)
    right = (x + half * fy - swing * fx, y - half * fx - swing * fy)
    return left, right


@dataclass(frozen=True)
class TargetTruth:
    """The targets present at one instant: ids from 1 in file order, kinds, poses (t, 3) x, y, heading
    and sizes (t, 2): person (leg_radius, leg_separation), robot (length, width), disc (2r, 2r)."""

    ids: NDArray[np.int64]
    kinds: list[str]
    poses: F64
    sizes: F64


class Targets:
    """All targets of a scenario; :meth:`at` gives their truth and shapes at time t."""

    def __init__(self, specs: tuple[TargetSpec, ...]) -> None:
        self.specs = specs
        self.paths = [WaypointPath(t.waypoints, t.loop) for t in specs]
        self.profiles = [SpeedProfile(p, t.speed_mps, dwell_s=t.dwell_s)
                         for p, t in zip(self.paths, specs, strict=True)]

    def at(self, t: float) -> tuple[TargetTruth, Shapes]:
        ids: list[int] = []
        kinds: list[str] = []
        poses: list[tuple[float, float, float]] = []
        sizes: list[tuple[float, float]] = []
        segs: list[tuple[float, float, float, float]] = []
        seg_owner: list[int] = []
        circ: list[tuple[float, float, float]] = []
        circ_owner: list[int] = []
        for k, spec in enumerate(self.specs, start=1):
            if t < spec.start_s:
                continue
            x, y, h, walked = self._body(k, t)
            ids.append(k)
            kinds.append(spec.kind)
            poses.append((x, y, h))
            sizes.append(spec.size)
            if spec.kind == "person":
                r, sep = spec.size
                (lx, ly), (rx, ry) = leg_centres(x, y, h, walked, sep)
                circ += [(lx, ly, r), (rx, ry, r)]
                circ_owner += [k, k]
            elif spec.kind == "robot":
                segs += rectangle_sides(x, y, spec.size[0], spec.size[1], h)
                seg_owner += [k] * 4
            elif spec.kind == "cart":  # open at the back: both sides and the front (rectangle_sides 0, 2, 3)
                sides = rectangle_sides(x, y, spec.size[0], spec.size[1], h)
                segs += [sides[0], sides[2], sides[3]]
                seg_owner += [k] * 3
            else:
                circ.append((x, y, spec.radius))
                circ_owner.append(k)
        truth = TargetTruth(np.array(ids, dtype=np.int64), kinds, np.array(poses, float).reshape(-1, 3),
                            np.array(sizes, float).reshape(-1, 2))
        shapes = Shapes(np.array(segs, float).reshape(-1, 4), np.array(seg_owner, np.int32),
                        np.array(circ, float).reshape(-1, 3), np.array(circ_owner, np.int32))
        return truth, shapes

    def _body(self, k: int, t: float) -> tuple[float, float, float, float]:
        """Pose (x, y, heading) of target k at t (present), and the distance its gait has walked."""
        spec, path = self.specs[k - 1], self.paths[k - 1]
        if spec.follow:  # walks with its leader: the leader's arc length, displaced by the offset
            path = self.paths[spec.follow - 1]
            s = self.profiles[spec.follow - 1].arc_at(t - spec.start_s)
            x, y, _ = path.at(s)
            h = _wrap(path.smooth_heading(s))
            along, left = spec.offset
            x += along * math.cos(h) - left * math.sin(h)
            y += along * math.sin(h) + left * math.cos(h)
            return x, y, h, path.arc(s) + FOLLOW_GAIT_PHASE_M
        s = self.profiles[k - 1].arc_at(t - spec.start_s)
        x, y, h = path.at(s)
        return x, y, h, path.arc(s)

    def positions(self, times: F64) -> F64:
        """Body positions (times, targets, 2) at each time, NaN before a target appears (no shapes)."""
        out = np.full((len(times), len(self.specs), 2), np.nan)
        for k, spec in enumerate(self.specs, start=1):
            for i, t in enumerate(times):
                if t >= spec.start_s:
                    out[i, k - 1] = self._body(k, float(t))[:2]
        return out


# --------------------------------------------------------------------------- the observer


class Observer:
    """The robot carrying the scanner, stepping by ``dt`` towards its waypoints under its limits."""

    def __init__(self, spec: ObserverSpec, dt: float) -> None:
        self.spec, self.dt = spec, dt
        x, y, yaw_deg = spec.start
        self.pose = np.array([x, y, math.radians(yaw_deg)])
        self.v_max = spec.max_speed_mps
        self.w_max = math.radians(spec.max_turn_dps)
        self.next_waypoint = 0
        #: steps to stand at each waypoint (dwell_s), and steps still to stand now
        self.dwell_steps = [round(w / dt) for w in spec.dwell_s] or [0] * len(spec.waypoints)
        self.wait_steps = 0

    @property
    def done(self) -> bool:
        return self.next_waypoint >= len(self.spec.waypoints)

    def command(self) -> tuple[float, float]:
        """Speed and turn rate (v, w) for the next step, within the limits."""
        if self.wait_steps > 0:
            self.wait_steps -= 1
            return 0.0, 0.0
        x, y, th = self.pose
        while not self.done:
            gx, gy = self.spec.waypoints[self.next_waypoint]
            dist = math.hypot(gx - x, gy - y)
            behind = abs(_wrap(math.atan2(gy - y, gx - x) - th)) > 0.5 * math.pi
            if dist > REACH_M and not (behind and dist < PASSED_M):
                break
            self.next_waypoint += 1
            if self.dwell_steps[self.next_waypoint - 1] > 0:  # stand at the waypoint just reached
                self.wait_steps = self.dwell_steps[self.next_waypoint - 1] - 1
                return 0.0, 0.0
        if self.done:
            return 0.0, 0.0
        err = _wrap(math.atan2(gy - y, gx - x) - th)
        w = max(-self.w_max, min(self.w_max, err / self.dt))
        if abs(err) > TURN_ON_SPOT_RAD:
            return 0.0, w
        v = min(self.v_max * math.cos(err), dist / self.dt)
        if abs(math.sin(err)) > 1e-9:  # the arc through the waypoint has radius dist / (2 sin err)
            v = min(v, self.w_max * dist / (2.0 * abs(math.sin(err))))
        return v, w

    def step(self) -> tuple[float, float]:
        """Advance one step; returns the true increments (distance d, heading change dθ)."""
        v, w = self.command()
        d, dth = v * self.dt, w * self.dt
        self.pose = integrate(self.pose, d, dth)
        return d, dth


def integrate(pose: F64, d: float, dth: float) -> F64:
    """Unicycle step: move d along the mid-step heading, then turn by dθ."""
    mid = pose[2] + 0.5 * dth
    return np.array([pose[0] + d * math.cos(mid), pose[1] + d * math.sin(mid), _wrap(pose[2] + dth)])


class Odometry:
    """Dead reckoning of the laser pose from noisy, biased increments (``effects.odometry_increment``):
    fractional noise, scale bias, heading drift over ``dt`` while moving, wheel slip on turns."""

    def __init__(self, start: F64, noise: tuple[float, float], rng: np.random.Generator, *, dt: float = 0.0,
                 scale: float = 1.0, drift_dps: float = 0.0, slip: float = 0.0) -> None:
        self.pose = np.array(start, dtype=float)
        self.noise = noise
        self.rng = rng
        self.dt, self.scale, self.drift_rps, self.slip = dt, scale, math.radians(drift_dps), slip

    def update(self, d: float, dth: float) -> tuple[float, float]:
        """Integrate one true increment; returns the odometry's (d, dθ). Draws 2 normals."""
        n_t, n_r = self.rng.standard_normal(2)
        d_odom, dth_odom = odometry_increment(d, dth, self.dt, (float(n_t), float(n_r)), self.noise,
                                              self.scale, self.drift_rps, self.slip)
        self.pose = integrate(self.pose, d_odom, dth_odom)
        return d_odom, dth_odom
