"""Training the listener's classifier: labelled feature frames of streams built from music, speech and room
sounds (each after a lead-in of another sound, as a live stream has them), and the fit of its heads."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch

from ..config import RATES, Rates
from ..evaluation.soundscape import QUIET_KINDS, at_db, quiet_sound, rms_db, staccato, vary_speech
from ..models.listen import CLASSES, MUSIC, QUIET, SPEECH, ListenerHead, ListenerModel
from ..music.features import LogMel
from ..music.listen_features import FEATURE_NAMES, ListenFeatures, ready_s

log = logging.getLogger(__name__)

HEAD_READY_S = (0.0, 0.3, 0.6, 1.0, 1.5, 2.5, 3.0)
"""A head per age of the current sound: each judges on every feature defined by then."""
LEFT_OUT = ("high",)  # computed, not used: it made a low-passed fan look like music


def default_heads(ready: Sequence[float] = HEAD_READY_S) -> tuple[tuple[str, ...], ...]:
    """The features of each head: those defined once the current sound has lasted ``ready`` seconds."""
    return tuple(tuple(f for f in FEATURE_NAMES if ready_s(f) <= r + 1e-9 and f not in LEFT_OUT) for r in ready)


HEADS = default_heads()
"""The default heads, shortest windows first (each a superset of the one before)."""


@dataclass(frozen=True)
class ListenTrainConfig:
    """What the classifier is trained on and how."""

    seed: int = 0
    music_segments: int = 3  # stretches of each piece of music ...
    music_segment_s: float = 25.0  # ... this long, spread over it
    music_opening: bool = True  # the first stretch is the piece's opening: a live stream hears a song from its start,
    # and an intro (a lone synth, a filtered loop, stop-time hits) sounds like no stretch from inside the song
    music_staccato: int = 1  # more stretches of each piece played staccato (soundscape.staccato): a song's sparse
    # bars, stabs and percussion breaks have speech's gaps, but on a beat (bench/bench_listen.py, leave-one-out: songs
    # within 10 % idle 49 -> 51 of 56 at latency 0; a gate of 25-50 % and 20-40 dB let keyboard clicks dance)
    staccato_duty: tuple[float, float] = (0.4, 0.7)  # the share of each beat the gate is open (drawn per stretch)
    staccato_depth_db: tuple[float, float] = (15.0, 30.0)  # how far it closes
    speech_variants: int = 40  # vary_speech variants of each speech recording ...
    speech_seconds: float = 16.0  # ... the re-spliced ones this long
    quiet_seconds: float = 12.0
    quiet_levels: tuple[float, ...] = (-80.0, -65.0, -50.0, -35.0, -20.0, -10.0)  # dBFS of each quiet sound
    lead_in: tuple[float, float, float] = (0.45, 0.3, 0.1)  # chance of a quiet, another class's, a louder quiet lead-in
    warm_s: float = 1.0  # frames this soon after a stream starts are left out (no floor yet)
    settle_s: float = 0.2  # frames this soon after a change of sound are left out (they still hear the last one)
    l2: float = 1e-3  # weight decay of the fit
    steps: int = 100  # LBFGS iterations
    hidden: int = 16  # hidden units of each head (0: logistic; bench_listen leave-one-out, songs within 10 % idle at
    # latency 0 / full: 51 / 54 of 56 with logistic heads, 55 / 55 with 16 units and the HMM costs chosen for them)
    heads: tuple[tuple[str, ...], ...] = HEADS


@dataclass
class FeatureBank:
    """Feature frames per stream: name -> X (n, F) with a class index per frame; ``groups`` names what must be
    left out together (a song with everything built from it, a speech recording with its variants)."""

    frames: dict[str, np.ndarray] = field(default_factory=dict)
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    groups: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def add(self, name: str, x: np.ndarray, y: np.ndarray, groups: Sequence[str]) -> None:
        self.frames[name], self.labels[name], self.groups[name] = x, np.asarray(y, np.int64), tuple(groups)

    def arrays(self, leave_out: Sequence[str] = ()) -> tuple[np.ndarray, np.ndarray]:
        """(X (n, F), y (n,)) of every stream none of whose groups is in ``leave_out``."""
        out = set(leave_out)
        keys = [k for k in self.frames if not out.intersection(self.groups[k])]
        if not keys:
            return np.zeros((0, len(FEATURE_NAMES))), np.zeros(0, np.int64)
        return np.concatenate([self.frames[k] for k in keys]), np.concatenate([self.labels[k] for k in keys])


def features_of(audio: np.ndarray, rates: Rates = RATES, logmel: LogMel | None = None) -> np.ndarray:
    """(n, F) listener features of mono ``audio`` at the engine rate (as a stream would compute them)."""
    mel = (logmel or LogMel(rates)).offline(np.asarray(audio, np.float32))
    return ListenFeatures(rates).feed(mel)


@dataclass(frozen=True)
class _Piece:
    audio: np.ndarray
    label: int
    groups: tuple[str, ...]


def build_bank(music: Mapping[str, np.ndarray], speech: Mapping[str, np.ndarray],
               cfg: ListenTrainConfig = ListenTrainConfig(), rates: Rates = RATES,
               progress: Callable[[int, int, str], None] | None = None) -> FeatureBank:
    """Streams of: ``music_segments`` stretches of every piece of ``music`` (group: its name; the first its opening
    with ``music_opening``), ``speech_variants``
    variants of each speech recording (group ``speech:<name>``), and every QUIET_KINDS sound at each of
    ``quiet_levels`` (group ``quiet:<kind>``; babble is built from each speech recording). Each stream starts with
    a lead-in (a quiet room, a stretch of another class, the same quiet softer, or nothing), labelled as what it
    is; its groups join the stream's. Audio: (n,) mono at the engine rate."""
    rng = np.random.default_rng(cfg.seed)
    sr = rates.sample_rate
    items: list[tuple[str, Callable[[], _Piece]]] = []

    def music_piece(y: np.ndarray, at: int, seg: int, name: str, gated: bool = False) -> _Piece:
        z = y[at: at + seg]
        if gated:
            z = staccato(z, rng, sr, cfg.staccato_duty, cfg.staccato_depth_db)
        return _Piece(at_db(z, rng.uniform(-30.0, -8.0)), MUSIC, (name,))

    def speech_piece(y: np.ndarray, v: int, name: str) -> _Piece:
        return _Piece(vary_speech(y, rng, v, sr, cfg.speech_seconds), SPEECH, (f"speech:{name}",))

    def quiet_piece(kind: str, db: float, voices: np.ndarray | None, groups: tuple[str, ...]) -> _Piece:
        return _Piece(quiet_sound(kind, cfg.quiet_seconds, rng, db, voices, sr), QUIET, groups)

    for name, y in music.items():
        seg = min(int(cfg.music_segment_s * sr), y.shape[0])
        for j in range(cfg.music_segments):
            hi = max(y.shape[0] - seg, 0)
            at = int(hi * (j + rng.uniform(0.2, 0.8)) / cfg.music_segments)
            if j == 0 and cfg.music_opening:
                at = 0
            items.append((f"{name}@{j}", partial(music_piece, y, at, seg, name)))
        for j in range(cfg.music_staccato):
            at = int(rng.integers(0, max(y.shape[0] - seg, 0) + 1))
            items.append((f"{name}@staccato{j}", partial(music_piece, y, at, seg, name, True)))
    for name, y in speech.items():
        for v in range(cfg.speech_variants):
            items.append((f"{name}#{v}", partial(speech_piece, y, v, name)))
    for kind in QUIET_KINDS:
        sources: list[tuple[str, np.ndarray | None]] = [(n, np.asarray(y, np.float32)) for n, y in speech.items()] \
            if kind == "babble" else [("", None)]
        for src, voices in sources:
            for db in cfg.quiet_levels:
                groups = (f"quiet:{kind}",) + ((f"speech:{src}",) if src else ())
                label = f"{kind}{'/' + src if src else ''}@{db:g}"
                items.append((label, partial(quiet_piece, kind, db, voices, groups)))
    others = {MUSIC: [n for n in music], SPEECH: [n for n in speech]}
    bank = FeatureBank()
    logmel = LogMel(rates)
    for i, (name, make) in enumerate(items):
        if progress is not None:
            progress(i, len(items), name)
        piece = make()
        lead = _lead_in(piece, music, speech, others, cfg, rng, sr)
        parts = [p for p in (lead, piece) if p is not None]
        audio = np.concatenate([p.audio for p in parts])
        x = features_of(audio, rates, logmel)
        t = (np.arange(x.shape[0]) + 1) / (rates.mel_fps / 6)
        ends = np.cumsum([p.audio.shape[0] for p in parts]) / sr
        part = np.minimum(np.searchsorted(ends, t, side="left"), len(parts) - 1)
        y = np.array([parts[j].label for j in part], np.int64)
        starts = np.concatenate([[0.0], ends[:-1]])[part]
        keep = (t >= cfg.warm_s) & ((t - starts >= cfg.settle_s) | (part == 0))
        bank.add(name, x[keep], y[keep], tuple(dict.fromkeys(g for p in parts for g in p.groups)))
    if progress is not None:
        progress(len(items), len(items), "done")
    return bank


def _lead_in(piece: _Piece, music: Mapping[str, np.ndarray], speech: Mapping[str, np.ndarray],
             others: dict[int, list[str]], cfg: ListenTrainConfig, rng: np.random.Generator, sr: int) -> _Piece | None:
    """What plays before ``piece``: a quiet room 25-50 dB below it, a few seconds of another class (music before
    speech or quiet, speech before music or quiet), the same quiet sound 10-30 dB softer (a gain change), or nothing."""
    u = rng.uniform()
    q, o, g = cfg.lead_in
    level = rms_db(piece.audio)
    if u < q:
        kind = str(rng.choice(["room", "white", "pink", "hvac", "hum", "silence"]))
        return _Piece(quiet_sound(kind, rng.uniform(1.5, 4.0), rng, max(level, -75.0) - rng.uniform(25.0, 50.0),
                                  sr=sr), QUIET, ())
    if u < q + o:
        label = MUSIC if piece.label != MUSIC and (piece.label == SPEECH or rng.uniform() < 0.5) else SPEECH
        names = others[label]
        if not names:
            return None
        name = names[int(rng.integers(0, len(names)))]
        secs = rng.uniform(3.0, 8.0)
        if label == MUSIC:
            y = music[name]
            at = int(rng.integers(0, max(y.shape[0] - int(secs * sr), 1)))
            return _Piece(at_db(y[at: at + int(secs * sr)], level + rng.uniform(-6.0, 6.0)), MUSIC, (name,))
        z = vary_speech(speech[name], rng, int(rng.integers(0, 1000)), sr, secs)
        return _Piece(at_db(z, level + rng.uniform(-6.0, 6.0)), SPEECH, (f"speech:{name}",))
    if u < q + o + g and piece.label == QUIET and level > -190:
        return _Piece(at_db(piece.audio[: int(rng.uniform(2.0, 4.0) * sr)], level - rng.uniform(10.0, 30.0)),
                      QUIET, ())
    return None


def fit_listener(x: np.ndarray, y: np.ndarray, cfg: ListenTrainConfig = ListenTrainConfig(),
                 meta: dict[str, object] | None = None) -> ListenerModel:
    """One multinomial logistic head per ``cfg.heads``, each fit on the frames where its features are defined,
    each class weighted equally (so its outputs are likelihood ratios against a flat prior), with weight decay
    ``l2``; deterministic (LBFGS, full batch)."""
    if x.shape[0] == 0 or len(set(y.tolist())) < len(CLASSES):
        raise ValueError("the listener needs frames of every class (music, speech, quiet) to train on")
    heads, accs = [], []
    for cols in cfg.heads:
        idx = [FEATURE_NAMES.index(c) for c in cols]
        ok = np.isfinite(x[:, idx]).all(axis=1)
        if len(set(y[ok].tolist())) < len(CLASSES):
            raise ValueError(f"no frames of every class for the head on {cols}")
        head, acc = _fit_head(x[ok][:, idx], y[ok], cols, cfg)
        heads.append(head)
        accs.append(round(acc, 4))
    counts = np.bincount(y, minlength=len(CLASSES))
    log.info("listener fit on %d frames: balanced training accuracy per head %s", x.shape[0], accs)
    return ListenerModel(tuple(heads), FEATURE_NAMES, {"frames": int(x.shape[0]), "per_class": counts.tolist(),
                                                       "train_accuracy": accs, **(meta or {})})


def _fit_head(x: np.ndarray, y: np.ndarray, cols: tuple[str, ...],
              cfg: ListenTrainConfig) -> tuple[ListenerHead, float]:
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), 1e-6)
    z = torch.from_numpy((x - mean) / std)
    t = torch.from_numpy(y)
    counts = np.bincount(y, minlength=len(CLASSES)).astype(np.float64)
    w = torch.from_numpy((counts.sum() / (len(CLASSES) * counts))[y])
    gen = torch.Generator().manual_seed(cfg.seed)
    f, h = x.shape[1], cfg.hidden
    params: dict[str, torch.Tensor] = {}
    if h:
        params["w1"] = (torch.randn(h, f, generator=gen, dtype=torch.float64) / np.sqrt(f)).requires_grad_()
        params["b1"] = torch.zeros(h, dtype=torch.float64, requires_grad=True)
    params["weight"] = torch.zeros(len(CLASSES), h or f, dtype=torch.float64, requires_grad=True)
    params["bias"] = torch.zeros(len(CLASSES), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS(list(params.values()), max_iter=cfg.steps, line_search_fn="strong_wolfe")

    def logits() -> torch.Tensor:
        a = torch.tanh(z @ params["w1"].T + params["b1"]) if h else z
        return a @ params["weight"].T + params["bias"]

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = (torch.nn.functional.cross_entropy(logits(), t, reduction="none") * w).sum() / w.sum()
        loss = loss + cfg.l2 * sum((p ** 2).sum() for k, p in params.items() if k in ("weight", "w1"))
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        acc = float((logits().argmax(dim=1) == t).double().mul(w).sum() / w.sum())
    arrays = {k: p.detach().numpy().copy() for k, p in params.items()}
    return ListenerHead(cols, mean, std, **arrays), acc
