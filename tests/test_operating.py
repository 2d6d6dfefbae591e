"""Operating points: traces, the calibration rule, matched FP, out-of-fold models, derived config files."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from intentgate.config import (
    PRESET_DESIGNS,
    ConfigFileError,
    GateConfig,
    get_config,
    load_config_file,
    write_config_file,
)
from intentgate.evaluate.anticipation import oof_track_set
from intentgate.evaluate.config import SweepConfig
from intentgate.evaluate.faults import trace_case
from intentgate.evaluate.folds import FoldIntentModel, HeldOutError, fit_fold_models
from intentgate.evaluate.metrics import interp_detection
from intentgate.evaluate.operating import (
    DESIGNS,
    GATE_FIT_FIELDS,
    CaseTrace,
    Design,
    Fitted,
    Point,
    SceneTrace,
    Trace,
    at_theta,
    choose_design,
    fit_design,
    select,
    sweep,
    trace_raised,
)
from intentgate.gate import GateInput, gate_step
from intentgate.intent import create_model
from intentgate.replay.harness import run_experiment, run_replay
from intentgate.scenarios import build_case
from intentgate.types import LABELS, MODES
from test_intent_synth import make_corpus

CROSS, AMB, PASS, UNC = MODES.index("crosses_lane"), MODES.index("ambiguous"), LABELS.index("pass"), \
    LABELS.index("uncertain")


def _gates() -> list[GateConfig]:
    out = [get_config(n).gate for n in ("v1", "v2a", "v2b")]
    for d in DESIGNS.values():
        for g in d.candidates()[:3]:
            out += [dataclasses.replace(g, theta_on=th) for th in (0.3, 0.6, 0.9)]
    return out


def test_the_trace_gives_the_closed_loop_first_red_of_every_gate() -> None:
    """Before its first Red the Intent Only arm drives the Baseline's path, so the trace's first Red at or after t0
    is the closed-loop run's gate cycle, for every gate (the paper's, ours, other thresholds)."""
    case = build_case("main-case")
    model = create_model("heuristic")
    cfg = get_config("v2b")
    tr, exit_cycle = trace_case(case, cfg, model)
    base = run_replay(case, cfg, "baseline", model)
    assert exit_cycle == base.exit_cycle is not None
    k0 = int(math.ceil(case.t0_s / cfg.planner.dt - 1e-9))
    checked = 0
    for g in _gates():
        raised = trace_raised(tr, g)
        after = np.flatnonzero(raised[k0:])
        want = run_replay(case, dataclasses.replace(cfg, gate=g), "intent_only", model).gate_cycle
        assert (None if not len(after) else int(after[0]) + k0) == want, g
        checked += want is not None
    assert checked >= 5  # most gates do raise on the main case


def test_the_veto_lift_and_the_confidence_veto_agree_between_step_and_batch() -> None:
    tr = Trace.from_rows([0, 1, 1, 2, 3], [0.4, 0.7, 0.3, 0.45, 0.9], [UNC, PASS, UNC, UNC, UNC],
                         [CROSS, 3, CROSS, CROSS, CROSS], [True, False, False, True, False], [AMB] * 4)
    for g in [DESIGNS["veto_post"].base, dataclasses.replace(DESIGNS["veto_post"].base, veto_lift="crosses_lane"),
              dataclasses.replace(DESIGNS["geo_d"].candidates()[4], theta_on=0.2)]:
        from intentgate.evaluate.operating import focal_inputs

        c, li, mi, po = focal_inputs(tr, g)
        st, flags = None, []
        from intentgate.types import GateState

        st = GateState()
        for k in range(tr.cycles):
            st, dec = gate_step(st, GateInput(float(c[k]), LABELS[li[k]] if li[k] >= 0 else None, MODES[mi[k]],
                                              None, bool(po[k])), g)
            flags.append(dec.raised)
        assert trace_raised(tr, g).tolist() == flags


def _burst_scene(minutes: float, bursts: int, length: int) -> SceneTrace:
    """A nominal scene of ``minutes`` whose only agent crosses the lane for ``length`` cycles, ``bursts`` times."""
    T = int(round(minutes * 600))
    rows_k = [k for b in range(bursts) for k in range(b * (T // bursts) + 5, b * (T // bursts) + 5 + length)]
    tr = Trace.from_rows(rows_k, [0.9] * len(rows_k), [PASS] * len(rows_k), [CROSS] * len(rows_k),
                         [False] * len(rows_k), [AMB] * T)
    return SceneTrace("nom", "synthetic", 0.1, ((0, T),), tr)


def _drift_case(i: int, cycles: int = 30, k0: int = 10, exit_after: int = 5) -> CaseTrace:
    """The ego commits a crossing from t0 on; the Baseline leaves the corridor ``exit_after`` cycles later."""
    ks = list(range(k0, cycles))
    inj = Trace.from_rows(ks, [0.9] * len(ks), [PASS] * len(ks), [CROSS] * len(ks), [False] * len(ks), [AMB] * cycles)
    ctl = Trace.from_rows([], [], [], [], [], [AMB] * cycles)
    return CaseTrace(f"c{i}", "synthetic", f"s{i}", k0, k0 + exit_after, inj, ctl)


def test_the_calibration_rule_picks_the_known_threshold() -> None:
    """Geometry only: a 2-cycle crossing burst lifts s̄ to 1 − 0.7² = 0.51 (a false trigger for θ ≤ 0.51), a drift
    that exits 5 cycles after t0 is gated before the exit for θ ≤ 1 − 0.7⁵ = 0.832: within 0.5 false triggers/min
    every θ in (0.51, 0.832] catches every case, and the rule takes the highest, 0.80."""
    geo = Design("geo", "geometry only", dataclasses.replace(get_config("v2b").gate, score="geometry_only",
                                                            eligibility="pure"))
    scenes = [_burst_scene(10.0, 20, 2)]
    cases = [_drift_case(i) for i in range(4)]
    thetas = [round(0.05 * i, 2) for i in range(1, 41)]
    pts = sweep(geo.base, cases, scenes, thetas)
    by = {p.theta_on: p for p in pts}
    assert by[0.5].false_triggers_per_min == pytest.approx(2.0) and by[0.55].false_triggers_per_min == 0.0
    assert by[0.8].gate_before_exit == 1.0 and by[0.85].gate_before_exit == 0.0
    p, ok = select(pts)
    assert ok and p.theta_on == 0.8
    f = fit_design([(geo.base, pts)], frozenset({"nom", "s0", "s1", "s2", "s3"}), "geo")
    assert f.gate.theta_on == 0.8 and f.within_bound
    # with nothing inside the bound the rule falls back to the fewest false triggers and says so
    p2, ok2 = select([q for q in pts if q.theta_on <= 0.5])
    assert not ok2 and p2.false_triggers_per_min == pytest.approx(2.0)


def test_a_repair_lead_moves_the_known_threshold_down() -> None:
    """Round 4: the drift exits 5 cycles after t0 (crossing from t0 on, so s̄ after k + 1 cycles is 1 − 0.7^(k+1)).
    With a lead of L cycles the first Red must come by cycle k0 + 5 − L: θ ≤ 1 − 0.7^(6 − L), i.e. 0.832 for L 1,
    0.760 for L 2, 0.657 for L 3; within the bound the rule takes the highest grid θ below: 0.80, 0.75, 0.65. Every
    lead's points equal its own sweep, and lead 1 is round 3's measure."""
    from intentgate.evaluate.operating import sweep_leads

    geo = dataclasses.replace(get_config("v2b").gate, score="geometry_only", eligibility="pure")
    scenes = [_burst_scene(10.0, 20, 2)]
    cases = [_drift_case(i) for i in range(4)]
    thetas = [round(0.05 * i, 2) for i in range(1, 41)]
    many = sweep_leads(geo, cases, scenes, thetas, (1, 2, 3))
    for lead, want in ((1, 0.80), (2, 0.75), (3, 0.65)):
        assert many[lead] == sweep(geo, cases, scenes, thetas, min_lead=lead)
        p, ok = select(many[lead])
        assert ok and p.theta_on == want and p.gate_before_exit == 1.0, lead
    assert many[1] == sweep(geo, cases, scenes, thetas)
    with pytest.raises(ValueError, match="min_lead"):
        sweep(geo, cases, scenes, thetas, min_lead=0)


def test_round_four_verdicts_read_the_registered_lead(tmp_path: Path) -> None:
    """C1/C2 take the held-out point of the registered design fitted at the round's lead, not round 3's."""
    from intentgate.evaluate.config import Prereg4Config
    from intentgate.evaluate.prereg import CRITERIA_ROUND4, register
    from intentgate.evaluate.run import round3_verdicts

    crit = register(tmp_path / "r4.json", Prereg4Config(), CRITERIA_ROUND4)
    assert crit["min_lead_cycles"] == 2 and crit["b3_design"] == "xg2"

    def pt(lead: int, fp: float, det: float) -> dict:
        return {"calibrated_on": "train_folds", "config": PRESET_DESIGNS.get("xg2", "excursion"),
                "min_lead_cycles": lead, "nominal_sources": {"a": 10.0, "b": 10.0, "c": 5.0, "d": 6.0},
                "false_triggers_per_min": fp, "false_triggers_ci": [0.1, 0.6], "triggers": 9,
                "nominal_minutes": 31.0, "gate_before_exit": det, "gate_before_exit_ci": [0.8, 0.9],
                "clean_positive": 500}

    class Main:
        rows: list = []
        results: dict = {}

    mfp = {"difference_ci": [-0.1, 0.1], "positive_tracks": 301, "fp": 0.1, "detection_full": 0.4,
           "detection_geometry": 0.4, "difference": 0.0}
    v = {x["id"]: x for x in round3_verdicts([pt(1, 0.9, 0.1), pt(2, 0.3, 0.85)], Main(), mfp, crit,
                                             CRITERIA_ROUND4)}
    assert list(v) == ["C1", "C2", "C3", "C4"]
    assert v["C1"]["verdict"] == "pass" and v["C2"]["verdict"] == "pass" and v["C3"]["verdict"] == "fail"
    v1 = {x["id"]: x for x in round3_verdicts([pt(1, 0.3, 0.85)], Main(), mfp, crit, CRITERIA_ROUND4)}
    assert v1["C1"]["verdict"] == "fail" and "not registered or not traced" in v1["C1"]["value"]


def test_a_red_already_up_at_t0_or_a_red_control_is_not_a_clean_case() -> None:
    g = dataclasses.replace(get_config("v2b").gate, score="geometry_only", eligibility="pure", theta_on=0.5)
    early = _drift_case(0, k0=10)
    early = dataclasses.replace(early, injected=Trace.from_rows(list(range(5, 30)), [0.9] * 25, [PASS] * 25,
                                                                [CROSS] * 25, [False] * 25, [AMB] * 30))
    noisy = dataclasses.replace(_drift_case(1), control=early.injected)
    p = sweep(g, [early, noisy, _drift_case(2)], [], [0.5])[0]
    assert p.clean_cases == 1 and p.clean_positive == 1 and p.gate_before_exit == 1.0


def test_matched_fp_interpolates_by_hand() -> None:
    # full: (fp 0.1, det 0.5), (0.3, 0.9); at fp 0.2 → 0.7; geometry (0.2, 0.6) → 0.6 at the same fp
    assert interp_detection([0.1, 0.3], [0.5, 0.9], 0.2) == pytest.approx(0.7)
    assert interp_detection([0.2], [0.6], 0.2) == pytest.approx(0.6)
    # a point with more FP and less detection never lowers the curve: at its FP the better point below counts
    assert interp_detection([0.1, 0.2, 0.3], [0.5, 0.4, 0.9], 0.2) == pytest.approx(0.5)
    assert interp_detection([0.1, 0.2, 0.3], [0.5, 0.4, 0.9], 0.25) == pytest.approx(0.7)


def test_fold_models_hold_their_scenes_out(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path / "c", n_scenes=10)
    fs = fit_fold_models(corpus, "classical", tmp_path / "folds", folds=3)
    assert len(fs.paths) == 3 and sorted(set(fs.scene_fold.values())) == [0, 1, 2]
    for k, p in enumerate(fs.paths):
        m = FoldIntentModel(p)
        assert m.held_out == {s for s, f in fs.scene_fold.items() if f == k}
        assert not (m.held_out & m.trained_on)
        own = next(iter(m.trained_on))
        with pytest.raises(HeldOutError, match="fitted on scene"):
            m.check_held_out(own)
        m.check_held_out(next(iter(m.held_out)))
    # a second call reuses the folds; an edited fold file is refused
    assert fit_fold_models(corpus, "classical", tmp_path / "folds", folds=3).paths == fs.paths
    f0 = Path(fs.paths[0]) / "fold.json"
    blob = json.loads(f0.read_text())
    blob["held_out"] = blob["held_out"] + blob["trained_on"][:1]
    f0.write_text(json.dumps(blob))
    with pytest.raises(ValueError, match="hash mismatch"):
        FoldIntentModel(fs.paths[0])


def test_the_out_of_fold_track_set_scores_each_window_with_its_scenes_fold(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    corpus = make_corpus(tmp_path / "c", n_scenes=10)
    fs = fit_fold_models(corpus, "gbm+logreg", tmp_path / "folds", folds=3)
    w = pq.read_table(Path(corpus) / "windows.parquet").to_pandas()
    ts = oof_track_set(w, fs.paths, ("block", "merge"))
    assert len(ts.t) == len(w)
    ws = w.sort_values(["scene_id", "agent_id", "t"], kind="stable")
    k = int(np.flatnonzero(ws["scene_id"].to_numpy() == ws["scene_id"].iloc[0])[0])
    m = FoldIntentModel(fs.paths[fs.scene_fold[ws["scene_id"].iloc[0]]])
    z = m.logits([ws["record_v1"].iloc[k]]) / m.tau
    p = np.exp(z - z.max())
    assert ts.confidence[k] == pytest.approx(float(p.max() / p.sum()))


def _card(model: str = "m@1") -> dict[str, object]:
    return {"parent": "v2b", "parent_hash": get_config("v2b").content_hash(), "design": "geo_d", "model": model,
            "corpus_hash": "abc", "rule": "r"}


def test_a_derived_config_round_trips_and_refuses_edits_and_other_models(tmp_path: Path) -> None:
    base = get_config("v2b")
    cfg = dataclasses.replace(base.with_gate(score="geo_d", veto_lift="crosses_lane", theta_on=0.8,
                                             min_confidence=0.5), name="xg-test")
    p = tmp_path / "g.json"
    write_config_file(p, cfg, _card())
    back, card = load_config_file(p, "m@1", "abc")
    assert back == cfg and back.content_hash() == cfg.content_hash() and card["design"] == "geo_d"
    other = dataclasses.replace(cfg, gate=dataclasses.replace(cfg.gate, theta_on=0.85))
    assert other.content_hash() != cfg.content_hash()
    with pytest.raises(ConfigFileError, match="calibrated for model m@1, not x@2"):
        load_config_file(p, "x@2")
    with pytest.raises(ConfigFileError, match="calibrated on corpus abc, not def"):
        load_config_file(p, corpus_hash="def")
    blob = json.loads(p.read_text())
    blob["gate"]["theta_on"] = 0.9
    p.write_text(json.dumps(blob))
    with pytest.raises(ConfigFileError, match="edited after calibration"):
        load_config_file(p)
    # a non-finite threshold is refused even with a recomputed hash
    from intentgate.config import content_hash

    blob["gate"]["theta_on"] = float("inf")
    blob.pop("hash")
    blob["hash"] = content_hash(blob)
    p.write_text(json.dumps(blob))
    with pytest.raises(ConfigFileError, match="invalid gate"):
        load_config_file(p)
    # only the gate may differ from the parent
    with pytest.raises(ConfigFileError, match="only the gate"):
        write_config_file(tmp_path / "h.json", dataclasses.replace(cfg, tau=2.0), _card())


def test_fields_added_after_the_freeze_keep_every_preset_hash() -> None:
    assert get_config("v1").content_hash() == "ce98a0d61c29"
    assert get_config("v2b").content_hash() == "a67cd344b888"
    g = get_config("v2b").gate
    assert dataclasses.replace(g, veto_lift="crosses_lane").content_hash() != g.content_hash()
    assert dataclasses.replace(g, min_confidence=0.5).content_hash() != g.content_hash()
    with pytest.raises(ValueError, match="veto_lift"):
        dataclasses.replace(g, veto_lift="always")
    with pytest.raises(ValueError, match="finite"):
        dataclasses.replace(g, lam=float("nan"))


@pytest.mark.parametrize("name, digest, rate, theta", [("xg1", "28cf14de30ae", 2.0, 0.8),
                                                        ("xg2", "cd9047953f6b", 3.0, 0.5)])
def test_our_designs_are_candidates_of_their_design_at_a_grid_threshold_and_are_frozen(
        name: str, digest: str, rate: float, theta: float) -> None:
    """A registered design of ours is exactly a candidate the rule could pick (nothing tuned by hand beside it),
    its parent's unfitted fields are v2b's, and its hash is pinned (a changed field is a new preset)."""
    xg1 = get_config(name)
    design = DESIGNS[PRESET_DESIGNS[name]]
    fitted = {k: getattr(xg1.gate, k) for k in GATE_FIT_FIELDS}
    cands = [at_theta(c, xg1.gate.theta_on) for c in design.candidates()]
    assert any({k: getattr(c, k) for k in GATE_FIT_FIELDS} == fitted for c in cands)
    assert any(math.isclose(t, xg1.gate.theta_on) for t in SweepConfig().grid())
    v2b = get_config("v2b")
    for f in dataclasses.fields(GateConfig):
        if f.name not in (*GATE_FIT_FIELDS, "version"):
            assert getattr(xg1.gate, f.name) == getattr(v2b.gate, f.name), f.name
    assert xg1.serializer == v2b.serializer and xg1.forecast == v2b.forecast and xg1.planner == v2b.planner
    assert xg1.content_hash() == digest
    assert xg1.gate.lam == 0.0 and xg1.gate.excursion_rate == rate and xg1.gate.theta_on == theta  # the fits



def test_main_case_decisions_do_not_depend_on_which_arms_and_configs_run_beside() -> None:
    case = build_case("main-case")
    model = create_model("heuristic")
    alone = run_experiment(case, [get_config("v2b")], model, replays=1, arms=["full"])
    together = run_experiment(case, [get_config(n) for n in ("v1", "v2a", "v2b")], model, replays=1)
    a = alone.results[("v2b", "full")][0]
    b = together.results[("v2b", "full")][0]
    assert a.gate_cycle == b.gate_cycle and a.risk == b.risk and a.decisions == b.decisions


def test_the_threshold_grid_raises_exactly_as_the_gate() -> None:
    from intentgate.evaluate.operating import raise_grid
    from intentgate.gate import raise_batch

    rng = np.random.default_rng(3)
    s_bar = rng.uniform(0, 1.5, 200)
    elig = rng.uniform(size=200) > 0.3
    on = np.array([0.2, 0.5, 0.9, 1.3])
    off = on - np.minimum(0.1, on / 2)
    for hyst in (False, True):
        grid = raise_grid(s_bar, elig, on, off, hyst)
        for i in range(len(on)):
            assert grid[i].tolist() == raise_batch(s_bar, elig, on[i], off[i], hyst).tolist()


def test_the_excursion_term_reads_the_egos_own_rate() -> None:
    g = dataclasses.replace(DESIGNS["excursion"].candidates()[3], theta_on=0.5)  # geo_d, λ 0, w 1, r 1.5 m/s
    assert g.excursion_rate == 1.5
    # every agent's forecast crosses the lane (a slow lane change), but the ego's rate stays under 1.5 m/s
    slow = Trace.from_rows([0, 1, 2], [0.9] * 3, [PASS] * 3, [CROSS] * 3, [False] * 3, [AMB] * 3, [0.8] * 3)
    fast = Trace.from_rows([0, 1, 2], [0.9] * 3, [UNC] * 3, [CROSS] * 3, [False] * 3, [AMB] * 3, [4.0] * 3)
    assert not trace_raised(slow, g).any()
    assert trace_raised(fast, g).tolist() == [False, True, True]  # uncertain, yet the veto is lifted
    st = None
    from intentgate.types import GateState

    st = GateState()
    flags = []
    for _ in range(3):
        st, dec = gate_step(st, GateInput(0.9, "uncertain", "crosses_lane", None, False, -4.0), g)
        flags.append(dec.raised)
    assert flags == [False, True, True]


def test_a_red_hold_keeps_red_up_and_agrees_between_step_and_batch() -> None:
    from intentgate.gate import gate_batch
    from intentgate.types import GateState

    rng = np.random.default_rng(5)
    n = 120
    conf = rng.uniform(0.3, 1.0, n)
    lab = rng.integers(0, 5, n)
    mode = rng.integers(0, 5, n)
    rate = np.where(np.arange(n) % 25 < 3, 3.0, 0.2)  # a 3-cycle excursion every 2.5 s
    for hyst in (False, True):
        g = dataclasses.replace(DESIGNS["excursion"].candidates()[6], theta_on=0.6, hysteresis=hyst)
        assert g.red_hold_cycles == 10
        st, flags = GateState(), []
        for k in range(n):
            st, dec = gate_step(st, GateInput(float(conf[k]), LABELS[lab[k]], MODES[mode[k]], None, False,
                                              float(rate[k])), g)
            flags.append(dec.raised)
        batch = gate_batch(conf, lab, mode, g, ego_rate=rate).raised.tolist()
        assert batch == flags
        edges = [k for k in range(n) if flags[k] and (k == 0 or not flags[k - 1])]
        assert edges and all(all(flags[k:k + 10]) for k in edges if k + 10 <= n)  # every Red lasts >= 10 cycles


def _fit(design: str, fp: float, det: float) -> Fitted:
    p = Point(0.5, 0.3, fp, 30.0, int(fp * 30), 100, 100, det, ())
    return Fitted(design, get_config("v2b").gate, p, fp <= 0.5)


def test_the_design_rule_needs_every_model_within_the_bound_and_prefers_the_simpler_on_a_tie() -> None:
    fits = {"v2b": {"a": _fit("v2b", 0.4, 0.10), "b": _fit("v2b", 0.3, 0.12)},
            "geo_d": {"a": _fit("geo_d", 0.5, 0.62), "b": _fit("geo_d", 0.2, 0.60)},
            "excursion": {"a": _fit("excursion", 0.1, 0.625), "b": _fit("excursion", 0.45, 0.60)},
            "fused_lift": {"a": _fit("fused_lift", 0.2, 0.95), "b": _fit("fused_lift", 0.7, 0.90)}}
    c = choose_design(fits)
    # fused_lift is best but its second model breaks the bound; geo_d (mean 0.61) and excursion (0.6125) tie
    # within 0.01, and geo_d has fewer fitted parameters
    assert c.qualified == ("v2b", "geo_d", "excursion") and c.winner == "geo_d"
    fits["excursion"]["b"] = _fit("excursion", 0.45, 0.70)
    assert choose_design(fits).winner == "excursion"
    # none within the bound: the lowest mean false-trigger rate
    none = {d: {m: _fit(d, f.train.false_triggers_per_min + 1.0, f.train.gate_before_exit) for m, f in per.items()}
            for d, per in fits.items()}
    assert choose_design(none).qualified == () and choose_design(none).winner == "excursion"  # mean 1.275
    rows = {r["design"]: r for r in choose_design(fits).table()}
    assert rows["excursion"]["winner"] and rows["fused_lift"]["b"]["within_bound"] is False


def test_xg2_repairs_the_main_case_and_xg1_does_not_with_every_cheap_model() -> None:
    """Round 4's design repairs the main case, round 3's gates one cycle before the exit and does not (the finding
    behind round 4); with λ 0 neither reads the intent model, so the gate cycle is the same under every model."""
    case = build_case("main-case")
    cycles = {}
    for m in ("heuristic", "classical"):
        exp = run_experiment(case, [get_config("xg1"), get_config("xg2")], create_model(m), replays=1,
                             arms=["baseline", "full"])
        rows = {(r.config, r.arm): r for r in exp.rows}
        assert rows[("xg2", "baseline")].exits == 1 and rows[("xg1", "baseline")].exits == 1
        assert rows[("xg2", "full")].exits == 0 and rows[("xg2", "full")].repaired, m
        assert rows[("xg1", "full")].exits == 1 and not rows[("xg1", "full")].repaired, m
        cycles[m] = (rows[("xg1", "full")].gate_cycle, rows[("xg2", "full")].gate_cycle)
    assert cycles["heuristic"] == cycles["classical"]


def test_gate_calibrate_refuses_a_lead_below_one_cycle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from intentgate.cli import main

    assert main(["gate", "calibrate", "--report", str(tmp_path), "--min-lead", "0",
                 "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "--min-lead must be at least 1 cycle" in err and "Traceback" not in err
    assert not (tmp_path / "x.json").exists()
