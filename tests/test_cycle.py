"""The pure cycle step: arms as data, typed outcomes, the focal agent, and its equivalence with replay."""

import json

import numpy as np
import pytest

from intentgate.config import get_config
from intentgate.cycle import (
    Arm,
    ArmSpec,
    CycleInput,
    CycleState,
    DeadlineIntent,
    EgoSim,
    EgoState,
    FallbackReason,
    ForecastMode,
    LogRisk,
    arm_names,
    cycle_step,
    frame_input,
    get_arm,
    layer_step,
)
from intentgate.intent import create_model
from intentgate.replay import closed_loop, run_replay
from intentgate.scenarios import build_case
from intentgate.types import LABELS, AgentDescriptor, PerceptionFrame

HEUR = create_model("heuristic")
CFG = get_config("v2b")


class Fixed:
    """A model returning fixed logits rows, one per record in order."""

    model_id, tau = "fixed", 1.0

    def __init__(self, rows):
        self.rows = np.asarray(rows, dtype=np.float64)

    def logits(self, records):
        return self.rows[: len(records)]


def _agent(aid, **kw):
    base = dict(agent_id=aid, x=20.0, y=3.4, closing_speed=5.0, heading_offset=0.0, lane="left",
                occluded=False, phase="pre")
    base.update(kw)
    return AgentDescriptor(**base)


def _onehot(label, z=6.0):
    row = [0.0] * len(LABELS)
    row[LABELS.index(label)] = z
    return row


def test_every_enum_member_has_a_registered_arm_and_specs_are_consistent():
    assert tuple(arm_names()) == tuple(Arm)
    assert [get_arm(a).name for a in Arm] == list(Arm)
    with pytest.raises(ValueError, match="known"):
        get_arm("yolo")
    with pytest.raises(ValueError, match="decision layer"):
        ArmSpec("broken", decision_layer=False, gating=True, envelope=False, envelope_tightening=False)
    with pytest.raises(ValueError, match="needs the envelope"):
        ArmSpec("broken", decision_layer=True, gating=False, envelope=False, envelope_tightening=True)


def test_enums_serialize_as_the_same_strings():
    blob = json.dumps([Arm.FULL, LogRisk.OFF, FallbackReason.NO_AGENTS, ForecastMode.CROSSES_LANE])
    assert blob == '["full", "off", "no_agents", "crosses_lane"]'


def test_step_refuses_missing_pose_and_missing_model():
    inp = CycleInput(0, 0.0, EgoState(20.0, 0.0, 0.0), (), 0.0)
    with pytest.raises(ValueError, match="pose"):
        cycle_step(CycleState(), inp, "baseline", CFG)
    posed = CycleInput(0, 0.0, EgoState(20.0, 0.0, 0.0), (), 0.0, True, EgoSim(0.0, 0.0, 0.0, 20.0))
    with pytest.raises(ValueError, match="intent"):
        cycle_step(CycleState(), posed, "full", CFG)
    _, out = cycle_step(CycleState(), posed, "baseline", CFG)  # no model needed without a decision layer
    assert out.layer is None and out.risk is LogRisk.OFF and out.decision is None and not out.raised


def test_frame_input_holds_the_lane_and_makes_agents_ego_relative():
    state = CycleState(lane_center=0.3, committed_rate=0.2)
    pose = EgoSim(5.0, 0.5, 0.0, 20.0)
    fr = PerceptionFrame(0, 0.0, 9.9, False, (_agent("1", y=3.5),))
    inp = frame_input(3, 0.3, fr, pose, state)
    assert inp.lane_center_offset == 0.3 and not inp.lane_valid  # invalid lane: the last valid one holds
    assert inp.agents[0].y == pytest.approx(3.0) and inp.ego == EgoState(20.0, 0.2, 0.2)
    fr_ok = PerceptionFrame(0, 0.0, 0.1, True, ())
    assert frame_input(3, 0.3, fr_ok, pose, state).lane_center_offset == 0.1


def test_focal_agent_is_the_most_divergent():
    """Two agents forecast passes_clear; the one whose intent disagrees most is the one the gate acts on."""
    pose = EgoSim(0.0, 0.0, 0.0, 20.0)
    agents = (_agent("1"), _agent("2", x=30.0))
    inp = CycleInput(0, 0.0, EgoState(20.0, 0.0, 0.0), agents, 0.0, True, pose)
    for rows, focal in (([_onehot("pass"), _onehot("merge")], "2"), ([_onehot("merge"), _onehot("pass")], "1")):
        intent = DeadlineIntent(Fixed(rows), 60.0)
        _, out = cycle_step(CycleState(), inp, "full", CFG, intent)
        assert out.layer is not None and out.layer.pi_pred == (ForecastMode.PASSES_CLEAR,) * 2
        dec = out.decision
        assert dec.focal_agent == focal and dec.label == "merge"
        assert dec.d == CFG.gate.d("passes_clear", "merge")
        assert dec.s == pytest.approx(1.0 - dec.confidence + CFG.gate.lam * dec.d)
    # a tie keeps the first agent in id order
    intent = DeadlineIntent(Fixed([_onehot("merge"), _onehot("merge")]), 60.0)
    assert layer_step(CycleState().layer, inp, intent, CFG)[1].decision.focal_agent == "1"


def test_a_model_that_reads_v5_records_gets_them_from_the_layer():
    """The rates are in no older record, so the layer itself writes v5 for a v5 reader (the config's bounds);
    every other model keeps the config's serializer."""
    from intentgate.serialize import parse_record

    seen = []

    class V5Reader(Fixed):
        record_layout = 5

        def logits(self, records):
            seen.extend(records)
            return super().logits(records)

    agents = (_agent("1", speed_rate=-2.5, closing_rate=None),)
    inp = CycleInput(0, 0.0, EgoState(20.0, 0.0, 0.0, accel=0.4), agents, 0.0, True, EgoSim(0.0, 0.0, 0.0, 20.0))
    _, out = layer_step(CycleState().layer, inp, DeadlineIntent(V5Reader([_onehot("pass")]), 60.0), CFG)
    r = parse_record(seen[0])
    assert out.records == tuple(seen) and r.layout == 5 and r.speed_rate == -2.5 and r.closing_rate is None
    assert r.ego_accel == pytest.approx(0.4)
    _, plain = layer_step(CycleState().layer, inp, DeadlineIntent(Fixed([_onehot("pass")]), 60.0), CFG)
    assert parse_record(plain.records[0]).layout == (1 if CFG.serializer.version < 3 else CFG.serializer.version)


def test_closed_loop_is_the_replay():
    case = build_case("main-case")
    r = run_replay(case, CFG, "full", HEUR)
    steps = list(closed_loop(case, CFG, "full", DeadlineIntent(HEUR, CFG.runtime.intent_budget_ms)))
    assert tuple(c.outcome.record for c in steps) == r.decisions
    assert [c.outcome.raised for c in steps].index(True) == r.gate_cycle
    assert all(c.outcome.record.gated == (c.outcome.trajectory.mode == "repair") for c in steps)


def test_an_unregistered_arm_spec_runs_as_data():
    """A monitoring arm: the gate runs and tightens the envelope but never gates the planner."""
    case = build_case("main-case")
    monitor = ArmSpec("monitor", decision_layer=True, gating=False, envelope=True, envelope_tightening=True)
    r = run_replay(case, CFG, monitor, HEUR)
    base = run_replay(case, CFG, "baseline", HEUR)
    env_only = run_replay(case, CFG, "envelope_only", HEUR)
    assert r.executed_y == base.executed_y and r.exited  # nothing acts on the plan
    assert LogRisk.RED in r.risk and not any(d.gated for d in r.decisions)
    # a tightened envelope rejects at least wherever the plain one does
    assert all(m.envelope_reject for m, e in zip(r.decisions, env_only.decisions, strict=True) if e.envelope_reject)
    assert sum(d.envelope_reject for d in r.decisions) > sum(d.envelope_reject for d in env_only.decisions)


class _Ticks:
    """A clock that advances 0.1 s per call: every model call measures exactly 100 ms."""

    def __init__(self):
        self.n = 0

    def __call__(self):
        self.n += 1
        return self.n * 0.1


def test_deadline_wrapper_measures_and_compares_exactly():
    recs = ["r"]
    fixed = Fixed([_onehot("pass")])
    call = DeadlineIntent(fixed, 100.0, clock=_Ticks())(recs)
    assert call.ms == pytest.approx(100.0) and not call.deadline_miss and call.fallback is None  # not > budget
    call = DeadlineIntent(fixed, 99.9, clock=_Ticks())(recs)
    assert call.deadline_miss and call.fallback is None and call.logits is not None  # logged only
    call = DeadlineIntent(fixed, 99.9, realtime=True, clock=_Ticks())(recs)
    assert call.deadline_miss and call.fallback is FallbackReason.DEADLINE and call.logits is None

    class Boom:
        model_id, tau = "boom", 1.0

        def logits(self, records):
            raise RuntimeError("no")

    call = DeadlineIntent(Boom(), 1.0, realtime=True, clock=_Ticks())(recs)
    assert call.fallback is FallbackReason.MODEL_ERROR and call.ms == pytest.approx(100.0)
    assert not call.deadline_miss and "RuntimeError" in call.error
