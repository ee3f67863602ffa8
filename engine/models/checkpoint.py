"""The header every small checkpoint dictionary carries (format name, version), checked the same way for all."""

from __future__ import annotations

from typing import Any

from ..errors import CheckpointError


def checked_config(ck: Any, fmt: str, version: int, kind: str, where: str) -> dict[str, Any]:
    """The ``config`` of checkpoint dict ``ck`` once its ``format`` is ``fmt`` and its ``version`` this build's;
    CheckpointError naming ``where`` otherwise (``kind``: what the checkpoint is, in words)."""
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise CheckpointError(f"{where}: not a {kind} checkpoint")
    if ck.get("version") != version:
        raise CheckpointError(f"{where}: {kind} format version {ck.get('version')}, this build reads {version}")
    cfg = ck.get("config") or {}
    if not isinstance(cfg, dict):
        raise CheckpointError(f"{where}: its config is not a mapping")
    return cfg
