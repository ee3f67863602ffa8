"""Training data: the performance split, normalisation statistics and random window batches."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..choreography.library import Library


@dataclass(frozen=True)
class Split:
    """Performance names on each side; no performance is on both."""

    train: tuple[str, ...]
    held_out: tuple[str, ...]

    def to_json(self) -> dict[str, list[str]]:
        return {"train": list(self.train), "held_out": list(self.held_out)}

    @classmethod
    def from_json(cls, d: dict[str, list[str]]) -> Split:
        return cls(tuple(d["train"]), tuple(d["held_out"]))


def split_by_performance(lib: Library, held_out_fraction: float = 0.15, seed: int = 0) -> Split:
    """Hold out about ``held_out_fraction`` of the performances, per source and genre (a group with a
    single performance stays in training), chosen by a seeded shuffle: the performances with music
    (paired music and dance) as the first draw of the seed, the motion-only ones (AIST++) after them, so
    adding motion-only performances to a library leaves the held-out pairs as they were."""
    rng = np.random.default_rng(seed)
    by_genre: dict[str, list[str]] = {}
    for name, genre, mel in zip(lib.names, lib.genres, lib.mel, strict=True):
        if mel is not None:
            by_genre.setdefault(genre or "", []).append(name)
    held = _draw(by_genre, held_out_fraction, rng)
    motion_only: dict[str, list[str]] = {}
    for name, genre, mel in zip(lib.names, lib.genres, lib.mel, strict=True):
        if mel is None:
            motion_only.setdefault(genre or "", []).append(name)
    held += _draw(motion_only, held_out_fraction, rng)
    train = [n for n in lib.names if n not in held]
    return Split(tuple(train), tuple(sorted(held)))


def _draw(by_genre: dict[str, list[str]], fraction: float, rng: np.random.Generator) -> list[str]:
    """About ``fraction`` of each group's names (none of a group of one), by a seeded shuffle."""
    held: list[str] = []
    for g in sorted(by_genre):
        names = sorted(by_genre[g])
        if len(names) < 2:
            continue
        k = max(1, int(round(fraction * len(names))))
        held += [names[i] for i in rng.permutation(len(names))[:k]]
    return held


@dataclass
class Norm:
    """Normalisation: mel (x - mel_mean) / mel_std per band; motion (x - motion_mean) / motion_std
    per joint coordinate (root-relative joints, metres)."""

    mel_mean: np.ndarray  # (96,)
    mel_std: np.ndarray  # (96,)
    motion_mean: np.ndarray  # (J, 3)
    motion_std: np.ndarray  # (J, 3)

    def to_tensors(self) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.asarray(v, np.float32)) for k, v in self.__dict__.items()}

    @classmethod
    def from_tensors(cls, d: dict[str, torch.Tensor]) -> Norm:
        return cls(**{k: d[k].numpy().astype(np.float32) for k in ("mel_mean", "mel_std", "motion_mean", "motion_std")})


def compute_norm(lib: Library, perf_idx: list[int]) -> Norm:
    mels = [m for p in perf_idx if (m := lib.mel[p]) is not None]
    mel = np.concatenate(mels) if mels else np.zeros((1, lib.rates.n_mels), np.float32)
    joints = np.concatenate([lib.joints[p] for p in perf_idx])
    # one std per axis (not per joint) keeps the pose's proportions; a shared mean pose per joint
    std = np.maximum(joints.reshape(-1, 3).std(axis=0), 1e-3)
    return Norm(
        mel.mean(0).astype(np.float32),
        np.maximum(mel.std(0), 1e-3).astype(np.float32),
        joints.mean(0).astype(np.float32),
        np.broadcast_to(std, joints.shape[1:]).astype(np.float32).copy(),
    )


def yaw_rotate(x: np.ndarray, angle: float) -> np.ndarray:
    """Rotate (..., 3) positions by angle radians about the y axis."""
    c, s = np.cos(angle), np.sin(angle)
    r = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=x.dtype)
    return x @ r.T


class WindowSampler:
    """Random windows from a set of performances with music (``with_music``) or from all of them (their mel is
    then zeros for the motion-only ones; only motion-only stages use those), seeded. A window never holds a
    frame the performance's cleaning marked as impossible motion (``CleanReport.bad_mask``: the library leaves
    those clips out, so training does not learn them either); ``frames``: the longest window asked for."""

    def __init__(self, lib: Library, perf_idx: list[int], norm: Norm, with_music: bool = True,
                 frames: int | None = None) -> None:
        self.lib = lib
        self.norm = norm
        perfs = [p for p in perf_idx if lib.mel[p] is not None or not with_music] or list(perf_idx)
        self.frames = frames or lib.rates.clip_frames
        self._starts: dict[int, np.ndarray] = {}  # per performance: the window starts that hold no bad frame
        for p in perfs:
            t = lib.joints[p].shape[0]
            report = lib.cleaning.get(lib.names[p])
            bad = report.bad_mask(t) if report is not None else np.zeros(t, bool)
            cum = np.concatenate([[0], np.cumsum(bad)])
            n = t - self.frames + 1
            ok = np.flatnonzero(cum[self.frames: self.frames + n] - cum[:n] == 0) if n > 0 else np.zeros(0, np.int64)
            if ok.size:
                self._starts[p] = ok
        self.perfs = [p for p in perfs if p in self._starts] or perfs
        genres = sorted({lib.genres[p] or "" for p in self.perfs})
        self.genre_ids = {g: i for i, g in enumerate(genres)}
        self.last_genres: list[int] = []
        lengths = np.array([self._starts[p].shape[0] if p in self._starts else lib.joints[p].shape[0]
                            for p in self.perfs], dtype=np.float64)
        self.weights = lengths / lengths.sum()
        self.mpf = lib.rates.mel_per_motion

    def motion_tensor(self, joints: np.ndarray) -> np.ndarray:
        """(B, T, J, 3) metres -> (B, 3, J, T) normalised float32."""
        x = (joints - self.norm.motion_mean) / self.norm.motion_std
        return np.ascontiguousarray(x.transpose(0, 3, 2, 1), dtype=np.float32)

    def mel_tensor(self, mel: np.ndarray) -> np.ndarray:
        """(B, F, 96) dB -> (B, 96, F) normalised float32."""
        x = (mel - self.norm.mel_mean) / self.norm.mel_std
        return np.ascontiguousarray(x.transpose(0, 2, 1), dtype=np.float32)

    def sample(
        self, rng: np.random.Generator, batch: int, frames: int, augment: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        """(joints (B, frames, J, 3) metres, mel (B, frames*3, 96) dB, n_beats (B,), beats per window)."""
        joints, mels, nb, beats = [], [], [], []
        self.last_music_beats: list[np.ndarray] = []  # the music beats (fractional frames) of each window
        self.last_root: list[np.ndarray] = []  # the root trajectory (frames, 3) of each window, same yaw
        self.last_genres = []  # the genre index (self.genre_ids) of each window
        for _ in range(batch):
            p = self.perfs[int(rng.choice(len(self.perfs), p=self.weights))]
            t = self.lib.joints[p].shape[0]
            ok = self._starts.get(p)
            if ok is not None and frames <= self.frames:
                # a start whose window of ``frames`` (no longer than the sampler's) holds no bad frame
                s = int(ok[int(rng.integers(0, ok.shape[0]))]) + int(rng.integers(0, self.frames - frames + 1))
                s = min(s, t - frames)
            else:
                s = int(rng.integers(0, t - frames + 1))
            j = self.lib.joints[p][s : s + frames]
            root = self.lib.root[p][s : s + frames]
            if augment:
                yaw = float(rng.uniform(0, 2 * np.pi))
                j, root = yaw_rotate(j, yaw), yaw_rotate(root, yaw)
            self.last_root.append(root)
            mel = self.lib.mel[p]
            joints.append(j)
            self.last_genres.append(self.genre_ids[self.lib.genres[p] or ""])
            if mel is None:
                mels.append(np.zeros((frames * self.mpf, self.lib.rates.n_mels), np.float32))
            else:
                mels.append(mel[s * self.mpf : (s + frames) * self.mpf])
            b = self.lib.motion_beats[p]
            b = b[(b >= s) & (b < s + frames)] - s
            beats.append(b)
            nb.append(len(b))
            fps = self.lib.rates.motion_fps
            mb = self.lib.music_beats[p] * fps - s  # music beats in frames of this window
            self.last_music_beats.append(mb[(mb >= -3) & (mb < frames + 3)])
        return np.stack(joints), np.stack(mels), np.array(nb, np.float32), beats
