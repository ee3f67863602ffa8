"""The live core, sans I/O: hops -> streaming mel -> one Choreographer step per second, at a set latency.

No clock, thread or socket here: the server's worker thread (``stream.live``) calls ``LiveDancer.begin`` and
``LiveDancer.hop`` and times them; ``engine.choreography.session`` runs the same hops on an array."""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from ..config import FULL_LATENCY_S, MODES, RATES, Rates, check_latency
from ..errors import ConfigError
from ..models.listen import CLASSES, QUIET, ListenerModel
from ..motion.bones import Rig
from ..motion.canonical import RigProjector
from ..music.listener import Hearing, ListenConfig, Listener
from ..music.streaming import MelWindows, MusicTracker, StreamingMel, node_music_beats, window_with_prediction
from ..wire import POSE_FPS
from .choreographer import HELD, IDLE, Choreographer, Node
from .dance import frame_node, n_output_frames
from .hops import Hop


def check_mode(mode: str) -> str:
    """``mode`` (any case) if it is one of MODES, else ConfigError naming them."""
    m = str(mode).strip().lower()
    if m not in MODES:
        raise ConfigError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    return m

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeFrames:
    """The node for second ``t`` as the server streams it."""

    t: int
    world: np.ndarray  # (20, J, 3) float32 metres, y up
    beats: np.ndarray  # motion-beat frames within the node (0..19)
    predicted: int  # mel frames of its window that were predicted rather than heard
    rotations: np.ndarray | None = None  # (20, B, 4) float32 local bone rotations (x, y, z, w), or None: no rig
    music_beats: np.ndarray = field(default_factory=lambda: np.zeros(0))  # music beat times in [0, 1) s
    hearing: str = CLASSES[QUIET]  # what the listener heard for this second (music, speech, quiet)
    confidence: float = 0.0  # how sure it was (0..1)
    dancing: bool = True  # a dance node (False: the idle)


@dataclass(frozen=True)
class HopResult:
    """What one hop produced: the nodes that became due (the caller times the call)."""

    nodes: tuple[NodeFrames, ...]
    duration_s: float | None = None  # set on the stream's last hop


def nodes_due(audio_s: float, latency_s: float, lead_s: float, rates: Rates = RATES) -> int:
    """How many nodes are due once ``audio_s`` seconds of audio have arrived: node t once the audio up to
    t + ``latency_s`` - ``lead_s`` has (the live stream's schedule; a replay of its decisions uses it too)."""
    return int(math.floor((audio_s - latency_s + lead_s) / rates.hop_seconds + 1e-9)) + 1


def nodes_in(duration_s: float, rates: Rates = RATES) -> int:
    """How many nodes a stream of ``duration_s`` seconds has in all: enough for its last frame at every pose rate
    (each rounds the duration on its own: 6.01 s has 120 frames at 20 fps, all in nodes 0-5, but 361 at 60, the
    last of them in node 6)."""
    rates_fps = (rates.motion_fps, *POSE_FPS)
    return max(frame_node(n_output_frames(duration_s, fps) - 1, fps, rates) + 1 for fps in rates_fps)


class LiveDancer:
    """Owns a stream's StreamingMel, MelWindows and the Choreographer. Not thread-safe: one worker runs it.

    The node for second t is chosen once audio up to ``t + latency_s - lead_s`` has arrived (``lead_s``:
    started early so that it is ready when due; the unheard part of its window is predicted anyway), from
    ``window_with_prediction`` (exactly ``MelWindows.window(t)`` when the window is complete). At the
    end the windows are closed (symmetric padding, as a whole song is) and the remaining nodes chosen.
    One causal beat tracker (``engine.music.streaming.MusicTracker``) hears the music frame by frame as the nodes
    need it; its beats are the nodes' ``music_beats``, its period carries the unheard part of a window on,
    and its cue joins T_m's target in the step.

    No second is ever lost: when the engine fails on a second (an exception, or non-finite positions) the
    failure is logged (the traceback once per stream, then one line each), the engine's state is put back
    as it was before that second, and the second is a *held* node: the last pose streamed, still for one
    second (a stream that fails on its first node stands in ``rest_pose``). The next second blends from that
    pose as from any other. A failed music-beat or rotation solve loses only that part (no beats; held
    rotations). ``recover`` does the same for a whole hop that failed outside the engine step.
    """

    def __init__(self, chor: Choreographer, latency_s: float, rates: Rates = RATES, rebase_after_s: float = 120.0,
                 keep_s: int = 16, rig: Rig | None = None, lead_s: float = 0.0, listener: ListenerModel | None = None,
                 mode: str | None = None, listen_cfg: ListenConfig | None = None, keep_nodes: bool = False) -> None:
        check_latency(latency_s)
        if not 0 <= lead_s < rates.hop_seconds:
            raise ValueError(f"lead must be >= 0 and shorter than a hop, got {lead_s}")
        if keep_s < rates.window_seconds + 8:
            raise ValueError("keep_s must cover a window and the beat-period look-back")
        self.chor = chor
        self.latency_s = latency_s
        self.lead_s = lead_s
        self.rates = rates
        self.rebase_after = rebase_after_s * rates.mel_fps
        self.keep = keep_s * rates.mel_fps
        self.projector = RigProjector(rig) if rig is not None else None
        self.n_bones = len(rig.bone_names) if rig is not None else 0
        self.music = MusicTracker(rates)  # the causal beat tracker: its tempo and phase carry from hop to hop
        self.listener = Listener(listener, rates, listen_cfg or ListenConfig()) if listener is not None else None
        self.mode = check_mode(chor.cfg.mode if mode is None else mode)
        self.engine_nodes: list[Node] | None = [] if keep_nodes else None  # the engine's nodes (dance_audio)
        self.can_idle = chor.idle is not None
        if not self.can_idle and listener is not None:
            log.warning("the clip index has no idle motion: the stream dances to everything it hears")
        self.hearing: Hearing = Hearing(CLASSES[QUIET], 0.0)  # what the last node heard
        self.dancing = False  # whether the last node danced
        self.failures = 0  # seconds (or parts of them) the engine failed on, over every stream
        self.held = 0  # held nodes streamed in their place, over every stream
        self._stream_failures = 0
        self._last: NodeFrames | None = None
        self.begin()

    def begin(self) -> HopResult:
        """Start a new stream at music time 0; returns the nodes already due (node 0 at latency 0)."""
        self.chor.reset()
        self.music.reset()
        if self.listener is not None:
            self.listener.reset()
        if self.projector is not None:
            self.projector.reset()
        self.mel = StreamingMel(self.rates)
        self.wins = MelWindows(self.rates)
        self.next_t = 0
        self.base = 0  # whole seconds of mel dropped from the front of ``wins`` (a long stream stays small)
        self.samples = 0
        self.ended = False
        self._stream_failures = 0
        self._last = None
        if self.engine_nodes is not None:
            self.engine_nodes = []
        nodes = self._due(0.0)
        return HopResult(nodes)

    def recover(self, hop: Hop) -> HopResult:
        """After ``hop`` raised (outside the per-second guard): held nodes for every second now due (all the
        remaining ones on the last hop), so the stream loses no second; the hop's audio counts as heard
        (as silence, when the mel had not taken it), so later windows stay in time."""
        if self.mel.samples < hop.end:
            try:
                self._heard(self.mel.feed(np.zeros(hop.end - self.mel.samples, np.float32)))
            except Exception:
                log.exception("the mel could not take the failed hop's place")
        self.samples = max(self.samples, hop.end)
        duration = None
        if hop.last and not self.ended:
            self.wins.close()
            self.ended = True
            duration = self.samples / self.rates.sample_rate
            n = self._n_nodes(duration)
        else:
            n = self._n_due(self.samples / self.rates.sample_rate)
        nodes = []
        while self.next_t < n:
            nodes.append(self._hold(self.next_t, 0))
            self.next_t += 1
        self.chor.t = self.next_t  # the engine's next step is for the next second
        return HopResult(tuple(nodes), duration)

    def rest_pose(self) -> np.ndarray:
        """(J, 3) float32: the pose a stream shows before its first node exists (the first frame of the
        library's first clip, root above the origin)."""
        ix = self.chor.index
        pose = ix.clip_joints(0)[0].astype(np.float64)
        pose[:, 1] += float(ix.clip_root(0)[0, 1]) + float(ix.clip_lift(0)[0])
        return pose.astype(np.float32)

    def hop(self, hop: Hop) -> HopResult:
        """Feed one hop; returns the nodes that became due (all remaining ones on the last hop)."""
        if self.ended:
            raise RuntimeError("hop after the end of the stream")
        self._heard(self.mel.feed(hop.samples))
        self.samples = hop.end
        duration = None
        if hop.last:
            self._heard(self.mel.finish())
            self.wins.close()
            self.ended = True
            duration = self.samples / self.rates.sample_rate
            nodes = self._upto(self._n_nodes(duration))
        else:
            nodes = self._due(self.samples / self.rates.sample_rate)
        return HopResult(nodes, duration)

    def _heard(self, frames: np.ndarray) -> None:
        """New mel frames: into the windows and the listener."""
        self.wins.extend(frames)
        if self.listener is not None and frames.shape[0]:
            self.listener.feed(frames)

    def set_mode(self, mode: str) -> str:
        """The operator's mode (MODES) from the next node on; ConfigError for another."""
        self.mode = check_mode(mode)
        return self.mode

    def _listen(self, t: int) -> tuple[Hearing, bool]:
        """What was heard for second t (with everything heard so far) and whether its node dances."""
        if self.listener is None:
            return Hearing(CLASSES[0], 1.0, 1.0), self.mode != "idle" or not self.can_idle
        h = self.listener.span(float(t * self.rates.hop_seconds), float((t + 1) * self.rates.hop_seconds))
        if not self.can_idle:
            return h, True
        return h, self.mode == "dance" or (self.mode == "auto" and h.is_music)

    def _n_due(self, audio_s: float) -> int:
        return nodes_due(audio_s, self.latency_s, self.lead_s, self.rates)

    def _n_nodes(self, duration_s: float) -> int:
        return nodes_in(duration_s, self.rates)

    def _due(self, audio_s: float) -> tuple[NodeFrames, ...]:
        return self._upto(self._n_due(audio_s))

    def _upto(self, n_nodes: int) -> tuple[NodeFrames, ...]:
        out = []
        while self.next_t < n_nodes:
            out.append(self._node(self.next_t))
            self.next_t += 1
        self._rebase()
        return tuple(out)

    def _node(self, t: int) -> NodeFrames:
        """The node for second t, or a held one when the engine fails on it."""
        fps = self.rates.hop_seconds * self.rates.mel_fps
        chor = self.chor
        saved = chor.snapshot()  # what a failed step may have changed
        predicted = 0
        hearing, dance = self._listen(t)
        self.hearing, self.dancing = hearing, dance
        try:
            # the tracker hears the window's frames that have arrived (at full latency all of it, as offline);
            # its period carries the music on where the window is not heard yet, its cue joins T_m's target.
            # It hears everything, idle or not, so that its tempo and phase carry over a break.
            cue = self.music.cue(self.wins, t, self.base * fps)
            if dance:
                win, predicted = window_with_prediction(self.wins, t - self.base, cue.period)
                node = chor.step(win, cue)
            else:
                node = chor.idle_step()
            world = node.world.astype(np.float32)
            if not np.isfinite(world).all():
                raise FloatingPointError("the engine produced non-finite positions")
        except Exception:
            self._failed(t, "the engine step")
            chor.restore(saved, t + 1)  # the next node continues from the last good one: the pose held
            return self._hold(t, predicted)
        try:
            total = (self.base * fps + self.wins.n_frames) if self.wins.closed else None
            beats = node_music_beats(cue, t, self.rates, total) if node.mode != IDLE else np.zeros(0)
        except Exception:
            self._failed(t, "the music-beat tracker")
            beats = np.zeros(0)
        rot = None
        if self.projector is not None:
            try:
                # the positions streamed are the rig's pose: forward kinematics of the rotations streamed,
                # so an avatar driven by the rotations shows what the positions show (blending moves joints
                # independently and would leave bones a little longer or shorter than the rig's)
                on_rig, rot = self.projector(world)
                if not np.isfinite(rot).all():
                    raise FloatingPointError("non-finite rotations")
                world = on_rig
            except Exception:
                self._failed(t, "the rotation solve")
                rot = self._held_rotations(world)
        out = NodeFrames(t, world, np.asarray(node.beats, np.int64), predicted, rot, beats, hearing.state,
                         hearing.confidence, node.mode != IDLE)
        self._last = out
        if self.engine_nodes is not None:
            self.engine_nodes.append(dataclasses.replace(node, world=world, local=world - node.root[:, None, :]))
        return out

    def _failed(self, t: int, what: str) -> None:
        self.failures += 1
        self._stream_failures += 1
        if self._stream_failures == 1:
            log.exception("%s failed on second %d of the stream: holding the last pose for that second", what, t)
        else:
            log.error("%s failed on second %d of the stream (%d failures in this stream)", what, t,
                      self._stream_failures)

    def _hold(self, t: int, predicted: int) -> NodeFrames:
        """A node that holds the last pose streamed (``rest_pose`` before any) still for one second."""
        n = self.rates.motion_fps * self.rates.hop_seconds
        last = self._last
        pose = last.world[-1] if last is not None else self.rest_pose()
        world = np.repeat(pose[None], n, axis=0).astype(np.float32)
        rot = self._held_rotations(world)
        self.held += 1
        out = NodeFrames(t, world, np.zeros(0, np.int64), predicted, rot, np.zeros(0), self.hearing.state,
                         self.hearing.confidence, self.dancing)
        self._last = out
        if self.engine_nodes is not None:  # the root stays where the last node left it
            last_root = self.engine_nodes[-1].root[-1] if self.engine_nodes else np.zeros(3)
            root = np.repeat(last_root[None], n, axis=0)
            self.engine_nodes.append(Node(t, world, world - root[:, None, :], root, np.zeros(0, np.int64), -1, t, 0,
                                          0.0, 0, np.zeros(n), mode=HELD))
        return out

    def _held_rotations(self, world: np.ndarray) -> np.ndarray | None:
        """(20, B, 4) rotations for a held node: the last streamed, else solved for ``world``, else identity."""
        if self.projector is None:
            return None
        n = world.shape[0]
        last = self._last
        if last is not None and last.rotations is not None:
            return np.repeat(last.rotations[-1:], n, axis=0)
        try:
            rot = self.projector.solve(world)
            if np.isfinite(rot).all():
                return rot
        except Exception:
            log.exception("the rotation solve failed on the rest pose")
        ident = np.zeros((n, self.n_bones, 4), np.float32)
        ident[..., 3] = 1.0
        return ident

    def _rebase(self) -> None:
        """Drop old mel once the stream is long: keep the next window and ``keep_s`` seconds of history
        (the beat tracker keeps its own history), so every window is the same as without dropping."""
        fps = self.rates.mel_fps * self.rates.hop_seconds
        n = self.wins.n_frames
        if n < self.rebase_after or self.wins.closed:
            return
        shift = min((self.next_t - self.base) * fps, n - self.keep) // fps
        if shift <= 0:
            return
        kept = self.wins.mel[shift * fps:].copy()
        self.wins = MelWindows(self.rates)
        self.wins.extend(kept)
        self.base += shift


def warm_up(chor: Choreographer, rates: Rates = RATES, seconds: int = 6, rig: Rig | None = None,
            listener: ListenerModel | None = None) -> None:
    """Run the whole per-hop path once on synthetic audio (JIT, first inference, tempo estimate), dancing at
    latency 0 and idling at full latency (the listener hearing it, when given).

    The server runs it on the room's worker before it accepts connections (and times it)."""
    rng = np.random.default_rng(0)
    n = rates.hop_samples
    clicks = np.zeros(seconds * n, np.float32)
    clicks[:: rates.sample_rate // 2] = 1.0  # 120 bpm clicks
    audio = (clicks + 0.01 * rng.standard_normal(clicks.shape[0])).astype(np.float32)
    for latency, mode in ((0.0, "dance"), (FULL_LATENCY_S, "idle" if chor.idle is not None else "dance")):
        d = LiveDancer(chor, latency, rates, rig=rig, listener=listener, mode=mode)
        for i in range(seconds):
            d.hop(Hop(i, i * n, audio[i * n:(i + 1) * n], rates.sample_rate))
        d.hop(Hop(seconds, seconds * n, np.zeros(n // 3, np.float32), rates.sample_rate, last=True))
    chor.reset()
