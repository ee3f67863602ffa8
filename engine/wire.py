"""The wire protocol: small versioned messages with msgpack to_wire/from_wire (shared by stream/ and clients/)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from .errors import InputError

PROTOCOL_VERSION = 2
"""Bumped on any change a client must know about; messages of another version are rejected.
2: bone rotations in ``pose`` (``rotations``, ``music_beat``) and the bones' rest pose in ``hello``."""

QUATERNION_ORDER = "xyzw"
"""Rotations are unit quaternions (x, y, z, w), scalar last."""

POSE_FPS = (20, 30, 60)
"""Frame rates a subscriber may ask for: 20 is the engine's own, 30 and 60 are interpolated."""

STATES = ("waiting", "started", "playing", "silent", "lost", "ended", "stopping")
"""Status states: waiting (no source), started (a stream began), playing (sound after silence),
silent (a whole hop below the silence threshold), lost (the source vanished), ended, stopping."""

PCM_DTYPES = {"f32le": "<f4", "s16le": "<i2"}
"""Ingest sample formats and their numpy dtypes."""


class WireError(InputError):
    """A message that is not valid msgpack, not ours, of another protocol version, or malformed."""


def pack_array(a: np.ndarray) -> dict[str, Any]:
    """An array as {shape, data}: raw little-endian float32 bytes in C order."""
    a = np.ascontiguousarray(a, dtype="<f4")
    return {"shape": list(a.shape), "data": a.tobytes()}


def _no_rows(cols: int) -> np.ndarray:
    return np.zeros((0, cols), np.float32)


def unpack_array(d: Any, what: str) -> np.ndarray:
    """The inverse of ``pack_array`` (a read-only float32 view on the message bytes)."""
    try:
        shape = tuple(int(s) for s in d["shape"])
        data = d["data"]
        a = np.frombuffer(data, dtype="<f4")
        return a.reshape(shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise WireError(f"{what}: bad array ({exc})") from exc


def _field(d: dict[str, Any], key: str, kind: type | tuple[type, ...], what: str) -> Any:
    if key not in d:
        raise WireError(f"{what} message without {key!r}")
    v = d[key]
    if not isinstance(v, kind) or isinstance(v, bool) and kind in (int, float, (int, float)):
        raise WireError(f"{what} message: {key!r} has type {type(v).__name__}")
    return v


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
    version: int = PROTOCOL_VERSION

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
                "epoch_t0": self.epoch_t0}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Hello:
        sk = _field(d, "skeleton", dict, "hello")
        axes = _field(d, "axes", dict, "hello")
        try:
            names = tuple(str(n) for n in sk["joint_names"])
            parents = tuple(int(p) for p in sk["parents"])
            offsets = unpack_array(sk["rest_offsets"], "hello rest_offsets")
            bones = d.get("bones") or {}
            if not isinstance(bones, dict):
                raise WireError("hello message: 'bones' is not a map")
            bone_names = tuple(str(n) for n in bones.get("names", ()))
            bone_parents = tuple(int(p) for p in bones.get("parents", ()))
            rest = unpack_array(bones["rest_positions"], "hello bones") if "rest_positions" in bones else _no_rows(3)
            if not len(bone_names) == len(bone_parents) == rest.shape[0]:
                raise WireError(f"hello message: {len(bone_names)} bone names, {len(bone_parents)} parents, "
                                f"{rest.shape[0]} rest positions")
            return cls(fps=int(_field(d, "fps", int, "hello")), joint_names=names, parents=parents,
                       rest_offsets=offsets, latency_s=float(_field(d, "latency_s", (int, float), "hello")),
                       state=str(d.get("state", "")), skeleton=str(sk.get("name", "")),
                       source=str(d.get("source", "")), stream=int(d.get("stream", 0)),
                       epoch_t0=float(d.get("epoch_t0", 0.0)),
                       units=str(_field(d, "units", str, "hello")), up=str(axes["up"]),
                       handedness=str(axes["handedness"]), bone_names=bone_names, bone_parents=bone_parents,
                       bone_rest=rest, floor_y=float(d.get("floor_y", 0.0)), audio=str(d.get("audio", "")),
                       version=int(d["v"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise WireError(f"hello message: {exc}") from exc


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
    version: int = PROTOCOL_VERSION

    def to_dict(self) -> dict[str, Any]:
        return {"type": self.TYPE, "v": self.version, "seq": self.seq, "t": self.t, "sent": self.sent,
                "frame": self.frame, "stream": self.stream, "beat": self.beat, "music_beat": self.music_beat,
                "positions": pack_array(self.positions), "rotations": pack_array(self.rotations.reshape(-1, 4))}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Pose:
        rot = d.get("rotations")
        rotations = _no_rows(4) if rot is None else unpack_array(rot, "pose rotations")
        if rotations.ndim != 2 or rotations.shape[1] != 4:
            raise WireError(f"pose message: rotations have shape {rotations.shape}, expected (B, 4)")
        return cls(seq=int(_field(d, "seq", int, "pose")), t=float(_field(d, "t", (int, float), "pose")),
                   sent=float(_field(d, "sent", (int, float), "pose")),
                   positions=unpack_array(_field(d, "positions", dict, "pose"), "pose positions"),
                   frame=int(d.get("frame", 0)), stream=int(d.get("stream", 0)), beat=bool(d.get("beat", False)),
                   rotations=rotations, music_beat=bool(d.get("music_beat", False)), version=int(d["v"]))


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
        dur = d.get("duration_s")
        return cls(state=str(_field(d, "state", str, "status")), t=float(d.get("t", 0.0)),
                   sent=float(d.get("sent", 0.0)), stream=int(d.get("stream", 0)),
                   epoch_t0=float(d.get("epoch_t0", 0.0)), duration_s=None if dur is None else float(dur),
                   detail=str(d.get("detail", "")), version=int(d["v"]))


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
        return cls(sample_rate=int(_field(d, "sample_rate", int, "format")),
                   channels=int(_field(d, "channels", int, "format")), dtype=str(_field(d, "dtype", str, "format")),
                   name=str(d.get("name", "")),
                   duration_s=None if d.get("duration_s") is None else float(d["duration_s"]), version=int(d["v"]))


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
        return cls(data=bytes(_field(d, "data", (bytes, bytearray), "audio")), seq=int(d.get("seq", 0)),
                   version=int(d["v"]))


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
        return cls(detail=str(d.get("detail", "")), version=int(d["v"]))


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
        try:
            d = msgpack.unpackb(data, raw=False)
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
            raise WireError(f"not a msgpack message ({exc})") from exc
        if not isinstance(d, dict) or "type" not in d:
            raise WireError("message is not a map with a 'type'")
        cls = self.types.get(d["type"])
        if cls is None:
            raise WireError(f"unknown message type {d['type']!r}")
        v = d.get("v")
        if v != PROTOCOL_VERSION:
            raise WireError(f"{d['type']} message of protocol version {v!r}; this side speaks {PROTOCOL_VERSION}")
        msg: Message = cls.from_dict(d)
        return msg


CODEC = Codec()


def to_wire(msg: Message) -> bytes:
    """Encode any protocol message to msgpack bytes."""
    return CODEC.encode(msg)


def from_wire(data: bytes | bytearray | memoryview | str) -> Message:
    """Decode msgpack bytes to the message they hold; WireError for anything else."""
    return CODEC.decode(data)
