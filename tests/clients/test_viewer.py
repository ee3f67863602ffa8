"""The browser viewer in headless Chromium (Debian's `chromium`, driven by Playwright with executablePath):
the page loads without console errors, receives frames, the figure moves between two screenshots a second
apart, and a .vrm avatar the test builds itself (a GLB with the VRMC_vrm humanoid extension) is driven by
the stream's rotations.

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
from engine.motion.retarget import BONE_NAMES, BONE_PARENTS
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


async def test_the_viewer_shows_the_dance(server_loaded, server_song, tmp_path, timeout):
    console: list[str] = []
    async with replaying(server_loaded, server_song, tmp_path) as server, browser_page(console) as page:
        await page.goto(server.url("/") + "?fps=30")
        await page.wait_for_function("window.__choreo && window.__choreo.frames > 20", timeout=3 * timeout * 1000)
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
        await hide_overlays(page, False)
        await page.wait_for_function("window.__choreo.beats > 0", timeout=3 * timeout * 1000)
        shot = await page.screenshot()
        frames = await page.evaluate("window.__choreo.frames")
        text = await page.locator("#hud").inner_text()
    assert t1 > t0 and frames > 30
    assert figure_difference(first, second) > 0.001  # the figure moved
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
        await page.goto(server.url("/") + "?fps=30")
        await page.wait_for_function("window.__choreo && window.__choreo.frames > 5", timeout=3 * timeout * 1000)
        await page.evaluate("""async b64 => {
            const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
            const dt = new DataTransfer();
            dt.items.add(new File([bytes], 'tiny.vrm', {type: 'application/octet-stream'}));
            window.dispatchEvent(new DragEvent('drop', {dataTransfer: dt, bubbles: true, cancelable: true}));
        }""", base64.b64encode(vrm).decode())
        await page.wait_for_function("window.__choreo.vrm !== null", timeout=3 * timeout * 1000)
        bones = await page.evaluate("window.__choreo.vrm.bones")
        check = """() => {
            const c = window.__choreo; c.applyLast();
            const r = c.last.rotations; const names = c.hello.boneNames;
            return names.map((n, b) => [r.slice(4 * b, 4 * b + 4), c.boneQuaternion(n)]);
        }"""
        await hide_overlays(page, True)
        before = await page.evaluate(check)
        first = await page.screenshot()
        await page.wait_for_timeout(1000)
        after = await page.evaluate(check)
        second = await page.screenshot()
        await page.set_input_files("#vrmfile", str(tmp_path / "tiny.vrm"))  # the file picker works too
        await page.wait_for_function("window.__choreo.vrm !== null && window.__choreo.errors.length === 0")
    assert bones == list(BONE_NAMES)
    for pairs in (before, after):
        for want, got in pairs:
            assert np.allclose(want, got, atol=1e-5)  # each normalised bone holds the stream's rotation
    moved = max(float(np.abs(np.abs(np.dot(a[0], b[0])) - 1)) for a, b in zip(before, after, strict=True))
    assert moved > 1e-4
    assert figure_difference(first, second) > 0.001  # the avatar moved on screen
    assert not errors(console), console
