"""Reading and writing model checkpoint files (torch.save / torch.load(weights_only=True))."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from engine.errors import CheckpointError
from engine.models.bundle import ModelBundle
from engine.models.listen import ListenerModel
from engine.models.style_heads import StyleHeads

from .fileio import atomic_path
from .paths import DEFAULT_MODELS

STYLE_FILE = "style.pt"
TEMPO_FILE = "tempo.pt"
LISTENER_FILE = "listener.pt"
HEADS_FILE = "style_heads.pt"


def save_checkpoint(obj: dict[str, Any], path: str | Path) -> Path:
    """torch.save atomically (temporary file, then rename)."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        obj = torch.load(str(p), map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{p}: corrupt or unreadable checkpoint ({exc.__class__.__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
    if not isinstance(obj, dict):
        raise CheckpointError(f"{p}: not a ChoreoGraph checkpoint")
    return obj


def save_models(bundle: ModelBundle, out_dir: str | Path, meta: dict[str, Any]) -> list[Path]:
    cks = bundle.to_checkpoints(meta)
    d = Path(out_dir)
    return [save_checkpoint(cks["style"], d / STYLE_FILE), save_checkpoint(cks["tempo"], d / TEMPO_FILE)]


def load_models(model_dir: str | Path | None = None) -> ModelBundle:
    """Load style.pt and tempo.pt from a folder (the embedded default models when None)."""
    d = Path(model_dir) if model_dir is not None else DEFAULT_MODELS
    if not d.is_dir():
        raise CheckpointError(f"{d}: no such model folder")
    return ModelBundle.from_checkpoints(load_checkpoint(d / STYLE_FILE), load_checkpoint(d / TEMPO_FILE), str(d))


def listener_path(model_dir: str | Path | None = None) -> Path:
    """The listener checkpoint of a model folder, or the embedded default's when the folder has none (the
    listener hears audio only: it does not depend on the library the other models were trained with)."""
    d = Path(model_dir) if model_dir is not None else DEFAULT_MODELS
    return d / LISTENER_FILE if (d / LISTENER_FILE).is_file() else DEFAULT_MODELS / LISTENER_FILE


def load_listener(model_dir: str | Path | None = None) -> ListenerModel:
    """The listener's classifier (engine.models.listen) from ``listener_path(model_dir)``; CheckpointError naming
    the file when it is missing or not a listener checkpoint of this build."""
    p = listener_path(model_dir)
    return ListenerModel.from_checkpoint(load_checkpoint(p), str(p))


def save_listener(model: ListenerModel, path: str | Path) -> Path:
    return save_checkpoint(model.to_checkpoint(), path)


def load_style_heads(model_dir: str | Path | None = None) -> StyleHeads | None:
    """The music's style heads (engine.models.style_heads) of a model folder; None when it has none (``auto``
    then decides the family from the S_m distance alone). CheckpointError naming the file when it is not a
    style-heads checkpoint of this build. The heads read S_m's outputs: the caller checks ``s_m_digest``."""
    d = Path(model_dir) if model_dir is not None else DEFAULT_MODELS
    p = d / HEADS_FILE
    if not p.is_file():
        return None
    return StyleHeads.from_checkpoint(load_checkpoint(p), str(p))


def save_style_heads(heads: StyleHeads, path: str | Path) -> Path:
    return save_checkpoint(heads.to_checkpoint(), path)
