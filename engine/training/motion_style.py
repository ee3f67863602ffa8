"""Training S_d further on its own: a stronger genre term, with S_m, B_m and the T modules frozen."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..choreography.library import Library
from ..models.bundle import ModelBundle
from .data import Norm, Split, WindowSampler
from .loops import TrainConfig, style_batch, style_stage_losses

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MotionStyleTuneConfig:
    """The schedule of ``tune_motion_style``: 800 AdamW steps at 1e-3, the genre term at 8 times eq. (1)'s contrastive
    term (the run measured in docs/styles.md; the embedded models do not use it)."""

    steps: int = 800
    lr: float = 1e-3
    genre_weight: float = 8.0  # the supervised genre term's weight (loops.TrainConfig.lambda_genre is 1 in train)
    genre_batch: int = 64  # windows of every training performance per step, for the genre term
    pair_batch: int = 32  # paired music-motion windows per step, for eq. (1)'s terms against the frozen S_m
    seed: int = 0
    threads: int = 2
    log_every: int = 50  # steps per history row

    def __post_init__(self) -> None:
        if self.steps < 1 or self.lr <= 0 or self.genre_weight < 0 or min(self.genre_batch, self.pair_batch) < 2 \
                or self.log_every < 1:
            raise ValueError("motion style tuning: steps >= 1, lr > 0, genre_weight >= 0, batches >= 2, log_every >= 1")


def tune_motion_style(bundle: ModelBundle, lib: Library, split: Split,
                      cfg: MotionStyleTuneConfig = MotionStyleTuneConfig(),
                      progress: Callable[[int, int], None] | None = None) -> list[dict[str, float]]:
    """Train ``bundle.motion_style`` (S_d) in place on ``lib``'s training performances (``split.train``; the
    held-out ones are never sampled): eq. (1)'s pull, in-batch contrastive and variance terms against the frozen
    S_m on paired windows, plus ``genre_weight`` times the supervised genre term (``loops.genre_loss``) on windows
    of every training performance, with or without music: the style stage's batch and losses
    (``loops.style_batch``, ``loops.style_stage_losses``) with S_d alone trained. S_m, B_m, the T modules and the
    normalisation are not touched, so the style heads (which read S_m) and the tempo-density models stay valid.
    Deterministic given ``cfg.seed``. Returns the mean losses per ``log_every`` steps."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    where = {n: i for i, n in enumerate(lib.names)}
    train = [where[n] for n in split.train if n in where]
    if not train:
        raise ValueError("motion style tuning: none of the split's training performances is in the library")
    norm = Norm.from_tensors(bundle.norm)
    pairs = WindowSampler(lib, train, norm)
    every = WindowSampler(lib, train, norm, with_music=False)
    base = TrainConfig()
    models = {"music_style": bundle.music_style, "motion_style": bundle.motion_style, "beat_head": bundle.beat_head}
    frozen = [p for k in ("music_style", "beat_head") for p in models[k].parameters()]
    was = [p.requires_grad for p in frozen]
    for p in frozen:
        p.requires_grad_(False)
    for k in ("music_style", "beat_head"):
        models[k].eval()
    sd = models["motion_style"]
    opt = torch.optim.AdamW(sd.parameters(), lr=cfg.lr, weight_decay=base.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    w = lib.rates.window_frames
    history: list[dict[str, float]] = []
    sums: dict[str, float] = {}
    try:
        sd.train()
        for step in range(1, cfg.steps + 1):
            # B_m's beat term is in the total too; it reads only the frozen S_m, so it sends S_d no gradient
            out = style_stage_losses(models, style_batch(pairs, every, rng, cfg.pair_batch, cfg.genre_batch, w, True),
                                     base, cfg.genre_weight)
            opt.zero_grad()
            out["loss"].backward()
            torch.nn.utils.clip_grad_norm_(sd.parameters(), 5.0)
            opt.step()
            for k in ("loss", "pull", "nce", "genre"):
                sums[k] = sums.get(k, 0.0) + float(out[k].detach())
            if step % cfg.log_every == 0 or step == cfg.steps:
                n = step - (history[-1]["step"] if history else 0)
                history.append({"step": step, **{k: round(v / n, 5) for k, v in sums.items()}})
                log.info("S_d tuning step %d/%d: %s", step, cfg.steps, history[-1])
                sums = {}
            if progress is not None:
                progress(step, cfg.steps)
    finally:
        sd.eval()
        for p, r in zip(frozen, was, strict=True):
            p.requires_grad_(r)
    return history
