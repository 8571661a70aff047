"""The category model: file persistence, refusal of bad files, the fleet merge rule, and the stage."""

from __future__ import annotations

import os
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import schema
from common.config import Params
from services.classifier.model import FleetModels, ModelFileError, ModelStore, merge_models, newer
from services.classifier.pipeline import ClassifierStage


def make_model(origin: str, version: int, c: int, seed: int, epoch: int = 0, motion: bool = False) -> schema.Model:
    """A random model; ``motion``: with a motion record that differs by origin and version (so that two
    robots' copies of one category, bit-identical weights, have different records)."""
    rng = np.random.default_rng(seed)
    x = rng.random((c, 14))
    record = None
    if motion:
        record = np.random.default_rng([seed, version, sum(map(ord, origin))]).integers(0, 40, (c, 2)).astype(float)
    return schema.Model(robot=origin, seq=version, stamp=0.0, origin=origin, version=version,
                        weights=np.concatenate([x, 1 - x], axis=1).reshape(c, 28),
                        votes=rng.integers(0, 51, c).astype(float), origins=[origin] * c, iteration=3,
                        epoch=epoch, motion=record)


# --------------------------------------------------------------------------- persistence


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    store = ModelStore(tmp_path / "robot" / "model.msgpack")
    assert store.load() is None
    m = make_model("a", 7, 4, 1)
    store.save(m)
    got = store.load()
    assert got is not None and schema.messages_equal(got, m)
    assert [p.name for p in (tmp_path / "robot").iterdir()] == ["model.msgpack"]  # no temp file left


def test_corrupt_file_refused_and_kept_aside(tmp_path: Path) -> None:
    path = tmp_path / "model.msgpack"
    path.write_bytes(b"\x93not a model at all")
    store = ModelStore(path)
    with pytest.raises(ModelFileError, match="refused"):
        store.load()
    aside = list(tmp_path.glob("model.msgpack.rejected-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == b"\x93not a model at all"
    assert not path.exists()
    store.save(make_model("a", 1, 1, 2))  # a new model does not overwrite the rejected file
    assert aside[0].read_bytes() == b"\x93not a model at all"


def test_foreign_version_refused(tmp_path: Path) -> None:
    obj = msgpack.unpackb(schema.encode(make_model("a", 1, 2, 3)), raw=False)
    obj["v"] = "2.0"
    path = tmp_path / "model.msgpack"
    path.write_bytes(msgpack.packb(obj, use_bin_type=True))
    with pytest.raises(ModelFileError, match="newer"):
        ModelStore(path).load()
    assert len(list(tmp_path.glob("*.rejected-*"))) == 1


def test_bad_model_never_replaces_a_good_file(tmp_path: Path) -> None:
    store = ModelStore(tmp_path / "model.msgpack")
    good = make_model("a", 3, 2, 4)
    store.save(good)
    bad = make_model("a", 4, 2, 5)
    bad.weights = bad.weights * 3.0  # outside [0, 1]
    with pytest.raises(ModelFileError, match="invalid"):
        store.save(bad)
    got = store.load()
    assert got is not None and schema.messages_equal(got, good)


def test_unwritable_folder_gives_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    store = ModelStore(blocker / "model.msgpack")
    with pytest.raises(ModelFileError, match="cannot save model"):
        store.save(make_model("a", 1, 1, 6))
    if os.geteuid() != 0:  # root ignores permissions
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(ModelFileError, match="permission denied"):
            ModelStore(ro / "model.msgpack").save(make_model("a", 1, 1, 6))


# --------------------------------------------------------------------------- fleet merge

models_strategy = st.lists(
    st.tuples(st.sampled_from(["own", "r1", "r2", "r3"]), st.integers(0, 4), st.integers(0, 3),
              st.integers(0, 5), st.integers(0, 2), st.booleans()),
    min_size=1, max_size=12,
)


def view_after(offers: list[schema.Model], own: schema.Model | None) -> tuple[bytes, bytes, list[str], bytes]:
    fleet = FleetModels("own")
    for m in offers:
        fleet.offer(m)
    v = fleet.view(own)
    return v.weights.tobytes(), v.votes.tobytes(), v.origins, v.motion.tobytes()


@settings(max_examples=150, deadline=None)
@given(specs=models_strategy, perm_seed=st.integers(0, 2**31 - 1))
def test_merge_is_order_independent_and_idempotent(specs: list[tuple[str, int, int, int, int, bool]],
                                                   perm_seed: int) -> None:
    """Whatever the order of arrival, the view (weights, votes, origins and the motion records, some models
    with one and some without) is the same, and offering models again changes nothing."""
    offers = [make_model(o, v, c, s, e, m) for o, v, c, s, e, m in specs]
    own = make_model("own", 0, 2, 99)
    ref = view_after(offers, own)
    rng = np.random.default_rng(perm_seed)
    shuffled = [offers[i] for i in rng.permutation(len(offers))]
    assert view_after(shuffled, own) == ref
    assert view_after(offers + offers, own) == ref  # merging the same models again changes nothing
    # the view is a function of the latest model per origin only
    latest: dict[str, schema.Model] = {}
    for m in offers:
        if m.origin == "own":
            continue
        cur = latest.get(m.origin)
        if cur is None or newer(m, cur):
            latest[m.origin] = m
    assert view_after(list(latest.values()), own) == ref


def test_a_newer_epoch_is_taken_at_once_whatever_its_version() -> None:
    """A robot that lost its model file starts a new epoch at version 0: the fleet takes it instead of the
    older epoch's higher-version model; a late model of the old epoch is not taken back."""
    fleet = FleetModels("own")
    old = make_model("r1", 40, 3, 1, epoch=1_700_000_000_000_000_000)
    assert fleet.offer(old)
    restarted = make_model("r1", 0, 1, 2, epoch=1_800_000_000_000_000_000)
    assert fleet.offer(restarted)
    assert fleet.latest["r1"] is restarted
    view = fleet.view(None)
    assert view.count == 1 and np.array_equal(view.weights, restarted.weights)
    assert not fleet.offer(make_model("r1", 41, 3, 3, epoch=old.epoch))  # the old epoch, later version
    assert fleet.latest["r1"] is restarted and fleet.older_epoch == 1


def test_within_one_epoch_the_higher_version_wins_and_ties_are_ordered_by_content() -> None:
    e = 5
    a, b = make_model("r1", 3, 2, 1, epoch=e), make_model("r1", 2, 2, 2, epoch=e)
    for first, second in ((a, b), (b, a)):
        fleet = FleetModels("own")
        fleet.offer(first)
        fleet.offer(second)
        assert fleet.latest["r1"] is a
    x, y = make_model("r1", 3, 2, 7, epoch=e), make_model("r1", 3, 2, 8, epoch=e)
    big = max(x, y, key=lambda m: m.weights.tobytes() + b"|" + m.votes.tobytes())
    for first, second in ((x, y), (y, x)):
        fleet = FleetModels("own")
        fleet.offer(first)
        fleet.offer(second)
        assert fleet.latest["r1"] is big


def test_epochs_are_bounded_on_receive_and_old_files_are_epoch_0(tmp_path: Path) -> None:
    from services.classifier.model import FleetModelRefused, new_epoch

    fleet = FleetModels("own", max_epoch=Params().limits.max_model_epoch)
    for bad in (-1, 2**62 + 1):
        with pytest.raises(FleetModelRefused, match="epoch"):
            fleet.offer(make_model("r1", 1, 1, 1, epoch=bad))
    assert not fleet.latest
    # a model message and a model file written before epochs (no epoch key) are epoch 0
    m = make_model("a", 4, 2, 3)
    raw = msgpack.unpackb(schema.encode(m), raw=False)
    del raw["epoch"]
    assert schema.decode(msgpack.packb(raw, use_bin_type=True), schema.Model).epoch == 0
    (tmp_path / "model.msgpack").write_bytes(msgpack.packb(raw, use_bin_type=True))  # the bare older form
    loaded = ModelStore(tmp_path / "model.msgpack", "a").load()
    assert loaded is not None and loaded.epoch == 0 and loaded.version == 4
    assert new_epoch(0) == 1 and new_epoch(123) == 123 and new_epoch() > 1_700_000_000 * 10**9


def test_merge_rule_own_first_duplicates_once_with_max_vote() -> None:
    a = make_model("a", 1, 3, 10)
    b = make_model("b", 1, 2, 11)
    b.weights = np.concatenate([a.weights[1:2], b.weights[1:2]])  # b's first category equals a's second
    b.votes = np.array([50.0, 1.0])
    v = merge_models({"b": b, "a": a, "own": make_model("own", 1, 1, 12)}, own="own")
    assert v.count == 1 + 3 + 1
    assert v.origins == ["own", "a", "a", "a", "b"]
    assert v.votes[2] == 50.0  # the duplicate kept once, with the larger vote
    np.testing.assert_array_equal(v.weights[4], b.weights[1])


# --------------------------------------------------------------------------- the stage


def arc_scan(seq: int, centre: tuple[float, float], radius: float = 0.06) -> schema.Moving:
    """A stationary scanner's scan with one leg-like arc in front of a 5 m wall."""
    n, amin, inc = 361, -np.pi / 2, np.deg2rad(0.5)
    a = amin + inc * np.arange(n)
    ranges = np.full(n, 5.0)
    cx, cy = centre
    d = np.hypot(cx, cy)
    half = np.arcsin(radius / d)
    hit = np.abs(a - np.arctan2(cy, cx)) < half
    # range to the near side of the circle along each beam
    proj = cx * np.cos(a) + cy * np.sin(a)
    disc = proj**2 - (d**2 - radius**2)
    ranges[hit] = proj[hit] - np.sqrt(np.maximum(disc[hit], 0.0))
    beams = np.flatnonzero(hit).astype(np.int32)
    pts = np.stack([ranges[beams] * np.cos(a[beams]), ranges[beams] * np.sin(a[beams])], axis=1)
    return schema.Moving(robot="r", seq=seq, stamp=seq * 0.08, scan_seq=seq, ranges=ranges.astype(np.float32),
                         angle_min=amin, angle_increment=inc, moving=hit, points=pts, beams=beams,
                         pose=np.zeros(3))


def verified(seq: int, clusters: list[int], tracks: list[int]) -> schema.Verified:
    return schema.Verified(robot="r", seq=seq, stamp=0.0, scan_seq=seq, clusters=np.array(clusters, np.int32),
                           track_ids=np.array(tracks, np.int32), occluded=np.zeros((0, 2), np.int32))


def test_stage_learns_only_verified_and_votes() -> None:
    stage = ClassifierStage(robot="a")
    c0 = stage.on_moving(arc_scan(0, (2.0, 0.3)))
    assert c0.category.tolist() == [-1] and c0.dominant.tolist() == [False]
    assert c0.beam_span[0, 0] <= c0.beam_span[0, 1]
    assert stage.model_version == 0
    stage.on_verified(verified(0, [0], [7]))
    assert stage.art.n_categories == 1 and stage.model_version == 1
    c1 = stage.on_moving(arc_scan(1, (2.0, 0.31)))
    assert c1.category.tolist() == [0] and c1.dominant.tolist() == [True]
    assert c1.votes.tolist() == [1.0]
    stage.on_verified(verified(1, [0], [7]))
    assert stage.track_histograms()[7].tolist()[:2] == [2.0, 0.0]
    stage.on_verified(verified(99, [0], [7]))  # a scan whose features are gone: ignored
    assert stage.missing_verified == 1 and stage.voting.b.tolist() == [2.0]


def test_model_round_trip_and_fleet_join() -> None:
    a = ClassifierStage(robot="a")
    for k in range(20):
        a.on_moving(arc_scan(k, (2.0, 0.3 + 0.01 * k)))
        a.on_verified(verified(k, [0], [1]))
    model = schema.decode(schema.encode(a.model()), schema.Model)
    restored = ClassifierStage(robot="a")
    restored.load_model(model)
    assert restored.model_version == a.model_version
    assert schema.messages_equal(restored.model(), a.model())
    a.start_epoch(77)
    again = ClassifierStage(robot="a")
    again.load_model(schema.decode(schema.encode(a.model()), schema.Model))
    assert again.epoch == 77  # the epoch is kept with the model (its file)
    # robot b joins with a's model: the leg is recognised (and dominant) on its first frame
    b = ClassifierStage(robot="b")
    assert b.on_fleet_model(model) is True
    assert b.on_fleet_model(model) is False  # the same model again: no change
    first = b.on_moving(arc_scan(0, (2.5, -0.4)))
    assert first.category[0] >= 0 and bool(first.dominant[0])
    assert b.view().origins[int(first.category[0])] == "a"
    own = ClassifierStage(robot="a")
    assert own.on_fleet_model(model) is False  # its own model is not merged as a foreign one


def test_batched_classification_equals_fuzzy_art_classify() -> None:
    from services.classifier.fuzzy_art import FuzzyART, l1_rows
    from services.classifier.pipeline import classify_with

    rng = np.random.default_rng(8)
    art = FuzzyART(max_categories=10)
    centres = rng.random((6, 14))
    for v in np.clip(centres[rng.integers(0, 6, 200)] + rng.normal(0, 0.03, (200, 14)), 0, 1):
        art.learn(v)
    probes = np.clip(centres[rng.integers(0, 6, 300)] + rng.normal(0, 0.06, (300, 14)), 0, 1)
    probes[:5] = centres[0]
    got = classify_with(art.weights, l1_rows(art.weights), probes, ClassifierStage().config.fuzzy_art)
    want = np.array([art.classify(p) for p in probes])
    assert (want == -1).any() and (want >= 0).any()
    np.testing.assert_array_equal(got, want)


def test_model_over_the_cap_is_refused_and_can_be_kept_aside(tmp_path: Path) -> None:
    big = make_model("a", 2, 11, 13)
    stage = ClassifierStage(robot="a")
    with pytest.raises(ValueError, match="cap"):
        stage.load_model(big)
    assert stage.art.n_categories == 0 and stage.model_version == 0
    store = ModelStore(tmp_path / "model.msgpack")
    store.save(big)  # a valid model file, just not usable by a classifier capped at 10
    err = store.reject("11 categories")
    assert "kept aside" in str(err) and not store.path.exists()
    assert len(list(tmp_path.glob("model.msgpack.rejected-*"))) == 1


def test_at_the_cap_a_new_shape_takes_the_place_of_a_forgotten_category() -> None:
    """Fuzzy ART at its cap assigns an input that fits nothing without learning it; the classifier instead gives
    it the place of a category whose belief was forgotten to 0, so a new shape is still learned on-line."""
    from services.classifier.fuzzy_art import complement_code

    params = Params().with_overrides({"classifier.fuzzy_art.max_categories": 2,
                                      "classifier.fuzzy_art.recycle_forgotten": True})
    stage = ClassifierStage(params, robot="a")
    rng = np.random.default_rng(5)
    corners = [np.full(14, 0.05), np.full(14, 0.95)]
    for x in corners:  # two categories, far apart: the cap is reached
        assert stage._learn(x) == stage.art.n_categories - 1
    stage.voting.resize(2)
    stage.voting.b[:] = [7.0, 0.0]  # category 1 has been forgotten
    new = np.clip(0.5 + 0.02 * rng.standard_normal(14), 0, 1)  # fits neither
    assert stage.art.full and stage.art.classify(new) < 0
    assert stage._learn(new) == 1
    np.testing.assert_array_equal(stage.art.weights[1], complement_code(new))  # the new shape, as a new category
    np.testing.assert_array_equal(stage.art.weights[0], complement_code(corners[0]))  # the remembered one kept
    # nothing forgotten: the input is assigned to its best match and no weight changes (fuzzy_art.py, the cap)
    stage.voting.b[:] = [7.0, 3.0]
    before = stage.art.weights
    other = np.full(14, 0.25)  # fits neither the first shape nor the new one
    assert stage.art.classify(other) < 0 and stage._learn(other) in (0, 1)
    np.testing.assert_array_equal(stage.art.weights, before)
    # switched off: the cap as Fuzzy ART has it
    off = ClassifierStage(params.with_overrides({"classifier.fuzzy_art.recycle_forgotten": False}), robot="a")
    for x in corners:
        off._learn(x)
    off.voting.resize(2)
    off.voting.b[:] = [7.0, 0.0]
    kept = off.art.weights
    off._learn(new)
    np.testing.assert_array_equal(off.art.weights, kept)


# --------------------------------------------------------------------------- the classifier's writer thread


def test_model_writer_saves_the_newest_model_off_the_dispatch_thread(tmp_path: Path) -> None:
    """The classifier hands encoded models to a writer thread (docs/performance.md: the fsyncs held scans up
    in the dispatch thread): every submitted model lands, the newest last; a failing save is counted, logged
    and flagged for a retry, and the service goes on."""
    import logging

    from common.runtime import RateLimitedLog
    from services.classifier.service import ModelWriter

    counters: dict[str, int] = {}
    store = ModelStore(tmp_path / "r" / "model.msgpack")
    writer = ModelWriter(store, counters, RateLimitedLog(logging.getLogger("test")))
    models = [make_model("a", v, 1 + v % 3, v) for v in range(1, 6)]
    for m in models:
        writer.submit(m.version, schema.encode(m))
    writer.close()
    saved = store.load()
    assert saved is not None and saved.version == 5 and writer.saved_version == 5 and not writer.failed
    np.testing.assert_array_equal(saved.weights, models[-1].weights)
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    bad = ModelWriter(ModelStore(blocker / "model.msgpack"), counters, RateLimitedLog(logging.getLogger("test")))
    bad.submit(7, schema.encode(make_model("a", 7, 1, 7)))
    bad.close()
    assert bad.failed and bad.saved_version == -1 and counters["save_errors"] == 1


# --------------------------------------------------------------------------- where a category was seen


def test_merge_of_a_duplicate_category_takes_each_count_at_its_largest() -> None:
    """Two robots' bit-identical category: one copy in the view, with the larger vote and, count by count, the
    larger motion record, whichever robot is merged first; a model without a record counts 0, 0."""
    a = make_model("a", 1, 2, 10, motion=True)
    b = make_model("b", 1, 1, 11)
    b.weights = a.weights[1:2].copy()
    b.motion = np.array([[a.motion[1, 0] + 5.0, 0.0]])
    for own in ("a", "b", None):
        v = merge_models({"a": a, "b": b}, own=own)
        assert v.count == 2
        j = [k for k in range(v.count) if np.array_equal(v.weights[k], a.weights[1])][0]
        assert v.motion[j].tolist() == [a.motion[1, 0] + 5.0, a.motion[1, 1]]
    b.motion = None
    v = merge_models({"a": a, "b": b})
    assert v.motion.tolist() == a.motion.tolist()
    only_b = merge_models({"b": b})
    assert only_b.motion.tolist() == [[0.0, 0.0]]


def test_model_files_of_version_1_without_a_motion_record_still_load(tmp_path: Path) -> None:
    """A file written before the motion record (file_version 1, a model message without ``motion``) loads
    with no record; the next save writes file_version 2 with the record; a motion record out of bounds is
    refused."""
    import hashlib

    from services.classifier.model import FILE_VERSION, check_model, decode_model_file, encode_model_file

    m = make_model("a", 4, 2, 3)
    raw = msgpack.unpackb(schema.encode(m), raw=False)
    assert "motion" not in raw  # a model without a record does not carry one
    body = msgpack.packb(raw, use_bin_type=True)
    path = tmp_path / "model.msgpack"
    path.write_bytes(msgpack.packb({"format": "artrack-model", "file_version": 1, "writer": "a",
                                    "sha256": hashlib.sha256(body).hexdigest(), "model": body}, use_bin_type=True))
    store = ModelStore(path, "a")
    loaded = store.load()
    assert loaded is not None and loaded.motion is None and loaded.version == 4
    stage = ClassifierStage(robot="a")
    stage.load_model(loaded)
    assert stage.model().motion.tolist() == [[0.0, 0.0], [0.0, 0.0]]  # nothing counted yet
    store.save(stage.model())
    assert FILE_VERSION == 2 and msgpack.unpackb(path.read_bytes(), raw=False)["file_version"] == 2
    assert store.load().motion.tolist() == [[0.0, 0.0], [0.0, 0.0]]
    for bad in (np.array([[1.0, -1.0], [0.0, 0.0]]), np.array([[np.nan, 0.0], [0.0, 0.0]]), np.zeros((3, 2))):
        with pytest.raises(ValueError, match="motion"):
            check_model(schema.Model(**{**m.__dict__, "motion": bad}))
    over = schema.Model(**{**m.__dict__, "motion": np.full((2, 2), 5.0)})
    with pytest.raises(ValueError, match="motion"):
        check_model(over, max_motion=4.0)
    with pytest.raises(ValueError, match="motion"):  # nor written to a file
        decode_model_file(encode_model_file(schema.Model(**{**m.__dict__, "motion": np.zeros((3, 2))}), "a"))


def walk_scans(stage: ClassifierStage, start: int, frames: int, step_m: float, track: int) -> None:
    """One leg-like arc verified as ``track`` for ``frames`` scans, ``step_m`` further each scan."""
    for k in range(frames):
        seq = start + k
        stage.on_moving(arc_scan(seq, (2.0, -0.6 + step_m * k)))
        stage.on_verified(verified(seq, [0], [track]))


def test_the_stage_counts_where_each_category_was_seen() -> None:
    """A track that moves 1 m (moving_displacement_m) from its first verified cluster is moving, one that has
    not after 50 verified clusters (static_after) near-static; their clusters wait while undecided, are counted
    at the decision, and the record travels in the model."""
    cfg = Params().classifier.motion
    assert (cfg.moving_displacement_m, cfg.static_after) == (1.0, 50)
    still = ClassifierStage(robot="a")
    walk_scans(still, 0, 49, 0.0, track=1)
    assert still.model().motion.sum() == 0.0  # undecided: nothing counted yet
    walk_scans(still, 49, 11, 0.0, track=1)
    assert still.model().motion.sum(axis=0).tolist() == [0.0, 60.0]
    walker = ClassifierStage(robot="a")
    walk_scans(walker, 0, 40, 0.03, track=5)  # 1 m after 34 scans
    assert walker.model().motion.sum(axis=0).tolist() == [40.0, 0.0]
    assert walker.model().motion.shape == (walker.art.n_categories, 2)
    assert schema.decode(schema.encode(walker.model()), schema.Model).motion.sum() == 40.0


def test_a_category_seen_only_on_static_tracks_needs_more_hits_one_seen_moving_confirms_sooner() -> None:
    """Robot a verifies one leg-like shape on a track that stands still (a false track on static structure)
    or on one that walks; robot b joins with a's model. By default (classifier.fleet) its cluster of that
    shape is FLEET_STATIC in the first case and FLEET_MOVING in the second, and a track of it is confirmed
    on the fleet's rules: later than on b's own rule (4 of 6 at 0.3 m, frame 3) in the first (6 of 6 at
    0.6 m), sooner in the second (3 of 4 at 0.2 m). With the fleet evidence off, what the votes and the
    record say over the whole view (STATIC, FAMILIAR), on b's own rules."""
    from common.schema import FAMILIAR, FLEET_MOVING, FLEET_STATIC, STATIC
    from tests.test_tracker_management import _walk

    frames = {}
    for fleet_on in (True, False):
        params = Params().with_overrides({"classifier.fleet.enabled": fleet_on})
        for step_m, expected in ((0.0, FLEET_STATIC if fleet_on else STATIC),
                                 (0.03, FLEET_MOVING if fleet_on else FAMILIAR)):
            a = ClassifierStage(params, robot="a")
            walk_scans(a, 0, 60, step_m, track=1)
            b = ClassifierStage(params, robot="b")
            assert b.on_fleet_model(schema.decode(schema.encode(a.model()), schema.Model), sender="a")
            clusters = b.on_moving(arc_scan(0, (2.0, -0.55)))
            assert clusters.evidence.tolist() == [expected]
            frames[expected] = _walk(params.tracker.management, expected, 40)
    assert frames == {FLEET_MOVING: 2, FLEET_STATIC: 6, FAMILIAR: 3, STATIC: 3}


def test_the_record_counts_clusters_the_tracker_did_not_verify_apart_from_verified_targets() -> None:
    """motion.py, the unverified counts: a cluster of one of the own categories that the tracker did not
    verify counts one for its category, unless it lies within unverified_near_m (0.5 m) of a verified cluster
    of the same scan; the count is bounded by count_max and scaled down with the verified counts; it does not
    change the verified counts nor, so, the moving share."""
    from common.config import MotionParams
    from services.classifier.motion import MotionRecord, moving_share, verified_share

    cfg = MotionParams(count_max=100.0)
    assert cfg.unverified_near_m == 0.5
    rec = MotionRecord(cfg, np.array([[30.0, 10.0], [0.0, 0.0]]))
    cog = np.array([[0.0, 0.0], [0.4, 0.0], [3.0, 0.0], [5.0, 5.0]])
    assert rec.add_unverified(np.array([0, 0, 0, -1]), cog, np.array([[0.1, 0.0]]))
    assert rec.unverified.tolist() == [1.0, 0.0]  # the two within 0.5 m of the verified one are part of it
    assert rec.add_unverified(np.array([1, 1]), cog[:2], np.zeros((0, 2)))
    assert rec.unverified.tolist() == [1.0, 2.0]
    assert not rec.add_unverified(np.array([-1]), cog[:1], np.zeros((0, 2)))
    for _ in range(200):
        rec.add_unverified(np.array([1]), cog[:1], np.zeros((0, 2)))
    assert rec.unverified[1] == 100.0  # bounded
    assert rec.counts.tolist() == [[30.0, 10.0], [0.0, 0.0]] and moving_share(rec.counts)[0] == 0.75
    assert verified_share(rec.counts, rec.unverified).tolist() == [40.0 / 41.0, 0.0]
    rec.counts[0], rec.unverified[0] = (75.0, 25.0), 60.0
    rec._count(0, 0)  # 101 counted: scaled to 100, the unverified count with them
    assert np.isclose(rec.counts[0].sum(), 100.0) and np.isclose(rec.unverified[0], 60.0 * 100.0 / 101.0)
    rec.reset(0)
    assert rec.unverified[0] == 0.0 and rec.counts[0].tolist() == [0.0, 0.0]


def test_the_stage_counts_its_unverified_clusters_into_the_model_and_the_view_merges_them() -> None:
    """A classifier whose category's cluster is seen but not verified counts it (the model carries the counts,
    encoded and decoded); a fleet view takes them from the robot that made the category; bounds refuse
    counts of another shape, negative or over count_max."""
    from services.classifier.model import check_model, unverified_of

    stage = ClassifierStage(robot="a")
    walk_scans(stage, 0, 5, 0.03, track=1)
    assert stage.model().unverified.tolist() == [0.0]
    for k in range(5, 12):  # the same shape, seen and not verified (a tentative track the tracker rejects)
        stage.on_moving(arc_scan(k, (2.0, -0.45)))
        stage.on_verified(verified(k, [], []))
    m = schema.decode(schema.encode(stage.model()), schema.Model)
    assert unverified_of(m).tolist() == [7.0]
    b = ClassifierStage(robot="b")
    assert b.on_fleet_model(m, sender="a")
    assert b.view().unverified.tolist() == [7.0]
    for bad in (np.zeros(2), np.array([-1.0]), np.array([np.inf])):
        with pytest.raises(ValueError, match="unverified"):
            check_model(schema.Model(**{**m.__dict__, "unverified": bad}))
    with pytest.raises(ValueError, match="unverified"):
        check_model(schema.Model(**{**m.__dict__, "unverified": np.array([5.0])}), max_motion=4.0)
    old = schema.Model(**{**m.__dict__, "unverified": None})  # a model from before the counts: none counted
    assert unverified_of(old).tolist() == [0.0]


def test_a_second_opinion_makes_an_own_category_of_a_shape_the_fleet_saw_on_static_structure_fleet_static() -> None:
    """classifier.fleet.second_opinion: robot b learned a leg-like shape itself (its own category, verified on
    a walking track: FAMILIAR to b); robot a saw the same shape only on a track that stood still (its record:
    near-static). With a's model in b's view, b's cluster of that shape stays FAMILIAR (its own category is
    the best match, and b's own categories are judged as alone); with the second opinion it is FLEET_STATIC
    (the best of a's categories is), and without a's model the second opinion changes nothing."""
    from common.schema import FAMILIAR, FLEET_STATIC

    a = ClassifierStage(robot="a")
    walk_scans(a, 0, 60, 0.0, track=1)
    model_a = schema.decode(schema.encode(a.model()), schema.Model)
    got = {}
    for second in (False, True):
        params = Params().with_overrides({"classifier.fleet.second_opinion": second})
        b = ClassifierStage(params, robot="b")
        walk_scans(b, 0, 40, 0.03, track=2)
        alone = b.on_moving(arc_scan(100, (2.0, -0.55)))
        assert b.on_fleet_model(model_a, sender="a")
        clusters = b.on_moving(arc_scan(101, (2.0, -0.55)))
        assert clusters.category.tolist() == [0]  # b's own category
        got[second] = (int(alone.evidence[0]), int(clusters.evidence[0]))
    assert got == {False: (FAMILIAR, FAMILIAR), True: (FAMILIAR, FLEET_STATIC)}


def test_a_single_origin_view_equals_the_merge_loop() -> None:
    """merge_models of one robot's model (the view of a robot alone: its arrays copied) against the merge loop
    of the same model (forced by a second origin with no categories, which adds nothing), on random models
    with and without equal rows (those merge), fewer origins than rows, no categories: every array bit for
    bit with its dtype and shape, and the origins."""
    rng = np.random.default_rng(37)
    empty = schema.Model(robot="zz", seq=0, stamp=0.0, origin="zz", version=1, weights=np.zeros((0, 28)),
                         votes=np.zeros(0), origins=[], motion=np.zeros((0, 2)), unverified=np.zeros(0))
    for trial in range(200):
        c = int(rng.integers(0, 11))
        w = rng.random((c, 28))
        if c > 2 and trial % 3 == 0:
            w[c - 1] = w[0]  # two equal rows: the merge proper
        m = schema.Model(robot="a", seq=0, stamp=0.0, origin="a", version=1, weights=w,
                         votes=rng.uniform(1, 100, c), origins=["a", "b"][: c % 3],
                         motion=None if trial % 4 == 0 else rng.integers(0, 9, (c, 2)).astype(float),
                         unverified=None if trial % 5 == 0 else rng.integers(0, 9, c).astype(float))
        fast, loop = merge_models({"a": m}, "a"), merge_models({"a": m, "zz": empty}, "a")
        assert fast.origins == loop.origins
        for name in ("weights", "votes", "motion", "unverified"):
            x, y = getattr(fast, name), getattr(loop, name)
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
