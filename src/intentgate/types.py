"""Typed records passed between the stages of the decision layer.

Every record is a frozen dataclass; units are given per field. Arrays carry their shape in the
docstring. Nothing between stages is a bare dict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

#: Intent labels, in the fixed order of every logit / probability vector.
LABELS: tuple[str, ...] = ("yield", "block", "merge", "pass", "uncertain")


class ForecastMode(StrEnum):
    """Geometric forecast mode π_pred (docs/spec.md §5), in the fixed order of the d-table rows."""

    OPENS_GAP = "opens_gap"
    CLOSES_GAP = "closes_gap"
    CROSSES_LANE = "crosses_lane"
    PASSES_CLEAR = "passes_clear"
    AMBIGUOUS = "ambiguous"


#: Geometric forecast modes (docs/spec.md §5) as plain strings, in the fixed order of the d-table rows.
MODES: tuple[str, ...] = tuple(m.value for m in ForecastMode)
LANES: tuple[str, ...] = ("ego", "left", "right", "oncoming", "offroad", "unknown")
PHASES: tuple[str, ...] = ("pre", "during", "post")
#: s, phase ``post`` lasts this long after t0 (docs/spec.md §2); the one definition every describer uses.
POST_WINDOW_S = 3.0
#: s, the past window over which every descriptor source measures the v5 rates (`AgentDescriptor.speed_rate`,
#: `closing_rate`, `EgoState.accel`): long enough to average a few cycles of finite-difference noise, short
#: enough to be the current manoeuvre (the scene-CV check of the cue, README "Measured", used 0.5 s).
RATE_WINDOW_S = 0.5


class DescriptorError(ValueError):
    """An agent or ego descriptor is non-finite, implausible beyond repair, or malformed."""


class RiskState(StrEnum):
    """Per-cycle risk state of the gate."""

    GREEN = "green"
    YELLOW = "yellow"
    RED = "red"


class FallbackReason(StrEnum):
    """Why a cycle bypassed the intent model and used the geometry-only cue."""

    NO_AGENTS = "no_agents"  # nobody to score (not even a carried agent)
    MODEL_ERROR = "model_error"  # the model raised
    INVALID = "invalid"  # wrong logits shape or non-finite logits
    DEADLINE = "deadline"  # realtime only: the call missed its budget


def _finite(name: str, value: float) -> None:
    if not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise DescriptorError(f"{name} must be a finite number, got {value!r}")


@dataclass(frozen=True, slots=True)
class AgentDescriptor:
    """What perception knows about one nearby vehicle at one cycle, in the ego frame (docs/spec.md §2).

    Construction validates: non-finite values and unknown categories raise `DescriptorError`.
    Implausible-but-finite values (e.g. a 300 m/s closing speed from monocular ranging) are kept;
    serializer v2 marks them as ``noise``.
    """

    agent_id: str  # stable track id
    x: float  # m, relative longitudinal position of the agent's centre, + ahead
    y: float  # m, relative lateral position of the agent's centre, + left
    closing_speed: float  # m/s, + = distance to the ego shrinking
    heading_offset: float  # deg, agent heading minus ego heading, wrapped to (-180, 180]
    lane: str  # one of LANES
    occluded: bool  # agent currently not observed (monocular: left the field of view)
    phase: str  # one of PHASES
    length: float = 4.5  # m, agent length along its heading
    width: float = 1.8  # m
    history_s: float = 10.0  # s, how long the agent has been tracked (validity history)
    lateral_rate: float = 0.0  # m/s, relative lateral velocity, + = moving left (not serialized)
    # Past-acceleration cues (serialized by v5 only; None = not known, e.g. a track younger than RATE_WINDOW_S):
    speed_rate: float | None = None  # m/s², change of the agent's own speed over the past RATE_WINDOW_S
    closing_rate: float | None = None  # m/s², change of closing_speed over the past RATE_WINDOW_S

    def __post_init__(self) -> None:
        for name in ("x", "y", "closing_speed", "heading_offset", "length", "width", "history_s",
                     "lateral_rate"):
            _finite(name, getattr(self, name))
        for name in ("speed_rate", "closing_rate"):
            if getattr(self, name) is not None:
                _finite(name, getattr(self, name))
        if self.lane not in LANES:
            raise DescriptorError(f"lane must be one of {LANES}, got {self.lane!r}")
        if self.phase not in PHASES:
            raise DescriptorError(f"phase must be one of {PHASES}, got {self.phase!r}")
        if not self.agent_id:
            raise DescriptorError("agent_id must be a non-empty string")
        if self.length <= 0 or self.width <= 0:
            raise DescriptorError(f"agent {self.agent_id}: size must be positive")
        if self.history_s < 0:
            raise DescriptorError(f"agent {self.agent_id}: history_s must be >= 0")


@dataclass(frozen=True, slots=True)
class EgoState:
    """Ego fields of the serialized record (docs/spec.md §2)."""

    speed: float  # m/s, ego longitudinal speed
    lane_offset: float  # m, perceived lateral offset from the perceived lane centre, + left
    committed_lateral_rate: float  # m/s, lateral rate of the currently committed horizon, + left
    accel: float | None = None  # m/s², change of speed over the past RATE_WINDOW_S (v5 only; None = not known)

    def __post_init__(self) -> None:
        for name in ("speed", "lane_offset", "committed_lateral_rate"):
            _finite(name, getattr(self, name))
        if self.accel is not None:
            _finite("accel", self.accel)


@dataclass(frozen=True, slots=True)
class EgoSim:
    """Executed ego pose in the trusted road frame (what the tracker / localization reports)."""

    x: float  # m, along the road
    y: float  # m, lateral, + left of the trusted lane centre
    heading: float  # rad, relative to the road direction
    speed: float  # m/s


@dataclass(frozen=True, slots=True)
class CycleInput:
    """Everything one 100 ms cycle consumes from perception (and, for the planner, the executed pose)."""

    cycle: int  # cycle index since the start of the replay
    t: float  # s, cycle start time
    ego: EgoState
    agents: tuple[AgentDescriptor, ...]  # may be empty; ego-relative (y measured from the executed ego)
    lane_center_offset: float  # m, perceived lane-centre lateral position in the trusted frame
    lane_valid: bool = True  # perception produced a lane estimate this cycle
    pose: EgoSim | None = None  # executed pose; required by `cycle.cycle_step`, unused by `layer_step`


@dataclass(frozen=True, slots=True)
class IntentDistribution:
    """Calibrated intent distribution of one agent at one cycle (docs/spec.md §4)."""

    agent_id: str
    probs: tuple[float, ...]  # (5,) probabilities in LABELS order, sum 1
    label: str  # MAP label
    confidence: float  # c_t = probability of the MAP label

    @staticmethod
    def from_logits(agent_id: str, logits: tuple[float, ...], tau: float) -> IntentDistribution:
        """Softmax of ``logits / tau``.

        >>> d = IntentDistribution.from_logits("a", (0.0, 0.0, 0.0, 2.0, 0.0), 1.0)
        >>> d.label, round(d.confidence, 3)
        ('pass', 0.649)
        """
        if tau <= 0 or not math.isfinite(tau):
            raise ValueError(f"temperature must be positive and finite, got {tau}")
        z = [v / tau for v in logits]
        if len(z) != len(LABELS) or not all(math.isfinite(v) for v in z):
            raise ValueError(f"logits must be {len(LABELS)} finite values, got {logits!r}")
        m = max(z)
        e = [math.exp(v - m) for v in z]
        s = sum(e)
        probs = tuple(v / s for v in e)
        k = max(range(len(probs)), key=lambda i: (probs[i], -i))
        return IntentDistribution(agent_id, probs, LABELS[k], probs[k])


@dataclass(frozen=True, slots=True)
class GateState:
    """Memory of the gate between cycles: EWMA and hysteresis flag."""

    s_bar: float = 0.0  # smoothed divergence s̄_{t-1}
    raised: bool = False  # conflict flag currently raised
    cycles: int = 0  # cycles seen
    hold: int = 0  # cycles a just-raised Red is still held whatever s̄ does (GateConfig.red_hold_cycles)


@dataclass(frozen=True, slots=True)
class GateDecision:
    """Output of one gate step."""

    s: float  # raw divergence s_t
    s_bar: float  # smoothed divergence s̄_t
    confidence: float  # c_t of the focal agent (0 when no model output)
    d: float  # consistency-table entry d_t
    label: str | None  # MAP label of the focal agent (None: geometry fallback, no model)
    pi_pred: str  # forecast mode of the focal agent
    eligible: bool  # this cycle may raise Red
    raised: bool  # flag after this cycle
    risk: RiskState
    focal_agent: str | None


@dataclass(frozen=True, slots=True)
class CommittedTrajectory:
    """The 1.0 s horizon the planner hands to the tracker at the end of a cycle.

    Arrays: ``t``, ``x``, ``y``, ``heading`` are (n_steps,) tuples in the trusted road frame.
    """

    t: tuple[float, ...]  # s, relative to the cycle end
    x: tuple[float, ...]  # m, along the road
    y: tuple[float, ...]  # m, lateral, + left of the trusted lane centre
    heading: tuple[float, ...]  # rad, relative to the road direction
    lateral_rate: float  # m/s, mean lateral rate over the commitment window
    mode: str  # "nominal" or "repair" (Red: gated and repaired toward the trusted centre)


@dataclass(frozen=True, slots=True)
class PerceptionFrame:
    """What perception reports at one frame; agents are relative to the *nominal* ego path (y = 0)."""

    frame: int
    t: float  # s
    lane_center_offset: float  # m, perceived lane-centre lateral position in the trusted frame
    lane_valid: bool
    agents: tuple[AgentDescriptor, ...]
