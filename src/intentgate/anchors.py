"""Deterministic replay anchors (SPEC §8).

- t0: first frame after the interaction agent's trailing edge clears the ego plane (x = 0, the
  lateral plane through the ego reference point); for a merge, first frame after the merging
  agent's body lies entirely inside the ego lane.
- drift onset: first frame at which the Baseline's lane-normalised ego offset (executed lateral
  position relative to the trusted lane centre) exceeds `DRIFT_THRESHOLD_M` and keeps growing for
  `DRIFT_FRAMES` valid frames.
- corridor exit: first cycle at whose start the Baseline's executed lateral state is outside the
  corridor.
"""

from __future__ import annotations

from collections.abc import Sequence

from .types import PerceptionFrame

DRIFT_THRESHOLD_M = 1.0  # m, SPEC §8
DRIFT_FRAMES = 5  # frames of continued growth, SPEC §8


def interaction_t0(frames: Sequence[PerceptionFrame], agent_id: str | None, kind: str,
                   lane_half_width: float) -> float | None:
    """t0 in seconds, or None when there is no interaction agent or it never clears.

    Args:
        frames: the case's perception frames, in time order.
        agent_id: the interaction agent's track id (None: no interaction).
        kind: ``merge`` (t0 = the body lies inside the ego lane) or any other kind (t0 = the trailing
            edge crosses the ego plane).
        lane_half_width: m, half-width of the ego lane.
    """
    if agent_id is None:
        return None
    prev: float | None = None
    prev_inside: bool | None = None
    for fr in frames:
        a = next((a for a in fr.agents if a.agent_id == agent_id), None)
        if a is None:
            continue
        if kind == "merge":
            inside = abs(a.y) + a.width / 2 <= lane_half_width
            if prev_inside is not None and inside and not prev_inside:
                return fr.t
            prev_inside = inside
            continue
        if prev is not None:
            moving_back = a.x < prev
            trailing = a.x + a.length / 2 if moving_back else a.x - a.length / 2
            prev_trailing = prev + a.length / 2 if moving_back else prev - a.length / 2
            if (moving_back and prev_trailing >= 0 > trailing) or \
                    (not moving_back and prev_trailing <= 0 < trailing):
                return fr.t
        prev = a.x
    return None


def drift_onset(times: Sequence[float], offsets: Sequence[float],
                threshold: float = DRIFT_THRESHOLD_M, frames: int = DRIFT_FRAMES) -> float | None:
    """First time |offset| > threshold and |offset| grows over the next ``frames`` frames.

    >>> drift_onset([0, 1, 2, 3, 4, 5, 6, 7], [0, .5, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6], frames=5)
    2
    """
    mags = [abs(v) for v in offsets]
    for i, m in enumerate(mags):
        if m > threshold and i + frames < len(mags) and \
                all(mags[j + 1] > mags[j] for j in range(i, i + frames)):
            return times[i]
    return None
