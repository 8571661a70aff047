"""The scenario format (DESIGN §5): parsing, defaults, bundled scenarios and every validation error."""

from __future__ import annotations

import pytest

from services.sim.scenario import (
    ScannerSpec,
    Scenario,
    ScenarioError,
    TargetSpec,
    bundled_scenarios,
    load_scenario,
    scenario_path,
)

DESIGN_EXAMPLE = """
name = "corridor"
duration_s = 180.0
seed = 1

[scanner]              # defaults: the S300 as set up in the paper
rate_hz = 12.5
fov_deg = 180.0        # central span used
resolution_deg = 0.5
max_range_m = 9.6      # beyond: no return
range_sigma_m = 0.05   # range noise, 30-70 mm in the paper

[world]
walls = [[-2.0, -1.5, 30.0, -1.5], [-2.0, 1.5, 30.0, 1.5]]   # segments x1, y1, x2, y2 (m)
boxes = [[5.0, 1.2, 0.6, 0.4, 0.0]]                            # static boxes cx, cy, w, h, yaw_deg

[observer]             # the robot carrying the scanner
start = [0.0, 0.0, 0.0]            # x, y, yaw_deg
waypoints = [[20.0, 0.0], [20.0, 0.5]]
max_speed_mps = 0.3
max_turn_dps = 10.0
odom_noise = [0.02, 0.01]          # fractional translation and rotation error

[[targets]]
kind = "person"                    # "person" (two legs with a walking gait), "robot" (box), "disc"
waypoints = [[8.0, 1.0], [1.0, -1.0]]
speed_mps = 1.0
start_s = 0.0                      # appears at this time
loop = true
# size = [0.6, 0.45] for "robot" (length, width); radius = 0.2 for "disc"
"""


def test_design_example_parses_to_its_values() -> None:
    sc = load_scenario(DESIGN_EXAMPLE)
    assert sc.name == "corridor" and sc.duration_s == 180.0 and sc.seed == 1
    assert sc.scanner == ScannerSpec(12.5, 180.0, 0.5, 9.6, 0.05)
    assert sc.scanner.n_span == 541 and sc.scanner.n_fov == 361
    assert sc.world.walls == ((-2.0, -1.5, 30.0, -1.5), (-2.0, 1.5, 30.0, 1.5))
    assert sc.world.boxes == ((5.0, 1.2, 0.6, 0.4, 0.0),)
    assert sc.observer.waypoints == ((20.0, 0.0), (20.0, 0.5))
    assert sc.observer.odom_noise == (0.02, 0.01)
    assert sc.targets == (TargetSpec(waypoints=((8.0, 1.0), (1.0, -1.0)), kind="person", speed_mps=1.0,
                                     start_s=0.0, loop=True, size=(0.06, 0.2)),)
    assert sc.n_frames == 2250


def test_defaults_of_a_minimal_scenario() -> None:
    sc = load_scenario("seed = 3\n")
    assert sc.scanner == ScannerSpec() == ScannerSpec(12.5, 180.0, 0.5, 9.6, 0.05)
    assert sc.duration_s == 60.0 and sc.name == "scenario" and sc.targets == ()
    assert sc.observer.start == (0.0, 0.0, 0.0) and sc.observer.waypoints == ()
    assert (sc.observer.max_speed_mps, sc.observer.max_turn_dps) == (0.3, 10.0)
    t = load_scenario('[[targets]]\nkind = "robot"\nwaypoints = [[1, 2]]\n[[targets]]\nkind = "disc"\n'
                      'waypoints = [[0, 0]]\nradius = 0.3\n').targets
    assert t[0].size == (0.6, 0.45) and t[0].waypoints == ((1.0, 2.0),) and t[0].loop is True
    assert t[1].radius == 0.3 and t[1].size == (0.6, 0.6)


def test_bundled_scenarios_load(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert {"paper", "static", "crowded_lab", "new_shape", "zigzag"} <= set(bundled_scenarios())
    paper = load_scenario(scenario_path("paper"))
    assert paper.name == "paper" and paper.duration_s == 180.0
    assert [t.kind for t in paper.targets] == ["person", "person", "robot"]
    assert (paper.observer.max_speed_mps, paper.observer.max_turn_dps) == (0.3, 10.0)
    assert load_scenario("static").targets == ()
    crowded = load_scenario("crowded_lab")
    assert sum(t.kind == "person" for t in crowded.targets) == 6 and crowded.targets[-1].kind == "robot"
    new = load_scenario("new_shape")
    assert new.targets[-1].start_s == new.duration_s / 2 and new.targets[-1].size == (0.9, 0.6)
    assert all(t.start_s < new.duration_s / 2 for t in new.targets[:-1])
    p = tmp_path / "mine.toml"
    p.write_text("duration_s = 2.0\n")
    assert load_scenario(p).name == "mine" and load_scenario(str(p)).n_frames == 25


BAD = [
    ("colour = 1\n", "unknown key 'colour'"),
    ("[scanner]\nrate = 10\n", "[scanner]: unknown key 'rate'"),
    ("[world]\nwall = []\n", "[world]: unknown key 'wall'"),
    ("[observer]\nspeed = 1\n", "[observer]: unknown key 'speed'"),
    ("[[targets]]\nwaypoints = [[0, 0]]\nvelocity = 1\n", "targets[0]: unknown key 'velocity'"),
    ('duration_s = "long"\n', "duration_s: expected a number, got string"),
    ("duration_s = true\n", "duration_s: expected a number, got bool"),
    ("duration_s = 0\n", "duration 0 must be > 0"),
    ("duration_s = 1e308\n", "duration 1e+308 is above the limit 1e+06"),
    ("duration_s = inf\n", "duration_s: must be finite"),
    ("[scanner]\nresolution_deg = 0.1\n", "gives 2701 readings per telegram"),
    ("seed = 1.5\n", "seed: expected an integer"),
    ("seed = -1\n", "seed: must be ≥ 0"),
    ("name = 3\n", "name: expected a string"),
    ("[scanner]\nrate_hz = -1\n", "rate_hz: value -1 must be > 0"),
    ("[scanner]\nfov_deg = 300\n", "fov_deg: value 300 is above the limit 270"),
    ("[scanner]\nresolution_deg = 0.7\n", "not a whole multiple of resolution_deg"),
    ("[scanner]\nfov_deg = 180.25\n", "fov_deg 180.25° is not a whole multiple"),
    ("[scanner]\nmax_range_m = 100\n", "max_range_m: value 100 is above the limit 81.9"),
    ("[scanner]\nrange_sigma_m = -0.1\n", "range_sigma_m: value -0.1 must be ≥ 0"),
    ("scanner = 5\n", "[scanner]: expected a table, got integer"),
    ("[world]\nwalls = [[0, 0, 1]]\n", "walls[0]: expected a list of 4 numbers"),
    ("[world]\nwalls = [[0, 0, 0, 0]]\n", "walls[0]: a wall has zero length"),
    ('[world]\nwalls = [[0, 0, "a", 1]]\n', "walls[0][2]: expected a number, got string"),
    ("[world]\nboxes = [[0, 0, -1, 1, 0]]\n", "boxes[0]: size w = -1 must be > 0"),
    ("[world]\nboxes = [[0, 0, 1, 0, 0]]\n", "boxes[0]: size h = 0 must be > 0"),
    ("[observer]\nwaypoints = []\n", "[observer] waypoints: the waypoint list is empty"),
    ("[observer]\nwaypoints = [[1, 2, 3]]\n", "waypoints[0]: expected a list of 2 numbers"),
    ("[observer]\nmax_speed_mps = 3.5\n", "speed 3.5 m/s is above the 3 m/s limit"),
    ("[observer]\nmax_speed_mps = -0.1\n", "speed -0.1 must be ≥ 0"),
    ("[observer]\nmax_turn_dps = -5\n", "turn rate -5 must be ≥ 0"),
    ("[observer]\nstart = [0, 0]\n", "start: expected a list of 3 numbers"),
    ("[observer]\nodom_noise = [0.1, -0.1]\n", "odom_noise[1]: fractional noise -0.1 must be ≥ 0"),
    ("[[targets]]\nwaypoints = []\n", "targets[0].waypoints: the waypoint list is empty"),
    ("[[targets]]\nkind = \"person\"\n", "targets[0].waypoints: missing"),
    ("[[targets]]\nwaypoints = [[0, 0]]\nspeed_mps = 4.0\n", "speed 4 m/s is above the 3 m/s limit"),
    ("[[targets]]\nwaypoints = [[0, 0]]\nspeed_mps = -1\n", "speed -1 must be ≥ 0"),
    ('[[targets]]\nwaypoints = [[0, 0]]\nkind = "cat"\n', "unknown kind 'cat'"),
    ('[[targets]]\nwaypoints = [[0, 0]]\nkind = "robot"\nsize = [0.6, -0.4]\n', "size[1]: size -0.4 must be > 0"),
    ("[[targets]]\nwaypoints = [[0, 0]]\nsize = [0.0, 0.2]\n", "size[0]: size 0 must be > 0"),
    ('[[targets]]\nwaypoints = [[0, 0]]\nkind = "disc"\nradius = -0.2\n', "radius -0.2 must be > 0"),
    ('[[targets]]\nwaypoints = [[0, 0]]\nkind = "disc"\nsize = [1, 1]\n', "a disc has no size"),
    ('[[targets]]\nwaypoints = [[0, 0]]\nkind = "robot"\nradius = 1\n', "radius applies to discs only"),
    ("[[targets]]\nwaypoints = [[0, 0]]\nstart_s = -2\n", "start time -2 must be ≥ 0"),
    ("[[targets]]\nwaypoints = [[0, 0]]\nloop = 1\n", "loop: expected true or false"),
    ("[targets]\nwaypoints = [[0, 0]]\n", "got a single table"),
    ("targets = 3\n", "expected [[targets]] tables"),
    ("duration_s = \n", "not valid TOML"),
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m for _, m in BAD])
def test_every_validation_error_is_clear(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(text + "\n")
    assert message in str(info.value)
    assert isinstance(info.value, ValueError)


def test_missing_files_and_unknown_bundled_names() -> None:
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario("/nonexistent/x.toml")
    with pytest.raises(ScenarioError, match="no bundled scenario 'nope'.*paper"):
        scenario_path("nope")
    with pytest.raises(ScenarioError, match="no bundled scenario"):
        load_scenario("nope")


def test_error_names_the_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x80\xff")
    with pytest.raises(ScenarioError, match="binary.toml: not UTF-8"):
        load_scenario(binary)
    p = tmp_path / "bad.toml"
    p.write_text("[[targets]]\nwaypoints = [[0, 0]]\nspeed_mps = 9\n")
    with pytest.raises(ScenarioError, match=r"bad\.toml: targets\[0\]\.speed_mps"):
        load_scenario(p)


def test_scenario_is_frozen() -> None:
    sc = load_scenario("seed = 1\n")
    assert isinstance(sc, Scenario)
    with pytest.raises(AttributeError):
        sc.seed = 2  # type: ignore[misc]
