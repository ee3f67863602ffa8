"""Checkpoint dictionaries' headers (format, version, what they were trained for), checked the same way for all."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from ..config import Rates
from ..errors import CheckpointError
from ..motion.skeleton import Skeleton


def checked_config(ck: Any, fmt: str, version: int, kind: str, where: str, remedy: str = "") -> dict[str, Any]:
    """The ``config`` of checkpoint dict ``ck`` once its ``format`` is ``fmt`` and its ``version`` this build's;
    CheckpointError naming ``where`` otherwise (``kind``: what the checkpoint is, in words; ``remedy``: what to do
    about another version, e.g. the command that makes a new one)."""
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise CheckpointError(f"{where}: not a {kind} checkpoint")
    if ck.get("version") != version:
        raise CheckpointError(f"{where}: {kind} format version {ck.get('version')}, this build reads {version}"
                              + (f"; {remedy}" if remedy else ""))
    cfg = ck.get("config") or {}
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{where}: its config is not a mapping")
    return cfg


def check_style_tempo(style: Any, tempo: Any, version: int, where: str) -> None:
    """The style and tempo checkpoint dicts (engine.models.bundle) of this build's format, made for one skeleton and
    one set of rates; CheckpointError naming ``where`` otherwise. Torch bundle and numpy models read them alike."""
    for ck, kind in ((style, "style"), (tempo, "tempo")):
        if not isinstance(ck, Mapping) or ck.get("kind") != kind:
            raise CheckpointError(f"{where}: not a {kind} checkpoint")
        if ck.get("format_version") != version:
            raise CheckpointError(f"{where}: {kind} checkpoint format version {ck.get('format_version')}, "
                                  f"this build reads {version}")
    if style.get("skeleton") != tempo.get("skeleton") or style.get("rates") != tempo.get("rates"):
        raise CheckpointError(f"{where}: style and tempo checkpoints were trained for different skeletons or rates")
    if style.get("fingerprint") != tempo.get("fingerprint") or not _same_norm(style.get("norm"), tempo.get("norm")):
        # T_m runs on the style run's mel normalisation: a pair from two runs (a copy interrupted between the two
        # files, a tempo.pt taken from another folder) would feed it numbers it was not trained on
        raise CheckpointError(f"{where}: style and tempo checkpoints come from different training runs (their "
                              "library fingerprint or normalisation differ); use the two files of one run")


def _same_norm(a: Any, b: Any) -> bool:
    """Two checkpoints' normalisation dicts (arrays or CPU tensors) hold the same keys and values."""
    if not isinstance(a, Mapping) or not isinstance(b, Mapping) or set(a) != set(b):
        return a is None and b is None
    return all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


def check_trained_for(models_skeleton: Skeleton, models_rates: Rates, skeleton: Skeleton, rates: Rates,
                      where: str) -> None:
    """CheckpointError if models trained for ``models_skeleton`` and ``models_rates`` do not fit a library's."""
    if skeleton != models_skeleton:
        raise CheckpointError(
            f"{where}: models were trained for skeleton {models_skeleton.name} ({models_skeleton.n_joints} joints), "
            f"the library has {skeleton.name} ({skeleton.n_joints} joints)")
    if rates != models_rates:
        raise CheckpointError(f"{where}: models were trained with other rates than the library's")
