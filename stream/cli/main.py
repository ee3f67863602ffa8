"""The `choreograph` command line: one module per command beside this one, and the clients' vmc and record.

The one module of stream/ that may import clients/ (to register their subcommands)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from engine.errors import ChoreoError

from . import (
    avatar,
    dance,
    devices,
    evaluate,
    library,
    relay,
    send_audio,
    serve,
    train,
    train_listener,
    train_motion_style,
    train_style,
    warmup,
)

log = logging.getLogger("choreograph")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="choreograph",
        description="ChoreoGraph Live: dance to music from a library of real recorded dance "
                    "(style-based clip selection, tempo-density warping, Dynamic Graph).")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for command in (library, train, train_motion_style, train_listener, train_style, dance, evaluate, serve, devices,
                    send_audio, relay, warmup, avatar):
        command.add_parser(sub)
    from clients import cli as clients_cli

    clients_cli.add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except ChoreoError as exc:
        print(f"choreograph: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("choreograph: interrupted", file=sys.stderr)
        return 130
