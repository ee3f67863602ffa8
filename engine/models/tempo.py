"""Tempo-density estimators: motion T_d with its decoder T'_d, and music T_m (U-Net style conv stacks)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import TempoConfig


def _conv(c_in: int, c_out: int, stride: int) -> nn.Module:
    return nn.Sequential(nn.Conv1d(c_in, c_out, 5, stride, 2), nn.GroupNorm(8, c_out), nn.GELU())


def _deconv(c_in: int, c_out: int, stride: int) -> nn.Module:
    if stride == 1:
        return nn.Sequential(nn.Conv1d(c_in, c_out, 5, 1, 2), nn.GroupNorm(8, c_out), nn.GELU())
    return nn.Sequential(nn.ConvTranspose1d(c_in, c_out, 4, stride, 1), nn.GroupNorm(8, c_out), nn.GELU())


def _local_head(c_in: int, width: int = 16) -> nn.Module:
    """A short conv stack on a per-frame cue (speed, onset): beats are local patterns of it."""
    return nn.Sequential(nn.Conv1d(c_in, width, 9, 1, 4), nn.GELU(), nn.Conv1d(width, width, 9, 1, 4), nn.GELU(),
                         nn.Conv1d(width, 1, 1))


class _UNet1d(nn.Module):
    """5 conv blocks down, 5 deconv blocks up with skip connections. x: (B, C, T) -> (bottom, top)."""

    def __init__(self, c_in: int, channels: int, strides: tuple[int, ...]) -> None:
        super().__init__()
        self.down = nn.ModuleList()
        c = c_in
        for s in strides:
            self.down.append(_conv(c, channels, s))
            c = channels
        self.up = nn.ModuleList(
            [_deconv(2 * channels if i else channels, channels, s) for i, s in enumerate(reversed(strides))]
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skips = []
        h = x
        for d in self.down:
            h = d(h)
            skips.append(h)
        bottom = h
        for i, u in enumerate(self.up):
            if i:
                h = torch.cat([h, skips[-1 - i]], dim=1)
            h = u(h)
        return bottom, h


def _encoder_layer(d: int, heads: int, dropout: float) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(d, heads, 2 * d, dropout, batch_first=True, norm_first=True)


class MotionTempo(nn.Module):
    """T_d: 8 s of normalised joints (B, 3, J, 160) and the clip's world mean joint speed (B, 160) m/s
    (root motion included: motion beats are its minima) -> (density (B, 160) >= 0, content (B, content_dim)).

    1 transformer layer, 5 conv blocks to a hidden vector (channels x 5 steps, flattened to
    ``hidden``), 5 deconv blocks (with skips) to the density, 2 linear layers to the content.
    """

    def __init__(self, cfg: TempoConfig, n_joints: int, frames: int = 160) -> None:
        super().__init__()
        self.frames = frames
        self.inp = nn.Linear(2 * 3 * n_joints + 1, cfg.d_model)  # positions, their velocity, world speed
        self.pos = nn.Parameter(torch.zeros(1, frames, cfg.d_model))
        self.tf = nn.TransformerEncoder(
            _encoder_layer(cfg.d_model, cfg.n_heads, cfg.dropout), 1, enable_nested_tensor=False
        )
        self.unet = _UNet1d(cfg.d_model, cfg.conv_channels, (2, 2, 2, 2, 2))
        self.to_hidden = nn.Linear(cfg.conv_channels * (frames // 32), cfg.hidden)
        self.content = nn.Sequential(
            nn.Linear(cfg.hidden, cfg.hidden // 2), nn.GELU(), nn.Linear(cfg.hidden // 2, cfg.content_dim)
        )
        self.density = nn.Conv1d(cfg.conv_channels, 1, 1)
        self.speed_head = _local_head(1)

    def forward(self, x: torch.Tensor, speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, j, t = x.shape
        v = torch.cat([x[..., 1:2] - x[..., :1], x[..., 1:] - x[..., :-1]], dim=3)
        f = torch.cat([torch.cat([x, v], dim=1).permute(0, 3, 1, 2).reshape(b, t, 2 * c * j), speed[..., None]], dim=2)
        h = self.inp(f) + self.pos[:, :t]
        h = self.tf(h).transpose(1, 2)  # (B, d, T)
        bottom, top = self.unet(h)
        hidden = F.gelu(self.to_hidden(bottom.flatten(1)))
        return F.softplus(self.density(top) + self.speed_head(speed[:, None])).squeeze(1), self.content(hidden)


class MotionTempoDecoder(nn.Module):
    """T'_d: (density (B, 160), content (B, content_dim)) -> normalised joints (B, 3, J, 160).

    The reverse of T_d: 2 linear layers from the content to the hidden vector, 5 conv blocks over
    the density (and its running sum, the motion's phase) joined with it, 5 deconv blocks, 1
    transformer layer and a linear output per frame.
    """

    def __init__(self, cfg: TempoConfig, n_joints: int, frames: int = 160) -> None:
        super().__init__()
        self.n_joints = n_joints
        self.bottom_steps = frames // 32
        self.c = cfg.conv_channels
        self.from_content = nn.Sequential(
            nn.Linear(cfg.content_dim, cfg.hidden // 2),
            nn.GELU(),
            nn.Linear(cfg.hidden // 2, cfg.conv_channels * self.bottom_steps),
        )
        self.unet = _UNet1d(2, cfg.conv_channels, (2, 2, 2, 2, 2))
        self.mix = nn.Conv1d(2 * cfg.conv_channels, cfg.d_model, 1)
        self.pos = nn.Parameter(torch.zeros(1, frames, cfg.d_model))
        self.tf = nn.TransformerEncoder(
            _encoder_layer(cfg.d_model, cfg.n_heads, cfg.dropout), 1, enable_nested_tensor=False
        )
        self.out = nn.Linear(cfg.d_model, 3 * n_joints)

    def forward(self, density: torch.Tensor, content: torch.Tensor) -> torch.Tensor:
        b, t = density.shape
        phase = torch.cumsum(density, dim=1) / density.sum(dim=1, keepdim=True).clamp_min(1e-6)
        d_in = torch.stack([density, phase], dim=1)  # (B, 2, T)
        # content enters at the bottom of the U: add it to the deepest density features
        skips = []
        h = d_in
        for d in self.unet.down:
            h = d(h)
            skips.append(h)
        h = h + self.from_content(content).view(b, self.c, self.bottom_steps)
        for i, u in enumerate(self.unet.up):
            if i:
                h = torch.cat([h, skips[-1 - i]], dim=1)
            h = u(h)
        h = self.mix(torch.cat([h, skips[0].repeat_interleave(2, dim=2)[:, :, :t]], dim=1)).transpose(1, 2)
        h = self.tf(h + self.pos[:, :t])
        y = self.out(h)  # (B, T, 3J)
        return y.reshape(b, t, 3, self.n_joints).permute(0, 2, 3, 1)


class MusicTempo(nn.Module):
    """T_m: 4 s of normalised log-mel (B, 96, 240) -> predicted motion tempo-density (B, 80) >= 0.

    Mel frames are pooled 3:1 onto the motion frame rate, then 2 transformer layers, 5 conv and
    5 deconv blocks (with skips).
    """

    def __init__(self, cfg: TempoConfig, n_mels: int = 96, frames: int = 80, mel_per_frame: int = 3) -> None:
        super().__init__()
        self.inp = nn.Conv1d(2 * n_mels, cfg.d_model, mel_per_frame, mel_per_frame)  # mel and its rise (flux)
        self.pos = nn.Parameter(torch.zeros(1, frames, cfg.d_model))
        self.tf = nn.TransformerEncoder(
            _encoder_layer(cfg.d_model, cfg.n_heads, cfg.dropout), cfg.music_layers, enable_nested_tensor=False
        )
        self.unet = _UNet1d(cfg.d_model, cfg.conv_channels, (2, 2, 2, 2, 1))
        self.density = nn.Conv1d(cfg.conv_channels, 1, 1)
        self.onset_head = _local_head(mel_per_frame)
        self.mel_per_frame = mel_per_frame

    def forward(self, mel: torch.Tensor) -> torch.Tensor:
        flux = F.relu(torch.cat([mel[..., :1] * 0, mel[..., 1:] - mel[..., :-1]], dim=2))
        h = self.inp(torch.cat([mel, flux], dim=1)).transpose(1, 2)  # (B, 80, d)
        h = self.tf(h + self.pos[:, : h.shape[1]]).transpose(1, 2)
        _, top = self.unet(h)
        b, _, n = flux.shape
        onset = flux.mean(dim=1).reshape(b, n // self.mel_per_frame, self.mel_per_frame).transpose(1, 2)
        return F.softplus(self.density(top) + self.onset_head(onset)).squeeze(1)
