import json

import pytest

from intentgate.cli import main
from intentgate.config import EnvelopeConfig, PlannerConfig
from intentgate.cycle.envelope import envelope_check
from intentgate.planner import EgoSim, execute, plan
from intentgate.types import CommittedTrajectory, RiskState

CFG = PlannerConfig()


def drive(y_perceived, cycles, gated_from=None):
    ego = EgoSim(0.0, 0.0, 0.0, 25.0)
    ys = []
    for k in range(cycles):
        tr = plan(ego, y_perceived(k), gated_from is not None and k >= gated_from, CFG)
        ego, _ = execute(tr, ego, CFG)
        ys.append(ego.y)
    return ys


def test_planner_tracks_perceived_centre():
    ys = drive(lambda k: 1.0, 40)
    assert abs(ys[-1] - 1.0) < 0.05


def test_baseline_follows_displaced_lane_off_the_corridor():
    ys = drive(lambda k: 3.41 if 1 <= k <= 8 else 0.0, 12)
    assert max(ys) > EnvelopeConfig().half_width


def test_gating_suppresses_correction_and_repairs_at_bounded_rate():
    ys = drive(lambda k: 3.41 if 1 <= k <= 8 else 0.0, 40, gated_from=2)
    assert max(ys) < EnvelopeConfig().half_width
    assert abs(ys[-1]) < 0.05
    # bounded lateral rate on the way back: no step faster than repair_rate once settled
    back = [b - a for a, b in zip(ys[10:], ys[11:], strict=False)]
    assert all(abs(v) / CFG.dt <= CFG.repair_rate + 1e-6 for v in back)


def test_committed_horizon_shape_and_rate():
    tr = plan(EgoSim(0.0, 0.0, 0.0, 25.0), 3.0, False, CFG)
    assert len(tr.y) == round(CFG.horizon_s / CFG.step_s) and tr.t[-1] == pytest.approx(1.0)
    assert tr.lateral_rate > 0.6  # a committed excursion → crosses_lane for the forecast


def test_envelope_tightens_with_risk():
    t = CommittedTrajectory((0.5,), (10.0,), (1.55,), (0.0,), 0.0, "nominal")
    cfg = EnvelopeConfig()
    assert [envelope_check(t, r, cfg) for r in RiskState] == [False, True, True]


def test_cli_contract(tmp_path, capsys):
    js = tmp_path / "result.json"
    rc = main(["replay", "main-case", "--replays", "2", "--model", "heuristic", "--json", str(js),
               "--out", str(tmp_path / "figs")])
    assert rc == 0
    r = json.loads(js.read_text())
    assert set(r) >= {"scenario", "anchors", "rows"}
    assert set(r["anchors"]) == {"t0_s", "drift_onset_s", "corridor_exit_s"}
    keys = {"config", "arm", "replays", "exits", "repaired", "identical_decisions", "gate_cycle",
            "latency_ms_mean", "latency_ms_std", "gate_after_onset_ms", "gate_before_exit_ms", "config_hash",
            "triggers", "triggers_per_min", "yellow_frac", "red_frac", "deadline_misses", "cycles",
            "model_calls", "model_fallbacks", "model_fallback_rate",  # per-row intent fallbacks (replay/cli.py)
            "gate_after_t0_ms", "compute_ms"}  # the decision and its compute, apart
    assert len(r["rows"]) == 20 and all(set(row) == keys for row in r["rows"])  # v1, v2a, v2b, xg1, xg2 × 4 arms
    assert {row["config"] for row in r["rows"]} == {"v1", "v2a", "v2b", "xg1", "xg2"}
    assert (tmp_path / "figs" / "timeline.png").stat().st_size > 10_000
    assert (tmp_path / "figs" / "birdseye.png").stat().st_size > 10_000
    assert len(list((tmp_path / "figs" / "logs").glob("*.jsonl"))) == 40
    assert "latency after t0" in capsys.readouterr().out


def test_cli_bad_input_is_a_clear_error(capsys):
    assert main(["replay", "main-case", "--config", "v9", "--model", "heuristic"]) == 2
    assert "unknown config" in capsys.readouterr().err
    assert main(["replay", "--descriptors", "does/not/exist.jsonl", "--model", "heuristic"]) == 2


def test_bench_gate_cli(tmp_path, capsys):
    assert main(["bench", "gate", "--cycles", "2000", "--repeats", "1", "--json", str(tmp_path / "b.json")]) == 0
    b = json.loads((tmp_path / "b.json").read_text())
    assert b["identical"] and b["ratio"] > 0
