"""The one place that defines sample rate, hop, window and feature frame rates, and engine settings."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from .errors import ConfigError


@dataclass(frozen=True)
class Rates:
    """Audio and motion rates shared by the library, the models, the engine and the server.

    The mel hop is ``sample_rate / mel_fps`` samples and must be an integer so that 60 frames/s
    is exact; a motion frame spans exactly ``mel_fps / motion_fps`` mel frames.
    """

    sample_rate: int = 24_000
    mel_fps: int = 60
    motion_fps: int = 20
    n_mels: int = 96
    n_fft: int = 2048
    fmin: float = 30.0
    fmax: float = 11_000.0
    hop_seconds: int = 1
    window_seconds: int = 4
    clip_seconds: int = 8
    clip_stride_seconds: int = 1

    def __post_init__(self) -> None:
        if self.sample_rate % self.mel_fps:
            raise ConfigError(f"sample_rate {self.sample_rate} is not a multiple of mel_fps {self.mel_fps}")
        if self.mel_fps % self.motion_fps:
            raise ConfigError(f"mel_fps {self.mel_fps} is not a multiple of motion_fps {self.motion_fps}")
        if self.clip_seconds != 2 * self.window_seconds:
            raise ConfigError("clip_seconds must be twice window_seconds (the middle window of a clip)")

    @property
    def mel_hop(self) -> int:
        """Samples between mel frames (400 at 24 kHz, 60 fps)."""
        return self.sample_rate // self.mel_fps

    @property
    def hop_samples(self) -> int:
        """Samples in one engine hop (one Dynamic Graph node)."""
        return self.sample_rate * self.hop_seconds

    @property
    def mel_per_motion(self) -> int:
        """Mel frames per motion frame (3)."""
        return self.mel_fps // self.motion_fps

    @property
    def window_mel(self) -> int:
        """Mel frames in one style/tempo window (240)."""
        return self.window_seconds * self.mel_fps

    @property
    def window_frames(self) -> int:
        """Motion frames in one window (80)."""
        return self.window_seconds * self.motion_fps

    @property
    def clip_frames(self) -> int:
        """Motion frames in one library clip (160)."""
        return self.clip_seconds * self.motion_fps

    @property
    def clip_mel(self) -> int:
        """Mel frames in one library clip (480)."""
        return self.clip_seconds * self.mel_fps

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, float | int]) -> Rates:
        try:
            return cls(**d)  # type: ignore[arg-type]
        except TypeError as exc:
            raise ConfigError(f"unknown rate settings: {exc}") from exc


RATES = Rates()

FULL_LATENCY_S = float(RATES.window_seconds + RATES.hop_seconds)
"""Latency at which every window is complete when its node is chosen: the 4-s window plus one hop
(the last mel frames of a window need n_fft/2 samples past it). The stream then equals `choreograph dance`."""


def check_latency(latency_s: float) -> float:
    """``latency_s`` if it is a finite number of seconds >= 0 (the one check of a latency), else ConfigError."""
    if not 0 <= latency_s < math.inf:
        raise ConfigError(f"latency must be a finite number of seconds >= 0, got {latency_s}")
    return float(latency_s)


VARIANTS = ("choreograph", "motion-graph", "no-retempo", "random")

MODES = ("auto", "dance", "idle")
"""The operator's hand: ``auto`` dances to music and idles otherwise (the listener decides), ``dance`` dances to
whatever is heard, ``idle`` holds the idle."""

TEMPO_TARGETS = ("fused", "tm", "tracker")
"""The warper's target: T_m's density and the tracked beats' bump curve weighted by their confidences
("fused"), T_m alone (the paper's variant) or the tracked beats alone."""



@dataclass(frozen=True)
class EngineConfig:
    """Selection size, node-cost weights (eq. 4), blending and root handling."""

    k: int = 512
    lambda_s: float = 1.0  # style cost L_S (eq. 5)
    lambda_c: float = 1.0  # action completeness L_C (eq. 6)
    lambda_t: float = 2.0  # transition L_T (eq. 7), metres over all joints
    lambda_cs: float = 1.0  # selection, eq. (1) style distance
    lambda_b: float = 0.1  # selection, eq. (1) beat-count term
    inertia_s: float = 0.3  # after a switch, the pose and velocity offset to the old motion decays over this time
    root_tau_s: float = 6.0  # horizontal root position decays to the origin with this time constant
    # the warper (engine/choreography/dtw.py): step weights and the smooth time map fitted through its path
    warp_equal_frames: bool = True  # a (2, 1) step counts its cost for both output frames it plays
    warp_step_penalty: float = 0.2  # added to each (1, 2) and (2, 1) step (density units)
    warp_smooth: float = 3000.0  # weight of the squared change of rate in the time-map fit (0: the raw path)
    warp_steady: float = 3.0  # weight of the squared deviation of the rate from the map's mean rate in the fit
    # fit weight of the path at the target density's peaks (1: all frames alike); 2 calibrated on 17 Dance with
    # Melody songs nobody reports on (bench/calibrate_joins.py --every 2 --param warp_peak_weight --values 1 2): beat
    # RMS 0.1349 -> 0.1328 s, speed +0.7 %, CV -1.1 %, jump p99.9 0.425 -> 0.430 m (their real dances: 0.591)
    warp_peak_weight: float = 2.0
    warp_taper: float = 10.0  # the fit's weight ramps up from 1/taper over the first and last this many frames
    # the tempo target (engine/music/beattrack.py): see TEMPO_TARGETS
    tempo_target: str = "fused"
    tm_domain_scale: float = 0.15  # style distance (mean to the 16 nearest clips) where T_m's confidence is exp(-1/2)
    # the operator's style (engine/choreography/styles.py): a genre, a family (ballroom, street) or auto
    style: str = "auto"
    # selection terms that transfer to music no dance was recorded to (0 turns each off)
    lambda_tempo: float = 0.2  # octave deviation of the warp rate music tempo / clip tempo (0..0.5)
    lambda_energy: float = 0.05  # |music onset-energy percentile - clip motion-energy percentile| (0..1)
    # auto: the family from the music (styles.AutoFamily)
    auto_k: int = 8  # nearest ballroom-music windows
    auto_quantile: float = 0.60  # threshold: this quantile of the training songs' leave-one-song-out distances
    auto_tau_hops: float = 2.0  # smoothing of the score, hops
    auto_hysteresis: float = 0.1  # half-band of the score around 0 the family holds in
    auto_tempo_weight: float = 4.0  # score added per octave of tempo disagreement with the nearest songs
    auto_meter_weight: float = 12.0  # score taken off per unit of the tracker's triple-meter strength
    style_ref_exclude: tuple[str, ...] = ()  # performances whose music is no auto reference (held-out evaluation)
    # the style heads (engine.models.style_heads), where the models have them: the family and the ballroom genre
    style_heads: bool = True  # False: the S_m-distance family decision above, the genre from the learned cost
    auto_head_clip: float = 2.0  # the family head's logit is clipped to +-this before smoothing
    auto_head_hysteresis: float = 0.5  # half-band of the smoothed logit around 0 the family holds in
    genre_tau_hops: float = 4.0  # smoothing of the genre head's log-probabilities, hops
    genre_margin: float = 0.1  # another genre takes over when its smoothed log-probability leads by this
    # variety: a song danced from many performances, not one
    max_per_performance: float = 0.125  # at most this share of the K candidates from one performance (1: no cap)
    lambda_repeat: float = 1.0  # node cost per unit of the chosen performance's recent share of the nodes
    max_recent_share: float = 0.33  # a performance above this recent share is not chosen while another can be (1: off)
    repeat_tau_s: float = 20.0  # the recent share's memory (exponential), seconds
    # stillness: a node that barely moves while the music plays costs (1 - its speed / the family's slow speed)
    lambda_still: float = 1.0  # node cost of a node that does not move at all (0: off), as L_S and L_C weigh
    # the family's slow speed: this quantile of its clips' per-second speeds (bench/calibrate_stillness.py: on
    # 17 Dance with Melody songs nobody reports on, own performances out, 0.05 stands still as often as the real
    # dances, 9.6 % of seconds; 0.1: 8.2 %, off: 15.3 %)
    still_quantile: float = 0.05
    # beat fit (engine/choreography/beatfit.py): node cost per unit of its warped motion beats' misfit to the tracked
    # beats (-cos of each beat's phase: on the beat -1, on the off-beat +1, at a random phase 0, times the tracker's
    # confidence; 0: off). The choreograph variant with the tracker's cue only (not no-retempo, random, motion-graph
    # or tempo_target tm). 0.8 calibrated on 17 Dance with Melody songs nobody reports on (bench/calibrate_joins.py
    # --every 2 --param lambda_beat; README): beat RMS 0.1328 -> 0.1249 s, speed -2.1 %, CV -1.3 % (danced street:
    # 0.1345 -> 0.1214 s, CV +5.5 %)
    lambda_beat: float = 0.8
    # the operator's hand (engine.choreography.live.MODES): auto dances to music and idles otherwise
    mode: str = "auto"
    variant: str = "choreograph"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.tempo_target not in TEMPO_TARGETS:
            raise ConfigError(f"unknown tempo target {self.tempo_target!r}; choose one of {', '.join(TEMPO_TARGETS)}")
        if not self.tm_domain_scale > 0:
            raise ConfigError("tm_domain_scale must be > 0")
        if self.mode not in MODES:
            raise ConfigError(f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.variant not in VARIANTS:
            raise ConfigError(f"unknown variant {self.variant!r}; choose one of {', '.join(VARIANTS)}")
        if self.k < 1:
            raise ConfigError("k must be at least 1")
        if min(self.lambda_tempo, self.lambda_energy, self.auto_tempo_weight, self.auto_hysteresis,
               self.auto_meter_weight) < 0:
            raise ConfigError("lambda_tempo, lambda_energy, auto_tempo_weight, auto_meter_weight and auto_hysteresis "
                              "must be >= 0")
        if min(self.auto_head_clip, self.auto_head_hysteresis, self.genre_margin, self.lambda_repeat) < 0 \
                or self.genre_tau_hops < 1 or not 0.0 < self.max_per_performance <= 1.0 or self.repeat_tau_s <= 0 \
                or not 0.0 < self.max_recent_share <= 1.0:
            raise ConfigError("auto_head_clip, auto_head_hysteresis, genre_margin and lambda_repeat must be >= 0, "
                              "genre_tau_hops >= 1, max_per_performance and max_recent_share within (0, 1], "
                              "repeat_tau_s > 0")
        if self.lambda_still < 0 or not 0.0 < self.still_quantile < 1.0:
            raise ConfigError("lambda_still must be >= 0 and still_quantile within (0, 1)")
        if not 0.0 <= self.lambda_beat < math.inf:  # NaN fails too (it would turn the term off unseen)
            raise ConfigError("lambda_beat must be a finite number >= 0")
        if self.auto_k < 1 or not 0.0 < self.auto_quantile < 1.0 or self.auto_tau_hops < 1:
            raise ConfigError("auto_k must be >= 1, auto_quantile within (0, 1), auto_tau_hops >= 1")
        if not self.style.strip():
            raise ConfigError("style must name a genre, a family or auto")
        if not 0.0 <= self.inertia_s <= 1.0:
            raise ConfigError("inertia_s must be within 0..1 s (one node)")
        warp = (self.warp_step_penalty, self.warp_smooth, self.warp_steady, self.warp_taper)
        if min(warp) < 0 or self.warp_peak_weight <= 0:
            raise ConfigError("warp_step_penalty, warp_smooth, warp_steady and warp_taper must be >= 0, "
                              "warp_peak_weight > 0")
