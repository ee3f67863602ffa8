"""The Prometheus text of /metrics (the server's and the relay's), rendered from their /healthz figures."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from engine.wire import HEARING, MODES


def _metric(name: str, kind: str, help_: str | None, samples: Iterable[tuple[str, Any]]) -> list[str]:
    """One metric: its HELP line (unless None) and TYPE line, then ``name{labels} value`` for each sample."""
    head = [f"# HELP {name} {help_}"] if help_ is not None else []
    return head + [f"# TYPE {name} {kind}"] + [f"{name}{labels} {value}" for labels, value in samples]


def _quantiles(name: str, help_: str, ms: dict[str, float | None]) -> list[str]:
    """A summary in seconds from recent timings (``percentiles_ms``): its p50 and p99, NaN before any."""
    samples = []
    for q, key in (("0.5", "p50_ms"), ("0.99", "p99_ms")):
        v = ms[key]
        samples.append((f'{{quantile="{q}"}}', "NaN" if v is None else v / 1000.0))
    return _metric(name, "summary", help_, samples)


def refused_lines(name: str, refused: dict[str, int]) -> list[str]:
    """The counter of connections an edge refused, by reason (its /healthz ``refused``): the server's and a
    relay's are the same but for the name."""
    return _metric(name, "counter", "Connections refused, by reason.",
                   [(f'{{reason="{k}"}}', v) for k, v in refused.items()])


def up_lines(up: bool) -> list[str]:
    """The ``choreograph_up`` gauge (also what the start-up listener answers on /metrics, with 0)."""
    return _metric("choreograph_up", "gauge", "1 while the server accepts connections.", [("", int(up))])


def server_text(h: dict[str, Any], by_fps: dict[str, int]) -> str:
    """``h``: ``ChoreoServer.health()``; ``by_fps``: subscribers per frame rate over all rooms."""
    lines = up_lines(h["state"] in ("waiting", "streaming"))
    lines += _metric("choreograph_streaming", "gauge", "1 while a stream is being danced.",
                     [("", 1 if h["state"] == "streaming" else 0)])
    lines += _metric("choreograph_music_time_seconds", "gauge", "Music time of the current stream.",
                     [("", h["music_time_s"])])
    lines += _quantiles("choreograph_hop_compute_seconds", "Engine time per hop (recent hops).", h["hop_compute_ms"])
    lines.append(f"choreograph_hop_compute_seconds_count {h['hops']}")
    counters = (("hops_total", "hops", "Hops the engine processed."),
                ("frames_sent_total", "frames_sent", "Pose frames written to subscribers."),
                ("frames_dropped_total", "frames_dropped", "Pose frames a slow subscriber missed."),
                ("subscribers_closed_stalled_total", "subscribers_closed_stalled",
                 "Subscribers closed for not reading."),
                ("audio_overflows_total", "audio_overflows", "Audio blocks lost on input."),
                ("streams_total", "streams", "Streams begun."),
                ("predicted_mel_frames_total", "predicted_mel_frames", "Mel frames predicted, not heard."),
                ("samples_repaired_total", "samples_repaired", "Input samples replaced (NaN/Inf, overload)."),
                ("engine_failures_total", "engine_failures", "Engine steps (or parts) that failed."),
                ("held_nodes_total", "held_nodes", "Seconds streamed as a held pose after a failure."),
                ("device_failures_total", "device_failures", "Audio device opens that failed or went quiet."))
    for name, key, help_ in counters:
        lines += _metric(f"choreograph_{name}", "counter", help_, [("", h[key])])
    lines += _metric("choreograph_subscribers", "gauge", "Connected pose subscribers.",
                     [(f'{{fps="{f}"}}', n) for f, n in by_fps.items()])
    lines += _metric("choreograph_room_subscribers", "gauge", "Connected pose subscribers of each room.",
                     [(f'{{room="{r}",fps="{f}"}}', n)
                      for r, rh in h["rooms"].items() for f, n in rh["subscribers_by_fps"].items()])
    lines += _metric("choreograph_room_music_time_seconds", "gauge", "Music time of each room's stream.",
                     [(f'{{room="{r}"}}', rh["music_time_s"]) for r, rh in h["rooms"].items()])
    lines += _metric("choreograph_room_hearing", "gauge", "1 for what each room's listener hears now.",
                     [(f'{{room="{r}",hearing="{k}"}}', int(rh.get("hearing") == k))
                      for r, rh in h["rooms"].items() for k in HEARING])
    lines += _metric("choreograph_room_dancing", "gauge", "1 while a room dances (0: its idle).",
                     [(f'{{room="{r}"}}', int(bool(rh.get("dancing")))) for r, rh in h["rooms"].items()])
    lines += _metric("choreograph_room_mode", "gauge", "1 for each room's mode (auto, dance, idle).",
                     [(f'{{room="{r}",mode="{m}"}}', int(rh.get("mode") == m))
                      for r, rh in h["rooms"].items() for m in MODES])
    lines += _metric("choreograph_room_heard_seconds_total", "counter", "Seconds streamed, by what was heard.",
                     [(f'{{room="{r}",hearing="{k}"}}', rh.get("seconds_heard", {}).get(k, 0))
                      for r, rh in h["rooms"].items() for k in HEARING])
    lines += _metric("choreograph_room_danced_seconds_total", "counter", "Seconds streamed that danced.",
                     [(f'{{room="{r}"}}', rh.get("seconds_danced", 0)) for r, rh in h["rooms"].items()])
    lines += refused_lines("choreograph_refused_total", h["refused"])
    b = h.get("broker")
    if isinstance(b, dict):
        lines += _metric("choreograph_broker_connected", "gauge", "1 while the broker link is up.",
                         [("", int(b["connected"]))])
        for key in ("published", "dropped_outbox", "dropped_disconnected", "reconnects"):
            if isinstance(b.get(key), int):
                lines += _metric(f"choreograph_broker_{key}_total", "counter", None, [("", b[key])])
    return "\n".join(lines) + "\n"


def relay_text(h: dict[str, Any]) -> str:
    """``h``: ``Relay.health()``."""
    lines = _metric("choreograph_relay_up", "gauge", "1 while the relay accepts viewers.",
                    [("", 1 if h["state"] == "running" else 0)])
    lines += _metric("choreograph_relay_broker_connected", "gauge", "1 while connected to the broker.",
                     [("", 1 if h["broker"]["connected"] else 0)])
    lines += _metric("choreograph_relay_viewers", "gauge", "Connected viewers.",
                     [(f'{{room="{f["room"]}",fps="{f["fps"]}"}}', f["viewers"]) for f in h["feeds"]])
    lines += _quantiles("choreograph_relay_broker_latency_seconds", "Engine publish to relay offer (recent frames).",
                        h["broker_latency_ms"])
    counters = (("frames_sent_total", h["frames_sent"], "Pose frames written to viewers."),
                ("frames_dropped_total", h["frames_dropped"], "Pose frames a slow viewer missed."),
                ("viewers_closed_stalled_total", h["subscribers_closed_stalled"], "Viewers closed stalled."),
                ("frames_skipped_behind_total", h["frames_skipped_behind"], "Poses skipped: relay behind."),
                ("broker_reconnects_total", h["broker"]["reconnects"], "Reconnections to the broker."))
    for name, v, help_ in counters:
        lines += _metric(f"choreograph_relay_{name}", "counter", help_, [("", v)])
    lines += refused_lines("choreograph_relay_refused_total", h["refused"])
    return "\n".join(lines) + "\n"
