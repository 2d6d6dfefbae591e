"""Frozen, hashed configuration of the evidence engine (docs/spec.md §8–§10).

Every number a metric or a case construction uses is a named field here, with its unit; the whole
`EvalConfig` has a content hash that is written into every per-case result and the report.

>>> InjectionConfig().n_frames(0.1)
8
>>> EvalConfig().content_hash() == EvalConfig().content_hash()
True
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..config import SCORE_VARIANTS, Hashable

#: The score variants of the paper's ablation (Table IV plus the fused score); variants registered later (ours:
#: ``geo_d``) enter the operating-point designs, not the ablation replays.
ABLATION_VARIANTS: tuple[str, ...] = ("full", "d_only", "conf_only", "geometry_only", "fused")

#: Replay configurations run on every fault-injection case (docs/spec.md §8).
REPLAY_CONFIGS: tuple[str, ...] = ("v1", "v2a", "v2b")
#: The primary configuration (docs/spec.md §6: v2b is primary); the JSON's fault_injection block reports it.
PRIMARY_CONFIG = "v2b"
#: The arm the fault_injection block reports (the whole decision layer).
PRIMARY_ARM = "full"


@dataclass(frozen=True, slots=True)
class InjectionConfig(Hashable):
    """Post-interaction perception disturbance (docs/spec.md §10.2); defaults reproduce the main case.

    The perceived lane centre is displaced by ``offset_lanes`` lane widths toward the interaction side
    (the side the agent passed on; for a merge, the side it came from) for ``duration_s``, starting
    ``delay_frames`` frames after t0 (the main case: latch onto the adjacent lane for 0.8 s, from the
    first frame after t0).
    """

    offset_lanes: float = 1.0  # lane widths of displacement (1.0 = latch onto the adjacent lane)
    lane_width_m: float = 3.6  # m, lane width used for the displacement (the corpus's default width)
    duration_s: float = 0.8  # s, how long the displacement lasts
    delay_frames: int = 1  # frames after t0 at which it begins
    pre_s: float = 1.0  # s, replay window before t0 (clipped to the scene; α = 0.7: 0.7^10 = 3 % memory left)
    post_s: float = 2.5  # s, replay window after t0 (clipped to the scene)
    min_pre_s: float = 1.0  # s, a case with less recorded time before t0 is skipped (too short)
    min_post_s: float = 2.0  # s, a case with less recorded time after t0 is skipped (too short)
    max_agents: int = 3  # nearest described vehicles per frame handed to the layer (the interaction agent always)
    min_ego_speed: float = 2.0  # m/s, a near-stationary ego at t0 cannot drift: skipped
    max_unknown_lane_frac: float = 0.5  # a window whose ego lane is unknown more often is skipped

    def __post_init__(self) -> None:
        if self.duration_s <= 0 or self.delay_frames < 0:
            raise ValueError("duration_s must be positive and delay_frames >= 0")
        if self.min_pre_s > self.pre_s or self.min_post_s > self.post_s:
            raise ValueError("min_pre_s/min_post_s must not exceed pre_s/post_s")

    def n_frames(self, dt: float) -> int:
        """Frames the displacement lasts at frame step ``dt`` (s)."""
        return max(1, int(round(self.duration_s / dt)))

    def offset_m(self) -> float:
        """m, magnitude of the lane-centre displacement."""
        return self.offset_lanes * self.lane_width_m


@dataclass(frozen=True, slots=True)
class SweepConfig(Hashable):
    """θ sweep and operating points of the anticipation evaluation (docs/spec.md §9)."""

    theta_min: float = 0.05  # lowest θ_on of the sweep
    theta_max: float = 2.00  # highest θ_on of the sweep
    theta_step: float = 0.05  # grid step
    yellow_offset: float = 0.10  # θ_off = θ_on − this (capped at θ_on / 2 for the lowest θ)
    conflict_labels: tuple[str, ...] = ("block", "merge")  # a track is positive if any window has one
    #: the paper's matched pair (Table IV daggers): the matched-FP level is the lower of their best-J FPs
    matched_pair: tuple[tuple[str, str], ...] = (("full", "deployed"), ("geometry_only", "pure"))

    def grid(self) -> tuple[float, ...]:
        n = int(round((self.theta_max - self.theta_min) / self.theta_step)) + 1
        return tuple(round(self.theta_min + i * self.theta_step, 6) for i in range(n))


@dataclass(frozen=True, slots=True)
class FusedFitConfig(Hashable):
    """Grid fit of the fused score s = (1 − c) + λ·d + w·geo: (λ, w) on train, θ on val."""

    lams: tuple[float, ...] = (0.0, 0.25, 0.5, 1.0, 2.0)  # candidate λ
    weights: tuple[float, ...] = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)  # candidate geometric weight w


@dataclass(frozen=True, slots=True)
class NominalConfig(Hashable):
    """Nominal segments for false triggers (docs/spec.md §9): cycles outside every block/merge/yield window."""

    excluded_labels: tuple[str, ...] = ("block", "merge", "yield")  # windows that make a cycle non-nominal
    min_segment_s: float = 3.0  # s, shorter nominal runs are not scored (the EWMA restarts per segment)
    anatomy_lookback: int = 10  # cycles before a trigger examined for `uncertain` routing
    merge_window_s: float = 2.0  # s, a merge-labelled window covers [t, t + this] (A4)


@dataclass(frozen=True, slots=True)
class PreregConfig(Hashable):
    """Preregistered acceptance thresholds (docs/spec.md §9), frozen before any run."""

    a1_max_triggers_per_min: float = 0.5  # A1: v2b false triggers per minute must not exceed this
    a2_all_cases: bool = True  # A2: the flag must precede the drift onset in every replay case
    a3_reference_config: str = "v1"  # A3: main-case outcomes must equal this config's
    a4_descriptive: bool = True  # A4: merge control, Yellow/Red in merge windows (no threshold)


@dataclass(frozen=True, slots=True)
class Prereg3Config(Hashable):
    """Round-3 preregistration (docs/spec.md §9): the operating point on held-out scenes, frozen before the run.

    The design of ours is chosen by ``design_rule`` on the corpus's *train*-split scenes only (traces scored out
    of fold), before any held-out figure is computed; B1–B4 are then measured on held-out scenes.
    """

    b1_max_triggers_per_min: float = 0.5  # B1: held-out false triggers per nominal minute at most
    b1_min_minutes: float = 30.0  # B1: ... on at least this many nominal minutes
    b1_min_sources: int = 4  # B1: ... from at least this many sources
    b2_min_gate_before_exit: float = 0.80  # B2: held-out clean-case gate-before-exit at least
    b3_design: str = "xg1"  # B3: the registered design whose main case must be repaired (every shipped model)
    b4_min_positive_tracks: int = 300  # B4: matched-FP comparison answered on at least this many positive tracks
    design_rule: str = (
        "per candidate design (v2b, veto_post, fused_lift, geo_d, excursion), fit its thresholds by the calibration "
        "rule on the train-split scenes with the classical and the gbm+logreg models (out-of-fold traces); a design "
        "qualifies when both fits are within b1_max_triggers_per_min; among qualifying designs the highest mean "
        "train gate-before-exit wins, ties within 0.01 to the one with fewer fitted parameters "
        "(v2b < veto_post < geo_d < excursion < fused_lift); if none qualifies, the lowest mean train "
        "false-trigger rate; the winner is registered as b3_design with its classical train-split fit")


@dataclass(frozen=True, slots=True)
class Prereg4Config(Prereg3Config):
    """Round-4 preregistration (docs/spec.md §9): round 3 with detection that leaves the planner time to repair.

    Registered on 2026-12-23 *after* round 3's figures on the shared corpus were read, because they showed a
    defect of round 3's detection measure: a Red one cycle before the Baseline's exit counts as "before the exit",
    and round 3's winner (xg1) gates the clean cases exactly one cycle before it (94 % of them) — too late to
    repair: in the main case a gate 200 ms before the exit repairs and 100 ms before does not, under every
    excursion rate tried. The lead (``min_lead_cycles``) comes from the main case's planner, not from corpus
    figures. On the shared corpus round 4 is therefore not confirmatory; on scenes it has not seen, it is.
    Round 3's thresholds (C1, C2, C4 read them as B1, B2, B4 do) are inherited, so the same verdict code reads both.
    """

    b3_design: str = "xg2"  # C3: the registered design whose main case must be repaired (every shipped model)
    design_rule: str = (
        "round 3's design rule (the same candidate designs, models, bound and tie order), with a clean case counted "
        "as detected only when its first Red at or after t0 comes at least min_lead_cycles cycles before the "
        "Baseline's corridor exit, in the fit and in C2; the winner is registered as b3_design with its classical "
        "train-split fit")
    min_lead_cycles: int = 2  # C2 and the design rule: a case counts when its first Red leads the exit by this much


@dataclass(frozen=True, slots=True)
class EvalConfig(Hashable):
    """Everything that determines the evidence engine's numbers."""

    injection: InjectionConfig = field(default_factory=InjectionConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    fused: FusedFitConfig = field(default_factory=FusedFitConfig)
    nominal: NominalConfig = field(default_factory=NominalConfig)
    configs: tuple[str, ...] = REPLAY_CONFIGS  # replay configurations
    ablation_config: str = PRIMARY_CONFIG  # configuration whose gate the ablation variants modify
    variants: tuple[str, ...] = ABLATION_VARIANTS  # score variants of the ablation
    eligibilities: tuple[str, ...] = ("deployed", "pure")

    def __post_init__(self) -> None:
        bad = [v for v in self.variants if v not in SCORE_VARIANTS]
        if bad:
            raise ValueError(f"unknown score variants {bad}; known: {SCORE_VARIANTS}")
