"""Multi-object tracking: ByteTrack over the detector output, with stable integer ids.

The implementation is ``supervision.ByteTrack`` (supervision < 0.31, pinned by the ``perception``
extra). Parameters come from the frozen `TrackerConfig`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import TrackerConfig
from .detect import Detections


@dataclass(frozen=True, slots=True)
class Tracks:
    """Tracked boxes of one frame: ``xyxy`` (n, 4) float px, ``score`` (n,), ``class_id`` (n,) int,
    ``track_id`` (n,) int (stable across frames, ≥ 1)."""

    xyxy: np.ndarray
    score: np.ndarray
    class_id: np.ndarray
    track_id: np.ndarray
    class_names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def names(self) -> list[str]:
        return [self.class_names[int(c)] for c in self.class_id]


def _supervision() -> Any:
    """The ``supervision`` module, with its ``ByteTrack`` (removed in 0.31)."""
    try:
        import supervision as sv
    except ImportError as exc:
        raise ImportError("ByteTrack needs supervision<0.31 (pip install 'intentgate[perception]')") from exc
    if not hasattr(sv, "ByteTrack"):
        raise ImportError(f"supervision {getattr(sv, '__version__', '?')} has no ByteTrack; "
                          "install supervision<0.31 (pip install 'intentgate[perception]')")
    return sv


class ByteTracker:
    """ByteTrack with the parameters of a `TrackerConfig`.

    Args:
        cfg: frozen tracker parameters.
        fps: frame rate of the clip (scales the lost-track buffer), frames/s.
    """

    def __init__(self, cfg: TrackerConfig, fps: float) -> None:
        sv = self._sv = _supervision()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._impl = sv.ByteTrack(track_activation_threshold=cfg.track_activation_threshold,
                                      lost_track_buffer=cfg.lost_track_buffer,
                                      minimum_matching_threshold=cfg.minimum_matching_threshold,
                                      frame_rate=fps, minimum_consecutive_frames=cfg.minimum_consecutive_frames)
        self.cfg = cfg

    def update(self, det: Detections) -> Tracks:
        """Associate one frame's detections; returns only confirmed tracks (with ids)."""
        sv = self._sv
        d = sv.Detections(xyxy=np.asarray(det.xyxy, dtype=np.float32).reshape(-1, 4),
                          confidence=np.asarray(det.score, dtype=np.float32),
                          class_id=np.asarray(det.class_id, dtype=int))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = self._impl.update_with_detections(d)
        tid = out.tracker_id if out.tracker_id is not None else np.zeros(0, dtype=int)
        keep = np.asarray(tid) >= 0
        conf = out.confidence if out.confidence is not None else np.ones(len(out))
        return Tracks(np.asarray(out.xyxy, dtype=float)[keep], np.asarray(conf, dtype=float)[keep],
                      np.asarray(out.class_id, dtype=int)[keep], np.asarray(tid, dtype=int)[keep],
                      det.class_names)
