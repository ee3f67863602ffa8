"""`choreograph devices`: the audio input devices PortAudio sees (for `serve --mic` and `send-audio --mic`)."""

from __future__ import annotations

import argparse
from typing import Any


def device_arg(text: str) -> int | str:
    """An input device as given on the command line: its index, or (part of) its name."""
    return int(text) if text.isdigit() else text


def add_parser(sub: Any) -> None:
    d = sub.add_parser("devices", help="list audio input devices", description="List the input devices "
                       "PortAudio sees (for `serve --mic DEVICE` and `send-audio --mic DEVICE`).")
    d.set_defaults(func=run_devices)


def run_devices(args: argparse.Namespace) -> int:
    from ..live.sources import input_devices

    devs = input_devices()
    if not devs:
        print("no audio input devices found")
        return 0
    for d in devs:
        mark = "*" if d["default"] else " "
        print(f"{mark} {d['index']:>3}  {d['name']}  ({d['hostapi']}, {d['channels']} ch, {d['sample_rate']:g} Hz)")
    return 0
