"""Frozen, versioned configuration of the monocular perception stack.

Every threshold the stages use is a named field here, with its unit; the whole stack is one
`PerceptionConfig` whose content hash is written into the descriptor file's header.

``PERCEPTION_V2`` is the default; ``PERCEPTION_V1`` keeps the first release's descriptor choices
(bottom-centre lateral contact, border ``during`` at any range, 0.6 s least-squares lateral rate) so
the two can be compared on the same clip.

>>> PERCEPTION_V2.content_hash() == PerceptionConfig().content_hash()
True
>>> PERCEPTION_V1.content_hash() != PERCEPTION_V2.content_hash()
True
>>> PERCEPTION_V2.detector.classes
('car', 'truck', 'bus', 'motorcycle')
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from intentgate.config import Hashable
from intentgate.types import POST_WINDOW_S

#: Vehicle classes the decision layer consumes (COCO names).
VEHICLE_CLASSES: tuple[str, ...] = ("car", "truck", "bus", "motorcycle")


@dataclass(frozen=True, slots=True)
class DetectorConfig(Hashable):
    """Object detector (``detect.py``)."""

    backend: str = "yolox-onnx"  # registry name, see `detect.detector_names()`
    score_threshold: float = 0.30  # objectness × class probability, below → dropped
    nms_iou: float = 0.45  # IoU above which the lower-scored box is suppressed
    class_agnostic_nms: bool = True  # a car and a truck box on one vehicle suppress each other
    classes: tuple[str, ...] = VEHICLE_CLASSES  # COCO class names kept
    pad_value: int = 114  # letterbox padding grey level (YOLOX convention)
    min_box_px: float = 4.0  # px, boxes narrower or shorter than this are dropped
    threads: int = 2  # onnxruntime intra-op threads (the 2-core budget)

    def __post_init__(self) -> None:
        if not 0.0 < self.score_threshold < 1.0:
            raise ValueError(f"score_threshold must be in (0, 1), got {self.score_threshold}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ValueError(f"nms_iou must be in (0, 1], got {self.nms_iou}")
        if not self.classes:
            raise ValueError("classes must name at least one class")
        if self.threads < 1:
            raise ValueError("threads must be >= 1")


@dataclass(frozen=True, slots=True)
class TrackerConfig(Hashable):
    """ByteTrack parameters (``track.py``); ``version`` names the frozen parameter set."""

    version: str = "bytetrack-v1"
    track_activation_threshold: float = 0.35  # detection score needed to start a track
    lost_track_buffer: int = 30  # frames (at 30 fps) a lost track is kept for re-identification
    minimum_matching_threshold: float = 0.8  # IoU-cost gate of the association
    minimum_consecutive_frames: int = 2  # frames before a new track gets an id (suppresses blips)

    def __post_init__(self) -> None:
        if not 0.0 < self.track_activation_threshold < 1.0:
            raise ValueError("track_activation_threshold must be in (0, 1)")
        if self.lost_track_buffer < 0 or self.minimum_consecutive_frames < 1:
            raise ValueError("lost_track_buffer must be >= 0 and minimum_consecutive_frames >= 1")


@dataclass(frozen=True, slots=True)
class LaneConfig(Hashable):
    """Colour + edge lane-line estimator (``lanes.py``). Image fractions are of width / height."""

    order: int = 2  # polynomial order of the reported fits x(y): 1 straight, 2 second order
    roi_top: float = 0.61  # fraction of height: ROI top row (just below the usual horizon)
    roi_bottom: float = 0.97  # fraction of height: ROI bottom row (excludes a hood)
    roi_top_left: float = 0.40  # fraction of width: ROI top-left corner
    roi_top_right: float = 0.62  # fraction of width: ROI top-right corner
    roi_bottom_left: float = 0.0  # fraction of width: ROI bottom-left corner
    roi_bottom_right: float = 1.0  # fraction of width: ROI bottom-right corner
    white_min_lightness: int = 195  # HLS L channel (0-255) above which a pixel is white paint
    white_max_saturation: int = 90  # HLS S channel (0-255) below which bright pixels count as white
    yellow_hue: tuple[int, int] = (15, 35)  # HSV hue band (OpenCV 0-180) of yellow paint
    yellow_min_saturation: int = 80  # HSV S (0-255)
    yellow_min_value: int = 120  # HSV V (0-255)
    canny_low: int = 50  # Canny hysteresis thresholds (grey levels)
    canny_high: int = 150
    edge_dilate_px: int = 9  # px, edges are dilated by this kernel before masking colour
    max_points: int = 3000  # mask pixels sampled per side for the fit
    ransac_iters: int = 80  # RANSAC line hypotheses per side
    ransac_tol_px: float = 6.0  # px at 960 px width (scaled with width), inlier distance along x
    min_inliers: int = 120  # inlier pixels needed for a valid side fit
    min_extent: float = 0.20  # fraction of ROI height the inliers must span vertically
    slope_range: tuple[float, float] = (0.35, 4.0)  # |dx/dy| bounds of a plausible boundary
    min_lane_px: float = 0.25  # fraction of width: smallest lane width at the ROI bottom
    max_lane_px: float = 1.40  # fraction of width: largest lane width at the ROI bottom
    smooth_alpha: float = 0.5  # EMA weight of the new fit (1 = no smoothing)
    jump_px: float = 40.0  # px at 960 px width: a fit moving more than this at the bottom is an outlier
    hold_frames: int = 5  # frames a side is held from its smoothed fit when missing
    seed: int = 0  # RANSAC random seed (deterministic)

    def __post_init__(self) -> None:
        if self.order not in (1, 2):
            raise ValueError(f"order must be 1 or 2, got {self.order}")
        if not 0.0 <= self.roi_top < self.roi_bottom <= 1.0:
            raise ValueError("need 0 <= roi_top < roi_bottom <= 1")
        if not 0.0 < self.smooth_alpha <= 1.0:
            raise ValueError("smooth_alpha must be in (0, 1]")
        if not 0.0 < self.min_lane_px < self.max_lane_px:
            raise ValueError("need 0 < min_lane_px < max_lane_px")


@dataclass(frozen=True, slots=True)
class CameraConfig(Hashable):
    """Pinhole camera over a flat ground plane (``ground.py``)."""

    height_m: float = 1.2  # m, camera height above the road (assumed: monocular has no scale)
    hfov_deg: float = 60.0  # deg, horizontal field of view, used when fx is None
    fx: float | None = None  # px, focal length; None → from hfov_deg and the image width
    fy: float | None = None  # px; None → fx (square pixels)
    cx: float | None = None  # px, principal point; None → image centre
    cy: float | None = None  # px; None → image centre (informational; the horizon row is estimated)
    default_horizon: float = 0.56  # fraction of height: horizon row when no vanishing point is found
    horizon_band: tuple[float, float] = (0.30, 0.80)  # fraction of height: plausible vanishing rows
    min_vp_frames: int = 5  # valid per-frame vanishing points needed to trust the clip median
    max_range_m: float = 50.0  # m, ranges beyond this are pixel-noise dominated → flagged noise
    min_rows_below_horizon: float = 2.0  # px, a contact point closer to the horizon has no range

    def __post_init__(self) -> None:
        if not (math.isfinite(self.height_m) and self.height_m > 0) or not 1.0 < self.hfov_deg < 179.0:
            raise ValueError(f"camera height must be a finite number > 0 m and the horizontal field of view in "
                             f"(1, 179) deg, got {self.height_m!r} m and {self.hfov_deg!r} deg")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"focal length {name} must be a finite number > 0 px, got {v!r}")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"principal point {name} must be a finite number of px, got {v!r}")
        if self.max_range_m <= 0:
            raise ValueError("max_range_m must be > 0")


#: Default metric size (length, width) per class, m.
CLASS_SIZES: tuple[tuple[str, float, float], ...] = (
    ("car", 4.5, 1.8),
    ("truck", 8.0, 2.5),
    ("bus", 12.0, 2.55),
    ("motorcycle", 2.2, 0.8),
)


#: m/s, the largest plausible ego speed (360 km/h); the replay loader uses the same limit.
MAX_EGO_SPEED_MPS = 100.0
#: Choices of `DescriptorConfig.lateral_contact`.
LATERAL_CONTACTS: tuple[str, ...] = ("outer-corner", "inner-corner", "bottom-centre")
#: Choices of `DescriptorConfig.lateral_rate_estimator`.
RATE_ESTIMATORS: tuple[str, ...] = ("theil-sen", "least-squares")


@dataclass(frozen=True, slots=True)
class DescriptorConfig(Hashable):
    """Per-frame descriptors from tracks, lanes and the ground plane (``measure.py``)."""

    ego_speed_mps: float = 25.0  # m/s, nominal ego speed (monocular video has no odometry)
    rate_window_s: float = 0.6  # s, window of the least-squares range-rate (closing speed) fit
    min_rate_samples: int = 4  # observations needed before a rate is reported (else 0)
    post_window_s: float = POST_WINDOW_S  # s, phase `post` lasts this long after t0 (docs/spec.md §2)
    edge_margin_px: float = 4.0  # px, a box within this of the left/right/bottom border is leaving view
    during_range_m: float = 4.0  # m, a contact range below this counts as longitudinal overlap
    # m, a box on the left/right/bottom border is `during` only below this contact range (a distant car
    # clipped by the border stays `pre`); None: any range (perception-v1 behaviour)
    during_edge_range_m: float | None = 12.0
    # lateral contact point of a box beside the image lane centre (see `measure.agent_lateral`):
    # "outer-corner" = bottom corner farthest from the lane centre (the rear face's outer edge), agent
    # centre half a class width inward; falls back to the inner corner when the outer side is clipped by
    # the border. "inner-corner" = bottom-edge point nearest the lane centre, centre half a width further
    # out (the flank's far end: reads the car nearer the lane centre). "bottom-centre" = the box's bottom
    # centre (perception-v1; includes the flank). A box spanning the lane centre always uses bottom centre.
    lateral_contact: str = "outer-corner"
    lateral_rate_window_s: float = 1.2  # s, window of the lateral-rate estimate (monocular lateral is noisy)
    # lateral-rate estimator over that window: "theil-sen" (median of pairwise slopes, robust to box-edge
    # jitter) or "least-squares"
    lateral_rate_estimator: str = "theil-sen"
    oncoming_speed_mps: float = 3.0  # m/s, agent ground speed below −this → heading 180, oncoming
    min_oncoming_history_s: float = 0.4  # s, history needed before the oncoming test is trusted
    ego_lane_half: float = 0.5  # lane widths, |lateral| below this from the lane centre → ego lane
    offroad_lanes: float = 3.5  # lane widths from the ego-lane centre beyond which → offroad
    ref_row: float = 0.95  # fraction of height: image row where ego offset and lane width are read
    class_sizes: tuple[tuple[str, float, float], ...] = CLASS_SIZES  # (class, length m, width m)
    forget_s: float = 1.5  # s, a track unseen this long (not leaving view) is forgotten

    def __post_init__(self) -> None:
        if not (math.isfinite(self.ego_speed_mps) and 0.0 <= self.ego_speed_mps <= MAX_EGO_SPEED_MPS):
            raise ValueError(f"ego speed must be a finite number in [0, {MAX_EGO_SPEED_MPS:g}] m/s, "
                             f"got {self.ego_speed_mps!r}")
        if self.ego_speed_mps < 0 or self.post_window_s <= 0 or self.rate_window_s <= 0:
            raise ValueError("ego_speed_mps >= 0, post_window_s > 0 and rate_window_s > 0 required")
        if self.min_rate_samples < 2:
            raise ValueError("min_rate_samples must be >= 2")
        if not 0.0 < self.ego_lane_half < self.offroad_lanes:
            raise ValueError("need 0 < ego_lane_half < offroad_lanes")
        if self.lateral_contact not in LATERAL_CONTACTS:
            raise ValueError(f"lateral_contact must be one of {LATERAL_CONTACTS}, got {self.lateral_contact!r}")
        if self.lateral_rate_estimator not in RATE_ESTIMATORS:
            raise ValueError(f"lateral_rate_estimator must be one of {RATE_ESTIMATORS}, "
                             f"got {self.lateral_rate_estimator!r}")
        if self.lateral_rate_window_s <= 0:
            raise ValueError("lateral_rate_window_s must be > 0")
        if self.during_edge_range_m is not None and self.during_edge_range_m <= 0:
            raise ValueError("during_edge_range_m must be > 0 or None")

    @property
    def history_window_s(self) -> float:
        """s, how much track history the rate estimates need."""
        return max(self.rate_window_s, self.lateral_rate_window_s)

    def size_of(self, cls: str) -> tuple[float, float]:
        """(length, width) in m of a class; unknown classes get the car size."""
        for name, length, width in self.class_sizes:
            if name == cls:
                return length, width
        return self.class_sizes[0][1], self.class_sizes[0][2]


@dataclass(frozen=True, slots=True)
class PerceptionConfig(Hashable):
    """The whole perception stack, frozen; ``version`` names the preset."""

    version: str = "perception-v2"
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    lanes: LaneConfig = field(default_factory=LaneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)

    def replace(self, **changes: object) -> PerceptionConfig:
        """A new config (new hash); nested fields as ``camera=dataclasses.replace(...)``."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


#: Default preset: outer-corner lateral contact, range-bounded border `during`, Theil-Sen lateral rate.
PERCEPTION_V2 = PerceptionConfig()

#: First release's descriptor choices (for before/after comparisons); otherwise identical to v2.
PERCEPTION_V1 = PerceptionConfig(
    version="perception-v1",
    descriptors=DescriptorConfig(during_edge_range_m=None, lateral_contact="bottom-centre",
                                 lateral_rate_window_s=0.6, lateral_rate_estimator="least-squares"),
)

#: Presets by name (``intentgate perceive --preset``).
PRESETS: dict[str, PerceptionConfig] = {"v1": PERCEPTION_V1, "v2": PERCEPTION_V2}
