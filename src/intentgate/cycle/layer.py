"""One cycle of the decision layer: agent memory → forecast → serializer → intent → gate.

`layer_step(state, inp, ...) -> (state, LayerOutput)` is a pure function of its inputs and the
previous `LayerState` (the only wall-clock quantity, the intent call's duration, changes a decision
only under ``realtime=True``). Bad input never crashes the loop:

- a cycle whose timestamp does not increase is skipped (state unchanged, output flagged);
- a cycle later than ``late_factor * dt`` after the previous one is processed and flagged ``late``;
- an agent that vanishes is carried, occluded and in its last phase, for ``agent_hold_s``;
- no agents, a model error, non-finite logits, or (realtime) a missed deadline → the cycle falls
  back to the geometry-only cue (model-free, so no abstention veto), flagged in ``fallback``
  (a `FallbackReason`).

With several agents the gate acts on the *focal* agent: the one with the highest raw divergence s_t
(ties: the lowest agent id, i.e. the first in id order).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config import ExperimentConfig, SerializerConfig
from ..forecast import ego_forecast, forecast
from ..gate import GateInput, gate_step, score
from ..intent.protocol import IntentModel
from ..serialize import serialize
from ..types import (
    AgentDescriptor,
    CycleInput,
    FallbackReason,
    ForecastMode,
    GateDecision,
    GateState,
    IntentDistribution,
)
from .memo import StepMemo


@dataclass(frozen=True, slots=True)
class IntentCall:
    """Result of one (deadline-wrapped) intent call."""

    logits: np.ndarray | None  # (n, 5) or None when the model was bypassed
    ms: float  # wall-clock duration of the model call
    deadline_miss: bool  # ms > budget
    fallback: FallbackReason | None  # None: the logits are usable
    error: str | None = None


class DeadlineIntent:
    """Wrap an `IntentModel` with a per-cycle budget (docs/spec.md §10.4).

    In live use (``realtime=True``) a call that misses its budget is discarded and the cycle uses the
    geometry-only cue; otherwise the miss is only logged so that replays stay deterministic.
    """

    def __init__(self, model: IntentModel, budget_ms: float, realtime: bool = False,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.model = model
        self.budget_ms = budget_ms
        self.realtime = realtime
        self.clock = clock

    def __call__(self, records: list[str]) -> IntentCall:
        t = self.clock()
        try:
            z = np.asarray(self.model.logits(records), dtype=np.float64)
        except Exception as exc:  # the loop must never crash on a model failure
            return IntentCall(None, (self.clock() - t) * 1e3, False, FallbackReason.MODEL_ERROR, repr(exc)[:200])
        ms = (self.clock() - t) * 1e3
        miss = ms > self.budget_ms
        if z.shape != (len(records), 5) or not np.all(np.isfinite(z)):
            return IntentCall(None, ms, miss, FallbackReason.INVALID, f"logits shape {z.shape} or non-finite")
        if miss and self.realtime:
            return IntentCall(None, ms, True, FallbackReason.DEADLINE)
        return IntentCall(z, ms, miss, None)


@dataclass(frozen=True, slots=True)
class LayerState:
    """Decision-layer memory between cycles."""

    gate: GateState = GateState()
    last_t: float | None = None  # s, timestamp of the last processed cycle
    memory: tuple[tuple[AgentDescriptor, float], ...] = ()  # (last descriptor, last-seen time)
    last_decision: GateDecision | None = None


@dataclass(frozen=True, slots=True)
class LayerOutput:
    """What one cycle of the layer decided, and why."""

    decision: GateDecision
    agents: tuple[AgentDescriptor, ...]  # agents actually scored (including carried ones)
    records: tuple[str, ...]
    pi_pred: tuple[ForecastMode, ...]  # forecast mode per scored agent
    dists: tuple[IntentDistribution, ...]  # calibrated intent per scored agent (empty on fallback)
    intent: IntentCall | None  # None when the model was not called (no agents, skipped cycle)
    fallback: FallbackReason | None
    notes: tuple[str, ...]
    skipped: bool = False


def _carry(state: LayerState, inp: CycleInput, hold_s: float) -> tuple[tuple[AgentDescriptor, ...],
                                                                      tuple[tuple[AgentDescriptor, float], ...],
                                                                      list[str]]:
    seen = {a.agent_id for a in inp.agents}
    agents = list(inp.agents)
    memory = [(a, inp.t) for a in inp.agents]
    notes = []
    for a, last in state.memory:
        if a.agent_id in seen:
            continue
        if inp.t - last <= hold_s:
            carried = dataclasses.replace(a, occluded=True)
            agents.append(carried)
            memory.append((a, last))
            notes.append(f"carried:{a.agent_id}")
        else:
            notes.append(f"dropped:{a.agent_id}")
    agents.sort(key=lambda a: a.agent_id)
    memory.sort(key=lambda m: m[0].agent_id)
    return tuple(agents), tuple(memory), notes


def focal_index(dists: tuple[IntentDistribution, ...], modes: tuple[ForecastMode, ...],
                cfg: ExperimentConfig, ego_rate: float = 0.0) -> int:
    """Index of the focal agent: the highest raw divergence s_t (ties within 1e-12: the first)."""
    best_s = score(GateInput(dists[0].confidence, dists[0].label, modes[0], ego_rate=ego_rate), cfg.gate)[0]
    best_i = 0
    for i in range(1, len(dists)):
        s, _ = score(GateInput(dists[i].confidence, dists[i].label, modes[i], ego_rate=ego_rate), cfg.gate)
        if s > best_s + 1e-12:
            best_s, best_i = s, i
    return best_i


def _geometry_mode(modes: tuple[ForecastMode, ...], inp: CycleInput, cfg: ExperimentConfig) -> ForecastMode:
    """Forecast mode of a model-free cycle: the geometry cue only asks whether any forecast crosses the lane."""
    if not modes:
        return ego_forecast(inp.ego, cfg.forecast)
    return ForecastMode.CROSSES_LANE if ForecastMode.CROSSES_LANE in modes else modes[0]


@dataclass(frozen=True, slots=True)
class Perception:
    """The gate-independent part of one layer cycle: who is scored, with which forecast and intent."""

    agents: tuple[AgentDescriptor, ...]
    memory: tuple[tuple[AgentDescriptor, float], ...]
    notes: tuple[str, ...]
    modes: tuple[ForecastMode, ...]
    records: tuple[str, ...]
    call: IntentCall | None
    fallback: FallbackReason | None
    dists: tuple[IntentDistribution, ...]


def model_serializer(model: object, cfg: SerializerConfig) -> SerializerConfig:
    """The serializer the layer writes ``model``'s records with: the config's, except for a model that reads v5
    records (an LM adapter of serializer v5, a cheap model fitted on ``record_v5``), which gets v5 with the
    config's plausibility bounds: the past-acceleration rates are in no older record, so they cannot be
    re-encoded into one the way an LM re-encodes v1/v2 records into its compact layout."""
    wants_v5 = getattr(model, "record_layout", None) == 5 or getattr(model, "record_column", None) == "record_v5"
    return dataclasses.replace(cfg, version=5) if wants_v5 and cfg.version != 5 else cfg


def perceive(state: LayerState, inp: CycleInput, intent: DeadlineIntent, cfg: ExperimentConfig) -> Perception:
    """Carry → forecast → serialize → intent → calibrated distributions (no gate: the same for every gate)."""
    notes: list[str] = []
    if state.last_t is not None and inp.t - state.last_t > cfg.runtime.late_factor * cfg.planner.dt:
        notes.append(f"late:{(inp.t - state.last_t) * 1e3:.0f}ms")
    agents, memory, carry_notes = _carry(state, inp, cfg.runtime.agent_hold_s)
    notes += carry_notes
    modes = tuple(forecast(a, inp.ego, cfg.forecast) for a in agents)
    ser = model_serializer(intent.model, cfg.serializer)
    records = tuple(serialize(a, inp.ego, m, ser) for a, m in zip(agents, modes, strict=True))
    call: IntentCall | None = None
    fallback: FallbackReason | None = None
    dists: tuple[IntentDistribution, ...] = ()
    if not agents:
        fallback = FallbackReason.NO_AGENTS
    else:
        call = intent(list(records))
        fallback = call.fallback
        if call.deadline_miss and not intent.realtime:
            notes.append(f"would_miss_deadline:{call.ms:.1f}ms")
        if call.error:
            notes.append(f"model_error:{call.error}")
    if fallback is None and call is not None and call.logits is not None:
        tau = getattr(intent.model, "tau", cfg.tau) or cfg.tau
        dists = tuple(IntentDistribution.from_logits(a.agent_id, tuple(map(float, z)), tau)
                      for a, z in zip(agents, call.logits, strict=True))
    return Perception(agents, memory, tuple(notes), modes, records, call, fallback, dists)


def _perceive_key(state: LayerState, inp: CycleInput, intent: DeadlineIntent,
                  cfg: ExperimentConfig) -> tuple[object, ...]:
    """Everything `perceive` reads (the model by identity: one memo serves one model)."""
    return (state.last_t, state.memory, inp.t, inp.ego, inp.agents, id(intent.model), intent.budget_ms,
            cfg.forecast, cfg.serializer, cfg.runtime, cfg.planner.dt, cfg.tau)


def layer_step(state: LayerState, inp: CycleInput, intent: DeadlineIntent, cfg: ExperimentConfig,
               memo: StepMemo | None = None) -> tuple[LayerState, LayerOutput]:
    """Advance the decision layer by one cycle.

    ``memo`` (batch evaluation only; see `intentgate.cycle.memo`) shares the gate-independent part
    between runs of one case; a realtime ``intent`` never uses it.
    """
    if state.last_t is not None and not inp.t > state.last_t:
        dec = state.last_decision
        if dec is None:  # nothing decided yet: report the memory as is, never a silent Green
            dec = gate_step(state.gate, GateInput(0.0, None, ForecastMode.AMBIGUOUS), cfg.gate)[1]
        return state, LayerOutput(dec, (), (), (), (), None, None,
                                  (f"skipped:out_of_order t={inp.t} last={state.last_t}",), True)
    if memo is None or intent.realtime:
        p = perceive(state, inp, intent, cfg)
    else:
        p = memo.get("perceive", _perceive_key(state, inp, intent, cfg), lambda: perceive(state, inp, intent, cfg))
    rate = inp.ego.committed_lateral_rate
    if p.dists:
        k = focal_index(p.dists, p.modes, cfg, rate)
        ginp = GateInput(p.dists[k].confidence, p.dists[k].label, p.modes[k], p.agents[k].agent_id,
                         p.agents[k].phase == "post", rate)
    else:
        ginp = GateInput(0.0, None, _geometry_mode(p.modes, inp, cfg), None, False, rate)
    gstate, decision = gate_step(state.gate, ginp, cfg.gate)
    new = LayerState(gstate, inp.t, p.memory, decision)
    return new, LayerOutput(decision, p.agents, p.records, p.modes, p.dists, p.call, p.fallback, p.notes)
