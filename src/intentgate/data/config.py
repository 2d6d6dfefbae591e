"""Frozen configuration of the data layer: resampling, descriptors, labelling rule, corpus.

Every threshold the readers, the descriptor extraction and the labelling rule use is a named field
here; the corpus carries `CorpusConfig.content_hash()` in its file metadata and manifest.

>>> CorpusConfig().content_hash() == CorpusConfig().content_hash()
True
>>> CorpusConfig().label.horizon_s
2.0
"""

from __future__ import annotations

from dataclasses import dataclass, field

from intentgate.config import ForecastConfig, Hashable
from intentgate.types import POST_WINDOW_S

#: Version of the windows.parquet schema; bump the major part when a column changes meaning, the minor part when
#: columns are added (1.1: record_v5, speed_rate, closing_rate, ego_accel appended).
SCHEMA_VERSION = "1.1"


@dataclass(frozen=True, slots=True)
class SceneConfig(Hashable):
    """Resampling of every source onto the planning-cycle grid."""

    dt: float = 0.1  # s, cycle grid step (10 Hz, docs/spec.md §1)
    max_interp_gap_s: float = 0.55  # s, a source gap longer than this stays invalid after resampling
    velocity_half_window: int = 2  # steps, half-window of the central difference for derived velocity
    min_track_steps: int = 5  # steps, shorter tracks (after resampling) are dropped
    default_lane_width: float = 3.6  # m, lane width where the map gives none
    lane_point_spacing: float = 1.0  # m, lane centre lines are resampled to this spacing
    #: m/s, an annotated velocity that differs from the position-derived one by more than this (vector
    #: norm) is contradicted by the positions and replaced by the position-derived velocity (e.g. the zero
    #: velocity on a ScenarioNet nuScenes track's last sample, NGSIM speed bumps the positions lack).
    velocity_check_tol: float = 1.0
    #: steps, half-window of the central difference the annotated velocity is checked against
    velocity_check_half_window: int = 2
    max_abs_position: float = 1.0e7  # m, |x| or |y| beyond this is off the Earth in any projection: corrupt

    def __post_init__(self) -> None:
        if self.dt <= 0 or self.max_interp_gap_s < self.dt:
            raise ValueError("dt must be positive and max_interp_gap_s >= dt")


@dataclass(frozen=True, slots=True)
class DescriptorConfig(Hashable):
    """Descriptor extraction (docs/spec.md §2)."""

    lane_heading_tol_deg: float = 60.0  # deg, a lane point matches a vehicle only within this heading
    offroad_margin: float = 1.0  # m, beyond half a lane width + margin from any lane centre → offroad
    oncoming_heading_deg: float = 120.0  # deg, |heading offset| above this → oncoming
    lane_search_k: int = 16  # nearest lane points examined per query
    band_offroad_lanes: float = 3.0  # no map: |y| beyond this many lane widths → offroad
    band_max_yaw_rate: float = 0.1  # rad/s, no map: while the ego turns faster, lanes are `unknown`
    post_window_s: float = POST_WINDOW_S  # s, phase `post` lasts this long after t0 (docs/spec.md §2)
    ego_length: float = 4.7  # m, ego length where the source gives none
    ego_width: float = 1.9  # m
    max_range: float = 80.0  # m, agents farther than this from the ego are not described
    agent_kinds: tuple[str, ...] = ("vehicle",)  # kinds that get windows (docs/spec.md §2: nearby vehicles)
    hold_s: float = 3.0  # s, an agent unseen for up to this long is described as occluded (held state)
    forecast: ForecastConfig = field(default_factory=ForecastConfig)


@dataclass(frozen=True, slots=True)
class LabelConfig(Hashable):
    """The deterministic labelling rule (docs/spec.md §3) and windowing."""

    horizon_s: float = 2.0  # s, future looked at
    window_step_s: float = 0.5  # s, windows are taken every this often
    yield_decel: float = 1.5  # m/s, speed drop over the horizon that counts as yielding
    block_dv: float = 1.0  # m/s, |Δv| below this = constant speed (block)
    gap_tolerance: float = 0.5  # m, "gap does not shrink / not growing" tolerance on the range
    merge_lateral_rate: float = 0.2  # m/s, mean lateral closing rate required for a merge
    merge_dwell_s: float = 0.3  # s, time in the ego lane that counts as having entered it
    min_future_valid: float = 0.8  # fraction of future steps the agent must be observed
    #: deg, a merge needs the agent's heading within this of the ego lane's direction at the entry step
    #: (crossing traffic is not a merge)
    merge_max_heading_deg: float = 45.0
    #: m/s, a merge needs the agent's own speed at the entry step at least this (a parked car is not one)
    merge_min_speed: float = 1.0
    #: m, the ego-lane reference path reaches this far ahead of and behind the ego's lane (lanes chained)
    lane_path_reach: float = 100.0
    #: m, a lane continues another (successor) when its first centre point lies within this of the
    #: other's last one
    lane_chain_gap: float = 1.5
    #: deg, ... and its first direction is within this of the other's last direction
    lane_chain_heading_deg: float = 45.0
    #: m, the reference path is extended by straight lines of this length beyond both of its ends
    lane_path_extension: float = 100.0
    #: m, scene fingerprints round positions to this grid (content de-duplication before the split)
    dedup_round: float = 0.1
    #: two scenes of one source are duplicates when both their ego states and all their states (rounded
    #: world positions, times ignored) overlap by at least this Jaccard index
    dedup_min_overlap: float = 0.9
    majority_cap: float = 2.0  # majority class capped at this multiple of the second class (paper: 2×)
    val_fraction: float = 0.2  # scenes per source in the validation split
    seed: int = 20240611  # split and cap seed

    def __post_init__(self) -> None:
        if self.horizon_s <= 0 or self.window_step_s <= 0:
            raise ValueError("horizon_s and window_step_s must be positive")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError("val_fraction must lie in (0, 1)")
        if not 0.0 < self.dedup_min_overlap <= 1.0 or self.dedup_round <= 0:
            raise ValueError("dedup_min_overlap must lie in (0, 1] and dedup_round be positive")
        if self.majority_cap < 1.0:
            raise ValueError("majority_cap must be >= 1 (use a large value to disable)")


@dataclass(frozen=True, slots=True)
class MiningConfig(Hashable):
    """Interaction mining (docs/spec.md §10.2)."""

    max_lateral: float = 10.0  # m, |y| at the longitudinal crossing must be below this
    min_speed: float = 1.0  # m/s, the ego or the agent must move at least this fast at t0
    nominal_labels: tuple[str, ...] = ("block", "merge", "yield")  # a nominal scene has none of these


@dataclass(frozen=True, slots=True)
class CorpusConfig(Hashable):
    """Everything that determines the corpus bytes."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    mining: MiningConfig = field(default_factory=MiningConfig)
    commonroad_egos: int = 1  # pseudo-egos per CommonRoad scenario (NGSIM has no ego vehicle)
