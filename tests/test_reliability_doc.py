"""docs/reliability.md names only tests that exist: every case in its tables is automated."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "reliability.md"


def _aliases(text: str) -> dict[str, str]:
    """The abbreviations the document defines: ``hi::`` = ``stream/storage/test_hardening_inputs.py::``."""
    return dict(re.findall(r"`(\w+)::`\s+=\s+`([\w/.]+\.py)::`", text))


def test_every_test_the_reliability_table_names_exists():
    text = DOC.read_text()
    aliases = _aliases(text)
    assert aliases, "the abbreviations paragraph is missing"
    named: list[tuple[str, str]] = []
    last_file = ""
    for ref in re.findall(r"`([\w/.:]+)`", text):
        if "::" not in ref:
            continue
        file, _, name = ref.partition("::")
        if not name:
            continue
        if file in aliases:
            file = aliases[file]
        elif file == "":
            file = last_file  # "`::test_x`" continues the file named just before
        last_file = file
        named.append((file, name))
    assert len(named) > 40
    for file, name in named:
        path = REPO / "tests" / file
        assert path.is_file(), f"{file} (named in docs/reliability.md) does not exist"
        assert re.search(rf"^(async )?def {re.escape(name)}\(", path.read_text(), re.M), \
            f"{file}::{name} (named in docs/reliability.md) does not exist"


def test_every_bench_command_the_reliability_table_names_exists():
    for script in re.findall(r"bench/(\w+\.py)", DOC.read_text()):
        assert (REPO / "bench" / script).is_file(), script
