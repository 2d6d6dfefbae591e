"""Monocular perception: dashcam video to per-frame agent descriptors (paper §III-A, Fig. 2).

Stages, one module each: ``detect`` (detector registry) → ``track`` (ByteTrack) → ``lanes`` (colour
lane-line fits) → ``ground`` (pinhole ground plane on the lane vanishing point) → ``measure`` (tracks to
the docs/spec.md §2 descriptors) → ``twin`` (bird's-eye corridor) / ``viz`` (overlay figure, annotated
MP4); ``pipeline`` runs them over a clip and ``cli`` wires ``intentgate perceive``.

Optional dependencies (``onnxruntime``, ``supervision``, ``cv2``, ``ultralytics``) are imported inside
the component that needs them, so ``import intentgate.perception`` works without them.
"""

from __future__ import annotations

from .config import (
    PERCEPTION_V1,
    PERCEPTION_V2,
    CameraConfig,
    DescriptorConfig,
    DetectorConfig,
    LaneConfig,
    PerceptionConfig,
    TrackerConfig,
)

__all__ = [
    "PERCEPTION_V1",
    "PERCEPTION_V2",
    "CameraConfig",
    "DescriptorConfig",
    "DetectorConfig",
    "LaneConfig",
    "PerceptionConfig",
    "TrackerConfig",
]
