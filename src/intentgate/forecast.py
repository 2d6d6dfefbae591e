"""Geometric forecast π_pred from current kinematics and the committed maneuver (SPEC §5).

Rules, in precedence order:

1. too-short history (``history_s < min_history_s``), lane ``offroad``/``unknown`` → ``ambiguous``;
2. a committed lateral excursion of the ego (``|committed_lateral_rate| > lateral_rate_threshold``)
   → ``crosses_lane``;
3. an agent outside the ego lane moving laterally toward it faster than
   ``agent_lateral_threshold`` and close enough to reach the ego lane within ``horizon_s`` at that
   rate → ``crosses_lane`` (version 1 had no reach condition: a car two lanes over with a noisy
   monocular lateral rate counted as crossing);
4. an agent in the ego lane ahead: closing (``closing ≥ −closing_threshold``) → ``closes_gap``,
   receding → ``opens_gap``;
5. an agent in the ego lane behind: closing → ``closes_gap``, else ``opens_gap``;
6. any other agent out of the ego lane → ``passes_clear``.

>>> from intentgate.types import AgentDescriptor, EgoState
>>> a = AgentDescriptor("1", 20.0, 0.0, 0.2, 0.0, "ego", False, "pre")
>>> print(forecast(a, EgoState(15.0, 0.0, 0.0), ForecastConfig()))
closes_gap
>>> print(forecast(a, EgoState(15.0, 0.0, 1.2), ForecastConfig()))
crosses_lane
"""

from __future__ import annotations

from .config import ForecastConfig
from .types import AgentDescriptor, EgoState, ForecastMode

_AMBIGUOUS_LANES = ("offroad", "unknown")


def forecast(agent: AgentDescriptor, ego: EgoState, cfg: ForecastConfig) -> ForecastMode:
    """π_pred for one agent given the ego's committed maneuver."""
    if agent.history_s < cfg.min_history_s or agent.lane in _AMBIGUOUS_LANES:
        return ForecastMode.AMBIGUOUS
    if abs(ego.committed_lateral_rate) > cfg.lateral_rate_threshold:
        return ForecastMode.CROSSES_LANE
    if agent.lane != "ego":
        toward = -agent.lateral_rate if agent.y > 0 else agent.lateral_rate
        if agent.lane != "oncoming" and toward > cfg.agent_lateral_threshold:
            gap = abs(agent.y) - agent.width / 2 - cfg.lane_half_width  # m to the ego lane boundary
            if cfg.version < 2 or gap <= toward * cfg.horizon_s:
                return ForecastMode.CROSSES_LANE
        return ForecastMode.PASSES_CLEAR
    return ForecastMode.CLOSES_GAP if agent.closing_speed >= -cfg.closing_threshold else ForecastMode.OPENS_GAP


def ego_forecast(ego: EgoState, cfg: ForecastConfig) -> ForecastMode:
    """π_pred of the ego alone (used when no agent is present): crosses_lane or ambiguous."""
    if abs(ego.committed_lateral_rate) > cfg.lateral_rate_threshold:
        return ForecastMode.CROSSES_LANE
    return ForecastMode.AMBIGUOUS
