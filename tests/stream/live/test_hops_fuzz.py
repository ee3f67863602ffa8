"""Fuzzing the hop path: any split of a signal (empty blocks too) gives the hops of one block, resampled too."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from engine.choreography.hops import AudioConverter, Hop, HopScheduler
from engine.config import RATES

HOP = RATES.hop_samples
FUZZ = settings(derandomize=True, database=None, deadline=None, max_examples=60,
                suppress_health_check=[HealthCheck.too_slow])
"""Deterministic (derandomized, no example database), bounded, never timed."""


def split(x: np.ndarray, cuts: list[int]) -> list[np.ndarray]:
    """``x`` cut at the sorted ``cuts`` (repeated cuts and cuts at the ends give empty blocks)."""
    return np.split(x, sorted(min(c, x.shape[0]) for c in cuts))


def hops_of(blocks: list[np.ndarray]) -> list[Hop]:
    s = HopScheduler()
    out = [h for b in blocks for h in s.feed(b)]
    return [*out, s.finish()]


def assert_same_hops(got: list[Hop], ref: list[Hop]) -> None:
    assert [(h.index, h.start, h.n, h.last) for h in got] == [(h.index, h.start, h.n, h.last) for h in ref]
    for a, b in zip(got, ref, strict=True):
        assert a.samples.dtype == np.float32 and a.samples.tobytes() == b.samples.tobytes()


def signal(n: int, seed: int) -> np.ndarray:
    return (0.3 * np.random.default_rng(seed).standard_normal(n)).astype(np.float32)


@FUZZ
@given(n=st.integers(0, 3 * HOP + 50), cuts=st.lists(st.integers(0, 3 * HOP + 50), max_size=12), seed=st.integers(0, 9))
@example(n=0, cuts=[0, 0, 0], seed=0)  # nothing at all, in empty blocks
@example(n=2 * HOP, cuts=[HOP, HOP, HOP], seed=1)  # a cut exactly on a hop boundary, and empty blocks there
@example(n=HOP - 1, cuts=[HOP - 2], seed=2)  # never a whole hop: only the last
@example(n=HOP + 1, cuts=[1, HOP], seed=3)
def test_any_split_with_empty_blocks_gives_the_hops_of_one_block(n, cuts, seed):
    x = signal(n, seed)
    ref = hops_of([x])
    assert_same_hops(hops_of(split(x, cuts)), ref)
    assert [h.start for h in ref] == [i * HOP for i in range(len(ref))]
    assert all(h.n == HOP and not h.last for h in ref[:-1]) and ref[-1].last and ref[-1].n == n % HOP
    assert sum(h.n for h in ref) == n and np.array_equal(np.concatenate([h.samples for h in ref]), x)


@FUZZ
@given(n=st.integers(0, 2 * HOP), cuts=st.lists(st.integers(0, 2 * HOP), max_size=8),
       shape=st.sampled_from(["1d", "column", "row"]))
def test_block_layout_does_not_matter(n, cuts, shape):
    """(n,), (n, 1) and (1, n) blocks are all n mono samples."""
    x = signal(n, 4)
    blocks = split(x, cuts)
    if shape == "column":
        blocks = [b[:, None] for b in blocks]
    elif shape == "row":
        blocks = [b[None, :] for b in blocks]
    assert_same_hops(hops_of(blocks), hops_of([x]))


def convert(c: AudioConverter, blocks: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([*(c.convert(b) for b in blocks), c.flush()])


RATES_HZ = [8_000, 16_000, 22_050, 44_100, 48_000, 96_000, RATES.sample_rate]


@FUZZ
@given(rate=st.sampled_from(RATES_HZ), channels=st.sampled_from([1, 2, 5]), seconds=st.floats(0.0, 2.5),
       cuts=st.lists(st.floats(0.0, 2.5), max_size=10))
@example(rate=44_100, channels=2, seconds=2.0, cuts=[0.0, 0.0, 1.0, 1.0, 2.0, 2.0])
@example(rate=48_000, channels=1, seconds=0.0, cuts=[0.0])
def test_resampled_audio_gives_the_same_hops_bit_for_bit_however_it_is_split(rate, channels, seconds, cuts):
    """soxr's streaming resampler is split-invariant bit for bit (checked here, empty blocks included),
    so the hops after resampling are too."""
    n = int(seconds * rate)
    x = (0.3 * np.random.default_rng(rate + channels).standard_normal((n, channels))).astype(np.float32)
    ref_mono = convert(AudioConverter(rate, channels), [x])
    blocks = np.split(x, sorted(min(int(c * rate), n) for c in cuts))
    got_mono = convert(AudioConverter(rate, channels), blocks)
    assert got_mono.dtype == np.float32 and got_mono.tobytes() == ref_mono.tobytes()
    assert abs(ref_mono.shape[0] - round(n * RATES.sample_rate / rate)) <= 1
    assert_same_hops(hops_of([got_mono]), hops_of([ref_mono]))
    # block by block, as the pipeline does it: converter then scheduler per block
    c, s = AudioConverter(rate, channels), HopScheduler()
    streamed = [h for b in blocks for h in s.feed(c.convert(b))]
    streamed += s.feed(c.flush())
    assert_same_hops([*streamed, s.finish()], hops_of([ref_mono]))


@FUZZ
@given(values=st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=1, max_size=400),
       rate=st.sampled_from([24_000, 48_000]), cuts=st.lists(st.integers(0, 400), max_size=5))
def test_nan_and_inf_samples_become_silence_and_never_reach_the_hops(values, rate, cuts):
    x = np.asarray(values, np.float32)
    clean = np.where(np.isfinite(x), x, 0.0).astype(np.float32)
    got = convert(AudioConverter(rate, 1), split(x, cuts))
    want = convert(AudioConverter(rate, 1), [clean])
    assert got.tobytes() == want.tobytes()
    if np.all(np.abs(clean) <= 1.0):  # in-range input: the output is finite
        assert np.isfinite(got).all()


@FUZZ
@given(values=st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), min_size=1, max_size=400),
       rate=st.sampled_from([24_000, 48_000]), channels=st.sampled_from([1, 2]))
@example(values=[3e38, -3e38] * 100, rate=48_000, channels=1)
def test_finite_samples_of_any_size_give_finite_audio(values, rate, channels):
    """Huge finite samples (|x| ~ 1e38) used to come out of soxr as Inf/NaN; they are clamped first now."""
    x = np.repeat(np.asarray(values, np.float32)[:, None], channels, axis=1)
    got = convert(AudioConverter(rate, channels), [x])
    assert np.isfinite(got).all()
