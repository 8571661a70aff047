"""The procedural scenario suite (issue 19 §2): :func:`generate_scenario` draws one scenario file from a
seeded distribution; the same seed gives the same file, byte for byte. Pure: text out, no I/O (the command
is ``services/sim/scenarios_cli.py``). Seeds 0–99 are for development, 1000–1099 for reporting; nothing
here knows which is which.

The distribution (one ``numpy.random.Generator(seed)``, drawn in the order below):

- **world** (1/3 each): a *corridor* (16–30 m × 2.2–4 m, 0–3 doorways into side rooms of 2.5–4 m, cabinets
  along the walls), two *rooms* joined by a doorway (each 5–9 × 5–8 m, with tables on legs, chairs and
  boxes), or a *hall* (12–20 × 10–16 m with a grid of pillars every 4–6 m, a doorway into a pocket, boxes
  and tables). With probability 0.4 a wall section (2–5 m) is glass (returns nothing).
- **scanner**: the S300 (0.4), a SICK LMS1xx (0.3) or a Hokuyo URG-04LX (0.3), at their real rates
  (``scenario.SCANNER_MODELS``); every sensor effect on: range noise growing with range (0.003 / 0.002 /
  0.01 per m), mixed pixels (probability 0.2–0.8), dropouts (0–2 %), angle jitter (σ 0–0.1°), time skew.
- **observer** (0.3 standing, 0.35 driving, 0.15 turning on the spot, 0.2 stop-and-go): driving at
  0.2–0.6 m/s and 10–45 °/s through 2–4 free waypoints; turning on the spot at 20–45 °/s between points
  0.35 m apart at large angles; stop-and-go as driving with 2–6 s stops at its waypoints. Odometry noise
  [1–4 %, 0.5–2 %], scale bias 0.97–1.03, heading drift ±0.3 °/s, wheel slip 0–8 %; odometry at the scan
  rate (0.5) or at 10, 20 or 50 Hz, on time (0.5) or 10–150 ms late.
- **targets**: none in a share of 0.2 (a static world); else 1–10, as units: a person (0.45), a group of
  2–3 people walking together (0.2), a robot (0.12), a cart (0.12), a disc (0.11); each crossing the
  observer's view (0.4), wandering through 2–4 waypoints (0.25), stop-and-go (0.15), standing still for
  5–15 s on its way (people; 0.1) or appearing from behind an occluder (a side room, a box; 0.1). People
  walk at 0.6–1.5 m/s, robots 0.3–1.0, carts 0.4–1.0, discs 0.3–1.2; most start at once, a third later.
- **duration** 25–45 s (a suite of 100 runs in minutes on two cores).

Every path is checked against the world (:func:`check_scenario`): the targets' and the observer's
trajectories, sampled every frame, keep their body clear of walls, glass, boxes and furniture footprints;
targets keep clear of the observer and of each other (group members of each other by their offsets). A
candidate that fails is drawn again (from the same generator, so still deterministic), and left out after
``TRIES`` failures; :func:`generate_scenario` ends with the check, so a scene that violates it is a bug
(:class:`GenerationError`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.sim.scenario import SCANNER_MODELS, Scenario, TargetSpec, parse_scenario
from services.sim.world import Observer, Targets, rectangle_sides

F64 = NDArray[np.float64]
Seg = tuple[float, float, float, float]
Rect = tuple[float, float, float, float, float]  # cx, cy, w, h, yaw_deg

#: Candidates drawn per target (or observer) before it is left out.
TRIES = 30
#: Spacing of the points checked along a path (m).
PATH_STEP_M = 0.05
#: Body radius (m) each kind keeps from the world; robots and carts: half their diagonal.
PERSON_RADIUS_M = 0.3
OBSERVER_RADIUS_M = 0.35
#: Extra margin (m) for waypoints and path segments beyond the body radius.
WAYPOINT_MARGIN_M = 0.15
#: Targets keep at least this far from the observer (beyond both bodies' radii), and from each other
#: (their centres: this beyond half their two radii, so people may pass each other closely).
OBSERVER_GAP_M = 0.3
TARGET_GAP_M = 0.15
#: Trajectories are checked at frame times, at most this far apart (s).
CHECK_DT_S = 0.1
#: Most targets in one scene.
MAX_TARGETS = 10


class GenerationError(RuntimeError):
    """A generated scene breaks its own rules (a bug in the generator)."""


# --------------------------------------------------------------------------- geometry


def segment_distance(points: F64, segs: F64) -> F64:
    """Distance (k, m) from each point (k, 2) to each segment (m, 4)."""
    if len(segs) == 0:
        return np.full((len(points), 0), np.inf)
    a, b = segs[:, :2], segs[:, 2:]
    e = b - a
    ee = np.maximum(np.sum(e * e, axis=1), 1e-12)
    rel = points[:, None, :] - a[None, :, :]
    u = np.clip(np.sum(rel * e[None], axis=2) / ee, 0.0, 1.0)
    closest = a[None] + u[..., None] * e[None]
    return np.asarray(np.hypot(*(points[:, None, :] - closest).transpose(2, 0, 1)))


def rect_distance(points: F64, rects: F64) -> F64:
    """Distance (k, m) from each point to each oriented rectangle (cx, cy, w, h, yaw_deg); 0 inside."""
    if len(rects) == 0:
        return np.full((len(points), 0), np.inf)
    yaw = np.radians(rects[:, 4])
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = points[:, None, 0] - rects[None, :, 0], points[:, None, 1] - rects[None, :, 1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    ou = np.maximum(np.abs(u) - 0.5 * rects[:, 2], 0.0)
    ov = np.maximum(np.abs(v) - 0.5 * rects[:, 3], 0.0)
    return np.asarray(np.hypot(ou, ov))


def densify(waypoints: F64, step: float = PATH_STEP_M) -> F64:
    """Points every ``step`` along a polyline (its vertices included)."""
    pts = [waypoints[:1]]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / step)))
        f = np.arange(1, n + 1)[:, None] / n
        pts.append(a + f * (b - a))
    return np.concatenate(pts)


def _segments_cross(p: F64, q: F64, segs: F64) -> F64:
    """Whether segment p→q crosses each segment (m, 4) (proper crossings)."""
    if len(segs) == 0:
        return np.zeros(0, bool)
    a, b = segs[:, :2], segs[:, 2:]

    def orient(o: F64, x: F64, y: F64) -> F64:
        return np.asarray((x[..., 0] - o[..., 0]) * (y[..., 1] - o[..., 1])
                          - (x[..., 1] - o[..., 1]) * (y[..., 0] - o[..., 0]))

    d1, d2 = orient(a, b, p[None]), orient(a, b, q[None])
    d3, d4 = orient(p[None], q[None], a), orient(p[None], q[None], b)
    return np.asarray((d1 * d2 < 0) & (d3 * d4 < 0))


@dataclass
class Layout:
    """A generated world: what the laser sees (walls, glass, boxes) and what bodies must avoid (walls,
    glass and ``blocked`` footprints: boxes, pillars, table tops, chair seats); ``regions`` are the walkable
    interiors (xmin, ymin, xmax, ymax), region 0 the main one; ``doors`` join two regions through a gap
    (point inside region i, point inside region j, i, j)."""

    kind: str
    walls: list[Seg] = field(default_factory=list)
    glass: list[Seg] = field(default_factory=list)
    boxes: list[Rect] = field(default_factory=list)
    blocked: list[Rect] = field(default_factory=list)
    regions: list[tuple[float, float, float, float]] = field(default_factory=list)
    doors: list[tuple[tuple[float, float], tuple[float, float], int, int]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def arrays(self) -> tuple[F64, F64]:
        segs = np.array(self.walls + self.glass, float).reshape(-1, 4)
        return segs, np.array(self.blocked, float).reshape(-1, 5)

    def clearance(self, points: F64) -> F64:
        """Distance from each point to the nearest wall, glass or footprint; 0 outside every region."""
        segs, blocked = self.arrays()
        d = np.full(len(points), np.inf)
        if len(segs):
            d = np.minimum(d, segment_distance(points, segs).min(axis=1))
        if len(blocked):
            d = np.minimum(d, rect_distance(points, blocked).min(axis=1))
        inside = np.zeros(len(points), bool)
        for x0, y0, x1, y1 in self.regions:
            inside |= (points[:, 0] > x0) & (points[:, 0] < x1) & (points[:, 1] > y0) & (points[:, 1] < y1)
        return np.where(inside, d, 0.0)

    def path_clear(self, waypoints: F64, radius: float) -> bool:
        return bool(np.all(self.clearance(densify(waypoints)) >= radius))

    def hidden_from(self, eye: F64, point: F64) -> bool:
        """Whether walls, glass or boxes block the line of sight from ``eye`` to ``point``."""
        segs = np.array(self.walls + self.glass, float).reshape(-1, 4)
        sides = [s for cx, cy, w, h, yaw in self.boxes for s in rectangle_sides(cx, cy, w, h, math.radians(yaw))]
        segs = np.concatenate([segs, np.array(sides, float).reshape(-1, 4)])
        return bool(np.any(_segments_cross(eye, point, segs)))

    def sample_point(self, rng: np.random.Generator, radius: float, region: int | None = None,
                     near: F64 | None = None, within: float = math.inf) -> F64 | None:
        """A free point (clearance ≥ radius) in ``region`` (any when None), within ``within`` of ``near``."""
        for _ in range(60):
            i = int(rng.integers(len(self.regions))) if region is None else region
            x0, y0, x1, y1 = self.regions[i]
            p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if near is not None and float(np.hypot(*(p - near))) > within:
                continue
            if self.clearance(p[None])[0] >= radius:
                return p
        return None


# --------------------------------------------------------------------------- worlds


def _glass_section(rng: np.random.Generator, lay: Layout, a: tuple[float, float], b: tuple[float, float],
                   g_len: float) -> None:
    """The wall a–b with a glass section ``g_len`` long somewhere along it (at least 0.5 m from each end)."""
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    g0 = rng.uniform(0.5, length - g_len - 0.5)
    lay.walls += _wall_with_gaps(a, b, [(g0, g0 + g_len)])
    ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    lay.glass.append((a[0] + ux * g0, a[1] + uy * g0, a[0] + ux * (g0 + g_len), a[1] + uy * (g0 + g_len)))
    lay.notes.append("glass wall section")


def _wall_with_gaps(a: tuple[float, float], b: tuple[float, float], gaps: list[tuple[float, float]]) -> list[Seg]:
    """The wall a→b without the gaps (intervals of distance from a)."""
    ax, ay = a
    bx, by = b
    length = math.hypot(bx - ax, by - ay)
    ux, uy = (bx - ax) / length, (by - ay) / length
    out: list[Seg] = []
    t = 0.0
    for g0, g1 in sorted(gaps):
        if g0 > t:
            out.append((ax + ux * t, ay + uy * t, ax + ux * g0, ay + uy * g0))
        t = max(t, g1)
    if t < length:
        out.append((ax + ux * t, ay + uy * t, bx, by))
    return out


def _place_clutter(rng: np.random.Generator, lay: Layout, region: int, n: int, keep_free: F64) -> None:
    """Up to n pieces of furniture in a region: boxes (seen and blocked), tables (their four legs are seen,
    the top blocks) and chairs (likewise), each 0.7 m clear of the others and of ``keep_free``."""
    x0, y0, x1, y1 = lay.regions[region]
    for _ in range(n):
        kind = str(rng.choice(["box", "table", "chair"], p=[0.5, 0.3, 0.2]))
        if kind == "box":
            w, h = rng.uniform(0.4, 1.4), rng.uniform(0.4, 1.0)
        elif kind == "table":
            w, h = rng.uniform(1.2, 1.8), rng.uniform(0.7, 0.9)
        else:
            w = h = 0.45
        yaw = float(rng.choice([0.0, 90.0, rng.uniform(0.0, 180.0)]))
        for _try in range(20):
            cx, cy = rng.uniform(x0 + 0.3, x1 - 0.3), rng.uniform(y0 + 0.3, y1 - 0.3)
            rect = (cx, cy, w, h, yaw)
            r = 0.5 * math.hypot(w, h)
            segs, blocked = lay.arrays()
            p = np.array([[cx, cy]])
            if segment_distance(p, segs).min(initial=np.inf) < r + 0.1:
                continue
            if len(blocked) and rect_distance(p, blocked).min() < r + 0.7:
                continue
            if float(np.hypot(cx - keep_free[0], cy - keep_free[1])) < r + 1.2:
                continue
            lay.blocked.append(rect)
            if kind == "box":
                lay.boxes.append(rect)
            else:
                leg = 0.05 if kind == "table" else 0.03
                c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
                for su, sv in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
                    u, v = su * (0.5 * w - leg), sv * (0.5 * h - leg)
                    lay.boxes.append((cx + c * u - s * v, cy + s * u + c * v, leg, leg, yaw))
            lay.notes.append(kind)
            break


def _corridor(rng: np.random.Generator) -> tuple[Layout, F64]:
    L, W = rng.uniform(16.0, 30.0), rng.uniform(2.2, 4.0)
    lay = Layout("corridor", regions=[(0.0, -W / 2, L, W / 2)])
    gaps: dict[int, list[tuple[float, float]]] = {1: [], -1: []}
    rooms: list[tuple[float, float, int]] = []
    for _ in range(int(rng.integers(0, 4))):
        side = int(rng.choice([1, -1]))
        width, depth, door = rng.uniform(2.5, 4.0), rng.uniform(2.5, 4.0), rng.uniform(0.9, 1.2)
        xc = rng.uniform(1.0 + width / 2, L - 1.0 - width / 2)
        if any(abs(xc - x) < (width + w) / 2 + 0.3 for x, w, _ in rooms):
            continue
        rooms.append((xc, width, side))
        xd = float(np.clip(xc + rng.uniform(-0.3, 0.3) * width, xc - width / 2 + 0.2 + door / 2,
                           xc + width / 2 - 0.2 - door / 2))
        gaps[side].append((xd - door / 2, xd + door / 2))
        y0 = side * W / 2
        y1 = side * (W / 2 + depth)
        xa, xb = xc - width / 2, xc + width / 2
        lay.walls += [(xa, y0, xa, y1), (xa, y1, xb, y1), (xb, y1, xb, y0)]
        region = (xa, min(y0, y1), xb, max(y0, y1))
        lay.regions.append(region)
        ri = len(lay.regions) - 1
        lay.doors.append(((xd, y0 - side * 0.6), (xd, y0 + side * 0.6), 0, ri))
        if rng.random() < 0.5:
            _place_clutter(rng, lay, ri, 1, np.array([xd, y0]))
        lay.notes.append(f"side room at x={xc:.1f}")
    glass_side = 0
    if rng.random() < 0.4:
        glass_side = int(rng.choice([1, -1]))
        g_len = rng.uniform(2.0, 5.0)
        g0 = rng.uniform(0.5, L - g_len - 0.5)
        if not any(g0 - 0.2 < b and a < g0 + g_len + 0.2 for a, b in gaps[glass_side]):
            gaps[glass_side].append((g0, g0 + g_len))
            y = glass_side * W / 2
            lay.glass.append((g0, y, g0 + g_len, y))
            lay.notes.append("glass wall section")
    for side in (1, -1):
        y = side * W / 2
        lay.walls += _wall_with_gaps((0.0, y), (L, y), gaps[side])
    lay.walls += [(0.0, -W / 2, 0.0, W / 2), (L, -W / 2, L, W / 2)]
    start_x = rng.uniform(1.0, min(6.0, L / 3))
    start = np.array([start_x, rng.uniform(-W / 4, W / 4)])
    # cabinets along the walls, leaving at least 1.4 m of the corridor free
    for _ in range(int(rng.integers(0, 5))):
        side = int(rng.choice([1, -1]))
        depth, length = rng.uniform(0.35, 0.6), rng.uniform(0.8, 2.0)
        if W - depth < 1.4:
            continue
        cx = rng.uniform(length / 2 + 0.2, L - length / 2 - 0.2)
        if any(a - length / 2 - 0.3 < cx < b + length / 2 + 0.3 for a, b in gaps[side]):
            continue
        if abs(cx - start[0]) < length / 2 + 1.2:
            continue
        rect = (cx, side * (W / 2 - depth / 2 - 0.02), length, depth, 0.0)
        _, blocked = lay.arrays()
        if len(blocked) and rect_distance(np.array([[cx, rect[1]]]), blocked).min() < 1.5:
            continue
        lay.boxes.append(rect)
        lay.blocked.append(rect)
        lay.notes.append("cabinet")
    lay.notes.insert(0, f"corridor {L:.1f} x {W:.1f} m")
    return lay, start


def _rooms(rng: np.random.Generator) -> tuple[Layout, F64]:
    wa, wb, h = rng.uniform(5.0, 9.0), rng.uniform(5.0, 9.0), rng.uniform(5.0, 8.0)
    door = rng.uniform(1.0, 1.6)
    yd = rng.uniform(1.0 + door / 2, h - 1.0 - door / 2)
    lay = Layout("rooms", regions=[(0.0, 0.0, wa, h), (wa, 0.0, wa + wb, h)])
    lay.doors.append(((wa - 0.6, yd), (wa + 0.6, yd), 0, 1))
    outer = [((0.0, 0.0), (wa + wb, 0.0)), ((wa + wb, 0.0), (wa + wb, h)), ((wa + wb, h), (0.0, h)),
             ((0.0, h), (0.0, 0.0))]
    glass_wall = int(rng.integers(0, 4)) if rng.random() < 0.4 else -1
    for i, (a, b) in enumerate(outer):
        if i == glass_wall:
            _glass_section(rng, lay, a, b, min(rng.uniform(2.0, 5.0), math.hypot(b[0] - a[0], b[1] - a[1]) - 1.0))
        else:
            lay.walls.append((*a, *b))
    lay.walls += _wall_with_gaps((wa, 0.0), (wa, h), [(yd - door / 2, yd + door / 2)])
    start = np.array([rng.uniform(1.0, wa - 1.0), rng.uniform(1.0, h - 1.0)])
    _place_clutter(rng, lay, 0, int(rng.integers(1, 4)), start)
    _place_clutter(rng, lay, 1, int(rng.integers(1, 5)), np.array([wa + 0.6, yd]))
    lay.notes.insert(0, f"two rooms {wa:.1f} + {wb:.1f} x {h:.1f} m, doorway {door:.1f} m")
    return lay, start


def _hall(rng: np.random.Generator) -> tuple[Layout, F64]:
    w, h = rng.uniform(12.0, 20.0), rng.uniform(10.0, 16.0)
    lay = Layout("hall", regions=[(0.0, 0.0, w, h)])
    start = np.array([rng.uniform(1.5, w / 3), rng.uniform(1.5, h - 1.5)])
    spacing, size = rng.uniform(4.0, 6.0), rng.uniform(0.4, 0.6)
    ox, oy = rng.uniform(1.5, spacing), rng.uniform(1.5, spacing)
    for x in np.arange(ox, w - 1.0, spacing):
        for y in np.arange(oy, h - 1.0, spacing):
            if math.hypot(x - start[0], y - start[1]) > 1.2:
                rect = (float(x), float(y), size, size, 0.0)
                lay.boxes.append(rect)
                lay.blocked.append(rect)
    # a doorway into a pocket 2.5 m deep on the far wall
    door, depth = rng.uniform(1.0, 1.5), 2.5
    yd = rng.uniform(1.0 + door, h - 1.0 - door)
    lay.walls += _wall_with_gaps((w, 0.0), (w, h), [(yd - door / 2 - 0.5, yd + door / 2 + 0.5)])
    y0, y1 = yd - door / 2 - 0.5, yd + door / 2 + 0.5
    lay.walls += [(w, y0, w + depth, y0), (w + depth, y0, w + depth, y1), (w + depth, y1, w, y1)]
    lay.regions.append((w, y0, w + depth, y1))
    lay.doors.append(((w - 0.7, yd), (w + 0.7, yd), 0, 1))
    glass_wall = int(rng.integers(0, 3)) if rng.random() < 0.4 else -1
    outer = [((0.0, 0.0), (w, 0.0)), ((w, h), (0.0, h)), ((0.0, h), (0.0, 0.0))]
    for i, (a, b) in enumerate(outer):
        if i == glass_wall:
            _glass_section(rng, lay, a, b, rng.uniform(2.0, 5.0))
        else:
            lay.walls.append((*a, *b))
    _place_clutter(rng, lay, 0, int(rng.integers(1, 5)), start)
    lay.notes.insert(0, f"hall {w:.1f} x {h:.1f} m, pillars every {spacing:.1f} m")
    return lay, start


WORLDS = {"corridor": _corridor, "rooms": _rooms, "hall": _hall}


# --------------------------------------------------------------------------- the observer


def _observer(rng: np.random.Generator, lay: Layout, start: F64) -> tuple[dict[str, Any], str]:
    mode = str(rng.choice(["standing", "driving", "turning", "stop_and_go"], p=[0.3, 0.35, 0.15, 0.2]))
    speed, turn = rng.uniform(0.2, 0.6), rng.uniform(10.0, 45.0)
    x0, y0, x1, y1 = lay.regions[0]  # facing into the main region, roughly at its centre
    heading = math.degrees(math.atan2(0.5 * (y0 + y1) - start[1], 0.5 * (x0 + x1) - start[0])) + rng.uniform(-45, 45)
    if lay.kind == "corridor":
        heading = float(rng.choice([0.0, 180.0], p=[0.7, 0.3]) + rng.uniform(-30.0, 30.0))
    obs: dict[str, Any] = {"start": [start[0], start[1], heading], "max_speed_mps": speed, "max_turn_dps": turn}
    if mode == "turning":
        obs["max_turn_dps"] = rng.uniform(20.0, 45.0)
        pts, p, h = [], start.copy(), math.radians(heading)
        for _ in range(int(rng.integers(3, 7))):
            h += float(rng.choice([-1, 1])) * rng.uniform(math.radians(60.0), math.radians(170.0))
            q = p + 0.35 * np.array([math.cos(h), math.sin(h)])
            if lay.path_clear(np.array([p, q]), OBSERVER_RADIUS_M + 0.1):
                pts.append(q)
                p = q
        if pts:
            obs["waypoints"] = [list(q) for q in pts]
            obs["dwell_s"] = [float(rng.choice([0.0, rng.uniform(1.0, 3.0)])) for _ in pts]
    elif mode in ("driving", "stop_and_go"):
        pts, p = [], start.copy()
        for _ in range(int(rng.integers(2, 5))):
            for _try in range(TRIES):
                cand = lay.sample_point(rng, OBSERVER_RADIUS_M + WAYPOINT_MARGIN_M + 0.2, region=0, near=p,
                                        within=8.0)
                if cand is not None and float(np.hypot(*(cand - p))) > 1.0 and \
                        lay.path_clear(np.array([p, cand]), OBSERVER_RADIUS_M + WAYPOINT_MARGIN_M):
                    pts.append(cand)
                    p = cand
                    break
        if pts:
            obs["waypoints"] = [list(q) for q in pts]
            if mode == "stop_and_go":
                obs["dwell_s"] = [rng.uniform(2.0, 6.0) for _ in pts]
    obs["odom_noise"] = [rng.uniform(0.01, 0.04), rng.uniform(0.005, 0.02)]
    obs["odom_scale"] = rng.uniform(0.97, 1.03)
    obs["odom_drift_dps"] = rng.uniform(-0.3, 0.3)
    obs["odom_slip"] = rng.uniform(0.0, 0.08)
    rate = rng.choice([0.0, 10.0, 20.0, 50.0], p=[0.5, 0.15, 0.2, 0.15])
    if rate:
        obs["odom_rate_hz"] = float(rate)
    if rng.random() < 0.5:
        obs["odom_latency_s"] = rng.uniform(0.01, 0.15)
    return obs, mode


# --------------------------------------------------------------------------- targets


def body_radius(spec: TargetSpec) -> float:
    if spec.kind == "person":
        return PERSON_RADIUS_M
    if spec.kind == "disc":
        return spec.radius
    return 0.5 * math.hypot(*spec.size)


def _kind_draws(rng: np.random.Generator, kind: str) -> dict[str, Any]:
    if kind == "person":
        return {"speed_mps": rng.uniform(0.6, 1.5), "size": [rng.uniform(0.05, 0.07), rng.uniform(0.15, 0.25)]}
    if kind == "robot":
        return {"speed_mps": rng.uniform(0.3, 1.0), "size": [rng.uniform(0.5, 0.9), rng.uniform(0.4, 0.6)]}
    if kind == "cart":
        return {"speed_mps": rng.uniform(0.4, 1.0), "size": [rng.uniform(0.8, 1.1), rng.uniform(0.5, 0.7)]}
    return {"speed_mps": rng.uniform(0.3, 1.2), "radius": rng.uniform(0.15, 0.3)}


def _route(lay: Layout, a: F64, ra: int, b: F64, rb: int) -> list[F64] | None:
    """Waypoints from a (in region ra) to b (in region rb): straight within a region, through the door
    between the two regions otherwise."""
    if ra == rb:
        return [a, b]
    for p, q, i, j in lay.doors:
        if (i, j) == (ra, rb):
            return [a, np.array(p), np.array(q), b]
        if (i, j) == (rb, ra):
            return [a, np.array(q), np.array(p), b]
    return None


def _target_path(rng: np.random.Generator, lay: Layout, behaviour: str, radius: float, eye: F64,
                 heading: float, reach: float) -> tuple[list[F64], bool, list[float] | None, str] | None:
    """Waypoints, loop, dwell and the behaviour drawn for one target, or None when no free path was found.
    Waypoints lie within ``reach`` (at most 9 m) of the observer's start ``eye`` and paths keep clear of it;
    a target to appear from behind an occluder that finds no hidden start wanders instead."""
    clear = radius + WAYPOINT_MARGIN_M
    near = min(reach, 9.0)

    def free_of_eye(route: list[F64]) -> bool:
        return bool(segment_distance(eye[None], np.array([[*p, *q] for p, q in zip(route[:-1], route[1:],
                                                                                   strict=True)])).min()
                    >= radius + OBSERVER_RADIUS_M + OBSERVER_GAP_M)

    if behaviour == "hidden":
        # start where the observer cannot see: in another region (behind a doorway) or behind a box
        for _ in range(TRIES):
            region = int(rng.integers(len(lay.regions)))
            a = lay.sample_point(rng, clear, region=region)
            b = lay.sample_point(rng, clear, region=0, near=eye, within=near)
            if a is None or b is None or not lay.hidden_from(eye, a):
                continue
            route = _route(lay, a, region, b, 0)
            if route is not None and lay.path_clear(np.array(route), radius) and free_of_eye(route):
                return route, False, None, "hidden"
        behaviour = "wander"
    fwd = np.array([math.cos(heading), math.sin(heading)])
    for _ in range(TRIES):
        if behaviour == "cross":  # from one side of the observer's view axis to the other, in front of it
            a = lay.sample_point(rng, clear, region=0, near=eye, within=near)
            b = lay.sample_point(rng, clear, region=0, near=eye, within=near)
            if a is None or b is None:
                continue
            sa = fwd[0] * (a - eye)[1] - fwd[1] * (a - eye)[0]
            sb = fwd[0] * (b - eye)[1] - fwd[1] * (b - eye)[0]
            if sa * sb >= 0.0 or abs(sa) < 0.7 or abs(sb) < 0.7:
                continue
            f = sa / (sa - sb)  # where a→b crosses the axis, and how far ahead
            if float(np.dot(a + f * (b - a) - eye, fwd)) < 1.0:
                continue
            pts = [a, b]
        else:  # mostly in front of the observer's start
            n = int(rng.integers(2, 5))
            ahead = rng.random() < 0.7
            pts = [p for p in (lay.sample_point(rng, clear, region=0, near=eye, within=near) for _ in range(n))
                   if p is not None and (not ahead or float(np.dot(p - eye, fwd)) > 0.5)]
            if len(pts) < 2:
                continue
        loop = bool(rng.random() < 0.6)
        closed = pts + [pts[0]] if loop and len(pts) > 2 else pts
        if not lay.path_clear(np.array(closed), radius) or not free_of_eye(closed):
            continue
        if float(np.sum(np.hypot(*np.diff(np.array(pts), axis=0).T))) < 3.0:
            continue
        dwell = None
        if behaviour == "stop_and_go":
            dwell = [float(rng.choice([0.0, rng.uniform(1.0, 4.0)])) for _ in pts]
        elif behaviour == "standing":
            dwell = [0.0] * len(pts)
            dwell[int(rng.integers(0, len(pts)))] = rng.uniform(5.0, 15.0)
        return pts, loop, dwell, behaviour
    return None


@dataclass
class _Candidate:
    tables: list[dict[str, Any]]  # the [[targets]] tables of one unit (a group: leader first, follow = 1, 2…)
    specs: tuple[TargetSpec, ...]
    note: str


def _unit(rng: np.random.Generator, lay: Layout, eye: F64, heading: float, reach: float,
          duration: float) -> _Candidate | None:
    unit = str(rng.choice(["person", "group", "robot", "cart", "disc"], p=[0.45, 0.2, 0.12, 0.12, 0.11]))
    kind = "person" if unit == "group" else unit
    behaviours = ["cross", "wander", "stop_and_go", "standing", "hidden"]
    p = [0.4, 0.25, 0.15, 0.1, 0.1] if kind == "person" else [0.45, 0.3, 0.15, 0.0, 0.1]
    behaviour = str(rng.choice(behaviours, p=p))
    draws = _kind_draws(rng, kind)
    size = 2 if unit != "group" else int(rng.integers(2, 4))
    offsets = [[0.0, rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 0.8)]]
    if size == 3:
        offsets.append([-rng.uniform(0.7, 0.9), -0.5 * offsets[0][1]] if rng.random() < 0.5
                       else [0.0, -offsets[0][1]])
    radius = PERSON_RADIUS_M  # a group's followers are checked on their trajectories (_unit_problem)
    if kind != "person":
        radius = draws["radius"] if kind == "disc" else 0.5 * math.hypot(*draws["size"])
    found = _target_path(rng, lay, behaviour, radius, eye, heading, reach)
    if found is None:
        return None
    pts, loop, dwell, behaviour = found
    start_s = 0.0 if rng.random() < 0.67 else rng.uniform(1.0, duration / 2)
    leader: dict[str, Any] = {"kind": kind, "waypoints": [list(q) for q in pts], "start_s": start_s, "loop": loop,
                              **draws}
    if dwell is not None:
        leader["dwell_s"] = dwell
    tables = [leader]
    if unit == "group":
        for off in offsets[: size - 1]:
            tables.append({"kind": "person", "follow": 1, "offset": off,
                           "size": [rng.uniform(0.05, 0.07), rng.uniform(0.15, 0.25)]})
    text = scenario_text({"name": "unit"}, {}, {}, {}, {}, tables)
    specs = parse_scenario(text).targets
    note = f"{'group of ' + str(len(tables)) if unit == 'group' else kind} {behaviour}"
    return _Candidate(tables, specs, note)


# --------------------------------------------------------------------------- checking


def frame_times(duration: float, rate_hz: float) -> F64:
    n = max(1, round(duration * rate_hz))
    step = max(1, int(round(rate_hz * CHECK_DT_S)))
    return np.arange(0, n, step) / rate_hz


def observer_track(sc: Scenario) -> F64:
    """The observer's true positions (n_frames, 2) as the simulator moves it."""
    dt = 1.0 / sc.scanner.rate_hz
    obs = Observer(sc.observer, dt)
    out = [obs.pose[:2].copy()]
    for _ in range(1, sc.n_frames):
        obs.step()
        out.append(obs.pose[:2].copy())
    return np.array(out)


def target_tracks(specs: tuple[TargetSpec, ...], times: F64) -> F64:
    """Body positions (times, targets, 2) of the targets, NaN before they appear."""
    return Targets(specs).positions(times)


def _unit_problem(lay: Layout, specs: tuple[TargetSpec, ...], xy: F64, observer: F64,
                  others: list[tuple[F64, float]]) -> str:
    """Why a unit's trajectories (times, k, 2) break the rules ("" when they do not)."""
    for j, spec in enumerate(specs):
        p = xy[:, j]
        ok = np.isfinite(p[:, 0])
        r = body_radius(spec)
        c = lay.clearance(p[ok])
        if len(c) and c.min() < r - 1e-6:
            return f"a {spec.kind} comes {c.min():.2f} m from the world (body {r:.2f} m)"
        d = np.hypot(*(p[ok] - observer[ok]).T)
        if len(d) and d.min() < r + OBSERVER_RADIUS_M + OBSERVER_GAP_M:
            return f"a {spec.kind} comes {d.min():.2f} m from the observer"
        for q, rq in others:
            both = ok & np.isfinite(q[:, 0])
            dd = np.hypot(*(p[both] - q[both]).T)
            if len(dd) and dd.min() < TARGET_GAP_M + 0.5 * (r + rq):
                return f"a {spec.kind} comes {dd.min():.2f} m from another target"
    return ""


def check_scenario(sc: Scenario, lay: Layout) -> None:
    """The rules of the suite, on the trajectories the simulator will produce; raises
    :class:`GenerationError` naming the first one broken."""
    track = observer_track(sc)
    c = lay.clearance(track)
    if c.min() < OBSERVER_RADIUS_M - 1e-6:
        raise GenerationError(f"{sc.name}: the observer comes {c.min():.2f} m from the world")
    times = frame_times(sc.duration_s, sc.scanner.rate_hz)
    idx = np.round(times * sc.scanner.rate_hz).astype(int)
    xy = target_tracks(sc.targets, times)
    for j, spec in enumerate(sc.targets):
        others = [(xy[:, i], body_radius(s)) for i, s in enumerate(sc.targets)
                  if i != j and not _same_group(sc.targets, i, j)]
        why = _unit_problem(lay, (spec,), xy[:, j:j + 1], track[idx], others)
        if why:
            raise GenerationError(f"{sc.name}: target {j + 1}: {why}")


def _same_group(specs: tuple[TargetSpec, ...], i: int, j: int) -> bool:
    lead_i = specs[i].follow or i + 1
    lead_j = specs[j].follow or j + 1
    return lead_i == lead_j


# --------------------------------------------------------------------------- the scenario


def generate_scenario(seed: int) -> str:
    """The scenario file of one seed (TOML text); deterministic."""
    rng = np.random.default_rng(seed)
    world_kind = str(rng.choice(list(WORLDS)))
    lay, start = WORLDS[world_kind](rng)
    model = str(rng.choice(list(SCANNER_MODELS), p=[0.4, 0.3, 0.3]))
    defaults = SCANNER_MODELS[model]
    per_m = {"s300": 0.003, "lms1xx": 0.002, "urg-04lx": 0.01}[model]
    fx = {"range_sigma_per_m": per_m, "mixed_pixels": rng.uniform(0.2, 0.8), "dropouts": rng.uniform(0.0, 0.02),
          "angle_jitter_deg": rng.uniform(0.0, 0.1), "time_skew": True}
    duration = float(round(rng.uniform(25.0, 45.0)))
    observer = observer_mode = None
    name = f"gen-{seed:05d}"
    head = {"name": name, "duration_s": duration, "seed": seed}
    world = {"walls": lay.walls, "boxes": lay.boxes}
    if lay.glass:
        world["glass"] = lay.glass
    for _ in range(TRIES):
        observer, observer_mode = _observer(rng, lay, start)
        sc = parse_scenario(scenario_text(head, {"model": model}, fx, world, observer, []))
        if lay.clearance(observer_track(sc)).min() >= OBSERVER_RADIUS_M:
            break
    else:  # the standing observer always fits (its start is free)
        observer = {k: v for k, v in (observer or {}).items() if k not in ("waypoints", "dwell_s")}
        observer_mode = "standing"
    assert observer is not None
    sc = parse_scenario(scenario_text(head, {"model": model}, fx, world, observer, []))
    track = observer_track(sc)
    times = frame_times(duration, sc.scanner.rate_hz)
    idx = np.round(times * sc.scanner.rate_hz).astype(int)
    eye, heading = start, math.radians(float(observer["start"][2]))
    n_targets = 0 if rng.random() < 0.2 else int(rng.integers(1, 11))
    tables: list[dict[str, Any]] = []
    notes: list[str] = []
    accepted: list[tuple[F64, float]] = []
    misses = 0  # candidates drawn since the last one accepted
    while len(tables) < n_targets and misses < TRIES:
        cand = _unit(rng, lay, eye, heading, defaults["max_range_m"], duration)
        misses += 1
        if cand is None or len(tables) + len(cand.tables) > min(n_targets + 1, MAX_TARGETS):
            continue
        xy = target_tracks(cand.specs, times)
        if _unit_problem(lay, cand.specs, xy, track[idx], accepted):
            continue
        misses = 0
        first = len(tables) + 1
        for t in cand.tables:
            t = dict(t)
            if "follow" in t:
                t["follow"] = first
            tables.append(t)
        accepted += [(xy[:, j], body_radius(s)) for j, s in enumerate(cand.specs)]
        notes.append(cand.note)
    comments = [f"generated by `artrack scenarios generate --seed {seed}` (services/sim/generate.py); regenerate "
                "rather than edit",
                f"world: {world_kind}: {', '.join(lay.notes)}",
                f"scanner: {model}; observer: {observer_mode}; targets: {len(tables)}"
                + (f" ({'; '.join(notes)})" if notes else " (a static world)")]
    text = scenario_text(head, {"model": model}, fx, world, observer, tables, comments=comments)
    check_scenario(parse_scenario(text, source=name), lay)
    return text


# --------------------------------------------------------------------------- TOML


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        x = round(float(v), 3)
        return repr(x if x != 0.0 else 0.0)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _table(name: str, d: dict[str, Any], *, array: bool = False) -> list[str]:
    out = [f"[[{name}]]" if array else f"[{name}]"]
    for k, v in d.items():
        if isinstance(v, list) and v and isinstance(v[0], list | tuple) and len(v) > 3:
            out.append(f"{k} = [")
            out += [f"  {_value(x)}," for x in v]
            out.append("]")
        else:
            out.append(f"{k} = {_value(v)}")
    return out


def scenario_text(head: dict[str, Any], scanner: dict[str, Any], effects_: dict[str, Any], world: dict[str, Any],
                  observer: dict[str, Any], targets: list[dict[str, Any]],
                  comments: tuple[str, ...] | list[str] = ()) -> str:
    """A scenario file from its tables (keys as in ``services/sim/scenario.py``), floats to the mm."""
    lines = [f"# {c}" for c in comments]
    lines += [f"{k} = {_value(v)}" for k, v in head.items()]
    for name, d in (("scanner", scanner), ("effects", effects_), ("world", world), ("observer", observer)):
        if d:
            lines += ["", *_table(name, d)]
    for t in targets:
        lines += ["", *_table("targets", t, array=True)]
    return "\n".join(lines) + "\n"


def scenario_file_name(seed: int) -> str:
    return f"gen-{seed:05d}.toml"


def layout_of(sc: Scenario, margin: float = 1.0) -> Layout:
    """A :class:`Layout` read back from a scenario file, to check it (:func:`check_scenario`): its walls,
    glass and boxes (furniture footprints beyond the boxes are not in the file), one region around them."""
    segs = np.array(sc.world.walls + sc.world.glass, float).reshape(-1, 4)
    pts = np.concatenate([segs.reshape(-1, 2), np.array(sc.world.boxes, float).reshape(-1, 5)[:, :2],
                          np.array([sc.observer.start[:2]])])
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return Layout("file", walls=list(sc.world.walls), glass=list(sc.world.glass), boxes=list(sc.world.boxes),
                  blocked=list(sc.world.boxes), regions=[(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))])
