import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from intentgate.checks import check_case_determinism, check_probabilities
from intentgate.config import get_config
from intentgate.intent import create_model
from intentgate.replay import DeadlineIntent, LayerState, layer_step, run_replay
from intentgate.replay.descriptor_file import load_descriptor_case_report
from intentgate.scenarios import Case, PerceptionFrame, build_case, case_names
from intentgate.types import AgentDescriptor, CycleInput, EgoState, RiskState

sys.path.insert(0, str(Path(__file__).parent / "golden"))
from regenerate import golden  # noqa: E402

GOLDEN = Path(__file__).parent / "golden"
HEUR = create_model("heuristic")


@pytest.mark.parametrize("name", ["main-case", "overtake", "merge", "nominal-pass"])
def test_golden_outcomes(name):
    expected = json.loads((GOLDEN / f"replay_{name}.json").read_text())
    assert golden(name) == expected


@pytest.mark.parametrize("name", ["main-case", "overtake", "merge"])
def test_expected_story(name):
    """Baseline exits; Intent Only and Full repair with the gate after t0 and before the exit."""
    exp = json.loads((GOLDEN / f"replay_{name}.json").read_text())
    t0, exit_s = exp["anchors"]["t0_s"], exp["anchors"]["corridor_exit_s"]
    for row in exp["rows"]:
        assert row["identical_decisions"]
        if row["arm"] == "baseline":
            assert row["exits"] > 0
        if row["arm"] in ("intent_only", "full"):
            assert row["exits"] == 0 and row["repaired"]
            assert t0 <= row["gate_cycle"] * 0.1 < exit_s


def test_nominal_pass_has_no_red_under_v2b():
    r = run_replay(build_case("nominal-pass"), get_config("v2b"), "full", HEUR)
    assert "red" not in r.risk and not r.exited


def _records(case_name="main-case"):
    from intentgate.serialize import serialize

    case = build_case(case_name)
    return [serialize(a, EgoState(25.0, 0.0, 0.0), m, get_config(v).serializer)
            for fr in case.frames[::10] for a in fr.agents for m in ("passes_clear", "crosses_lane")
            for v in ("v1", "v2c")]


@pytest.mark.parametrize("model_name", ["heuristic", "classical"])
def test_probabilities_conformance(model_name):
    """Every fast registered model (the shipped classical one included) gives calibrated distributions."""
    try:
        model = create_model(model_name)
    except (FileNotFoundError, ImportError) as exc:
        pytest.skip(f"{model_name} unavailable: {exc}")
    recs = _records()
    assert len(recs) > 20
    check_probabilities(model, recs)


@pytest.mark.slow
def test_probabilities_conformance_lm():
    """The LM with its shipped adapter (loads SmolLM2-135M: slow)."""
    pytest.importorskip("torch")
    from intentgate.intent.lm import default_adapter_path

    if default_adapter_path() is None:
        pytest.skip("no shipped LM adapter")
    check_probabilities(create_model("lm"), _records()[:6])


@pytest.mark.parametrize("cfg", ["v1", "v2b"])
@pytest.mark.parametrize("arm", ["baseline", "full"])
def test_determinism_library_check(cfg, arm):
    check_case_determinism(build_case("main-case"), get_config(cfg), arm, HEUR, replays=3)


def test_wall_clock_jitter_never_changes_a_replay_decision():
    """A slow model (every call misses its budget) changes nothing unless realtime is on."""
    class Slow:
        model_id, tau = "slow", 1.0

        def logits(self, records):
            return HEUR.logits(records)

    ticks = iter(range(10**9))
    clock = lambda: next(ticks) * 0.1  # noqa: E731 - every call appears to take 100 ms
    case = build_case("main-case")
    cfg = get_config("v2b")
    ref = run_replay(case, cfg, "full", HEUR)
    slow = run_replay(case, cfg, "full", Slow(), clock=clock)
    assert slow.decisions == ref.decisions and slow.deadline_misses > 0
    live = run_replay(case, cfg, "full", Slow(), realtime=True, clock=clock)
    assert live.decisions != ref.decisions  # the geometry-only fallback took over


def test_log_is_readable_jsonl_with_hashes(tmp_path):
    p = tmp_path / "log.jsonl"
    run_replay(build_case("main-case"), get_config("v2b"), "full", HEUR, log_path=p)
    lines = p.read_text().splitlines()
    header = json.loads(lines[0])["header"]
    assert header["config_hash"] == get_config("v2b").content_hash() and header["model_id"] == HEUR.model_id
    rows = [json.loads(x) for x in lines[1:]]
    assert len(rows) == 80 and all(r["config_hash"] == header["config_hash"] for r in rows)
    assert {"s", "s_bar", "confidence", "label", "pi_pred", "risk", "gate", "envelope_reject",
            "committed_y"} <= set(rows[0])
    assert any(r["risk"] == "red" for r in rows)


def test_killed_run_leaves_readable_prefix(tmp_path):
    class Dies:
        model_id, tau, n = "dies", 1.0, 0

        def logits(self, records):
            self.n += 1
            if self.n > 30:
                raise KeyboardInterrupt
            return HEUR.logits(records)

    p = tmp_path / "log.jsonl"
    with pytest.raises(KeyboardInterrupt):
        run_replay(build_case("main-case"), get_config("v2b"), "full", Dies(), log_path=p)
    rows = [json.loads(x) for x in p.read_text().splitlines()]
    assert len(rows) > 30 and "header" in rows[0]


# --- bad input in the loop ------------------------------------------------------------------------
CFG = get_config("v2b")


def _agent(**kw):
    base = dict(agent_id="1", x=20.0, y=3.4, closing_speed=40.0, heading_offset=180.0, lane="oncoming",
                occluded=False, phase="pre")
    base.update(kw)
    return AgentDescriptor(**base)


def _step(state, t, agents, rate=0.0, model=HEUR, realtime=False):
    inp = CycleInput(int(t * 10), t, EgoState(20.0, 0.0, rate), tuple(agents), 0.0)
    return layer_step(state, inp, DeadlineIntent(model, 60.0, realtime), CFG)


def test_empty_cycle_uses_geometry_and_is_not_silent():
    st, out = _step(LayerState(), 0.0, [])
    assert out.fallback == "no_agents" and out.decision.label is None
    st, out = _step(st, 0.1, [], rate=1.5)
    st, out = _step(st, 0.2, [], rate=1.5)
    assert out.decision.risk is RiskState.RED  # an ego excursion with nobody around still gates


def test_vanishing_agent_is_carried_occluded_then_dropped():
    st, _ = _step(LayerState(), 0.0, [_agent()])
    st, out = _step(st, 0.1, [])
    assert [a.agent_id for a in out.agents] == ["1"] and out.agents[0].occluded
    assert "carried:1" in out.notes
    st, out = _step(st, 3.5, [])
    assert out.agents == () and "dropped:1" in out.notes


def test_late_and_out_of_order_cycles():
    st, _ = _step(LayerState(), 0.0, [_agent()])
    st, out = _step(st, 0.5, [_agent()])
    assert any(n.startswith("late:") for n in out.notes)
    before = st
    st, out = _step(st, 0.4, [_agent()])
    assert out.skipped and st == before


def test_model_errors_and_bad_logits_fall_back():
    class Broken:
        model_id, tau = "broken", 1.0

        def logits(self, records):
            raise RuntimeError("GPU on fire")

    class NaNs:
        model_id, tau = "nans", 1.0

        def logits(self, records):
            return np.full((len(records), 5), math.nan)

    for m, reason in ((Broken(), "model_error"), (NaNs(), "invalid")):
        _, out = _step(LayerState(), 0.0, [_agent()], model=m)
        assert out.fallback == reason and out.decision.label is None


def test_descriptor_file_bad_lines(tmp_path):
    p = tmp_path / "d.jsonl"
    good = {"frame": 0, "t": 0.0, "lane_valid": True, "lane_center_offset": 0.1, "ego_speed": 25.0,
            "agents": [{"agent_id": "3", "x": 12.0, "y": 0.2, "closing_speed": 1.0, "heading_offset": 0.0,
                        "lane": "ego", "occluded": False, "phase": "pre", "length": 4.5, "width": 1.8,
                        "history_s": 1.0, "lateral_rate": 0.0}]}
    nan_agent = dict(good, frame=1, t=0.04, agents=[dict(good["agents"][0], x=float("nan"))])
    lines = [json.dumps({"header": {"fps": 25.0, "lane_width_m": 3.6}}), json.dumps(good),
             json.dumps(nan_agent), json.dumps(dict(good, frame=2, t=0.08))[:-9]]
    p.write_text("\n".join(lines) + "\n")
    case, rep = load_descriptor_case_report(p)
    assert rep.frames == 2 and rep.dropped_agents == 1 and rep.bad_lines == 1
    assert case.frames[1].agents == ()
    r = run_replay(case, CFG, "full", HEUR)
    assert r.cycles == 1
    with pytest.raises(FileNotFoundError):
        load_descriptor_case_report(tmp_path / "missing.jsonl")
    (tmp_path / "empty.jsonl").write_text("garbage\n")
    with pytest.raises(ValueError, match="no readable frames"):
        load_descriptor_case_report(tmp_path / "empty.jsonl")


def test_unknown_case_and_arm():
    with pytest.raises(KeyError, match="known"):
        build_case("moon-landing")
    with pytest.raises(ValueError):
        run_replay(build_case("main-case"), CFG, "yolo", HEUR)
    assert set(case_names()) >= {"main-case", "overtake", "merge"}


def test_lane_invalid_frames_hold_last_estimate():
    base = build_case("nominal-pass")
    frames = tuple(PerceptionFrame(f.frame, f.t, 9.9 if 60 <= f.frame < 90 else f.lane_center_offset,
                                   not (60 <= f.frame < 90), f.agents) for f in base.frames)
    case = Case("holes", "", None, frames, base.frame_rate_hz, base.ego_speed, base.interaction_agent,
                base.interaction_kind, base.lane_half_width)
    r = run_replay(case, CFG, "baseline", HEUR)
    assert not r.exited and max(abs(y) for y in r.executed_y) < 0.05


def test_baseline_and_envelope_arms_are_gate_independent():
    class Never:
        model_id, tau = "never", 1.0

        def logits(self, records):
            raise AssertionError("Baseline / Envelope Only must not call the intent model")

    case = build_case("main-case")
    for arm in ("baseline", "envelope_only"):
        runs = [run_replay(case, get_config(n), arm, Never()) for n in ("v1", "v2a", "v2b")]
        assert runs[0].decisions == runs[1].decisions == runs[2].decisions
        assert set(runs[0].risk) == {"off"}
