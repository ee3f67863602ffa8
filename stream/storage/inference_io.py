"""Inference exports: a checkpoint's serving weights as an npz without pickles, next to it (``style.pt`` ->
``style.infer.npz``), so that serving never imports torch.

An export holds ``__export__`` (JSON as uint8: format, version, the source checkpoint's file name and sha256, and
the checkpoint's plain fields with every array replaced by ``{"__array__": NAME}``) and the arrays by NAME. It is
written whenever a checkpoint is saved (``stream.storage.model_io``); a reader compares the sha256 with the
checkpoint beside it, so a retrained checkpoint is never served through the weights of the one before."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from engine.errors import CheckpointError

from .fileio import NPZ_ERRORS, atomic_path

log = logging.getLogger(__name__)
EXPORT_FORMAT = "choreograph-inference"
EXPORT_VERSION = 1
SUFFIX = ".infer.npz"
_HASHES: dict[tuple[str, int, int], str] = {}


def export_path(checkpoint: str | Path) -> Path:
    """Where a checkpoint's export lives: beside it, ``NAME.infer.npz``."""
    p = Path(checkpoint)
    return p.with_name(p.stem + SUFFIX)


def file_sha256(path: str | Path) -> str:
    """The sha256 of a file's contents, computed once per process for an unchanged file (size, mtime)."""
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        with open(p, "rb") as f:
            _HASHES[key] = hashlib.file_digest(f, "sha256").hexdigest()
    return _HASHES[key]


def _is_array(v: Any) -> bool:
    return isinstance(v, np.ndarray) or (hasattr(v, "detach") and hasattr(v, "numpy"))


def _flatten(obj: Any, name: str, arrays: dict[str, np.ndarray]) -> Any:
    if _is_array(obj):
        a = obj if isinstance(obj, np.ndarray) else obj.detach().cpu().numpy()
        arrays[name] = np.ascontiguousarray(a)
        return {"__array__": name}
    if isinstance(obj, Mapping):
        if not all(isinstance(k, str) for k in obj):
            raise CheckpointError(f"{name or 'checkpoint'}: keys must be strings to export")
        return {k: _flatten(v, f"{name}/{k}" if name else k, arrays) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_flatten(v, f"{name}/{i}", arrays) for i, v in enumerate(obj)]
    return obj


def _unflatten(obj: Any, arrays: Mapping[str, np.ndarray], used: set[str], where: Path) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__array__"}:
            name = obj["__array__"]
            if name not in arrays:
                raise CheckpointError(f"{where}: array {name!r} is missing")
            used.add(name)
            return arrays[name]
        return {k: _unflatten(v, arrays, used, where) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unflatten(v, arrays, used, where) for v in obj]
    return obj


def write_export(checkpoint: dict[str, Any], source: str | Path) -> Path:
    """Export ``checkpoint`` (a dict of plain types and arrays or tensors: only what serving reads) as the
    export of the checkpoint file ``source`` (which must exist: its sha256 goes in). Atomic; returns the path."""
    src = Path(source)
    arrays: dict[str, np.ndarray] = {}
    tree = _flatten(checkpoint, "", arrays)
    head = {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "source": src.name,
            "source_sha256": file_sha256(src), "checkpoint": tree}
    try:
        blob = json.dumps(head, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{src}: the checkpoint has fields an export cannot hold ({exc})") from exc
    out = export_path(src)
    with atomic_path(out) as tmp, open(tmp, "wb") as f:
        np.savez(f, __export__=np.frombuffer(blob, np.uint8), **arrays)  # type: ignore[arg-type]
    return out


def read_export(path: str | Path, source: str | Path | None = None) -> dict[str, Any] | None:
    """The checkpoint dict (numpy arrays for its tensors) of an export, or None when ``source`` (the checkpoint it
    was exported from) exists and its contents changed since (stale). CheckpointError when it is not a readable
    export of this version, or holds arrays its header does not name."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except NPZ_ERRORS as exc:
        raise CheckpointError(f"{p}: corrupt or unreadable inference export ({exc})") from exc
    try:
        head = json.loads(bytes(arrays.pop("__export__")).decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{p}: not a ChoreoGraph inference export") from exc
    if not isinstance(head, dict) or head.get("format") != EXPORT_FORMAT:
        raise CheckpointError(f"{p}: not a ChoreoGraph inference export")
    if head.get("version") != EXPORT_VERSION:
        raise CheckpointError(f"{p}: inference export version {head.get('version')}, this build reads {EXPORT_VERSION}")
    if source is not None and Path(source).is_file() and file_sha256(source) != head.get("source_sha256"):
        return None
    used: set[str] = set()
    ck = _unflatten(head.get("checkpoint"), arrays, used, p)
    if extra := sorted(set(arrays) - used):
        raise CheckpointError(f"{p}: arrays the header does not name: {extra[:5]}")
    if not isinstance(ck, dict):
        raise CheckpointError(f"{p}: not a ChoreoGraph inference export")
    return ck


def load_serving(source: Path, load_checkpoint: Callable[[Path], dict[str, Any]],
                 serving: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
    """The serving part of the checkpoint ``source``: from its export when that is there and fresh; else (missing
    or stale, with a warning) loaded with torch (``load_checkpoint``), cut to ``serving(checkpoint)`` and exported
    for the next start (a read-only folder: a warning, served from memory)."""
    exp = export_path(source)
    if exp.is_file():
        ck = read_export(exp, source)
        if ck is not None:
            return ck
        log.warning("%s is stale (%s changed since it was exported): rebuilding it with torch", exp, source.name)
    elif source.is_file():
        log.warning("%s has no inference export: building %s with torch (once)", source, exp.name)
    ck = serving(load_checkpoint(source))
    try:
        write_export(ck, source)
    except OSError as exc:
        log.warning("could not write %s (%s): the next start builds it again", exp, exc)
    arrays: dict[str, np.ndarray] = {}
    return _unflatten(_flatten(ck, "", arrays), arrays, set(), exp)  # tensors as numpy arrays, as an export reads
