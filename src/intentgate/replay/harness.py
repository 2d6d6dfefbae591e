"""Replay harness: the closed loop around the cycle step, arms × configurations × replays (SPEC §8).

`closed_loop` drives `intentgate.cycle.cycle_step` over a case's frames and executes each committed
horizon (the tracker); `run_replay` collects one replay into a `ReplayResult` (optionally writing the
per-cycle JSONL log); `run_experiment` runs every arm × config × replay and summarizes them.

>>> from intentgate.scenarios import build_case
>>> from intentgate.config import get_config
>>> from intentgate.intent import create_model
>>> r = run_replay(build_case("main-case"), get_config("v2b"), "full", create_model("heuristic"))
>>> r.exited, r.gate_cycle is not None
(False, True)
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..anchors import drift_onset
from ..config import ExperimentConfig, get_config
from ..cycle import (
    ArmSpec,
    CycleInput,
    CycleOutcome,
    CycleState,
    DeadlineIntent,
    DecisionRecord,
    EgoSim,
    arm_names,
    cycle_step,
    execute,
    frame_input,
    get_arm,
)
from ..cycle.memo import StepMemo
from ..intent.protocol import IntentModel
from ..scenarios import Case, build_case
from ..types import PerceptionFrame
from .log import JsonlLog, cycle_log_row, write_json_atomic
from .summary import (
    Anchors,
    ArmRow,
    Experiment,
    ReplayResult,
    check_replay_determinism,
    format_table,
    rising_edges,
    summarize,
)

#: The registered arms, in table order (`intentgate.cycle.arms`).
ARMS: tuple[str, ...] = arm_names()

__all__ = ["ARMS", "Anchors", "ArmRow", "Experiment", "ReplayResult", "SimCycle", "check_replay_determinism",
           "closed_loop", "compute_anchors", "cycle_compute_ms", "format_table", "rising_edges", "run_experiment",
           "run_replay", "summarize", "write_json_atomic"]


def frame_at(frames: Sequence[PerceptionFrame], t: float) -> PerceptionFrame:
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


@dataclass(frozen=True, slots=True)
class SimCycle:
    """One stepped cycle of the closed loop."""

    inp: CycleInput  # what the step consumed (inp.pose: executed pose at the cycle start)
    outcome: CycleOutcome
    pose_after: EgoSim  # executed pose at the cycle end
    executed_y: tuple[float, ...]  # m, executed lateral samples during the cycle (one per planner step)


def n_cycles(case: Case, cfg: ExperimentConfig) -> int:
    """Cycles a replay of ``case`` runs: one per ``dt`` up to the last frame."""
    return int(math.floor(case.frames[-1].t / cfg.planner.dt + 1e-9)) + 1


def closed_loop(case: Case, cfg: ExperimentConfig, arm: str | ArmSpec, intent: DeadlineIntent, *,
                clock: Callable[[], float] = time.perf_counter, memo: StepMemo | None = None) -> Iterator[SimCycle]:
    """Step the cycle over a case and execute each committed horizon (the ego starts on the trusted centre).

    ``memo`` (batch evaluation; `intentgate.cycle.memo`) shares the pure parts between runs of the case.
    """
    spec = get_arm(arm)
    pc = cfg.planner
    pose = EgoSim(0.0, 0.0, 0.0, case.ego_speed)
    state = CycleState()
    for k in range(n_cycles(case, cfg)):
        t = k * pc.dt
        fr = frame_at(case.frames, t)
        if memo is None:
            inp = frame_input(k, t, fr, pose, state)
        else:  # the frame is kept in the value so that its id cannot be reused while the memo lives
            key = (id(fr), k, pose, state.lane_center, state.committed_rate, state.ego_speeds)
            inp = memo.get("frame", key, lambda: (fr, frame_input(k, t, fr, pose, state)))[1]  # noqa: B023
        state, out = cycle_step(state, inp, spec, cfg, intent, clock=clock, memo=memo)
        pose_after, ys = execute(out.trajectory, pose, pc)
        yield SimCycle(inp, out, pose_after, tuple(ys))
        pose = pose_after


class _Collector:
    """Accumulates the per-cycle series of one replay."""

    def __init__(self, k0: int | None, half_width: float, step_s: float) -> None:
        self.k0, self.half_width, self.step_s = k0, half_width, step_s
        self.decisions: list[DecisionRecord] = []
        self.compute: list[float] = []
        self.env_ms: list[float] = []
        self.s_bar: list[float] = []
        self.committed: list[tuple[float, ...]] = []
        self.ex_t, self.ex_y = [0.0], [0.0]
        self.exit_cycle: int | None = None
        self.gate_cycle: int | None = None
        self.env_cycle: int | None = None
        self.misses = 0

    def add(self, c: SimCycle) -> None:
        out, k = c.outcome, c.outcome.cycle
        assert c.inp.pose is not None
        if self.exit_cycle is None and abs(c.inp.pose.y) > self.half_width:
            self.exit_cycle = k
        if self.k0 is not None and k >= self.k0:
            if self.gate_cycle is None and out.raised:
                self.gate_cycle = k
            if self.env_cycle is None and out.record.envelope_reject:
                self.env_cycle = k
        self.misses += int(out.deadline_miss)
        self.ex_t.extend(out.t + (i + 1) * self.step_s for i in range(len(c.executed_y)))
        self.ex_y.extend(c.executed_y)
        self.decisions.append(out.record)
        self.compute.append(out.compute_ms)
        self.env_ms.append(out.envelope_ms)
        dec = out.decision
        self.s_bar.append(dec.s_bar if dec is not None else 0.0)
        self.committed.append(out.trajectory.y)


def run_replay(case: Case, cfg: ExperimentConfig, arm: str | ArmSpec, model: IntentModel, *,
               realtime: bool = False, log_path: Path | None = None,
               clock: Callable[[], float] = time.perf_counter, memo: StepMemo | None = None) -> ReplayResult:
    """Replay one case under one config and arm; optionally write the per-cycle JSONL log.

    ``memo``: share the pure parts of the cycle with other runs of the same case (batch evaluation
    only: decisions are identical, the recorded compute times of memoised cycles are lookups).

    Raises:
        ValueError: unknown arm.
    """
    spec = get_arm(arm)
    pc = cfg.planner
    t0 = case.t0_s
    k0 = None if t0 is None else int(math.ceil(t0 / pc.dt - 1e-9))
    intent = DeadlineIntent(model, cfg.runtime.intent_budget_ms, realtime, clock)
    cfg_hash = cfg.content_hash()
    log = None
    if log_path is not None:
        log = JsonlLog(log_path, {"case": case.name, "case_hash": case.params_hash(), "config": cfg.name,
                                  "config_hash": cfg_hash, "model_id": model.model_id, "arm": spec.name,
                                  "realtime": realtime, "dt": pc.dt})
    acc = _Collector(k0, cfg.envelope.half_width, pc.step_s)
    try:
        for c in closed_loop(case, cfg, spec, intent, clock=clock, memo=memo):
            acc.add(c)
            if log is not None:
                log.write_row(cycle_log_row(c.inp, c.outcome, c.pose_after, cfg_hash, model.model_id))
    finally:
        if log is not None:
            log.close()
    return ReplayResult(case.name, cfg.name, cfg_hash, model.model_id, spec.name, len(acc.decisions),
                        acc.exit_cycle is not None, acc.exit_cycle, acc.gate_cycle, acc.env_cycle,
                        tuple(acc.decisions), tuple(acc.compute), tuple(acc.env_ms), tuple(acc.ex_t),
                        tuple(acc.ex_y), tuple(acc.s_bar), tuple(d.risk for d in acc.decisions),
                        tuple(acc.committed), acc.misses)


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
    return [float(v) for v in np.interp(tq, t, y)]


def log_name(case: str, config: str, arm: str, replay: int) -> str:
    """A cycle log's file name: one flat name of safe characters (a corpus case is named
    ``SOURCE/SCENE|AGENT|KIND|T0_MS``; a derived config ``DESIGN@MODEL``)."""
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", f"{case}_{config}_{arm}_{replay:02d}")
    return f"{safe}.jsonl"


def run_experiment(case: Case, configs: Sequence[ExperimentConfig], model: IntentModel, replays: int = 10,
                   arms: Sequence[str] = ARMS, realtime: bool = False, log_dir: Path | None = None,
                   progress: Callable[[str], None] | None = None) -> Experiment:
    """Every arm × config × replay on one case; ``progress`` is called after every replay with
    ``"CONFIG/ARM i/N"``."""
    if replays < 1:
        raise ValueError("replays must be >= 1")
    results: dict[tuple[str, str], tuple[ReplayResult, ...]] = {}
    rows: list[ArmRow] = []
    base_cfg = configs[0]
    base = run_replay(case, base_cfg, "baseline", model)
    anchors = compute_anchors(case, base, base_cfg)
    for cfg in configs:
        for arm in arms:
            runs = []
            for i in range(replays):
                lp = None if log_dir is None else log_dir / log_name(case.name, cfg.name, arm, i)
                runs.append(run_replay(case, cfg, arm, model, realtime=realtime, log_path=lp))
                if progress:
                    progress(f"{cfg.name}/{arm} {i + 1}/{replays}")
            results[(cfg.name, arm)] = tuple(runs)
            rows.append(summarize(runs, anchors, cfg))
    return Experiment(case.name, model.model_id, anchors, tuple(rows), results)


def cycle_compute_ms(model: IntentModel, config: str = "v2b", cycles: int = 80, case: str = "main-case") -> np.ndarray:
    """Wall-clock ms of intent + gate + repair per cycle, replaying a built-in case with ``model``.

    Returns a (cycles,) float array (the first ``cycles`` cycles of the Full arm).
    """
    r = run_replay(build_case(case), get_config(config), "full", model)
    return np.asarray(r.compute_ms[:cycles], dtype=np.float64)
