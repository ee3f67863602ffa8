"""Numpy inference of S_m, B_m and T_m reproduces the torch modules' eval-mode outputs (random and shipped models)."""

import math

import numpy as np
import pytest
import torch
from conftest import music_of, random_bundle

from engine.errors import CheckpointError
from engine.models import numpy_layers as L
from engine.models.numpy_infer import MusicModels

RTOL = 1e-4


def close(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference relative to the largest magnitude."""
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-12))


@pytest.fixture(scope="module")
def perturbed(tiny_library):
    """Random quick-sized models whose BatchNorm statistics are not the identity (so folding them is tested)."""
    b = random_bundle(tiny_library, seed=3)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for m in b.modules().values():
            for name, buf in m.named_buffers():
                if name.endswith("running_mean"):
                    buf.copy_(torch.randn(buf.shape, generator=g) * 0.3)
                elif name.endswith("running_var"):
                    buf.copy_(torch.rand(buf.shape, generator=g) + 0.5)
            for name, p in m.named_parameters():
                if name.endswith(".weight") and p.ndim == 1:  # norm gains
                    p.copy_(torch.rand(p.shape, generator=g) + 0.5)
    return b


def windows(lib, n: int, seed: int) -> np.ndarray:
    """n real 4-s mel windows of the library (dB) and n random ones."""
    rng = np.random.default_rng(seed)
    r = lib.rates
    clips = rng.choice(np.flatnonzero(lib.clip_has_music), n)
    real = np.stack([lib.clip_mel(int(c))[s: s + r.window_mel] for c, s in
                     zip(clips, rng.integers(0, r.clip_mel - r.window_mel, n), strict=True)]).astype(np.float32)
    noise = rng.normal(-40.0, 15.0, real.shape).astype(np.float32)
    return np.concatenate([real, noise])


@pytest.mark.parametrize("which", ["perturbed", "trained_models"])
def test_numpy_matches_torch(which, request, tiny_library) -> None:
    bundle = request.getfixturevalue(which)
    music = music_of(bundle)
    mel = windows(tiny_library, 6, seed=1)
    s_t, b_t = bundle.music_style_and_beats(mel)
    s_n, b_n = music.music_style_and_beats(mel)
    assert s_n.shape == s_t.shape and s_n.dtype == np.float32
    assert close(s_n, s_t) < RTOL and close(b_n, b_t) < RTOL
    d_t, d_n = bundle.music_density(mel), music.music_density(mel)
    assert d_n.shape == d_t.shape and close(d_n, d_t) < RTOL
    assert (d_n >= 0).all()
    # one window at a time (as per hop) gives the same numbers as a batch
    one = np.concatenate([music.music_density(mel[i: i + 1]) for i in range(len(mel))])
    np.testing.assert_allclose(one, d_n, rtol=1e-5, atol=1e-6)


def test_erf_and_gelu_are_exact_enough() -> None:
    x = np.linspace(-7.0, 7.0, 20001)
    ref = np.array([math.erf(v) for v in x])
    assert np.abs(L.erf(x) - ref).max() < 1.2e-7
    xs = np.random.default_rng(0).normal(0, 3, 1000).astype(np.float32)
    ref_gelu = torch.nn.functional.gelu(torch.from_numpy(xs)).numpy()
    np.testing.assert_allclose(L.gelu(xs), ref_gelu, rtol=1e-6, atol=1e-6)
    big = np.array([-30.0, -5.0, 0.0, 5.0, 19.0, 21.0, 60.0], np.float32)
    np.testing.assert_allclose(L.softplus(big), torch.nn.functional.softplus(torch.from_numpy(big)).numpy(),
                               rtol=1e-6)


def test_strict_loading(perturbed) -> None:
    cks = perturbed.to_checkpoints({})
    style, tempo = cks["style"], cks["tempo"]
    MusicModels.from_checkpoints(style, tempo)  # the motion side's modules are ignored
    missing = {**style, "state": {**style["state"], "music_style": {
        k: v for k, v in style["state"]["music_style"].items() if k != "out.bias"}}}
    with pytest.raises(CheckpointError, match="lacks.*out.bias"):
        MusicModels.from_checkpoints(missing, tempo)
    extra = {**tempo, "state": {**tempo["state"], "music_tempo": {
        **tempo["state"]["music_tempo"], "surplus": torch.zeros(3)}}}
    with pytest.raises(CheckpointError, match="unexpected arrays.*surplus"):
        MusicModels.from_checkpoints(style, extra)
    sd = dict(tempo["state"]["music_tempo"])
    sd["pos"] = torch.zeros(1, 7, sd["pos"].shape[2])
    with pytest.raises(CheckpointError, match="pos has shape"):
        MusicModels.from_checkpoints(style, {**tempo, "state": {**tempo["state"], "music_tempo": sd}})
    with pytest.raises(CheckpointError, match="format version"):
        MusicModels.from_checkpoints({**style, "format_version": 99}, tempo)
    with pytest.raises(CheckpointError, match="not a tempo checkpoint"):
        MusicModels.from_checkpoints(style, style)
    # a pair of two runs: T_m would run on the style run's normalisation
    with pytest.raises(CheckpointError, match="different training runs"):
        MusicModels.from_checkpoints(style, {**tempo, "fingerprint": "another-library"})
    norm = {**tempo["norm"], "mel_mean": tempo["norm"]["mel_mean"] + 1.0}
    with pytest.raises(CheckpointError, match="different training runs"):
        MusicModels.from_checkpoints(style, {**tempo, "norm": norm})
