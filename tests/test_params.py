"""The parameter tree (common/config.py): `artrack params` round-trips, every key is reachable from a file, from
`--set` and from the environment, bad values and unknown keys are refused with the key in one line, presets
set what differs between scanners, and the stages use what the tree says."""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

import numpy as np
import pytest

from common.config import Params, ParamsError, load_params, presets
from tests.conftest import ROOT, artrack_cmd


def leaves(tree: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def other_values(value: Any) -> list[Any]:
    """Candidate non-default values of a leaf, tried in turn until one passes validation."""
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value - 1, value + 2]
    if isinstance(value, float):
        if not math.isfinite(value):
            return [1.0]
        return [value * 1.1 if value else 0.01, value * 0.9, value + 0.01, value - 0.01]
    if isinstance(value, str):
        return [value + "x"]
    if isinstance(value, list) and value and isinstance(value[0], list):  # [[a, b], ...]
        if value == [[0.95, 0.05], [0.05, 0.95]]:
            return [[[0.9, 0.1], [0.2, 0.8]]]
        changed = [list(r) for r in value]
        changed[0] = [changed[0][0], changed[0][1] + 1.0]
        return [changed]
    if isinstance(value, list) and value and isinstance(value[0], str):  # names: one fewer
        return [value[:-1]]
    if isinstance(value, list):
        return [[0.7, 0.3]] + ([[value[0], value[1] + 1.0]] if len(value) == 2 else [])
    raise AssertionError(f"no candidate for {value!r}")


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return json.dumps(v) if isinstance(v, list) else repr(v)


def choices(key: str) -> list[Any]:
    """The other values of a leaf whose field is a ``Literal`` (a choice among names), else none."""
    model: Any = Params
    *tables, leaf = key.split(".")
    for t in tables:
        model = model.model_fields[t].annotation
    annotation = model.model_fields[leaf].annotation
    return list(get_args(annotation)) if get_origin(annotation) is Literal else []


def non_default(key: str, value: Any) -> tuple[Any, Params]:
    for cand in [c for c in choices(key) if c != value] + other_values(value):
        try:
            return cand, Params().with_overrides({key: cand})
        except ParamsError:
            continue
    raise AssertionError(f"{key}: no valid non-default value among {other_values(value)}")


def get(params: Params, key: str) -> Any:
    node: Any = params.as_dict()
    for part in key.split("."):
        node = node[part]
    return node


DEFAULT_LEAVES = list(leaves(Params().as_dict()))


def test_the_tree_has_the_four_tables_and_the_papers_values() -> None:
    p = Params()
    assert set(p.as_dict()) == {"scanner", "background", "classifier", "tracker", "limits"}
    assert (p.scanner.max_range_m, p.scanner.rate_hz, p.scanner.fov_deg) == (9.6, 12.5, 180.0)  # section I.A
    assert p.background.attenuation.delta_m == 0.4 and p.background.attenuation.sigma_window == 10  # eq. 4
    assert (p.background.attenuation.w_min, p.background.attenuation.w_max) == (1, 20)  # eq. 6
    art = p.classifier.fuzzy_art
    assert (art.rho, art.alpha, art.beta, art.max_categories) == (0.85, 1e-6, 1.0, 10)  # section V
    v = p.classifier.voting
    assert (v.b_min, v.b_max, v.dominance_margin, v.forget_every) == (0.0, 50.0, 15.0, 10)  # eq. 8
    assert p.tracker.nis_window == 20  # K of eq. 10
    assert len(DEFAULT_LEAVES) > 100


@pytest.mark.parametrize("key,value", DEFAULT_LEAVES, ids=[k for k, _ in DEFAULT_LEAVES])
def test_every_key_is_reachable_from_a_file_from_set_and_from_the_environment(key: str, value: Any,
                                                                                tmp_path: Path) -> None:
    new, expected = non_default(key, value)
    table, _, leaf = key.rpartition(".")
    f = tmp_path / "p.toml"
    f.write_text(f"[{table}]\n{leaf} = {toml_value(new)}\n")
    env_name = "ARTRACK__" + key.upper().replace(".", "__")
    for got in (load_params(files=[f], environ={}), load_params(sets=[f"{key}={toml_value(new)}"], environ={}),
                load_params(environ={env_name: toml_value(new)})):
        assert got == expected and get(got, key) != value
        assert got.hash != Params().hash


def test_precedence_defaults_preset_file_environment_set(tmp_path: Path) -> None:
    f = tmp_path / "p.toml"
    f.write_text("[scanner]\nmax_range_m = 7.0\nrate_hz = 11.0\n")
    env = {"ARTRACK__SCANNER__RATE_HZ": "13.0"}
    p = load_params(preset="urg-04lx", files=[f], sets=["scanner.rate_hz=14.0"], environ=env)
    assert p.scanner.model == "urg-04lx" and p.scanner.span_deg == 240.0  # the preset
    assert p.scanner.max_range_m == 7.0  # the file over the preset
    assert p.scanner.rate_hz == 14.0  # --set over the environment over the file
    assert load_params(files=[f], environ=env).scanner.rate_hz == 13.0
    assert load_params(environ={"ARTRACK_PARAMS": str(f), "ARTRACK_PRESET": "lms1xx"}).scanner.max_range_m == 7.0


@pytest.mark.parametrize("name", ["s300", "lms1xx", "urg-04lx", "utm-30lx"])
def test_presets_set_what_differs_between_scanners(name: str) -> None:
    assert name in presets()
    p = load_params(preset=name, environ={})
    assert p.scanner.model == name
    expected = {"s300": (12.5, 9.6, 180.0), "lms1xx": (50.0, 20.0, 270.0), "urg-04lx": (10.0, 5.6, 240.0),
                "utm-30lx": (40.0, 30.0, 270.0)}[name]
    assert (p.scanner.rate_hz, p.scanner.max_range_m, p.scanner.fov_deg) == expected
    if name == "s300":
        assert p == Params()  # the defaults are the paper's S300


@pytest.mark.parametrize("item,words", [
    ("classifier.fuzzy_art.rho=1.5", ["classifier.fuzzy_art.rho", "1.5", "less than or equal to 1"]),
    ("classifier.fuzzy_art.rhoo=0.9", ["unknown parameter", "classifier.fuzzy_art.rhoo", "rho"]),
    ("classifier.fuzzy.rho=0.9", ["unknown parameter table", "classifier.fuzzy"]),
    ("scanner.rate_hz=fast", ["scanner.rate_hz", "'fast'", "valid number"]),
    ("tracker.management.confirmation.familiar.m=2.5", ["tracker.management.confirmation.familiar.m", "2.5",
                                                         "integer"]),
    ("tracker.management.confirmation.familiar.m=9", ["tracker.management.confirmation.familiar",
                                                       "m (9) must not exceed n (6)"]),
    ("background.attenuation.w_init=30", ["background.attenuation", "w_max"]),
    ("nonsense", ["key=value"]),
])
def test_a_bad_value_or_unknown_key_is_refused_with_the_key(item: str, words: list[str]) -> None:
    with pytest.raises(ParamsError) as err:
        load_params(sets=[item], environ={})
    text = str(err.value)
    assert "\n" not in text and all(w in text for w in words), text


def test_bad_files_are_refused_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[scanner\nrate_hz = 1\n")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[tracker.jpda]\np_detection = 0.8\n")
    for f, words in ((tmp_path / "missing.toml", ["no such parameter file"]), (bad, ["not valid TOML"]),
                     (unknown, [str(unknown), "tracker.jpda.p_detection", "p_detect"])):
        with pytest.raises(ParamsError) as err:
            load_params(files=[f], environ={})
        assert all(w in str(err.value) for w in words), str(err.value)
    with pytest.raises(ParamsError, match="no preset 'hokuyo'"):
        load_params(preset="hokuyo", environ={})


def test_artrack_params_round_trips_and_cli_errors_exit_2(tmp_path: Path) -> None:
    out = subprocess.run(artrack_cmd("params", "--preset", "lms1xx", "--set", "classifier.fuzzy_art.rho=0.9"),
                         cwd=ROOT, capture_output=True, text=True, timeout=60, check=True).stdout
    f = tmp_path / "p.toml"
    f.write_text(out)
    again = subprocess.run(artrack_cmd("params", "--params", str(f)), cwd=ROOT, capture_output=True, text=True,
                           timeout=60, check=True).stdout
    assert again == out
    p = load_params(files=[f], environ={})
    assert p.classifier.fuzzy_art.rho == 0.9 and p.scanner.model == "lms1xx"
    assert out.splitlines()[0] == f"# artrack parameters, hash {p.hash}"
    for cmd in (("params", "--set", "tracker.jpda.p_detect=2"), ("eval", "paper", "--out", str(tmp_path / "e"),
                                                                  "--set", "tracker.jpda.p_detect=2")):
        r = subprocess.run(artrack_cmd(*cmd), cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "tracker.jpda.p_detect" in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_metrics_json_carries_the_tree_and_its_hash(tmp_path: Path) -> None:
    from services.eval.run import evaluate

    evaluate("static", tmp_path / "e", figures=False, max_frames=20, sets=("classifier.fuzzy_art.rho=0.9",))
    written = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert written["params"]["classifier"]["fuzzy_art"]["rho"] == 0.9
    assert written["params"]["background"]["attenuation"]["sigma_max_m"] is None  # inf (no cap): null in JSON
    assert written["params_hash"] == Params().with_overrides({"classifier.fuzzy_art.rho": 0.9}).hash


def test_the_stages_use_what_the_tree_says() -> None:
    """A few keys, one per stage, change what the stage does (the tree is not only printed)."""
    from common import schema
    from services.background.pipeline import BackgroundStage
    from services.classifier.pipeline import ClassifierStage
    from services.tracker.pipeline import TrackerStage

    assert BackgroundStage(load_params(sets=["scanner.max_range_m=5.0"], environ={})).max_range_m == 5.0
    c = ClassifierStage(load_params(sets=["classifier.fuzzy_art.rho=0.5", "classifier.fuzzy_art.max_categories=3"],
                                    environ={}))
    assert c.art.rho == 0.5 and c.art.max_categories == 3
    # the tracker confirms after m hits (the unfamiliar rule: no classifier votes): a target moving at 2 m/s
    confirmed_at = {}
    for m in (2, 4):
        t = TrackerStage(load_params(sets=[f"tracker.management.confirmation.unfamiliar.m={m}"], environ={}))
        for k in range(12):
            z = np.array([[2.0 + 0.16 * k, 1.0]])  # 2 m/s
            tracks, _ = t.on_clusters(schema.Clusters(
                robot="r", seq=k, stamp=0.08 * k, scan_seq=k, pose=np.zeros(3), points=z, offsets=np.array([0, 1]),
                cog=z, features=np.zeros((1, 14)), category=np.array([-1]), dominant=np.array([False]),
                beam_span=np.zeros((1, 2), np.int32), votes=np.zeros(0)))
            if tracks.confirmed.any():
                confirmed_at[m] = k
                break
    assert confirmed_at[2] < confirmed_at[4]


def test_the_fleet_rule_file_is_a_valid_tree_that_grades_confirmation() -> None:
    """deploy/fleet/fleet-rule.toml (docs/fleet.md): viewpoint-free features, and the default rules; by default
    a track of another robot's categories seen moving confirms on fewer hits than today's 4 of 6, one of
    categories it saw on static structure on more motion, and a robot's own categories on its rules of
    before (4 of 6 at 0.3 m, outlier off), within a window of 6 frames as before."""
    from pathlib import Path

    from common.config import load_params

    path = Path(__file__).resolve().parents[1] / "deploy" / "fleet" / "fleet-rule.toml"
    p = load_params(files=[path])
    conf = p.tracker.management.confirmation
    assert p.classifier.features.viewpoint_free and p.classifier.fleet.enabled and p.classifier.voting.per_origin
    for own in (conf.familiar, conf.unfamiliar, conf.novel, conf.static):
        assert (own.m, own.n, own.min_displacement_m) == (4, 6, 0.3)
    assert not conf.outlier.enabled and conf.window == 6
    from common.schema import FAMILIAR, FLEET_MOVING, FLEET_NOVEL, FLEET_STATIC
    from tests.test_tracker_management import _walk

    mc = p.tracker.management
    walks = {e: _walk(mc, e, 40) for e in (FAMILIAR, FLEET_MOVING, FLEET_STATIC, FLEET_NOVEL)}
    assert walks == {FLEET_MOVING: 2, FAMILIAR: 3, FLEET_NOVEL: 3, FLEET_STATIC: 6}
