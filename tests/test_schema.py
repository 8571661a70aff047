"""The wire schema (DESIGN §3): round trips, validation, and that arbitrary bytes only raise SchemaError."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import schema
from common.schema import SchemaError

finite = st.floats(allow_nan=True, allow_infinity=True, width=64)
names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=12)


def _array(dtype: str, shape: tuple[int, ...], draw: st.DrawFn) -> np.ndarray:
    n = int(np.prod(shape))
    dt = np.dtype(dtype)
    if dt.kind == "f":
        vals = draw(st.lists(st.floats(width=32 if dt.itemsize == 4 else 64, allow_nan=True),
                             min_size=n, max_size=n))
    elif dt.kind == "b":
        vals = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    else:
        info = np.iinfo(dt)
        vals = draw(st.lists(st.integers(int(info.min), int(info.max)), min_size=n, max_size=n))
    return np.array(vals, dtype=dt).reshape(shape)


@st.composite
def messages(draw: st.DrawFn, cls: type[schema.Message]) -> schema.Message:
    dims: dict[str, int] = {}
    kwargs: dict[str, object] = {}
    for f in dataclasses.fields(cls):
        spec = f.metadata["spec"]
        if spec.optional and draw(st.booleans()):
            continue
        if spec.kind == "array":
            shape = []
            for d in spec.shape:
                if isinstance(d, int):
                    shape.append(d)
                elif isinstance(d, str):
                    shape.append(dims.setdefault(d, draw(st.integers(0, 6))))
                else:
                    shape.append(draw(st.integers(0, 6)))
            kwargs[f.name] = _array(spec.dtype, tuple(shape), draw)
        elif spec.kind == "float":
            kwargs[f.name] = draw(finite)
        elif spec.kind == "time":
            kwargs[f.name] = draw(st.floats(allow_nan=False, allow_infinity=False, width=64))
        elif spec.kind == "int":
            kwargs[f.name] = draw(st.integers(-(2**62), 2**62))
        elif spec.kind == "str":
            kwargs[f.name] = draw(names)
        elif spec.kind == "bool":
            kwargs[f.name] = draw(st.booleans())
        elif spec.kind == "strlist":
            kwargs[f.name] = draw(st.lists(names, max_size=4))
        elif spec.kind == "map":
            values = st.integers(-(2**63), 2**63 - 1) | st.text(max_size=5)
            kwargs[f.name] = draw(st.dictionaries(names, values, max_size=3))
    return cls(**kwargs)


@pytest.mark.parametrize("cls", list(schema.MESSAGE_TYPES.values()), ids=list(schema.MESSAGE_TYPES))
@settings(max_examples=6, deadline=None, derandomize=True)
@given(data=st.data(), stamp=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_a_stamp_that_is_not_a_finite_time_is_refused(cls: type[schema.Message], data: st.DataObject,
                                                     stamp: float) -> None:
    """A NaN or infinite stamp is refused like any malformed message (counted invalid, as if lost), where it
    was taken as a clock fault that reset the background map and every track's velocity."""
    msg = data.draw(messages(cls))
    msg.stamp = stamp
    with pytest.raises(schema.SchemaError, match="stamp: .* is not a finite time"):
        schema.decode(schema.encode(msg), cls)


@pytest.mark.parametrize("cls", list(schema.MESSAGE_TYPES.values()), ids=list(schema.MESSAGE_TYPES))
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_every_valid_message_survives_round_trip(cls: type[schema.Message], data: st.DataObject) -> None:
    msg = data.draw(messages(cls))
    back = schema.decode(schema.encode(msg), cls)
    assert schema.messages_equal(msg, back)


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_raise_only_schema_error(payload: bytes) -> None:
    for cls in schema.MESSAGE_TYPES.values():
        try:
            schema.decode(payload, cls)
        except SchemaError:
            pass


ANY_VALUE = (st.none() | st.integers(-(2**63), 2**63 - 1) | st.text(max_size=4) | st.binary(max_size=8)
             | st.lists(st.integers(0, 9), max_size=3)
             | st.dictionaries(st.text(max_size=3), st.integers(0, 9)))


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.text(max_size=8), ANY_VALUE, max_size=8))
def test_arbitrary_maps_raise_only_schema_error(obj: dict) -> None:
    obj = {**obj, "v": "1.0", "type": "scan"}
    with pytest.raises(SchemaError):
        schema.decode(msgpack.packb(obj), schema.Scan)


def _scan(n: int = 361) -> schema.Scan:
    return schema.Scan(robot="r", seq=3, stamp=1.5, ranges=np.linspace(0.5, 9.0, n, dtype=np.float32),
                       angle_min=-np.pi / 2, angle_increment=np.pi / (n - 1), range_max=9.6)


def test_arrays_travel_as_little_endian_bin_with_dtype_and_shape() -> None:
    raw = msgpack.unpackb(schema.encode(_scan()))
    assert raw["v"] == schema.SCHEMA_VERSION and raw["type"] == "scan"
    assert raw["ranges"]["dtype"] == "<f4" and raw["ranges"]["shape"] == [361]
    assert isinstance(raw["ranges"]["data"], bytes) and len(raw["ranges"]["data"]) == 361 * 4
    assert {"robot", "seq", "stamp"} <= raw.keys()


def _tampered(**changes: object) -> bytes:
    raw = msgpack.unpackb(schema.encode(_scan()))
    raw.update(changes)
    return msgpack.packb(raw, use_bin_type=True)


@pytest.mark.parametrize("changes, message", [
    ({"v": "2.0"}, "newer"),
    ({"v": "0.9"}, "older"),
    ({"v": 1}, "version string"),
    ({"type": "odom"}, "expected 'scan'"),
    ({"seq": "three"}, "seq: expected an int"),
    ({"stamp": None}, "stamp: missing"),
    ({"ranges": {"dtype": "<f8", "shape": [361], "data": b"\0" * 361 * 8}}, "dtype"),
    ({"ranges": {"dtype": "<f4", "shape": [360], "data": b"\0" * 361 * 4}}, "bytes for shape"),
    ({"ranges": {"dtype": "<f4", "shape": [19, 19], "data": b"\0" * 361 * 4}}, "dimensions"),
    ({"flags": {"dtype": "|u1", "shape": [10], "data": b"\0" * 10}}, "n = 361 elsewhere"),
    ({"seq": 2**63}, "outside the signed 64-bit range"),
    ({"seq": True}, "seq: expected an int, got bool"),
    ({"ranges": {"dtype": "<f4", "shape": [-361], "data": b"\0" * 361 * 4}}, "non-negative ints"),
    ({"ranges": {"dtype": "<f4", "shape": [361.0], "data": b"\0" * 361 * 4}}, "non-negative ints"),
    ({"ranges": {"dtype": "<f4", "shape": [True], "data": b"\0" * 4}}, "non-negative ints"),
    ({"ranges": {"dtype": "<f4", "shape": [361], "data": "text"}}, "data must be bin"),
    ({"ranges": [1, 2]}, "expected an array map"),
    ({"odom": {"dtype": "<f8", "shape": [4], "data": b"\0" * 32}}, "odom: dimension 0 is 4, expected 3"),
])
def test_malformed_messages_are_rejected_with_a_reason(changes: dict, message: str) -> None:
    with pytest.raises(SchemaError, match=message):
        schema.decode(_tampered(**changes), schema.Scan)


def test_unknown_keys_are_ignored_and_minor_versions_accepted() -> None:
    msg = schema.decode(_tampered(extra_field=[1, 2, 3], v="1.7"), schema.Scan)
    assert msg.seq == 3 and msg.ranges.shape == (361,)


def test_encoder_refuses_inconsistent_shapes() -> None:
    bad = _scan()
    bad.flags = np.zeros(5, np.uint8)
    with pytest.raises(SchemaError, match="flags"):
        schema.encode(bad)


def test_oversized_payload_is_refused_before_unpacking() -> None:
    with pytest.raises(SchemaError, match="over the bound limits.max_message_bytes"):
        schema.decode(b"\0" * (schema.MAX_PAYLOAD_BYTES + 1), schema.Scan)


def test_decoded_arrays_are_own_writeable_copies_and_scalars_take_their_kind() -> None:
    # a stage may write into what it decoded; an int sent for a float field is read as a float
    msg = schema.decode(_tampered(stamp=2, range_max=10), schema.Scan)
    assert msg.ranges.flags.owndata and msg.ranges.flags.writeable and msg.ranges.flags.c_contiguous
    assert type(msg.stamp) is float and msg.stamp == 2.0 and type(msg.range_max) is float


def test_a_bound_is_reported_before_any_other_fault_of_the_fields() -> None:
    # every shape and bound is checked before a scalar's type, so an oversized message is a LimitError
    limits = dataclasses.replace(schema.DEFAULT_LIMITS, max_beams=360)
    with pytest.raises(schema.LimitError, match="limits.max_beams"):
        schema.decode(_tampered(seq="three"), schema.Scan, limits)
    model = schema.Model(robot="r", seq=1, stamp=0.0, origin="r", version=1, weights=np.zeros((1, 28)),
                         votes=np.zeros(1), origins=["a", "b", "c"])
    assert schema.decode(schema.encode(model), schema.Model).origins == ["a", "b", "c"]
    with pytest.raises(schema.LimitError, match="limits.max_categories"):
        schema.decode(schema.encode(model), schema.Model, dataclasses.replace(schema.DEFAULT_LIMITS, max_categories=2))


def test_decoded_arrays_are_the_payload_bytes_copied_and_encode_takes_any_layout() -> None:
    """decode fills each array from the payload's bytes: against np.frombuffer(…).reshape(…).copy() (the form
    before) the same values, dtype, shape and flags (owning, writable, C order), zero-size arrays too; encode
    of arrays in another dtype or layout (float32 for <f8, transposed, strided, lists) gives the bytes of the
    same message with C-contiguous arrays of the schema's dtypes (np.ascontiguousarray, the form before)."""
    rng = np.random.default_rng(41)
    for trial in range(100):
        q, p, t = int(rng.integers(0, 6)), int(rng.integers(0, 30)), int(rng.integers(0, 4))
        offsets = np.sort(rng.integers(0, p + 1, q + 1)).astype(np.int32)
        clusters = schema.Clusters(
            robot="r", seq=trial, stamp=float(trial), scan_seq=trial, pose=rng.normal(size=3),
            points=rng.normal(size=(2, p)).astype(np.float32).T,  # float32, transposed
            offsets=offsets, cog=rng.normal(size=(q, 4))[:, ::2],
            features=rng.random((q, 14)).tolist() if q else np.zeros((0, 14)),
            category=rng.integers(-1, 9, q), dominant=rng.random(q) < 0.5, beam_span=rng.integers(0, 99, (q, 2)),
            votes=rng.random(t), evidence=rng.integers(-1, 5, q).astype(np.int8))
        tidy = dataclasses.replace(clusters, **{
            name: np.ascontiguousarray(getattr(clusters, name), dtype=spec.dtype)
            for name, spec in schema._specs(schema.Clusters)
            if spec.kind == "array" and getattr(clusters, name) is not None})
        payload = schema.encode(clusters)
        assert payload == schema.encode(tidy)
        got = schema.decode(payload, schema.Clusters)
        obj = msgpack.unpackb(payload, raw=False)
        for name, spec in schema._specs(schema.Clusters):
            if spec.kind != "array" or obj.get(name) is None:
                continue
            raw = obj[name]
            want = np.frombuffer(raw["data"], dtype=np.dtype(spec.dtype)).reshape(raw["shape"]).copy()
            have = getattr(got, name)
            assert have.dtype == want.dtype and have.shape == want.shape and have.tobytes() == want.tobytes()
            assert have.flags.owndata and have.flags.writeable and have.flags.c_contiguous
