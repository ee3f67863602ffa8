"""`choreograph relay`: a stateless edge that fans a broker's rooms out to viewers (same protocol as serve)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import time
from typing import Any

from engine.errors import ConfigError

from ..broker.subjects import DEFAULT_BROKER, DEFAULT_NAMESPACE
from ..net.config import RelayConfig
from .serve import add_edge_args, edge_settings
from .signals import install_signals, remove_signals

log = logging.getLogger(__name__)


def add_parser(sub: Any) -> None:
    d = RelayConfig  # the defaults
    r = sub.add_parser(
        "relay", help="serve viewers from a broker (scale-out edge; no engine)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Subscribe to the rooms viewers ask for on a NATS broker and fan their frames out over\n"
                    "WebSockets exactly as `choreograph serve` does: the same /poses[/ROOM]?fps=20|30|60 paths,\n"
                    "the same hello first, the same bounded latest-frame-wins queue per viewer. Engines publish\n"
                    "with `choreograph serve --broker URL`; run as many relays as viewers need, on any machine\n"
                    "that reaches the broker. The relay keeps no state: kill it and its viewers reconnect to\n"
                    "another; it rides out broker and engine restarts by itself.",
        epilog="examples:\n"
               "  choreograph relay --broker nats://127.0.0.1:4222 --port 8766\n"
               "  choreograph relay --broker nats://10.0.0.5:4222,nats://10.0.0.6:4222 --host 0.0.0.0\n"
               "  viewers: ws://HOST:8766/poses?fps=30 (default room), ws://HOST:8766/poses/ROOM?fps=60")
    r.add_argument("--broker", default=DEFAULT_BROKER, metavar="URL",
                   help=f"NATS server(s), comma-separated, optionally ?namespace=NS (default {DEFAULT_BROKER}; "
                        f"JetStream must be on: nats-server -js)")
    r.add_argument("--namespace", default=None, metavar="NS",
                   help=f"subject and bucket prefix shared with the engines (default {DEFAULT_NAMESPACE})")
    add_edge_args(r, r, d, "--max-viewers")
    r.add_argument("--linger", type=float, default=d.linger_s, metavar="S",
                   help=f"keep a room's broker subscription S seconds after its last subscriber left (default "
                        f"{d.linger_s:g})")
    r.set_defaults(func=run_relay)


def run_relay(args: argparse.Namespace) -> int:
    from ..net.starting import run_event_loop

    return run_event_loop(_relay(args, time.monotonic()))


async def _relay(args: argparse.Namespace, t0: float) -> int:
    from ..broker.relay import Relay
    from ..broker.subjects import BrokerAddress

    addr = BrokerAddress.parse(args.broker, args.namespace)
    _raise_fd_limit(args.max_subscribers + 256)
    cfg = RelayConfig(**edge_settings(args), linger_s=max(0.0, args.linger))
    relay = Relay(addr, cfg)
    try:
        await relay.start()
    except OSError as exc:
        raise ConfigError(f"cannot listen on {args.host}:{args.port}: {exc}") from exc
    stop = asyncio.Event()
    sigs = install_signals(stop, "relay", "closing viewers")
    print(f"choreograph relay: ready in {time.monotonic() - t0:.1f} s (broker {addr.display})", flush=True)
    print(f"  viewer   {relay.url('/')}" + ("" if relay.static.built else "   (not built)"), flush=True)
    print(f"  poses    {relay.url('/poses?fps=20')}   (default room; /poses/ROOM for another; fps=20, 30 or 60)",
          flush=True)
    print(f"  health   {relay.url('/healthz')}", flush=True)
    print(f"  metrics  {relay.url('/metrics')}", flush=True)
    print("Ctrl-C stops.", flush=True)
    try:
        await stop.wait()
    finally:
        await relay.stop()
        remove_signals(sigs)
    print("choreograph relay: stopped", flush=True)
    return 0


def _raise_fd_limit(want: int) -> None:
    """One socket per viewer: lift the soft open-file limit towards ``want`` (up to the hard limit)."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        target = want if hard == resource.RLIM_INFINITY else min(want, hard)
        if soft != resource.RLIM_INFINITY and soft < target:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ImportError, ValueError, OSError) as exc:  # not POSIX, or not allowed: keep the limit there is
        log.debug("open-file limit unchanged: %s", exc)


