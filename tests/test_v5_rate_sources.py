"""v5 past-acceleration cues in the non-corpus descriptor sources: synthetic scenarios, the replay file format,
and the cycle's ego accel (the perception stage is tested in test_perception_measure.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from intentgate.config import get_config
from intentgate.cycle import CycleState, frame_input
from intentgate.cycle.step import _keep_speeds, ego_accel
from intentgate.intent import create_model
from intentgate.perception import measure as desc
from intentgate.replay import DeadlineIntent, closed_loop
from intentgate.replay.descriptor_file import load_descriptor_case_report
from intentgate.scenarios import MAIN_CASE, MERGE_CASE, build_case, true_speeds
from intentgate.types import RATE_WINDOW_S, AgentDescriptor, EgoSim, PerceptionFrame

CFG = get_config("v2b")


# --- scenarios ------------------------------------------------------------------------------------------------

def _agents(name: str) -> list[tuple[float, AgentDescriptor]]:
    return [(f.t, a) for f in build_case(name).frames for a in f.agents]


@pytest.mark.parametrize("name", ["main-case", "overtake", "merge"])
def test_scenario_rates_unknown_until_the_track_covers_the_window(name: str) -> None:
    rows = _agents(name)
    assert rows
    for _, a in rows:
        young = a.history_s < RATE_WINDOW_S - 1e-9
        assert (a.speed_rate is None) == young and (a.closing_rate is None) == young
    assert any(a.closing_rate is not None for _, a in rows)


def test_main_case_rates_match_the_oncoming_kinematics() -> None:
    # constant-speed oncoming pickup: own speed never changes; the range rate of a car passing 3.41 m to the
    # side, closing = -d|r|/dt = -x_rel·v_rel/|r|, falls off as it draws level
    p = MAIN_CASE
    v_rel = p.agent_speed * math.cos(math.radians(p.agent_heading_deg)) - p.ego_speed  # -47 m/s
    x_clear = -p.agent_length / 2  # x_rel half a frame before t0 (see scenarios._agent_world)
    t_clear = p.t0_target_s - 0.5 / p.frame_rate_hz

    def rng(t: float) -> float:
        return math.hypot(x_clear + v_rel * (t - t_clear), p.agent_lane_y)

    def closing(t: float) -> float:  # the noise-free range's one-frame backward difference
        dt = 1.0 / p.frame_rate_hz
        return -(rng(t) - rng(t - dt)) / dt

    known = [(t, a) for t, a in _agents("main-case") if a.closing_rate is not None]
    assert len(known) > 30
    for t, a in known:
        assert a.speed_rate == pytest.approx(0.0, abs=1e-6)
        want = (closing(t) - closing(t - RATE_WINDOW_S)) / RATE_WINDOW_S
        assert a.closing_rate == pytest.approx(want, abs=1e-6 * max(1.0, abs(want)))
    # far away the closing speed is ~47 m/s and steady; drawing level it collapses (large negative rate)
    assert abs(known[0][1].closing_rate) < 0.5
    assert min(a.closing_rate for _, a in known) < -20.0


def test_merge_speed_rate_sees_the_lateral_manoeuvre() -> None:
    # the merging car's own speed is hypot(21.6, 1.0) while it moves sideways, 21.6 before and after: the
    # change over the past window is that step / RATE_WINDOW_S while the window straddles a start or an end
    p = MERGE_CASE
    step = math.hypot(p.agent_speed, p.merge_lateral_speed) - p.agent_speed
    rates = [a.speed_rate for _, a in _agents("merge") if a.speed_rate is not None]
    assert max(rates) == pytest.approx(step / RATE_WINDOW_S, rel=1e-6)
    assert min(rates) == pytest.approx(-step / RATE_WINDOW_S, rel=1e-6)
    # one frame at each end of the 0.5 s straddle holds a partial step (the manoeuvre starts mid-frame)
    full = [r for r in rates if abs(abs(r) - step / RATE_WINDOW_S) < 1e-6]
    partial = [r for r in rates if 1e-6 <= abs(r) and abs(abs(r) - step / RATE_WINDOW_S) >= 1e-6]
    assert len(full) == 2 * round(RATE_WINDOW_S * p.frame_rate_hz) - 2 and len(partial) == 4
    assert true_speeds(p, 0.0)[0] == pytest.approx(p.agent_speed)  # still in its own lane
    assert true_speeds(p, 3.0)[0] == pytest.approx(math.hypot(p.agent_speed, p.merge_lateral_speed))


# --- replay file format ---------------------------------------------------------------------------------------

_AGENT = {"agent_id": "3", "x": 12.0, "y": 0.2, "closing_speed": 1.0, "heading_offset": 0.0, "lane": "ego",
          "occluded": False, "phase": "pre", "length": 4.5, "width": 1.8, "history_s": 1.0, "lateral_rate": 0.0}


def _write(tmp_path, agents_per_frame: list[list[dict]]):
    p = tmp_path / "d.jsonl"
    lines = [json.dumps({"header": {"fps": 25.0, "lane_width_m": 3.6}})]
    for i, agents in enumerate(agents_per_frame):
        lines.append(json.dumps({"frame": i, "t": i / 25.0, "lane_valid": True, "lane_center_offset": 0.0,
                                 "ego_speed": 25.0, "agents": agents}))
    p.write_text("\n".join(lines) + "\n")
    return p


def test_replay_file_round_trips_the_v5_rates(tmp_path) -> None:
    a = AgentDescriptor("3", 12.0, 0.2, 1.0, 0.0, "ego", False, "pre", speed_rate=-2.5, closing_rate=1.25)
    b = AgentDescriptor("4", 20.0, 3.5, 1.0, 0.0, "left", False, "pre")  # rates not known
    p = _write(tmp_path, [[desc.agent_json(a), desc.agent_json(b)], [desc.agent_json(a)]])
    assert '"closing_rate": null' in p.read_text()
    case, rep = load_descriptor_case_report(p)
    assert rep.problems == 0 and rep.frames == 2
    got = {d.agent_id: d for d in case.frames[0].agents}
    assert got["3"] == a and got["4"] == b
    assert got["3"].speed_rate == -2.5 and got["3"].closing_rate == 1.25
    assert got["4"].speed_rate is None and got["4"].closing_rate is None


def test_replay_file_without_rates_still_loads(tmp_path) -> None:
    case, rep = load_descriptor_case_report(_write(tmp_path, [[_AGENT], [_AGENT]]))  # pre-v5 agent keys
    assert rep.problems == 0
    a = case.frames[1].agents[0]
    assert a.speed_rate is None and a.closing_rate is None and a.x == 12.0


@pytest.mark.parametrize(("key", "value"), [("speed_rate", float("nan")), ("speed_rate", "fast"),
                                            ("closing_rate", True), ("closing_rate", float("inf")),
                                            ("closing_rate", [1.0])])
def test_replay_file_bad_rates_drop_the_agent_with_a_reason(tmp_path, key: str, value: object) -> None:
    bad = dict(_AGENT, agent_id="9", **{key: value})
    case, rep = load_descriptor_case_report(_write(tmp_path, [[_AGENT, bad], [_AGENT]]))
    assert rep.dropped_agents == 1 and [a.agent_id for a in case.frames[0].agents] == ["3"]
    assert dict(rep.counts) == {f"agent dropped: {key} must be a finite number or null": 1}
    assert "line 2" in rep.reasons[0]


# --- cycle: ego accel -----------------------------------------------------------------------------------------

def test_ego_accel_is_the_change_over_the_past_window() -> None:
    frame = PerceptionFrame(0, 0.0, 0.0, True, ())
    state, accels = CycleState(), []
    for k in range(12):
        t = round(k * 0.1, 9)
        speed = 20.0 - 2.0 * t  # braking at 2 m/s²
        inp = frame_input(k, t, frame, EgoSim(0.0, 0.0, 0.0, speed), state)
        accels.append(inp.ego.accel)
        state = CycleState(ego_speeds=_keep_speeds(state.ego_speeds, t, speed))
        assert len(state.ego_speeds) <= round(RATE_WINDOW_S / 0.1) + 1  # bounded memory
    first = round(RATE_WINDOW_S / 0.1)
    assert accels[:first] == [None] * first
    assert accels[first:] == pytest.approx([-2.0] * (12 - first), abs=1e-9)
    assert ego_accel((), 1.0, 20.0) is None


def test_replayed_ego_accel_is_known_after_the_window_and_zero() -> None:
    case = build_case("main-case")
    intent = DeadlineIntent(create_model("heuristic"), CFG.runtime.intent_budget_ms)
    steps = list(closed_loop(case, CFG, "full", intent))
    accels = [c.inp.ego.accel for c in steps]
    first = int(round(RATE_WINDOW_S / CFG.planner.dt))
    assert accels[:first] == [None] * first
    assert all(a == 0.0 for a in accels[first:])  # the replayed ego keeps the case's constant speed
    assert max(len(c.inp.agents) for c in steps) == 1
    rates = [a.closing_rate for c in steps for a in c.inp.agents]
    assert any(r is not None and np.isfinite(r) for r in rates)  # the frames' rates reach the cycle input
