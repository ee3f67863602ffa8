"""Atomic file output (written beside the target, then renamed over it), the cache folder, and what reading a
stored .npz raises."""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

NPZ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)
"""What ``np.load`` of an .npz and reading its arrays raise for a missing, truncated or corrupt file (a truncated
copy is a BadZipFile, a damaged member a zlib.error): the readers of the library, the clip-index cache and the
inference exports catch these."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(out: str | Path) -> Iterator[Path]:
    """Yield a temporary path in ``out``'s folder; on success it is renamed over ``out`` (mode 0644
    less the umask), on any failure it is removed and the error propagates."""
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(out: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``out`` atomically (flushed and fsynced before the rename)."""
    target = Path(out)
    with atomic_path(target) as tmp:
        with os.fdopen(os.open(tmp, os.O_WRONLY | os.O_TRUNC), "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return target


def cache_dir() -> Path:
    """Where derived per-clip features are cached ($CHOREOGRAPH_CACHE, else $XDG_CACHE_HOME/choreograph)."""
    env = os.environ.get("CHOREOGRAPH_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "choreograph"
