"""Trained models for inference, and their checkpoint dictionaries (format version, config, tensors)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ..config import Rates
from ..errors import CheckpointError
from ..motion.skeleton import Skeleton
from .checkpoint import check_style_tempo, check_trained_for
from .config import CHECKPOINT_VERSION, StyleConfig, TempoConfig, config_from_dict, config_to_dict
from .style import BeatHead, MotionStyle, MusicStyle
from .tempo import MotionTempo, MotionTempoDecoder, MusicTempo

__all__ = ["CHECKPOINT_VERSION", "NORM_KEYS", "ModelBundle"]
NORM_KEYS = ("mel_mean", "mel_std", "motion_mean", "motion_std")


@dataclass
class ModelBundle:
    """S_m, S_d, B_m, T_d (+ T'_d) and T_m with their normalisation, ready for batched inference."""

    style_cfg: StyleConfig
    tempo_cfg: TempoConfig
    skeleton: Skeleton
    rates: Rates
    norm: dict[str, torch.Tensor]
    music_style: MusicStyle
    motion_style: MotionStyle
    beat_head: BeatHead
    motion_tempo: MotionTempo
    motion_decoder: MotionTempoDecoder
    music_tempo: MusicTempo
    fingerprint: str = ""
    meta: dict[str, Any] | None = None

    @staticmethod
    def build(
        style_cfg: StyleConfig, tempo_cfg: TempoConfig, skeleton: Skeleton, rates: Rates, norm: dict[str, torch.Tensor]
    ) -> ModelBundle:
        adj = torch.from_numpy(skeleton.adjacency())
        j = skeleton.n_joints
        b = ModelBundle(
            style_cfg,
            tempo_cfg,
            skeleton,
            rates,
            norm,
            MusicStyle(style_cfg, rates.n_mels),
            MotionStyle(style_cfg, adj),
            BeatHead(style_cfg),
            MotionTempo(tempo_cfg, j, rates.clip_frames),
            MotionTempoDecoder(tempo_cfg, j, rates.clip_frames),
            MusicTempo(tempo_cfg, rates.n_mels, rates.window_frames, rates.mel_per_motion),
        )
        b.eval()
        return b

    def modules(self) -> dict[str, nn.Module]:
        return {
            "music_style": self.music_style,
            "motion_style": self.motion_style,
            "beat_head": self.beat_head,
            "motion_tempo": self.motion_tempo,
            "motion_decoder": self.motion_decoder,
            "music_tempo": self.music_tempo,
        }

    def eval(self) -> None:
        for m in self.modules().values():
            m.eval()

    # ------------------------------------------------------------ normalisation
    def _mel(self, mel: np.ndarray) -> torch.Tensor:
        """(N, F, 96) dB -> (N, 96, F) normalised."""
        x = (torch.as_tensor(np.asarray(mel, np.float32)) - self.norm["mel_mean"]) / self.norm["mel_std"]
        return x.transpose(1, 2).contiguous()

    def _motion(self, joints: np.ndarray) -> torch.Tensor:
        """(N, T, J, 3) metres root-relative -> (N, 3, J, T) normalised."""
        x = (torch.as_tensor(np.asarray(joints, np.float32)) - self.norm["motion_mean"]) / self.norm["motion_std"]
        return x.permute(0, 3, 2, 1).contiguous()

    # ---------------------------------------------------------------- inference
    def music_style_and_beats(self, mel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """4-s mel windows (N, 240, 96) dB -> (s_m (N, 32), predicted beat count (N,))."""
        with torch.inference_mode():
            s = self.music_style(self._mel(mel)[:, None])
            return s.numpy().astype(np.float32), self.beat_head(s).numpy().astype(np.float32)

    def motion_style_of(self, joints: np.ndarray, batch: int = 256) -> np.ndarray:
        """4-s motion windows (N, 80, J, 3) metres root-relative -> s_d (N, 32)."""
        out = []
        with torch.inference_mode():
            for i in range(0, joints.shape[0], batch):
                out.append(self.motion_style(self._motion(joints[i : i + batch])).numpy())
        return np.concatenate(out).astype(np.float32) if out else np.zeros((0, self.style_cfg.style_dim), np.float32)

    def motion_density(self, joints: np.ndarray, root: np.ndarray, batch: int = 256) -> np.ndarray:
        """8-s clips (N, 160, J, 3) metres root-relative, root (N, 160, 3) metres -> T_d density (N, 160)."""
        from ..music.features import batch_speed

        out = []
        with torch.inference_mode():
            for i in range(0, joints.shape[0], batch):
                j = joints[i : i + batch]
                speed = torch.from_numpy(batch_speed(j + root[i : i + batch][:, :, None], self.rates.motion_fps))
                out.append(self.motion_tempo(self._motion(j), speed)[0].numpy())
        return np.concatenate(out).astype(np.float32) if out else np.zeros((0, self.rates.clip_frames), np.float32)

    def music_density(self, mel: np.ndarray) -> np.ndarray:
        """4-s mel windows (N, 240, 96) dB -> T_m predicted tempo-density (N, 80)."""
        with torch.inference_mode():
            return self.music_tempo(self._mel(mel)).numpy().astype(np.float32)

    # -------------------------------------------------------------- checkpoints
    def to_checkpoints(self, meta: dict[str, Any]) -> dict[str, dict[str, Any]]:
        """Two checkpoint dicts of plain types and tensors: 'style' (S_m, S_d, B_m) and 'tempo' (T_d, T'_d, T_m)."""
        common = {
            "format_version": CHECKPOINT_VERSION,
            "skeleton": self.skeleton.to_json(),
            "rates": self.rates.to_dict(),
            "norm": {k: self.norm[k].clone() for k in NORM_KEYS},
            "fingerprint": self.fingerprint,
            "meta": meta,
        }
        return {
            "style": {
                **common,
                "kind": "style",
                "config": config_to_dict(self.style_cfg),
                "state": {k: self.modules()[k].state_dict() for k in ("music_style", "motion_style", "beat_head")},
            },
            "tempo": {
                **common,
                "kind": "tempo",
                "config": config_to_dict(self.tempo_cfg),
                "state": {k: self.modules()[k].state_dict() for k in ("motion_tempo", "motion_decoder", "music_tempo")},
            },
        }

    @staticmethod
    def from_checkpoints(style: dict[str, Any], tempo: dict[str, Any], where: str = "checkpoint") -> ModelBundle:
        """Rebuild from the two dicts (strict state-dict loading). CheckpointError on any mismatch."""
        check_style_tempo(style, tempo, CHECKPOINT_VERSION, where)
        try:
            skel = Skeleton.from_json(style["skeleton"])
            rates = Rates.from_dict(style["rates"])
            norm = {k: style["norm"][k] for k in NORM_KEYS}
            b = ModelBundle.build(
                config_from_dict(StyleConfig, style["config"]),
                config_from_dict(TempoConfig, tempo["config"]),
                skel,
                rates,
                norm,
            )
            mods = b.modules()
            for ck in (style, tempo):
                for k, sd in ck["state"].items():
                    mods[k].load_state_dict(sd, strict=True)
        except CheckpointError:
            raise
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{where}: checkpoint does not match its model config ({exc})") from exc
        b.fingerprint = str(style.get("fingerprint", ""))
        b.meta = style.get("meta")
        b.eval()
        return b

    def check_library(self, skeleton: Skeleton, rates: Rates, where: str) -> None:
        """CheckpointError if the models were trained for another skeleton or rates than a library's."""
        check_trained_for(self.skeleton, self.rates, skeleton, rates, where)
