"""Bad audio in: broken files, odd formats, NaN/Inf, DC, clipping, silence, tempo changes, hour-long files."""

from __future__ import annotations

import asyncio
import logging
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf
import soxr
from conftest import collect

from engine.choreography.choreographer import EngineConfig
from engine.choreography.dance import n_output_frames
from engine.choreography.hops import SAMPLE_LIMIT, AudioConverter, HopScheduler
from engine.choreography.live import LiveDancer
from engine.choreography.session import dance_live
from engine.config import FULL_LATENCY_S, RATES
from engine.errors import InputError
from engine.music.features import LogMel
from engine.music.streaming import beat_period_frames
from engine.wire import AudioFormat, Pose, Status
from stream.live.clock import Clock
from stream.live.sources import ReplaySource
from stream.net.ingest import IngestGate
from stream.storage.audio_io import BLOCK_FRAMES, decode_blocks, load_audio, probe_audio

SR = RATES.sample_rate
BUNDLED_SONG = Path(__file__).resolve().parents[3] / "stream" / "assets" / "music" / "Kevin_MacLeod_-_Vibe_Ace.hq.ogg"


def tone(seconds: float, rate: int, channels: int = 1, freq: float = 440.0, seed: int = 0) -> np.ndarray:
    """(n, channels) float32: a tone with a click every half second and a little noise; channel c at (c+1)/C."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate))
    t = np.arange(n) / rate
    x = 0.3 * np.sin(2 * np.pi * freq * t) + 0.01 * rng.standard_normal(n)
    x[:: rate // 2] += 0.5
    gains = (np.arange(channels) + 1) / channels
    return (x[:, None] * gains[None]).astype(np.float32)


def clicks(bpm: float, seconds: float, seed: int = 0) -> np.ndarray:
    """(n,) mono float32 at the engine rate: short 2-kHz clicks at ``bpm`` over a -60 dB noise floor."""
    rng = np.random.default_rng(seed)
    x = np.zeros(int(seconds * SR), np.float32)
    k = np.arange(240)
    click = (np.exp(-k / 40) * np.sin(2 * np.pi * 2000 * k / SR)).astype(np.float32)
    for t in np.arange(0.0, seconds - 0.02, 60.0 / bpm):
        i = int(round(t * SR))
        x[i: i + 240] += click[: x[i: i + 240].shape[0]]
    return x + 0.001 * rng.standard_normal(x.shape[0]).astype(np.float32)


def one_line_error(exc: pytest.ExceptionInfo[InputError], path: Path) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg, msg
    return msg


# ----------------------------------------------------------------------------- files that cannot play
def _corrupt(p: Path) -> None:
    p.write_bytes(np.random.default_rng(1).bytes(5000))


def _zero_length(p: Path) -> None:
    p.write_bytes(b"")


def _header_only(p: Path) -> None:
    sf.write(p, np.zeros(0, np.float32), SR)


def _text(p: Path) -> None:
    p.write_text("this is not audio\n" * 50)


def _rate_4k(p: Path) -> None:
    sf.write(p, tone(1.0, 4_000), 4_000)


def _rate_384k(p: Path) -> None:
    sf.write(p, tone(0.2, 384_000), 384_000)


def _nine_channels(p: Path) -> None:
    sf.write(p, tone(1.0, SR, 9), SR)


@pytest.mark.parametrize(("make", "why"), [
    (_corrupt, "cannot decode audio"), (_zero_length, "empty audio file"), (_header_only, "holds no samples"),
    (_text, "cannot decode audio"), (_rate_4k, "unsupported sample rate 4000"),
    (_rate_384k, "unsupported sample rate 384000"), (_nine_channels, "unsupported channel count 9"),
])
def test_a_file_that_cannot_play_is_a_one_line_input_error_naming_it(tmp_path, make, why):
    p = tmp_path / "bad.wav"
    make(p)
    for attempt in (load_audio, probe_audio, lambda q: ReplaySource(q, Clock())):
        with pytest.raises(InputError) as exc:
            attempt(p)
        assert why in one_line_error(exc, p)
    with pytest.raises(InputError, match="no such audio file"):
        load_audio(tmp_path / "missing.wav")


def test_a_truncated_wav_plays_the_samples_it_holds(tmp_path):
    full = tmp_path / "full.wav"
    x = tone(3.0, SR)[:, 0]
    sf.write(full, x, SR, subtype="PCM_16")
    raw = full.read_bytes()
    cut = tmp_path / "cut.wav"
    kept = (len(raw) - 44) // 2 + 1  # bytes of data: mid-data, mid-sample
    cut.write_bytes(raw[: 44 + kept])
    got = load_audio(cut)
    ref = load_audio(full)
    assert got.shape[0] == probe_audio(cut).frames == kept // 2  # the whole int16 samples that are there
    assert np.array_equal(got, ref[: got.shape[0]])
    src = ReplaySource(cut, Clock())
    assert src.duration_s == got.shape[0] / SR


def test_a_truncated_flac_plays_what_decoded_and_warns_naming_the_file(tmp_path, caplog):
    full = tmp_path / "full.flac"
    sf.write(full, tone(6.0, 48_000), 48_000)
    cut = tmp_path / "cut.flac"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    assert probe_audio(cut).duration_s == pytest.approx(6.0)  # the header still says 6 s
    with caplog.at_level(logging.WARNING, "stream.storage.audio_io"):
        got = load_audio(cut)
    assert 0 < got.shape[0] < 6 * SR and np.isfinite(got).all()
    warned = [r.getMessage() for r in caplog.records if "decoding stopped" in r.getMessage()]
    assert len(warned) == 1 and str(cut) in warned[0]
    assert np.array_equal(got[: SR], load_audio(full)[: SR])  # what decoded is the music


# ----------------------------------------------------------------------------- odd but playable files
@pytest.mark.parametrize("rate", [8_000, 11_025, 44_100, 192_000])
@pytest.mark.parametrize("channels", [1, 2, 3, 6, 8])
def test_any_rate_from_8_to_192_khz_and_1_to_8_channels_decode_to_mono_at_24_khz(tmp_path, rate, channels):
    p = tmp_path / f"x{rate}_{channels}.wav"
    x = tone(2.5, rate, channels, freq=600.0)
    sf.write(p, x, rate, subtype="FLOAT")
    y = load_audio(p)
    info = probe_audio(p)
    assert (info.sample_rate, info.channels) == (rate, channels)
    assert y.dtype == np.float32 and y.shape[0] == info.out_samples() and abs(y.shape[0] - 2.5 * SR) <= 1
    assert ReplaySource(p, Clock()).duration_s == y.shape[0] / SR
    spec = np.abs(np.fft.rfft(y[SR // 4: SR // 4 + SR]))  # 1 s: 1-Hz bins
    assert abs(int(np.argmax(spec[100:])) + 100 - 600) <= 1  # the tone kept its pitch
    mono = x.mean(axis=1)
    expect = soxr.resample(mono, rate, SR, quality="HQ") if rate != SR else mono
    assert np.array_equal(y, np.asarray(expect, np.float32))  # the mean of the channels, resampled once


def test_block_decoding_is_bit_identical_to_decoding_the_whole_file():
    data, rate = sf.read(BUNDLED_SONG, dtype="float32", always_2d=True)
    whole = np.asarray(soxr.resample(data.mean(axis=1), rate, SR, quality="HQ"), np.float32)
    for block in (4096, 65536, 100_003):
        got = np.concatenate(list(decode_blocks(BUNDLED_SONG, SR, block_frames=block)))
        assert np.array_equal(got, whole)
    assert np.array_equal(load_audio(BUNDLED_SONG), whole)  # what `choreograph dance` hears


async def test_a_replayed_file_feeds_exactly_the_decoded_samples_and_loops_by_reopening(tmp_path, timeout):
    p = tmp_path / "song.wav"
    sf.write(p, tone(2.3, 44_100, 2), 44_100)
    ref = load_audio(p)
    sink = CountingSink(keep=True)
    src = ReplaySource(p, Clock(1e6), block_s=0.1)
    await asyncio.wait_for(src.run(sink), timeout)
    assert sink.expected == pytest.approx(2.3) and sink.ended == [(False, "end of file")]
    assert {b.shape[0] for b in sink.blocks[:-1]} == {2400}
    assert np.array_equal(np.concatenate(sink.blocks), ref)

    looped = CountingSink(keep=True)
    src = ReplaySource(p, Clock(100.0), loop=True)  # slow enough to sleep between blocks (and so yield)
    task = asyncio.create_task(src.run(looped))
    await asyncio.wait_for(looped.reached(3 * ref.shape[0]), timeout)
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    assert looped.expected is None and src.passes >= 3 and looped.ended == [(False, "replay stopped")]
    got = np.concatenate(looped.blocks)
    assert np.array_equal(got[: 3 * ref.shape[0]], np.tile(ref, 3))


def test_nan_and_inf_samples_become_zero_are_counted_and_logged_once(tmp_path, caplog):
    x = tone(3.0, SR, 2)
    bad = np.zeros(x.shape, bool)
    bad[[10, 30_000, 50_000, 70_000], 0] = True  # in several decoder blocks, channel 0 only
    x[bad] = np.array([np.nan, np.inf, -np.inf, np.nan], np.float32)
    p = tmp_path / "nan.wav"
    sf.write(p, x, SR, subtype="FLOAT")
    with caplog.at_level(logging.WARNING):
        y = np.concatenate(list(decode_blocks(p, block_frames=8192)))
    assert np.isfinite(y).all()
    rows = np.flatnonzero(bad.any(axis=1))
    assert np.array_equal(y[rows], x[rows, 1] / 2)  # the broken channel counts as 0, the other is kept
    logged = [r for r in caplog.records if "NaN/Inf" in r.getMessage()]
    assert len(logged) == 1 and str(p) in logged[0].getMessage()

    conv = AudioConverter(SR, 2)
    out = np.concatenate([conv.convert(b) for b in np.array_split(x, 7)])
    assert conv.nonfinite == 4 and np.array_equal(out, y)


def test_absurdly_loud_samples_are_clamped_and_the_mel_stays_finite(tmp_path):
    x = tone(2.0, SR)[:, 0]
    x[5000:5100] = 1e30
    x[9000] = -3e38
    p = tmp_path / "loud.wav"
    sf.write(p, x, SR, subtype="FLOAT")
    y = load_audio(p)
    assert np.abs(y).max() <= SAMPLE_LIMIT and y[5050] == SAMPLE_LIMIT and y[9000] == -SAMPLE_LIMIT
    assert np.isfinite(LogMel().offline(y)).all()


def test_hard_clipping_is_danced_as_it_sounds(server_loaded):
    music = clicks(120, 12)
    clipped = np.clip(music * 50.0, -1.0, 1.0)  # square-ish clicks at full scale
    assert np.mean(np.abs(clipped) == 1.0) > 0.005  # every click flattened at full scale
    world, nodes = dance_live(LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), 0.0), clipped)
    assert np.isfinite(world).all() and world.shape[0] == n_output_frames(12.0, 20)
    beats = np.concatenate([n.t + n.music_beats for n in nodes])
    assert np.median(np.diff(beats[beats > 4])) == pytest.approx(0.5, abs=0.02)  # still 120 bpm


# ----------------------------------------------------------------------------- DC offset
def test_a_dc_offset_leaves_the_mel_unchanged_inside_the_stream():
    song = load_audio(BUNDLED_SONG)[: 12 * SR]
    lm = LogMel()
    ref = lm.offline(song)
    for dc in (0.05, -0.5):
        got = lm.offline(song + np.float32(dc))
        inner = np.abs(got - ref)[4:-4]  # the first and last 3 frames see the step from the zero padding
        assert inner.max() < 0.05 and inner[ref[4:-4] > -60].max() < 0.005  # dB
    assert np.all(lm.offline(np.full(3 * SR, 0.2, np.float32))[4:-4] == -100.0)  # DC alone: the mel's floor


def test_silence_with_a_dc_offset_is_silent_but_a_change_of_dc_is_heard():
    rng = np.random.default_rng(0)
    floor = 1e-5 * rng.standard_normal(6 * SR).astype(np.float32)
    s = HopScheduler()
    hops = s.feed(floor[: 2 * SR]) + s.feed(floor[2 * SR:] + np.float32(0.3))
    assert [h.silent for h in hops] == [True, True, False, True, True, True]  # the step at 2 s is a click
    assert hops[3].rms > 0.29 and hops[3].level < 1e-4
    first = HopScheduler().feed(floor[:SR] - np.float32(0.2))[0]  # a stream that starts with DC
    assert first.silent


# ----------------------------------------------------------------------------- silence and tempo
@pytest.mark.slow  # minutes of music through the live path
def test_minutes_of_silence_keep_the_dancer_moving_at_the_default_tempo_then_music_resumes(server_loaded):
    silence, music = 150, clicks(100, 12)
    audio = np.concatenate([np.zeros(silence * SR, np.float32), music])
    world, nodes = dance_live(LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), 0.0), audio)
    assert np.isfinite(world).all() and world.shape[0] == n_output_frames(audio.shape[0] / SR, 20)
    quiet = world[20: silence * 20 + 1]
    speed = np.linalg.norm(np.diff(quiet, axis=0), axis=2).mean(axis=1) * 20  # m/s per frame
    per_second = speed.reshape(-1, 20).mean(axis=1)
    assert np.all(per_second > 1e-3)  # never frozen
    assert sum(n.music_beats.size for n in nodes[: silence - 1]) == 0  # no music beats in silence
    beats = np.concatenate([n.t + n.music_beats for n in nodes[silence + 4:]])
    assert np.median(np.diff(beats)) == pytest.approx(0.6, abs=2 / 60)  # 100 bpm again (two mel frames)
    assert beat_period_frames(np.full((8 * 60, 96), -100.0, np.float32)) == 30.0  # 120 bpm: the default


@pytest.mark.slow
@pytest.mark.parametrize("latency", [0.0, FULL_LATENCY_S])
def test_an_abrupt_tempo_change_is_followed_by_the_music_beats(server_loaded, latency):
    audio = np.concatenate([clicks(90, 20, seed=1), clicks(150, 20, seed=2)])
    world, nodes = dance_live(LiveDancer(server_loaded.choreographer(EngineConfig(k=64)), latency), audio)
    assert np.isfinite(world).all() and world.shape[0] == 800
    beats = np.concatenate([n.t + n.music_beats for n in nodes])
    before, after = beats[(beats >= 6) & (beats < 19)], beats[(beats >= 28) & (beats < 39)]
    assert np.median(np.diff(before)) == pytest.approx(60 / 90, abs=0.02)
    assert np.median(np.diff(after)) == pytest.approx(60 / 150, abs=0.02)
    step = np.linalg.norm(np.diff(world, axis=0), axis=2).mean(axis=1)
    assert step.max() < 0.25  # no jump anywhere (metres per frame, mean over joints)


# ----------------------------------------------------------------------------- live formats
@pytest.mark.parametrize(("rate", "channels", "why"), [
    (0, 1, "sample rate"), (7_999, 1, "sample rate"), (192_001, 2, "sample rate"), (48_000, 0, "channel count"),
    (48_000, 9, "channel count"),
])
def test_impossible_live_formats_are_refused(rate, channels, why):
    with pytest.raises(InputError, match=why):
        AudioConverter(rate, channels, name="publisher x")
    AudioConverter(8_000, 8)
    AudioConverter(192_000, 1)


class _FakeIngestConnection:
    """Just enough of a websockets ServerConnection for IngestGate: one message, then the close."""

    remote_address = ("test", 0)

    def __init__(self, first: bytes) -> None:
        self.first = first
        self.closed: tuple[int, str] | None = None

    async def recv(self) -> bytes:
        return self.first

    async def close(self, code: int = 1000, reason: str = "") -> None:
        self.closed = (code, reason)


async def test_a_publisher_announcing_an_impossible_format_is_closed_without_a_stream():
    sink = CountingSink()
    gate = IngestGate(sink)
    ws = _FakeIngestConnection(AudioFormat(sample_rate=4_000, channels=2, name="walkie").to_wire())
    await gate.handle(ws)  # type: ignore[arg-type]
    assert ws.closed is not None and ws.closed[0] == 1002 and "unsupported sample rate 4000" in ws.closed[1]
    ws = _FakeIngestConnection(AudioFormat(sample_rate=48_000, channels=16).to_wire())
    await gate.handle(ws)  # type: ignore[arg-type]
    assert ws.closed is not None and ws.closed[0] == 1002 and "channel count 16" in ws.closed[1]
    assert sink.begun == 0 and gate.publisher is None


# ----------------------------------------------------------------------------- an hour, in constant memory
class CountingSink:
    """An AudioSink that counts samples (keeps them with ``keep``) and records begin/end."""

    def __init__(self, keep: bool = False) -> None:
        self.keep = keep
        self.blocks: list[np.ndarray] = []
        self.samples = 0
        self.sumsq = 0.0
        self.begun = 0
        self.expected: float | None = None
        self.ended: list[tuple[bool, str]] = []
        self._changed = asyncio.Event()

    async def begin(self, kind: str, sample_rate: int, channels: int, name: str = "",
                    expected_s: float | None = None) -> int:
        self.begun += 1
        self.expected = expected_s
        return self.begun

    async def feed(self, block: np.ndarray) -> None:
        self.samples += block.shape[0]
        self.sumsq += float(np.dot(block, block))
        if self.keep:
            self.blocks.append(block.copy())
        self._changed.set()

    async def end(self, lost: bool = False, detail: str = "") -> None:
        self.ended.append((lost, detail))

    async def reached(self, n: int) -> None:
        while self.samples < n:
            self._changed.clear()
            await self._changed.wait()


def _write_long(path: Path, seconds: int, rate: int = 8_000) -> None:
    """A tone with noise, written a minute at a time (the test itself stays small too)."""
    rng = np.random.default_rng(0)
    with sf.SoundFile(path, "w", rate, 1, "PCM_16") as f:
        for s0 in range(0, seconds, 60):
            n = min(60, seconds - s0) * rate
            t = np.arange(n) / rate
            f.write((0.3 * np.sin(2 * np.pi * 440 * t) + 0.05 * rng.standard_normal(n)).astype(np.float32))


def _peak_bytes(fn: Any) -> tuple[Any, int]:
    tracemalloc.start()
    try:
        out = fn()
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
async def test_an_hour_long_file_decodes_and_replays_in_constant_memory(tmp_path, timeout):
    peaks: dict[int, tuple[int, int]] = {}
    for seconds in (120, 3600):
        p = tmp_path / f"long{seconds}.wav"
        _write_long(p, seconds)
        assert p.stat().st_size > seconds * 16_000  # 8 kHz int16 mono: 57.6 MB for the hour

        def decode(p: Path = p) -> int:
            return sum(b.shape[0] for b in decode_blocks(p))

        n, decode_peak = _peak_bytes(decode)
        assert n == probe_audio(p).out_samples() == seconds * SR
        sink = CountingSink()
        src = ReplaySource(p, Clock(1e9), block_s=1.0)
        tracemalloc.start()
        try:
            await asyncio.wait_for(src.run(sink), 3 * timeout)
            replay_peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert sink.samples == seconds * SR and sink.expected == seconds and sink.ended == [(False, "end of file")]
        assert np.sqrt(sink.sumsq / sink.samples) == pytest.approx(np.sqrt(0.3 ** 2 / 2 + 0.05 ** 2), rel=0.02)
        peaks[seconds] = (decode_peak, replay_peak)
    logging.getLogger(__name__).info("peak traced memory (decode, replay) bytes: %s", peaks)
    # Constant memory is growth that does not scale with the file: 30x the length may add at most a
    # few decoded blocks (how many are in flight at the peak depends on how the decoder thread and the
    # consumer happen to interleave, never on the length), where holding the file would add 334 MB.
    block = BLOCK_FRAMES * (SR // 8_000) * 4  # one decoded block: float32 at the engine rate (786 KB)
    hour = 3600 * SR * 4
    for i in range(2):
        assert peaks[3600][i] < 8 * block < hour / 40  # a few blocks, not the 346 MB of a decoded hour
        assert peaks[3600][i] - peaks[120][i] < 3 * block  # independent of the length


# ----------------------------------------------------------------------------- through a real server
@pytest.mark.slow
async def test_a_nasty_file_and_minutes_of_silence_through_a_real_server(server_loaded, tmp_path, timeout):
    """8 kHz, 3 channels, NaN/Inf bursts, clipping; then 60 s of silence, music, 30 s of DC offset, music
    (with the same offset):
    every frame finite, the status silent/playing at the right seconds, and the server serves on."""
    from stream.net.config import ServerConfig
    from stream.net.server import ChoreoServer

    rate, ch = 8_000, 3
    fade = 0.5 - 0.5 * np.cos(np.pi * np.arange(400) / 400)  # 50 ms: a hard edge rings through the resampler
    music = np.clip(2.5 * tone(3.0, rate, ch, seed=3), -1, 1)  # hard-clipped
    music[:400] *= fade[:, None]
    music[-400:] *= fade[::-1, None]
    bursty = music.copy()
    bursty[1000:1010, 0] = np.nan
    bursty[17_000:17_005, 2] = np.inf
    dc = 0.1 + 1e-5 * np.random.default_rng(4).standard_normal((30 * rate, ch)).astype(np.float32)
    x = np.concatenate([bursty, np.zeros((60 * rate, ch), np.float32), music, dc, music + np.float32(0.1)])
    x = x.astype(np.float32)
    p = tmp_path / "nasty.wav"
    sf.write(p, x, rate, subtype="FLOAT")
    duration = x.shape[0] / rate  # 99 s
    clock = Clock(30.0)
    server = ChoreoServer(server_loaded, EngineConfig(k=64), ServerConfig(port=0, warm_up=False, queue_frames=4096),
                          clock)
    await server.start()
    try:
        client = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        play = server.play(ReplaySource(p, clock))
        msgs = await asyncio.wait_for(client, 6 * timeout)
        await asyncio.wait_for(play, timeout)
        # the server serves on: another stream, another subscriber
        again = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        server.play(ReplaySource(clicks(120, 3), clock))
        second = await asyncio.wait_for(again, 3 * timeout)
        health = server.health()
    finally:
        await server.stop()
    ps = [m for m in msgs if isinstance(m, Pose)]
    assert len(ps) == n_output_frames(duration, 20) and np.all(np.diff([q.seq for q in ps]) == 1)
    assert all(np.isfinite(q.positions).all() and np.isfinite(q.rotations).all() for q in ps)
    st = [(m.state, m.t) for m in msgs if isinstance(m, Status)]
    # at the end of the first silent hop and of the first sounding one (the engine's hops end at k + 0.7 s: it
    # takes the node for second t at t + latency - lead_s, lead_s 0.3 s); the DC step at 66 s is heard once,
    # then silent from the hop [67.7, 68.7)
    assert st == [("started", 0.0), ("silent", 4.7), ("playing", 63.7), ("silent", 68.7), ("playing", 96.7),
                  ("ended", duration)]
    assert len([m for m in second if isinstance(m, Pose)]) == 60 and health["streams"] == 2


@pytest.mark.slow
async def test_the_bundled_song_replayed_from_its_file_is_exactly_choreograph_dance_of_it(server_loaded, timeout):
    """The block decoder feeds the server the samples `choreograph dance` decodes: at full latency the stream
    replayed from the file (never loaded whole) is the offline dance, bit for bit."""
    from stream.cli.dance import choreograph_file
    from stream.net.config import ServerConfig
    from stream.net.server import ChoreoServer

    cfg = EngineConfig(k=64)
    offline = choreograph_file(server_loaded, BUNDLED_SONG, cfg, progress=False)
    clock = Clock(40.0)
    server = ChoreoServer(server_loaded, cfg, ServerConfig(port=0, warm_up=False, queue_frames=8192,
                                                           latency_s=FULL_LATENCY_S), clock)
    await server.start()
    try:
        client = asyncio.create_task(collect(server.url("/poses?fps=20")))
        await asyncio.wait_for(server.wait_subscribers(1), timeout)
        src = ReplaySource(BUNDLED_SONG, clock)
        assert src.audio is None  # streamed from the file
        server.play(src)
        msgs = await asyncio.wait_for(client, 6 * timeout)
    finally:
        await server.stop()
    world = np.stack([m.positions for m in msgs if isinstance(m, Pose)])
    assert world.shape == offline.world.shape and np.array_equal(world, offline.world)
