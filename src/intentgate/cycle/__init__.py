"""The decision layer's core: one pure cycle step shared by replay, evaluation and live input.

One cycle (docs/spec.md §3–§7): carry vanished agents → geometric forecast π_pred (`intentgate.forecast`) →
fixed-schema record (`intentgate.serialize`) → intent model with a deadline (`layer.DeadlineIntent`)
→ divergence gate (`intentgate.gate`) → maneuver gating / plan repair (`intentgate.planner`) →
corridor envelope (`envelope`). `cycle_step` runs it; arms are data (`arms`); records are frozen
(`records`); configs are `intentgate.config` presets with content hashes.

See ``cycle_step``'s docstring for a runnable example.
"""

from ..config import ExperimentConfig, config_names, get_config
from ..forecast import ego_forecast, forecast
from ..gate import GateInput, gate_batch, gate_step, score
from ..planner import execute, plan
from ..serialize import serialize
from ..types import (
    AgentDescriptor,
    CommittedTrajectory,
    CycleInput,
    EgoSim,
    EgoState,
    FallbackReason,
    ForecastMode,
    GateDecision,
    GateState,
    IntentDistribution,
    RiskState,
)
from .arms import Arm, ArmSpec, arm_names, get_arm, register_arm
from .envelope import envelope_bound, envelope_check
from .layer import DeadlineIntent, IntentCall, LayerOutput, LayerState, focal_index, layer_step
from .records import NO_GATE, CycleOutcome, CycleState, DecisionRecord, LogRisk
from .step import cycle_step, frame_input

__all__ = [
    "NO_GATE", "AgentDescriptor", "Arm", "ArmSpec", "CommittedTrajectory", "CycleInput", "CycleOutcome",
    "CycleState", "DeadlineIntent", "DecisionRecord", "EgoSim", "EgoState", "ExperimentConfig", "FallbackReason",
    "ForecastMode", "GateDecision", "GateInput", "GateState", "IntentCall", "IntentDistribution", "LayerOutput",
    "LayerState", "LogRisk", "RiskState", "arm_names", "config_names", "cycle_step", "ego_forecast",
    "envelope_bound", "envelope_check", "execute", "focal_index", "forecast", "frame_input", "gate_batch",
    "gate_step", "get_arm", "get_config", "layer_step", "plan", "register_arm", "score", "serialize",
]
