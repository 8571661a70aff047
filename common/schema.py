"""The wire schema (DESIGN §3): every message type, encoded and checked in one place.

A message is a msgpack map with string keys. Every message carries ``v`` (schema version), ``robot``,
``seq`` and ``stamp`` (seconds). Numeric arrays travel as ``{"dtype": "<f4", "shape": [...], "data": bin}``
with little-endian values. Decoding validates types, shapes and the major version and raises
:class:`SchemaError`, and only that, on anything malformed. Unknown extra keys are ignored.

Each message type is a frozen-ish dataclass whose fields are declared with :func:`array` or :func:`scalar`
specs; the generic :func:`encode` / :func:`decode` walk those specs, so adding a field is one line.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

SCHEMA_MAJOR = 1
SCHEMA_MINOR = 0
SCHEMA_VERSION = f"{SCHEMA_MAJOR}.{SCHEMA_MINOR}"

#: Payloads larger than this are refused before msgpack looks at them (a 2D scan is ~10 kB).
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024


class SchemaError(ValueError):
    """A payload that is not a valid artrack message; the text says what is wrong."""


# --------------------------------------------------------------------------- field specs

_DTYPES = {"<f4", "<f8", "<i4", "<i8", "<u1", "<u2", "<i2", "|u1", "|b1"}


@dataclass(frozen=True)
class _Spec:
    kind: str  # "array" | "float" | "int" | "str" | "bool" | "strlist" | "map"
    dtype: str = ""
    shape: tuple[int | str | None, ...] = ()  # None: any length; str: tied to another field's dim
    optional: bool = False


def array(dtype: str, shape: tuple[int | str | None, ...], *, optional: bool = False) -> Any:
    """A numpy array field. ``shape`` entries: an int (fixed), None (any) or a name shared between fields
    (e.g. ``"n"``) that must have the same length everywhere it appears in the message."""
    default: Any = dataclasses.MISSING if not optional else None
    return field(default=default, metadata={"spec": _Spec("array", dtype, shape, optional)})


def scalar(kind: str, default: Any = dataclasses.MISSING) -> Any:
    optional = default is not dataclasses.MISSING
    if isinstance(default, list | dict):
        factory = (lambda d=default: type(d)(d))  # noqa: E731
        return field(default_factory=factory, metadata={"spec": _Spec(kind, optional=True)})
    return field(default=default, metadata={"spec": _Spec(kind, optional=optional)})


def _encode_array(a: np.ndarray, dtype: str) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def _check_shape(name: str, shape: list[int], spec: _Spec, dims: dict[str, int]) -> None:
    if len(shape) != len(spec.shape):
        raise SchemaError(f"{name}: {len(shape)} dimensions, expected {len(spec.shape)}")
    for i, (got, want) in enumerate(zip(shape, spec.shape, strict=True)):
        if isinstance(want, int) and got != want:
            raise SchemaError(f"{name}: dimension {i} is {got}, expected {want}")
        if isinstance(want, str) and dims.setdefault(want, got) != got:
            raise SchemaError(f"{name}: dimension {i} is {got}, but {want} = {dims[want]} elsewhere")


def _decode_array(name: str, obj: Any, spec: _Spec, dims: dict[str, int]) -> np.ndarray:
    if not isinstance(obj, dict):
        raise SchemaError(f"{name}: expected an array map, got {type(obj).__name__}")
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if dtype != spec.dtype:
        raise SchemaError(f"{name}: dtype {dtype!r}, expected {spec.dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                              for s in shape):
        raise SchemaError(f"{name}: shape must be a list of non-negative ints, got {shape!r}")
    _check_shape(name, shape, spec, dims)
    if not isinstance(data, bytes):
        raise SchemaError(f"{name}: data must be bin, got {type(data).__name__}")
    count = math.prod(shape)
    itemsize = np.dtype(dtype).itemsize
    if len(data) != count * itemsize:
        raise SchemaError(f"{name}: {len(data)} bytes for shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()


def _check_scalar(name: str, value: Any, kind: str) -> Any:
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SchemaError(f"{name}: expected a number, got {type(value).__name__}")
        return float(value)
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(f"{name}: expected an int, got {type(value).__name__}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise SchemaError(f"{name}: expected a string, got {type(value).__name__}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise SchemaError(f"{name}: expected a bool, got {type(value).__name__}")
        return value
    if kind == "strlist":
        if not isinstance(value, list) or not all(isinstance(s, str) for s in value):
            raise SchemaError(f"{name}: expected a list of strings")
        return list(value)
    if kind == "map":
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise SchemaError(f"{name}: expected a map with string keys")
        return dict(value)
    raise AssertionError(kind)


# --------------------------------------------------------------------------- message types


@dataclass
class Message:
    """Fields every message carries (DESIGN §3)."""

    TYPE: ClassVar[str] = ""
    robot: str = scalar("str")
    seq: int = scalar("int")
    stamp: float = scalar("float")


@dataclass
class Scan(Message):
    """One laser scan in the laser frame (x forward, y left): beam i at angle_min + i·angle_increment.
    ``ranges`` are metres, NaN for no return. ``flags`` are the S300 per-beam bits 13–15 (0 if unknown)."""

    TYPE: ClassVar[str] = "scan"
    ranges: np.ndarray = array("<f4", ("n",))
    angle_min: float = scalar("float")
    angle_increment: float = scalar("float")
    range_max: float = scalar("float")
    flags: np.ndarray | None = array("|u1", ("n",), optional=True)
    status: int = scalar("int", 0)
    scan_number: int = scalar("int", 0)
    telegram: int = scalar("int", 0)
    source: str = scalar("str", "")
    #: Odometry pose of the laser at this scan, when the source carries it (CARMEN, npz with odom).
    odom: np.ndarray | None = array("<f8", (3,), optional=True)


@dataclass
class Odom(Message):
    """Pose of the laser (x, y, θ) in the odometry frame, with speed and turn rate when known."""

    TYPE: ClassVar[str] = "odom"
    x: float = scalar("float")
    y: float = scalar("float")
    theta: float = scalar("float")
    speed: float = scalar("float", 0.0)
    turn_rate: float = scalar("float", 0.0)


@dataclass
class Moving(Message):
    """Output of background attenuation for one scan (eq. 5): the scan, which beams are moving, their
    points in the absolute frame, and the robot pose used."""

    TYPE: ClassVar[str] = "moving"
    scan_seq: int = scalar("int")
    ranges: np.ndarray = array("<f4", ("n",))
    angle_min: float = scalar("float")
    angle_increment: float = scalar("float")
    moving: np.ndarray = array("|b1", ("n",))
    points: np.ndarray = array("<f8", ("m", 2))
    beams: np.ndarray = array("<i4", ("m",))
    pose: np.ndarray = array("<f8", (3,))
    icp_used: bool = scalar("bool", False)
    icp_fallback: bool = scalar("bool", False)
    diagnostics: dict[str, Any] = scalar("map", {})
    #: one σ of this frame's motion estimate: translation (m), rotation (rad) (background/pipeline.py)
    pose_sigma: np.ndarray | None = array("<f8", (2,), optional=True)


#: ``Clusters.evidence``: what the classifier's votes say of a cluster (services/classifier/voting.py)
FAMILIAR, UNFAMILIAR, OUTLIER = 0, 1, 2


@dataclass
class Clusters(Message):
    """Clusters of one scan: points concatenated with ``offsets`` (q+1), centres of gravity, the 14
    normalised features, Fuzzy ART category (-1: none fits), the dominant flag (eq. 8) and the category
    evidence for the tracker's confirmation."""

    TYPE: ClassVar[str] = "clusters"
    scan_seq: int = scalar("int")
    pose: np.ndarray = array("<f8", (3,))
    points: np.ndarray = array("<f8", ("p", 2))
    offsets: np.ndarray = array("<i4", (None,))
    cog: np.ndarray = array("<f8", ("q", 2))
    features: np.ndarray = array("<f8", ("q", 14))
    category: np.ndarray = array("<i4", ("q",))
    dominant: np.ndarray = array("|b1", ("q",))
    beam_span: np.ndarray = array("<i4", ("q", 2))
    votes: np.ndarray = array("<f8", (None,))
    #: FAMILIAR, UNFAMILIAR or OUTLIER per cluster (absent: every cluster UNFAMILIAR)
    evidence: np.ndarray | None = array("|i1", ("q",), optional=True)
    #: the scan's ``Moving.pose_sigma`` (absent: no pose uncertainty known)
    pose_sigma: np.ndarray | None = array("<f8", (2,), optional=True)


@dataclass
class Tracks(Message):
    """Tracker output for one scan. State is [x, vx, y, vy, ω] in the absolute frame."""

    TYPE: ClassVar[str] = "tracks"
    scan_seq: int = scalar("int")
    pose: np.ndarray = array("<f8", (3,))
    ids: np.ndarray = array("<i4", ("t",))
    state: np.ndarray = array("<f8", ("t", 5))
    cov: np.ndarray = array("<f8", ("t", 5, 5))
    mu: np.ndarray = array("<f8", ("t", 2))
    category: np.ndarray = array("<i4", ("t",))
    confirmed: np.ndarray = array("|b1", ("t",))
    rms: float = scalar("float", float("nan"))
    nis: float = scalar("float", float("nan"))
    nis_lower: float = scalar("float", float("nan"))
    nis_upper: float = scalar("float", float("nan"))


@dataclass
class Verified(Message):
    """Clusters of scan ``scan_seq`` associated to confirmed tracks, and the beam spans they occlude."""

    TYPE: ClassVar[str] = "verified"
    scan_seq: int = scalar("int")
    clusters: np.ndarray = array("<i4", ("v",))
    track_ids: np.ndarray = array("<i4", ("v",))
    occluded: np.ndarray = array("<i4", (None, 2))


@dataclass
class Model(Message):
    """A learned Fuzzy ART category model. ``weights`` are complement-coded (c, 28); ``origins`` name the
    robot that created each category; ``version`` grows on every change."""

    TYPE: ClassVar[str] = "model"
    origin: str = scalar("str")
    version: int = scalar("int")
    weights: np.ndarray = array("<f8", ("c", None))
    votes: np.ndarray = array("<f8", ("c",))
    origins: list[str] = scalar("strlist", [])
    iteration: int = scalar("int", 0)


@dataclass
class Truth(Message):
    """Simulator ground truth for one scan: target poses and shapes, the true observer pose and, per beam,
    what it hit (-1 nothing, 0 the static world, k > 0 target id k)."""

    TYPE: ClassVar[str] = "truth"
    scan_seq: int = scalar("int")
    ids: np.ndarray = array("<i4", ("t",))
    kinds: list[str] = scalar("strlist")
    poses: np.ndarray = array("<f8", ("t", 3))
    sizes: np.ndarray = array("<f8", ("t", 2))
    observer: np.ndarray = array("<f8", (3,))
    beam_hit: np.ndarray = array("<i4", (None,))


@dataclass
class Stats(Message):
    """Health of one service, about once a second."""

    TYPE: ClassVar[str] = "stats"
    node: str = scalar("str")
    frames_in: int = scalar("int", 0)
    frames_out: int = scalar("int", 0)
    invalid: int = scalar("int", 0)
    dropped: int = scalar("int", 0)
    latency_ms: float = scalar("float", 0.0)
    cpu: float = scalar("float", 0.0)
    rss_mb: float = scalar("float", 0.0)
    uptime_s: float = scalar("float", 0.0)
    extra: dict[str, Any] = scalar("map", {})


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TYPE: cls for cls in (Scan, Odom, Moving, Clusters, Tracks, Verified, Model, Truth, Stats)
}

M = TypeVar("M", bound=Message)


def _specs(cls: type[Message]) -> list[tuple[str, _Spec]]:
    return [(f.name, f.metadata["spec"]) for f in dataclasses.fields(cls)]


@dataclass(frozen=True)
class _Field:
    """One field of a message type, with what encode/decode need precomputed (numpy dtype, itemsize)."""

    name: str
    spec: _Spec
    is_array: bool
    np_dtype: Any
    itemsize: int
    ndim: int
    #: (axis, fixed length or None, shared dimension name or None) for every constrained axis
    checks: tuple[tuple[int, int | None, str | None], ...]
    #: a scalar of exactly this type is valid as it is (what _check_scalar returns for it unchanged)
    exact: type | None = None


_PLANS: dict[type, tuple[_Field, ...]] = {}
_EXACT: dict[str, type] = {"float": float, "int": int, "str": str, "bool": bool}


def _plan(cls: type[Message]) -> tuple[_Field, ...]:
    """The fields of ``cls`` in declaration order (the wire order), computed once per type."""
    plan = _PLANS.get(cls)
    if plan is None:
        fields = []
        for name, spec in _specs(cls):
            is_array = spec.kind == "array"
            dt = np.dtype(spec.dtype) if is_array else None
            checks = tuple((i, w if isinstance(w, int) else None, w if isinstance(w, str) else None)
                           for i, w in enumerate(spec.shape) if w is not None)
            fields.append(_Field(name, spec, is_array, dt, dt.itemsize if dt is not None else 0,
                                 len(spec.shape), checks, _EXACT.get(spec.kind)))
        plan = _PLANS[cls] = tuple(fields)
    return plan


def _check_shape_fast(f: _Field, shape: tuple[int, ...] | list[int], dims: dict[str, int]) -> None:
    """:func:`_check_shape` with the constrained axes precomputed (the same errors)."""
    if len(shape) != f.ndim:
        _check_shape(f.name, list(shape), f.spec, dims)  # raises
    for i, fixed, shared in f.checks:
        got = shape[i]
        if fixed is not None:
            if got != fixed:
                _check_shape(f.name, list(shape), f.spec, dims)  # raises
        elif shared is not None and dims.setdefault(shared, got) != got:
            _check_shape(f.name, list(shape), f.spec, dims)  # raises


def encode(msg: Message) -> bytes:
    """Encode a message to msgpack bytes (checking it on the way, so a bad message fails at the sender)."""
    out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": msg.TYPE}
    dims: dict[str, int] = {}
    for f in _plan(type(msg)):
        name, spec = f.name, f.spec
        value = getattr(msg, name)
        if value is None:
            if not spec.optional:
                raise SchemaError(f"{name}: missing")
            continue
        if f.is_array:
            arr = np.asarray(value)
            _check_shape_fast(f, arr.shape, dims)
            a = np.ascontiguousarray(arr, dtype=f.np_dtype)
            out[name] = {"dtype": spec.dtype, "shape": list(a.shape), "data": a.tobytes()}
        elif type(value) is f.exact:
            out[name] = value
        else:
            out[name] = _check_scalar(name, value, spec.kind)
    try:
        return msgpack.packb(out, use_bin_type=True)
    except (OverflowError, TypeError, ValueError) as exc:  # e.g. an int beyond 64 bits in a map
        raise SchemaError(f"cannot encode {msg.TYPE}: {exc}") from None


def peek_type(payload: bytes) -> str:
    """The ``type`` of a payload without full validation (raises SchemaError)."""
    return _unpack(payload).get("type", "")


def _unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise SchemaError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise SchemaError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, TypeError, ...)
        raise SchemaError(f"not msgpack: {exc}") from None
    if not isinstance(obj, dict):
        raise SchemaError(f"message must be a map, got {type(obj).__name__}")
    return obj


def decode(payload: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Decode and validate a payload as message type ``cls``. Raises SchemaError only."""
    obj = _unpack(payload)
    v = obj.get("v")
    if not isinstance(v, str):
        raise SchemaError(f"v: expected a version string, got {type(v).__name__}")
    try:
        major = int(v.split(".", 1)[0])
    except ValueError:
        raise SchemaError(f"v: malformed version {v!r}") from None
    if major > SCHEMA_MAJOR:
        raise SchemaError(f"v: schema version {v} is newer than {SCHEMA_VERSION}")
    if major < SCHEMA_MAJOR:
        raise SchemaError(f"v: schema version {v} is older than {SCHEMA_VERSION}")
    if obj.get("type") != cls.TYPE:
        raise SchemaError(f"type: {obj.get('type')!r}, expected {cls.TYPE!r}")
    kwargs: dict[str, Any] = {}
    dims: dict[str, int] = {}
    for f in _plan(cls):
        name, spec = f.name, f.spec
        value = obj.get(name)
        if value is None:
            if not spec.optional:
                raise SchemaError(f"{name}: missing")
            continue
        if f.is_array:
            kwargs[name] = _decode_array_fast(f, value, dims)
        elif type(value) is f.exact:
            kwargs[name] = value
        else:
            kwargs[name] = _check_scalar(name, value, spec.kind)
    return cls(**kwargs)


def _decode_array_fast(f: _Field, obj: Any, dims: dict[str, int]) -> np.ndarray:
    """:func:`_decode_array` with the field's numpy dtype and itemsize precomputed; the same checks and
    errors, in the same order."""
    name, spec = f.name, f.spec
    if type(obj) is not dict:
        if not isinstance(obj, dict):
            raise SchemaError(f"{name}: expected an array map, got {type(obj).__name__}")
    dtype, data = obj.get("dtype"), obj.get("data")
    shape: Any = obj.get("shape")
    if dtype != spec.dtype:
        raise SchemaError(f"{name}: dtype {dtype!r}, expected {spec.dtype!r}")
    ok = type(shape) is list
    if ok:
        for s in shape:
            if type(s) is not int or s < 0:
                ok = False
                break
    if not ok and (not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise SchemaError(f"{name}: shape must be a list of non-negative ints, got {shape!r}")
    _check_shape_fast(f, shape, dims)
    if type(data) is not bytes:
        if not isinstance(data, bytes):
            raise SchemaError(f"{name}: data must be bin, got {type(data).__name__}")
    count = math.prod(shape)
    if len(data) != count * f.itemsize:
        raise SchemaError(f"{name}: {len(data)} bytes for shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=f.np_dtype).reshape(shape).copy()


def messages_equal(a: Message, b: Message) -> bool:
    """Field-by-field equality, arrays compared bitwise (NaN equal to NaN)."""
    if type(a) is not type(b):
        return False
    for name, spec in _specs(type(a)):
        x, y = getattr(a, name), getattr(b, name)
        if spec.kind == "array" and x is not None and y is not None:
            xa = np.ascontiguousarray(x, dtype=np.dtype(spec.dtype))
            ya = np.ascontiguousarray(y, dtype=np.dtype(spec.dtype))
            if xa.shape != ya.shape or xa.tobytes() != ya.tobytes():
                return False
        elif spec.kind == "float" and isinstance(x, float) and isinstance(y, float):
            if not (x == y or (math.isnan(x) and math.isnan(y))):
                return False
        elif x != y:
            return False
    return True
