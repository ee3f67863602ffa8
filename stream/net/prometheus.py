"""The Prometheus text of /metrics, rendered from the server's /healthz figures."""

from __future__ import annotations

from typing import Any


def render_metrics(h: dict[str, Any], by_fps: dict[str, int]) -> str:
    """``h``: ``ChoreoServer.health()``; ``by_fps``: subscribers per frame rate over all rooms."""
    q = h["hop_compute_ms"]
    lines = [
        "# HELP choreograph_up 1 while the server accepts connections.", "# TYPE choreograph_up gauge",
        f"choreograph_up {1 if h['state'] in ('waiting', 'streaming') else 0}",
        "# HELP choreograph_streaming 1 while a stream is being danced.", "# TYPE choreograph_streaming gauge",
        f"choreograph_streaming {1 if h['state'] == 'streaming' else 0}",
        "# HELP choreograph_music_time_seconds Music time of the current stream.",
        "# TYPE choreograph_music_time_seconds gauge", f"choreograph_music_time_seconds {h['music_time_s']}",
        "# HELP choreograph_hop_compute_seconds Engine time per hop (recent hops).",
        "# TYPE choreograph_hop_compute_seconds summary",
    ]
    for name, key in (("0.5", "p50_ms"), ("0.99", "p99_ms")):
        v = q[key]
        lines.append(f'choreograph_hop_compute_seconds{{quantile="{name}"}} '
                     f"{'NaN' if v is None else v / 1000.0}")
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
        lines += [f"# HELP choreograph_{name} {help_}", f"# TYPE choreograph_{name} counter",
                  f"choreograph_{name} {h[key]}"]
    lines += ["# HELP choreograph_subscribers Connected pose subscribers.", "# TYPE choreograph_subscribers gauge"]
    lines += [f'choreograph_subscribers{{fps="{f}"}} {n}' for f, n in by_fps.items()]
    lines += ["# HELP choreograph_room_subscribers Connected pose subscribers of each room.",
              "# TYPE choreograph_room_subscribers gauge"]
    lines += [f'choreograph_room_subscribers{{room="{r}",fps="{f}"}} {n}'
              for r, rh in h["rooms"].items() for f, n in rh["subscribers_by_fps"].items()]
    lines += ["# HELP choreograph_room_music_time_seconds Music time of each room's stream.",
              "# TYPE choreograph_room_music_time_seconds gauge"]
    lines += [f'choreograph_room_music_time_seconds{{room="{r}"}} {rh["music_time_s"]}'
              for r, rh in h["rooms"].items()]
    lines += ["# HELP choreograph_refused_total Connections refused, by reason.",
              "# TYPE choreograph_refused_total counter"]
    lines += [f'choreograph_refused_total{{reason="{k}"}} {v}' for k, v in h["refused"].items()]
    b = h.get("broker")
    if isinstance(b, dict):
        lines += ["# HELP choreograph_broker_connected 1 while the broker link is up.",
                  "# TYPE choreograph_broker_connected gauge", f"choreograph_broker_connected {int(b['connected'])}"]
        for key in ("published", "dropped_outbox", "dropped_disconnected", "reconnects"):
            if isinstance(b.get(key), int):
                lines += [f"# TYPE choreograph_broker_{key}_total counter", f"choreograph_broker_{key}_total {b[key]}"]
    return "\n".join(lines) + "\n"
