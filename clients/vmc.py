"""VMC over OSC/UDP: each pose frame as one bundle of /VMC/Ext/OK, /T, /Root/Pos and /Bone/Pos in Unity axes.

The Virtual Motion Capture protocol (protocol.vmc.info, the Performer-to-Marionette messages that VSeeFace,
Warudo, VNyan and Unity's EVMC4U receive): per frame ``/VMC/Ext/OK 1 3 0`` (int loaded, int calibration
state 3 = calibrated, int calibration mode 0 = normal: the v2.5 form), ``/VMC/Ext/T <float time>``,
``/VMC/Ext/Root/Pos "root" px py pz qx qy qz qw`` and one ``/VMC/Ext/Bone/Pos <HumanBodyBones name> px py
pz qx qy qz qw`` per bone (all float): the bone's local position (its rest offset from the parent bone)
and local rotation. Axes are Unity's: left-handed, y up, z forward. The stream is right-handed with the
dancer facing +z in the rest pose (VRM 1.0), so the conversion mirrors x, as UniVRM does for VRM 1.0:
position (x, y, z) -> (-x, y, z), quaternion (x, y, z, w) -> (x, -y, -z, w). The root carries the dance's
translation (the hips' world position less their rest height above the floor) with the identity
rotation, so a receiver that ignores bone positions (EVMC4U's BonePositionSynchronize off, another
avatar's proportions) still moves the avatar about the floor; the hips' rotation is their world one.
"""

from __future__ import annotations

import asyncio
import logging
import struct
from collections.abc import Sequence

import numpy as np

from engine.errors import ConfigError
from engine.wire import Hello

from .subscribe import Frame, Subscription

log = logging.getLogger(__name__)

VMC_PORT = 39539
"""The port VMC receivers (Marionettes: VSeeFace, Warudo, VNyan, EVMC4U) listen on by default."""

VRM_BONES: tuple[str, ...] = (
    "hips", "spine", "chest", "upperChest", "neck", "head", "leftEye", "rightEye", "jaw",
    *(f"{s}{b}" for s in ("left", "right") for b in ("UpperLeg", "LowerLeg", "Foot", "Toes")),
    *(f"{s}{b}" for s in ("left", "right") for b in ("Shoulder", "UpperArm", "LowerArm", "Hand")),
    *(f"{s}{f}{k}" for s in ("left", "right") for f, ks in (("Thumb", ("Metacarpal", "Proximal", "Distal")),
      *((f, ("Proximal", "Intermediate", "Distal")) for f in ("Index", "Middle", "Ring", "Little"))) for k in ks),
)
"""Every VRM 1.0 humanoid bone name (the names a stream's ``hello.bones`` may carry)."""

UPPER_BODY: frozenset[str] = frozenset(
    n for n in VRM_BONES if not any(k in n for k in ("UpperLeg", "LowerLeg", "Foot", "Toes")))
"""``--bones upper``: the hips and everything above them (no legs, feet or toes), for seated avatars."""

BONE_SETS: dict[str, frozenset[str] | None] = {"all": None, "upper": UPPER_BODY}
"""Named bone sets; None: every bone the stream carries."""

# VRM 1.0 renamed the thumb: its metacarpal, proximal, distal are Unity's proximal, intermediate, distal.
_UNITY_NAMES = {f"{s}Thumb{v}": f"{s[:1].upper()}{s[1:]}Thumb{u}" for s in ("left", "right")
                for v, u in (("Metacarpal", "Proximal"), ("Proximal", "Intermediate"), ("Distal", "Distal"))}


# ---------------------------------------------------------------------------------------------- OSC
def _pad(b: bytes) -> bytes:
    return b + b"\0" * (4 - len(b) % 4)


def _osc_string(s: str) -> bytes:
    return _pad(s.encode("utf-8"))  # at least one NUL, padded to 4 bytes


def osc_message(address: str, *args: str | float | int) -> bytes:
    """An OSC 1.0 message: address, type tags, then big-endian int32 / float32 / padded strings."""
    tags = ","
    data = b""
    for a in args:
        if isinstance(a, str):
            tags += "s"
            data += _osc_string(a)
        elif isinstance(a, bool) or isinstance(a, (int, np.integer)):
            tags += "i"
            data += struct.pack(">i", int(a))
        elif isinstance(a, (float, np.floating)):
            tags += "f"
            data += struct.pack(">f", float(a))
        else:
            raise ConfigError(f"cannot send a {type(a).__name__} over OSC")
    return _osc_string(address) + _osc_string(tags) + data


def osc_bundle(messages: Sequence[bytes], timetag: int = 1) -> bytes:
    """An OSC bundle of ``messages`` (timetag 1: immediately)."""
    out = [b"#bundle\0", struct.pack(">Q", timetag)]
    for m in messages:
        out += [struct.pack(">i", len(m)), m]
    return b"".join(out)


# ---------------------------------------------------------------------------------------------- axes and names
def unity_bone_name(vrm_name: str) -> str:
    """VRM 1.0 humanoid bone name -> Unity HumanBodyBones name (leftUpperArm -> LeftUpperArm; the thumb's
    metacarpal, proximal, distal -> LeftThumbProximal, LeftThumbIntermediate, LeftThumbDistal)."""
    return _UNITY_NAMES.get(vrm_name) or vrm_name[:1].upper() + vrm_name[1:]


def parse_bone_set(text: str) -> frozenset[str] | None:
    """``--bones``: ``all`` (None: every bone the stream carries), ``upper``, or a comma list of VRM 1.0
    (leftUpperArm) or Unity (LeftUpperArm) bone names, as VRM names; ConfigError for an unknown name."""
    key = text.strip()
    if key.lower() in BONE_SETS:
        return BONE_SETS[key.lower()]
    # exact names first (a VRM name, then a Unity one: VRM's leftThumbProximal is Unity's LeftThumbIntermediate),
    # then any case
    exact = {unity_bone_name(n): n for n in VRM_BONES} | {n: n for n in VRM_BONES}
    by_lower = {unity_bone_name(n).lower(): n for n in VRM_BONES} | {n.lower(): n for n in VRM_BONES}
    names = [n.strip() for n in key.split(",") if n.strip()]
    unknown = [n for n in names if n not in exact and n.lower() not in by_lower]
    if not names or unknown:
        raise ConfigError(f"--bones: {', '.join(unknown) or repr(text)} is not a set ({', '.join(BONE_SETS)}) "
                          "or a list of VRM humanoid bone names (e.g. hips,spine,head)")
    return frozenset(exact.get(n) or by_lower[n.lower()] for n in names)


def to_unity_position(p: np.ndarray) -> np.ndarray:
    """Right-handed y-up (facing +z) -> Unity's left-handed y-up: mirror x."""
    return np.asarray(p, np.float64) * np.array([-1.0, 1.0, 1.0])


def to_unity_rotation(q: np.ndarray) -> np.ndarray:
    """The same mirror on (x, y, z, w) quaternions: (x, -y, -z, w)."""
    return np.asarray(q, np.float64) * np.array([1.0, -1.0, -1.0, 1.0])


CALIBRATED = 3
"""/VMC/Ext/OK's calibration state (0 uncalibrated, 1 waiting, 2 calibrating, 3 calibrated): a stream needs none."""
NORMAL_MODE = 0
"""/VMC/Ext/OK's calibration mode (0 normal, 1 MR, 2 MR with floor correction)."""


class VmcEncoder:
    """Frames -> one OSC bundle each, for the bones and rest pose a hello announced."""

    def __init__(self, hello: Hello, bones: frozenset[str] | None = None) -> None:
        """``bones``: the VRM names to send (None: every bone of the stream; names it lacks are skipped)."""
        if not hello.bone_names:
            raise ConfigError("the server sends no bone rotations (its skeleton has no rig): nothing to send over VMC")
        self.hello = hello
        self.sent = [b for b, n in enumerate(hello.bone_names) if bones is None or n in bones]
        if not self.sent:
            raise ConfigError(f"none of the bones asked for ({', '.join(sorted(bones or ()))}) is in the stream "
                              f"(it has {', '.join(hello.bone_names)})")
        self.missing = sorted((bones or frozenset()) - set(hello.bone_names))
        self.names = [unity_bone_name(hello.bone_names[b]) for b in self.sent]
        rest = np.asarray(hello.bone_rest, np.float64)
        local = rest.copy()
        for b, p in enumerate(hello.bone_parents):
            if p >= 0:
                local[b] = rest[b] - rest[p]
        self.hips = hello.bone_parents.index(-1)
        self.rest_hips = rest[self.hips].copy()
        self.local = to_unity_position(local[self.sent])
        self.root_joint = hello.parents.index(-1)

    def bundle(self, frame: Frame, time_s: float) -> bytes:
        """The bundle for one frame; ``time_s`` goes out as /VMC/Ext/T."""
        root = np.asarray(frame.positions[self.root_joint], np.float64) - self.rest_hips
        root[1] -= self.hello.floor_y
        rp = to_unity_position(root)
        msgs = [osc_message("/VMC/Ext/OK", 1, CALIBRATED, NORMAL_MODE), osc_message("/VMC/Ext/T", float(time_s)),
                osc_message("/VMC/Ext/Root/Pos", "root", *rp.tolist(), 0.0, 0.0, 0.0, 1.0)]
        rot = to_unity_rotation(np.asarray(frame.rotations)[self.sent])
        for name, p, q in zip(self.names, self.local.tolist(), rot.tolist(), strict=True):
            msgs.append(osc_message("/VMC/Ext/Bone/Pos", name, *p, *q))
        return osc_bundle(msgs)


class _Udp(asyncio.DatagramProtocol):
    def error_received(self, exc: Exception) -> None:  # e.g. nothing listens on the port (ICMP refused)
        log.debug("VMC send: %s", exc)


async def run_bridge(sub: Subscription, host: str, port: int = VMC_PORT, bones: frozenset[str] | None = None) -> int:
    """Send every frame of ``sub`` to host:port until the subscription ends (``bones``: the VRM bone names to
    send, None: all the stream carries); returns the bundles sent."""
    loop = asyncio.get_running_loop()
    try:
        transport, _ = await loop.create_datagram_endpoint(_Udp, remote_addr=(host, port))
    except OSError as exc:
        raise ConfigError(f"cannot send to {host}:{port}: {exc}") from exc
    sent = 0
    encoder: VmcEncoder | None = None
    t0 = loop.time()
    try:
        async for frame in sub:
            if encoder is None or encoder.hello is not frame.hello:
                encoder = VmcEncoder(frame.hello, bones)
                log.info("VMC: %d bones to %s:%d", len(encoder.names), host, port)
                if encoder.missing and bones not in BONE_SETS.values():  # a set is what the stream has of it
                    log.warning("VMC: the stream has no %s: sending the other bones", ", ".join(encoder.missing))
            transport.sendto(encoder.bundle(frame, loop.time() - t0))
            sent += 1
    finally:
        transport.close()
    return sent
