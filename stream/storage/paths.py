"""Where the installed package keeps its data: the default library and models, the bundled song, the viewer.

Imports nothing heavy, so `choreograph serve` can check the files before it loads anything."""

from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]
"""The ``stream`` package folder (package data lives under it: see pyproject's package-data)."""

ASSETS = PACKAGE / "assets"
DEFAULT_LIBRARY = ASSETS / "default_library.npz"
DEFAULT_MODELS = ASSETS / "models"
BUNDLED_MUSIC = ASSETS / "music"
"""The song a bare `choreograph serve` replays (the first audio file here)."""

WEB_DIST = PACKAGE / "web" / "dist"
"""The built viewer (``npm run build`` in web/ writes it; committed so the package serves it without Node)."""
