"""Training loops for the three stages (S_m/S_d/B_m; T_d/T'_d; T_m with T_d frozen), seeded per epoch."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..choreography.library import Library
from ..models.config import StyleConfig, TempoConfig
from ..models.style import BeatHead, MotionStyle, MusicStyle
from ..models.tempo import MotionTempo, MotionTempoDecoder, MusicTempo
from ..models.warper import beat_curve, random_time_map, sample_frames
from ..music.features import batch_speed
from .data import Norm, Split, WindowSampler, compute_norm

log = logging.getLogger(__name__)

STAGES = ("style", "motion_tempo", "music_tempo")


@dataclass(frozen=True)
class TrainConfig:
    """Schedule and loss weights. ``quick()`` is the tiny configuration the tests use."""

    epochs: dict[str, int] = field(default_factory=lambda: {"style": 16, "motion_tempo": 15, "music_tempo": 25})
    steps_per_epoch: int = 40
    val_batches: int = 4
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lambda_cs: float = 0.3  # eq. (1) pull-together weight (at 1.0 the style space sat collapsed for 8 of 16 epochs)
    lambda_b: float = 0.1  # eq. (1) beat-count weight
    lambda_nce: float = 1.0  # in-batch contrastive term (keeps the style space informative)
    lambda_var: float = 1.0  # variance hinge per dimension (against collapse)
    nce_temperature: float = 8.0  # on squared Euclidean distances
    lambda_cm: float = 0.1  # eq. (2) content-consistency weight
    lambda_beat: float = 4.0  # anchors T_d's density to the motion beats (a curve of bumps at each beat)
    lambda_music_beat: float = 8.0  # anchors T_m's density to the music's beats (see MODEL_CARD.md)
    lambda_genre: float = 1.0  # supervised contrastive term on S_d over all motion (with and without music)
    seed: int = 0
    threads: int = 2
    style: StyleConfig = StyleConfig()
    tempo: TempoConfig = TempoConfig()

    @staticmethod
    def quick(seed: int = 0) -> TrainConfig:
        return TrainConfig(
            epochs={"style": 3, "motion_tempo": 3, "music_tempo": 3},
            steps_per_epoch=4,
            val_batches=1,
            batch=8,
            lr=2e-3,
            seed=seed,
            style=StyleConfig(music_channels=(4, 8, 8, 8), motion_channels=(8, 8, 8, 8), gru_hidden=16, beat_hidden=16),
            tempo=TempoConfig(d_model=32, n_heads=2, conv_channels=32, hidden=64, content_dim=32),
        )

    def to_json(self) -> dict[str, Any]:
        from ..models.config import config_to_dict

        d = {k: v for k, v in self.__dict__.items() if k not in ("style", "tempo")}
        d["style"] = config_to_dict(self.style)
        d["tempo"] = config_to_dict(self.tempo)
        return d


def build_models(lib: Library, cfg: TrainConfig) -> dict[str, nn.Module]:
    adj = torch.from_numpy(lib.skeleton.adjacency())
    j = lib.skeleton.n_joints
    r = lib.rates
    return {
        "music_style": MusicStyle(cfg.style, r.n_mels),
        "motion_style": MotionStyle(cfg.style, adj),
        "beat_head": BeatHead(cfg.style),
        "motion_tempo": MotionTempo(cfg.tempo, j, r.clip_frames),
        "motion_decoder": MotionTempoDecoder(cfg.tempo, j, r.clip_frames),
        "music_tempo": MusicTempo(cfg.tempo, r.n_mels, r.window_frames, r.mel_per_motion),
    }


STAGE_MODULES = {
    "style": ("music_style", "motion_style", "beat_head"),
    "motion_tempo": ("motion_tempo", "motion_decoder"),
    "music_tempo": ("music_tempo",),
}


def style_losses(
    models: dict[str, nn.Module], mel: torch.Tensor, motion: torch.Tensor, n_beats: torch.Tensor, cfg: TrainConfig
) -> dict[str, torch.Tensor]:
    s_m = models["music_style"](mel[:, None])
    s_d = models["motion_style"](motion)
    pred = models["beat_head"](s_m)
    pull = (s_m - s_d).norm(dim=1).mean()
    beat = (pred - n_beats).abs().mean()
    d2 = torch.cdist(s_m, s_d).pow(2)
    logits = -d2 / cfg.nce_temperature
    target = torch.arange(s_m.shape[0])
    nce = 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))
    var = F.relu(1.0 - s_m.std(0)).mean() + F.relu(1.0 - s_d.std(0)).mean()
    total = cfg.lambda_cs * pull + cfg.lambda_b * beat + cfg.lambda_nce * nce + cfg.lambda_var * var
    return {"loss": total, "pull": pull, "beat": beat, "nce": nce, "var": var}


def genre_loss(models: dict[str, nn.Module], motion: torch.Tensor, genres: torch.Tensor,
               cfg: TrainConfig) -> torch.Tensor:
    """Supervised contrastive loss on S_d (Khosla et al. 2020) over windows of every source: windows of one
    genre are each other's positives, on negative squared distances (the selector's metric). It is how
    motion without music (AIST++) gets a place in the style space the pairs define."""
    s_d = models["motion_style"](motion)
    logits = -torch.cdist(s_d, s_d).pow(2) / cfg.nce_temperature
    n = s_d.shape[0]
    eye = torch.eye(n, dtype=torch.bool)
    logits = logits.masked_fill(eye, -1e9)
    pos = (genres[:, None] == genres[None, :]) & ~eye
    logp = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    has = pos.any(dim=1)
    if not bool(has.any()):
        return s_d.sum() * 0.0
    per = -(logp * pos).sum(dim=1)[has] / pos.sum(dim=1)[has]
    return per.mean()


def style_batch(pairs: WindowSampler, every: WindowSampler, rng: np.random.Generator, n_pairs: int, n_genre: int,
                frames: int, augment: bool) -> dict[str, torch.Tensor]:
    """One batch of the style stage: ``n_pairs`` paired windows of ``pairs`` (mel, motion, n_beats) and, when
    ``n_genre`` > 0, ``n_genre`` windows of ``every`` with their genre indices (motion_all, genres), drawn in that
    order from ``rng``."""
    j, mel, nb, _ = pairs.sample(rng, n_pairs, frames, augment)
    out = {
        "mel": torch.from_numpy(pairs.mel_tensor(mel)),
        "motion": torch.from_numpy(pairs.motion_tensor(j)),
        "n_beats": torch.from_numpy(nb),
    }
    if n_genre > 0:
        ja, _, _, _ = every.sample(rng, n_genre, frames, augment)
        out["motion_all"] = torch.from_numpy(every.motion_tensor(ja))
        out["genres"] = torch.tensor(every.last_genres, dtype=torch.int64)
    return out


def style_stage_losses(models: dict[str, nn.Module], b: dict[str, torch.Tensor], cfg: TrainConfig,
                       genre_weight: float) -> dict[str, torch.Tensor]:
    """eq. (1)'s terms (``style_losses``) on a ``style_batch``, plus ``genre_weight`` times ``genre_loss`` on its
    genre windows when it has them (``loss`` is the weighted total)."""
    out = style_losses(models, b["mel"], b["motion"], b["n_beats"], cfg)
    if "motion_all" in b:
        g = genre_loss(models, b["motion_all"], b["genres"], cfg)
        out["genre"] = g
        out["loss"] = out["loss"] + genre_weight * g
    return out


def tempo_losses(
    models: dict[str, nn.Module],
    x: torch.Tensor,
    xw: torch.Tensor,
    beats: torch.Tensor,
    beats_w: torch.Tensor,
    cfg: TrainConfig,
    speed: torch.Tensor,
    speed_w: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Eq. (2) (as mean squared errors) plus the beat anchor: density vs. the beat curves (B, 160)."""
    td, dec = models["motion_tempo"], models["motion_decoder"]
    d, c = td(x, speed)
    dw, cw = td(xw, speed_w)
    rec = F.mse_loss(dec(d, c), x) + F.mse_loss(dec(dw, cw), xw)
    swap = F.mse_loss(dec(d, cw), x) + F.mse_loss(dec(dw, c), xw)
    cm = F.mse_loss(c, cw)
    anchor = F.mse_loss(d, beats) + F.mse_loss(dw, beats_w)
    return {
        "loss": rec + swap + cfg.lambda_cm * cm + cfg.lambda_beat * anchor,
        "rec": rec,
        "swap": swap,
        "content": cm,
        "beat_anchor": anchor,
    }


def music_tempo_loss(
    models: dict[str, nn.Module], mel_mid: torch.Tensor, x: torch.Tensor, frames_mid: slice,
    music_curve: torch.Tensor, cfg: TrainConfig, speed: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Eq. (3) against the frozen T_d, plus the music-beat anchor (the music's beat curve, (B, 80))."""
    with torch.no_grad():
        target = models["motion_tempo"](x, speed)[0][:, frames_mid]
    pred = models["music_tempo"](mel_mid)
    eq3 = F.mse_loss(pred, target)
    anchor = F.mse_loss(pred, music_curve)
    return {"loss": eq3 + cfg.lambda_music_beat * anchor, "eq3": eq3, "music_beat_anchor": anchor}


class Trainer:
    """Owns models, optimisers and samplers; ``run_epoch(stage, epoch)`` is deterministic given the seed."""

    def __init__(self, lib: Library, split: Split, cfg: TrainConfig) -> None:
        torch.set_num_threads(cfg.threads)
        self.lib, self.split, self.cfg = lib, split, cfg
        idx = {n: i for i, n in enumerate(lib.names)}
        self.train_idx = [idx[n] for n in split.train]
        self.val_idx = [idx[n] for n in split.held_out]
        self.norm: Norm = compute_norm(lib, self.train_idx)
        torch.manual_seed(cfg.seed)
        self.models = build_models(lib, cfg)
        self.train_s = WindowSampler(lib, self.train_idx, self.norm)
        self.val_s = WindowSampler(lib, self.val_idx or self.train_idx, self.norm)
        # motion-only stages and the genre term see every performance, with music or without
        self.train_all = WindowSampler(lib, self.train_idx, self.norm, with_music=False)
        self.val_all = WindowSampler(lib, self.val_idx or self.train_idx, self.norm, with_music=False)
        self.optims = {
            st: torch.optim.AdamW(
                [p for m in STAGE_MODULES[st] for p in self.models[m].parameters()],
                lr=cfg.lr,
                weight_decay=cfg.weight_decay,
            )
            for st in STAGES
        }

    def _batch(
        self, stage: str, rng: np.random.Generator, sampler: WindowSampler, augment: bool
    ) -> dict[str, torch.Tensor]:
        r = self.lib.rates
        every = self.train_all if sampler is self.train_s else self.val_all
        if stage == "style":
            return style_batch(sampler, every, rng, self.cfg.batch, self.cfg.batch if self.cfg.lambda_genre > 0 else 0,
                               r.window_frames, augment)
        if stage == "motion_tempo":
            sampler = every
        j, mel, _, beats = sampler.sample(rng, self.cfg.batch, r.clip_frames, augment)
        root = np.stack(sampler.last_root)
        speed = torch.from_numpy(batch_speed(j + root[:, :, None], r.motion_fps))
        if stage == "motion_tempo":
            n = r.clip_frames
            maps = [random_time_map(n, beats[i], rng)[0] for i in range(len(j))]
            jw = np.stack([sample_frames(j[i], maps[i]) for i in range(len(j))])
            rw = np.stack([sample_frames(root[i], maps[i]) for i in range(len(j))])
            curves = np.stack([beat_curve(beats[i], n) for i in range(len(j))])
            curves_w = np.stack([np.interp(maps[i], np.arange(n), curves[i]) for i in range(len(j))])
            return {
                "x": torch.from_numpy(sampler.motion_tensor(j)),
                "xw": torch.from_numpy(sampler.motion_tensor(jw)),
                "beats": torch.from_numpy(curves.astype(np.float32)),
                "beats_w": torch.from_numpy(curves_w.astype(np.float32)),
                "speed": speed,
                "speed_w": torch.from_numpy(batch_speed(jw + rw[:, :, None], r.motion_fps)),
            }
        q = r.window_frames // 2
        mid = mel[:, q * r.mel_per_motion : (q + r.window_frames) * r.mel_per_motion]
        curves = np.stack([beat_curve(mb - q, r.window_frames) for mb in sampler.last_music_beats])
        return {"x": torch.from_numpy(sampler.motion_tensor(j)), "mel": torch.from_numpy(sampler.mel_tensor(mid)),
                "music_curve": torch.from_numpy(curves.astype(np.float32)), "speed": speed}

    def _losses(self, stage: str, b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        if stage == "style":
            return style_stage_losses(self.models, b, self.cfg, self.cfg.lambda_genre)
        if stage == "motion_tempo":
            return tempo_losses(
                self.models, b["x"], b["xw"], b["beats"], b["beats_w"], self.cfg, b["speed"], b["speed_w"]
            )
        q = self.lib.rates.window_frames // 2
        return music_tempo_loss(self.models, b["mel"], b["x"], slice(q, q + self.lib.rates.window_frames),
                                b["music_curve"], self.cfg, b["speed"])

    def run_epoch(self, stage: str, epoch: int, progress: Callable[[int, int], None] | None = None) -> dict[str, float]:
        """One epoch of ``stage``: steps_per_epoch optimiser steps, then validation on held-out windows."""
        rng = np.random.default_rng([self.cfg.seed, STAGES.index(stage), epoch])
        torch.manual_seed(int(rng.integers(2**31)))
        names = STAGE_MODULES[stage]
        for m in self.models.values():
            m.eval()
        for n in names:
            self.models[n].train()
        opt = self.optims[stage]
        sums: dict[str, float] = {}
        for step in range(self.cfg.steps_per_epoch):
            out = self._losses(stage, self._batch(stage, rng, self.train_s, True))
            opt.zero_grad()
            out["loss"].backward()
            torch.nn.utils.clip_grad_norm_([p for n in names for p in self.models[n].parameters()], 5.0)
            opt.step()
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if progress:
                progress(step + 1, self.cfg.steps_per_epoch)
        result = {f"train_{k}": v / self.cfg.steps_per_epoch for k, v in sums.items()}
        result.update(self.validate(stage))
        return result

    def validate(self, stage: str) -> dict[str, float]:
        """Mean losses on a fixed set of held-out windows (same windows every epoch)."""
        rng = np.random.default_rng([self.cfg.seed, 1000 + STAGES.index(stage)])
        for m in self.models.values():
            m.eval()
        sums: dict[str, float] = {}
        with torch.inference_mode():
            for _ in range(self.cfg.val_batches):
                out = self._losses(stage, self._batch(stage, rng, self.val_s, False))
                for k, v in out.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
        return {f"val_{k}": v / self.cfg.val_batches for k, v in sums.items()}

    def state(self) -> dict[str, Any]:
        """Everything needed to resume: model and optimiser state dicts."""
        return {
            "models": {k: m.state_dict() for k, m in self.models.items()},
            "optims": {k: o.state_dict() for k, o in self.optims.items()},
        }

    def load_state(self, state: dict[str, Any]) -> None:
        for k, m in self.models.items():
            m.load_state_dict(state["models"][k], strict=True)
        for k, o in self.optims.items():
            o.load_state_dict(state["optims"][k])
