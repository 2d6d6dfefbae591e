"""Typed records of the cycle step: its memory (`CycleState`) and what one cycle decided (`CycleOutcome`)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from ..types import CommittedTrajectory, GateDecision, RiskState
from .layer import LayerOutput, LayerState


class LogRisk(StrEnum):
    """Risk as logged per cycle: the gate's `RiskState`, or ``off`` in an arm that runs no gate."""

    GREEN = "green"
    YELLOW = "yellow"
    RED = "red"
    OFF = "off"

    @staticmethod
    def of(decision: GateDecision | None) -> LogRisk:
        """``off`` without a gate decision, else the decision's risk state.

        >>> LogRisk.of(None).value
        'off'
        """
        return LogRisk.OFF if decision is None else LogRisk(decision.risk.value)


#: Risk value logged by arms that run no gate (Baseline, Envelope Only).
NO_GATE = LogRisk.OFF


@dataclass(frozen=True, slots=True)
class CycleState:
    """Memory of the cycle step between cycles."""

    layer: LayerState = LayerState()  # decision-layer memory (gate EWMA / flag, carried agents)
    lane_center: float = 0.0  # m, last valid perceived lane-centre position in the trusted frame
    committed_rate: float = 0.0  # m/s, lateral rate of the last committed horizon, + left
    cycles: int = 0  # cycles stepped
    # (t s, speed m/s) of the executed ego at the starts of the cycles of the past `types.RATE_WINDOW_S`, oldest
    # first: what `step.frame_input` measures the ego's v5 accel over
    ego_speeds: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True, slots=True)
class DecisionRecord:
    """The decision part of one cycle: identical across replays of a deterministic case (only wall clock varies)."""

    risk: LogRisk
    gated: bool  # Red acted on this cycle (perceived-offset corrections removed, plan repaired)
    envelope_reject: bool  # the committed horizon left the (tightened) corridor
    committed_y: tuple[float, ...]  # m, committed lateral horizon rounded to 1e-6 m, (n_steps,)


@dataclass(frozen=True, slots=True)
class CycleOutcome:
    """Everything one cycle produced, and why."""

    cycle: int
    t: float  # s, cycle start time
    arm: str  # arm name (an `Arm` for the built-in arms)
    layer: LayerOutput | None  # None in arms that run no decision layer (Baseline, Envelope Only)
    trajectory: CommittedTrajectory  # the horizon committed to the tracker
    record: DecisionRecord
    compute_ms: float  # wall clock, intent + gate + repair
    envelope_ms: float  # wall clock of the envelope check

    @property
    def decision(self) -> GateDecision | None:
        """The gate's decision (None without a decision layer)."""
        return None if self.layer is None else self.layer.decision

    @property
    def risk(self) -> LogRisk:
        return self.record.risk

    @property
    def raised(self) -> bool:
        """The gate's conflict flag is raised (Red) this cycle."""
        return self.layer is not None and self.layer.decision.raised

    @property
    def gate_risk(self) -> RiskState:
        """Risk the envelope would be tightened by (Green without a gate)."""
        return RiskState.GREEN if self.layer is None else self.layer.decision.risk

    @property
    def deadline_miss(self) -> bool:
        """The intent call exceeded its budget (logged; a decision changes only under realtime)."""
        return bool(self.layer is not None and self.layer.intent is not None and self.layer.intent.deadline_miss)

    @property
    def intent_ms(self) -> float:
        return self.layer.intent.ms if self.layer is not None and self.layer.intent is not None else 0.0
