"""What the server adds for avatars: bones and rest pose in hello, rotations and music beats in pose frames,
the viewer's static files at GET / (no path traversal; a page saying how to build it when it is not built),
and the replayed file at GET /audio (with byte ranges)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from engine.choreography.choreographer import EngineConfig
from engine.motion.bones import BONE_NAMES, BONE_PARENTS, forward_kinematics, nlerp, solve_rotations
from engine.wire import PROTOCOL_VERSION, Hello, Pose, from_wire
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer
from stream.net.web import AUDIO_CHUNK, StaticFiles, audio_response, safe_relative

RATE = 20.0


async def _get(port: int, path: str, headers: str = "") -> tuple[int, dict[str, str], bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: localhost\r\n{headers}\r\n".encode())
    await writer.drain()
    raw = await reader.read()
    writer.close()
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    hdrs = {k.lower(): v for k, v in (line.split(": ", 1) for line in lines[1:])}
    return int(lines[0].split()[1]), hdrs, body


@pytest.mark.slow
async def test_hello_has_the_bones_and_frames_have_rotations_and_music_beats(server_loaded, server_song, tmp_path,
                                                                              timeout):
    from websockets.asyncio.client import connect

    song = tmp_path / "song.wav"
    sf.write(song, server_song[: 6 * 24_000], 24_000, subtype="PCM_16")
    clock = Clock(RATE)
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, warm_up=False, queue_frames=4096), clock)
    await server.start()
    msgs: dict[int, list] = {20: [], 60: []}

    async def sub(fps: int) -> None:
        async with connect(server.url(f"/poses?fps={fps}"), compression=None) as ws:
            async for data in ws:
                m = from_wire(data)
                msgs[fps].append(m)
                if getattr(m, "state", "") == "ended":
                    return

    try:
        tasks = [asyncio.create_task(sub(f)) for f in msgs]
        await asyncio.wait_for(server.wait_subscribers(2), timeout)
        server.play(ReplaySource(song, clock))
        await asyncio.wait_for(asyncio.gather(*tasks), 3 * timeout)
        health = server.health()
        async with connect(server.url("/poses?fps=20"), compression=None) as ws:  # after the replay began
            late = from_wire(await ws.recv())
        code, headers, body = await _get(server.port, "/audio")
        code_r, headers_r, part = await _get(server.port, "/audio", "Range: bytes=4-11\r\n")
        code_bad, _, _ = await _get(server.port, "/audio", "Range: bytes=99999999-\r\n")
    finally:
        await server.stop()
    hello = msgs[20][0]
    assert isinstance(hello, Hello) and hello.version == PROTOCOL_VERSION
    assert hello.bone_names == BONE_NAMES and hello.bone_parents == BONE_PARENTS
    assert hello.bone_rest.shape == (len(BONE_NAMES), 3) and hello.audio == ""  # no file replayed yet
    assert isinstance(late, Hello) and late.audio == "/audio"
    assert health["audio"] == {"path": "/audio", "name": "song.wav", "speed": RATE, "loop": False}
    assert health["rooms"]["default"]["audio"] == health["audio"]  # each room says its own file (the viewer's sync)
    # the canonical rig: its feet stand on y = 0, where the stream's feet are
    assert np.allclose(hello.bone_rest, server.rig.rest_heads, atol=1e-6) and hello.floor_y == server.rig.floor_y == 0.0
    p20 = [m for m in msgs[20] if isinstance(m, Pose)]
    p60 = [m for m in msgs[60] if isinstance(m, Pose)]
    assert len(p20) == 120 and len(p60) == 360
    world = np.stack([p.positions for p in p20]).astype(np.float64)
    rot = np.stack([p.rotations for p in p20])
    assert rot.shape == (120, len(BONE_NAMES), 4) and np.abs(np.linalg.norm(rot, axis=-1) - 1).max() < 1e-5
    assert (np.sum(rot[1:] * rot[:-1], axis=-1) >= 0).all()  # hemisphere-continuous, across nodes too
    # the positions are the rotations' pose on the rig (forward kinematics), and solving them again gives the
    # same rotations (up to float32 rounding, which a nearly straight limb's hinge amplifies)
    fk, _ = forward_kinematics(server.rig, rot, world[:, server.skeleton.index("pelvis")])
    assert np.abs(fk - world).max() < 1e-4
    again = solve_rotations(server.rig, world)
    assert np.abs(np.sum(again * rot, axis=-1)).min() > 1 - 1e-4
    r60 = np.stack([p.rotations for p in p60])
    assert np.allclose(r60[::3], rot, atol=1e-6)
    assert np.allclose(r60[1], nlerp(rot[0], rot[1], 1 / 3), atol=1e-6)  # 60 fps: interpolated
    beats20 = [p.t for p in p20 if p.music_beat]
    beats60 = [p.t for p in p60 if p.music_beat]
    assert 6 <= len(beats20) <= 24 and abs(len(beats60) - len(beats20)) <= 2  # a song of 80-240 bpm, 6 s
    assert code == 200 and body == song.read_bytes() and headers["accept-ranges"] == "bytes"
    assert headers["content-type"] == "audio/wav"
    assert code_r == 206 and part == song.read_bytes()[4:12] and headers_r["content-range"].startswith("bytes 4-11/")
    assert code_bad == 416


@pytest.mark.slow
async def test_the_viewer_is_served_at_the_root_without_leaving_its_folder(server_loaded, tmp_path, timeout):
    web = tmp_path / "dist"
    (web / "assets").mkdir(parents=True)
    (web / "index.html").write_text("<!doctype html><title>viewer</title>")
    (web / "assets" / "app.js").write_text("console.log(1)")
    (tmp_path / "secret.txt").write_text("secret")
    server = ChoreoServer(server_loaded, EngineConfig(), ServerConfig(port=0, warm_up=False, web_root=web), Clock())
    await server.start()
    try:
        root = await _get(server.port, "/")
        js = await _get(server.port, "/assets/app.js")
        bad = [await _get(server.port, p) for p in ("/../secret.txt", "/%2e%2e/secret.txt", "/assets/../../secret.txt",
                                                    "/..%2fsecret.txt", "/.hidden", "/assets/%5c..%5csecret.txt")]
        audio = await _get(server.port, "/audio")
    finally:
        await server.stop()
    assert root[0] == 200 and b"viewer" in root[2] and root[1]["content-type"].startswith("text/html")
    assert js[0] == 200 and js[1]["content-type"].startswith("text/javascript")
    assert all(code == 404 and b"secret" not in body for code, _, body in bad)
    assert audio[0] == 404  # not replaying a file


def test_static_files_refuse_traversal_and_say_how_to_build(tmp_path: Path):
    assert safe_relative("/") is not None and str(safe_relative("/")) == "index.html"
    for p in ("/../x", "/a/../../x", "/%2e%2e/x", "/a/%2e%2e/%2e%2e/x", "/.git/config", "/a\\b", "/c:/x", "/a%00b"):
        assert safe_relative(p) is None, p
    missing = StaticFiles(tmp_path / "nothing")
    page = missing.response("/")
    assert page is not None and page.status_code == 200 and b"npm run build" in page.body
    assert missing.response("/assets/x.js") is None
    outside = tmp_path / "out.txt"
    outside.write_text("x")
    root = tmp_path / "root"
    root.mkdir()
    (root / "index.html").write_text("i")
    (root / "link.txt").symlink_to(outside)
    files = StaticFiles(root)
    assert files.response("/link.txt") is None  # a link out of the folder is not followed
    ok = files.response("/index.html")
    assert ok is not None and ok.body == b"i"


def test_the_audio_file_is_served_by_ranges_reading_only_what_is_sent(tmp_path: Path):
    path = tmp_path / "song.wav"
    data = np.random.default_rng(0).integers(0, 256, AUDIO_CHUNK + 1000, dtype=np.uint8).tobytes()
    path.write_bytes(data)
    whole = audio_response(path, None)
    assert whole.status_code == 200 and whole.body == data
    part = audio_response(path, "bytes=4-11")
    assert part.status_code == 206 and part.body == data[4:12]
    assert part.headers["Content-Range"] == f"bytes 4-11/{len(data)}"
    open_ended = audio_response(path, "bytes=10-")  # what a media element asks for: answered a chunk at a time
    assert open_ended.status_code == 206 and open_ended.body == data[10: 10 + AUDIO_CHUNK]
    assert open_ended.headers["Content-Range"] == f"bytes 10-{10 + AUDIO_CHUNK - 1}/{len(data)}"
    tail = audio_response(path, "bytes=-100")
    assert tail.status_code == 206 and tail.body == data[-100:]
    assert audio_response(path, f"bytes={len(data)}-").status_code == 416
    assert audio_response(tmp_path / "gone.wav", None).status_code == 404
