"""Frozen configuration of the four learned modules (sizes; paper values noted where scaled down)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from ..errors import CheckpointError

CHECKPOINT_VERSION = 1
"""The style and tempo checkpoints' format (engine.models.bundle), and so their inference exports'."""


@dataclass(frozen=True)
class StyleConfig:
    """S_m (4 conv blocks, 2 GRU, 1 linear), S_d (4 ST-GCN blocks, 2 GRU, 1 linear), B_m (4 linear)."""

    style_dim: int = 32
    music_channels: tuple[int, int, int, int] = (8, 16, 32, 64)
    motion_channels: tuple[int, int, int, int] = (16, 32, 32, 64)
    gru_hidden: int = 64
    beat_hidden: int = 64
    dropout: float = 0.1


@dataclass(frozen=True)
class TempoConfig:
    """T_d/T'_d: 1 transformer layer + 5 conv + 5 deconv + 2 linear; T_m: 2 transformer layers + 5 conv
    + 5 deconv. The paper's hidden size 4096 and content size 1024 are scaled to ``hidden`` and
    ``content_dim`` (defaults 1024 and 256) so that training fits a 2-core CPU."""

    d_model: int = 96
    n_heads: int = 4
    conv_channels: int = 128
    hidden: int = 1024
    content_dim: int = 256
    music_layers: int = 2
    dropout: float = 0.1


def config_to_dict(cfg: Any) -> dict[str, Any]:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def config_from_dict(cls: type, d: dict[str, Any]) -> Any:
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise CheckpointError(f"checkpoint config has unknown fields for {cls.__name__}: {sorted(unknown)}")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return cls(**kw)
