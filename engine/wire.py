"""The wire protocol: small versioned messages with msgpack to_wire/from_wire (shared by stream/ and clients/)."""

from __future__ import annotations

import math
import reprlib
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from .errors import InputError

PROTOCOL_VERSION = 3
"""Bumped on any change a client must know about; messages of another version are rejected.
2: bone rotations in ``pose`` (``rotations``, ``music_beat``) and the bones' rest pose in ``hello``.
3: what the room hears and whether it dances, in every ``pose`` (``hearing``, ``dancing``), and the operator's mode
in ``hello`` (``mode``)."""

QUATERNION_ORDER = "xyzw"
"""Rotations are unit quaternions (x, y, z, w), scalar last."""

POSE_FPS = (20, 30, 60)
"""Frame rates a subscriber may ask for: 20 is the engine's own, 30 and 60 are interpolated."""

STATES = ("waiting", "started", "playing", "silent", "lost", "ended", "stopping")
"""Status states: waiting (no source), started (a stream began), playing (sound after silence),
silent (a whole hop below the silence threshold), lost (the source vanished), ended, stopping."""

HEARING = ("music", "speech", "quiet")
"""What a room's listener hears (engine.music.listener): the pose's ``hearing``."""

MODES = ("auto", "dance", "idle")
"""The operator's mode of a room (engine.config.MODES): the hello's ``mode``."""

PCM_DTYPES = {"f32le": "<f4", "s16le": "<i2"}
"""Ingest sample formats and their numpy dtypes."""


class WireError(InputError):
    """A message that is not valid msgpack, not ours, of another protocol version, or malformed."""


class VersionError(WireError):
    """A message of another protocol version: the two sides need the same release (retrying cannot help)."""


def pack_array(a: np.ndarray) -> dict[str, Any]:
    """An array as {shape, data}: raw little-endian float32 bytes in C order."""
    a = np.ascontiguousarray(a, dtype="<f4")
    return {"shape": list(a.shape), "data": a.tobytes()}


def _no_rows(cols: int) -> np.ndarray:
    return np.zeros((0, cols), np.float32)


MAX_ARRAY_DIMS = 8
"""Arrays on the wire have at most this many dimensions (ours have two)."""


def unpack_array(d: Any, what: str, cols: int | None = None) -> np.ndarray:
    """The inverse of ``pack_array`` (a read-only float32 view on the message bytes).

    ``shape`` must be a list of non-negative ints whose product times 4 is the length of ``data``
    (so nothing is allocated from a claimed shape); ``cols``: the array must be (n, cols)."""
    if not isinstance(d, dict):
        raise WireError(f"{what}: bad array (a map with 'shape' and 'data', not {type(d).__name__})")
    shape, data = d.get("shape"), d.get("data")
    if (not isinstance(shape, list) or len(shape) > MAX_ARRAY_DIMS
            or not all(type(s) is int and s >= 0 for s in shape)):
        raise WireError(f"{what}: bad array shape {reprlib.repr(shape)} (a list of at most {MAX_ARRAY_DIMS} "
                        f"non-negative ints)")
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"{what}: bad array data (bytes, not {type(data).__name__})")
    if 4 * math.prod(shape) != len(data):
        raise WireError(f"{what}: bad array: shape {shape} needs {4 * math.prod(shape)} bytes of float32, "
                        f"got {len(data)}")
    if cols is not None and (len(shape) != 2 or shape[1] != cols):
        raise WireError(f"{what}: bad array shape {shape}, expected (n, {cols})")
    return np.frombuffer(data, dtype="<f4").reshape(shape)


def _check_listening(hearing: str, mode: str, what: str) -> None:
    if hearing not in HEARING:
        raise WireError(f"{what}: unknown hearing {reprlib.repr(hearing)} (one of {', '.join(HEARING)})")
    if mode not in MODES:
        raise WireError(f"{what}: unknown mode {reprlib.repr(mode)} (one of {', '.join(MODES)})")


_REQUIRED: Any = object()


class _Map:
    """Typed reads of one message's map: WireError naming the field for a missing key or a wrong type."""

    def __init__(self, d: Any, what: str) -> None:
        if not isinstance(d, dict):
            raise WireError(f"{what} is not a map")
        self.d = d
        self.what = what

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = _REQUIRED) -> Any:
        if key not in self.d:
            if default is _REQUIRED:
                raise WireError(f"{self.what} without {key!r}")
            return default
        v = self.d[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if not isinstance(v, kind) or isinstance(v, bool) and bool not in kinds:
            raise WireError(f"{self.what}: {key!r} has type {type(v).__name__}")
        return v

    def integer(self, key: str, default: Any = _REQUIRED) -> int:
        return int(self.get(key, int, default))

    def real(self, key: str, default: Any = _REQUIRED) -> float:
        return float(self.get(key, (int, float), default))

    def opt_real(self, key: str) -> float | None:
        v = self.get(key, (int, float, type(None)), None)
        return None if v is None else float(v)

    def text(self, key: str, default: Any = _REQUIRED) -> str:
        return str(self.get(key, str, default))

    def flag(self, key: str, default: Any = _REQUIRED) -> bool:
        return bool(self.get(key, bool, default))

    def texts(self, key: str, default: Any = _REQUIRED) -> tuple[str, ...]:
        v = tuple(self.get(key, (list, tuple), default))
        if not all(isinstance(x, str) for x in v):
            raise WireError(f"{self.what}: {key!r} must be a list of strings")
        return v

    def indices(self, key: str, n: int, default: Any = _REQUIRED) -> tuple[int, ...]:
        """A list of parent indices: ints in [-1, n)."""
        v = tuple(self.get(key, (list, tuple), default))
        if not all(type(x) is int and -1 <= x < n for x in v):
            raise WireError(f"{self.what}: {key!r} must be a list of indices in [-1, {n})")
        return v

    def sub(self, key: str, default: Any = _REQUIRED) -> _Map:
        v = self.get(key, (dict, type(None)), default)
        return _Map({} if v is None else v, f"{self.what} {key}")

    def array(self, key: str, cols: int, default: Any = _REQUIRED) -> np.ndarray:
        if default is not _REQUIRED and self.d.get(key) is None:  # absent or nil: the default
            return default
        return unpack_array(self.get(key, dict), f"{self.what} {key}", cols)


class _Wire:
    """to_wire/from_wire for every message class (msgpack of its to_dict)."""

    TYPE: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def to_wire(self) -> bytes:
        return msgpack.packb(self.to_dict(), use_bin_type=True)

    @classmethod
    def from_wire(cls, data: bytes | bytearray | memoryview) -> Any:
        """Decode and check the message is of this class (WireError otherwise)."""
        msg = from_wire(data)
        if not isinstance(msg, cls):
            raise WireError(f"expected a {cls.TYPE} message, got {msg.TYPE}")
        return msg


@dataclass(frozen=True)
class Hello(_Wire):
    """First message on /poses: what the frames will hold and how to read them."""

    TYPE: ClassVar[str] = "hello"
    fps: int
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    rest_offsets: np.ndarray  # (J, 3) metres, each joint's offset from its parent in a typical pose
    latency_s: float
    state: str
    skeleton: str = ""
    source: str = ""
    stream: int = 0
    epoch_t0: float = 0.0  # the current stream's music time 0 as Unix time (0: no stream)
    units: str = "metres"
    up: str = "y"
    handedness: str = "right"
    bone_names: tuple[str, ...] = ()  # VRM 1.0 humanoid bone names; pose rotations use this order
    bone_parents: tuple[int, ...] = ()  # parent index per bone, -1 for hips
    bone_rest: np.ndarray = field(default_factory=lambda: _no_rows(3))  # (B, 3) T-pose bone heads, metres
    floor_y: float = 0.0  # the height of the floor the positions stand on (world y)
    audio: str = ""  # path of the replayed file on this server's HTTP port ("" when there is none)
    mode: str = "auto"  # the operator's mode (MODES); what the room hears and whether it dances ride in every pose
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        _check_listening("quiet", self.mode, "hello message")

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "fps": self.fps,
                "skeleton": {"name": self.skeleton, "joint_names": list(self.joint_names),
                             "parents": list(self.parents), "rest_offsets": pack_array(self.rest_offsets)},
                "bones": {"names": list(self.bone_names), "parents": list(self.bone_parents),
                          "rest_positions": pack_array(self.bone_rest.reshape(-1, 3)),
                          "quaternion": QUATERNION_ORDER},
                "units": self.units, "axes": {"up": self.up, "handedness": self.handedness},
                "floor_y": self.floor_y, "audio": self.audio,
                "latency_s": self.latency_s, "state": self.state, "source": self.source, "stream": self.stream,
                "epoch_t0": self.epoch_t0, "mode": self.mode}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Hello:
        m = _Map(d, "hello message")
        fps = m.integer("fps")
        if fps not in POSE_FPS:
            raise WireError(f"hello message: fps {fps} is not one of {POSE_FPS}")
        sk, axes, bones = m.sub("skeleton"), m.sub("axes"), m.sub("bones", None)
        names = sk.texts("joint_names")
        parents = sk.indices("parents", len(names))
        offsets = sk.array("rest_offsets", 3)
        if not len(names) == len(parents) == offsets.shape[0]:
            raise WireError(f"hello message: {len(names)} joint names, {len(parents)} parents, "
                            f"{offsets.shape[0]} rest offsets")
        bone_names = bones.texts("names", ())
        bone_parents = bones.indices("parents", len(bone_names), ())
        rest = bones.array("rest_positions", 3, _no_rows(3))
        if not len(bone_names) == len(bone_parents) == rest.shape[0]:
            raise WireError(f"hello message: {len(bone_names)} bone names, {len(bone_parents)} parents, "
                            f"{rest.shape[0]} rest positions")
        return cls(fps=fps, joint_names=names, parents=parents, rest_offsets=offsets,
                   latency_s=m.real("latency_s"), state=m.text("state", ""), skeleton=sk.text("name", ""),
                   source=m.text("source", ""), stream=m.integer("stream", 0), epoch_t0=m.real("epoch_t0", 0.0),
                   units=m.text("units"), up=axes.text("up"), handedness=axes.text("handedness"),
                   bone_names=bone_names, bone_parents=bone_parents, bone_rest=rest,
                   floor_y=m.real("floor_y", 0.0), audio=m.text("audio", ""),
                   mode=m.text("mode", "auto"), version=m.integer("v"))


@dataclass(frozen=True)
class Pose(_Wire):
    """One frame: world positions (J, 3) float32 metres, root included, and local bone rotations (B, 4)."""

    TYPE: ClassVar[str] = "pose"
    seq: int  # per fps, counted from server start: a gap is the number of frames this client missed
    t: float  # music time, seconds from the stream's start
    sent: float  # server send time, seconds since the Unix epoch
    positions: np.ndarray  # (J, 3)
    frame: int = 0  # frame index within the stream at this fps (t = frame / fps)
    stream: int = 0
    beat: bool = False  # a motion beat of the chosen dance falls on this frame
    rotations: np.ndarray = field(default_factory=lambda: _no_rows(4))  # (B, 4) local bone rotations, xyzw
    music_beat: bool = False  # a beat of the music falls on this frame
    hearing: str = "music"  # what the room's listener heard for this second (HEARING)
    dancing: bool = True  # the frame is dance (False: the idle)
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        _check_listening(self.hearing, "auto", "pose message")

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "seq": self.seq, "t": self.t, "sent": self.sent,
                "frame": self.frame, "stream": self.stream, "beat": self.beat, "music_beat": self.music_beat,
                "hearing": self.hearing, "dancing": self.dancing,
                "positions": pack_array(self.positions), "rotations": pack_array(self.rotations.reshape(-1, 4))}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pose:
        m = _Map(d, "pose message")
        return cls(seq=m.integer("seq"), t=m.real("t"), sent=m.real("sent"), positions=m.array("positions", 3),
                   frame=m.integer("frame", 0), stream=m.integer("stream", 0), beat=m.flag("beat", False),
                   rotations=m.array("rotations", 4, _no_rows(4)), music_beat=m.flag("music_beat", False),
                   hearing=m.text("hearing", "music"), dancing=m.flag("dancing", True), version=m.integer("v"))


@dataclass(frozen=True)
class Status(_Wire):
    """A change of the music source: started, playing, silent, lost, ended (and waiting, stopping)."""

    TYPE: ClassVar[str] = "status"
    state: str
    t: float = 0.0  # music time when it happened
    sent: float = 0.0
    stream: int = 0
    epoch_t0: float = 0.0  # server's estimate of the Unix time at which music time 0 played
    duration_s: float | None = None  # on ended / lost: the stream's length
    detail: str = ""
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        if self.state not in STATES:
            raise WireError(f"unknown status state {self.state!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "state": self.state, "t": self.t, "sent": self.sent,
                "stream": self.stream, "epoch_t0": self.epoch_t0, "duration_s": self.duration_s,
                "detail": self.detail}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Status:
        m = _Map(d, "status message")
        return cls(state=m.text("state"), t=m.real("t", 0.0), sent=m.real("sent", 0.0), stream=m.integer("stream", 0),
                   epoch_t0=m.real("epoch_t0", 0.0), duration_s=m.opt_real("duration_s"),
                   detail=m.text("detail", ""), version=m.integer("v"))


@dataclass(frozen=True)
class AudioFormat(_Wire):
    """First message a publisher sends on /ingest: how the PCM blocks that follow are laid out."""

    TYPE: ClassVar[str] = "format"
    sample_rate: int
    channels: int = 1
    dtype: str = "f32le"  # interleaved little-endian samples: f32le or s16le
    name: str = ""  # what is playing, for logs
    duration_s: float | None = None  # the stream's length when the publisher knows it (a file)
    version: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        if self.dtype not in PCM_DTYPES:
            raise WireError(f"unknown sample format {self.dtype!r}; use one of {', '.join(PCM_DTYPES)}")
        if not 1_000 <= self.sample_rate <= 384_000:
            raise WireError(f"sample rate {self.sample_rate} is out of range")
        if not 1 <= self.channels <= 64:
            raise WireError(f"channel count {self.channels} is out of range")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise WireError(f"stream length {self.duration_s} is not a finite number of seconds >= 0")

    @property
    def frame_bytes(self) -> int:
        return np.dtype(PCM_DTYPES[self.dtype]).itemsize * self.channels

    def decode(self, data: bytes) -> np.ndarray:
        """PCM bytes -> (n, channels) float32 in [-1, 1]."""
        if len(data) % self.frame_bytes:
            raise WireError(f"audio block of {len(data)} bytes is not whole {self.channels}-channel "
                            f"{self.dtype} frames")
        a = np.frombuffer(data, dtype=PCM_DTYPES[self.dtype]).reshape(-1, self.channels)
        return a.astype(np.float32) / 32768.0 if self.dtype == "s16le" else a.astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "sample_rate": self.sample_rate, "channels": self.channels,
                "dtype": self.dtype, "name": self.name, "duration_s": self.duration_s}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AudioFormat:
        m = _Map(d, "format message")
        return cls(sample_rate=m.integer("sample_rate"), channels=m.integer("channels"), dtype=m.text("dtype"),
                   name=m.text("name", ""), duration_s=m.opt_real("duration_s"), version=m.integer("v"))


@dataclass(frozen=True)
class AudioBlock(_Wire):
    """PCM samples from a publisher, in the format of its AudioFormat message (any number of frames)."""

    TYPE: ClassVar[str] = "audio"
    data: bytes
    seq: int = 0
    version: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "seq": self.seq, "data": self.data}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AudioBlock:
        m = _Map(d, "audio message")
        return cls(data=bytes(m.get("data", (bytes, bytearray))), seq=m.integer("seq", 0), version=m.integer("v"))


@dataclass(frozen=True)
class AudioEnd(_Wire):
    """A publisher's last message: the music ended (a disconnect without it means the source was lost)."""

    TYPE: ClassVar[str] = "end"
    detail: str = ""
    version: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "detail": self.detail}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> AudioEnd:
        m = _Map(d, "end message")
        return cls(detail=m.text("detail", ""), version=m.integer("v"))


Message = Hello | Pose | Status | AudioFormat | AudioBlock | AudioEnd
MESSAGE_TYPES: dict[str, Any] = {c.TYPE: c for c in (Hello, Pose, Status, AudioFormat, AudioBlock, AudioEnd)}


@dataclass(frozen=True)
class Codec:
    """msgpack encoding of the messages above (bytes in, bytes out; no I/O)."""

    types: dict[str, Any] = field(default_factory=lambda: dict(MESSAGE_TYPES))

    def encode(self, msg: Message) -> bytes:
        return msg.to_wire()

    def decode(self, data: bytes | bytearray | memoryview | str) -> Message:
        if isinstance(data, str):
            raise WireError("text message: the protocol is binary msgpack")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise WireError(f"a message is bytes, got {type(data).__name__}")
        try:
            d = msgpack.unpackb(data, raw=False)
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
            raise WireError(f"not a msgpack message ({exc})") from exc
        if not isinstance(d, dict) or not isinstance(d.get("type"), str):
            raise WireError("message is not a map with a 'type' string")
        kind: str = d["type"]
        cls = self.types.get(kind)
        if cls is None:
            raise WireError(f"unknown message type {reprlib.repr(kind)}")
        v = d.get("v")
        if type(v) is not int or v != PROTOCOL_VERSION:
            raise VersionError(f"{kind} message of protocol version {reprlib.repr(v)}; "
                               f"this side speaks {PROTOCOL_VERSION}")
        try:
            msg: Message = cls.from_dict(d)
        except (KeyError, TypeError, ValueError, OverflowError, IndexError) as exc:  # a last line of defence
            raise WireError(f"malformed {kind} message ({reprlib.repr(str(exc))})") from exc
        return msg


CODEC = Codec()


def to_wire(msg: Message) -> bytes:
    """Encode any protocol message to msgpack bytes."""
    return CODEC.encode(msg)


def from_wire(data: bytes | bytearray | memoryview | str) -> Message:
    """Decode msgpack bytes to the message they hold; WireError for anything else."""
    return CODEC.decode(data)
