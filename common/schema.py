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

class SchemaError(ValueError):
    """A payload that is not a valid artrack message; the text says what is wrong."""


class LimitError(SchemaError):
    """A message over one of the bounds of :class:`Limits` (the text names the bound and its key)."""


@dataclass(frozen=True)
class Limits:
    """What one message may hold. The parameter tree's ``limits`` table (``common.config.LimitsParams``,
    where each bound is documented, with its key ``limits.<name>``) has these names and defaults; any
    object with these attributes can be passed to :func:`decode` and :func:`check_bounds`."""

    max_message_bytes: int = 4 * 1024 * 1024
    max_beams: int = 10_000
    max_points: int = 10_000
    max_clusters: int = 1_000
    max_tracks: int = 1_000
    max_categories: int = 1_024
    max_targets: int = 1_000


DEFAULT_LIMITS = Limits()
#: Payloads larger than this are refused before msgpack looks at them, whatever the limits say.
MAX_PAYLOAD_BYTES = DEFAULT_LIMITS.max_message_bytes
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


# --------------------------------------------------------------------------- field specs

_DTYPES = {"<f4", "<f8", "<i4", "<i8", "<u1", "<u2", "<i2", "|u1", "|b1"}


@dataclass(frozen=True)
class _Spec:
    kind: str  # "array" | "float" | "time" | "int" | "str" | "bool" | "strlist" | "map"
    dtype: str = ""
    shape: tuple[int | str | None, ...] = ()  # None: any length; str: tied to another field's dim
    optional: bool = False
    #: per axis (arrays) or for the length (strlist): the ``Limits`` attribute that bounds it, "+1" allowed
    bound: tuple[str | None, ...] = ()


def array(dtype: str, shape: tuple[int | str | None, ...], *, optional: bool = False,
          bound: tuple[str | None, ...] = ()) -> Any:
    """A numpy array field. ``shape`` entries: an int (fixed), None (any) or a name shared between fields
    (e.g. ``"n"``) that must have the same length everywhere it appears in the message. ``bound`` names,
    per axis, the :class:`Limits` attribute that caps it (``"max_clusters+1"``: one more)."""
    default: Any = dataclasses.MISSING if not optional else None
    return field(default=default, metadata={"spec": _Spec("array", dtype, shape, optional, bound)})


def scalar(kind: str, default: Any = dataclasses.MISSING, *, bound: str | None = None) -> Any:
    optional = default is not dataclasses.MISSING
    spec_bound = (bound,) if bound else ()
    if isinstance(default, list | dict):
        factory = (lambda d=default: type(d)(d))  # noqa: E731
        return field(default_factory=factory, metadata={"spec": _Spec(kind, optional=True, bound=spec_bound)})
    return field(default=default, metadata={"spec": _Spec(kind, optional=optional, bound=spec_bound)})


def _check_scalar(name: str, value: Any, kind: str) -> Any:
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SchemaError(f"{name}: expected a number, got {type(value).__name__}")
        return float(value)
    if kind == "time":  # a stamp: NaN or ±inf would reset every stage's clock as a time fault
        t = _check_scalar(name, value, "float")
        if not math.isfinite(t):
            raise SchemaError(f"{name}: {t} is not a finite time")
        return t
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SchemaError(f"{name}: expected an int, got {type(value).__name__}")
        if not INT64_MIN <= value <= INT64_MAX:
            raise SchemaError(f"{name}: {value} is outside the signed 64-bit range")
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
    if kind == "map":  # the keys' distinct types, not each key: a map's keys are all str but for a bad message
        if not isinstance(value, dict) or not all(issubclass(t, str) for t in set(map(type, value))):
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
    stamp: float = scalar("time")


@dataclass
class Scan(Message):
    """One laser scan in the laser frame (x forward, y left): beam i at angle_min + i·angle_increment.
    ``ranges`` are metres, NaN for no return. ``flags`` are the S300 per-beam bits 13–15 (0 if unknown)."""

    TYPE: ClassVar[str] = "scan"
    ranges: np.ndarray = array("<f4", ("n",), bound=("max_beams",))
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
    ranges: np.ndarray = array("<f4", ("n",), bound=("max_beams",))
    angle_min: float = scalar("float")
    angle_increment: float = scalar("float")
    moving: np.ndarray = array("|b1", ("n",))
    points: np.ndarray = array("<f8", ("m", 2), bound=("max_points", None))
    beams: np.ndarray = array("<i4", ("m",))
    pose: np.ndarray = array("<f8", (3,))
    icp_used: bool = scalar("bool", False)
    icp_fallback: bool = scalar("bool", False)
    diagnostics: dict[str, Any] = scalar("map", {})
    #: one σ of this frame's motion estimate: translation (m), rotation (rad) (background/pipeline.py)
    pose_sigma: np.ndarray | None = array("<f8", (2,), optional=True)
    #: per beam, moving and on structure that the recent scans held static in the world frame
    #: (``background.static_memory`` with ``veto_births``): the tracker starts and confirms no track on it;
    #: absent: none is
    on_structure: np.ndarray | None = array("|b1", ("n",), optional=True)


#: ``Clusters.evidence``: what the classifier's votes say of a cluster (services/classifier/voting.py); a
#: receiver that does not know NOVEL, STATIC or the FLEET_ kinds (added later) takes it as UNFAMILIAR
FAMILIAR, UNFAMILIAR, OUTLIER, NOVEL, STATIC = 0, 1, 2, 3, 4
#: ... of another robot's category seen moving, seen on static structure; no category fits a fleet's view
FLEET_MOVING, FLEET_STATIC, FLEET_NOVEL = 5, 6, 7


@dataclass
class Clusters(Message):
    """Clusters of one scan: points concatenated with ``offsets`` (q+1), centres of gravity, the 14
    normalised features, Fuzzy ART category (-1: none fits), the dominant flag (eq. 8) and the category
    evidence for the tracker's confirmation."""

    TYPE: ClassVar[str] = "clusters"
    scan_seq: int = scalar("int")
    pose: np.ndarray = array("<f8", (3,))
    points: np.ndarray = array("<f8", ("p", 2), bound=("max_points", None))
    offsets: np.ndarray = array("<i4", (None,), bound=("max_clusters+1",))
    cog: np.ndarray = array("<f8", ("q", 2), bound=("max_clusters", None))
    features: np.ndarray = array("<f8", ("q", 14))
    category: np.ndarray = array("<i4", ("q",))
    dominant: np.ndarray = array("|b1", ("q",))
    beam_span: np.ndarray = array("<i4", ("q", 2))
    votes: np.ndarray = array("<f8", (None,), bound=("max_categories",))
    #: FAMILIAR … FLEET_NOVEL (above) per cluster (absent: every cluster UNFAMILIAR)
    evidence: np.ndarray | None = array("|i1", ("q",), optional=True)
    #: the scan's ``Moving.pose_sigma`` (absent: no pose uncertainty known)
    pose_sigma: np.ndarray | None = array("<f8", (2,), optional=True)
    #: per cluster, whether it lies on remembered static structure (``Moving.on_structure``, at least
    #: ``background.static_memory.cluster_fraction`` of its points); absent: none does
    on_structure: np.ndarray | None = array("|b1", ("q",), optional=True)


@dataclass
class Tracks(Message):
    """Tracker output for one scan. State is [x, vx, y, vy, ω] in the absolute frame."""

    TYPE: ClassVar[str] = "tracks"
    scan_seq: int = scalar("int")
    pose: np.ndarray = array("<f8", (3,))
    ids: np.ndarray = array("<i4", ("t",), bound=("max_tracks",))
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
    clusters: np.ndarray = array("<i4", ("v",), bound=("max_clusters",))
    track_ids: np.ndarray = array("<i4", ("v",))
    occluded: np.ndarray = array("<i4", (None, 2), bound=("max_clusters", None))
    #: per cluster, how far its track has travelled from its birth cluster (m; management.travelled): the
    #: background remembers the place of a target that proved it moves (attenuation.py, "Verified targets");
    #: absent: unknown, as if none had
    travelled: np.ndarray | None = array("<f4", ("v",), optional=True)
    #: the position (absolute frame, m) of every track the tracker holds after this scan, tentative and
    #: confirmed, then of the confirmed tracks it lost lately (re-acquisition; as many as fit in
    #: ``limits.max_tracks``): the background's memory of static structure keeps their returns out
    #: (static_memory.py); absent: none known
    tracked: np.ndarray | None = array("<f8", ("k", 2), optional=True, bound=("max_tracks", None))
    #: per ``tracked`` entry, what the tracker knows of it: TRACK_TENTATIVE … TRACK_LOST (below; absent with
    #: ``tracked``: every entry TRACK_TENTATIVE)
    tracked_kind: np.ndarray | None = array("|i1", ("k",), optional=True)
    #: per ``tracked`` entry, how far that track travelled from its birth cluster (m; management.travelled; a
    #: lost track: NaN); absent with ``tracked``
    tracked_travelled: np.ndarray | None = array("<f4", ("k",), optional=True)


#: ``Verified.tracked_kind``: a tentative track; a tentative one born near a confirmed track lost lately (it
#: may resume it); a confirmed track; a confirmed one that proved it moves (travelled
#: ``tracker.management.reacquire.min_travel_m``, or resumed a lost track that had); a confirmed track lost lately
TRACK_TENTATIVE, TRACK_RESUMING, TRACK_CONFIRMED, TRACK_PROVED, TRACK_LOST = 0, 1, 2, 3, 4


@dataclass
class Model(Message):
    """A learned Fuzzy ART category model. ``weights`` are complement-coded (c, 28); ``origins`` name the
    robot that created each category; ``version`` grows on every change; ``epoch`` names the start of the
    model (a robot that starts without its model file starts a new one; absent: 0, the models before
    epochs; services/classifier/model.py)."""

    TYPE: ClassVar[str] = "model"
    origin: str = scalar("str")
    version: int = scalar("int")
    weights: np.ndarray = array("<f8", ("c", None), bound=("max_categories", None))
    votes: np.ndarray = array("<f8", ("c",))
    origins: list[str] = scalar("strlist", [], bound="max_categories")
    iteration: int = scalar("int", 0)
    epoch: int = scalar("int", 0)
    #: per category, the verified clusters learned from moving and from near-static tracks (services/classifier/
    #: motion.py); absent: no record (the models before it), as if none were counted
    motion: np.ndarray | None = array("<f8", ("c", 2), optional=True)
    #: per category, its clusters that the tracker did not verify (motion.py); absent: none counted
    unverified: np.ndarray | None = array("<f8", ("c",), optional=True)


@dataclass
class Truth(Message):
    """Simulator ground truth for one scan: target poses and shapes, the true observer pose and, per beam,
    what it hit (-1 nothing, 0 the static world, k > 0 target id k)."""

    TYPE: ClassVar[str] = "truth"
    scan_seq: int = scalar("int")
    ids: np.ndarray = array("<i4", ("t",), bound=("max_targets",))
    kinds: list[str] = scalar("strlist", bound="max_targets")
    poses: np.ndarray = array("<f8", ("t", 3))
    sizes: np.ndarray = array("<f8", ("t", 2))
    observer: np.ndarray = array("<f8", (3,))
    beam_hit: np.ndarray = array("<i4", (None,), bound=("max_beams",))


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


# --------------------------------------------------------------------------- the codec (one path)


@dataclass(frozen=True)
class _Field:
    """One field of a message type, with what encode/decode need computed once (numpy dtype, itemsize,
    the constrained axes and the bounds)."""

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
    #: (axis, Limits attribute, allowance) for every bounded axis (axis 0 for a strlist's length)
    bounds: tuple[tuple[int, str, int], ...] = ()


_PLANS: dict[type, tuple[_Field, ...]] = {}
_EXACT: dict[str, type] = {"float": float, "str": str, "bool": bool}  # ints are range-checked


def _parse_bound(b: str) -> tuple[str, int]:
    name, _, extra = b.partition("+")
    return name, int(extra or 0)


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
            bounds = tuple((i, *_parse_bound(b)) for i, b in enumerate(spec.bound) if b)
            fields.append(_Field(name, spec, is_array, dt, dt.itemsize if dt is not None else 0,
                                 len(spec.shape), checks, _EXACT.get(spec.kind), bounds))
        plan = _PLANS[cls] = tuple(fields)
    return plan


def _check_shape(f: _Field, shape: tuple[int, ...] | list[int], dims: dict[str, int]) -> None:
    """The number of dimensions, the fixed axes and the axes shared between fields."""
    if len(shape) != f.ndim:
        raise SchemaError(f"{f.name}: {len(shape)} dimensions, expected {f.ndim}")
    for i, fixed, shared in f.checks:
        got = shape[i]
        if fixed is not None and got != fixed:
            raise SchemaError(f"{f.name}: dimension {i} is {got}, expected {fixed}")
        if shared is not None and dims.setdefault(shared, got) != got:
            raise SchemaError(f"{f.name}: dimension {i} is {got}, but {shared} = {dims[shared]} elsewhere")


def _check_bounds(f: _Field, lengths: tuple[int, ...] | list[int], limits: Any) -> None:
    for i, attr, extra in f.bounds:
        cap = int(getattr(limits, attr)) + extra
        if lengths[i] > cap:
            raise LimitError(f"{f.name}: {lengths[i]} over the bound limits.{attr} = {cap - extra}")


_BOUNDED: dict[type, tuple[_Field, ...]] = {}


def _bounded(cls: type[Message]) -> tuple[_Field, ...]:
    """The fields of ``cls`` with a bound (:func:`_plan`'s, computed once per type)."""
    plan = _BOUNDED.get(cls)
    if plan is None:
        plan = _BOUNDED[cls] = tuple(f for f in _plan(cls) if f.bounds)
    return plan


def check_bounds(msg: Message, limits: Any = DEFAULT_LIMITS) -> None:
    """Raise :class:`LimitError` if a decoded (or built) message is over a bound of ``limits`` (a stage's
    entry check; :func:`decode` makes the same check before it copies any array)."""
    for f in _bounded(type(msg)):
        value = getattr(msg, f.name)
        if value is None:
            continue
        shape = (value.shape if type(value) is np.ndarray else np.shape(value)) if f.is_array else (len(value),)
        _check_bounds(f, shape, limits)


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
            arr = value if type(value) is np.ndarray else np.asarray(value)
            _check_shape(f, arr.shape, dims)
            if arr.dtype != f.np_dtype:
                arr = arr.astype(f.np_dtype)  # the cast np.ascontiguousarray(arr, dtype=…) makes
            # tobytes gives the C-order bytes of any layout: those of the contiguous copy
            out[name] = {"dtype": spec.dtype, "shape": list(arr.shape), "data": arr.tobytes()}
        elif (type(value) is f.exact or (spec.kind == "int" and type(value) is int and INT64_MIN <= value <= INT64_MAX)
              or (spec.kind == "time" and type(value) is float and math.isfinite(value))):
            out[name] = value  # what _check_scalar returns for it
        else:
            out[name] = _check_scalar(name, value, spec.kind)
    try:
        return msgpack.packb(out, use_bin_type=True)
    except (OverflowError, TypeError, ValueError) as exc:  # e.g. an int beyond 64 bits in a map
        raise SchemaError(f"cannot encode {msg.TYPE}: {exc}") from None


def peek_type(payload: bytes) -> str:
    """The ``type`` of a payload without full validation (raises SchemaError)."""
    return _unpack(payload, DEFAULT_LIMITS).get("type", "")


def _unpack(payload: bytes | bytearray | memoryview, limits: Any) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise SchemaError(f"payload must be bytes, got {type(payload).__name__}")
    cap = int(limits.max_message_bytes)
    if len(payload) > cap:
        raise LimitError(f"payload of {len(payload)} bytes over the bound limits.max_message_bytes = {cap}")
    try:
        obj = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, ValueError, TypeError, ...)
        raise SchemaError(f"not msgpack: {exc}") from None
    if not isinstance(obj, dict):
        raise SchemaError(f"message must be a map, got {type(obj).__name__}")
    return obj


def decode(payload: bytes | bytearray | memoryview, cls: type[M], limits: Any = None) -> M:
    """Decode and validate a payload as message type ``cls``, within ``limits`` (default
    :data:`DEFAULT_LIMITS`): the byte bound before msgpack sees the payload, every other bound before any
    array is copied. Raises SchemaError (LimitError for a bound) only."""
    limits = DEFAULT_LIMITS if limits is None else limits
    return _decode_map(_unpack(payload, limits), cls, limits)


def _check_version(v: Any) -> None:
    """A version of another major number (or no version string) is refused; a minor one is read."""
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


def _decode_map(obj: dict[str, Any], cls: type[M], limits: Any) -> M:
    """Every check, raising SchemaError (LimitError for a bound) on the first that fails: the version and
    the type; then, field by field in wire order, presence, each array's header (dtype, shape, fixed and
    shared axes, bounds, data length) and each list's bound; then the scalars' types. Nothing is copied
    before all of them pass. One flat loop over plain tuples, as it runs on every message a service reads."""
    if obj.get("v") != SCHEMA_VERSION:
        _check_version(obj.get("v"))
    if obj.get("type") != cls.TYPE:
        raise SchemaError(f"type: {obj.get('type')!r}, expected {cls.TYPE!r}")
    dims: dict[str, int] = {}
    arrays: list[tuple[str, Any, Any]] = []
    scalars: list[tuple[str, Any, str]] = []  # not of the exact type: _check_scalar's, after every bound
    kwargs: dict[str, Any] = {}
    for f, name, optional, is_array, dtype, np_dtype, itemsize, bounds, exact, kind in _decode_plan(cls):
        value = obj.get(name)
        if value is None:
            if not optional:
                raise SchemaError(f"{name}: missing")
        elif is_array:
            if type(value) is not dict:
                raise SchemaError(f"{name}: expected an array map, got {type(value).__name__}")
            shape: Any = value.get("shape")
            data = value.get("data")
            if value.get("dtype") != dtype:
                raise SchemaError(f"{name}: dtype {value.get('dtype')!r}, expected {dtype!r}")
            size = itemsize if type(shape) is list else -1  # -1: not a list of non-negative ints
            for w in shape if size > 0 else ():
                if type(w) is not int or w < 0:
                    size = -1
                    break
                size *= w
            if size < 0:
                raise SchemaError(f"{name}: shape must be a list of non-negative ints, got {shape!r}")
            _check_shape(f, shape, dims)
            if bounds:
                _check_bounds(f, shape, limits)
            if type(data) is not bytes:
                raise SchemaError(f"{name}: data must be bin, got {type(data).__name__}")
            if len(data) != size:
                raise SchemaError(f"{name}: {len(data)} bytes for shape {shape} of {dtype}")
            arrays.append((name, np_dtype, value))
        elif bounds:  # a bounded list (strlist)
            _check_bounds(f, (len(value),) if type(value) is list else (0,), limits)
            scalars.append((name, value, kind))
        elif (type(value) is exact or (kind == "int" and type(value) is int and INT64_MIN <= value <= INT64_MAX)
              or (kind == "time" and type(value) is float and math.isfinite(value))):
            kwargs[name] = value  # what _check_scalar returns for it
        else:
            scalars.append((name, value, kind))
    for name, value, kind in scalars:
        kwargs[name] = _check_scalar(name, value, kind)
    for name, np_dtype, value in arrays:
        # a new array of the shape, filled with the bytes: what frombuffer(…).reshape(…).copy() gives (owning,
        # writable, C order), in one numpy call instead of three (a zero-size view cannot be cast: nothing to copy)
        a = kwargs[name] = np.empty(value["shape"], dtype=np_dtype)
        if a.size:
            a.data.cast("B")[:] = value["data"]
    return cls(**kwargs)


_DECODE_PLANS: dict[type, tuple[tuple[Any, ...], ...]] = {}


def _decode_plan(cls: type[Message]) -> tuple[tuple[Any, ...], ...]:
    """:func:`_plan` as plain tuples, for :func:`_decode_map`'s loop."""
    plan = _DECODE_PLANS.get(cls)
    if plan is None:
        plan = _DECODE_PLANS[cls] = tuple(
            (f, f.name, f.spec.optional, f.is_array, f.spec.dtype, f.np_dtype, f.itemsize, f.bounds, f.exact,
             f.spec.kind) for f in _plan(cls))
    return plan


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
        elif spec.kind in ("float", "time") and isinstance(x, float) and isinstance(y, float):
            if not (x == y or (math.isnan(x) and math.isnan(y))):
                return False
        elif x != y:
            return False
    return True
