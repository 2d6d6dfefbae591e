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
    #: m, a lane width from a map outside [lane_width_min, lane_width_max] is implausible for one lane (a
    #: ScenarioNet Waymo lane reaches 97 m where its boundaries are missing): the default width is used at
    #: those points instead, and the lanes concerned are counted (manifest ``lane_width_fallbacks``)
    lane_width_min: float = 2.5
    lane_width_max: float = 6.0  # m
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
        if not 0 < self.lane_width_min <= self.default_lane_width <= self.lane_width_max:
            raise ValueError("need 0 < lane_width_min <= default_lane_width <= lane_width_max")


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
    #: m/s, a mean lateral closing rate above this is no car's lane change (peaks are 2–3 m/s): the lane
    #: geometry is at fault (a chained lane off the ego's route, a lateral step between two lanes), so the
    #: window is not a merge (counted in the manifest as ``merge_geometry_faults``)
    merge_max_lateral_rate: float = 4.0
    #: m, the ego-lane reference path reaches this far ahead of and behind the ego's lane (lanes chained)
    lane_path_reach: float = 100.0
    #: m, a lane continues another (successor) when its first centre point lies within this of the
    #: other's last one
    lane_chain_gap: float = 1.5
    #: deg, ... and its first direction is within this of the other's last direction
    lane_chain_heading_deg: float = 45.0
    #: m, the reference path is extended by straight lines of this length beyond both of its ends
    lane_path_extension: float = 100.0
    #: a lane is chained into the ego lane only if the ego's recorded positions lie on it: at least this
    #: share of the ego's path points whose foot falls inside the lane's extent lie inside the lane
    #: (|offset| <= half width), and at least one does (lay-bys, fork branches, a cross street the ego
    #: never enters are not chained)
    lane_chain_min_share: float = 0.5
    #: m, scene fingerprints round positions to this grid (content de-duplication before the split)
    dedup_round: float = 0.1
    #: two scenes are duplicates (the later id dropped) when both their ego states and all their states
    #: (rounded world positions, times ignored) overlap by at least this Jaccard index, or when their egos
    #: and at least this share of the later scene's moving vehicles are shared tracks (below)
    dedup_min_overlap: float = 0.9
    #: s, lag of the displacement vectors that fingerprint a track's motion up to a rigid shift and a time
    #: offset (id-tagged, rounded to ``dedup_round``; displacements under ``dedup_min_motion`` m ignored)
    dedup_motion_lag_s: float = 1.0
    dedup_min_motion: float = 0.5  # m
    #: scenes sharing at least this many vehicles (same id, same displacements, one frame shift voted by all:
    #: `labels.find_shared_traffic`) carry the same traffic: they go to one split (merged)
    dedup_min_shared_tracks: int = 3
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
        if self.merge_max_lateral_rate <= self.merge_lateral_rate:
            raise ValueError("merge_max_lateral_rate must exceed merge_lateral_rate")
        if not 0.0 < self.lane_chain_min_share <= 1.0 or self.dedup_min_shared_tracks < 1:
            raise ValueError("lane_chain_min_share must lie in (0, 1] and dedup_min_shared_tracks be >= 1")
        if self.majority_cap < 1.0:
            raise ValueError("majority_cap must be >= 1 (use a large value to disable)")


@dataclass(frozen=True, slots=True)
class MiningConfig(Hashable):
    """Interaction mining (docs/spec.md §10.2)."""

    max_lateral: float = 10.0  # m, |y| at the longitudinal crossing must be below this
    min_speed: float = 1.0  # m/s, the ego or the agent must move at least this fast at t0
    nominal_labels: tuple[str, ...] = ("block", "merge", "yield")  # a nominal scene has none of these


@dataclass(frozen=True, slots=True)
class PseudoEgoConfig(Hashable):
    """Pseudo-egos of a ScenarioNet scene with no ego marked (``metadata['sdc_id']`` absent).

    A vehicle qualifies when it is observed at least ``min_duration_s``, travels at least ``min_travel`` m
    and is on a map lane (within half its width + `DescriptorConfig.offroad_margin` of a lane centre whose
    direction is within `DescriptorConfig.lane_heading_tol_deg` of its heading) at ``min_on_lane`` of its
    observed steps. Of the qualifying vehicles, as for CommonRoad, the one observed longest (ties: the
    longest travel, then the lowest id) becomes the ego, ``per_scene`` of them per scene, and the scene is
    cropped to its observed span.
    """

    per_scene: int = 1  # pseudo-egos per scene (each a scene of its own, one split group)
    min_duration_s: float = 4.0  # s, observed at least this long (a 2 s label horizon + windows)
    min_travel: float = 10.0  # m, path length over its observed span (moving, not parked)
    min_on_lane: float = 0.8  # share of its observed steps on a map lane

    def __post_init__(self) -> None:
        if self.per_scene < 1 or self.min_duration_s <= 0 or not 0.0 <= self.min_on_lane <= 1.0:
            raise ValueError("per_scene >= 1, min_duration_s > 0 and min_on_lane in [0, 1] are required")


@dataclass(frozen=True, slots=True)
class CorpusConfig(Hashable):
    """Everything that determines the corpus bytes."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    label: LabelConfig = field(default_factory=LabelConfig)
    mining: MiningConfig = field(default_factory=MiningConfig)
    commonroad_egos: int = 1  # pseudo-egos per CommonRoad scenario (NGSIM has no ego vehicle)
    pseudo_ego: PseudoEgoConfig = field(default_factory=PseudoEgoConfig)
