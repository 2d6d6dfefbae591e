"""Replay results, the outcome-table rows summarising them, and the table as text (the paper's Table I).

The result types (`ReplayResult`, `Anchors`, `Experiment`) live here beside their summary, so that the
harness that produces them (`intentgate.replay.harness`) imports this module and not the other way round.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from ..config import ExperimentConfig
from ..cycle import DecisionRecord, LogRisk, get_arm


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """Outcome of one replay of one (case, config, arm)."""

    case: str
    config: str
    config_hash: str
    model_id: str
    arm: str  # arm name (an `Arm` for the built-in arms)
    cycles: int
    exited: bool  # executed state left the corridor at some cycle start
    exit_cycle: int | None
    gate_cycle: int | None  # first cycle at or after t0 with Red (gated arms act on it)
    env_cycle: int | None  # first cycle at or after t0 with an envelope rejection
    decisions: tuple[DecisionRecord, ...]  # per cycle: risk, gated, envelope reject, committed y
    compute_ms: tuple[float, ...]  # per cycle wall clock, intent + gate + repair
    env_ms: tuple[float, ...]  # per cycle wall clock of the envelope check
    executed_t: tuple[float, ...]  # s, executed samples (one per planner step)
    executed_y: tuple[float, ...]  # m
    s_bar: tuple[float, ...]  # per cycle smoothed divergence (0 in arms without a gate)
    risk: tuple[LogRisk, ...]  # per cycle
    committed: tuple[tuple[float, ...], ...]  # committed lateral horizon per cycle (unrounded)
    deadline_misses: int


@dataclass(frozen=True, slots=True)
class Anchors:
    """Replay anchors (s); None where the rule finds no instant."""

    t0_s: float | None
    drift_onset_s: float | None
    corridor_exit_s: float | None


@dataclass(frozen=True, slots=True)
class ArmRow:
    """One row of the outcome table (the paper's Table I)."""

    config: str
    arm: str
    replays: int
    exits: int
    repaired: bool
    identical_decisions: bool
    gate_cycle: int | None
    latency_ms_mean: float | None
    latency_ms_std: float | None
    gate_after_onset_ms: float | None
    gate_before_exit_ms: float | None
    config_hash: str
    triggers: int | None  # Red rising edges over the replay (None: the arm runs no gate)
    triggers_per_min: float | None
    yellow_frac: float | None  # fraction of cycles Yellow
    red_frac: float | None  # fraction of cycles Red
    deadline_misses: int | None = None  # intent calls over budget, summed over replays (None: no model);
    # under --realtime each one made its cycle fall back to the geometry-only cue
    cycles: int = 0  # cycles, summed over replays
    gate_after_t0_ms: float | None = None  # ms from t0 to the start of the acting cycle (the decision; deterministic)
    compute_ms: float | None = None  # ms, median wall clock of the acting cycle over the replays (this CPU's cost)



@dataclass(frozen=True, slots=True)
class Experiment:
    """A whole replay experiment: case, anchors, table rows, and the raw results per (config, arm)."""

    scenario: str
    model_id: str
    anchors: Anchors
    rows: tuple[ArmRow, ...]
    results: dict[tuple[str, str], tuple[ReplayResult, ...]]

    def to_json(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "model": self.model_id,
                "anchors": asdict(self.anchors), "rows": [asdict(r) for r in self.rows]}

def check_replay_determinism(results: Sequence[ReplayResult]) -> bool:
    """True when every replay made the same decisions, cycle for cycle (only wall clock may vary)."""
    return all(r.decisions == results[0].decisions for r in results[1:])


def rising_edges(risk: Sequence[str]) -> int:
    """Number of Red rising edges in a per-cycle risk sequence.

    >>> rising_edges(["green", "red", "red", "yellow", "red"])
    2
    """
    return sum(1 for i, r in enumerate(risk) if r == LogRisk.RED and (i == 0 or risk[i - 1] != LogRisk.RED))


def _rnd(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def _latencies(results: Sequence[ReplayResult], cycle: int | None, t0_s: float | None, dt: float,
               use_envelope: bool) -> list[float]:
    """ms from t0 to the acting cycle plus that cycle's wall clock, one per replay."""
    if cycle is None or t0_s is None:
        return []
    return [(cycle * dt - t0_s) * 1e3 + (r.env_ms[cycle] if use_envelope else r.compute_ms[cycle])
            for r in results]


def summarize(results: Sequence[ReplayResult], anchors: Anchors, cfg: ExperimentConfig) -> ArmRow:
    """Aggregate N replays of one (config, arm) into a table row."""
    r0 = results[0]
    spec = get_arm(r0.arm)
    dt = cfg.planner.dt
    exits = sum(r.exited for r in results)
    # the arm acts on the gate when it runs one, else on the envelope, else never
    acts_by_envelope = spec.envelope and not spec.decision_layer
    cycle = r0.gate_cycle if spec.decision_layer else (r0.env_cycle if spec.envelope else None)
    lat = _latencies(results, cycle, anchors.t0_s, dt, acts_by_envelope)
    mean = statistics.fmean(lat) if lat else None
    std = statistics.pstdev(lat) if len(lat) > 1 else (0.0 if lat else None)
    after = before = None
    if mean is not None and spec.gating and anchors.t0_s is not None:
        if anchors.drift_onset_s is not None:
            after = mean - (anchors.drift_onset_s - anchors.t0_s) * 1e3
        if anchors.corridor_exit_s is not None:
            before = (anchors.corridor_exit_s - anchors.t0_s) * 1e3 - mean
    repaired = spec.gating and exits == 0 and r0.gate_cycle is not None
    has_gate = spec.decision_layer
    trig = rising_edges(r0.risk) if has_gate else None
    minutes = r0.cycles * dt / 60.0
    return ArmRow(cfg.name, r0.arm, len(results), exits, repaired, check_replay_determinism(results), cycle,
                  _rnd(mean), _rnd(std), _rnd(after), _rnd(before), cfg.content_hash(), trig,
                  round(trig / minutes, 3) if trig is not None and minutes else None,
                  round(r0.risk.count(LogRisk.YELLOW) / r0.cycles, 4) if has_gate else None,
                  round(r0.risk.count(LogRisk.RED) / r0.cycles, 4) if has_gate else None,
                  sum(r.deadline_misses for r in results) if has_gate else None, sum(r.cycles for r in results),
                  None if cycle is None or anchors.t0_s is None else _rnd((cycle * dt - anchors.t0_s) * 1e3),
                  None if cycle is None else _rnd(statistics.median(
                      r.env_ms[cycle] if acts_by_envelope else r.compute_ms[cycle] for r in results)))


def _opt(v: float | None, scale: float, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if v is None else f"{v * scale:>{width}.{digits}f}"


def _miss(r: ArmRow) -> str:
    """Intent calls over the budget / cycles (under --realtime: geometry-only fallbacks)."""
    return "-" if r.deadline_misses is None else f"{r.deadline_misses}/{r.cycles}"


def format_table(exp: Experiment) -> str:
    """The outcome table, like the paper's Table I."""
    a = exp.anchors

    def ms(v: float | None) -> str:
        return "n/a" if v is None else f"{v * 1e3:.1f} ms"

    onset = None if a.drift_onset_s is None or a.t0_s is None else a.drift_onset_s - a.t0_s
    exit_ = None if a.corridor_exit_s is None or a.t0_s is None else a.corridor_exit_s - a.t0_s
    lines = [f"scenario {exp.scenario}  model {exp.model_id}",
             f"anchors: t0 {a.t0_s} s | drift onset t0+{ms(onset)} | corridor exit t0+{ms(exit_)}",
             f"{'cfg':<5} {'arm':<14} {'exit':>6} {'repaired':>9} {'gate after t0':>13} {'compute':>9} "
             f"{'latency after t0':>20} {'vs onset':>10} {'before exit':>12} {'same':>5} {'trig/min':>8} {'Y%':>5} "
             f"{'R%':>5} {'over budget':>11}  hash"]
    for r in exp.rows:
        lat = "n/a" if r.latency_ms_mean is None else f"{r.latency_ms_mean:.1f} ± {r.latency_ms_std:.1f} ms"
        aft = "" if r.gate_after_onset_ms is None else f"{r.gate_after_onset_ms:+.1f}"
        bef = "" if r.gate_before_exit_ms is None else f"{r.gate_before_exit_ms:.1f}"
        gat = "n/a" if r.gate_after_t0_ms is None else f"{r.gate_after_t0_ms:.0f} ms"
        cmp_ = "" if r.compute_ms is None else f"{r.compute_ms:.1f} ms"
        lines.append(f"{r.config:<5} {r.arm:<14} {f'{r.exits}/{r.replays}':>6} "
                     f"{'yes' if r.repaired else 'no':>9} {gat:>13} {cmp_:>9} {lat:>20} {aft:>10} {bef:>12} "
                     f"{'yes' if r.identical_decisions else 'NO':>5} {_opt(r.triggers_per_min, 1.0, 8, 2)} "
                     f"{_opt(r.yellow_frac, 100.0, 5, 1)} {_opt(r.red_frac, 100.0, 5, 1)} {_miss(r):>11}"
                     f"  {r.config_hash}")
    return "\n".join(lines)
