"""Fuzzing every decoder with hypothesis (issue 11): nothing but the documented exception may escape.

- S300 telegrams, ``TelegramDecoder.feed`` on arbitrary bytes in arbitrary chunks and on mutated
  telegrams: never raises; every byte is accounted for (decoded, skipped or held back); every telegram
  it returns passes its CRC; the result does not depend on how the bytes were chunked.
- Messages, ``common.schema.decode`` for every type, on arbitrary bytes, arbitrary msgpack values and
  valid messages with one field replaced by an arbitrary value: ``SchemaError`` only.
- Scenario files, ``load_scenario`` / ``parse_scenario`` on arbitrary text and on scenario-like TOML
  structures with wrong types and values: ``ScenarioError`` only; what loads is sane.
- Recordings, ``read_recording`` on arbitrary bytes under every suffix, on npz files of arbitrary arrays
  and on CARMEN logs of plausible lines with arbitrary fields: ``RecordingError`` only.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import schema
from services.driver import s300
from services.driver.recordings import SUFFIXES, RecordingError, read_recording
from services.sim.scenario import ScenarioError, load_scenario, parse_scenario

FUZZ = settings(max_examples=200, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --------------------------------------------------------------------------- S300 telegrams


def _telegram(seed: int, n: int, protocol: str) -> bytes:
    rng = np.random.default_rng(seed)
    return s300.encode_telegram(rng.integers(0, 0x10000, n).astype(np.uint16), protocol=protocol, scan=seed)


@st.composite
def telegram_streams(draw: st.DrawFn) -> bytes:
    """Telegrams of either protocol mixed with noise, zero runs, cut and bit-flipped telegrams."""
    parts: list[bytes] = []
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.sampled_from(["tel", "noise", "zeros", "cut", "flip", "header"]))
        tel = _telegram(draw(st.integers(0, 2**16)), draw(st.integers(0, 40)), draw(st.sampled_from(["1.02", "1.03"])))
        if kind == "tel":
            parts.append(tel)
        elif kind == "noise":
            parts.append(draw(st.binary(max_size=200)))
        elif kind == "zeros":
            parts.append(bytes(draw(st.integers(1, 30))))
        elif kind == "cut":
            parts.append(tel[: draw(st.integers(0, len(tel)))])
        elif kind == "flip":
            b = bytearray(tel)
            for _ in range(draw(st.integers(1, 4))):
                b[draw(st.integers(0, len(b) - 1))] ^= 1 << draw(st.integers(0, 7))
            parts.append(bytes(b))
        else:  # a plausible header announcing an arbitrary size
            size = draw(st.integers(0, 0xFFFF)).to_bytes(2, "big")
            parts.append(tel[:6] + size + tel[8:24] + draw(st.binary(max_size=60)))
    return b"".join(parts)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    pts = sorted({min(c, len(data)) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(pts, pts[1:], strict=False)]


def _check_decoder(data: bytes, cuts: list[int]) -> None:
    dec = s300.TelegramDecoder()
    got: list[s300.S300Telegram] = []
    for c in _chunks(data, cuts):
        got += dec.feed(c)
    held = dec.pending
    assert sum(t.length for t in got) + dec.skipped_bytes + held == len(data)  # every byte accounted for
    got += dec.flush()
    assert dec.pending == 0
    assert sum(t.length for t in got) + dec.skipped_bytes == len(data)
    assert dec.telegrams == len(got)
    for t in got:  # what comes out is a telegram that was on the line, CRC and all
        again = s300.encode_telegram(t.words, protocol=t.protocol, scan=t.scan, telegram=t.telegram,
                                     status=t.status, address=t.address, block=t.block)
        if t.protocol == "1.03" and len(again) == t.length:
            assert again in data
    whole, counters = s300.decode_bytes(data)  # one chunk: the same telegrams and counters
    assert [(t.scan, t.length, t.words.tobytes()) for t in whole] == \
        [(t.scan, t.length, t.words.tobytes()) for t in got]
    assert counters == dec.counters()


@FUZZ
@given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=8))
def test_telegram_decoder_on_arbitrary_bytes(data: bytes, cuts: list[int]) -> None:
    _check_decoder(data, cuts)


@FUZZ
@given(telegram_streams(), st.lists(st.integers(0, 4000), max_size=8))
def test_telegram_decoder_on_damaged_telegram_streams(data: bytes, cuts: list[int]) -> None:
    _check_decoder(data, cuts)


@FUZZ
@given(st.integers(0, 2**16), st.integers(2, 60), st.binary(max_size=100), st.binary(max_size=100))
def test_an_intact_telegram_survives_any_surrounding_noise(seed: int, n: int, before: bytes,
                                                          after: bytes) -> None:
    tel = _telegram(seed, n, "1.02")
    got, _ = s300.decode_bytes(before + tel + after)
    assert any(t.scan == seed and t.length == len(tel) for t in got)


# --------------------------------------------------------------------------- messages

msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True)
    | st.text(max_size=20) | st.binary(max_size=64),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=20,
)
TYPES = list(schema.MESSAGE_TYPES.values())


def _valid(cls: type[schema.Message]) -> schema.Message:
    """One valid message of each type, with every optional field present."""
    n, m = 5, 3
    z = np.zeros
    common = {"robot": "r", "seq": 1, "stamp": 0.5}
    by_type: dict[str, dict[str, Any]] = {
        "scan": {"ranges": z(n, "<f4"), "angle_min": -1.0, "angle_increment": 0.1, "range_max": 9.6,
                 "flags": z(n, "|u1"), "odom": z(3)},
        "odom": {"x": 1.0, "y": 2.0, "theta": 0.1},
        "moving": {"scan_seq": 1, "ranges": z(n, "<f4"), "angle_min": 0.0, "angle_increment": 0.1,
                   "moving": z(n, bool), "points": z((m, 2)), "beams": z(m, "<i4"), "pose": z(3)},
        "clusters": {"scan_seq": 1, "pose": z(3), "points": z((m, 2)), "offsets": np.array([0, 3], "<i4"),
                     "cog": z((1, 2)), "features": z((1, 14)), "category": z(1, "<i4"),
                     "dominant": z(1, bool), "beam_span": z((1, 2), "<i4"), "votes": z(2)},
        "tracks": {"scan_seq": 1, "pose": z(3), "ids": z(2, "<i4"), "state": z((2, 5)), "cov": z((2, 5, 5)),
                   "mu": z((2, 2)), "category": z(2, "<i4"), "confirmed": z(2, bool)},
        "verified": {"scan_seq": 1, "clusters": z(1, "<i4"), "track_ids": z(1, "<i4"),
                     "occluded": z((1, 2), "<i4")},
        "model": {"origin": "r", "version": 2, "weights": z((2, 28)), "votes": z(2), "origins": ["r", "r"]},
        "truth": {"scan_seq": 1, "ids": z(1, "<i4"), "kinds": ["person"], "poses": z((1, 3)),
                  "sizes": z((1, 2)), "observer": z(3), "beam_hit": z(n, "<i4")},
        "stats": {"node": "x", "extra": {"a": 1}},
    }
    return cls(**common, **by_type[cls.TYPE])


def _decode_only_schema_error(payload: bytes, cls: type[schema.Message]) -> schema.Message | None:
    try:
        msg = schema.decode(payload, cls)
    except schema.SchemaError:
        return None
    schema.encode(msg)  # whatever decodes must encode again (nothing half-valid gets through)
    return msg


def test_every_message_type_has_a_valid_example() -> None:
    for cls in TYPES:
        msg = _valid(cls)
        assert schema.messages_equal(schema.decode(schema.encode(msg), cls), msg)


@FUZZ
@given(st.binary(max_size=2000))
def test_decode_arbitrary_bytes_as_every_type(payload: bytes) -> None:
    for cls in TYPES:
        _decode_only_schema_error(payload, cls)


@FUZZ
@given(msgpack_values)
def test_decode_arbitrary_msgpack_as_every_type(value: Any) -> None:
    payload = msgpack.packb(value, use_bin_type=True)
    for cls in TYPES:
        _decode_only_schema_error(payload, cls)


@FUZZ
@given(st.sampled_from(TYPES), st.data())
def test_decode_valid_messages_with_one_field_broken(cls: type[schema.Message], data: st.DataObject) -> None:
    obj = msgpack.unpackb(schema.encode(_valid(cls)), raw=False)
    key = data.draw(st.sampled_from(sorted(obj)))
    how = data.draw(st.sampled_from(["value", "delete", "array_part", "extra"]))
    if how == "value":
        obj[key] = data.draw(msgpack_values)
    elif how == "delete":
        del obj[key]
    elif how == "array_part" and isinstance(obj[key], dict):
        part = data.draw(st.sampled_from(["dtype", "shape", "data"]))
        obj[key][part] = data.draw(msgpack_values | st.lists(st.integers(-3, 2**40), max_size=4))
    else:
        obj[data.draw(st.text(max_size=8))] = data.draw(msgpack_values)
    payload = msgpack.packb(obj, use_bin_type=True)
    _decode_only_schema_error(payload, cls)


@FUZZ
@given(st.sampled_from(TYPES), st.binary(min_size=1, max_size=8), st.integers(0, 10_000))
def test_decode_valid_messages_with_bytes_overwritten(cls: type[schema.Message], junk: bytes, at: int) -> None:
    b = bytearray(schema.encode(_valid(cls)))
    at %= len(b)
    b[at:at + len(junk)] = junk
    _decode_only_schema_error(bytes(b), cls)


# --------------------------------------------------------------------------- scenario files

printable = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126, blacklist_characters='"\\'),
                    max_size=12)
numbers = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(2**63), 2**63 - 1)
scalars = numbers | st.booleans() | printable
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4), max_leaves=12)


def _toml(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(_toml(x) for x in v) + "]"


def _maybe(draw: st.DrawFn, good: st.SearchStrategy[Any]) -> Any:
    """Mostly a plausible value, sometimes anything."""
    return draw(st.one_of(good, good, good, values))


@st.composite
def scenario_docs(draw: st.DrawFn) -> str:
    """TOML text with the shape of a scenario file and values drawn from plausible and wild ones."""
    pt = st.lists(st.floats(-50, 50), min_size=2, max_size=2)
    lines: list[str] = []
    top = {"name": st.just("fuzz"), "duration_s": st.floats(0, 1e6) | st.floats(), "seed": st.integers(-5, 2**70)}
    for k, good in top.items():
        if draw(st.booleans()):
            lines.append(f"{k} = {_toml(_maybe(draw, good))}")
    sections: dict[str, dict[str, st.SearchStrategy[Any]]] = {
        "scanner": {"rate_hz": st.floats(0, 200), "fov_deg": st.floats(0, 400), "resolution_deg":
                    st.sampled_from([0.5, 0.25, 1.0, 1e-300, 7.0]) | st.floats(0, 400),
                    "max_range_m": st.floats(0, 100), "range_sigma_m": st.floats(0, 2)},
        "world": {"walls": st.lists(st.lists(st.floats(-30, 30), min_size=4, max_size=4), max_size=3),
                  "boxes": st.lists(st.lists(st.floats(-5, 5), min_size=5, max_size=5), max_size=3)},
        "observer": {"start": st.lists(st.floats(-10, 10), min_size=3, max_size=3),
                     "waypoints": st.lists(pt, max_size=3), "max_speed_mps": st.floats(-1, 5),
                     "max_turn_dps": st.floats(-10, 400),
                     "odom_noise": st.lists(st.floats(-1, 2), min_size=2, max_size=2)},
    }
    for name, fields in sections.items():
        if draw(st.booleans()):
            lines.append(f"[{name}]")
            for k, good in fields.items():
                if draw(st.booleans()):
                    lines.append(f"{k} = {_toml(_maybe(draw, good))}")
            if draw(st.integers(0, 9)) == 0:
                lines.append(f"{draw(st.sampled_from(['bogus', 'rate', 'x']))} = 1")
    target = {"kind": st.sampled_from(["person", "robot", "disc", "cat", ""]), "waypoints": st.lists(pt, max_size=3),
              "speed_mps": st.floats(-1, 5), "start_s": st.floats(-5, 100), "loop": st.booleans(),
              "size": st.lists(st.floats(-1, 2), min_size=2, max_size=2), "radius": st.floats(-1, 2)}
    for _ in range(draw(st.integers(0, 3))):
        lines.append("[[targets]]")
        for k, good in target.items():
            if draw(st.booleans()):
                lines.append(f"{k} = {_toml(_maybe(draw, good))}")
    return "\n".join(lines) + "\n"


def _load_only_scenario_error(text: str) -> None:
    try:
        sc = parse_scenario(text)
    except ScenarioError:
        return
    assert sc.n_frames >= 1 and math.isfinite(sc.duration_s) and sc.scanner.rate_hz > 0


@FUZZ
@given(scenario_docs())
def test_scenario_like_documents(text: str) -> None:
    _load_only_scenario_error(text)


@FUZZ
@given(st.text(max_size=400))
def test_scenario_arbitrary_text(text: str) -> None:
    _load_only_scenario_error(text)
    try:
        load_scenario(text + "\n")  # with a newline it is always taken as TOML text
    except ScenarioError:
        pass


@FUZZ
@given(st.binary(max_size=400))
def test_scenario_file_of_arbitrary_bytes(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.toml"
        p.write_bytes(data)
        try:
            load_scenario(p)
        except ScenarioError:
            pass


def test_scenario_extreme_values_regressions() -> None:
    """Values hypothesis found (or that sit at the edges): each is a ScenarioError, not a crash."""
    for text in ("[scanner]\nresolution_deg = 1e-300\n", "duration_s = 1e308\n[scanner]\nrate_hz = 100.0\n",
                 "seed = 1e3\n", "[observer]\nwaypoints = []\n"):
        _load_only_scenario_error(text)


def test_scenario_subnormal_resolution_is_a_scenario_error() -> None:
    """270 / 1e-320 overflows to inf in the whole-multiple check (``round(inf)`` raises OverflowError)."""
    _load_only_scenario_error("[scanner]\nresolution_deg = 1e-320\nfov_deg = 1e-320\n")


# --------------------------------------------------------------------------- recordings


def _read_only_recording_error(path: Path) -> None:
    try:
        rec = read_recording(path)
    except RecordingError:
        return
    assert rec.scans, "a recording that reads must have scans"
    for s in rec.scans:
        assert s.ranges.dtype == np.float32 and s.ranges.ndim == 1 and s.angle_increment != 0.0


@FUZZ
@given(st.binary(max_size=600), st.sampled_from(SUFFIXES))
def test_recording_of_arbitrary_bytes(data: bytes, suffix: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"fuzz{suffix}"
        p.write_bytes(gzip.compress(data) if suffix.endswith(".gz") and data[:1] == b"g" else data)
        _read_only_recording_error(p)


dtypes = st.sampled_from(["<f4", "<f8", "<i4", "<u1", "|b1", "<c8", "<U3", "<f2", "<i8"])


@st.composite
def arrays(draw: st.DrawFn) -> np.ndarray:
    shape = tuple(draw(st.lists(st.integers(0, 5), max_size=3)))
    dt = np.dtype(draw(dtypes))
    n = int(np.prod(shape))
    if dt.kind in "fc":
        vals: list[Any] = draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=n,
                                        max_size=n))
    elif dt.kind == "U":
        vals = draw(st.lists(st.text(max_size=3), min_size=n, max_size=n))
    elif dt.kind == "b":
        vals = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    else:
        info = np.iinfo(dt)
        vals = draw(st.lists(st.integers(int(info.min), int(info.max)), min_size=n, max_size=n))
    with np.errstate(all="ignore"):
        return np.array(vals, dtype=dt).reshape(shape)


NPZ_KEYS = ["ranges", "angle_min", "angle_increment", "range_max", "stamp", "odom_x_y_yaw_v_w", "odom_stamp",
            "base_to_laser_x_y_yaw", "gt_xy", "legs_scan_index"]


@FUZZ
@given(st.dictionaries(st.sampled_from(NPZ_KEYS), arrays(), max_size=8), st.booleans())
def test_recording_npz_of_arbitrary_arrays(content: dict[str, np.ndarray], plausible: bool) -> None:
    if plausible:  # the required arrays present with the right kinds, so the later checks are reached
        content.setdefault("ranges", np.ones((3, 4)))
        content.setdefault("angle_min", np.array(-1.0))
        content.setdefault("angle_increment", np.array(0.5))
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.npz"
        np.savez(p, **content)
        _read_only_recording_error(p)


@FUZZ
@given(st.integers(0, 2**32), st.lists(st.tuples(st.integers(0, 10_000), st.binary(min_size=1, max_size=4)),
                                          min_size=1, max_size=4))
def test_recording_npz_damaged_on_disk(seed: int, damage: list[tuple[int, bytes]]) -> None:
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    np.savez_compressed(buf, ranges=rng.random((4, 6)), angle_min=np.array(-1.0), angle_increment=np.array(0.1),
                        stamp=np.arange(4.0))
    b = bytearray(buf.getvalue())
    for at, junk in damage:
        at %= len(b)
        b[at:at + len(junk)] = junk
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.npz"
        p.write_bytes(bytes(b))
        _read_only_recording_error(p)


def test_recording_npz_with_a_member_that_is_not_an_array(tmp_path: Path) -> None:
    p = tmp_path / "odd.npz"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("ranges.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, "
                                 b"'shape': (1000000000000,), }" + b" " * 60 + b"\n")
        z.writestr("angle_min.npy", b"not an array")
    _read_only_recording_error(p)


token = st.one_of(st.sampled_from(["0", "1", "2", "-1", "181", "0.5", "nan", "inf", "1e400", "x", "3.0", "100001",
                                   "1_0", "-0", "0x10"]),
                  st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-5, 400).map(str))


@st.composite
def carmen_logs(draw: st.DrawFn) -> str:
    lines = []
    for _ in range(draw(st.integers(1, 5))):
        kind = draw(st.sampled_from(["FLASER", "ROBOTLASER1", "RAWLASER1", "ODOM", "#", "PARAM", ""]))
        if kind == "FLASER" and draw(st.booleans()):  # a well-formed line, then perhaps damaged
            n = draw(st.integers(2, 6))
            toks = [str(n)] + ["1.5"] * n + ["0", "0", "0", "0", "0", "0", "1.0", "host", "1.0"]
        elif kind in ("ROBOTLASER1", "RAWLASER1") and draw(st.booleans()):
            n = draw(st.integers(2, 6))
            toks = ["0", "-1.57", "3.14", "0", "8.0", "0.01", "0", str(n)] + ["1.0"] * n + ["0"] + ["0"] * 12
        else:
            toks = draw(st.lists(token, max_size=30))
        for _ in range(draw(st.integers(0, 2))):
            if toks:
                toks[draw(st.integers(0, len(toks) - 1))] = draw(token)
        lines.append(" ".join([kind, *toks]))
    return "\n".join(lines)


@FUZZ
@given(carmen_logs(), st.sampled_from([".clf", ".log", ".clf.gz", ".log.gz"]))
def test_recording_carmen_of_plausible_lines(text: str, suffix: str) -> None:
    data = text.encode()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"fuzz{suffix}"
        p.write_bytes(gzip.compress(data) if suffix.endswith(".gz") else data)
        _read_only_recording_error(p)


@FUZZ
@given(carmen_logs(), st.integers(1, 200))
def test_recording_carmen_gzip_truncated(text: str, cut: int) -> None:
    data = gzip.compress(text.encode())
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "fuzz.clf.gz"
        p.write_bytes(data[: max(0, len(data) - cut)])
        _read_only_recording_error(p)
