"""The fast in-process simulator: frame layout, telegrams through the driver's codec, determinism, range
noise and the truth it reports."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from common import schema
from services.driver.s300 import decode_bytes
from services.sim.scenario import load_scenario
from services.sim.simulator import NO_RETURN, Simulator, odom_message, truth_message

SMALL = """
duration_s = 4.0
seed = 7
[world]
walls = [[-1, -3, 12, -3], [-1, 3, 12, 3]]
boxes = [[3.0, 2.2, 0.8, 0.6, 20.0]]
[observer]
waypoints = [[1.5, 0.3]]
[[targets]]
waypoints = [[2.0, -1.0], [4.5, 1.0]]
[[targets]]
kind = "robot"
waypoints = [[4.0, -2.0], [4.0, 0.0]]
speed_mps = 0.5
[[targets]]
kind = "disc"
waypoints = [[2.5, 1.0]]
start_s = 2.0
"""


def stream_digest(sim: Simulator) -> str:
    h = hashlib.sha256()
    for f in sim.frames():
        h.update(f.telegram)
    return h.hexdigest()


def test_frame_layout_and_stamps() -> None:
    sim = Simulator(load_scenario(SMALL))
    frames = list(sim.frames())
    assert sim.n_frames == len(frames) == round(4.0 * 12.5) == 50
    for k, f in enumerate(frames):
        assert f.index == k and f.stamp == k / 12.5
        assert f.words.dtype == np.uint16 and f.words.shape == (541,)
        assert f.beam_hit.dtype == np.int32 and f.beam_hit.shape == (361,)
        assert np.all(f.words[sim.fov][f.beam_hit == -1] == NO_RETURN)
        assert np.all(f.words[sim.fov][f.beam_hit >= 0] < NO_RETURN)
        assert f.poses.shape == (len(f.ids), 3) and f.sizes.shape == (len(f.ids), 2)
    assert frames[0].ids.tolist() == [1, 2] and frames[-1].ids.tolist() == [1, 2, 3]
    assert frames[-1].kinds == ["person", "robot", "disc"]
    assert frames[-1].sizes.tolist() == [[0.06, 0.2], [0.6, 0.45], [0.4, 0.4]]
    seen = set(np.concatenate([f.beam_hit for f in frames]).tolist())
    assert {-1, 0, 1, 2, 3} <= seen


def test_other_geometries_by_configuration() -> None:
    sim = Simulator(load_scenario("duration_s = 0.4\n[scanner]\nresolution_deg = 1.0\nfov_deg = 270\n"
                                  "rate_hz = 10\n"))
    f = next(iter(sim.frames()))
    assert f.words.shape == (271,) and f.beam_hit.shape == (271,) and sim.n_frames == 4
    assert sim.angle_increment == pytest.approx(math.radians(1.0))


def test_telegrams_decode_with_the_driver_codec() -> None:
    sim = Simulator(load_scenario(SMALL))
    frames = list(sim.frames())
    telegrams, stats = decode_bytes(b"".join(f.telegram for f in frames))
    assert len(telegrams) == 50 and stats["crc_errors"] == 0
    for f, tel in zip(frames, telegrams, strict=True):
        assert tel.scan == f.index and tel.telegram == f.index and tel.protocol == "1.03"
        assert np.array_equal(tel.words, f.words)


def test_same_seed_gives_byte_identical_telegrams() -> None:
    sc = load_scenario(SMALL)
    a, b = Simulator(sc), Simulator(load_scenario(SMALL))
    assert stream_digest(a) == stream_digest(b) == stream_digest(a)  # also a second pass of the same one
    other = load_scenario(SMALL.replace("seed = 7", "seed = 8"))
    assert stream_digest(Simulator(other)) != stream_digest(a)


def test_range_noise_is_gaussian_with_the_configured_sigma() -> None:
    sc = load_scenario("duration_s = 8\nseed = 3\n[scanner]\nrange_sigma_m = 0.05\n"
                       "[world]\nwalls = [[4, -30, 4, 30]]\n")
    sim = Simulator(sc, telegrams=False)
    fov = sim.fov_angles
    ahead = np.abs(fov) < math.radians(60)
    true_cm = 400.0 / np.cos(fov[ahead])
    err = np.concatenate([f.words[sim.fov][ahead] - true_cm for f in sim.frames()]) / 100.0
    assert err.size > 10_000
    assert err.std() == pytest.approx(0.05, rel=0.04)
    assert abs(err.mean()) < 0.002
    assert np.mean(np.abs(err) < 0.05) == pytest.approx(0.683, abs=0.02)  # Gaussian, not uniform


def test_truth_and_odom_messages_round_trip() -> None:
    sim = Simulator(load_scenario(SMALL))
    f = list(sim.frames())[30]
    truth = truth_message(f, "sim1", 30)
    back = schema.decode(schema.encode(truth), schema.Truth)
    assert schema.messages_equal(truth, back)
    assert back.scan_seq == 30 and back.stamp == 30 / 12.5 and back.ids.tolist() == [1, 2, 3]
    assert np.array_equal(back.beam_hit, f.beam_hit) and np.array_equal(back.observer, f.true_pose)
    odom = schema.decode(schema.encode(odom_message(f, "sim1", 30)), schema.Odom)
    assert (odom.x, odom.y, odom.theta) == tuple(f.odom) and odom.stamp == f.stamp and odom.seq == 30
    assert odom.speed == pytest.approx(f.odom_vw[0]) and 0.0 < odom.speed <= 0.3 * 1.1
