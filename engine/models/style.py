"""Music and motion style embeddings (S_m, S_d) and the motion beat-count head (B_m)."""

from __future__ import annotations

import torch
from torch import nn

from .config import StyleConfig


class MusicStyle(nn.Module):
    """S_m: log-mel window (B, 1, 96, 240) normalised -> style vector (B, style_dim)."""

    def __init__(self, cfg: StyleConfig, n_mels: int = 96) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        c_in = 1
        for c in cfg.music_channels:
            blocks += [nn.Conv2d(c_in, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(), nn.MaxPool2d(2)]
            c_in = c
        self.conv = nn.Sequential(*blocks)
        f_out = n_mels // 16
        self.gru = nn.GRU(c_in * f_out, cfg.gru_hidden, num_layers=2, batch_first=True, dropout=cfg.dropout)
        self.out = nn.Linear(cfg.gru_hidden, cfg.style_dim)

    def forward(self, mel: torch.Tensor) -> torch.Tensor:
        h = self.conv(mel)  # (B, C, F', T')
        b, c, f, t = h.shape
        h = h.permute(0, 3, 1, 2).reshape(b, t, c * f)
        y, _ = self.gru(h)
        return self.out(y.mean(dim=1))


class STGCNBlock(nn.Module):
    """Spatio-temporal graph convolution: graph conv over joints (fixed normalised adjacency with a
    learned edge-importance mask) then a temporal conv, with a residual. x: (B, C, T, J)."""

    adjacency: torch.Tensor

    def __init__(self, c_in: int, c_out: int, adjacency: torch.Tensor, stride: int = 1, dropout: float = 0.0) -> None:
        super().__init__()
        self.register_buffer("adjacency", adjacency.clone())
        self.importance = nn.Parameter(torch.ones_like(adjacency))
        self.gcn = nn.Conv2d(c_in, c_out, 1)
        self.tcn = nn.Sequential(
            nn.BatchNorm2d(c_out),
            nn.ReLU(),
            nn.Conv2d(c_out, c_out, (9, 1), (stride, 1), (4, 0)),
            nn.BatchNorm2d(c_out),
            nn.Dropout(dropout),
        )
        if c_in == c_out and stride == 1:
            self.res: nn.Module = nn.Identity()
        else:
            self.res = nn.Sequential(nn.Conv2d(c_in, c_out, 1, (stride, 1)), nn.BatchNorm2d(c_out))
        self.act = nn.ReLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.adjacency * self.importance
        h = torch.einsum("bctj,jk->bctk", self.gcn(x), a)
        return self.act(self.tcn(h) + self.res(x))


class MotionStyle(nn.Module):
    """S_d: 4 s of root-relative joints (B, 3, J, 80) metres -> style vector (B, style_dim)."""

    def __init__(self, cfg: StyleConfig, adjacency: torch.Tensor) -> None:
        super().__init__()
        chans = cfg.motion_channels
        strides = (1, 2, 1, 2)
        self.bn_in = nn.BatchNorm1d(3 * adjacency.shape[0])
        layers = []
        c_in = 3
        for c, s in zip(chans, strides, strict=True):
            layers.append(STGCNBlock(c_in, c, adjacency, stride=s, dropout=cfg.dropout))
            c_in = c
        self.blocks = nn.ModuleList(layers)
        self.gru = nn.GRU(c_in, cfg.gru_hidden, num_layers=2, batch_first=True, dropout=cfg.dropout)
        self.out = nn.Linear(cfg.gru_hidden, cfg.style_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, j, t = x.shape
        h = self.bn_in(x.reshape(b, c * j, t)).reshape(b, c, j, t).permute(0, 1, 3, 2)  # (B, C, T, J)
        for blk in self.blocks:
            h = blk(h)
        y, _ = self.gru(h.mean(dim=3).transpose(1, 2))  # (B, T', C)
        return self.out(y.mean(dim=1))


class BeatHead(nn.Module):
    """B_m: style vector (B, style_dim) -> predicted motion-beat count in 4 s (B,)."""

    def __init__(self, cfg: StyleConfig) -> None:
        super().__init__()
        h = cfg.beat_hidden
        self.net = nn.Sequential(
            nn.Linear(cfg.style_dim, h),
            nn.ReLU(),
            nn.Linear(h, h),
            nn.ReLU(),
            nn.Linear(h, h // 2),
            nn.ReLU(),
            nn.Linear(h // 2, 1),
        )

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.net(s).squeeze(-1)


def style_cost(
    s_m: torch.Tensor,
    s_d: torch.Tensor,
    beat_pred: torch.Tensor,
    n_beats: torch.Tensor,
    lambda_cs: float = 1.0,
    lambda_b: float = 0.1,
) -> torch.Tensor:
    """Eq. (1) between every music window and every clip: (M, 32), (K, 32), (M,), (K,) -> (M, K)."""
    return lambda_cs * torch.cdist(s_m, s_d) + lambda_b * (beat_pred[:, None] - n_beats[None, :]).abs()
