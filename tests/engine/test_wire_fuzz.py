"""Fuzzing the wire codec: any bytes or msgpack junk decodes to a valid message or raises WireError, memory bounded."""

from __future__ import annotations

import copy
import math
import tracemalloc
from dataclasses import fields
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from engine.wire import (
    MESSAGE_TYPES,
    PCM_DTYPES,
    POSE_FPS,
    PROTOCOL_VERSION,
    STATES,
    AudioBlock,
    AudioEnd,
    AudioFormat,
    Hello,
    Message,
    Pose,
    Status,
    WireError,
    from_wire,
    to_wire,
)

FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=300,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
"""Deterministic (derandomized, no example database), bounded, and never timed."""

ALLOC_PER_BYTE = 100
"""Decoding may allocate at most this many bytes per input byte (plus ALLOC_SLACK): msgpack builds one
Python object per element, and the largest object one byte can ask for is an empty map (64 bytes)."""
ALLOC_SLACK = 1 << 20
INT64 = st.integers(-(2 ** 63), 2 ** 64 - 1)  # every integer msgpack can carry


# ------------------------------------------------------------------ the oracle
def decode(data: bytes | str) -> Message | None:
    """from_wire(data), None on WireError; any other exception fails the test. Memory is bounded."""
    size = len(data)
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        try:
            msg = from_wire(data)
        except WireError:
            return None
        finally:
            peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= ALLOC_PER_BYTE * size + ALLOC_SLACK, f"decoding {size} bytes allocated {peak} bytes"
    check_valid(msg)
    return msg


def _is_int(v: Any) -> bool:
    return type(v) is int


def _rows(a: Any, cols: int) -> int:
    assert isinstance(a, np.ndarray) and a.dtype == np.float32 and a.ndim == 2 and a.shape[1] == cols, a
    return int(a.shape[0])


def _indices(v: Any, n: int) -> None:
    assert isinstance(v, tuple) and all(_is_int(p) and -1 <= p < n for p in v), v


def check_valid(msg: Message) -> None:
    """Every field has its documented type and shape; the message re-encodes and decodes to itself."""
    assert type(msg) in MESSAGE_TYPES.values() and msg.version == PROTOCOL_VERSION
    for f in fields(msg):
        v = getattr(msg, f.name)
        if f.type in ("int", "float", "bool", "str"):
            want = {"int": int, "float": float, "bool": bool, "str": str}[str(f.type)]
            assert type(v) is want, (type(msg).__name__, f.name, v)
    if isinstance(msg, Hello):
        assert msg.fps in POSE_FPS
        assert all(isinstance(n, str) for n in msg.joint_names + msg.bone_names)
        assert _rows(msg.rest_offsets, 3) == len(msg.joint_names) == len(msg.parents)
        assert _rows(msg.bone_rest, 3) == len(msg.bone_names) == len(msg.bone_parents)
        _indices(msg.parents, len(msg.joint_names))
        _indices(msg.bone_parents, len(msg.bone_names))
    elif isinstance(msg, Pose):
        _rows(msg.positions, 3)
        _rows(msg.rotations, 4)
    elif isinstance(msg, Status):
        assert msg.state in STATES and (msg.duration_s is None or type(msg.duration_s) is float)
    elif isinstance(msg, AudioFormat):
        assert msg.dtype in PCM_DTYPES and 1_000 <= msg.sample_rate <= 384_000 and 1 <= msg.channels <= 64
        assert msg.duration_s is None or (math.isfinite(msg.duration_s) and msg.duration_s >= 0)
    elif isinstance(msg, AudioBlock):
        assert type(msg.data) is bytes
    again = from_wire(to_wire(msg))
    assert same(again, msg)


def same(a: Any, b: Any) -> bool:
    """Equality that holds for NaN floats and compares arrays by shape and bytes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                and a.dtype == b.dtype and a.tobytes() == b.tobytes())
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if type(a) in MESSAGE_TYPES.values():
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    return type(a) is type(b) and a == b


# ------------------------------------------------------------------ strategies
SCALARS = (st.none() | st.booleans() | INT64 | st.floats(allow_nan=True, allow_infinity=True)
           | st.floats(width=32) | st.text(max_size=12) | st.binary(max_size=24))
JUNK = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=5)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=5), max_leaves=20)
"""Any msgpack value (maps with string keys, as the decoder's strict_map_key allows)."""

SHAPE = st.lists(st.integers(-3, 8) | INT64 | st.sampled_from([2 ** 31, 2 ** 32, 2 ** 62, 2 ** 63 - 1, -1]),
                 max_size=10)
ARRAY = st.fixed_dictionaries({"shape": SHAPE | JUNK, "data": st.binary(max_size=160) | JUNK},
                              optional={"extra": JUNK})


def _sample_messages() -> list[Message]:
    rng = np.random.default_rng(0)
    return [
        Hello(fps=60, joint_names=("root", "a", "b"), parents=(-1, 0, 1),
              rest_offsets=rng.standard_normal((3, 3)).astype(np.float32), latency_s=0.5, state="streaming",
              skeleton="s", source="ingest", stream=3, epoch_t0=1.7e9, bone_names=("hips", "spine"),
              bone_parents=(-1, 0), bone_rest=rng.standard_normal((2, 3)).astype(np.float32), floor_y=-0.1,
              audio="/audio", mode="dance"),
        Pose(seq=9, t=0.45, sent=1.7e9, positions=rng.standard_normal((3, 3)).astype(np.float32), frame=9, stream=3,
             beat=True, rotations=rng.standard_normal((2, 4)).astype(np.float32), music_beat=True, hearing="quiet",
             dancing=False),
        Status(state="lost", t=3.0, sent=1.7e9, stream=3, epoch_t0=1.7e9, duration_s=3.0, detail="gone"),
        AudioFormat(sample_rate=44_100, channels=2, dtype="s16le", name="song", duration_s=12.5),
        AudioBlock(b"\x01\x02\x03\x04", seq=5),
        AudioEnd("done"),
    ]


SAMPLES = {m.TYPE: msgpack.unpackb(to_wire(m)) for m in _sample_messages()}


def _paths(d: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in d.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out += _paths(v, (*prefix, k))
    return out


DELETE = object()


def _mutate(d: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for k in path[:-1]:
        nxt = d.get(k)
        if not isinstance(nxt, dict):
            return
        d = nxt
    if value is DELETE:
        d.pop(path[-1], None)
    else:
        d[path[-1]] = value


@st.composite
def mutated(draw: st.DrawFn) -> dict[str, Any]:
    """A valid message's map with some fields replaced by junk, odd arrays or wrong versions, or deleted."""
    kind = draw(st.sampled_from(sorted(SAMPLES)))
    d = copy.deepcopy(SAMPLES[kind])
    paths = _paths(d) + [("unknown",), ("type",), ("v",)]
    for path in draw(st.lists(st.sampled_from(paths), min_size=1, max_size=4)):
        leaf = path[-1]
        if leaf in ("rest_offsets", "rest_positions", "positions", "rotations"):
            value = draw(ARRAY | JUNK | st.just(DELETE))
        elif leaf == "v":
            value = draw(st.sampled_from([1, 2, 4, 3.0, "3", None, True, -2, 2 ** 64 - 1, PROTOCOL_VERSION]) | JUNK)
        elif leaf == "type":
            value = draw(st.sampled_from([*MESSAGE_TYPES, "Pose", "", "hello\x00"]) | JUNK)
        else:
            value = draw(JUNK | st.just(DELETE))
        _mutate(d, path, value)
    return d


# ------------------------------------------------------------------ decoding junk
@FUZZ
@given(st.binary(max_size=600))
@example(b"")
@example(b"\xc1")  # never used
@example(b"\xdd\xff\xff\xff\xff")  # an array claiming 4 G elements
@example(b"\xc6\xff\xff\xff\xff\x00")  # bin32 claiming 4 GiB
@example(b"\xdf\xff\xff\xff\xff")  # a map claiming 4 G entries
@example(b"\x91" * 5000)  # nested past the unpacker's stack
@example(b"\x81\xa4type\x91\x01")  # {"type": [1]}: an unhashable type
@example(b"\xd6\xff\x00\x00\x00\x00")  # a msgpack timestamp
@example(b"\x82\xa1v\x02\xa4type\xa4pose\x00")  # trailing bytes
def test_arbitrary_bytes_decode_to_a_message_or_wire_error(data):
    decode(data)


@FUZZ
@given(st.binary(max_size=200), st.sampled_from(sorted(SAMPLES)))
def test_valid_messages_with_garbage_appended_or_cut_short_are_refused(tail, kind):
    data = msgpack.packb(SAMPLES[kind], use_bin_type=True)
    assert decode(data) is not None
    if tail:
        assert decode(data + tail) is None  # extra data after the map
    for cut in (1, len(data) // 2, len(data) - 1):
        assert decode(data[:cut]) is None


@FUZZ
@given(JUNK)
def test_arbitrary_msgpack_values_decode_to_a_message_or_wire_error(value):
    decode(msgpack.packb(value, use_bin_type=True))


@FUZZ
@given(st.dictionaries(st.sampled_from(["type", "v", "seq", "t", "sent", "positions", "state", "data",
                                        "sample_rate", "channels", "dtype", "fps", "skeleton", "axes", "units",
                                        "latency_s", "bones", "rotations", "duration_s"]), JUNK | ARRAY,
                       max_size=12),
       st.sampled_from([*MESSAGE_TYPES, None]))
def test_maps_of_our_keys_with_values_of_any_type(d, kind):
    if kind is not None:
        d = {**d, "type": kind, "v": PROTOCOL_VERSION}
    decode(msgpack.packb(d, use_bin_type=True))


@FUZZ
@given(mutated())
def test_valid_messages_with_fields_replaced_by_junk(d):
    decode(msgpack.packb(d, use_bin_type=True))


@FUZZ
@given(SHAPE, st.binary(max_size=200), st.sampled_from(["positions", "rotations"]))
@example([2 ** 62, 4], b"", "rotations")
@example([0, 2 ** 63 - 1], b"", "positions")
@example([-1, 3], b"\x00" * 24, "positions")
@example([6], b"\x00" * 24, "positions")
@example([2, 3], b"\x00" * 25, "positions")
@example([2 ** 32, 2 ** 32, 0], b"", "positions")
def test_array_shapes_must_match_their_data(shape, data, key):
    d = copy.deepcopy(SAMPLES["pose"])
    d[key] = {"shape": shape, "data": data}
    msg = decode(msgpack.packb(d, use_bin_type=True))
    cols = 3 if key == "positions" else 4
    ok = (len(shape) == 2 and shape[0] >= 0 and shape[1] == cols and 4 * shape[0] * cols == len(data))
    assert (msg is not None) == ok
    if msg is not None:
        assert isinstance(msg, Pose) and getattr(msg, key).shape == tuple(shape)
        assert getattr(msg, key).tobytes() == data


@pytest.mark.parametrize("v", [None, 0, 1, 2, 4, 3.0, "3", True, [3], {"v": 3}])
@pytest.mark.parametrize("kind", sorted(SAMPLES))
def test_other_protocol_versions_are_refused(kind, v):
    d = dict(SAMPLES[kind], v=v)
    with pytest.raises(WireError, match="protocol version"):
        from_wire(msgpack.packb(d, use_bin_type=True))
    del d["v"]
    with pytest.raises(WireError, match="protocol version"):
        from_wire(msgpack.packb(d, use_bin_type=True))


@pytest.mark.parametrize("kind", ["Pose", "hello ", "", "ping", "poses", "format2"])
def test_unknown_message_types_are_refused(kind):
    with pytest.raises(WireError, match="unknown message type"):
        from_wire(msgpack.packb(dict(SAMPLES["pose"], type=kind), use_bin_type=True))


@pytest.mark.parametrize("data", ["", '{"type": "pose"}', None, 7, [b"\x80"]])
def test_non_bytes_are_refused(data):
    with pytest.raises(WireError):
        from_wire(data)  # type: ignore[arg-type]


def test_a_large_message_of_tiny_objects_stays_within_the_allocation_bound():
    n = 200_000  # the worst case per byte: an array of empty maps
    data = b"\xdd" + n.to_bytes(4, "big") + b"\x80" * n
    assert decode(data) is None


# ------------------------------------------------------------------ valid messages round-trip
FINITE = st.floats(allow_nan=False, allow_infinity=False)
TEXT = st.text(max_size=16)
INT = st.integers(-(2 ** 63), 2 ** 63 - 1)


def f32(rows: int, cols: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(st.floats(width=32, allow_nan=True), min_size=rows * cols, max_size=rows * cols).map(
        lambda xs: np.asarray(xs, np.float32).reshape(rows, cols))


@st.composite
def hellos(draw: st.DrawFn) -> Hello:
    j, b = draw(st.integers(0, 6)), draw(st.integers(0, 4))
    parents = tuple(draw(st.integers(-1, j - 1)) for _ in range(j))
    bone_parents = tuple(draw(st.integers(-1, b - 1)) for _ in range(b))
    return Hello(fps=draw(st.sampled_from(POSE_FPS)), joint_names=tuple(draw(st.lists(TEXT, min_size=j, max_size=j))),
                 parents=parents, rest_offsets=draw(f32(j, 3)), latency_s=draw(FINITE), state=draw(TEXT),
                 skeleton=draw(TEXT), source=draw(TEXT), stream=draw(INT), epoch_t0=draw(FINITE), units=draw(TEXT),
                 up=draw(TEXT), handedness=draw(TEXT),
                 bone_names=tuple(draw(st.lists(TEXT, min_size=b, max_size=b))), bone_parents=bone_parents,
                 bone_rest=draw(f32(b, 3)), floor_y=draw(FINITE), audio=draw(TEXT))


@st.composite
def poses(draw: st.DrawFn) -> Pose:
    return Pose(seq=draw(INT), t=draw(FINITE), sent=draw(FINITE), positions=draw(st.integers(0, 25).flatmap(
        lambda j: f32(j, 3))), frame=draw(INT), stream=draw(INT), beat=draw(st.booleans()),
        rotations=draw(st.integers(0, 20).flatmap(lambda b: f32(b, 4))), music_beat=draw(st.booleans()))


MESSAGES = st.one_of(
    hellos(), poses(),
    st.builds(Status, state=st.sampled_from(STATES), t=FINITE, sent=FINITE, stream=INT, epoch_t0=FINITE,
              duration_s=st.none() | FINITE, detail=TEXT),
    st.builds(AudioFormat, sample_rate=st.integers(1_000, 384_000), channels=st.integers(1, 64),
              dtype=st.sampled_from(sorted(PCM_DTYPES)), name=TEXT,
              duration_s=st.none() | st.floats(0, 1e9, allow_nan=False)),
    st.builds(AudioBlock, data=st.binary(max_size=256), seq=INT),
    st.builds(AudioEnd, detail=TEXT),
)


@FUZZ
@given(MESSAGES)
def test_every_valid_message_round_trips_exactly(msg):
    data = to_wire(msg)
    back = decode(data)
    assert back is not None and same(back, msg)
    assert to_wire(back) == data  # and encodes to the same bytes again


# ------------------------------------------------------------------ the ingest parser
HEADER_VALUES = {
    "sample_rate": st.sampled_from([0, 999, 1_000, 24_000, 384_000, 384_001, -1]) | INT64 | JUNK,
    "channels": st.sampled_from([0, 1, 2, 64, 65, -1]) | INT64 | JUNK,
    "dtype": st.sampled_from([*PCM_DTYPES, "u8", "F32LE", "f64le", ""]) | JUNK,
    "duration_s": st.none() | st.floats(allow_nan=True, allow_infinity=True) | INT64 | JUNK,
    "name": TEXT | JUNK,
}


@FUZZ
@given(st.fixed_dictionaries({}, optional=HEADER_VALUES))
@example({"sample_rate": 48_000, "channels": 2, "dtype": "f32le", "duration_s": math.inf})
@example({"sample_rate": 48_000, "channels": 2, "dtype": "f32le", "duration_s": math.nan})
@example({"sample_rate": 48_000, "channels": 2, "dtype": "f32le", "duration_s": -1.0})
@example({"sample_rate": 48_000.0, "channels": 2, "dtype": "f32le"})
@example({"sample_rate": True, "channels": 2, "dtype": "f32le"})
def test_format_headers_decode_to_a_usable_format_or_wire_error(d):
    msg = decode(msgpack.packb({"type": "format", "v": PROTOCOL_VERSION, **d}, use_bin_type=True))
    if msg is not None:
        assert isinstance(msg, AudioFormat) and msg.frame_bytes == msg.channels * (2 if msg.dtype == "s16le" else 4)


@FUZZ
@given(st.sampled_from(sorted(PCM_DTYPES)), st.sampled_from([1, 2, 3, 6, 64]), st.binary(max_size=1200))
@example("f32le", 2, b"\x00\x00\xc0\x7f" * 2 + b"\x00\x00\x80\x7f\x00\x00\x80\xff")  # NaN, NaN, +Inf, -Inf
@example("s16le", 1, b"\x00\x80\xff\x7f")  # -32768, 32767
@example("s16le", 2, b"\x00")  # an odd byte count
@example("f32le", 3, b"\x00" * 13)  # a partial frame
def test_audio_blocks_decode_to_whole_frames_or_wire_error(dtype, channels, data):
    fmt = AudioFormat(sample_rate=48_000, channels=channels, dtype=dtype)
    block = from_wire(AudioBlock(data, seq=1).to_wire())
    assert isinstance(block, AudioBlock)
    if len(data) % fmt.frame_bytes:
        with pytest.raises(WireError, match="whole"):
            fmt.decode(block.data)
        return
    a = fmt.decode(block.data)
    assert a.dtype == np.float32 and a.shape == (len(data) // fmt.frame_bytes, channels)
    if dtype == "s16le":
        assert np.all((a >= -1.0) & (a < 1.0))
        assert np.array_equal(a * 32768.0, np.frombuffer(data, "<i2").reshape(-1, channels))
    else:  # float32 samples arrive bit for bit (NaN and Inf included: the converter zeroes them)
        assert a.astype("<f4").tobytes() == data
