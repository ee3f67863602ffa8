"""Shared fixtures: where the real data lives, one timeout unit, and a small library built once.

The real data is the read-only ``shared/`` folder beside the repository (``../shared/data``).
Tests that need it skip, with the reason, when it is absent; nothing here writes into it.

Timeouts: use ``TIMEOUT`` (or the ``timeout`` fixture) and multiples of it, never bare numbers,
so a slow machine can scale every timeout at once with ``CHOREO_TEST_TIMEOUT_SCALE=3``.
Tests never assert on how long something took.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
DWM_ROOT = DATA / "dance-with-melody"
MUSIC_DIR = DATA / "music"
BVH_DIR = DATA / "bvh"

# one waltz, one rumba, one cha-cha (about 3.7 minutes of dance, 203 clips)
SMALL_LIBRARY_PERFORMANCES = ("DANCE_W_1", "DANCE_R_2", "DANCE_C_2")

TIMEOUT_BASE_S = 10.0
TIMEOUT = float(os.environ.get("CHOREO_TEST_TIMEOUT_SCALE", "1")) * TIMEOUT_BASE_S
"""One timeout unit in seconds (10 s times CHOREO_TEST_TIMEOUT_SCALE)."""


def cut_song(src: Path, start_s: float, seconds: float, out: Path) -> Path:
    """``seconds`` of a song from ``start_s`` in, as the file comes (its rate and channels), written as WAV."""
    import soundfile as sf

    info = sf.info(str(src))
    data, rate = sf.read(str(src), start=int(start_s * info.samplerate), frames=int(seconds * info.samplerate),
                         dtype="float32", always_2d=True)
    sf.write(str(out), data, rate)
    return out


def require_path(path: Path, what: str) -> Path:
    """``path`` if it exists, else skip the calling test with a reason that says what is missing."""
    if not path.exists():
        pytest.skip(f"{what} not found at {path} (the shared data folder belongs beside the repository, "
                    f"as ../shared)")
    return path


@pytest.fixture(scope="session")
def timeout() -> float:
    """One timeout unit in seconds; use multiples of it."""
    return TIMEOUT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (skips when absent)."""
    return require_path(DATA, "shared data")


@pytest.fixture(scope="session")
def dwm_root() -> Path:
    """The Dance with Melody folder (40 performance folders, read-only)."""
    return require_path(DWM_ROOT, "Dance with Melody data")


@pytest.fixture(scope="session")
def dwm_dir(dwm_root: Path) -> Callable[[str], Path]:
    """``dwm_dir("DANCE_W_1")``: one performance folder (skips when absent)."""

    def get(name: str) -> Path:
        return require_path(dwm_root / name, f"Dance with Melody performance {name}")

    return get


@pytest.fixture(scope="session")
def music_dir() -> Path:
    """Music without dance (two CC-licensed Kevin MacLeod tracks)."""
    return require_path(MUSIC_DIR, "shared music")


@pytest.fixture(scope="session")
def bvh_dir() -> Path:
    """Two CMU motion-capture BVH files (subject 131)."""
    return require_path(BVH_DIR, "shared BVH files")


@pytest.fixture(scope="session")
def small_library_performances(dwm_dir: Callable[[str], Path]) -> list:
    """The three imported Performances of the small library (with their audio). Do not modify."""
    from stream.storage.importers.dwm import read_performance

    return [read_performance(dwm_dir(n)) for n in SMALL_LIBRARY_PERFORMANCES]


@pytest.fixture(scope="session")
def _small_library_built(small_library_performances: list, tmp_path_factory: pytest.TempPathFactory):
    from engine.choreography.library import build_library
    from stream.storage.libfile import save_library

    lib = build_library(small_library_performances)
    path = save_library(lib, tmp_path_factory.mktemp("small_library") / "small_library.npz")
    return lib, path


@pytest.fixture(scope="session")
def small_library(_small_library_built):
    """The Library built in memory from DANCE_W_1, DANCE_R_2 and DANCE_C_2, once per session.

    Shared by every test that asks for it: read it, never modify it.
    """
    return _small_library_built[0]


@pytest.fixture(scope="session")
def small_library_path(_small_library_built) -> Path:
    """The same library saved once per session as an .npz library file in a temp folder."""
    return _small_library_built[1]


# ----------------------------------------------------------------- engine fixtures (library + models)
# A tiny library cut from the embedded default library (one cha-cha, one rumba, one waltz, every other
# clip: about 100 clips), models with seeded random weights for tests of shapes and mechanics, and the
# trained models (the embedded ones, or quick-trained once per session) for tests that need trained
# behaviour. Everything is built once per session and shared: read it, never modify it.
TINY_LIBRARY_PERFORMANCES = ("DANCE_C_2", "DANCE_R_2", "DANCE_W_1")
TINY_LIBRARY_CLIP_STRIDE = 2


def sub_library(lib, names: Sequence[str], clip_stride: int = 1):
    """A Library holding only the named performances (in that order) and every ``clip_stride``-th of their clips."""
    import dataclasses

    import numpy as np

    perf = [lib.names.index(n) for n in names]
    remap = np.full(len(lib.names), -1, np.int64)
    remap[perf] = np.arange(len(perf))
    sel = np.flatnonzero(np.isin(lib.clip_perf, perf))[::clip_stride]

    def pick(xs: list) -> list:
        return [xs[p] for p in perf]

    spans = lib.idle_spans[remap[lib.idle_spans[:, 0]] >= 0] if lib.idle_spans.size else lib.idle_spans
    idle_spans = np.concatenate([remap[spans[:, :1]], spans[:, 1:]], axis=1) if spans.size else spans

    return dataclasses.replace(
        lib, names=pick(lib.names), genres=pick(lib.genres), sources=pick(lib.sources), credits=pick(lib.credits),
        joints=pick(lib.joints), root=pick(lib.root), mel=pick(lib.mel), onset=pick(lib.onset), tempo=pick(lib.tempo),
        music_beats=pick(lib.music_beats), motion_beats=pick(lib.motion_beats),
        clip_perf=remap[lib.clip_perf[sel]], clip_start=lib.clip_start[sel].copy(),
        clip_mid_beats=lib.clip_mid_beats[sel].copy(), idle_spans=idle_spans)


def random_bundle(lib, seed: int = 0):
    """A ModelBundle with the quick (tiny) sizes and seeded random weights, normalised on ``lib``."""
    import torch

    from engine.models.bundle import ModelBundle
    from engine.training.data import compute_norm
    from engine.training.loops import TrainConfig

    q = TrainConfig.quick(seed)
    norm = compute_norm(lib, list(range(len(lib.names)))).to_tensors()
    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        return ModelBundle.build(q.style, q.tempo, lib.skeleton, lib.rates, norm)
    finally:
        torch.random.set_rng_state(state)


def music_of(bundle):
    """The numpy inference models (engine.models.numpy_infer.MusicModels) of a torch ModelBundle."""
    from engine.models.numpy_infer import MusicModels
    from engine.models.style_heads import style_digest

    cks = bundle.to_checkpoints({})
    return MusicModels.from_checkpoints(cks["style"], cks["tempo"], "test", style_digest(bundle.music_style))


@pytest.fixture(scope="session")
def default_library():
    """The embedded default library (skips when the asset is missing)."""
    from stream.storage.libfile import DEFAULT_LIBRARY, load_library

    return load_library(require_path(DEFAULT_LIBRARY, "the embedded default library"))


@pytest.fixture(scope="session")
def tiny_library(default_library):
    """About 100 clips of three performances of the default library, in memory."""
    return sub_library(default_library, TINY_LIBRARY_PERFORMANCES, TINY_LIBRARY_CLIP_STRIDE)


@pytest.fixture(scope="session")
def tiny_library_path(tiny_library, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny library saved once as a library file."""
    from stream.storage.libfile import save_library

    return save_library(tiny_library, tmp_path_factory.mktemp("tiny_library") / "tiny_library.npz")


@pytest.fixture(scope="session")
def random_models(tiny_library):
    """Quick-sized models with seeded random weights (fast; for shapes and mechanics, not behaviour).

    Sets torch to one thread, as ``stream.storage.loader.load_all`` does for inference: one window per hop
    is latency-bound, and two threads on a busy 2-core machine make each step ~40x slower."""
    import torch

    torch.set_num_threads(1)
    return random_bundle(tiny_library)


@pytest.fixture(scope="session")
def random_models_dir(random_models, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``random_models`` saved as style.pt and tempo.pt in a temp folder (for --models)."""
    from stream.storage.model_io import save_models

    d = tmp_path_factory.mktemp("random_models")
    save_models(random_models, d, {"note": "random weights for tests"})
    return d


@pytest.fixture(scope="session")
def tiny_index(tiny_library, random_models):
    """The ClipIndex of the tiny library under the random models."""
    from engine.choreography.clipindex import ClipIndex

    return ClipIndex.build(tiny_library, random_models)


@pytest.fixture(scope="session")
def trained_models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with trained style.pt and tempo.pt: the embedded models when present, else models
    trained once per session with ``choreograph train --quick`` on the default library (about a
    minute: use only where a test needs trained behaviour, and mark it slow)."""
    from stream.storage.model_io import DEFAULT_MODELS, STYLE_FILE, TEMPO_FILE

    if (DEFAULT_MODELS / STYLE_FILE).is_file() and (DEFAULT_MODELS / TEMPO_FILE).is_file():
        return DEFAULT_MODELS
    from stream.cli.main import main
    from stream.storage.libfile import DEFAULT_LIBRARY

    require_path(DEFAULT_LIBRARY, "the embedded default library")
    out = tmp_path_factory.mktemp("quick_models")
    rc = main(["train", "--quick", "--library", str(DEFAULT_LIBRARY), "--out", str(out)])
    assert rc == 0, "quick training failed"
    return out


@pytest.fixture(scope="session")
def trained_models(trained_models_dir: Path):
    """The ModelBundle loaded from ``trained_models_dir`` (torch set to one thread, as for ``random_models``)."""
    import torch

    from stream.storage.model_io import load_models

    torch.set_num_threads(1)
    return load_models(trained_models_dir)


# ----------------------------------------------------------------- live server fixtures
SERVER_SONG = "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"
SERVER_SONG_SECONDS = 12.0


@pytest.fixture(scope="session")
def server_loaded(request: pytest.FixtureRequest):
    """The default library with trained models, loaded once for the server tests (``stream.storage.loader.Loaded``).

    ``CHOREO_TEST_MODELS=DIR`` uses the models in DIR instead of ``trained_models_dir`` (which falls
    back to quick-training when the embedded models are missing)."""
    from stream.storage.libfile import DEFAULT_LIBRARY
    from stream.storage.loader import load_all

    env = os.environ.get("CHOREO_TEST_MODELS")
    models = Path(env) if env else request.getfixturevalue("trained_models_dir")
    return load_all(require_path(DEFAULT_LIBRARY, "the embedded default library"), models)


@pytest.fixture(scope="session")
def server_song(music_dir: Path):
    """The first 12 s of a real song, mono float32 at the engine rate (the server tests replay it)."""
    from engine.config import RATES
    from stream.storage.audio_io import load_audio

    audio = load_audio(require_path(music_dir / SERVER_SONG, "the test song"), RATES.sample_rate)
    return audio[: int(SERVER_SONG_SECONDS * RATES.sample_rate)]


def closes_observed(subscribers: Sequence[object]) -> tuple[list[int], asyncio.Event]:
    """Watch the server closing these ``stream.net.fanout.Subscriber``s: returns (codes, changed), where
    ``codes`` gets each close code as the server decides it and ``changed`` is set on every close (clear
    it before waiting again). Lets a test wait for the server's decision (a stall, say) as an event."""
    codes: list[int] = []
    changed = asyncio.Event()
    for sub in subscribers:
        close = sub.close  # type: ignore[attr-defined]

        def close_and_tell(code: int, reason: str, close: Callable[[int, str], None] = close) -> None:
            codes.append(code)
            close(code, reason)
            changed.set()

        sub.close = close_and_tell  # type: ignore[attr-defined]
    return codes, changed


async def collect(url: str, until: tuple[str, ...] = ("ended", "lost")) -> list:
    """Every message (``engine.wire``) of a subscription to ``url`` until a Status whose state is in ``until``
    (or the server's clean close; an abnormal close raises)."""
    from websockets.asyncio.client import connect

    from engine.wire import Status, from_wire

    out: list = []
    async with connect(url, compression=None, max_size=None) as ws:
        async for data in ws:
            out.append(from_wire(data))
            if isinstance(out[-1], Status) and out[-1].state in until:
                break
    return out


async def http_get(port: int, path: str) -> tuple[int, dict[str, str], str]:
    """GET ``path`` from 127.0.0.1:``port`` over a bare connection: (status code, headers lower-cased, body)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n".encode())
    await writer.drain()
    raw = await reader.read()
    writer.close()
    head, _, body = raw.decode().partition("\r\n\r\n")
    lines = head.split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), {k.lower(): v for k, v in headers.items()}, body


async def serve_poses_url(stdout: asyncio.StreamReader, timeout: float) -> tuple[list[str], str]:
    """Read a ``choreograph serve`` subprocess's stdout up to its ``poses ws://...`` line: (the lines so far,
    that URL). Fails when the process exits first; each line may take ``timeout``."""
    lines: list[str] = []
    while not any(line.strip().startswith("poses") for line in lines):
        line = (await asyncio.wait_for(stdout.readline(), timeout)).decode()
        assert line, "serve exited before it was ready"
        lines.append(line)
    return lines, next(line.split()[1] for line in lines if line.strip().startswith("poses"))


async def http_post(port: int, path: str, token: str | None = None, origin: str | None = None) -> tuple[int, str]:
    """POST ``path`` (no body) to 127.0.0.1:``port``, as a browser page at ``origin`` would: (status code, body)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    auth += f"Origin: {origin}\r\n" if origin else ""
    writer.write(f"POST {path} HTTP/1.1\r\nHost: localhost\r\n{auth}Content-Length: 0\r\n\r\n".encode())
    await writer.drain()
    raw = await reader.read()
    writer.close()
    head, _, body = raw.decode().partition("\r\n\r\n")
    return int(head.split()[1]), body


def dance_array(chor, audio, progress=None, **dancer):
    """`choreograph dance` of mono ``audio`` (the engine rate) on ``chor``: the live session at full latency
    over the array (engine.choreography.session.dance_audio), its engine nodes kept."""
    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_audio
    from engine.config import FULL_LATENCY_S

    return dance_audio(LiveDancer(chor, FULL_LATENCY_S, keep_nodes=True, **dancer), audio, progress)
