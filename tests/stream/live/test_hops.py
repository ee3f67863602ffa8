"""Hops, the audio converter, the clocks and the timeline: sample-counted, split-independent, deterministic."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from engine.choreography.hops import AudioConverter, HopScheduler
from engine.choreography.live import NodeFrames
from engine.choreography.timeline import Timeline
from engine.config import RATES
from engine.errors import InputError
from stream.live.clock import Clock, MusicClock

HOP = RATES.hop_samples


def _cut(audio: np.ndarray, sizes: list[int]) -> list[np.ndarray]:
    blocks, i, k = [], 0, 0
    while i < audio.shape[0]:
        n = sizes[k % len(sizes)]
        blocks.append(audio[i: i + n])
        i += n
        k += 1
    return blocks


def _hops(blocks: list[np.ndarray]):
    s = HopScheduler()
    out = [h for b in blocks for h in s.feed(b)]
    return out + [s.finish()]


@settings(max_examples=40, deadline=None)
@given(total=st.integers(0, 3 * HOP + 777), sizes=st.lists(st.integers(1, 2 * HOP + 5), min_size=1, max_size=6))
def test_any_block_sizes_give_the_hops_of_one_big_block(total, sizes):
    audio = np.random.default_rng(total).standard_normal(total).astype(np.float32)
    ref = _hops([audio])
    got = _hops(_cut(audio, sizes))
    assert [(h.index, h.start, h.n, h.last) for h in got] == [(h.index, h.start, h.n, h.last) for h in ref]
    for a, b in zip(got, ref, strict=True):
        assert np.array_equal(a.samples, b.samples)
    assert all(h.n == HOP for h in ref[:-1]) and ref[-1].n == total % HOP and ref[-1].last
    assert [h.start for h in ref] == [i * HOP for i in range(len(ref))]
    assert ref[-1].t1 == total / RATES.sample_rate


def test_hop_times_come_from_sample_counts_and_silence_is_flagged():
    s = HopScheduler()
    hops = s.feed(np.zeros(HOP, np.float32)) + s.feed(np.full(HOP + 10, 0.1, np.float32))
    assert [(h.t0, h.t1) for h in hops] == [(0.0, 1.0), (1.0, 2.0)]
    assert hops[0].silent and not hops[1].silent
    assert s.samples == 2 * HOP + 10
    last = s.finish()
    assert last.last and last.n == 10
    with pytest.raises(InputError):
        s.feed(np.zeros(3, np.float32))


@settings(max_examples=15, deadline=None)
@given(sizes=st.lists(st.integers(1, 5000), min_size=1, max_size=5))
def test_converter_output_does_not_depend_on_block_sizes(sizes):
    rng = np.random.default_rng(1)
    stereo = rng.standard_normal((48_000, 2)).astype(np.float32) * 0.1

    def run(blocks):
        c = AudioConverter(48_000, 2)
        return np.concatenate([c.convert(b) for b in blocks] + [c.flush()])

    ref = run([stereo])
    got = run(_cut(stereo, sizes))
    assert abs(ref.shape[0] - 24_000) <= 1
    assert got.shape == ref.shape
    assert np.allclose(got, ref, atol=1e-6)


def test_converter_at_the_engine_rate_passes_mono_through():
    c = AudioConverter(RATES.sample_rate, 1)
    x = np.arange(5, dtype=np.float32)
    assert np.array_equal(c.convert(x), x)
    assert c.flush().shape == (0,)
    with pytest.raises(InputError):
        c.convert(np.zeros((4, 2), np.float32))


async def test_music_clock_runs_with_the_clock_but_not_far_past_the_audio(timeout):
    clock = Clock(rate=200.0)  # 200x real time
    m = MusicClock(clock, ahead_s=1.0)
    m.advance(2.0)
    await asyncio.wait_for(m.wait_until(2.5), timeout)  # within the lead: reached by the clock alone
    assert 2.5 <= m.position() <= 3.0
    waiter = asyncio.create_task(m.wait_until(5.0))  # beyond the lead: needs more audio
    done, _ = await asyncio.wait([waiter], timeout=clock.to_real(5.0))
    assert not done and m.position() == pytest.approx(3.0)
    m.advance(4.5)
    m.end()  # after the end the clock runs on freely
    await asyncio.wait_for(waiter, timeout)
    assert m.position() >= 5.0
    before = m.position()
    m.advance(1.0)  # late or stale arrivals never move it backwards
    assert m.position() >= before


def test_music_clock_answers_for_a_moment_already_past():
    """position(t) for a clock time t before the last arrival: where the music was then, not where it is now (a
    pacer that wakes late skips only the frames due before its first viewer came)."""
    clock = Clock(rate=1.0)
    m = MusicClock(clock, ahead_s=1.0)
    before = clock.now()
    assert m.position(before) == 0.0
    m.advance(4.0)  # four seconds arrive at once
    assert m.position() == pytest.approx(4.0, abs=0.01)
    assert m.position(before) == 0.0  # before any sample: still at 0
    at = clock.now()
    m.advance(6.0)
    assert m.position(at) == pytest.approx(4.0, abs=0.01) and m.position() >= 6.0
    assert m.position(before - 10.0) == 0.0  # before the oldest state kept: that state


def test_a_groups_active_since_is_when_its_first_taker_came():
    from stream.net.fanout import Group

    g = Group(20)
    assert g.active_since is None
    t0 = time.monotonic()
    tap1, tap2 = (lambda data, is_frame: None), (lambda data, is_frame: None)
    g.taps.append(tap1)
    since = g.active_since
    assert since is not None and since >= t0
    g.taps.append(tap2)  # a second taker does not move it
    assert g.active_since == since
    g.taps.remove(tap1)
    g.taps.remove(tap2)
    assert g.active_since is None


def _node(t: int, j: int = 2, beats=()) -> NodeFrames:
    world = np.zeros((20, j, 3), np.float32)
    world[:, :, 0] = (t * 20 + np.arange(20))[:, None]  # x = global 20-fps frame index
    return NodeFrames(t, world, np.asarray(beats, np.int64), 0)


def test_timeline_interpolates_within_a_node_and_extrapolates_past_it():
    tl = Timeline()
    tl.add(_node(0, beats=(0, 7)))
    tl.add(_node(1, beats=(19,)))
    for i in range(40):
        pos, _ = tl.sample(i, 20)
        assert pos[0, 0] == i
    for i in range(120):  # 60 fps: x = i / 3, linear everywhere (also across the node boundary)
        pos, _ = tl.sample(i, 60)
        assert pos[0, 0] == pytest.approx(i / 3, abs=1e-5)
    beats60 = [i for i in range(120) if tl.sample(i, 60)[1]]
    assert beats60 == [0, 21, 117]  # each beat once, on the first frame at or after it
    beats20 = [i for i in range(40) if tl.sample(i, 20)[1]]
    assert beats20 == [0, 7, 39]


def test_timeline_due_counts_only_the_frames_the_music_has_passed():
    """Timeline.due: frames strictly before the music position (plus latency) are past; the frame at the position
    itself is not (a viewer who comes at music time 0, before any sample, gets frame 0); never past the nodes."""
    tl = Timeline()
    tl.add(_node(0))
    tl.add(_node(1))
    assert tl.due(0, 20, 0.0, 0.0) == 0  # at music 0 nothing has played yet
    assert tl.due(0, 20, 0.05, 0.0) == 1  # frame 1 (t = 0.05) is at the position: not past
    assert tl.due(0, 20, 0.051, 0.0) == 2
    assert tl.due(0, 20, 0.5, 0.25) == 5  # latency: frame j plays at j / fps + 0.25
    assert tl.due(0, 20, 9.0, 0.0) == 40  # no node past second 1: no frame past it
    assert tl.due(7, 20, 0.0, 0.0) == 7  # never before i


def test_timeline_length_follows_dance_rounding():
    tl = Timeline()
    assert tl.n_frames(20) is None
    tl.expect(12.0)
    assert tl.n_frames(60) == 720
    tl.end(12.34)
    assert (tl.n_frames(20), tl.n_frames(30), tl.n_frames(60)) == (247, 370, 740)


@pytest.mark.parametrize("hop_s", [0.37, 2.5])
def test_at_full_latency_any_hop_size_gives_the_same_nodes_and_music_beats(tiny_index, random_models, hop_s):
    """The beat tracker is fed frame by frame as the nodes need it, so hops of any size give the same
    nodes at full latency, music beats included, as the server's one-second hops."""
    from engine.choreography.choreographer import Choreographer, EngineConfig
    from engine.choreography.hops import Hop
    from engine.choreography.live import LiveDancer
    from engine.choreography.session import dance_live
    from engine.config import FULL_LATENCY_S

    rng = np.random.default_rng(4)
    sr = RATES.sample_rate
    audio = rng.normal(0, 0.01, int(9.4 * sr)).astype(np.float32)
    for b in np.arange(0.2, 9.4, 60 / 128):
        audio[int(b * sr): int(b * sr) + 600] += 0.4
    _, ref = dance_live(LiveDancer(Choreographer(tiny_index, random_models, EngineConfig(k=8)), FULL_LATENCY_S),
                        audio)
    d = LiveDancer(Choreographer(tiny_index, random_models, EngineConfig(k=8)), FULL_LATENCY_S)
    got = list(d.begin().nodes)
    n = int(hop_s * sr)
    starts = list(range(0, audio.shape[0], n))
    for i, s in enumerate(starts):
        got += d.hop(Hop(i, s, audio[s: s + n], sr, last=i == len(starts) - 1)).nodes
    assert [g.t for g in got] == [r.t for r in ref]
    for g, r in zip(got, ref, strict=True):
        assert np.array_equal(g.world, r.world) and np.array_equal(g.music_beats, r.music_beats)
    assert sum(g.music_beats.size for g in got) > 10
