"""The pure cycle step (docs/spec.md §3–§7): carry → forecast → serialize → intent → gate → gating/repair → envelope.

`cycle_step(state, inp, arm, cfg, intent) -> (state, outcome)` is a pure function of its arguments
(the wall-clock durations it records change a decision only under ``realtime=True``, through the
intent wrapper's deadline). Replay, the evaluation suite and perception-fed runs all drive this one
step; the vehicle (the tracker executing the committed horizon), logging and summaries live outside.

>>> from intentgate.config import get_config
>>> from intentgate.intent import create_model
>>> from intentgate.scenarios import build_case
>>> from intentgate.types import EgoSim
>>> case, cfg = build_case("main-case"), get_config("v2b")
>>> intent = DeadlineIntent(create_model("heuristic"), cfg.runtime.intent_budget_ms)
>>> state, pose = CycleState(), EgoSim(0.0, 0.0, 0.0, case.ego_speed)
>>> inp = frame_input(0, 0.0, case.frames[0], pose, state)
>>> state, out = cycle_step(state, inp, "full", cfg, intent)
>>> out.risk.value, out.record.gated, out.trajectory.mode
('green', False, 'nominal')
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from ..config import ExperimentConfig
from ..planner import plan
from ..types import RATE_WINDOW_S, CommittedTrajectory, CycleInput, EgoSim, EgoState, PerceptionFrame, RiskState
from .arms import ArmSpec, get_arm
from .envelope import envelope_check
from .layer import DeadlineIntent, LayerOutput, layer_step
from .memo import StepMemo
from .records import CycleOutcome, CycleState, DecisionRecord, LogRisk


def frame_input(cycle: int, t: float, frame: PerceptionFrame, pose: EgoSim, state: CycleState) -> CycleInput:
    """The `CycleInput` of one cycle from a perception frame and the executed pose.

    A frame without a valid lane estimate keeps the last valid lane centre; agents are made
    ego-relative (their ``y`` is measured from the executed ego, not the nominal path); the ego's
    committed lateral rate is the last committed horizon's; its accel (v5) is `ego_accel` of the executed
    ego speeds in ``state``.
    """
    lane = frame.lane_center_offset if frame.lane_valid else state.lane_center
    agents = tuple(dataclasses.replace(a, y=a.y - pose.y) for a in frame.agents)
    ego = EgoState(pose.speed, pose.y - lane, state.committed_rate, ego_accel(state.ego_speeds, t, pose.speed))
    return CycleInput(cycle, t, ego, agents, lane, frame.lane_valid, pose)


def ego_accel(past: tuple[tuple[float, float], ...], t: float, speed: float) -> float | None:
    """m/s², change of the ego speed over the past `RATE_WINDOW_S`: ``(speed - v) / (t - t_v)`` with ``(t_v, v)``
    the newest of the ``past`` (t s, speed m/s) samples at least the window old; None when none is (the
    first cycles of a replay).

    >>> ego_accel(((0.0, 20.0), (0.1, 20.1)), 0.5, 20.5)
    1.0
    >>> ego_accel(((0.1, 20.0),), 0.5, 20.0) is None
    True
    """
    old = [s for s in past if t - s[0] >= RATE_WINDOW_S - 1e-9]
    if not old:
        return None
    t_v, v = old[-1]
    return (speed - v) / (t - t_v)


def _keep_speeds(past: tuple[tuple[float, float], ...], t: float, speed: float) -> tuple[tuple[float, float], ...]:
    """``past`` plus this cycle's sample, less the samples a later cycle can no longer use."""
    kept = past + ((t, speed),)
    old = [i for i, s in enumerate(kept) if t - s[0] >= RATE_WINDOW_S - 1e-9]
    return kept[old[-1]:] if old else kept


def cycle_step(state: CycleState, inp: CycleInput, arm: str | ArmSpec, cfg: ExperimentConfig,
               intent: DeadlineIntent | None = None, *,
               clock: Callable[[], float] = time.perf_counter,
               memo: StepMemo | None = None) -> tuple[CycleState, CycleOutcome]:
    """Advance the whole decision layer + planner + envelope by one cycle.

    Args:
        state: memory from the previous cycle (`CycleState()` before the first).
        inp: this cycle's input; ``inp.pose`` (the executed pose) is required.
        arm: an arm name or `ArmSpec` (see `intentgate.cycle.arms`).
        cfg: the experiment configuration (its content hash identifies the decisions).
        intent: the deadline-wrapped intent model; required by arms that run the decision layer.
        clock: seconds, for the recorded compute / envelope durations.
        memo: batch evaluation only (`intentgate.cycle.memo`): shares the pure, gate-independent parts
            between runs of one case; decisions are unchanged, recorded durations become lookups.

    Raises:
        ValueError: unknown arm, missing pose, or missing intent model for a gated arm.
    """
    spec = get_arm(arm)
    if inp.pose is None:
        raise ValueError("cycle_step needs the executed pose: CycleInput.pose is None")
    if spec.decision_layer and intent is None:
        raise ValueError(f"arm {spec.name} runs the intent model: pass intent=DeadlineIntent(model, budget_ms)")
    t_start = clock()
    layer_state, out = state.layer, None
    if spec.decision_layer:
        assert intent is not None
        layer_state, out = layer_step(state.layer, inp, intent, cfg, memo)
    gated = spec.gating and out is not None and out.decision.raised
    pose = inp.pose
    if memo is None:
        traj, rounded = _plan(pose, inp.lane_center_offset, gated, cfg)
    else:
        traj, rounded = memo.get("plan", (pose, inp.lane_center_offset, gated, cfg.planner),
                                 lambda: _plan(pose, inp.lane_center_offset, gated, cfg))
    compute_ms = (clock() - t_start) * 1e3
    t_env = clock()
    reject = spec.envelope and envelope_check(traj, _envelope_risk(spec, out), cfg.envelope)
    envelope_ms = (clock() - t_env) * 1e3
    record = DecisionRecord(LogRisk.of(out.decision if out is not None else None), gated, reject, rounded)
    new = CycleState(layer_state, inp.lane_center_offset, traj.lateral_rate, state.cycles + 1,
                     _keep_speeds(state.ego_speeds, inp.t, pose.speed))
    return new, CycleOutcome(inp.cycle, inp.t, spec.name, out, traj, record, compute_ms, envelope_ms)


def _plan(pose: EgoSim, lane: float, gated: bool, cfg: ExperimentConfig
          ) -> tuple[CommittedTrajectory, tuple[float, ...]]:
    traj = plan(pose, lane, gated, cfg.planner)
    return traj, tuple(round(v, 6) for v in traj.y)


def _envelope_risk(spec: ArmSpec, out: LayerOutput | None) -> RiskState:
    return out.decision.risk if spec.envelope_tightening and out is not None else RiskState.GREEN
