"""The eval-mode layers of the music models in plain numpy (float32, as torch computes them on the CPU)."""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

F32 = np.float32
BN_EPS = 1e-5  # torch's BatchNorm, GroupNorm and LayerNorm default
# Abramowitz and Stegun 7.1.26 is only good to 1.5e-7; this is W. J. Cody's rational erf on |x| < 0.5 and
# erfc (Numerical Recipes' erfcc, fractional error < 1.2e-7) elsewhere, in float64
_ERFC_C = (-1.26551223, 1.00002368, 0.37409196, 0.09678418, -0.18628806, 0.27886807, -1.13520398, 1.48851587,
           -0.82215223, 0.17087277)
_ERF_P = (3.16112374387056560e00, 1.13864154151050156e02, 3.77485237685302021e02, 3.20937758913846947e03,
          1.85777706184603153e-1)
_ERF_Q = (2.36012909523441209e01, 2.44024637934444173e02, 1.28261652607737228e03, 2.84423683343917062e03)


def erf(x: np.ndarray) -> np.ndarray:
    """erf in float64 (absolute error below 1.2e-7; no scipy.special): any shape -> the same shape. Each branch is
    computed only where it applies (the same numbers as computing both everywhere and choosing, bit for bit)."""
    x = np.asarray(x, np.float64)
    a = np.abs(x)
    out = np.empty_like(a)
    near = a < 0.5
    # |x| >= 0.5: erfc by Numerical Recipes' Chebyshev fit
    af = a[~near]
    t = 1.0 / (1.0 + 0.5 * af)
    poly = np.full_like(af, _ERFC_C[-1])
    for c in _ERFC_C[-2::-1]:
        poly = poly * t + c
    out[~near] = 1.0 - t * np.exp(-af * af + poly)
    # |x| < 0.5: Cody's rational function (near machine precision)
    an = a[near]
    z = an * an
    num = _ERF_P[4] * z
    den = z.copy()
    for i in range(3):
        num = (num + _ERF_P[i]) * z
        den = (den + _ERF_Q[i]) * z
    out[near] = an * (num + _ERF_P[3]) / (den + _ERF_Q[3])
    return np.sign(x) * out


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU x Phi(x) (torch's default, approximate='none'): float32 in and out."""
    x64 = x.astype(np.float64)
    return (0.5 * x64 * (1.0 + erf(x64 * np.sqrt(0.5)))).astype(F32)


def relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, F32(0))


def sigmoid(x: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-x.astype(np.float64)))).astype(F32)


def softplus(x: np.ndarray) -> np.ndarray:
    """torch's softplus (beta 1, threshold 20: x itself above it)."""
    x64 = x.astype(np.float64)
    return np.where(x64 > 20.0, x64, np.log1p(np.exp(np.minimum(x64, 20.0)))).astype(F32)


def linear(x: np.ndarray, w: np.ndarray, b: np.ndarray | None) -> np.ndarray:
    """(..., I) @ (O, I)^T + (O,) -> (..., O)."""
    y = x @ w.T
    return y + b if b is not None else y


def fold_bn(w: np.ndarray, b: np.ndarray, bn: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A conv's weight (O, ...) and bias (O,) followed by an eval-mode BatchNorm -> one conv's weight and bias."""
    scale = bn["weight"].astype(np.float64) / np.sqrt(bn["running_var"].astype(np.float64) + BN_EPS)
    shape = (-1,) + (1,) * (w.ndim - 1)
    wf = (w.astype(np.float64) * scale.reshape(shape)).astype(F32)
    bf = ((b.astype(np.float64) - bn["running_mean"]) * scale + bn["bias"]).astype(F32)
    return wf, bf


def conv2d_3x3(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 convolution, stride 1, padding 1: x (B, C, H, W), w (O, C, 3, 3), b (O,) -> (B, O, H, W).

    One input channel: im2col (one product); more: a sum of nine (O, C) x (C, H W) products over the shifted
    input (no 9-fold copy of it), the faster of the two there."""
    bsz, c, h, wd = x.shape
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)))
    if c > 1:
        o = w.shape[0]
        y = np.empty((bsz, o, h, wd), F32)
        for n in range(bsz):
            acc = np.zeros((o, h * wd), F32)
            for dy in range(3):
                for dx in range(3):
                    acc += w[:, :, dy, dx] @ xp[n, :, dy: dy + h, dx: dx + wd].reshape(c, h * wd)
            y[n] = (acc + b[:, None]).reshape(o, h, wd)
        return y
    cols = sliding_window_view(xp, (3, 3), axis=(2, 3))  # (B, C, H, W, 3, 3)
    cols = cols.transpose(0, 2, 3, 1, 4, 5).reshape(bsz, h, wd, c * 9)
    y = cols @ w.reshape(w.shape[0], -1).T + b  # (B, H, W, O)
    return np.ascontiguousarray(y.transpose(0, 3, 1, 2))


def maxpool2d(x: np.ndarray) -> np.ndarray:
    """2x2 max pooling, stride 2 (odd edges dropped, as torch): (B, C, H, W) -> (B, C, H // 2, W // 2)."""
    h, w = x.shape[2] // 2 * 2, x.shape[3] // 2 * 2
    return np.maximum(np.maximum(x[:, :, 0:h:2, 0:w:2], x[:, :, 0:h:2, 1:w:2]),
                      np.maximum(x[:, :, 1:h:2, 0:w:2], x[:, :, 1:h:2, 1:w:2]))


def conv1d(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int = 1, padding: int = 0) -> np.ndarray:
    """x (B, C, T), w (O, C, K), b (O,) -> (B, O, (T + 2 padding - K) // stride + 1)."""
    k = w.shape[2]
    xp = np.pad(x, ((0, 0), (0, 0), (padding, padding))) if padding else x
    cols = sliding_window_view(xp, k, axis=2)[:, :, ::stride]  # (B, C, T', K)
    bsz, c, t, _ = cols.shape
    cols = cols.transpose(0, 2, 1, 3).reshape(bsz, t, c * k)
    y = cols @ w.reshape(w.shape[0], -1).T + b  # (B, T', O)
    return np.ascontiguousarray(y.transpose(0, 2, 1))


def conv_transpose1d(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int, padding: int) -> np.ndarray:
    """x (B, C, T), w (C, O, K), b (O,) -> (B, O, (T - 1) stride - 2 padding + K) (torch's ConvTranspose1d)."""
    bsz, c, t = x.shape
    _, o, k = w.shape
    full = (t - 1) * stride + k
    y = np.zeros((bsz, o, full), F32)
    contrib = np.einsum("bct,cok->bokt", x, w, optimize=True)  # (B, O, K, T)
    for j in range(k):
        y[:, :, j: j + (t - 1) * stride + 1: stride] += contrib[:, :, j]
    return y[:, :, padding: full - padding] + b[None, :, None]


def group_norm(x: np.ndarray, groups: int, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """GroupNorm over (C / groups, T) per group: x (B, C, T), affine g, b (C,)."""
    bsz, c, t = x.shape
    xg = x.reshape(bsz, groups, -1).astype(np.float64)
    mean = xg.mean(axis=2, keepdims=True)
    var = xg.var(axis=2, keepdims=True)
    y = ((xg - mean) / np.sqrt(var + BN_EPS)).reshape(bsz, c, t)
    return (y * g[None, :, None] + b[None, :, None]).astype(F32)


def layer_norm(x: np.ndarray, g: np.ndarray, b: np.ndarray) -> np.ndarray:
    """LayerNorm over the last axis."""
    x64 = x.astype(np.float64)
    mean = x64.mean(axis=-1, keepdims=True)
    var = x64.var(axis=-1, keepdims=True)
    return ((x64 - mean) / np.sqrt(var + BN_EPS) * g + b).astype(F32)


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def encoder_layer(x: np.ndarray, p: dict[str, np.ndarray], heads: int) -> np.ndarray:
    """nn.TransformerEncoderLayer(norm_first=True, activation ReLU, batch_first) in eval mode: x (B, T, D)."""
    bsz, t, d = x.shape
    hd = d // heads
    h = layer_norm(x, p["norm1.weight"], p["norm1.bias"])
    qkv = linear(h, p["self_attn.in_proj_weight"], p["self_attn.in_proj_bias"])  # (B, T, 3D)
    q, k, v = (qkv[..., i * d: (i + 1) * d].reshape(bsz, t, heads, hd).transpose(0, 2, 1, 3) for i in range(3))
    att = softmax((q @ k.transpose(0, 1, 3, 2)) * F32(1.0 / np.sqrt(hd)))  # (B, H, T, T)
    a = (att @ v).transpose(0, 2, 1, 3).reshape(bsz, t, d)
    x = x + linear(a, p["self_attn.out_proj.weight"], p["self_attn.out_proj.bias"])
    h = layer_norm(x, p["norm2.weight"], p["norm2.bias"])
    h = linear(relu(linear(h, p["linear1.weight"], p["linear1.bias"])), p["linear2.weight"], p["linear2.bias"])
    return x + h


def gru(x: np.ndarray, layers: list[dict[str, np.ndarray]]) -> np.ndarray:
    """Stacked nn.GRU (batch_first, eval: no dropout): x (B, T, I) -> the last layer's outputs (B, T, H).

    Per layer: r, z, n gates in torch's order; h' = (1 - z) n + z h, n = tanh(W_in x + b_in + r (W_hn h + b_hn))."""
    y = x
    for p in layers:
        w_ih, w_hh, b_ih, b_hh = p["weight_ih"], p["weight_hh"], p["bias_ih"], p["bias_hh"]
        hid = w_hh.shape[1]
        gi = linear(y, w_ih, b_ih)  # (B, T, 3H)
        h = np.zeros((y.shape[0], hid), F32)
        out = np.empty((y.shape[0], y.shape[1], hid), F32)
        for s in range(y.shape[1]):
            gh = linear(h, w_hh, b_hh)
            r = sigmoid(gi[:, s, :hid] + gh[:, :hid])
            z = sigmoid(gi[:, s, hid: 2 * hid] + gh[:, hid: 2 * hid])
            n = np.tanh(gi[:, s, 2 * hid:] + r * gh[:, 2 * hid:])
            h = (1 - z) * n + z * h
            out[:, s] = h
        y = out
    return y
