"""`choreograph vmc` and `choreograph record`: the avatar-side commands (registered by stream/cli/main.py)."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from typing import Any

from engine.errors import ConfigError

from .subscribe import subscribe
from .vmc import BONE_SETS, VMC_PORT, parse_bone_set


def host_port(text: str) -> tuple[str, int]:
    """HOST:PORT, HOST (the VMC port), [IPv6]:PORT or [IPv6]; an empty host is 127.0.0.1."""
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        port = rest[1:] if rest.startswith(":") else ""
    elif text.count(":") == 1:
        host, port = text.split(":")
    else:
        host, port = text, ""
    try:
        p = int(port) if port else VMC_PORT
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"bad port in {text!r}") from exc
    if not 0 < p < 65536:
        raise argparse.ArgumentTypeError(f"port {p} is out of range")
    return host or "127.0.0.1", p


def _port(text: str) -> int:
    try:
        p = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"bad port {text!r}") from exc
    if not 0 < p < 65536:
        raise argparse.ArgumentTypeError(f"port {p} is out of range")
    return p


def _bone_set(text: str) -> frozenset[str] | None:
    try:
        return parse_bone_set(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--bones: ")) from exc


def add_parser(sub: Any) -> None:
    v = sub.add_parser("vmc", help="drive a VTuber app: send the stream as VMC over OSC/UDP",
                       description="Subscribe to a pose stream and send each frame to a VMC receiver (VSeeFace, "
                                   "Warudo, VNyan, Unity EVMC4U) as one OSC bundle: /VMC/Ext/OK, /VMC/Ext/T, "
                                   "/VMC/Ext/Root/Pos and /VMC/Ext/Bone/Pos per bone (Unity HumanBodyBones names, "
                                   "Unity's left-handed axes). Reconnects when the server goes away. docs/vmc.md "
                                   "says how to set up each receiving app.")
    v.add_argument("url", nargs="+", metavar="URL", help="server address(es), e.g. ws://127.0.0.1:8765/poses "
                                                         "(several: tried in turn)")
    v.add_argument("--to", type=host_port, default=("127.0.0.1", VMC_PORT), metavar="HOST:PORT",
                   help=f"where the VMC receiver listens (default 127.0.0.1:{VMC_PORT})")
    v.add_argument("--port", type=_port, metavar="N", help="the receiver's UDP port (overrides the port in --to)")
    v.add_argument("--fps", type=int, default=None, choices=(20, 30, 60),
                   help="the send rate: bundles per second, one per frame of the stream at this rate (default: the "
                        "address's fps=, else 60)")
    v.add_argument("--bones", type=_bone_set, default=None, metavar="SET",
                   help=f"the bones to send: {' or '.join(BONE_SETS)} (hips and above: no legs, for seated "
                        "avatars), or a comma list of VRM or Unity names, e.g. hips,spine,chest,neck,head "
                        "(default all: every bone the stream carries)")
    v.set_defaults(func=run_vmc)

    r = sub.add_parser("record", help="record a pose stream to BVH, NPZ, VRM Animation or glTF",
                       description="Subscribe and write the frames of one stream to OUT.bvh (joint positions "
                                   "as a BVH file in metres, y up), OUT.npz (positions, rotations, times), OUT.vrma "
                                   "(VRM Animation of the bone rotations) or OUT.glb (the mannequin dancing). Stops "
                                   "after --seconds of music, at the end of the stream, or on Ctrl-C; missed "
                                   "frames are filled in.")
    r.add_argument("url", nargs="+", metavar="URL", help="server address(es), e.g. ws://127.0.0.1:8765/poses")
    r.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="file to write: .bvh, .npz, .vrma (VRM Animation) or .glb (the mannequin dancing)")
    r.add_argument("--seconds", type=float, metavar="N", help="seconds of music to record (default: the stream)")
    r.add_argument("--fps", type=int, default=None, choices=(20, 30, 60),
                   help="frames per second (default: the address's fps=, else 20)")
    r.set_defaults(func=run_record)


def _on_signals(stop: asyncio.Event) -> list[signal.Signals]:
    loop = asyncio.get_running_loop()
    done = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            done.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):
            pass
    return done


def _off_signals(sigs: list[signal.Signals]) -> None:
    loop = asyncio.get_running_loop()
    for sig in sigs:
        loop.remove_signal_handler(sig)


def run_vmc(args: argparse.Namespace) -> int:
    return asyncio.run(_vmc(args))


async def _vmc(args: argparse.Namespace) -> int:
    from .vmc import run_bridge

    host, port = args.to
    if args.port is not None:
        port = args.port
    sub = subscribe(args.url, args.fps, default_fps=60)
    stop = asyncio.Event()
    sigs = _on_signals(stop)
    stopper = asyncio.create_task(stop.wait())
    stopper.add_done_callback(lambda _: sub.close())
    which = next((f"bones: {k}" for k, v in BONE_SETS.items() if v == args.bones), f"{len(args.bones or ())} bones")
    print(f"choreograph vmc: {', '.join(sub.urls)} -> udp://{host}:{port} at {sub.fps} fps, {which} (Ctrl-C stops)",
          flush=True)
    try:
        sent = await run_bridge(sub, host, port, args.bones)
    finally:
        stopper.cancel()
        _off_signals(sigs)
    print(f"choreograph vmc: sent {sent} frames ({sub.missed} missed, {sub.reconnects} reconnects)", flush=True)
    return 0


def run_record(args: argparse.Namespace) -> int:
    from .record import FORMATS

    if not args.output.lower().endswith(FORMATS):
        raise ConfigError(f"{args.output}: give a .bvh or .npz file (positions), or .vrma or .glb (bone rotations)")
    if args.seconds is not None and not args.seconds > 0:
        raise ConfigError("--seconds must be positive")
    return asyncio.run(_record(args))


async def _record(args: argparse.Namespace) -> int:
    from .record import record, save

    sub = subscribe(args.url, args.fps, default_fps=20)
    stop = asyncio.Event()
    sigs = _on_signals(stop)
    print(f"choreograph record: {', '.join(sub.urls)} -> {args.output}"
          f"{f' ({args.seconds:g} s)' if args.seconds else ''} (Ctrl-C stops and writes)", file=sys.stderr, flush=True)
    try:
        rec = await record(sub, args.seconds, stop)
    finally:
        _off_signals(sigs)
    out = save(rec, args.output)
    print(f"wrote {out}: {rec.n_frames} frames at {rec.hello.fps} fps ({rec.n_frames / rec.hello.fps:.1f} s, "
          f"{rec.missed} missed and filled in)", flush=True)
    return 0
