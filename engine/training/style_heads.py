"""Fitting the music's style heads (engine.models.style_heads) on songs: per-hop inputs, the fit, leave-one-out."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..choreography.styles import BALLROOM, AutoConfig, AutoFamily, GenreChoice
from ..config import RATES, EngineConfig, Rates
from ..models.bundle import ModelBundle
from ..models.numpy_infer import MusicModels
from ..models.style_heads import BALLROOM_GENRES, StyleHeads, style_digest
from ..music.streaming import MelWindows, MusicTracker
from ..music.style_features import style_features

log = logging.getLogger(__name__)
STREET_LABEL = "street"
"""The label of a song without ballroom dance (the street family)."""


@dataclass(frozen=True)
class StyleHeadsConfig:
    """The fit: weight decay ``l2`` on the weighted mean log loss (every song weighs the same, then every class),
    LBFGS iterations."""

    l2: float = 3e-3
    steps: int = 300


@dataclass(frozen=True)
class SongInputs:
    """One song's per-hop inputs, as the engine computes them at full latency: s_m (n, S), features (n, F)."""

    label: str  # a ballroom genre or STREET_LABEL
    s_m: np.ndarray
    feats: np.ndarray


def song_inputs(mel: np.ndarray, models: ModelBundle | MusicModels, label: str, rates: Rates = RATES,
                batch: int = 64) -> SongInputs:
    """The inputs of every hop of a song's mel (F, 96) dB as `choreograph dance` computes them (full latency: each
    window's beat tracker has heard up to the window's end; the last windows are padded as at the end of a
    stream)."""
    fps = rates.hop_seconds * rates.mel_fps
    wins = MelWindows(rates)
    wins.extend(np.asarray(mel, np.float32))
    tracker = MusicTracker(rates)
    n = max(1, -(-mel.shape[0] // fps))
    windows, feats = [], []
    for t in range(n):
        if (t * rates.hop_seconds + rates.window_seconds) * rates.mel_fps > mel.shape[0]:
            wins.close()
        cue = tracker.cue(wins, t)
        w = wins.window(t)
        windows.append(w)
        feats.append(style_features(w, cue, rates))
    win = np.stack(windows)
    s_m = np.concatenate([models.music_style_and_beats(win[i: i + batch])[0] for i in range(0, n, batch)])
    return SongInputs(label, s_m.astype(np.float64), np.stack(feats))


def _fit(x: np.ndarray, y: np.ndarray, w: np.ndarray, n_out: int, cfg: StyleHeadsConfig
         ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted multinomial logistic regression on z-scored x: weight (n_out, D), bias (n_out,) (deterministic)."""
    z = torch.from_numpy(x)
    t = torch.from_numpy(y.astype(np.int64))
    wt = torch.from_numpy(w / w.mean())
    weight = torch.zeros(n_out, x.shape[1], dtype=torch.float64, requires_grad=True)
    bias = torch.zeros(n_out, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([weight, bias], max_iter=cfg.steps, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = (torch.nn.functional.cross_entropy(z @ weight.T + bias, t, reduction="none") * wt).mean()
        loss = loss + cfg.l2 * (weight ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return weight.detach().numpy().copy(), bias.detach().numpy().copy()


def _weights(groups: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Every song the same total weight, then every class the same total weight."""
    w = np.zeros(y.shape[0])
    for g in np.unique(groups):
        m = groups == g
        w[m] = 1.0 / m.sum()
    for c in np.unique(y):
        m = y == c
        w[m] /= w[m].sum()
    return w


def _s_m_digest(models: ModelBundle | MusicModels | None) -> str:
    """style_digest of the S_m the heads read: the torch bundle's module, or the digest the numpy models carry."""
    if models is None:
        return ""
    if isinstance(models, ModelBundle):
        return style_digest(models.music_style)
    return models.s_m_digest


def fit_style_heads(songs: Mapping[str, SongInputs], models: ModelBundle | MusicModels | None = None,
                    cfg: StyleHeadsConfig = StyleHeadsConfig(), meta: dict[str, object] | None = None) -> StyleHeads:
    """Both heads on ``songs``: the family head on all (street against the ballroom genres), the genre head on the
    ballroom songs (its classes: the ballroom genres with a song). ValueError without a song of each family."""
    names = sorted(songs)
    labels = [songs[n].label for n in names]
    if STREET_LABEL not in labels or not set(labels) & set(BALLROOM_GENRES):
        raise ValueError("the style heads need songs of both families (street and at least one ballroom genre)")
    if unknown := set(labels) - {STREET_LABEL, *BALLROOM_GENRES}:
        raise ValueError(f"unknown labels {sorted(unknown)}")
    x = np.concatenate([np.concatenate([songs[n].s_m, songs[n].feats], axis=1) for n in names])
    groups = np.concatenate([np.full(songs[n].s_m.shape[0], i) for i, n in enumerate(names)])
    lab = np.concatenate([np.full(songs[n].s_m.shape[0], songs[n].label, dtype=object) for n in names])
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), 1e-6)
    z = (x - mean) / std
    street = (lab == STREET_LABEL).astype(np.int64)
    fw, fb = _fit(z, street, _weights(groups, street), 2, cfg)
    genres = tuple(g for g in BALLROOM_GENRES if g in set(labels))
    ball = lab != STREET_LABEL
    gy = np.array([genres.index(g) for g in lab[ball]], np.int64)
    gw, gb = _fit(z[ball], gy, _weights(groups[ball], gy), len(genres), cfg)
    digest = _s_m_digest(models)
    info = {"songs": names, "labels": dict(zip(names, labels, strict=True)), "hops": int(x.shape[0]),
            "l2": cfg.l2, **(meta or {})}
    log.info("style heads fit on %d songs (%d hops): genres %s", len(names), x.shape[0], genres)
    return StyleHeads(genres, mean, std, fw[1] - fw[0], float(fb[1] - fb[0]), gw, gb, digest, meta=info)


def leave_one_out(songs: Mapping[str, SongInputs], names: Sequence[str],
                  models: ModelBundle | MusicModels | None = None,
                  cfg: StyleHeadsConfig = StyleHeadsConfig(),
                  progress: Callable[[int, int, str], None] | None = None) -> dict[str, StyleHeads]:
    """For each of ``names``: the heads fit on every other song."""
    out = {}
    for i, n in enumerate(names):
        if progress is not None:
            progress(i, len(names), n)
        out[n] = fit_style_heads({k: v for k, v in songs.items() if k != n}, models, cfg)
    return out


def replay(heads: StyleHeads, song: SongInputs, cfg: EngineConfig | None = None,
           available: Sequence[str] = BALLROOM_GENRES) -> tuple[list[str], list[str | None]]:
    """The family and the ballroom genre (None on street hops) per hop of a song, decided from its inputs by the
    engine's own decisions (``AutoFamily`` with the heads, ``GenreChoice``) under ``cfg``'s settings: what `auto`
    would choose, without dancing it."""
    cfg = cfg or EngineConfig()
    empty = np.zeros((0, song.s_m.shape[1]))
    auto = AutoFamily(empty, np.zeros(0, np.int64), np.zeros(0),
                      AutoConfig(tau_hops=cfg.auto_tau_hops, hysteresis=cfg.auto_head_hysteresis,
                                 clip=cfg.auto_head_clip), heads=heads)
    choice = GenreChoice(heads, set(available), cfg.genre_tau_hops, cfg.genre_margin)
    fams: list[str] = []
    genres: list[str | None] = []
    for s, f in zip(song.s_m, song.feats, strict=True):
        fam = auto.decide(s, 0.0, 0.0, f[None])
        fams.append(fam)
        genres.append(choice.decide(s[None], f[None]) if fam == BALLROOM else None)
        if fam != BALLROOM:
            choice.reset()
    return fams, genres


def own_share(label: str, fams: Sequence[str], genres: Sequence[str | None]) -> float:
    """What a ``replay`` got right for a song labelled ``label``: the share of its hops in the street family (a
    street song) or in its own ballroom genre (a ballroom song)."""
    return float(np.mean([f == "street" for f in fams] if label == STREET_LABEL else [g == label for g in genres]))
