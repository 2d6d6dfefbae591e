"""Boundary values of every threshold: exactly at the threshold, and one float step either side.

Each rule's comparison (``>=`` vs ``>``) is a design decision of the SPEC; these tests pin it, so a
one-character change (or a scaled tolerance) fails here.
"""

import dataclasses
import math

import pytest

from intentgate.anchors import drift_onset
from intentgate.config import EnvelopeConfig, ForecastConfig, get_config
from intentgate.cycle import CycleInput, CycleState, DeadlineIntent, envelope_check, layer_step
from intentgate.data.config import LabelConfig
from intentgate.data.labels import FutureKinematics, label_future
from intentgate.forecast import ego_forecast, forecast
from intentgate.gate import GateInput, gate_batch, gate_step
from intentgate.intent import create_model
from intentgate.types import LABELS, MODES, AgentDescriptor, CommittedTrajectory, EgoState, GateState, RiskState

up, down = (lambda v: math.nextafter(v, math.inf)), (lambda v: math.nextafter(v, -math.inf))


def _exact_gate(base_name: str, values: dict[str, float]):
    """A gate whose s̄_t equals a chosen d entry exactly: α = 0, score = λ·d with λ = 1, passes_clear row."""
    base = get_config(base_name).gate
    row = [0.0] * len(LABELS)
    for label, v in values.items():
        row[LABELS.index(label)] = v
    table = tuple(tuple(row) if m == "passes_clear" else (0.0,) * len(LABELS) for m in MODES)
    return dataclasses.replace(base, alpha=0.0, lam=1.0, score="d_only", d_table=table)


def _run(cfg, labels):
    st, out = GateState(), []
    for lab in labels:
        st, d = gate_step(st, GateInput(0.9, lab, "passes_clear"), cfg)
        out.append(d)
    return out


def _batch_risk(cfg, labels):
    import numpy as np

    li = np.array([LABELS.index(x) for x in labels])
    return gate_batch(np.full(len(li), 0.9), li, np.full(len(li), MODES.index("passes_clear")), cfg).risk.tolist()


CODES = {RiskState.GREEN: 0, RiskState.YELLOW: 1, RiskState.RED: 2}


@pytest.mark.parametrize("name", ["v1", "v2a", "v2b"])
def test_raise_threshold_is_inclusive(name):
    on = get_config(name).gate.theta_on
    cfg = _exact_gate(name, {"yield": on, "block": down(on)})
    assert cfg.theta_off < down(on)
    at, below = _run(cfg, ["yield"])[0], _run(cfg, ["block"])[0]
    assert at.s_bar == on and at.risk is RiskState.RED
    assert below.s_bar == down(on) and below.risk is RiskState.YELLOW
    assert _batch_risk(cfg, ["yield"]) == [2] and _batch_risk(cfg, ["block"]) == [1]


@pytest.mark.parametrize("name", ["v1", "v2a", "v2b"])
def test_yellow_band_starts_at_theta_off(name):
    off = get_config(name).gate.theta_off
    cfg = _exact_gate(name, {"yield": off, "block": down(off)})
    assert _run(cfg, ["yield"])[0].risk is RiskState.YELLOW
    assert _run(cfg, ["block"])[0].risk is RiskState.GREEN
    assert _batch_risk(cfg, ["yield", "block"]) == [1, 0]


def test_hysteresis_holds_at_theta_off_and_releases_just_below():
    """v2b: once raised, s̄ == θ_off keeps Red; one float step below releases it (v2a releases below θ_on)."""
    on = get_config("v2b").gate.theta_on
    off = get_config("v2b").gate.theta_off
    seq_hold = ["merge", "yield"]  # raise at θ_on, then sit exactly on θ_off
    seq_release = ["merge", "block"]  # raise, then one step below θ_off
    for name, hold in (("v2b", RiskState.RED), ("v2a", RiskState.YELLOW)):
        cfg = _exact_gate(name, {"merge": on, "yield": off, "block": down(off)})
        held = _run(cfg, seq_hold)
        assert held[0].risk is RiskState.RED and held[1].s_bar == off and held[1].risk is hold
        released = _run(cfg, seq_release)
        assert released[1].risk is RiskState.GREEN and not released[1].raised
        assert _batch_risk(cfg, seq_hold) == [2, CODES[hold]] and _batch_risk(cfg, seq_release) == [2, 0]


def test_vetoed_cycle_above_theta_on_is_yellow_exactly_at_the_threshold():
    on = get_config("v2b").gate.theta_on
    cfg = _exact_gate("v2b", {"uncertain": on})
    d = _run(cfg, ["uncertain"])[0]
    assert not d.eligible and d.s_bar == on and d.risk is RiskState.YELLOW
    pure = dataclasses.replace(cfg, eligibility="pure")
    assert _run(pure, ["uncertain"])[0].risk is RiskState.RED


@pytest.mark.parametrize("risk,shrink", [(RiskState.GREEN, 0.0), (RiskState.YELLOW, 0.2), (RiskState.RED, 0.4)])
def test_envelope_rejects_only_strictly_outside(risk, shrink):
    cfg = EnvelopeConfig()
    bound = cfg.half_width - shrink if shrink else cfg.half_width

    def traj(y):
        return CommittedTrajectory((0.1,), (2.5,), (y,), (0.0,), 0.0, "nominal")

    assert not envelope_check(traj(bound), risk, cfg) and not envelope_check(traj(-bound), risk, cfg)
    assert envelope_check(traj(up(bound)), risk, cfg) and envelope_check(traj(-up(bound)), risk, cfg)


def _agent(**kw):
    base = dict(agent_id="1", x=20.0, y=0.0, closing_speed=0.0, heading_offset=0.0, lane="ego",
                occluded=False, phase="pre", history_s=5.0)
    base.update(kw)
    return AgentDescriptor(**base)


def test_forecast_thresholds():
    cfg = ForecastConfig()
    ego = EgoState(20.0, 0.0, 0.0)
    # history: strictly shorter than min_history_s is ambiguous
    assert forecast(_agent(history_s=cfg.min_history_s), ego, cfg) == "closes_gap"
    assert forecast(_agent(history_s=down(cfg.min_history_s)), ego, cfg) == "ambiguous"
    # committed ego lateral rate: strictly above the threshold crosses
    r = cfg.lateral_rate_threshold
    assert ego_forecast(EgoState(20.0, 0.0, r), cfg) == "ambiguous"
    assert ego_forecast(EgoState(20.0, 0.0, up(r)), cfg) == "crosses_lane"
    assert forecast(_agent(), EgoState(20.0, 0.0, -up(r)), cfg) == "crosses_lane"
    # closing: at -closing_threshold the gap is still closing (inclusive)
    c = cfg.closing_threshold
    assert forecast(_agent(closing_speed=-c), ego, cfg) == "closes_gap"
    assert forecast(_agent(closing_speed=down(-c)), ego, cfg) == "opens_gap"
    # agent lateral rate toward the ego lane: strictly above the threshold (agent close enough to reach)
    a = cfg.agent_lateral_threshold
    near = dict(lane="right", y=-2.8, width=1.8)
    assert forecast(_agent(**near, lateral_rate=a), ego, cfg) == "passes_clear"
    assert forecast(_agent(**near, lateral_rate=up(a)), ego, cfg) == "crosses_lane"


def test_forecast_reach_condition_is_inclusive():
    cfg = ForecastConfig()
    rate = 0.5
    gap = rate * cfg.horizon_s  # m the agent covers within the horizon
    y = -(gap + 1.8 / 2 + cfg.lane_half_width)  # right of the ego lane, exactly `gap` from its boundary
    assert abs(y) - 1.8 / 2 - cfg.lane_half_width == gap
    ego = EgoState(20.0, 0.0, 0.0)
    assert forecast(_agent(lane="right", y=y, width=1.8, lateral_rate=rate), ego, cfg) == "crosses_lane"
    assert forecast(_agent(lane="right", y=down(down(y)), width=1.8, lateral_rate=rate), ego, cfg) == "passes_clear"


def _fk(speed, rng, lane="left", x=(20.0, 20.0, 20.0)):
    return FutureKinematics.build(x=list(x), road_lat=[3.5] * 3, lane=[lane] * 3, rng=list(rng), speed=list(speed),
                                  dt=1.0)


def test_yield_gap_tolerance_and_deceleration_boundaries():
    cfg = LabelConfig()
    tol, dv = cfg.gap_tolerance, cfg.yield_decel
    assert label_future(_fk([20.0, 19.0, 20.0 - dv], [20.0, 20.0, 20.0 - tol]), cfg) == "yield"
    assert label_future(_fk([20.0, 19.0, 20.0 - dv], [20.0, 20.0, down(20.0 - tol)]), cfg) == "uncertain"
    assert label_future(_fk([20.0, 19.0, 20.0 - dv], [20.0, 20.0, 20.0 - 2 * tol]), cfg) == "uncertain"
    assert label_future(_fk([20.0, 19.0, up(20.0 - dv)], [20.0, 20.0, 20.0]), cfg) == "uncertain"


def test_block_speed_and_gap_boundaries():
    cfg = LabelConfig()
    tol, bdv = cfg.gap_tolerance, cfg.block_dv
    ego = dict(lane="ego", x=(20.0, 19.0, 18.0))
    assert label_future(_fk([20.0, 20.0, 20.0], [20.0, 20.0, 20.0 + tol], **ego), cfg) == "block"
    assert label_future(_fk([20.0, 20.0, 20.0], [20.0, 20.0, up(20.0 + tol)], **ego), cfg) == "uncertain"
    assert label_future(_fk([0.0, down(bdv), 0.0], [20.0] * 3, **ego), cfg) == "block"  # a stopped car
    assert label_future(_fk([0.0, bdv, 0.0], [20.0] * 3, **ego), cfg) == "uncertain"


def test_drift_onset_threshold_is_strict():
    ys = [0.0, 1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6]
    assert drift_onset(list(range(8)), ys, frames=5) == 2  # 1.0 itself is not above the 1.0 m threshold
    assert drift_onset(list(range(8)), [0.0, up(1.0), *ys[2:]], frames=5) == 1


def test_agent_hold_and_late_boundaries():
    cfg = get_config("v2b")
    hold = cfg.runtime.agent_hold_s
    intent = DeadlineIntent(create_model("heuristic"), 60.0)
    a = _agent(lane="left", y=3.5)

    def step(state, t, agents):
        return layer_step(state, CycleInput(0, t, EgoState(20.0, 0.0, 0.0), tuple(agents), 0.0), intent, cfg)

    st, _ = step(CycleState().layer, 1.0, [a])
    _, out = step(st, 1.0 + hold, [])
    assert "carried:1" in out.notes  # exactly agent_hold_s later: still carried
    _, out = step(st, up(1.0 + hold), [])
    assert "dropped:1" in out.notes
    late = cfg.runtime.late_factor * cfg.planner.dt
    _, out = step(st, 1.0 + late, [a])
    assert not any(n.startswith("late:") for n in out.notes)
    _, out = step(st, 1.0 + late + 1e-6, [a])
    assert any(n.startswith("late:") for n in out.notes)


def test_batch_from_a_raised_state_releases_once_and_stays_released():
    """raised0 = True: a first cycle just below θ_off releases; the next one at θ_off is only Yellow."""
    import numpy as np

    off = get_config("v2b").gate.theta_off
    cfg = _exact_gate("v2b", {"block": down(off), "yield": off})
    seq = ["block", "yield", "yield"]
    st, loop = GateState(s_bar=0.9, raised=True), []
    for lab in seq:
        st, d = gate_step(st, GateInput(0.9, lab, "passes_clear"), cfg)
        loop.append(CODES[d.risk])
    li = np.array([LABELS.index(x) for x in seq])
    b = gate_batch(np.full(3, 0.9), li, np.full(3, MODES.index("passes_clear")), cfg, s_bar0=0.9, raised0=True)
    assert loop == b.risk.tolist() == [0, 1, 1]
    held = gate_batch(np.full(1, 0.9), li[1:2], np.full(1, MODES.index("passes_clear")), cfg, s_bar0=0.9, raised0=True)
    assert held.risk.tolist() == [2]  # at θ_off a raised flag holds
