"""Surrogate planner, maneuver gating and plan repair on a kinematic bicycle (SPEC §7).

The road is straight along x in the *trusted* frame (the digital twin's corridor, held from before
any disturbance); y is lateral, + left, 0 at the trusted lane centre. The planner sees only the
*perceived* lane centre ``y_c``. Each cycle it rolls a kinematic bicycle forward over the 1.0 s
horizon and commits the result; the tracker executes the first ``dt`` of it.

- nominal: pure pursuit on the perceived centre plus a lateral-offset correction term (commanded
  lateral rate ``-offset_gain * (y - y_c)``, saturated) — without gating this is the Baseline, which
  follows a displaced lane estimate out of the corridor;
- gated (Red): corrections driven by the perceived offset are removed from the admissible set, and
  the plan is repaired toward the trusted centre at a bounded lateral rate (``repair_rate``).

The corridor safety envelope that checks the committed horizon is `intentgate.cycle.envelope`.

>>> from intentgate.config import PlannerConfig
>>> cfg = PlannerConfig()
>>> traj = plan(EgoSim(0.0, 0.0, 0.0, 25.0), 0.0, gated=False, cfg=cfg)
>>> traj.mode, len(traj.t), round(traj.lateral_rate, 3)
('nominal', 20, 0.0)
"""

from __future__ import annotations

import math

from .config import PlannerConfig
from .types import CommittedTrajectory, EgoSim

__all__ = ["EgoSim", "execute", "plan"]


def _curvature_limit(v: float, cfg: PlannerConfig) -> float:
    return cfg.max_lateral_accel / max(v * v, 1e-6)


def plan(ego: EgoSim, y_perceived: float, gated: bool, cfg: PlannerConfig) -> CommittedTrajectory:
    """Roll out and commit the next horizon.

    Args:
        ego: executed state at the start of the horizon.
        y_perceived: m, perceived lane-centre lateral position in the trusted frame.
        gated: Red this cycle — suppress perceived-offset corrections and repair toward y = 0.
        cfg: planner parameters.
    """
    n = int(round(cfg.horizon_s / cfg.step_s))
    h = cfg.step_s
    v = max(ego.speed, 0.1)
    kmax = _curvature_limit(v, cfg)
    lookahead = max(v * cfg.lookahead_s, 1.0)
    x, y, psi = ego.x, ego.y, ego.heading
    ts, xs, ys, hs = [], [], [], []
    for i in range(n):
        if gated:
            v_lat = max(-cfg.repair_rate, min(cfg.repair_rate, -cfg.offset_gain * y))
            psi_des = math.asin(max(-1.0, min(1.0, v_lat / v)))
            kappa = cfg.heading_gain * (psi_des - psi) / v
        else:
            e = y - y_perceived
            alpha = math.atan2(-e, lookahead) - psi
            kappa_pp = 2.0 * math.sin(alpha) / lookahead
            v_lat = max(-cfg.max_lateral_rate, min(cfg.max_lateral_rate, -cfg.offset_gain * e))
            psi_des = math.asin(max(-1.0, min(1.0, v_lat / v)))
            kappa = kappa_pp + cfg.heading_gain * (psi_des - psi) / v
        kappa = max(-kmax, min(kmax, kappa))
        psi += v * kappa * h
        x += v * math.cos(psi) * h
        y += v * math.sin(psi) * h
        ts.append((i + 1) * h)
        xs.append(x)
        ys.append(y)
        hs.append(psi)
    k = max(1, min(n, int(round(cfg.commit_window_s / h))))
    rate = (ys[k - 1] - ego.y) / (k * h)
    return CommittedTrajectory(tuple(ts), tuple(xs), tuple(ys), tuple(hs), rate,
                               "repair" if gated else "nominal")


def execute(traj: CommittedTrajectory, ego: EgoSim, cfg: PlannerConfig) -> tuple[EgoSim, list[float]]:
    """The tracker follows the committed horizon for one cycle.

    Returns the state at the end of the cycle and the executed lateral samples (one per step, the
    last being the end state's y).
    """
    k = int(round(cfg.dt / cfg.step_s))
    return EgoSim(traj.x[k - 1], traj.y[k - 1], traj.heading[k - 1], ego.speed), list(traj.y[:k])
