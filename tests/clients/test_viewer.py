"""The browser viewer in headless Chromium (Debian's `chromium`, driven by Playwright with executablePath):
the page loads without console errors, receives frames, shows the generated VRM mannequin by default
(served at /avatar/mannequin.vrm) with every bone holding the stream's rotation and moving between two
screenshots a second apart, switches to the stick figure and back, drives a .vrm avatar the test builds
itself (a GLB with the VRMC_vrm humanoid extension), refuses files that are not usable VRMs while keeping
the current avatar, plays a .vrma written by `choreograph dance -o x.vrma` with
@pixiv/three-vrm-animation (its bones move over time), and shows the room's style from /healthz.

Skips, with the reason, where Chromium, Playwright or the built viewer (stream/web/dist) is missing; CI
installs all three. ``CHOREO_VIEWER_SCREENSHOT=PATH`` also saves the page's screenshot there (docs/viewer.png).
"""

from __future__ import annotations

import asyncio
import base64
import io
import json
import os
import shutil
import struct
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf

from engine.choreography.choreographer import EngineConfig
from engine.motion.bones import BONE_NAMES, BONE_PARENTS
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.config import ServerConfig
from stream.net.server import ChoreoServer
from stream.storage.paths import WEB_DIST

pytestmark = pytest.mark.slow
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--autoplay-policy=no-user-gesture-required"]
VIEWPORT = {"width": 960, "height": 600}


def chromium_path() -> str:
    path = os.environ.get("CHOREO_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not path:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium; CI installs it)")
    try:
        import playwright.async_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; no browser download is needed)")
    if not (WEB_DIST / "index.html").is_file():
        pytest.skip(f"the viewer is not built at {WEB_DIST} (cd web && npm ci && npm run build)")
    return path


@asynccontextmanager
async def browser_page(console: list[str]) -> AsyncIterator[Any]:
    from playwright.async_api import async_playwright

    exe = chromium_path()
    async with async_playwright() as p:
        browser = await p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        try:
            page = await browser.new_page(viewport=VIEWPORT)
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.on("pageerror", lambda e: console.append(f"pageerror: {e}"))
            yield page
        finally:
            await browser.close()


@asynccontextmanager
async def replaying(loaded, song: np.ndarray, tmp_path: Path) -> AsyncIterator[ChoreoServer]:
    """A server replaying ``song`` (from a file, so GET /audio serves it) in a loop at real-time pace."""
    path = tmp_path / "song.wav"
    sf.write(path, song, 24_000, subtype="PCM_16")
    clock = Clock(1.0)
    server = ChoreoServer(loaded, EngineConfig(), ServerConfig(port=0, latency_s=0.0, warm_up=False), clock)
    await server.start()
    task = server.play(ReplaySource(path, clock, loop=True))
    try:
        yield server
    finally:
        await server.stop()
        await asyncio.gather(task, return_exceptions=True)


def errors(console: list[str]) -> list[str]:
    return [c for c in console if c.startswith(("error", "pageerror"))]


def figure_difference(a: bytes, b: bytes) -> float:
    """Fraction of pixels that differ between two PNG screenshots."""
    from PIL import Image

    x = np.asarray(Image.open(io.BytesIO(a)).convert("RGB"), np.int16)
    y = np.asarray(Image.open(io.BytesIO(b)).convert("RGB"), np.int16)
    return float((np.abs(x - y).max(axis=-1) > 24).mean())


async def hide_overlays(page: Any, hidden: bool) -> None:
    await page.evaluate("h => ['hud', 'msg', 'flash'].forEach(i => document.getElementById(i).style.visibility ="
                        " h ? 'hidden' : 'visible')", hidden)


BONE_CHECK = """() => {
    const c = window.__choreo; c.applyLast();
    const r = c.last.rotations; const names = c.hello.boneNames;
    return names.map((n, b) => [r.slice(4 * b, 4 * b + 4), c.boneQuaternion(n)]);
}"""


def assert_bones_follow(before: list[Any], after: list[Any]) -> None:
    """Each normalised bone holds the stream's rotation at both times, and the rotations changed between."""
    for pairs in (before, after):
        for want, got in pairs:
            assert got is not None and np.allclose(want, got, atol=1e-5)
    moved = max(float(np.abs(np.abs(np.dot(a[0], b[0])) - 1)) for a, b in zip(before, after, strict=True))
    assert moved > 1e-4


async def test_the_viewer_shows_the_dance_on_the_mannequin(server_loaded, server_song, tmp_path, timeout):
    from stream.net.web import AVATAR_DIR

    console: list[str] = []
    async with replaying(server_loaded, server_song, tmp_path) as server, browser_page(console) as page:
        await page.goto(server.url("/") + "?fps=30")
        await page.wait_for_function("window.__choreo && window.__choreo.ready && window.__choreo.frames > 20",
                                     timeout=3 * timeout * 1000)
        vrm = await page.evaluate("window.__choreo.vrm")
        size = await page.evaluate("fetch('avatar/mannequin.vrm').then(r => r.arrayBuffer()).then(b => b.byteLength)")
        bones_before = await page.evaluate(BONE_CHECK)
        hello = await page.evaluate("window.__choreo.hello")
        assert hello["boneNames"] == list(BONE_NAMES) and hello["audio"] == "/audio" and hello["fps"] == 30
        assert not await page.locator("#audio").is_disabled()
        status = await page.evaluate("fetch('/audio', {headers: {Range: 'bytes=0-3'}}).then(r => r.status)")
        assert status == 206
        await hide_overlays(page, True)
        first = await page.screenshot()
        t0 = await page.evaluate("window.__choreo.last.t")
        await page.wait_for_timeout(1000)  # the check itself: two screenshots a second apart
        second = await page.screenshot()
        t1 = await page.evaluate("window.__choreo.last.t")
        bones_after = await page.evaluate(BONE_CHECK)
        await hide_overlays(page, False)
        await page.wait_for_function("window.__choreo.beats > 0", timeout=3 * timeout * 1000)
        shot = await page.screenshot()
        frames = await page.evaluate("window.__choreo.frames")
        text = await page.locator("#hud").inner_text()
        await page.evaluate("window.__choreo.refreshStyle()")
        style_cell, style = await page.evaluate("[document.getElementById('style').textContent, window.__choreo.style]")
        setting = server.health()["rooms"]["default"]["style"]
        await page.select_option("#avatar", "figure")  # the stick figure instead
        figure_mode = await page.evaluate("[window.__choreo.mode, window.__choreo.vrm]")
        await page.select_option("#avatar", "mannequin")
        back = await page.evaluate("window.__choreo.vrm")
    assert vrm == {"bones": list(BONE_NAMES), "name": "mannequin", "mode": "mannequin"}  # the default avatar
    assert size == (AVATAR_DIR / "mannequin.vrm").stat().st_size
    assert_bones_follow(bones_before, bones_after)
    assert figure_mode == ["figure", None] and back is not None and back["mode"] == "mannequin"
    assert t1 > t0 and frames > 30
    assert figure_difference(first, second) > 0.001  # the mannequin moved
    assert style["style"] == setting and style_cell.split(" ")[0] == setting  # the room's style in the panel
    assert style_cell == (f"{setting} ({style['family']})" if style["family"] not in (None, setting) else setting)
    assert "style" in text
    assert "music time" in text and "missed frames" in text and "latency" in text and "fps" in text
    assert not errors(console), console
    (tmp_path / "viewer.png").write_bytes(shot)
    if os.environ.get("CHOREO_VIEWER_SCREENSHOT"):
        Path(os.environ["CHOREO_VIEWER_SCREENSHOT"]).write_bytes(shot)


# ---------------------------------------------------------------------------------------------- a tiny VRM
def tiny_vrm(rest_heads: np.ndarray) -> bytes:
    """A GLB in the T-pose of the stream's rest pose: one node per VRM bone (a box mesh under each) and the
    VRMC_vrm 1.0 extension's meta and humanoid."""
    s = 0.05
    corners = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)], np.float32)
    tris = np.array([0, 1, 3, 0, 3, 2, 4, 6, 7, 4, 7, 5, 0, 4, 5, 0, 5, 1, 2, 3, 7, 2, 7, 6, 0, 2, 6, 0, 6, 4,
                     1, 5, 7, 1, 7, 3], np.uint16)
    binary = corners.tobytes() + tris.tobytes()
    binary += b"\0" * (-len(binary) % 4)
    nodes: list[dict[str, Any]] = []
    n_b = len(BONE_NAMES)
    for b, (name, parent) in enumerate(zip(BONE_NAMES, BONE_PARENTS, strict=True)):
        local = rest_heads[b] - (rest_heads[parent] if parent >= 0 else 0.0)
        kids = [c for c, p in enumerate(BONE_PARENTS) if p == b] + [n_b + b]
        nodes.append({"name": name, "translation": [float(v) for v in local], "children": kids})
    nodes += [{"name": f"{n}_box", "mesh": 0} for n in BONE_NAMES]
    doc = {
        "asset": {"version": "2.0", "generator": "choreograph test"},
        "extensionsUsed": ["VRMC_vrm"],
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": nodes,
        "buffers": [{"byteLength": len(binary)}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": corners.nbytes, "target": 34962},
                        {"buffer": 0, "byteOffset": corners.nbytes, "byteLength": tris.nbytes, "target": 34963}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 8, "type": "VEC3",
                       "min": [-s, -s, -s], "max": [s, s, s]},
                      {"bufferView": 1, "componentType": 5123, "count": int(tris.size), "type": "SCALAR"}],
        "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [0.3, 0.8, 0.4, 1.0]}}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0}]}],
        "extensions": {"VRMC_vrm": {
            "specVersion": "1.0",
            "meta": {"name": "choreograph test avatar", "version": "1", "authors": ["ChoreoGraph tests"],
                     "licenseUrl": "https://vrm.dev/licenses/1.0/", "avatarPermission": "everyone",
                     "commercialUsage": "personalNonProfit", "allowExcessivelyViolentUsage": False,
                     "allowExcessivelySexualUsage": False, "allowPoliticalOrReligiousUsage": False,
                     "allowAntisocialOrHateUsage": False, "creditNotation": "required", "allowRedistribution": False,
                     "modification": "prohibited"},
            "humanoid": {"humanBones": {n: {"node": b} for b, n in enumerate(BONE_NAMES)}},
        }},
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(binary), b"BIN\0") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def test_tiny_vrm_is_a_valid_glb(server_loaded):
    from stream.net.server import library_rig

    data = tiny_vrm(library_rig(server_loaded).rest_heads)
    magic, version, length = struct.unpack("<4sII", data[:12])
    assert (magic, version, length) == (b"glTF", 2, len(data))
    n = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20:20 + n])
    assert set(doc["extensions"]["VRMC_vrm"]["humanoid"]["humanBones"]) == set(BONE_NAMES)


async def test_a_dropped_vrm_avatar_is_driven_by_the_rotations(server_loaded, server_song, tmp_path, timeout):
    from stream.net.server import library_rig

    vrm = tiny_vrm(library_rig(server_loaded).rest_heads)
    (tmp_path / "tiny.vrm").write_bytes(vrm)
    console: list[str] = []
    async with replaying(server_loaded, server_song, tmp_path) as server, browser_page(console) as page:
        await page.goto(server.url("/") + "?fps=30&avatar=figure")
        await page.wait_for_function("window.__choreo && window.__choreo.ready && window.__choreo.frames > 5",
                                     timeout=3 * timeout * 1000)
        start = await page.evaluate("[window.__choreo.mode, window.__choreo.mannequin]")
        await drop(page, vrm, "tiny.vrm")
        await page.wait_for_function("window.__choreo.mode === 'custom'", timeout=3 * timeout * 1000)
        bones = await page.evaluate("window.__choreo.vrm.bones")
        await hide_overlays(page, True)
        before = await page.evaluate(BONE_CHECK)
        first = await page.screenshot()
        await page.wait_for_timeout(1000)
        after = await page.evaluate(BONE_CHECK)
        second = await page.screenshot()
        await hide_overlays(page, False)
        await page.select_option("#avatar", "figure")
        await page.set_input_files("#vrmfile", str(tmp_path / "tiny.vrm"))  # the file picker works too
        await page.wait_for_function("window.__choreo.mode === 'custom' && window.__choreo.errors.length === 0")
        refused = await page.evaluate("window.__choreo.refused")
    assert start == ["figure", False]  # ?avatar=figure: the stick figure, no mannequin fetched
    assert bones == list(BONE_NAMES) and refused == []
    assert_bones_follow(before, after)
    assert figure_difference(first, second) > 0.001  # the avatar moved on screen
    assert not errors(console), console


async def drop(page: Any, data: bytes, name: str) -> None:
    """Drop a file on the page as a user would (a DragEvent with the file in its DataTransfer)."""
    await page.evaluate("""async ([b64, name]) => {
        const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
        const dt = new DataTransfer();
        dt.items.add(new File([bytes], name, {type: 'application/octet-stream'}));
        window.dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true, cancelable: true}));
    }""", [base64.b64encode(data).decode(), name])


def _glb(doc: dict[str, Any]) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


async def test_files_that_are_not_usable_vrms_are_refused_and_the_avatar_stays(server_loaded, server_song, tmp_path,
                                                                               timeout):
    rng = np.random.default_rng(0)
    plain_gltf = _glb({"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"name": "a"}]})
    vrm0_no_humanoid = _glb({"asset": {"version": "2.0"}, "extensionsUsed": ["VRM"], "scene": 0,
                             "scenes": [{"nodes": [0]}], "nodes": [{"name": "a"}],
                             "extensions": {"VRM": {"specVersion": "0.0", "meta": {"title": "x"},
                                                    "humanoid": {"humanBones": []}}}})
    bad = {"noise.vrm": rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(), "notes.vrm": b"hello, not a model\n",
           "plain.glb": plain_gltf, "old.vrm": vrm0_no_humanoid}
    console: list[str] = []
    async with replaying(server_loaded, server_song, tmp_path) as server, browser_page(console) as page:
        await page.goto(server.url("/") + "?fps=30")
        await page.wait_for_function("window.__choreo && window.__choreo.ready && window.__choreo.frames > 5",
                                     timeout=3 * timeout * 1000)
        said = []
        for i, (name, data) in enumerate(bad.items()):
            await drop(page, data, name)
            await page.wait_for_function(f"window.__choreo.refused.length > {i}", timeout=3 * timeout * 1000)
            said.append(await page.evaluate("window.__choreo.message"))
        after = await page.evaluate("window.__choreo.vrm")
        refused = await page.evaluate("window.__choreo.refused")
        frames = await page.evaluate("window.__choreo.frames")
        await page.wait_for_function(f"window.__choreo.frames > {frames}")  # still streaming
        moved = await page.evaluate(BONE_CHECK)
    assert after == {"bones": list(BONE_NAMES), "name": "mannequin", "mode": "mannequin"}  # kept
    assert [r.split(":")[0] for r in refused] == list(bad)
    for name, text in zip(bad, said, strict=True):
        assert text.startswith(f"cannot use {name}: ") and text.endswith("keeping the mannequin"), text
    assert "not a VRM" in refused[0] and "not a VRM" in refused[1] and "not a VRM" in refused[2]
    assert "humanoid" in refused[3], refused[3]
    assert all(got is not None and np.allclose(want, got, atol=1e-5) for want, got in moved)
    assert not errors(console), console


async def test_a_vrma_from_choreograph_dance_plays_on_the_avatar(server_loaded, server_song, tmp_path, timeout):
    """`choreograph dance -o x.vrma` (its own two steps on the loaded library) played with
    @pixiv/three-vrm-animation on the mannequin: the bones move over time, and 'stop .vrma' follows the
    stream again."""
    from engine.choreography.choreographer import EngineConfig as Cfg
    from stream.cli.dance import choreograph_audio, write_dance

    vrma = tmp_path / "x.vrma"
    # mode dance: every second is danced (under auto the listener may idle the first seconds, where the bones
    # turn only as much as breathing does, and whether the two samples below fall there depends on the machine)
    write_dance(choreograph_audio(server_loaded, server_song[: 6 * 24_000], Cfg(mode="dance"), "song",
                                  progress=False), server_loaded, vrma)
    console: list[str] = []
    async with replaying(server_loaded, server_song, tmp_path) as server, browser_page(console) as page:
        await page.goto(server.url("/") + "?fps=30")
        await page.wait_for_function("window.__choreo && window.__choreo.ready && window.__choreo.frames > 5",
                                     timeout=3 * timeout * 1000)
        await page.set_input_files("#vrmfile", str(vrma))
        await page.wait_for_function("window.__choreo.animation !== null", timeout=3 * timeout * 1000)
        anim = await page.evaluate("window.__choreo.animation")
        pose = """() => { const c = window.__choreo;
            return [c.animation.time, c.hello.boneNames.map(n => c.boneQuaternion(n)), c.hipsPosition()]; }"""
        await hide_overlays(page, True)
        t0, q0, hips0 = await page.evaluate(pose)
        first = await page.screenshot()
        later = []  # the pose at four later times, at least 0.5 s apart in the animation: how far the bones turn
        for k in range(1, 5):  # does not hang on where two samples happen to fall (a second's freeze)
            await page.wait_for_function(  # or it looped round (the .vrma repeats)
                f"(t => t > {t0} + {0.5 * k} || t < {t0})(window.__choreo.animation.time)", timeout=3 * timeout * 1000)
            later.append(await page.evaluate(pose))
        t1, q1, hips1 = later[0]
        second = await page.screenshot()
        await hide_overlays(page, False)
        stream_rot = await page.evaluate("window.__choreo.last.rotations")
        applied_while_playing = await page.evaluate(
            "(() => { window.__choreo.applyLast(); return window.__choreo.boneQuaternion('leftUpperArm'); })()")
        await page.click("#animation")
        await page.wait_for_function("window.__choreo.animation === null")
        followed = await page.evaluate(BONE_CHECK)
    assert anim["name"] == "x.vrma" and abs(anim["duration"] - (6 - 1 / 20)) < 0.06, anim
    (tmp_path / "vrma.png").write_bytes(second)
    assert t1 != t0 and figure_difference(first, second) > 0.001  # it moves on screen
    moved = max(1 - abs(float(np.dot(a, b))) for _, q, _ in later for a, b in zip(q0, q, strict=True))
    assert moved > 1e-3, moved  # the bones turn as the animation plays
    assert applied_while_playing is not None and not np.allclose(
        applied_while_playing, stream_rot[24:28], atol=1e-4)  # the stream does not drive it meanwhile
    assert np.all(np.isfinite(hips0)) and np.all(np.isfinite(hips1))
    assert all(got is not None and np.allclose(want, got, atol=1e-5) for want, got in followed)
    assert not errors(console), console


async def test_a_bad_room_name_is_said_and_not_replaced_by_the_default_room(server_loaded, server_song, tmp_path,
                                                                            timeout):
    console: list[str] = []
    async with replaying(server_loaded, server_song, tmp_path) as server, browser_page(console) as page:
        await page.goto(server.url("/") + "?fps=30&room=stage%202")
        await page.wait_for_function("window.__choreo && window.__choreo.errors.length > 0",
                                     timeout=3 * timeout * 1000)
        message = await page.evaluate("window.__choreo.message")
        connections = await page.evaluate("window.__choreo.connections")
    assert message.startswith('bad room name "stage 2"') and connections == 0
    assert not errors(console), console
