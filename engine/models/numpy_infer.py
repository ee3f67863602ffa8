"""S_m, B_m and T_m in numpy: the eval-mode forward passes the server runs per hop, without torch."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..config import Rates
from ..errors import CheckpointError
from ..motion.skeleton import Skeleton
from . import numpy_layers as L
from .checkpoint import check_style_tempo, check_trained_for
from .config import CHECKPOINT_VERSION, StyleConfig, TempoConfig, config_from_dict

SERVING_MODULES = {"style": ("music_style", "beat_head"), "tempo": ("music_tempo",)}
"""The modules of each checkpoint the server runs (the motion side, S_d, T_d and T'_d, only builds clip indexes)."""
BATCH = 16  # windows per pass (bounds the im2col buffers: 16 windows of the first conv are 13 MB)
Arrays = dict[str, np.ndarray]


class MusicInference(Protocol):
    """What the engine runs per hop: MusicModels (numpy, serving) or engine.models.bundle.ModelBundle (torch)."""

    skeleton: Skeleton
    rates: Rates

    def music_style_and_beats(self, mel: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def music_density(self, mel: np.ndarray) -> np.ndarray: ...

    def check_library(self, skeleton: Skeleton, rates: Rates, where: str) -> None: ...


def _tf_shapes(prefix: str, d: int, layers: int) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {}
    for i in range(layers):
        p = f"{prefix}.layers.{i}."
        out |= {p + "self_attn.in_proj_weight": (3 * d, d), p + "self_attn.in_proj_bias": (3 * d,),
                p + "self_attn.out_proj.weight": (d, d), p + "self_attn.out_proj.bias": (d,),
                p + "linear1.weight": (2 * d, d), p + "linear1.bias": (2 * d,),
                p + "linear2.weight": (d, 2 * d), p + "linear2.bias": (d,)}
        out |= {p + f"norm{n}.{k}": (d,) for n in (1, 2) for k in ("weight", "bias")}
    return out


def _unet_shapes(c_in: int, c: int, strides: tuple[int, ...]) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {}
    for i in range(len(strides)):
        out |= {f"unet.down.{i}.0.weight": (c, c_in if i == 0 else c, 5), f"unet.down.{i}.0.bias": (c,),
                f"unet.down.{i}.1.weight": (c,), f"unet.down.{i}.1.bias": (c,)}
    for i, s in enumerate(reversed(strides)):
        ci = 2 * c if i else c
        w = (c, ci, 5) if s == 1 else (ci, c, 4)
        out |= {f"unet.up.{i}.0.weight": w, f"unet.up.{i}.0.bias": (c,), f"unet.up.{i}.1.weight": (c,),
                f"unet.up.{i}.1.bias": (c,)}
    return out


def expected_shapes(style: StyleConfig, tempo: TempoConfig, rates: Rates) -> dict[str, dict[str, tuple[int, ...]]]:
    """Every array the serving modules hold (their eval-mode state dicts, BatchNorm counters aside), by module."""
    ms: dict[str, tuple[int, ...]] = {}
    c_in = 1
    for i, c in enumerate(style.music_channels):
        ms |= {f"conv.{4 * i}.weight": (c, c_in, 3, 3), f"conv.{4 * i}.bias": (c,)}
        ms |= {f"conv.{4 * i + 1}.{k}": (c,) for k in ("weight", "bias", "running_mean", "running_var")}
        c_in = c
    g, f_out = style.gru_hidden, rates.n_mels // 16
    for layer, n_in in ((0, c_in * f_out), (1, g)):
        ms |= {f"gru.weight_ih_l{layer}": (3 * g, n_in), f"gru.weight_hh_l{layer}": (3 * g, g),
               f"gru.bias_ih_l{layer}": (3 * g,), f"gru.bias_hh_l{layer}": (3 * g,)}
    ms |= {"out.weight": (style.style_dim, g), "out.bias": (style.style_dim,)}
    h = style.beat_hidden
    bh: dict[str, tuple[int, ...]] = {}
    for i, (o, n_in) in enumerate(((h, style.style_dim), (h, h), (h // 2, h), (1, h // 2))):
        bh |= {f"net.{2 * i}.weight": (o, n_in), f"net.{2 * i}.bias": (o,)}
    d, c, m = tempo.d_model, tempo.conv_channels, rates.mel_per_motion
    mt = {"pos": (1, rates.window_frames, d), "inp.weight": (d, 2 * rates.n_mels, m), "inp.bias": (d,),
          **_tf_shapes("tf", d, tempo.music_layers), **_unet_shapes(d, c, (2, 2, 2, 2, 1)),
          "density.weight": (1, c, 1), "density.bias": (1,),
          "onset_head.0.weight": (16, m, 9), "onset_head.0.bias": (16,), "onset_head.2.weight": (16, 16, 9),
          "onset_head.2.bias": (16,), "onset_head.4.weight": (1, 16, 1), "onset_head.4.bias": (1,)}
    return {"music_style": ms, "beat_head": bh, "music_tempo": mt}


def check_arrays(state: Mapping[str, Mapping[str, Any]], shapes: dict[str, dict[str, tuple[int, ...]]],
                 where: str) -> dict[str, Arrays]:
    """Strict: every expected array present with its shape, nothing else (BatchNorm's num_batches_tracked aside);
    float32 copies. CheckpointError naming what is wrong."""
    out: dict[str, Arrays] = {}
    for mod, want in shapes.items():
        if mod not in state:
            raise CheckpointError(f"{where}: no weights for {mod}")
        got = {k: v for k, v in state[mod].items() if not k.endswith("num_batches_tracked")}
        if missing := sorted(set(want) - set(got)):
            raise CheckpointError(f"{where}: {mod} lacks {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if extra := sorted(set(got) - set(want)):
            raise CheckpointError(f"{where}: {mod} has unexpected arrays {extra[:5]}{' ...' if len(extra) > 5 else ''}")
        arrays = {k: np.asarray(v, dtype=np.float32) for k, v in got.items()}
        for k, a in arrays.items():
            if a.shape != want[k]:
                raise CheckpointError(f"{where}: {mod}.{k} has shape {a.shape}, the config needs {want[k]}")
            if not np.isfinite(a).all():
                raise CheckpointError(f"{where}: {mod}.{k} is not finite")
        out[mod] = arrays
    return out


class _MusicStyle:
    """S_m: normalised mel (B, 1, 96, 240) -> (B, style_dim); BatchNorm folded into the convolutions."""

    def __init__(self, p: Arrays, n_blocks: int) -> None:
        self.convs = []
        for i in range(n_blocks):
            bn = {k: p[f"conv.{4 * i + 1}.{k}"] for k in ("weight", "bias", "running_mean", "running_var")}
            self.convs.append(L.fold_bn(p[f"conv.{4 * i}.weight"], p[f"conv.{4 * i}.bias"], bn))
        self.gru = [{k: p[f"gru.{k}_l{i}"] for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")} for i in (0, 1)]
        self.out_w, self.out_b = p["out.weight"], p["out.bias"]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = x
        for w, b in self.convs:
            h = L.maxpool2d(L.relu(L.conv2d_3x3(h, w, b)))
        bsz, c, f, t = h.shape
        h = h.transpose(0, 3, 1, 2).reshape(bsz, t, c * f)
        return L.linear(L.gru(h, self.gru).mean(axis=1), self.out_w, self.out_b)


def _mlp(x: np.ndarray, p: Arrays, n: int) -> np.ndarray:
    for i in range(n):
        x = L.linear(x, p[f"net.{2 * i}.weight"], p[f"net.{2 * i}.bias"])
        x = L.relu(x) if i < n - 1 else x
    return x


def _block(h: np.ndarray, p: Arrays, key: str, stride: int, transpose: bool) -> np.ndarray:
    """Conv (or transposed conv) -> GroupNorm(8) -> GELU (engine.models.tempo._conv / _deconv)."""
    w, b = p[f"{key}.0.weight"], p[f"{key}.0.bias"]
    h = L.conv_transpose1d(h, w, b, stride, 1) if transpose else L.conv1d(h, w, b, stride, 2)
    return L.gelu(L.group_norm(h, 8, p[f"{key}.1.weight"], p[f"{key}.1.bias"]))


class _MusicTempo:
    """T_m: normalised mel (B, 96, 240) -> density (B, 80) >= 0 (engine.models.tempo.MusicTempo)."""

    strides = (2, 2, 2, 2, 1)

    def __init__(self, p: Arrays, heads: int, layers: int, mel_per_frame: int) -> None:
        self.p, self.heads, self.mpf = p, heads, mel_per_frame
        self.layers = [{k[len(f"tf.layers.{i}."):]: v for k, v in p.items() if k.startswith(f"tf.layers.{i}.")}
                       for i in range(layers)]

    def __call__(self, mel: np.ndarray) -> np.ndarray:
        p = self.p
        flux = L.relu(np.concatenate([np.zeros_like(mel[..., :1]), mel[..., 1:] - mel[..., :-1]], axis=2))
        h = L.conv1d(np.concatenate([mel, flux], axis=1), p["inp.weight"], p["inp.bias"], self.mpf)
        h = h.transpose(0, 2, 1) + p["pos"][:, : h.shape[2]]  # (B, 80, d)
        for lp in self.layers:
            h = L.encoder_layer(h, lp, self.heads)
        h = np.ascontiguousarray(h.transpose(0, 2, 1))
        skips = []
        for i, s in enumerate(self.strides):
            h = _block(h, p, f"unet.down.{i}", s, False)
            skips.append(h)
        for i, s in enumerate(reversed(self.strides)):
            if i:
                h = np.concatenate([h, skips[-1 - i]], axis=1)
            h = _block(h, p, f"unet.up.{i}", s, s != 1)
        b, _, n = flux.shape
        onset = flux.mean(axis=1).reshape(b, n // self.mpf, self.mpf).transpose(0, 2, 1)
        o = L.gelu(L.conv1d(onset, p["onset_head.0.weight"], p["onset_head.0.bias"], 1, 4))
        o = L.gelu(L.conv1d(o, p["onset_head.2.weight"], p["onset_head.2.bias"], 1, 4))
        o = L.conv1d(o, p["onset_head.4.weight"], p["onset_head.4.bias"])
        return L.softplus(L.conv1d(h, p["density.weight"], p["density.bias"]) + o)[:, 0]


@dataclass
class MusicModels:
    """The music side of the learned models for inference (S_m, B_m, T_m with the mel normalisation) in numpy:
    what the live engine and ``choreograph dance`` run, identical in both. mel_mean, mel_std (96,)."""

    style_cfg: StyleConfig
    tempo_cfg: TempoConfig
    skeleton: Skeleton
    rates: Rates
    mel_mean: np.ndarray
    mel_std: np.ndarray
    weights: dict[str, Arrays]
    fingerprint: str = ""
    meta: dict[str, Any] | None = None
    s_m_digest: str = ""  # engine.models.style_heads.style_digest of S_m (the style heads name the S_m they read)
    _nets: tuple[Any, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        w = self.weights
        self._nets = (_MusicStyle(w["music_style"], len(self.style_cfg.music_channels)), w["beat_head"],
                      _MusicTempo(w["music_tempo"], self.tempo_cfg.n_heads, self.tempo_cfg.music_layers,
                                  self.rates.mel_per_motion))

    @staticmethod
    def from_checkpoints(style: Mapping[str, Any], tempo: Mapping[str, Any], where: str = "checkpoint",
                         s_m_digest: str = "") -> MusicModels:
        """From the style and tempo checkpoint dicts (engine.models.bundle; arrays or CPU tensors, only the serving
        modules needed): strict, CheckpointError on any mismatch."""
        check_style_tempo(style, tempo, CHECKPOINT_VERSION, where)
        try:
            skel, rates = Skeleton.from_json(style["skeleton"]), Rates.from_dict(style["rates"])
            scfg = config_from_dict(StyleConfig, style["config"])
            tcfg = config_from_dict(TempoConfig, tempo["config"])
            mel_mean = np.asarray(style["norm"]["mel_mean"], np.float32)
            mel_std = np.asarray(style["norm"]["mel_std"], np.float32)
            state = {**style["state"], **tempo["state"]}
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"{where}: checkpoint does not match its model config ({exc})") from exc
        if mel_mean.shape != (rates.n_mels,) or mel_std.shape != (rates.n_mels,) or not (mel_std > 0).all():
            raise CheckpointError(f"{where}: the mel normalisation does not fit {rates.n_mels} mel bands")
        weights = check_arrays(state, expected_shapes(scfg, tcfg, rates), where)
        return MusicModels(scfg, tcfg, skel, rates, mel_mean, mel_std, weights, str(style.get("fingerprint", "")),
                           style.get("meta"), s_m_digest)

    def _mel(self, mel: np.ndarray) -> np.ndarray:
        """(N, F, 96) dB -> (N, 96, F) normalised."""
        x = (np.asarray(mel, np.float32) - self.mel_mean) / self.mel_std
        return np.ascontiguousarray(x.transpose(0, 2, 1))

    def music_style_and_beats(self, mel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """4-s mel windows (N, 240, 96) dB -> (s_m (N, 32), predicted beat count (N,))."""
        style, beat, _ = self._nets
        s = np.concatenate([style(self._mel(mel[i: i + BATCH])[:, None]) for i in range(0, len(mel), BATCH)]) \
            if len(mel) else np.zeros((0, self.style_cfg.style_dim), np.float32)
        return s.astype(np.float32), _mlp(s, beat, 4)[:, 0].astype(np.float32)

    def music_density(self, mel: np.ndarray) -> np.ndarray:
        """4-s mel windows (N, 240, 96) dB -> T_m predicted tempo-density (N, 80)."""
        tempo = self._nets[2]
        if not len(mel):
            return np.zeros((0, self.rates.window_frames), np.float32)
        return np.concatenate([tempo(self._mel(mel[i: i + BATCH])) for i in range(0, len(mel), BATCH)])

    def check_library(self, skeleton: Skeleton, rates: Rates, where: str) -> None:
        """CheckpointError if the models were trained for another skeleton or rates than a library's."""
        check_trained_for(self.skeleton, self.rates, skeleton, rates, where)
