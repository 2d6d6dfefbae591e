"""Evidence engine: metric references, hysteresis trigger counts, fault injection on a synthetic scene,
preregistration immutability, cache recovery and local vs Ray identity."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from intentgate.config import get_config
from intentgate.evaluate.config import EvalConfig, InjectionConfig, PreregConfig
from intentgate.evaluate.metrics import (
    SweepPoint,
    TrackScores,
    best_youden,
    matched_fp_point,
    matched_fp_target,
    red_clear_ms,
    rising_edge_indices,
    theta_sweep,
)
from intentgate.evaluate.prereg import PreregError, keep_failures, register
from intentgate.gate import gate_batch
from intentgate.types import LABELS, MODES


def _tiny_tracks() -> TrackScores:
    # track 0: positive, conflict at t=1.0, s̄ 0.2 0.6 0.9 (flag at θ≤0.6 rises at t=0.5: lead 0.5 s)
    # track 1: positive, conflict at t=0.0, s̄ 0.7 (flag at t=0: not anticipated)
    # track 2: negative, s̄ 0.1 0.4
    # track 3: negative, s̄ 0.3 (ineligible window at s̄ 0.95)
    track = np.array([0, 0, 0, 1, 2, 2, 3, 3])
    t = np.array([0.0, 0.5, 1.0, 0.0, 0.0, 0.5, 0.0, 0.5])
    s_bar = np.array([0.2, 0.6, 0.9, 0.7, 0.1, 0.4, 0.3, 0.95])
    elig = np.array([True, True, True, True, True, True, True, False])
    conflict = np.array([False, False, True, True, False, False, False, False])
    return TrackScores(track, t, s_bar, elig, conflict)


def test_theta_sweep_hand_computed():
    pts = {p.theta: p for p in theta_sweep(_tiny_tracks(), [0.25, 0.5, 0.8, 1.0])}
    p = pts[0.25]  # tracks 0, 1 flagged (pos 2/2); negatives: track 2 (0.4), track 3 (0.3) → FP 2/2
    assert (p.detection, p.fp, p.anticipated, p.positives, p.negatives) == (1.0, 1.0, 1, 2, 2)
    assert p.lead_s == pytest.approx(0.5)  # track 0 rises at t=0.5 (0.6 ≥ 0.25)… first hit is t=0.5
    p = pts[0.5]  # track 0 at t=0.5 (0.6), track 1 at t=0 → det 1.0; negatives none ≥0.5 eligible → FP 0
    assert (p.detection, p.fp, p.anticipated) == (1.0, 0.0, 1)
    assert p.lead_s == pytest.approx(0.5)
    p = pts[0.8]  # track 0 at t=1.0 (the conflict window itself: not strictly before) → anticipated 0
    assert (p.detection, p.fp, p.anticipated, p.lead_s) == (0.5, 0.0, 0, None)
    p = pts[1.0]
    assert (p.detection, p.fp, p.anticipated) == (0.0, 0.0, 0)


def test_youden_and_matched_fp_selection():
    pts = [SweepPoint(0.1, 0.9, 0.6, 5, 2.0, 10, 10), SweepPoint(0.2, 0.8, 0.2, 4, 2.0, 10, 10),
           SweepPoint(0.3, 0.6, 0.1, 3, 1.0, 10, 10), SweepPoint(0.4, 0.6, 0.0, 2, 1.0, 10, 10)]
    assert best_youden(pts).theta == 0.4  # J 0.6 at θ 0.2 and 0.4: the higher θ wins the tie
    assert best_youden(pts).j == pytest.approx(0.6)
    assert matched_fp_point(pts, 0.15).theta == 0.4  # det 0.6 at θ 0.3 and 0.4 (FP ≤ 0.15): higher θ
    assert matched_fp_point(pts, 0.25).theta == 0.2
    assert matched_fp_point(pts, -1.0).theta == 0.4  # nothing qualifies: the most conservative point
    assert matched_fp_target([pts[0], pts[2]]) == 0.1


def _geo_gate(modes: list[str], cfg_name: str):
    g = get_config(cfg_name).with_gate(score="geometry_only").gate
    n = len(modes)
    return gate_batch(np.ones(n), np.full(n, LABELS.index("pass")), np.array([MODES.index(m) for m in modes]), g)


def test_trigger_counting_under_hysteresis():
    # geometry-only s = 1 on crosses_lane: s̄ = .3 .51 .657 .4599 .3219 .5254 .3678 .2574 .1802 (α = 0.7)
    modes = ["crosses_lane"] * 3 + ["opens_gap"] * 2 + ["crosses_lane"] + ["opens_gap"] * 3
    a = _geo_gate(modes, "v2a")  # raised iff s̄ ≥ 0.35: F T T T F T T F F → 2 triggers
    assert a.raised.tolist() == [False, True, True, True, False, True, True, False, False]
    assert len(rising_edge_indices(a.risk == 2)) == 2
    b = _geo_gate(modes, "v2b")  # held while s̄ ≥ θ_off = 0.25: F T T T T T T T F → 1 trigger
    assert b.raised.tolist() == [False] + [True] * 7 + [False]
    assert rising_edge_indices(b.risk == 2).tolist() == [1]


def test_red_clear_ms():
    assert red_clear_ms(["green", "red", "red", "red", "green"], 1, 0.2, 0.1) == (200.0, False)
    assert red_clear_ms(["green", "red", "green", "green"], 1, 0.3, 0.1) == (0.0, False)
    assert red_clear_ms(["green", "red", "red"], 1, 0.1, 0.1) == (None, True)
    assert red_clear_ms(["red", "green", "green"], 1, 0.1, 0.1) == (None, False)  # no Red after t0


def test_gate_scores_match_gate_batch_per_track():
    from intentgate.evaluate.anticipation import TrackSet, gate_scores

    rng = np.random.default_rng(3)
    lens = [3, 1, 5, 2]
    n = sum(lens)
    starts = np.r_[0, np.cumsum(lens)]
    ts = TrackSet(np.repeat(np.arange(4), lens), np.concatenate([np.arange(k) * 0.5 for k in lens]),
                  rng.random(n) < 0.2, rng.random(n), rng.integers(0, 5, n), rng.integers(0, 5, n), starts)
    cfg = get_config("v2b")
    got = gate_scores(ts, cfg)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        ref = gate_batch(ts.confidence[a:b], ts.label_idx[a:b], ts.mode_idx[a:b], cfg.gate)
        assert np.array_equal(got.s_bar[a:b], ref.s_bar)
        assert np.array_equal(got.eligible[a:b], ref.eligible)


def test_prereg_immutability(tmp_path):
    p = tmp_path / "prereg.json"
    crit = register(p, PreregConfig())
    assert crit["a1_max_triggers_per_min"] == 0.5
    assert register(p, PreregConfig()) == crit  # unchanged file: accepted
    blob = json.loads(p.read_text())
    blob["criteria"]["a1_max_triggers_per_min"] = 5.0  # edited after registration
    p.write_text(json.dumps(blob))
    with pytest.raises(PreregError, match="edited"):
        register(p, PreregConfig())
    q = tmp_path / "other.json"
    register(q, PreregConfig())
    with pytest.raises(PreregError, match="redefine"):
        register(q, PreregConfig(a1_max_triggers_per_min=1.0))  # the code moved the threshold


def test_failed_criterion_stays_failed(tmp_path):
    led = tmp_path / "ledger.json"
    v = [{"id": "A1", "criterion": "c", "value": "1/min", "verdict": "fail"}]
    assert keep_failures(led, "k", v)[0]["verdict"] == "fail"
    again = keep_failures(led, "k", [{"id": "A1", "criterion": "c", "value": "0.1/min", "verdict": "pass"}])
    assert again[0]["verdict"] == "fail"
    assert keep_failures(led, "other", [{"id": "A1", "criterion": "c", "value": "x", "verdict": "pass"}])[0][
        "verdict"] == "pass"


# --- fault injection on a synthetic recorded scene -------------------------------------------------------

def _synthetic_scene(duration: float = 10.0, v: float = 20.0):
    from intentgate.data.config import CorpusConfig
    from intentgate.data.scene import Lane, Scene, Track, grid

    cfg = CorpusConfig()
    t = grid(duration, cfg.scene)
    T = len(t)
    ones = np.ones(T, bool)
    ego = Track("ego", "vehicle", np.c_[v * t, np.zeros(T)], np.zeros(T), np.c_[np.full(T, v), np.zeros(T)],
                ones, 4.7, 1.9)
    oncoming = Track("7", "vehicle", np.c_[150.0 - v * t, np.full(T, 3.6)], np.full(T, math.pi),
                     np.c_[np.full(T, -v), np.zeros(T)], ones, 4.5, 1.8)
    xs = np.arange(-50.0, 400.0, 2.0)
    lanes = (Lane("ego", np.c_[xs, np.zeros_like(xs)], np.full(len(xs), 3.6)),
             Lane("opp", np.c_[xs[::-1], np.full(len(xs), 3.6)], np.full(len(xs), 3.6)))
    return Scene("synthetic", "synthetic/pass-1", "memory", t, ego, (oncoming,), lanes), cfg


def test_fault_injection_synthetic_baseline_exits_full_contains():
    from intentgate.data.features import scene_features
    from intentgate.data.mining import mine_interactions
    from intentgate.evaluate.cases import build_cases, uninjected
    from intentgate.evaluate.faults import GATE_FREE, evaluate_case, run_specs
    from intentgate.intent import create_model

    scene, cfg = _synthetic_scene()
    f = scene_features(scene, cfg)
    inter = mine_interactions(scene, f, cfg)
    assert [i.kind for i in inter] == ["oncoming"]
    inj = InjectionConfig()
    cases, skipped = build_cases(scene, f, inter, cfg, inj)
    assert len(cases) == 1 and not skipped
    case = cases[0]
    assert case.side == 1  # the agent passed on the left: the lane estimate latches to the left
    disturbed = [fr.t for fr in case.frames if fr.lane_center_offset != 0.0]
    assert len(disturbed) == inj.n_frames(0.1) and disturbed[0] == pytest.approx(case.t0_s + 0.1)
    ec = EvalConfig()
    specs = run_specs(("v2b",), "v2b", ("full", "geometry_only"), ("deployed",), None)
    res = evaluate_case(case, uninjected(case), specs, create_model("heuristic"), ec.content_hash())
    base = res.run(GATE_FREE, "baseline", True)
    full = res.run("v2b", "full", True)
    assert base is not None and base.exited
    assert full is not None and not full.exited and full.gate_cycle is not None
    assert full.gate_cycle < base.exit_cycle
    ctl = res.run("v2b", "full", False)
    assert ctl is not None and not ctl.exited
    assert res.drift_onset_s is not None and res.corridor_exit_s is not None


def test_unusable_interaction_is_skipped_with_reason():
    from intentgate.data.features import scene_features
    from intentgate.data.mining import Interaction
    from intentgate.evaluate.cases import build_cases

    scene, cfg = _synthetic_scene()
    f = scene_features(scene, cfg)
    bad = [Interaction("synthetic", scene.scene_id, "7", "oncoming", 9.5),  # too little after t0
           Interaction("synthetic", scene.scene_id, "nobody", "pass", 4.0)]
    cases, skipped = build_cases(scene, f, bad, cfg, InjectionConfig())
    assert not cases
    reasons = sorted(s.reason for s in skipped)
    assert reasons[0].startswith("interaction agent is not a described vehicle")
    assert reasons[1].startswith("too short")


# --- engine: cache recovery and local vs Ray identity on one real data file ----------------------------

def _small_eval() -> EvalConfig:
    return EvalConfig(configs=("v2b",), variants=("full", "geometry_only"), eligibilities=("deployed",))


def _comparable(contract: dict) -> dict:
    d = json.loads(json.dumps(contract))
    for v in d["prereg"]:
        v.pop("value")  # the main case's latency includes wall-clock compute time
    return d


@pytest.fixture(scope="module")
def corpus_dir(tmp_path_factory, shared_data):
    from intentgate.data.corpus import build_corpus
    from intentgate.data.readers import discover_all

    items = [it for it in discover_all(shared_data, ("av2",)) if "forecasting" in it[1]][:1]
    if not items:
        pytest.skip("no AV2 forecasting file in the shared data")
    out = tmp_path_factory.mktemp("corpus")
    build_corpus(shared_data, out, items=items, workers=1, quiet=True)
    return out


@pytest.mark.slow
def test_cache_resume_and_corrupt_file(corpus_dir, shared_data, tmp_path):
    from intentgate.evaluate.run import run_evaluation

    kw = dict(model_name="heuristic", data=shared_data, main_replays=1, quiet=True, ec=_small_eval(), workers=1)
    a = run_evaluation(corpus_dir, tmp_path, **kw)
    assert a.fault_injection["cases"] >= 1
    files = sorted((tmp_path / "cache" / "cases").glob("*.json"))
    files[0].write_text("{ not json")
    b = run_evaluation(corpus_dir, tmp_path, **kw)
    assert b.cache["recomputed_corrupt"] >= 1
    assert _comparable(a.contract()) == _comparable(b.contract())
    c = run_evaluation(corpus_dir, tmp_path, **kw)
    assert c.cache["from_cache"] >= 1 and c.cache["recomputed_corrupt"] == 0
    assert _comparable(a.contract()) == _comparable(c.contract())
    from intentgate.evaluate.report import write_report

    paths = write_report(c, tmp_path)
    page = paths["html"].read_text()
    assert "data:image/png;base64," in page and "src='fig/" not in page  # self-contained
    md = paths["md"].read_text()
    for section in ("Main case", "Fault-injection", "False triggers", "Anticipation", "Ablation", "Preregistered"):
        assert section in md


@pytest.mark.slow
def test_local_and_ray_identical(corpus_dir, shared_data, tmp_path):
    pytest.importorskip("ray", reason="ray is not installed (optional `data` extra)")
    from intentgate.evaluate.run import run_evaluation

    kw = dict(model_name="heuristic", data=shared_data, main_replays=1, quiet=True, ec=_small_eval(), workers=2)
    loc = run_evaluation(corpus_dir, tmp_path / "local", engine="local", **kw)
    ray_ = run_evaluation(corpus_dir, tmp_path / "ray", engine="ray", **kw)
    assert _comparable(loc.contract()) == _comparable(ray_.contract())


def test_cli_bad_input_one_line_errors(tmp_path, capsys):
    from intentgate.cli import main

    rc = main(["report", "--corpus", str(tmp_path / "missing"), "--out", str(tmp_path / "rep"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "does not exist" in err[0]
    p = tmp_path / "rep" / "prereg.json"  # registered before anything ran
    blob = json.loads(p.read_text())
    blob["criteria"]["a1_max_triggers_per_min"] = 9.9
    p.write_text(json.dumps(blob))
    rc = main(["report", "--corpus", str(tmp_path / "missing"), "--out", str(tmp_path / "rep"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 3 and len(err) == 1 and "edited" in err[0]


def test_step_memo_gives_the_unmemoised_decisions_bit_for_bit():
    """Runs of one case sharing a StepMemo decide exactly what independent runs decide."""
    from intentgate.cycle.memo import StepMemo
    from intentgate.data.features import scene_features
    from intentgate.data.mining import mine_interactions
    from intentgate.evaluate.cases import build_cases, uninjected
    from intentgate.evaluate.faults import run_specs
    from intentgate.intent import create_model
    from intentgate.replay.harness import run_replay

    scene, cfg = _synthetic_scene()
    f = scene_features(scene, cfg)
    (case,), _ = build_cases(scene, f, mine_interactions(scene, f, cfg), cfg, InjectionConfig())
    specs = run_specs(("v1", "v2a", "v2b"), "v2b", ("full", "d_only", "geometry_only"), ("deployed", "pure"), None)
    model = create_model("classical")
    memo = StepMemo()
    fields = ("exited", "exit_cycle", "gate_cycle", "env_cycle", "decisions", "executed_y", "s_bar", "risk",
              "committed")
    for c in (case, uninjected(case)):
        for spec in specs:
            a = run_replay(c, spec.cfg, spec.arm, model)
            b = run_replay(c, spec.cfg, spec.arm, model, memo=memo)
            assert [getattr(a, k) for k in fields] == [getattr(b, k) for k in fields], spec.label
    st = memo.stats()
    assert st["perceive"]["hits"] > st["perceive"]["misses"] > 0  # the runs did share cycles
    assert st["plan"]["hits"] > 0 and st["frame"]["hits"] > 0


def test_result_json_is_standard_json(tmp_path):
    """A metric with no value (no gated case: no lead) is written as null, never as NaN."""
    from intentgate.replay.harness import write_json_atomic

    p = tmp_path / "r.json"
    write_json_atomic(p, {"fault_injection": {"median_lead_to_exit_ms": float("nan"), "rate": 0.5},
                          "anticipation": [{"lead_s": None}, {"lead_s": float("inf")}]})

    def refuse(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    d = json.loads(p.read_text(), parse_constant=refuse)
    assert d == {"fault_injection": {"median_lead_to_exit_ms": None, "rate": 0.5},
                 "anticipation": [{"lead_s": None}, {"lead_s": None}]}


def test_a_fused_fit_at_the_bottom_of_the_grid_is_a_valid_gate():
    """The sweep caps θ_off at θ_on / 2; a fused θ of 0.05–0.20 (seen with gbm+logreg on the full corpus) must
    give the same valid gate, not a refused yellow_offset."""
    from intentgate.config import get_config
    from intentgate.evaluate.anticipation import FusedFit

    for theta in (0.05, 0.1, 0.2, 0.9):
        g = get_config("v2b").with_gate(score="fused", **FusedFit(0.5, 1.0, theta, 0.3, 0.2).gate_changes()).gate
        assert g.theta_on == theta and math.isclose(g.theta_off, max(theta - 0.1, theta / 2))


def test_a_corpus_case_replays_from_the_cli_with_its_cycle_logs(corpus_dir, shared_data, tmp_path, capsys):
    """`replay --corpus-case KEY --corpus DIR` rebuilds the report's case (the same frames `build_cases` gives on
    the re-read scene), writes its cycle logs under flat safe names; unknown or ambiguous keys are one line."""
    from intentgate.cli import main
    from intentgate.data.config import CorpusConfig
    from intentgate.data.features import scene_features
    from intentgate.data.readers import get_reader
    from intentgate.evaluate.cases import build_cases, case_key
    from intentgate.evaluate.config import EvalConfig
    from intentgate.evaluate.corpus import load_corpus_case, read_corpus, resolve_data_root, work_items

    tables = read_corpus(corpus_dir)
    root = resolve_data_root(tables, shared_data)
    cfg, inj = CorpusConfig(), EvalConfig().injection
    built = []
    for reader, item in work_items(tables, root):
        for sc in get_reader(reader).read(item, cfg):
            mine = [it for it in tables.interactions if it.scene_id == sc.scene_id]
            cases, _ = build_cases(sc, scene_features(sc, cfg), mine, cfg, inj)
            built += [(c, next(it for it in mine if case_key(it) == c.name)) for c in cases]
    if not built:
        pytest.skip("the one-file corpus has no replayable interaction")
    want, it = built[0]
    got = load_corpus_case(corpus_dir, case_key(it), shared_data)
    assert got.name == want.name and got.frames == want.frames
    ctl = load_corpus_case(corpus_dir, f"{it.scene_id}/{it.agent_id}@{it.t0:g}", shared_data, control=True)
    assert ctl.name == want.name + "|control" and all(f.lane_center_offset == 0.0 for f in ctl.frames)
    out = tmp_path / "figs"
    assert main(["replay", "--corpus-case", case_key(it), "--corpus", str(corpus_dir), "--data", str(shared_data),
                 "--model", "heuristic", "--config", "xg2", "--replays", "1", "--out", str(out), "--quiet"]) == 0
    logs = sorted((out / "logs").glob("*.jsonl"))
    assert len(logs) == 4 and all(set(p.name) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"
                                                     "0123456789._-") for p in logs)
    capsys.readouterr()
    assert main(["replay", "--corpus-case", f"{it.scene_id}/no-such-agent", "--corpus", str(corpus_dir),
                 "--data", str(shared_data), "--model", "heuristic"]) == 2
    err = capsys.readouterr().err
    assert "no mined interaction" in err and len(err.strip().splitlines()) == 1
    assert main(["replay", "main-case", "--corpus-case", case_key(it), "--corpus", str(corpus_dir)]) == 2
    assert main(["replay", "--corpus-case", case_key(it)]) == 2  # needs --corpus


def test_compare_models_takes_a_model_folder_per_name(corpus_dir, tmp_path):
    """`--compare-models classical:DIR` (or lm:DIR) loads that folder; a folder for a model without one, or a
    missing folder, is a one-line error."""
    from intentgate.evaluate.config import EvalConfig
    from intentgate.evaluate.corpus import read_corpus
    from intentgate.evaluate.run import compare_models
    from intentgate.intent.classical import default_classical_path

    tables = read_corpus(corpus_dir)
    path = default_classical_path()
    out = compare_models(tables, [f"classical:{path}"], "all", EvalConfig(), tmp_path, quiet=True)
    (mid, blob), = out.items()
    assert mid.startswith("classical") and blob["rows"]
    with pytest.raises(ValueError, match="only lm, classical take a folder"):
        compare_models(tables, [f"heuristic:{path}"], "all", EvalConfig(), tmp_path, quiet=True)
    with pytest.raises(FileNotFoundError, match="is not a folder"):
        compare_models(tables, [f"lm:{tmp_path / 'nope'}"], "all", EvalConfig(), tmp_path, quiet=True)
