"""The package boundaries, checked on the source with ``ast`` (nothing is imported or run).

- engine/ is pure computation: no asyncio, sockets, sound devices, audio files, threads,
  subprocesses, clocks or HTTP, no import of stream/ or clients/, and no file I/O (builtin ``open``,
  ``Path.read_text/read_bytes/write_text/write_bytes``).
- The live core (hops, the live dancer, the timeline's sampling) is engine code, defined once: stream/
  wraps it in its event loop, threads and clocks, and never defines it again.
- clients/ never imports stream/; stream/ never imports clients/, except stream/cli/main.py, the one
  place allowed to wire the two together.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

ENGINE_FORBIDDEN_IMPORTS = frozenset({
    "asyncio", "socket", "websockets", "sounddevice", "soundfile", "stream", "clients",
    "threading", "subprocess", "http", "aiohttp",
    "concurrent", "multiprocessing", "_thread", "queue", "selectors", "signal", "ssl", "urllib", "nats", "uvloop",
    "time", "datetime",  # clocks: the engine counts samples; the server times its calls
})
FILE_IO_METHODS = frozenset({"read_text", "read_bytes", "write_text", "write_bytes"})
STREAM_MAY_IMPORT_CLIENTS = frozenset({"stream/cli/main.py"})


def module_name(path: Path, root: Path = REPO) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every module an import statement (at any depth) names.

    ``from a.b import c`` yields both ``a.b`` and ``a.b.c`` (c may be a submodule); relative
    imports are resolved against ``module``. Calls ``importlib.import_module("x")`` and
    ``__import__("x")`` with a literal name count as imports of x.
    """
    package = module.split(".") if is_package else module.split(".")[:-1]
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                up = node.level - 1
                if up > len(package):
                    found.append((node.lineno, "<relative import beyond the top level>"))
                    continue
                base = package[: len(package) - up]
                parts = base + (node.module.split(".") if node.module else [])
            else:
                parts = node.module.split(".") if node.module else []
            if parts:
                found.append((node.lineno, ".".join(parts)))
            found += [(node.lineno, ".".join(parts + [a.name])) for a in node.names if a.name != "*"]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            if name in ("import_module", "__import__"):
                found.append((node.lineno, node.args[0].value))
    return found


def file_io_calls(source: str) -> list[tuple[int, str]]:
    """(line, what) of every call to the builtin ``open`` or to a Path read/write method."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Call):
            continue
        if isinstance(node.func, ast.Name) and node.func.id == "open":
            found.append((node.lineno, "open()"))
        elif isinstance(node.func, ast.Attribute) and node.func.attr in FILE_IO_METHODS:
            found.append((node.lineno, f".{node.func.attr}()"))
        elif isinstance(node.func, ast.Attribute) and node.func.attr == "open" \
                and isinstance(node.func.value, ast.Name) and node.func.value.id in ("io", "os", "builtins"):
            found.append((node.lineno, f"{node.func.value.id}.open()"))
    return found


def top(name: str) -> str:
    return name.split(".")[0]


def sources(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def rel(path: Path) -> str:
    return path.relative_to(REPO).as_posix()


def imports_of(path: Path) -> list[tuple[int, str]]:
    return imported_modules(path.read_text(encoding="utf-8"), module_name(path), path.name == "__init__.py")


# ------------------------------------------------------------------ the checker itself


def test_checker_resolves_relative_imports_and_sees_nested_ones():
    src = (
        "import os, asyncio\n"
        "from . import features\n"
        "from ..stream import libfile\n"
        "from .models.style import MusicStyle\n"
        "def f():\n"
        "    import socket\n"
        "    importlib.import_module('subprocess')\n"
        "if TYPE_CHECKING:\n"
        "    from clients.viewer import View\n"
    )
    names = {n for _, n in imported_modules(src, "engine.library", is_package=False)}
    assert {"os", "asyncio", "engine.features", "stream", "stream.libfile", "engine.models.style",
            "engine.models.style.MusicStyle", "socket", "subprocess", "clients.viewer"} <= names
    names = {n for _, n in imported_modules("from . import dwm\nfrom .. import cli\n", "stream.importers", True)}
    assert names == {"stream.importers", "stream.importers.dwm", "stream", "stream.cli"}
    assert imported_modules("from ... import x\n", "engine.a", False)[0][1].startswith("<relative")


def test_checker_finds_file_io():
    src = (
        "with open('x') as f: pass\n"
        "Path('a').read_text()\n"
        "p.write_bytes(b'')\n"
        "io.open('y')\n"
        "np.load(buf)\n"
        "lib.clip_motion(3)\n"
    )
    assert [w for _, w in sorted(file_io_calls(src))] == ["open()", ".read_text()", ".write_bytes()", "io.open()"]


# ------------------------------------------------------------------ the boundaries

ENGINE_FILES = sources("engine")


def test_engine_sources_are_found():
    names = {rel(p) for p in ENGINE_FILES}
    assert {"engine/__init__.py", "engine/config.py", "engine/music/features.py",
            "engine/choreography/library.py"} <= names


@pytest.mark.parametrize("path", ENGINE_FILES, ids=rel)
def test_engine_is_pure(path: Path):
    bad = [f"{rel(path)}:{line}: imports {name}" for line, name in imports_of(path)
           if top(name) in ENGINE_FORBIDDEN_IMPORTS or name.startswith("<")]
    bad += [f"{rel(path)}:{line}: file I/O {what}"
            for line, what in file_io_calls(path.read_text(encoding="utf-8"))]
    assert not bad, "engine/ must stay pure (I/O belongs in stream/):\n" + "\n".join(bad)


@pytest.mark.parametrize("path", sources("clients"), ids=rel)
def test_clients_never_import_stream(path: Path):
    bad = [f"{rel(path)}:{line}: imports {name}" for line, name in imports_of(path) if top(name) == "stream"]
    assert not bad, "clients/ must not import stream/ (they talk over the wire):\n" + "\n".join(bad)


@pytest.mark.parametrize("path", [p for p in sources("stream") if rel(p) not in STREAM_MAY_IMPORT_CLIENTS], ids=rel)
def test_stream_never_imports_clients(path: Path):
    bad = [f"{rel(path)}:{line}: imports {name}" for line, name in imports_of(path) if top(name) == "clients"]
    assert not bad, "stream/ must not import clients/ (only stream/cli/main.py may):\n" + "\n".join(bad)


@pytest.mark.parametrize("path", sources("stream/live"), ids=rel)
def test_the_live_driver_never_imports_the_network_edge(path: Path):
    """stream/live drives sessions and hands frames to sinks; the network (stream/net: groups, rooms, the server)
    builds on it, never the other way round."""
    bad = [f"{rel(path)}:{line}: imports {name}" for line, name in imports_of(path)
           if name == "stream.net" or name.startswith("stream.net.")]
    assert not bad, "stream/live must not import stream/net:\n" + "\n".join(bad)


# ------------------------------------------------------------------ the live core

LIVE_CORE = {
    "engine/choreography/hops.py": {"Hop", "HopScheduler", "AudioConverter", "check_format", "engine_first_hop"},
    "engine/choreography/live.py": {"LiveDancer", "NodeFrames", "HopResult", "warm_up"},
    "engine/choreography/session.py": {"LiveSession", "Frame", "run_session", "dance_audio", "dance_live"},
    "engine/choreography/timeline.py": {"Timeline"},
}


def defined_names(path: Path) -> set[str]:
    """Top-level classes and functions a module defines."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {n.name for n in tree.body if isinstance(n, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))}


def test_the_live_core_is_engine_code_checked_for_purity():
    engine = {rel(p) for p in ENGINE_FILES}
    for module, names in LIVE_CORE.items():
        assert module in engine, f"{module} is not among the engine sources the purity test checks"
        assert names <= defined_names(REPO / module), f"{module} lacks {sorted(names - defined_names(REPO / module))}"


@pytest.mark.parametrize("path", sources("stream"), ids=rel)
def test_stream_does_not_define_the_live_core_again(path: Path):
    core = set().union(*LIVE_CORE.values())
    again = sorted(core & defined_names(path))
    assert not again, f"{rel(path)} defines {again}: the live core lives in engine/ (wrap it, do not copy it)"
