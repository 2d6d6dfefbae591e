"""Closed-loop fault-injection replays of one case: every arm × configuration, plus the ablation.

Each run goes through the replay's own cycle step (`replay_case`); this module only picks the runs and
turns their per-cycle decisions into the per-case metrics of docs/spec.md §8/§10.2. Timings use cycle offsets
only (decision-level, deterministic), so every engine gives identical numbers; the measured wall clock
of each run is kept separately (``compute_ms_median``) and never enters a rate or a verdict.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..config import ExperimentConfig, get_config
from ..intent import IntentModel
from .cases import ReplayCase
from .metrics import red_clear_ms, rising_edges

#: Arms replayed on the uninjected control (false triggers need a gate; Intent Only drives as Full). The
#: ablation variants' false triggers are measured on the nominal set, not on the controls.
CONTROL_ARMS: tuple[str, ...] = ("full",)
#: Config label of the gate-independent arms (Baseline, Envelope Only run no gate: one run serves all).
GATE_FREE = "any"
#: Arms whose trajectory is driven by the gate.
GATED_ARMS: tuple[str, ...] = ("intent_only", "full")


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One run of a case: which arm under which (possibly ablated) configuration."""

    config: str  # preset name, e.g. "v2b"
    arm: str
    variant: str  # score variant (SCORE_VARIANTS)
    eligibility: str  # "deployed" or "pure"
    cfg: ExperimentConfig

    @property
    def label(self) -> str:
        return f"{self.config}/{self.arm}/{self.variant}/{self.eligibility}"


@dataclass(frozen=True, slots=True)
class RunMetrics:
    """Per-run metrics (cycle indices are relative to the window start; times in ms after t0)."""

    config: str
    arm: str
    variant: str
    eligibility: str
    config_hash: str
    injected: bool
    exited: bool  # executed state left the corridor
    exit_cycle: int | None
    gate_cycle: int | None  # first Red at or after t0 (gated arms)
    env_cycle: int | None  # first envelope rejection at or after t0
    red_ms: float  # ms of Red at or after t0
    red_clear_ms: float | None  # ms from the disturbance end until Red clears (None: no Red, or never cleared)
    red_never_cleared: bool  # Red raised after t0 and still raised at the window end
    triggers: int  # Red rising edges over the whole window
    any_red: bool
    yellow_frac: float
    red_frac: float
    compute_ms_median: float  # wall clock per cycle (informative only)


@dataclass(frozen=True, slots=True)
class CaseResult:
    """Everything measured on one fault-injection case."""

    key: str
    source: str
    scene_id: str
    agent_id: str
    kind: str
    side: int
    ego_speed: float  # m/s
    t0_s: float  # s since the window start
    disturb_end_s: float  # s since the window start
    cycles: int
    drift_onset_s: float | None  # from the injected Baseline
    corridor_exit_s: float | None  # from the injected Baseline
    eval_hash: str  # content hash of the InjectionConfig the case was built under
    model_id: str
    runs: tuple[RunMetrics, ...]
    trace: dict[str, Any] | None = None  # `operating.CaseTrace.to_json` (the gate-independent inputs), or None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any]) -> CaseResult:
        runs = tuple(RunMetrics(**r) for r in d["runs"])
        return CaseResult(**{**d, "runs": runs})

    def case_trace(self) -> Any:
        """The `operating.CaseTrace` of this case (ValueError when the result carries none)."""
        from .operating import CaseTrace

        if self.trace is None:
            raise ValueError(f"case {self.key} carries no trace")
        return CaseTrace.from_json(self.trace)

    def run(self, config: str, arm: str, injected: bool, variant: str = "full",
            eligibility: str = "deployed") -> RunMetrics | None:
        for r in self.runs:
            if (r.config, r.arm, r.injected, r.variant, r.eligibility) == (config, arm, injected, variant,
                                                                            eligibility):
                return r
        return None


def red_at_t0(case: CaseResult, run: RunMetrics, dt: float = 0.1) -> bool:
    """The run's first Red at or after t0 is at t0 itself: Red was already up when the disturbance began
    (a pre-existing trigger, not a detection of the disturbance)."""
    return run.gate_cycle is not None and run.gate_cycle == int(round(case.t0_s / dt))


def run_specs(configs: Sequence[str], ablation_config: str, variants: Sequence[str],
              eligibilities: Sequence[str], fused: dict[str, float] | None) -> list[RunSpec]:
    """Every arm × config, then the ablation variants (Full arm) of ``ablation_config``."""
    from ..replay.harness import ARMS

    specs: list[RunSpec] = []
    for arm in ARMS:
        if arm in GATED_ARMS:
            specs.extend(RunSpec(name, arm, "full", "deployed", get_config(name)) for name in configs)
        else:  # gate-independent by construction: one run, whatever the configuration
            specs.append(RunSpec(GATE_FREE, arm, "full", "deployed", get_config(configs[0])))
    base = get_config(ablation_config)
    for v in variants:
        for e in eligibilities:
            if v == "full" and e == "deployed":
                continue  # that is the configuration itself
            ch: dict[str, Any] = {"score": v, "eligibility": e}
            if v == "fused" and fused:
                ch.update(fused)
            specs.append(RunSpec(ablation_config, "full", v, e, base.with_gate(**ch)))
    return specs


def _metrics(spec: RunSpec, res: Any, case: ReplayCase, injected: bool, dt: float) -> RunMetrics:
    k0 = int(np.ceil((case.t0_s or 0.0) / dt - 1e-9))
    risk = list(res.risk)
    n = len(risk)
    red_after = sum(1 for r in risk[k0:] if r == "red")
    clear, never = red_clear_ms(risk, k0, case.disturb_end_s if case.disturb_end_s is not None
                                else (case.t0_s or 0.0), dt)
    gated = spec.arm in GATED_ARMS
    return RunMetrics(spec.config, spec.arm, spec.variant, spec.eligibility, spec.cfg.content_hash(), injected,
                      bool(res.exited), res.exit_cycle, res.gate_cycle if gated else None, res.env_cycle,
                      round(red_after * dt * 1e3, 3), clear, never, rising_edges(risk) if gated else 0,
                      "red" in risk, round(risk.count("yellow") / max(n, 1), 6),
                      round(risk.count("red") / max(n, 1), 6),
                      round(statistics.median(res.compute_ms), 3) if res.compute_ms else 0.0)


def trace_case(case: ReplayCase, cfg: ExperimentConfig, model: IntentModel, memo: Any = None) -> tuple[Any, int | None]:
    """(`operating.Trace`, Baseline exit cycle) of ``case`` along the Baseline's path: the Intent Only arm under
    ``cfg`` with a gate that never raises (`operating.never_raise`)."""
    import dataclasses

    from ..cycle import DeadlineIntent
    from ..replay.harness import closed_loop
    from .operating import never_raise, trace_from_outputs

    tcfg = dataclasses.replace(cfg, gate=never_raise(cfg.gate))
    intent = DeadlineIntent(model, tcfg.runtime.intent_budget_ms, False)
    outs, rates, exit_cycle = [], [], None
    for c in closed_loop(case, tcfg, "intent_only", intent, memo=memo):
        assert c.inp.pose is not None and c.outcome.layer is not None
        if exit_cycle is None and abs(c.inp.pose.y) > tcfg.envelope.half_width:
            exit_cycle = c.outcome.cycle
        outs.append(c.outcome.layer)
        rates.append(c.inp.ego.committed_lateral_rate)
    return trace_from_outputs(outs, rates), exit_cycle


def evaluate_case(case: ReplayCase, control: ReplayCase, specs: Sequence[RunSpec], model: IntentModel,
                  eval_hash: str, trace_cfg: ExperimentConfig | None = None) -> CaseResult:
    """Run every spec on the injected case and on its uninjected control; with ``trace_cfg``, trace both along
    the Baseline's path (`trace_case`) for the operating-point sweep."""
    from ..cycle.memo import StepMemo
    from ..replay.harness import compute_anchors
    from .replay import replay_case

    memo = StepMemo()  # one per case: its runs share every cycle until their paths diverge
    runs: list[RunMetrics] = []
    onset = exit_s = None
    dt = specs[0].cfg.planner.dt
    for injected, c in ((True, case), (False, control)):
        for spec in specs:
            if not injected and (spec.arm not in CONTROL_ARMS or spec.variant != "full" or
                                 spec.eligibility != "deployed"):
                continue  # the control measures the configurations' false triggers (the nominal set the ablation's)
            res = replay_case(c, spec.cfg, spec.arm, model, memo)
            if injected and spec.arm == "baseline" and onset is None and exit_s is None:
                a = compute_anchors(c, res, spec.cfg)
                onset, exit_s = a.drift_onset_s, a.corridor_exit_s
            runs.append(_metrics(spec, res, c, injected, dt))
    trace = None
    if trace_cfg is not None:
        from .operating import CaseTrace

        inj, exit_cycle = trace_case(case, trace_cfg, model, memo)
        ctl, _ = trace_case(control, trace_cfg, model, memo)
        k0 = int(np.ceil((case.t0_s or 0.0) / dt - 1e-9))
        trace = CaseTrace(case.name, case.source, case.scene_id, k0, exit_cycle, inj, ctl).to_json()
    return CaseResult(case.name, case.source, case.scene_id, case.interaction_agent or "", case.interaction_kind,
                      case.side, round(case.ego_speed, 4), float(case.t0_s or 0.0), float(case.disturb_end_s or 0.0),
                      len(case.frames), onset, exit_s, eval_hash, model.model_id, tuple(runs), trace)
