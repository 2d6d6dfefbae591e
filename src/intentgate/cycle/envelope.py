"""Corridor safety envelope: reject a committed horizon that leaves the (tightened) corridor (docs/spec.md §7).

Signal only, as in the paper: no minimum-risk maneuver runs.
"""

from __future__ import annotations

from ..config import EnvelopeConfig
from ..types import CommittedTrajectory, RiskState


def envelope_bound(risk: RiskState, cfg: EnvelopeConfig) -> float:
    """m, corridor half-width under ``risk`` (shrunk under Yellow and Red).

    >>> round(envelope_bound(RiskState.RED, EnvelopeConfig()), 6)
    1.3
    """
    if risk is RiskState.YELLOW:
        return cfg.half_width - cfg.yellow_tightening
    if risk is RiskState.RED:
        return cfg.half_width - cfg.red_tightening
    return cfg.half_width


def envelope_check(traj: CommittedTrajectory, risk: RiskState, cfg: EnvelopeConfig) -> bool:
    """True when a committed waypoint lies outside the (tightened) corridor: the trajectory is rejected.

    >>> t = CommittedTrajectory((0.1,), (2.5,), (1.6,), (0.0,), 0.0, "nominal")
    >>> envelope_check(t, RiskState.GREEN, EnvelopeConfig()), envelope_check(t, RiskState.RED, EnvelopeConfig())
    (False, True)
    """
    bound = envelope_bound(risk, cfg)
    return any(abs(y) > bound for y in traj.y)
