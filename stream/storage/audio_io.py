"""Decoding audio files (wav/ogg/flac/mp3, any rate and channel count) to mono at the engine rate, in blocks."""

from __future__ import annotations

import logging
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from engine.choreography.hops import AudioConverter, check_format
from engine.config import RATES
from engine.errors import InputError

log = logging.getLogger(__name__)

BLOCK_FRAMES = 1 << 16
"""File frames decoded at a time: memory stays a few blocks whatever the file's length."""

_DECODE_ERRORS = (sf.LibsndfileError, RuntimeError, ValueError, TypeError, OSError)


@dataclass(frozen=True)
class AudioFileInfo:
    """What a file's header says: its rate, channels and length in frames."""

    path: Path
    sample_rate: int
    channels: int
    frames: int

    @property
    def duration_s(self) -> float:
        return self.frames / self.sample_rate

    def out_samples(self, sample_rate: int = RATES.sample_rate) -> int:
        """Samples the decoder yields at ``sample_rate`` for the header's frames (soxr rounds half up)."""
        if sample_rate == self.sample_rate:
            return self.frames
        return (2 * self.frames * sample_rate + self.sample_rate) // (2 * self.sample_rate)


def _open(p: Path) -> sf.SoundFile:
    if not p.is_file():
        raise InputError(f"{p}: no such audio file")
    if p.stat().st_size == 0:
        raise InputError(f"{p}: empty audio file (0 bytes)")
    try:
        return sf.SoundFile(str(p))
    except _DECODE_ERRORS as exc:
        raise InputError(f"{p}: cannot decode audio ({_one_line(exc)})") from exc


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else exc.__class__.__name__


def probe_audio(path: str | Path) -> AudioFileInfo:
    """The file's header, checked: a readable format, 8..192 kHz, 1..8 channels, and a first block that decodes.

    InputError names the file and says why."""
    p = Path(path)
    with _open(p) as f:
        info = AudioFileInfo(p, int(f.samplerate), int(f.channels), int(f.frames))
        check_format(info.sample_rate, info.channels, str(p))
        try:
            first = f.read(min(BLOCK_FRAMES, max(info.frames, 1)), dtype="float32", always_2d=True)
        except _DECODE_ERRORS as exc:
            raise InputError(f"{p}: cannot decode audio ({_one_line(exc)})") from exc
    if info.frames <= 0 or first.shape[0] == 0:
        raise InputError(f"{p}: audio file holds no samples")
    return info


def decode_blocks(path: str | Path, sample_rate: int = RATES.sample_rate,
                  block_frames: int = BLOCK_FRAMES) -> Generator[np.ndarray, None, None]:
    """Decode a file block by block: (n,) mono float32 at ``sample_rate`` (soundfile -> AudioConverter).

    Memory is a few blocks, whatever the file's length; the concatenated blocks are exactly ``load_audio``.
    A file that stops decoding part-way (a truncated flac) yields what decoded before, and logs a warning
    naming the file and where it stopped. Close the iterator (or exhaust it) to close the file."""
    p = Path(path)
    with _open(p) as f:
        rate, channels, frames = int(f.samplerate), int(f.channels), int(f.frames)
        conv = AudioConverter(rate, channels, name=str(p), out_rate=sample_rate)
        done = 0
        while True:
            try:
                block = f.read(block_frames, dtype="float32", always_2d=True)
            except _DECODE_ERRORS as exc:
                if done == 0:
                    raise InputError(f"{p}: cannot decode audio ({_one_line(exc)})") from exc
                log.warning("%s: decoding stopped at %.2f s of %.2f s (%s): using what decoded", p,
                            done / rate, frames / rate, _one_line(exc))
                frames = done
                break
            if block.shape[0] == 0:
                break
            done += block.shape[0]
            out = conv.convert(block)
            if out.shape[0]:
                yield out
        if done == 0:
            raise InputError(f"{p}: audio file holds no samples")
        if done < frames:
            log.warning("%s: the header says %.2f s, the file holds %.2f s", p, frames / rate, done / rate)
        tail = conv.flush()
        if tail.shape[0]:
            yield tail


def load_audio(path: str | Path, sample_rate: int = RATES.sample_rate) -> np.ndarray:
    """Decode a whole audio file to (N,) mono float32 at sample_rate. InputError names the file.

    The same decoder as a replayed file (``decode_blocks``), so `choreograph dance` and `serve --replay`
    hear identical samples."""
    return np.concatenate(list(decode_blocks(path, sample_rate)))
