"""`choreograph serve`: listen to music (a replayed file, a microphone, publishers) and stream a dance."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from engine.config import FULL_LATENCY_S, MODES, check_latency
from engine.errors import ConfigError, InputError

from ..live.clock import Clock
from ..net.config import RelayConfig, ServerConfig
from ..net.security import SUBSCRIBER_TOKEN_ENV, TOKEN_ENV
from ..net.urls import DEFAULT_ROOM, ROOM_NAME, address
from ..storage.paths import BUNDLED_MUSIC, DEFAULT_LIBRARY, DEFAULT_MODELS
from .dance import add_engine_args, engine_config
from .devices import device_arg
from .signals import install_signals, remove_signals

if TYPE_CHECKING:  # numpy, soundfile and soxr wait until the port answers
    from ..live.sources import Source

log = logging.getLogger(__name__)
AUDIO_EXTS = (".ogg", ".wav", ".flac", ".mp3")


def latency_arg(text: str) -> float:
    """Seconds >= 0, or 'full' (the 4-s window plus one hop: identical to `choreograph dance`)."""
    if text.strip().lower() == "full":
        return FULL_LATENCY_S
    try:
        return check_latency(float(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"latency must be seconds or 'full', got {text!r}") from exc
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def room_arg(text: str) -> tuple[str, str, str]:
    """NAME=replay:FILE | NAME=mic[:DEVICE] | NAME=ingest -> (name, kind, argument)."""
    name, eq, spec = text.partition("=")
    kind, _, arg = spec.partition(":")
    if not eq or not ROOM_NAME.match(name) or name == DEFAULT_ROOM:
        raise argparse.ArgumentTypeError(f"bad room {text!r}: NAME=SOURCE with NAME of 1-64 letters, digits, "
                                         f"'-' or '_' (not {DEFAULT_ROOM!r})")
    if kind not in ("replay", "mic", "ingest") or (kind == "replay" and not arg) or (kind == "ingest" and arg):
        raise argparse.ArgumentTypeError(f"bad room source {spec!r}: replay:FILE, mic[:DEVICE] or ingest")
    return name, kind, arg


def room_style_arg(text: str) -> tuple[str, str]:
    """NAME=STYLE -> (name, style); the style is checked against the library when the rooms start."""
    name, eq, style = text.partition("=")
    if not eq or not style or not (ROOM_NAME.match(name) or name == DEFAULT_ROOM):
        raise argparse.ArgumentTypeError(f"bad room style {text!r}: NAME=STYLE (e.g. stage-b=street)")
    return name, style


def room_mode_arg(text: str) -> tuple[str, str]:
    """NAME=MODE -> (name, mode) with MODE one of auto, dance, idle."""
    name, eq, mode = text.partition("=")
    if not eq or mode.strip().lower() not in MODES or not (ROOM_NAME.match(name) or name == DEFAULT_ROOM):
        raise argparse.ArgumentTypeError(f"bad room mode {text!r}: NAME=MODE with MODE one of {', '.join(MODES)} "
                                         f"(e.g. stage-b=dance)")
    return name, mode.strip().lower()


def bundled_song() -> Path | None:
    """The song shipped in stream/assets/music (replayed by a bare `choreograph serve`), if any."""
    if not BUNDLED_MUSIC.is_dir():
        return None
    songs = sorted(p for p in BUNDLED_MUSIC.iterdir() if p.suffix.lower() in AUDIO_EXTS)
    return songs[0] if songs else None


def add_edge_args(p: Any, access: Any, d: type[ServerConfig | RelayConfig], max_flag: str) -> None:
    """The flags a server and a relay share, defaults from their config class ``d``: where to listen (on ``p``),
    and how subscribers are treated (on ``access``; ``max_flag`` names the subscriber limit's flag)."""
    p.add_argument("--host", default=d.host, help=f"address to bind (default {d.host}: this machine only)")
    p.add_argument("--port", type=int, default=d.port, help=f"port (default {d.port}; 0: any free port)")
    p.add_argument("--stall", type=float, default=d.stall_s, metavar="S",
                   help=f"close a subscriber that reads nothing for S seconds while frames wait "
                        f"(default {d.stall_s:g})")
    access.add_argument("--subscriber-token", metavar="T", default=os.environ.get(SUBSCRIBER_TOKEN_ENV),
                        help=f"subscribers must present this token (browsers: ?token=T; default: "
                             f"${SUBSCRIBER_TOKEN_ENV}, none: anyone may watch)")
    access.add_argument("--allow-origin", action="append", metavar="ORIGIN",
                        help="browser pages (e.g. https://show.example) that may connect; repeatable (default: "
                             "any page may watch, no page may publish or change a room's style or mode)")
    access.add_argument(max_flag, dest="max_subscribers", type=int, default=d.max_subscribers, metavar="N",
                        help=f"subscribers (over all rooms) before new ones get HTTP 503 "
                             f"(default {d.max_subscribers})")
    access.add_argument("--open-timeout", type=float, default=d.open_timeout_s, metavar="S",
                        help=f"a connection's handshake must arrive within S seconds (default {d.open_timeout_s:g}; "
                             f"slow clients are cut)")


def edge_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields ``add_edge_args``' flags give (for ServerConfig or RelayConfig)."""
    return dict(host=args.host, port=args.port, stall_s=args.stall, subscriber_token=args.subscriber_token,
                allowed_origins=tuple(args.allow_origin) if args.allow_origin else None,
                max_subscribers=args.max_subscribers, open_timeout_s=args.open_timeout)


def add_parser(sub: Any) -> None:
    d = ServerConfig  # the defaults
    s = sub.add_parser("serve", help="listen to music and stream a dance over WebSockets",
                       description="Dance to music as it plays and stream the poses to every subscriber of "
                                   "ws://HOST:PORT/poses?fps=20|30|60. Without a source option it replays the "
                                   "bundled song in a loop.")
    src = s.add_mutually_exclusive_group()
    src.add_argument("--replay", metavar="FILE",
                     help="replay an audio file as if it were live; the server stops when it ends (--loop: never), "
                          "unless other rooms (--room, --rooms-on-demand) go on")
    src.add_argument("--mic", nargs="?", const="", metavar="DEVICE",
                     help="listen to an input device (index or name; default: the system's default input)")
    src.add_argument("--ingest", action="store_true", help="take audio from a publisher on ws://HOST:PORT/ingest")
    s.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="replay speed (default 1: real time); every room shares it, so not with a mic, ingest or "
                        "on-demand room")
    s.add_argument("--loop", action="store_true", help="replay the file over and over as one stream")
    s.add_argument("--latency", type=latency_arg, default=d.latency_s, metavar="S",
                   help=f"seconds between hearing the music and sending its pose: {d.latency_s:g} (default, live: the "
                        f"engine predicts the coming window) up to 'full' ({FULL_LATENCY_S:g} s: the same dance as "
                        f"`choreograph dance`)")
    s.add_argument("--lead", type=float, default=d.lead_s, metavar="S",
                   help=f"the engine chooses each second's pose S seconds before it is due (default {d.lead_s:g}; "
                        f"0: when due, which stalls the frames for the hop's compute time at low latency)")
    rooms = s.add_argument_group("rooms", "several performances in one server: /poses/NAME, /ingest/NAME")
    rooms.add_argument("--room", action="append", default=[], metavar="NAME=SOURCE", type=room_arg,
                       help="another room and its source: NAME=replay:FILE (looped), NAME=mic[:DEVICE] or "
                            "NAME=ingest (publishers send to /ingest/NAME); repeatable")
    rooms.add_argument("--room-style", action="append", default=[], metavar="NAME=STYLE", type=room_style_arg,
                       help="a room's own style (a genre, ballroom, street or auto; 'default' for the default "
                            "room); the others dance --style. Changeable while streaming: POST "
                            "/rooms/NAME/style?style=S with the publisher token")
    rooms.add_argument("--room-mode", action="append", default=[], metavar="NAME=MODE", type=room_mode_arg,
                       help="a room's own mode (auto, dance or idle; 'default' for the default room); the others "
                            "use --mode. Changeable while streaming: POST /rooms/NAME/mode?mode=M with the publisher "
                            "token")
    rooms.add_argument("--rooms-on-demand", action="store_true",
                       help="a publisher on /ingest/NAME creates room NAME if it does not exist")
    rooms.add_argument("--max-rooms", type=int, default=d.max_rooms, metavar="N",
                       help=f"rooms at most (default {d.max_rooms})")
    rooms.add_argument("--room-idle", type=float, default=d.room_idle_s, metavar="S",
                       help=f"close a room made on demand S seconds after its publisher left "
                            f"(default {d.room_idle_s:g})")
    rooms.add_argument("--broker", metavar="URL",
                       help="also publish every room's frames to this NATS broker (nats://HOST:4222) for "
                            "`choreograph relay` edges")
    sec = s.add_argument_group("access", "who may connect (tokens are read from the environment when not given)")
    sec.add_argument("--token", metavar="T", default=os.environ.get(TOKEN_ENV),
                     help=f"publishers must present 'Authorization: Bearer T' (or ?token=T) on /ingest; "
                          f"required when --host is not loopback (default: ${TOKEN_ENV})")
    add_edge_args(s, sec, d, "--max-subscribers")
    add_engine_args(s)
    s.set_defaults(func=run_serve)


# ---------------------------------------------------------------------------------------------- serve
def run_serve(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    if args.speed <= 0:
        raise ConfigError("--speed must be positive")
    if args.speed != 1.0 and args.replay is None and (args.mic is not None or args.ingest):
        raise ConfigError("--speed applies to --replay only")
    live = [name for name, kind, _ in args.room if kind != "replay"] + (["on demand"] if args.rooms_on_demand else [])
    if args.speed != 1.0 and live:  # the rooms share one music clock: a live room's would run ahead of its audio
        raise ConfigError(f"--speed {args.speed:g} would run the live rooms' clocks ({', '.join(live)}) faster than "
                          "their audio arrives: use --speed with replayed rooms only")
    from ..net.starting import run_event_loop

    return run_event_loop(_serve(args, t0))


async def _serve(args: argparse.Namespace, t0: float) -> int:
    """Bind and answer /healthz (``starting``) at once; import, load and warm up behind it; then serve."""
    from ..live.sources import MicSource, ReplaySource
    from ..net.starting import EarlyListener, bind_socket, check_files_early
    from .warmup import start_kernels

    cfg = ServerConfig(  # checked first: a bad address or a missing token fails before anything binds or loads
        **edge_settings(args), latency_s=args.latency, lead_s=args.lead, ingest=args.ingest, token=args.token,
        rooms_on_demand=args.rooms_on_demand, max_rooms=args.max_rooms, room_idle_s=args.room_idle)
    replay = args.replay
    loop_replay = args.loop
    if replay is None and args.mic is None and not args.ingest:
        song = bundled_song()
        if song is None:
            raise InputError("no source: give --replay FILE, --mic [DEVICE] or --ingest")
        replay, loop_replay = str(song), True
    clock = Clock(args.speed if replay else 1.0)
    source: Source | None = None
    if replay is not None:
        source = ReplaySource(replay, clock, loop=loop_replay)
    elif args.mic is not None:
        source = MicSource(device_arg(args.mic) if args.mic else None)
    extra = [(name, _room_source(kind, arg, clock)) for name, kind, arg in args.room]
    check_files_early(Path(args.library) if args.library else DEFAULT_LIBRARY,
                      Path(args.models) if args.models else DEFAULT_MODELS)
    try:
        early = EarlyListener(bind_socket(args.host, args.port))
    except OSError as exc:
        raise ConfigError(f"cannot listen on {args.host}:{args.port}: {exc}") from exc
    await early.start()
    print(f"choreograph serve: starting; {address(args.host, early.port, '/healthz')} says what it is doing",
          file=sys.stderr, flush=True)
    kernels = start_kernels(args.library, args.models)
    try:
        return await _start_and_serve(args, cfg, t0, early, kernels, (replay, loop_replay, clock, source, extra))
    finally:
        if kernels is not None and kernels.proc.poll() is None:
            kernels.proc.terminate()
        await early.close()
        early.sock.close()


def _import_engine() -> None:
    """The heavy imports (numpy, librosa, numba; not torch), in a worker thread so the event loop keeps answering
    and beside the thread that reads the library: numba's CPU target included, whose modules numba imports at
    the first call of any kernel (about 0.4 s: ``numba.np.arraymath``, scipy.linalg for its BLAS check), which
    would otherwise fall in the warm-up after the library is read."""
    from ..live import sources  # noqa: F401
    from ..net import server  # noqa: F401
    from ..storage import loader  # noqa: F401

    try:
        from numba.core.registry import cpu_target

        cpu_target.target_context.refresh()
    except (ImportError, AttributeError) as exc:  # numba moved it: the warm-up's first kernel call imports them
        log.debug("numba's CPU target not initialised early: %s", exc)


def _read_library(path: str | None) -> Any:
    """The library file, read in a second thread while the first imports the engine (decompressing it mostly
    leaves the GIL free)."""
    from ..storage.libfile import load_library

    return load_library(path)


async def _start_and_serve(args: argparse.Namespace, cfg: Any, t0: float, early: Any, kernels: Any,
                           sources: tuple[Any, ...]) -> int:
    from .progress import StepPrinter

    replay, loop_replay, clock, source, extra = sources

    say = StepPrinter("choreograph serve", also=early.set_phase)
    if kernels is not None:
        say("compiling numba kernels in a second process (first start after install; `choreograph warm-up` "
            "does it at install time)")
    say("importing numpy, librosa and numba", "and reading the library beside it")
    _, lib = await asyncio.gather(asyncio.to_thread(_import_engine), asyncio.to_thread(_read_library, args.library))
    from ..net.server import ChoreoServer
    from ..storage.loader import load_all, release_freed_memory

    loaded = await asyncio.to_thread(load_all, args.library, args.models, 1, say, None if kernels is None else 1,
                                     lib)
    if kernels is not None:
        say("compiling numba kernels in a second process", "waiting for it")
        await kernels.wait(say)
        say.done(f"kernels compiled in {time.monotonic() - kernels.t0:.1f} s")
    say("preparing the rooms")
    server = await asyncio.to_thread(ChoreoServer, loaded, engine_config(args), cfg, clock)
    say("warming up the engine")
    try:
        await server.start(early)
    except OSError as exc:
        raise ConfigError(f"cannot listen on {args.host}:{args.port}: {exc}") from exc
    if kernels is not None:
        from .warmup import mark_kernels

        mark_kernels()  # the second process compiled the first kernels, the warm-up whatever else the path needs
    link: Any = None
    try:
        styles, modes = dict(args.room_style), dict(args.room_mode)
        for flag, given in (("--room-style", styles), ("--room-mode", modes)):
            unknown = sorted(set(given) - {n for n, _ in extra} - {DEFAULT_ROOM})
            if unknown:
                raise ConfigError(f"{flag} for no room: {', '.join(unknown)} (rooms: "
                                  f"{', '.join([DEFAULT_ROOM, *(n for n, _ in extra)])})")
        if DEFAULT_ROOM in styles:
            await server.default.set_style(styles[DEFAULT_ROOM])
        if DEFAULT_ROOM in modes:
            await server.default.set_mode(modes[DEFAULT_ROOM])
        for name, room_source in extra:
            await server.add_room(name, source=room_source, ingest=room_source is None, style=styles.get(name),
                                  mode=modes.get(name))
        if args.broker:
            from ..broker.link import attach_broker

            link = await attach_broker(server, args.broker)
            server.health_extras["broker"] = link.health
    except BaseException:
        await server.stop()
        raise
    release_freed_memory()  # the warm-up's temporaries
    stop = asyncio.Event()
    sigs = install_signals(stop, "serve", "closing subscribers")
    print(f"choreograph serve: ready in {time.monotonic() - t0:.1f} s "
          f"({loaded.index.n_clips} clips, k={args.k}, latency {args.latency:g} s)", flush=True)
    built = server.static.built
    print(f"  viewer   {server.url('/')}" + ("" if built else "   (not built: cd web && npm ci && npm run build)"),
          flush=True)
    print(f"  poses    {server.url('/poses?fps=20')}   (fps=20, 30 or 60)", flush=True)
    if args.ingest:
        print(f"  ingest   {server.url('/ingest')}   (choreograph send-audio FILE {server.url('/ingest')})")
    print(f"  health   {server.url('/healthz')}", flush=True)
    print(f"  metrics  {server.url('/metrics')}", flush=True)
    if replay is not None:
        print(f"  source   replay {replay} at {args.speed:g}x{' in a loop' if loop_replay else ''} "
              f"(audio at {server.url('/audio')})", flush=True)
    elif args.mic is not None:
        print(f"  source   microphone {args.mic or '(default input)'}", flush=True)
    for name, room_source in extra:
        what = "ingest " + server.url(f"/ingest/{name}") if room_source is None else room_source.kind
        print(f"  room     {name}: {server.url(f'/poses/{name}?fps=20')}   ({what})", flush=True)
    if args.rooms_on_demand:
        print(f"  rooms    on demand: publish to {server.url('/ingest/NAME')}, watch {server.url('/poses/NAME')}",
              flush=True)
    if link is not None:
        print(f"  broker   {args.broker} (for `choreograph relay --broker {args.broker}`)", flush=True)
    print("Ctrl-C stops.", flush=True)
    waiters: list[asyncio.Task[Any]] = [asyncio.create_task(stop.wait())]
    if source is not None:
        play = server.play(source)
        waiters.append(play)
    try:
        done, _ = await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            if task is not waiters[0] and task.exception() is not None:
                raise task.exception()  # type: ignore[misc]
        pipeline = server.default.pipeline
        if not stop.is_set() and pipeline.streams_started:
            # the replay ended: let the last frames and the 'ended' status go out, unless stopped first
            finish = asyncio.create_task(pipeline.wait_done(pipeline.streams_started))
            await asyncio.wait([finish, waiters[0]], return_when=asyncio.FIRST_COMPLETED)
            finish.cancel()
            if not stop.is_set() and (args.room or args.rooms_on_demand):  # the others' shows go on
                print("  replay   ended; the other rooms go on. Ctrl-C stops.", flush=True)
                await waiters[0]
    finally:
        for w in waiters:
            w.cancel()
        await server.stop()
        if link is not None:
            await link.close()
        remove_signals(sigs)
    print("choreograph serve: stopped", flush=True)
    return 0


def _room_source(kind: str, arg: str, clock: Clock) -> Source | None:
    """The source of a --room (None: the room takes publishers)."""
    from ..live.sources import MicSource, ReplaySource

    if kind == "replay":
        return ReplaySource(arg, clock, loop=True)
    if kind == "mic":
        return MicSource(device_arg(arg) if arg else None)
    return None
