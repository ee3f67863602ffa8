"""A short soak through the real server (bench/soak.py's code): bounded graph, no drift, no lost frames, flat memory."""

from __future__ import annotations

import asyncio
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[3]
SOAK_MINUTES = 3.0  # past the first mel rebase (120 s), so the long-stream path is soaked too
RSS_BOUND_MB = 64.0
"""Loose on purpose: in three minutes the growth after the one-minute warm-up still holds one-time costs (the
mel buffers growing until their first rebase at 120 s, allocator arenas of the engine thread, torch's caches)
and allocator noise of a few MB; `bench/soak.py` (two hours) is what checks the 20 MB target."""


def soak_module() -> ModuleType:
    """bench/soak.py (bench/ is not a package), imported by path."""
    if "choreo_bench_soak" not in sys.modules:
        spec = importlib.util.spec_from_file_location("choreo_bench_soak", REPO / "bench" / "soak.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["choreo_bench_soak"] = module
        spec.loader.exec_module(module)
    return sys.modules["choreo_bench_soak"]


async def test_minutes_of_music_keep_the_graph_bounded_and_lose_nothing(server_loaded, timeout):
    soak = soak_module()
    from stream.storage.audio_io import load_audio

    song = load_audio(soak.BUNDLED_SONG, server_loaded.library.rates.sample_rate)  # 61 s, looped
    rows: list[dict] = []
    cfg = soak.SoakConfig(minutes=SOAK_MINUTES, sample_every_s=30.0, warmup_s=60.0)
    report = await asyncio.wait_for(soak.run_soak(server_loaded, cfg, song, rows.append), 30 * timeout)
    k = cfg.engine.k
    assert report["k"] == k and report["limit_4k"] == 4 * k
    assert report["steps"] == SOAK_MINUTES * 60 + 1  # a node per second, and at latency 0 one past the end
    assert report["max_graph_nodes"] <= 4 * k and report["max_candidates"] <= 4 * k
    assert all(r["graph_nodes_max"] <= 4 * k for r in rows if r["event"] == "sample")
    assert report["music_s"] == SOAK_MINUTES * 60 and report["max_drift_samples"] == 0  # exactly
    assert report["frames"] == report["frames_expected"] == {str(f): int(SOAK_MINUTES * 60 * f) for f in (20, 30, 60)}
    assert report["frames_lost"] == {"20": 0, "30": 0, "60": 0} and report["frames_dropped"] == 0
    assert report["bad_t"] == {"20": 0, "30": 0, "60": 0} and report["final_states"] == ["ended"] * 3
    assert len([r for r in rows if r["event"] == "sample"]) >= 5
    assert report["rss_growth_mb"] < RSS_BOUND_MB
