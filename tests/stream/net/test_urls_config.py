"""One URL grammar and one subscriber config for the server and the relay; CLI defaults from the dataclasses."""

from __future__ import annotations

import dataclasses
import math

import pytest

from engine.config import FULL_LATENCY_S, check_latency
from engine.errors import ConfigError
from stream.cli.main import build_parser
from stream.net.config import RelayConfig, ServerConfig, SubscriberConfig
from stream.net.urls import DEFAULT_ROOM, address, audio_path, room_path

TOKEN = "t" * 24


def test_room_paths_name_the_default_room_or_one_room():
    assert room_path("/poses") == ("poses", DEFAULT_ROOM)
    assert room_path("/ingest/stage-b") == ("ingest", "stage-b")
    assert room_path("/audio/x") == ("audio", "x")
    assert room_path("/poses/") == ("poses", "")  # not a room name: refused by whoever looks it up
    assert room_path("/poses/a/b") == ("poses", None)
    assert room_path("/") == ("", DEFAULT_ROOM) and room_path("/healthz")[0] == "healthz"
    assert audio_path(DEFAULT_ROOM) == "/audio" and audio_path("b") == "/audio/b"


def test_addresses_use_ws_for_websocket_paths_and_brackets_for_ipv6():
    assert address("127.0.0.1", 8765, "/poses?fps=30") == "ws://127.0.0.1:8765/poses?fps=30"
    assert address("127.0.0.1", 1, "/ingest/b") == "ws://127.0.0.1:1/ingest/b"
    assert address("::1", 2, "/healthz") == "http://[::1]:2/healthz"
    assert address("localhost", 3, "/") == "http://localhost:3/"
    assert address("h", 4, "/audio/poses") == "http://h:4/audio/poses"


def test_the_server_and_the_relay_share_one_subscriber_config():
    shared = {f.name for f in dataclasses.fields(SubscriberConfig)}
    assert {"queue_frames", "stall_s", "write_limit", "sndbuf", "subscriber_token", "allowed_origins",
            "open_timeout_s", "max_subscribers", "max_subscriber_message"} <= shared
    for cls in (ServerConfig, RelayConfig):
        assert issubclass(cls, SubscriberConfig)
        own = {f.name for f in dataclasses.fields(cls)} - shared
        assert not any("viewer" in n for n in own), f"{cls.__name__} names subscribers otherwise: {own}"
        for bad in ({"stall_s": 0.0}, {"max_subscribers": 0}, {"max_subscriber_message": 0},
                    {"open_timeout_s": 0.0}, {"subscriber_token": "short"}, {"port": 70_000}):
            with pytest.raises(ConfigError):
                cls(**bad)  # type: ignore[arg-type]


def test_the_latency_is_checked_in_one_place():
    assert check_latency(0) == 0.0 and check_latency(FULL_LATENCY_S) == FULL_LATENCY_S
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ConfigError, match="finite number of seconds"):
            check_latency(bad)
        with pytest.raises(ConfigError, match="finite number of seconds"):
            ServerConfig(latency_s=bad)


def test_command_line_defaults_are_the_dataclasses_defaults():
    p = build_parser()
    s = p.parse_args(["serve"])
    d = ServerConfig()
    assert (s.host, s.port, s.latency, s.lead, s.stall, s.max_subscribers, s.open_timeout, s.max_rooms,
            s.room_idle) == (d.host, d.port, d.latency_s, d.lead_s, d.stall_s, d.max_subscribers, d.open_timeout_s,
                             d.max_rooms, d.room_idle_s)
    r = p.parse_args(["relay"])
    d2 = RelayConfig()
    assert (r.host, r.port, r.max_subscribers, r.stall, r.linger, r.open_timeout) == (
        d2.host, d2.port, d2.max_subscribers, d2.stall_s, d2.linger_s, d2.open_timeout_s)
    assert p.parse_args(["relay", "--max-viewers", "7"]).max_subscribers == 7  # the flag keeps its name
    assert ServerConfig(host="0.0.0.0", token=TOKEN).token == TOKEN


def test_serve_refuses_a_replay_speed_that_would_run_a_live_rooms_clock(capsys):
    """Every room shares the music clock: --speed with a mic, ingest or on-demand room is refused before anything
    binds or loads, naming them; with replayed rooms only it is allowed through to the checks after it."""
    from stream.cli.main import main

    for extra in (["--room", "b=ingest"], ["--room", "b=mic"], ["--rooms-on-demand"]):
        assert main(["serve", "--replay", "song.wav", "--speed", "4", *extra]) == 2
        err = capsys.readouterr().err
        assert "--speed 4 would run the live rooms' clocks" in err, extra
    assert main(["serve", "--replay", "song.wav", "--speed", "0"]) == 2
    assert "--speed must be positive" in capsys.readouterr().err
