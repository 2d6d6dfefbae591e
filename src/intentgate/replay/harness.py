"""Replay harness: arms × configurations × replays, anchors, latencies, per-cycle logs (SPEC §8).

>>> from intentgate.scenarios import build_case
>>> from intentgate.config import get_config
>>> from intentgate.intent import create_model
>>> r = run_replay(build_case("main-case"), get_config("v2b"), "full", create_model("heuristic"))
>>> r.exited, r.gate_cycle is not None
(False, True)
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from ..anchors import drift_onset
from ..config import ExperimentConfig
from ..intent import IntentModel
from ..planner import EgoSim, envelope_check, execute, plan
from ..scenarios import Case, PerceptionFrame
from ..types import CycleInput, CycleLogRow, EgoState, RiskState
from .layer import DeadlineIntent, LayerState, layer_step

ARMS: tuple[str, ...] = ("baseline", "envelope_only", "intent_only", "full")
_GATED_ARMS = ("intent_only", "full")
_ENVELOPE_ARMS = ("envelope_only", "full")
#: Risk value logged by arms that run no gate (Baseline, Envelope Only).
NO_GATE = "off"


@dataclass(frozen=True, slots=True)
class ReplayResult:
    """Outcome of one replay of one (case, config, arm)."""

    case: str
    config: str
    config_hash: str
    model_id: str
    arm: str
    cycles: int
    exited: bool  # executed state left the corridor at some cycle start
    exit_cycle: int | None
    gate_cycle: int | None  # first cycle at or after t0 with Red (gated arms act on it)
    env_cycle: int | None  # first cycle at or after t0 with an envelope rejection
    decisions: tuple[tuple[Any, ...], ...]  # per cycle: (risk, gate, reject, committed y rounded)
    compute_ms: tuple[float, ...]  # per cycle wall clock, intent + gate + repair
    env_ms: tuple[float, ...]  # per cycle wall clock of the envelope check
    executed_t: tuple[float, ...]  # s, executed samples (one per planner step)
    executed_y: tuple[float, ...]  # m
    s_bar: tuple[float, ...]
    risk: tuple[str, ...]
    committed: tuple[tuple[float, ...], ...]  # committed lateral horizon per cycle
    deadline_misses: int


def _frame_at(frames: Sequence[PerceptionFrame], t: float) -> PerceptionFrame:
    """Latest frame with frame.t <= t (the first frame before the clip starts)."""
    lo, hi = 0, len(frames) - 1
    if t < frames[0].t:
        return frames[0]
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if frames[mid].t <= t + 1e-9:
            lo = mid
        else:
            hi = mid - 1
    return frames[lo]


class JsonlLog:
    """JSON Lines writer flushed every row, so a killed run leaves a readable prefix."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = open(path, "w", encoding="utf-8")  # noqa: SIM115
        self.write({"header": header})

    def write(self, row: dict[str, Any]) -> None:
        self._fh.write(json.dumps(row, separators=(",", ":")) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


def run_replay(case: Case, cfg: ExperimentConfig, arm: str, model: IntentModel, *,
               realtime: bool = False, log_path: Path | None = None,
               clock: Callable[[], float] = time.perf_counter) -> ReplayResult:
    """Replay one case under one config and arm; optionally write the per-cycle JSONL log."""
    if arm not in ARMS:
        raise ValueError(f"unknown arm {arm!r}; known: {ARMS}")
    pc = cfg.planner
    dt = pc.dt
    t_end = case.frames[-1].t
    n_cycles = int(math.floor(t_end / dt + 1e-9)) + 1
    t0 = case.t0_s
    k0 = None if t0 is None else int(math.ceil(t0 / dt - 1e-9))
    intent = DeadlineIntent(model, cfg.runtime.intent_budget_ms, realtime, clock)
    ego = EgoSim(0.0, 0.0, 0.0, case.ego_speed)
    state = LayerState()
    prev_rate = 0.0
    y_lane = 0.0  # last valid perceived lane centre
    cfg_hash = cfg.content_hash()
    log = None
    if log_path is not None:
        log = JsonlLog(log_path, {"case": case.name, "case_hash": case.params_hash(), "config": cfg.name,
                                  "config_hash": cfg_hash, "model_id": model.model_id, "arm": arm,
                                  "realtime": realtime, "dt": dt})
    decisions, compute, env_ms, s_bar, risk, committed = [], [], [], [], [], []
    ex_t, ex_y = [0.0], [0.0]
    exit_cycle = gate_cycle = env_cycle = None
    misses = 0
    try:
        for k in range(n_cycles):
            t = k * dt
            if exit_cycle is None and abs(ego.y) > cfg.envelope.half_width:
                exit_cycle = k
            fr = _frame_at(case.frames, t)
            if fr.lane_valid:
                y_lane = fr.lane_center_offset
            shifted = tuple(dataclasses.replace(a, y=a.y - ego.y) for a in fr.agents)
            ego_fields = EgoState(ego.speed, ego.y - y_lane, prev_rate)
            inp = CycleInput(k, t, ego_fields, shifted, y_lane, fr.lane_valid)
            t_start = clock()
            out = None
            if arm in _GATED_ARMS:  # Baseline and Envelope Only run no intent module and no gate
                state, out = layer_step(state, inp, intent, cfg)
            dec = out.decision if out is not None else None
            raised = dec is not None and dec.raised
            gated = arm in _GATED_ARMS and raised
            traj = plan(ego, y_lane, gated, pc)
            c_ms = (clock() - t_start) * 1e3
            t_env = clock()
            env_risk = dec.risk if (arm == "full" and dec is not None) else RiskState.GREEN
            reject = arm in _ENVELOPE_ARMS and envelope_check(traj, env_risk, cfg.envelope)
            e_ms = (clock() - t_env) * 1e3
            if k0 is not None and k >= k0:
                if gate_cycle is None and raised:
                    gate_cycle = k
                if env_cycle is None and reject:
                    env_cycle = k
            misses += int(bool(out and out.intent and out.intent.deadline_miss))
            prev_rate = traj.lateral_rate
            ego, ys = execute(traj, ego, pc)
            steps = len(ys)
            ex_t.extend(t + (i + 1) * pc.step_s for i in range(steps))
            ex_y.extend(ys)
            cy = tuple(round(v, 6) for v in traj.y)
            risk_v = dec.risk.value if dec is not None else NO_GATE
            decisions.append((risk_v, gated, reject, cy))
            compute.append(c_ms)
            env_ms.append(e_ms)
            s_bar.append(dec.s_bar if dec is not None else 0.0)
            risk.append(risk_v)
            committed.append(traj.y)
            if log is not None:
                row = CycleLogRow(
                    cycle=k, t=round(t, 6), config_hash=cfg_hash, model_id=model.model_id, arm=arm,
                    s=dec.s if dec else None, s_bar=dec.s_bar if dec else None,
                    confidence=dec.confidence if dec else None, label=dec.label if dec else None,
                    pi_pred=dec.pi_pred if dec else None, risk=risk_v, gate=gated, envelope_reject=reject,
                    ego_y=ego.y, committed_y=cy, committed_mode="repair" if gated else traj.mode,
                    compute_ms=c_ms, intent_ms=out.intent.ms if out and out.intent else 0.0,
                    deadline_miss=bool(out and out.intent and out.intent.deadline_miss),
                    fallback=out.fallback if out else None, n_agents=len(out.agents) if out else len(shifted),
                    notes=out.notes if out else ())
                d = asdict(row)
                d["focal_agent"] = dec.focal_agent if dec else None
                d["eligible"] = dec.eligible if dec else None
                d["raised"] = raised
                d["records"] = list(out.records) if out else []
                d["probs"] = [list(x.probs) for x in out.dists] if out else []
                log.write(d)
    finally:
        if log is not None:
            log.close()
    return ReplayResult(case.name, cfg.name, cfg_hash, model.model_id, arm, n_cycles,
                        exit_cycle is not None, exit_cycle, gate_cycle, env_cycle, tuple(decisions),
                        tuple(compute), tuple(env_ms), tuple(ex_t), tuple(ex_y), tuple(s_bar),
                        tuple(risk), tuple(committed), misses)


@dataclass(frozen=True, slots=True)
class Anchors:
    """Replay anchors (s); None where the rule finds no instant."""

    t0_s: float | None
    drift_onset_s: float | None
    corridor_exit_s: float | None


def compute_anchors(case: Case, baseline: ReplayResult, cfg: ExperimentConfig) -> Anchors:
    """t0 from the frames; drift onset and corridor exit from the Baseline run (SPEC §8)."""
    t0 = case.t0_s
    # lane-normalised offset sampled at the perception frame times (linear interpolation)
    times = [fr.t for fr in case.frames]
    ys = _interp(times, baseline.executed_t, baseline.executed_y)
    onset = drift_onset(times, ys)
    exit_s = None if baseline.exit_cycle is None else baseline.exit_cycle * cfg.planner.dt
    return Anchors(t0, onset, exit_s)


def _interp(tq: Sequence[float], t: Sequence[float], y: Sequence[float]) -> list[float]:
    import numpy as np

    return [float(v) for v in np.interp(tq, t, y)]


def check_replay_determinism(results: Sequence[ReplayResult]) -> bool:
    """True when every replay made the same decisions, cycle for cycle (only wall clock may vary)."""
    return all(r.decisions == results[0].decisions for r in results[1:])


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


def summarize(results: Sequence[ReplayResult], anchors: Anchors, cfg: ExperimentConfig) -> ArmRow:
    """Aggregate N replays of one (config, arm) into a table row."""
    r0 = results[0]
    dt = cfg.planner.dt
    exits = sum(r.exited for r in results)
    same = check_replay_determinism(results)
    arm = r0.arm
    cycle = r0.env_cycle if arm == "envelope_only" else (r0.gate_cycle if arm in _GATED_ARMS else None)
    lat: list[float] = []
    if cycle is not None and anchors.t0_s is not None:
        for r in results:
            extra = r.env_ms[cycle] if arm == "envelope_only" else r.compute_ms[cycle]
            lat.append((cycle * dt - anchors.t0_s) * 1e3 + extra)
    mean = statistics.fmean(lat) if lat else None
    std = statistics.pstdev(lat) if len(lat) > 1 else (0.0 if lat else None)
    after = before = None
    if mean is not None and arm in _GATED_ARMS and anchors.t0_s is not None:
        if anchors.drift_onset_s is not None:
            after = mean - (anchors.drift_onset_s - anchors.t0_s) * 1e3
        if anchors.corridor_exit_s is not None:
            before = (anchors.corridor_exit_s - anchors.t0_s) * 1e3 - mean
    repaired = arm in _GATED_ARMS and exits == 0 and r0.gate_cycle is not None
    def rnd(v: float | None) -> float | None:
        return None if v is None else round(v, 3)

    has_gate = arm in _GATED_ARMS
    trig = rising_edges(r0.risk) if has_gate else None
    minutes = r0.cycles * dt / 60.0
    return ArmRow(cfg.name, arm, len(results), exits, repaired, same, cycle, rnd(mean), rnd(std),
                  rnd(after), rnd(before), cfg.content_hash(), trig,
                  round(trig / minutes, 3) if trig is not None and minutes else None,
                  round(r0.risk.count("yellow") / r0.cycles, 4) if has_gate else None,
                  round(r0.risk.count("red") / r0.cycles, 4) if has_gate else None)


def rising_edges(risk: Sequence[str]) -> int:
    """Number of Red rising edges in a per-cycle risk sequence.

    >>> rising_edges(["green", "red", "red", "yellow", "red"])
    2
    """
    return sum(1 for i, r in enumerate(risk) if r == "red" and (i == 0 or risk[i - 1] != "red"))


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


def run_experiment(case: Case, configs: Sequence[ExperimentConfig], model: IntentModel, replays: int = 10,
                   arms: Sequence[str] = ARMS, realtime: bool = False, log_dir: Path | None = None,
                   progress: Callable[[str], None] | None = None) -> Experiment:
    """Every arm × config × replay on one case."""
    if replays < 1:
        raise ValueError("replays must be >= 1")
    results: dict[tuple[str, str], tuple[ReplayResult, ...]] = {}
    rows = []
    base_cfg = configs[0]
    base = run_replay(case, base_cfg, "baseline", model)
    anchors = compute_anchors(case, base, base_cfg)
    for cfg in configs:
        for arm in arms:
            runs = []
            for i in range(replays):
                lp = None if log_dir is None else log_dir / f"{case.name}_{cfg.name}_{arm}_{i:02d}.jsonl"
                runs.append(run_replay(case, cfg, arm, model, realtime=realtime, log_path=lp))
            results[(cfg.name, arm)] = tuple(runs)
            rows.append(summarize(runs, anchors, cfg))
            if progress:
                progress(f"{cfg.name}/{arm}")
    return Experiment(case.name, model.model_id, anchors, tuple(rows), results)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON via a temp file + rename (never a truncated result)."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, indent=2)
        fh.write("\n")
    os.replace(tmp, path)


def _opt(v: float | None, scale: float, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if v is None else f"{v * scale:>{width}.{digits}f}"


def format_table(exp: Experiment) -> str:
    """The outcome table, like the paper's Table I."""
    a = exp.anchors

    def ms(v: float | None) -> str:
        return "n/a" if v is None else f"{v * 1e3:.1f} ms"

    onset = None if a.drift_onset_s is None or a.t0_s is None else a.drift_onset_s - a.t0_s
    exit_ = None if a.corridor_exit_s is None or a.t0_s is None else a.corridor_exit_s - a.t0_s
    lines = [f"scenario {exp.scenario}  model {exp.model_id}",
             f"anchors: t0 {a.t0_s} s | drift onset t0+{ms(onset)} | corridor exit t0+{ms(exit_)}",
             f"{'cfg':<5} {'arm':<14} {'exit':>6} {'repaired':>9} {'latency after t0':>20} "
             f"{'vs onset':>10} {'before exit':>12} {'same':>5} {'trig/min':>8} {'Y%':>5} {'R%':>5}  hash"]
    for r in exp.rows:
        lat = "n/a" if r.latency_ms_mean is None else f"{r.latency_ms_mean:.1f} ± {r.latency_ms_std:.1f} ms"
        aft = "" if r.gate_after_onset_ms is None else f"{r.gate_after_onset_ms:+.1f}"
        bef = "" if r.gate_before_exit_ms is None else f"{r.gate_before_exit_ms:.1f}"
        lines.append(f"{r.config:<5} {r.arm:<14} {f'{r.exits}/{r.replays}':>6} "
                     f"{'yes' if r.repaired else 'no':>9} {lat:>20} {aft:>10} {bef:>12} "
                     f"{'yes' if r.identical_decisions else 'NO':>5} {_opt(r.triggers_per_min, 1.0, 8, 2)} "
                     f"{_opt(r.yellow_frac, 100.0, 5, 1)} {_opt(r.red_frac, 100.0, 5, 1)}  {r.config_hash}")
    return "\n".join(lines)
