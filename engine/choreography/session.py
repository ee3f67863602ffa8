"""One live stream as a pure object: its samples in, its hops out, their results in, its frames out on demand.

A `LiveSession` is one continuous piece of music from sample 0 (a file, a microphone's take, a publisher's
stream). It owns the audio converter (any rate and channels to the engine's mono), the one hop cutter (hops
end ``lead_s`` before a node falls due), the room's `LiveDancer` for the stream (begun by the session) and the
`Timeline` of the chosen nodes. It answers pure questions: which hops a block of samples completes, which
frames at a frame rate are due once the music is at a position, what frame ``i`` holds, and the stream's
status. No clock, thread or socket: the server's driver (``stream.live``) runs ``begin``/``dance``/``recover``
on its worker thread and everything else on its event loop, waits on its clocks and hands the frames to
its sinks; ``choreograph dance`` runs the same session over an array (``dance_audio``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config import Rates
from .dance import DanceResult, n_output_frames
from .hops import AudioConverter, Hop, HopScheduler, engine_first_hop
from .live import HopResult, LiveDancer, NodeFrames
from .timeline import Timeline, frame_node

_NO_ROTATIONS = np.zeros((0, 4), np.float32)


@dataclass(frozen=True)
class Frame:
    """Output frame ``index`` at ``fps`` (music time ``t`` = index / fps) of node ``node``."""

    index: int
    fps: int
    t: float
    node: int
    positions: np.ndarray  # (J, 3) float32 metres, y up
    rotations: np.ndarray  # (B, 4) float32 local bone rotations (x, y, z, w); (0, 4) without a rig
    beat: bool  # a motion beat falls on it
    music_beat: bool  # a music beat falls in its span
    hearing: str  # what the listener heard for its second
    dancing: bool  # dance (False: the idle)


class LiveSession:
    """One stream of a room: samples in, hops out, hop results in, frames out (see the module notes).

    ``expected_s``: the stream's length when the source knows it (a file), so that no frame past the end
    is due even at latency 0; ``on_change``: called after every change of the timeline (a node, the end)."""

    def __init__(self, dancer: LiveDancer, sample_rate: int, channels: int, name: str = "",
                 expected_s: float | None = None, on_change: Callable[[], None] | None = None) -> None:
        self.dancer = dancer
        self.rates: Rates = dancer.rates
        self.latency_s = dancer.latency_s
        self.converter = AudioConverter(sample_rate, channels, self.rates, name=name)
        self.cutter = HopScheduler(self.rates, engine_first_hop(dancer.latency_s, dancer.lead_s, self.rates))
        self.timeline = Timeline(self.rates, on_change)
        if expected_s is not None:
            self.timeline.expect(expected_s)
        self.silent = False  # the last hop's level was below the silence threshold
        self.ended = False  # its samples ended (``finish``)

    # ------------------------------------------------------------------ samples (the event loop)
    @property
    def received_s(self) -> float:
        """Music time of the newest sample received (after conversion)."""
        return self.cutter.samples / self.rates.sample_rate

    @property
    def repaired(self) -> int:
        """Input samples replaced so far (NaN/Inf, or beyond the sample limit)."""
        return self.converter.nonfinite + self.converter.clamped

    def feed(self, block: np.ndarray) -> list[Hop]:
        """Samples in the source's format -> the hops they completed (often none)."""
        return self.cutter.feed(self.converter.convert(block))

    def finish(self) -> list[Hop]:
        """The stream ended: the samples still in the resampler, then the last (partial) hop."""
        hops = self.cutter.feed(self.converter.flush())
        hops.append(self.cutter.finish())
        self.ended = True
        self.timeline.end(self.received_s)
        return hops

    def level_change(self, hop: Hop) -> str | None:
        """"silent" or "playing" when ``hop`` changes the stream's level state (a whole hop below the silence
        threshold, or sound after it), else None."""
        if hop.silent == self.silent:
            return None
        self.silent = hop.silent
        return "silent" if hop.silent else "playing"

    # ------------------------------------------------------------------ the engine (its worker thread)
    def begin(self) -> HopResult:
        """Start the dancer on this stream (music time 0): the nodes already due."""
        return self.dancer.begin()

    def dance(self, hop: Hop) -> HopResult:
        """The engine's work for one hop: the nodes that became due."""
        return self.dancer.hop(hop)

    def recover(self, hop: Hop) -> HopResult:
        """After ``dance(hop)`` raised: held nodes for the seconds it should have given."""
        return self.dancer.recover(hop)

    # ------------------------------------------------------------------ results and frames (the event loop)
    def take(self, res: HopResult) -> None:
        """A hop's nodes into the timeline (and, on the last hop, the stream's exact length)."""
        for node in res.nodes:
            self.timeline.add(node)
        if res.duration_s is not None:
            self.timeline.end(res.duration_s)
            self.timeline.finish()

    def n_frames(self, fps: int) -> int | None:
        """The stream's frames at ``fps`` once its length is known (announced or ended)."""
        return self.timeline.n_frames(fps)

    def due(self, i: int, fps: int, music_s: float) -> int:
        """The first frame from ``i`` on that is not due with the music at ``music_s`` (Timeline.due)."""
        return self.timeline.due(i, fps, music_s, self.latency_s)

    def node(self, i: int, fps: int) -> NodeFrames | None:
        """The node frame ``i`` at ``fps`` comes from, if it was chosen (and not trimmed)."""
        return self.timeline.nodes.get(frame_node(i, fps, self.rates))

    def frame(self, i: int, fps: int) -> Frame:
        """Frame ``i`` at ``fps`` (its node must exist: ``due``)."""
        t = frame_node(i, fps, self.rates)
        node = self.timeline.nodes[t]
        pos, beat, rot, music_beat = self.timeline.frame(i, fps)
        return Frame(i, fps, i / fps, t, pos, _NO_ROTATIONS if rot is None else rot, beat, music_beat,
                     node.hearing, node.dancing)

    def complete(self) -> bool:
        """Every node of the stream was chosen (after its last hop)."""
        return self.timeline.complete

    def forget_before(self, t: int) -> None:
        """Drop the nodes before second ``t`` (every reader has passed them)."""
        self.timeline.trim(t)


def run_session(session: LiveSession, audio: np.ndarray, progress: Callable[[int, int], None] | None = None
                ) -> list[NodeFrames]:
    """The whole of ``audio`` (mono at the engine rate) through ``session`` at once, as the server would take it:
    every hop danced and taken in order. Returns the stream's nodes."""
    nodes = list(session.begin().nodes)
    session.take(HopResult(tuple(nodes)))
    hops = [*session.feed(np.asarray(audio, np.float32)), *session.finish()]
    for i, hop in enumerate(hops):
        res = session.dance(hop)
        session.take(res)
        nodes += res.nodes
        if progress is not None:
            progress(i + 1, len(hops))
    return nodes


def dance_audio(dancer: LiveDancer, audio: np.ndarray, progress: Callable[[int, int], None] | None = None
                ) -> DanceResult:
    """`choreograph dance`: a LiveSession over mono ``audio`` at the engine rate with the dancer's latency (full
    latency: the stream is then this dance, bit for bit), as a DanceResult exactly as long as the music, with
    the engine's nodes (idle ones included, clip -1; the dancer must keep them: ``keep_nodes``)."""
    rates = dancer.rates
    session = LiveSession(dancer, rates.sample_rate, 1, "music")
    frames = run_session(session, audio, progress)
    duration = audio.shape[0] / rates.sample_rate
    n = n_output_frames(duration, rates.motion_fps)
    nodes = dancer.engine_nodes or []
    world = np.concatenate([nd.world for nd in frames])[:n]
    rots = [nd.rotations for nd in frames if nd.rotations is not None]
    rotations = np.concatenate(rots)[:n] if rots and len(rots) == len(frames) else None
    music = [nd.t * rates.hop_seconds + nd.music_beats for nd in frames]
    return DanceResult(world.astype(np.float32), np.concatenate([nd.root for nd in nodes])[:n].astype(np.float32),
                       rates.motion_fps, nodes, duration, padded=duration < rates.window_seconds,
                       music_beats=np.concatenate(music) if music else np.zeros(0), rotations=rotations)


def dance_live(dancer: LiveDancer, audio: np.ndarray) -> tuple[np.ndarray, list[NodeFrames]]:
    """The server's 20-fps dance of mono ``audio`` at the dancer's latency, without sockets or clocks: the same
    session as the server's (so the frames equal what a 20-fps subscriber gets); world (T, J, 3) float32 of
    ``n_output_frames`` frames, and the nodes."""
    rates = dancer.rates
    nodes = run_session(LiveSession(dancer, rates.sample_rate, 1, "music"), audio)
    n = n_output_frames(audio.shape[0] / rates.sample_rate, rates.motion_fps)
    return np.concatenate([nd.world for nd in nodes])[:n], nodes
