"""The false-moving-beam diagnostic (services/eval/moving_causes.py) on an augmented recording of a moving robot
with odometry: it runs the chain and its true-motion stage side by side with the defaults (the static memory
among them), gives every false moving beam one cause, and the truth stage's memory acts as the chain's does."""

from __future__ import annotations

import math

import pytest

from services.eval.moving_causes import diagnose
from tests.conftest import need_data

SCENE = "services/sim/scenarios/augment_mit_csail.toml"


@pytest.mark.parametrize("memory", ["true", "false"])
def test_every_false_moving_beam_has_one_cause(memory: str) -> None:
    need_data("mit-csail.clf.gz")
    d = diagnose(SCENE, frames=60, sets=(f"background.static_memory.enabled={memory}",))
    assert d["truth"] and d["scans"] >= 50
    assert d["false_moving_per_scan"] > 0.0
    assert math.isclose(sum(d["by_cause_per_scan"].values()), d["false_moving_per_scan"], rel_tol=1e-9)
