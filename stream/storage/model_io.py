"""Reading and writing model checkpoint files (torch.save / torch.load(weights_only=True)) and the inference
exports beside them that serving reads without torch (stream.storage.inference_io)."""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from engine.errors import CheckpointError
from engine.models.listen import ListenerModel
from engine.models.numpy_infer import SERVING_MODULES, MusicModels
from engine.models.style_heads import StyleHeads, state_digest

from .fileio import atomic_path
from .inference_io import export_path, load_serving, write_export
from .paths import DEFAULT_MODELS

if TYPE_CHECKING:
    from engine.models.bundle import ModelBundle

STYLE_FILE = "style.pt"
TEMPO_FILE = "tempo.pt"
LISTENER_FILE = "listener.pt"
HEADS_FILE = "style_heads.pt"


def save_checkpoint(obj: dict[str, Any], path: str | Path) -> Path:
    """torch.save atomically (temporary file, then rename)."""
    import torch

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)
    return Path(path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A torch checkpoint file (weights_only): CheckpointError when it is missing, corrupt or not a dict."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    import torch

    try:
        obj = torch.load(str(p), map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{p}: corrupt or unreadable checkpoint ({exc.__class__.__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
    if not isinstance(obj, dict):
        raise CheckpointError(f"{p}: not a ChoreoGraph checkpoint")
    return obj


def serving_part(ck: dict[str, Any]) -> dict[str, Any]:
    """What serving reads of a style or tempo checkpoint: all but the motion side's weights (S_d, T_d, T'_d)."""
    keep = SERVING_MODULES.get(str(ck.get("kind")), ())
    state = ck.get("state")
    return {**ck, "state": {k: v for k, v in state.items() if k in keep}} if isinstance(state, dict) else ck


def _save_with_export(ck: dict[str, Any], path: str | Path,
                      serving: Callable[[dict[str, Any]], dict[str, Any]] = dict) -> Path:
    """A checkpoint dict and, beside it, its inference export of ``serving(ck)`` (stream.storage.inference_io)."""
    out = save_checkpoint(ck, path)
    write_export(serving(ck), out)
    return out


def save_models(bundle: ModelBundle, out_dir: str | Path, meta: dict[str, Any]) -> list[Path]:
    """style.pt and tempo.pt, each with its inference export."""
    cks = bundle.to_checkpoints(meta)
    d = Path(out_dir)
    return [_save_with_export(cks["style"], d / STYLE_FILE, serving_part),
            _save_with_export(cks["tempo"], d / TEMPO_FILE, serving_part)]


def save_style_checkpoint(bundle: ModelBundle, out_dir: str | Path, meta: dict[str, Any]) -> Path:
    """style.pt (S_m, S_d, B_m) alone, with its inference export: for training that changed only the style side."""
    return _save_with_export(bundle.to_checkpoints(meta)["style"], Path(out_dir) / STYLE_FILE, serving_part)


def _present(checkpoint: Path) -> bool:
    """Whether a checkpoint is there, as its torch file or its inference export."""
    return checkpoint.is_file() or export_path(checkpoint).is_file()


def _model_dir(model_dir: str | Path | None) -> Path:
    d = Path(model_dir) if model_dir is not None else DEFAULT_MODELS
    if not d.is_dir():
        raise CheckpointError(f"{d}: no such model folder")
    return d


def load_models(model_dir: str | Path | None = None) -> ModelBundle:
    """Load style.pt and tempo.pt from a folder (the embedded default models when None) with torch: every module,
    for training, evaluation and building clip indexes (serving reads ``load_music_models``)."""
    from engine.models.bundle import ModelBundle

    d = _model_dir(model_dir)
    return ModelBundle.from_checkpoints(load_checkpoint(d / STYLE_FILE), load_checkpoint(d / TEMPO_FILE), str(d))


def load_music_models(model_dir: str | Path | None = None) -> MusicModels:
    """S_m, B_m and T_m of a model folder for numpy inference, from the inference exports beside style.pt and
    tempo.pt (built with torch, with a warning, when missing or stale): serving never imports torch."""
    d = _model_dir(model_dir)
    style = load_serving(d / STYLE_FILE, load_checkpoint, serving_part)
    tempo = load_serving(d / TEMPO_FILE, load_checkpoint, serving_part)
    state = style.get("state")
    if not isinstance(state, dict) or not isinstance(state.get("music_style"), dict):
        raise CheckpointError(f"{d / STYLE_FILE}: no weights for music_style")
    return MusicModels.from_checkpoints(style, tempo, str(d), state_digest(state["music_style"]))


def listener_path(model_dir: str | Path | None = None) -> Path:
    """The listener checkpoint of a model folder, or the embedded default's when the folder has none (the
    listener hears audio only: it does not depend on the library the other models were trained with)."""
    d = Path(model_dir) if model_dir is not None else DEFAULT_MODELS
    return d / LISTENER_FILE if _present(d / LISTENER_FILE) else DEFAULT_MODELS / LISTENER_FILE


def load_listener(model_dir: str | Path | None = None) -> ListenerModel:
    """The listener's classifier (engine.models.listen) from ``listener_path(model_dir)``; CheckpointError naming
    the file when it is missing or not a listener checkpoint of this build."""
    p = listener_path(model_dir)
    return ListenerModel.from_checkpoint(load_serving(p, load_checkpoint, dict), str(p))


def save_listener(model: ListenerModel, path: str | Path) -> Path:
    """The listener checkpoint and its inference export."""
    return _save_with_export(model.to_checkpoint(), path)


def load_style_heads(model_dir: str | Path | None = None) -> StyleHeads | None:
    """The music's style heads (engine.models.style_heads) of a model folder; None when it has none (``auto``
    then decides the family from the S_m distance alone). CheckpointError naming the file when it is not a
    style-heads checkpoint of this build. The heads read S_m's outputs: the caller checks ``s_m_digest``."""
    d = Path(model_dir) if model_dir is not None else DEFAULT_MODELS
    p = d / HEADS_FILE
    if not _present(p):
        return None
    return StyleHeads.from_checkpoint(load_serving(p, load_checkpoint, dict), str(p))


def save_style_heads(heads: StyleHeads, path: str | Path) -> Path:
    """The style-heads checkpoint and its inference export."""
    return _save_with_export(heads.to_checkpoint(), path)
