#!/usr/bin/env python3
"""Measure the fleet benefit: does robot B confirm its first tracks sooner with robot A's model?

    python deploy/fleet/fleet_benefit.py --out /tmp/artrack-benefit [--seeds 10 11 12] [--duration 40]

For each seed (the scenarios' ``seed`` replaced; the world stays the same), two runs of robot B's full
pipeline (real processes, sim in lockstep so that both runs see exactly the same frames):

- **fleet**: robot A (r1, ``fleet_robot_a.toml``) runs its whole scenario first and learns; its classifier
  stays up. Then robot B (r2, ``fleet_robot_b.toml``) starts with an empty model file; its classifier
  queries the fleet at start (``<fleet>/*/classifier/model``, through r2's router and the fleet router over
  mutual TLS), merges A's model and classifies with it from frame 0;
- **alone**: robot B's router not connected to any fleet, an empty model file: B starts knowing nothing.

For both, the laptop-side watcher pairs B's ``Tracks`` with the simulator's ``Truth`` of the same scan and
records the first frame at which a confirmed track lies within 0.5 m of a target of each kind (person,
robot), in the world frame. Prints one JSON object (also written to ``--out/benefit.json``).
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fleet_run as fr  # noqa: E402

RATE_HZ = 12.5


def with_seed(src: Path, seed: int, out: Path) -> Path:
    """A copy of scenario ``src`` with another seed (the world and the targets unchanged)."""
    text, n = re.subn(r"(?m)^seed\s*=\s*\d+", f"seed = {seed}", src.read_text())
    if n != 1:
        raise ValueError(f"{src}: no single top-level seed line")
    dst = out / f"{src.stem}-seed{seed}.toml"
    dst.write_text(text)
    return dst


def run_b(out: Path, scenario_a: Path, scenario_b: Path, with_fleet: bool, duration_a: float,
          duration_b: float) -> dict[str, Any]:
    """One run of robot B (r2), after robot A (r1) learned when ``with_fleet``; B's first confirmed frames."""
    procs = fr.Processes(out / "logs")
    net = fr.FleetNet(out / "fleet", procs, ["r1", "r2"]).make()
    session = watch = None
    try:
        a_model_categories, a_model_max_vote = 0, 0.0
        if with_fleet:
            net.start_fleet_router()
            net.start_robot_router("r1")
            net.start_robot_router("r2")
            session = net.laptop_session()
        else:
            net.start_robot_router("r2", standalone=True)
            session = net.robot_session("r2")
        watch = fr.FleetWatch(session, net.fleet, rate_hz=RATE_HZ, track_robots=("r2",))
        if with_fleet:
            a = fr.RobotPipeline(procs, "r1", net.endpoint("r1"), scenario_a, out / "state", net.fleet,
                                 duration_s=duration_a)
            a.start_services()
            fr.wait_alive(session, net.fleet, "r1", ("background", "classifier", "tracker"), 60.0, procs)
            a.start_source()
            fr.wait_for(a.sim_done, 600.0, procs, "robot A's run", period=0.5)
            fr.wait_for(lambda: watch.extra("r1", "classifier").get("model_version")
                        == getattr(watch.latest_model("r1"), "version", None), 10.0, procs,
                        "robot A's last model published")
            m = watch.latest_model("r1")
            a_model_categories = len(m.votes) if m is not None else 0
            a_model_max_vote = float(max(m.votes)) if m is not None and len(m.votes) else 0.0
        b = fr.RobotPipeline(procs, "r2", net.endpoint("r2"), scenario_b, out / "state", net.fleet,
                             duration_s=duration_b)
        b.start_services()
        fr.wait_alive(session, net.fleet, "r2", ("background", "classifier", "tracker"), 60.0, procs)
        t0 = time.monotonic()
        b.start_source()
        fr.wait_for(b.sim_done, 600.0, procs, "robot B's run", period=0.5)
        time.sleep(1.0)
        first = watch.first["r2"]
        return {
            "with_fleet": with_fleet,
            "a_model_categories": a_model_categories,
            "b_fleet_models_at_end": watch.extra("r2", "classifier").get("fleet_models"),
            "b_view_at_end": watch.view("r2")[1],
            "first_confirmed_frame": dict(first.tracked),
            "first_confirmed_s": {k: round(v / RATE_HZ, 2) for k, v in first.tracked.items()},
            "first_visible_frame": dict(first.visible),
            "early_clusters": dict(first.early_clusters),
            "a_model_max_vote": a_model_max_vote,
            "frames": first.frames,
            "tracks_confirmed": watch.extra("r2", "tracker").get("confirmed"),
            "wall_s": round(time.monotonic() - t0, 1),
        }
    finally:
        if watch is not None:
            watch.close()
        if session is not None:
            session.close()
        procs.stop_all()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[10, 11, 12])
    p.add_argument("--duration", type=float, default=40.0, help="simulated seconds of robot B (default 40)")
    p.add_argument("--a-duration", type=float, default=None,
                   help="simulated seconds robot A learns before B starts (default: until the targets are out "
                        "of its sight, so that A's votes are at their height)")
    args = p.parse_args(argv)
    out: Path = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    runs: list[dict[str, Any]] = []
    for seed in args.seeds:
        sa = with_seed(fr.FLEET_SCENARIOS["r1"], seed, out)
        sb = with_seed(fr.FLEET_SCENARIOS["r2"], seed, out)
        a_duration = args.a_duration or fr.targets_gone_frame([sa]) / RATE_HZ
        for with_fleet in (True, False):
            res = run_b(out / f"seed{seed}-{'fleet' if with_fleet else 'alone'}", sa, sb, with_fleet, a_duration,
                        args.duration)
            res["seed"] = seed
            res["a_duration_s"] = round(a_duration, 2)
            runs.append(res)
            print(json.dumps(res), file=sys.stderr, flush=True)
    summary: dict[str, Any] = {}
    for kind in ("person", "robot"):
        for cond, flag in (("fleet", True), ("alone", False)):
            frames = [r["first_confirmed_frame"].get(kind) for r in runs if r["with_fleet"] == flag]
            got = [f for f in frames if f is not None]
            summary[f"{kind}_{cond}_frames"] = frames
            summary[f"{kind}_{cond}_median_s"] = round(statistics.median(got) / RATE_HZ, 2) if got else None
    result = {"runs": runs, "summary": summary}
    (out / "benefit.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
