"""The wire codec: every message round-trips, arrays are raw little-endian float32, bad input is refused."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from engine.wire import (
    PROTOCOL_VERSION,
    AudioBlock,
    AudioEnd,
    AudioFormat,
    Hello,
    Pose,
    Status,
    WireError,
    from_wire,
    pack_array,
    to_wire,
)


def _hello() -> Hello:
    off = np.arange(12, dtype=np.float32).reshape(4, 3) / 10
    return Hello(fps=30, joint_names=("a", "b", "c", "d"), parents=(-1, 0, 1, 1), rest_offsets=off, latency_s=0.0,
                 state="waiting", skeleton="test", source="replay", stream=2)


def test_every_message_round_trips():
    pos = np.random.default_rng(0).standard_normal((21, 3)).astype(np.float32)
    msgs = [
        Pose(seq=7, t=1.25, sent=1.7e9, positions=pos, frame=25, stream=3, beat=True),
        Status(state="ended", t=12.0, sent=5.0, stream=3, epoch_t0=4.5, duration_s=12.0, detail="end of file"),
        AudioFormat(sample_rate=48_000, channels=2, dtype="s16le", name="x", duration_s=3.5),
        AudioBlock(b"\x00\x01" * 8, seq=4),
        AudioEnd("done"),
    ]
    for m in msgs:
        back = from_wire(m.to_wire())
        assert type(back) is type(m)
        for k, v in vars(m).items():
            w = getattr(back, k)
            assert np.array_equal(w, v) if isinstance(v, np.ndarray) else w == v, k
    h = from_wire(to_wire(_hello()))
    assert isinstance(h, Hello)
    assert h.joint_names == ("a", "b", "c", "d") and h.parents == (-1, 0, 1, 1) and h.fps == 30
    assert np.array_equal(h.rest_offsets, _hello().rest_offsets)
    assert (h.units, h.up, h.handedness, h.version) == ("metres", "y", "right", PROTOCOL_VERSION)


def test_pose_positions_are_raw_little_endian_float32_with_shape():
    pos = np.arange(63, dtype=np.float64).reshape(21, 3)
    d = msgpack.unpackb(Pose(seq=0, t=0.0, sent=0.0, positions=pos).to_wire())
    assert d["type"] == "pose" and d["v"] == PROTOCOL_VERSION
    assert d["positions"]["shape"] == [21, 3]
    assert d["positions"]["data"] == pos.astype("<f4").tobytes()
    assert {"seq", "t", "sent", "frame", "stream", "beat"} <= set(d)


def test_from_wire_class_method_checks_the_type():
    data = Status(state="started").to_wire()
    assert Status.from_wire(data).state == "started"
    with pytest.raises(WireError, match="expected a pose"):
        Pose.from_wire(data)


@pytest.mark.parametrize("data, match", [
    (b"\xc1", "not a msgpack"),
    (msgpack.packb([1, 2]), "map with a 'type'"),
    (msgpack.packb({"type": "nope", "v": 1}), "unknown message type"),
    (msgpack.packb({"type": "status", "v": 99, "state": "ended"}), "protocol version 99"),
    (msgpack.packb({"type": "pose", "v": PROTOCOL_VERSION, "seq": 1}), "without 't'"),
    (msgpack.packb({"type": "status", "v": PROTOCOL_VERSION, "state": "dancing"}), "unknown status state"),
    (msgpack.packb({"type": "pose", "v": PROTOCOL_VERSION, "seq": 0, "t": 0.0, "sent": 0.0,
                    "positions": {"shape": [2, 3], "data": b"\x00" * 4}}), "bad array"),
])
def test_bad_messages_are_refused(data, match):
    with pytest.raises(WireError, match=match):
        from_wire(data)


def test_text_frames_are_refused():
    with pytest.raises(WireError, match="binary"):
        from_wire('{"type": "pose"}')


def test_audio_format_decodes_interleaved_pcm():
    fmt = AudioFormat(sample_rate=8_000, channels=2, dtype="s16le")
    pcm = np.array([[0, 16384], [-32768, 32767]], "<i2")
    a = fmt.decode(pcm.tobytes())
    assert a.dtype == np.float32 and a.shape == (2, 2)
    assert np.allclose(a, [[0.0, 0.5], [-1.0, 32767 / 32768]])
    f32 = AudioFormat(sample_rate=24_000, channels=1)
    assert np.array_equal(f32.decode(np.array([0.25, -0.5], "<f4").tobytes())[:, 0], [0.25, -0.5])
    with pytest.raises(WireError, match="whole"):
        fmt.decode(b"\x00" * 6)
    with pytest.raises(WireError, match="sample format"):
        AudioFormat(sample_rate=8_000, dtype="u8")
    with pytest.raises(WireError, match="sample rate"):
        AudioFormat(sample_rate=0)


def test_pack_array_is_contiguous_float32():
    a = np.arange(6, dtype=np.float64).reshape(2, 3).T  # not C-contiguous
    d = pack_array(a)
    assert d["shape"] == [3, 2]
    assert np.array_equal(np.frombuffer(d["data"], "<f4").reshape(3, 2), a)
