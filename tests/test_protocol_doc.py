"""docs/protocol.md states the protocol version the codec speaks, wherever it writes one."""

import re
from pathlib import Path

from engine.wire import PROTOCOL_VERSION

DOC = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def test_every_version_in_the_protocol_doc_is_the_codecs() -> None:
    text = DOC.read_text(encoding="utf-8")
    found = [int(v) for v in re.findall(r"\bv: (\d+)", text)]  # message examples: {type: "audio", v: 3, ...}
    found += [int(v) for v in re.findall(r'\| `"\w+"`, (\d+) \|', text)]  # table rows: | `type`, `v` | `"hello"`, 3 |
    found += [int(v) for v in re.findall(r"protocol (?:version|v)\D{0,4}(\d+)", text)]  # prose and the title
    assert len(found) >= 4, "the doc's versions were not found: has its format changed?"
    assert set(found) == {PROTOCOL_VERSION}, (
        f"docs/protocol.md names versions {sorted(set(found))}, the codec speaks {PROTOCOL_VERSION}")
