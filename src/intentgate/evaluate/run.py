"""The evidence engine end to end: preregistration, anticipation, replays, false triggers, verdicts.

`run_evaluation` is what ``intentgate report`` calls; it returns an `Evaluation` whose ``contract()``
is the report JSON (the issue's contract, exactly) and whose other fields feed the report pages.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import config_names, content_hash, get_config
from ..data.config import CorpusConfig
from .anticipation import AnticipationRow, FusedFit, anticipation_table, fit_fused, track_set
from .cases import Skipped
from .config import PRIMARY_ARM, PRIMARY_CONFIG, EvalConfig, Prereg3Config, Prereg4Config, PreregConfig
from .corpus import (
    check_config,
    interactions_by_scene,
    read_corpus,
    resolve_data_root,
    windows_by_scene,
    work_items,
)
from .engine import RUNNERS, EvalJob, ItemOutput
from .faults import GATE_FREE, CaseResult, red_at_t0, run_specs
from .metrics import SweepPoint, median_or_none, rate
from .nominal import GateSpec, SceneNominal, Trigger
from .prereg import CRITERIA, CRITERIA_ROUND3, CRITERIA_ROUND4, keep_failures, register

MODEL_KWARG: dict[str, str] = {"lm": "adapter", "classical": "path"}  # how --adapter reaches each model


@dataclass
class Evaluation:
    """Everything measured by one run (the JSON contract plus the report's details)."""

    model_id: str
    config_hash: str
    split: str
    engine: str
    false_triggers: list[dict[str, Any]]
    anticipation: list[AnticipationRow]
    sweeps: dict[tuple[str, str], list[SweepPoint]]
    fault_injection: dict[str, Any]
    prereg: list[dict[str, str]]
    cases: list[CaseResult]
    skipped: list[Skipped]
    nominal: list[SceneNominal]
    fused: FusedFit
    main_case: Any  # replay.harness.Experiment
    reliability: dict[str, list[float]]
    timings: dict[str, float]
    item_errors: list[tuple[str, str]]
    cache: dict[str, int]
    scene_items: dict[str, tuple[str, str]]
    data_root: str
    extra: dict[str, Any] = field(default_factory=dict)

    def contract(self) -> dict[str, Any]:
        return {"model": self.model_id, "config_hash": self.config_hash, "split": self.split,
                "false_triggers": self.false_triggers,
                "anticipation": [{k: v for k, v in asdict(r).items()
                                  if k in ("variant", "eligibility", "theta", "detection", "fp", "anticipated",
                                           "lead_s", "matched_fp")} for r in self.anticipation],
                "fault_injection": self.fault_injection, "prereg": self.prereg,
                **({"evaluation": self.extra["evaluation"]} if "evaluation" in self.extra else {}),
                **({"operating_points": self.extra["operating"]["points"]} if "operating" in self.extra else {}),
                **({"matched_fp": self.extra["matched_fp"]} if "matched_fp" in self.extra else {}),
                **({"prereg_round3": self.extra["prereg_round3"]} if "prereg_round3" in self.extra else {}),
                **({"prereg_round4": self.extra["prereg_round4"]} if "prereg_round4" in self.extra else {})}


def _gate_specs(ec: EvalConfig, fused: FusedFit) -> list[GateSpec]:
    specs = [GateSpec(c, "full", "deployed", get_config(c)) for c in ec.configs]
    base = get_config(ec.ablation_config)
    for v in ec.variants:
        for e in ec.eligibilities:
            if v == "full" and e == "deployed":
                continue
            ch: dict[str, Any] = {"score": v, "eligibility": e}
            if v == "fused":
                ch.update(fused.gate_changes(ec.sweep.yellow_offset))
            specs.append(GateSpec(ec.ablation_config, v, e, base.with_gate(**ch)))
    return specs


def config_label(config: str, eligibility: str) -> str:
    """Table label of a configuration under an eligibility (``v2b`` / ``v2b/pure``)."""
    return config if eligibility == "deployed" else f"{config}/pure"


def false_trigger_rows(nominal: Sequence[SceneNominal]) -> list[dict[str, Any]]:
    """Aggregate the per-scene counts into the contract's false_triggers rows."""
    agg: dict[tuple[str, str, str], list[int]] = {}
    dt = nominal[0].dt if nominal else 0.1
    for sc in nominal:
        for c in sc.counts:
            a = agg.setdefault((c.config, c.variant, c.eligibility), [0, 0, 0, 0])
            a[0] += c.cycles
            a[1] += c.triggers
            a[2] += c.yellow
            a[3] += c.red
    rows = []
    for (cfg, var, elig), (cyc, trig, yel, red) in agg.items():
        minutes = cyc * dt / 60.0
        rows.append({"config": config_label(cfg, elig), "variant": var, "triggers": trig, "minutes": round(minutes, 4),
                     "per_minute": round(rate(trig, 1) / minutes, 4) if minutes else 0.0,
                     "yellow_frac": round(rate(yel, cyc), 6), "red_frac": round(rate(red, cyc), 6)})
    return rows


def triggers_of(nominal: Sequence[SceneNominal], config: str, variant: str, eligibility: str) -> list[Trigger]:
    return [t for sc in nominal for c in sc.counts if (c.config, c.variant, c.eligibility) == (config, variant,
                                                                                                 eligibility)
            for t in c.anatomy]


def fi_summary(cases: Sequence[CaseResult], config: str, arm: str, variant: str = "full",
               eligibility: str = "deployed", dt: float = 0.1) -> dict[str, Any]:
    """Fault-injection aggregates of one (config, arm, variant, eligibility) over ``cases``."""
    n = len(cases)
    base_exit = gate = before_exit = contained = before_onset = onset_n = 0
    leads_exit: list[float] = []
    leads_onset: list[float] = []
    clears: list[float] = []
    reds: list[float] = []
    env_ms: list[float] = []
    never = ctrl_red = ctrl_n = exits = at_t0 = 0
    for c in cases:
        b = c.run(GATE_FREE, "baseline", True)
        r = c.run(config, arm, True, variant, eligibility)
        if b is None or r is None:
            continue
        exits += r.exited
        if r.gate_cycle is not None:
            gate += 1
            at_t0 += red_at_t0(c, r, dt)
        if r.env_cycle is not None:
            env_ms.append((r.env_cycle - int(round(c.t0_s / dt))) * dt * 1e3)
        if b.exited:
            base_exit += 1
            contained += not r.exited
            if r.gate_cycle is not None and b.exit_cycle is not None and r.gate_cycle < b.exit_cycle:
                before_exit += 1
            if r.gate_cycle is not None and b.exit_cycle is not None:
                leads_exit.append((b.exit_cycle - r.gate_cycle) * dt * 1e3)
        if c.drift_onset_s is not None:
            onset_n += 1
            if r.gate_cycle is not None:
                lead = (c.drift_onset_s - r.gate_cycle * dt) * 1e3
                leads_onset.append(lead)
                before_onset += lead > 0
        if r.red_clear_ms is not None:
            clears.append(r.red_clear_ms)
        never += r.red_never_cleared
        reds.append(r.red_ms)
        ctl = c.run(config, "full" if arm == "intent_only" else arm, False, variant, eligibility)
        if ctl is not None:
            ctrl_n += 1
            ctrl_red += ctl.any_red
    return {"cases": n, "baseline_exits": base_exit, "exits": exits, "gated": gate, "red_at_t0": at_t0,
            "gate_detection_rate": round(rate(gate, n), 6), "gate_before_exit": before_exit,
            "gate_before_exit_rate": round(rate(before_exit, base_exit), 6),
            "containment_rate": round(rate(contained, base_exit), 6),
            "median_lead_to_exit_ms": median_or_none(leads_exit),
            "median_lead_to_onset_ms": median_or_none(leads_onset),
            "before_onset": before_onset, "with_onset": onset_n,
            "median_env_after_t0_ms": median_or_none(env_ms), "median_red_ms": median_or_none(reds),
            "median_red_clear_ms": median_or_none(clears), "red_never_cleared": never,
            "uninjected_false_trigger_rate": round(rate(ctrl_red, ctrl_n), 6), "controls": ctrl_n,
            "leads_exit_ms": leads_exit, "leads_onset_ms": leads_onset, "red_ms": reds, "red_clear": clears}


def clean_cases(cases: Sequence[CaseResult], config: str, dt: float = 0.1) -> list[CaseResult]:
    """Cases whose uninjected control (Full, ``config``) never goes Red and whose injected Full run is not
    already Red at t0: every Red there answers the disturbance."""
    out = []
    for c in cases:
        ctl = c.run(config, "full", False)
        r = c.run(config, "full", True)
        if ctl is None or r is None or ctl.any_red or red_at_t0(c, r, dt):
            continue
        out.append(c)
    return out


def clean_summaries(cases: Sequence[CaseResult], configs: Sequence[str]) -> dict[str, tuple[int, dict[str, Any]]]:
    """Per configuration: (number of clean cases, `fi_summary` of the Full arm over them)."""
    out = {}
    for cfg in configs:
        cs = clean_cases(cases, cfg)
        out[cfg] = (len(cs), fi_summary(cs, cfg, "full"))
    return out


def _r3(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def fault_block(cases: Sequence[CaseResult], skipped: Sequence[Skipped]) -> dict[str, Any]:
    """The contract's fault_injection block (primary config, Full arm)."""
    s = fi_summary(cases, PRIMARY_CONFIG, PRIMARY_ARM)
    n = len(cases)
    base_exit = sum(1 for c in cases if (b := c.run(GATE_FREE, "baseline", True)) is not None and b.exited)
    return {"cases": n, "skipped": len(skipped), "by_source": dict(sorted(Counter(c.source for c in cases).items())),
            "baseline_exit_rate": round(rate(base_exit, n), 6), "gate_detection_rate": s["gate_detection_rate"],
            "gate_before_exit_rate": s["gate_before_exit_rate"],
            "median_lead_to_exit_ms": _r3(s["median_lead_to_exit_ms"]),
            "containment_rate": s["containment_rate"],
            "median_red_clear_ms": _r3(s["median_red_clear_ms"]),
            "uninjected_false_trigger_rate": s["uninjected_false_trigger_rate"]}


#: The traced inputs of a report (`write_traces`), beside its index.md: what `gate calibrate` fits on.
TRACES_FILE = "traces.json.gz"


def write_traces(path: Path, cases: Sequence[CaseResult], nominal: Sequence[SceneNominal], tables: Any, corpus: Path,
                 model_id: str, scored_by: str, intent_eval: str, scene_fold: dict[str, int]) -> None:
    """Every case's and scene's trace with the provenance a calibration card needs, self-hashed (gzip JSON)."""
    import gzip
    import json
    import os

    from ..intent.splits import corpus_hash

    split = dict(zip(tables.windows["scene_id"].tolist(), tables.windows["split"].tolist(), strict=True))
    body = {"model": model_id, "scored_by": scored_by, "intent_eval": intent_eval, "corpus_hash": corpus_hash(corpus),
            "scene_split": dict(sorted(split.items())), "scene_fold": dict(sorted(scene_fold.items())),
            "cases": [c.trace for c in cases if c.trace is not None],
            "scenes": [n.trace for n in nominal if n.trace is not None]}
    blob = {"hash": content_hash(json.loads(json.dumps(body))), **body}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with gzip.open(tmp, "wt") as fh:
        json.dump(blob, fh, separators=(",", ":"))
    os.replace(tmp, path)


def read_traces(path: Path) -> dict[str, Any]:
    """`write_traces`'s blob, its hash checked (ValueError naming the file otherwise)."""
    import gzip
    import json

    try:
        with gzip.open(path, "rt") as fh:
            blob = json.load(fh)
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: unreadable traces ({str(exc)[:120]}); rerun intentgate report") from None
    if not isinstance(blob, dict) or content_hash({k: v for k, v in blob.items() if k != "hash"}) != blob.get("hash"):
        raise ValueError(f"{path}: traces edited or damaged (hash mismatch); rerun intentgate report")
    return blob


def operating_block(cases: Sequence[CaseResult], nominal: Sequence[SceneNominal], fold_set: Any, model_id: str,
                    ec: EvalConfig, leads: Sequence[int] = ()) -> dict[str, Any]:
    """`operating.operating_points` over the traced cases and scenes (scene folds from ``fold_set``; without one,
    `intent cv`'s folds over the traced scenes, so the thresholds are still fitted off the scenes they score)."""
    from ..intent.splits import group_folds
    from .operating import operating_points

    ctr = [c.case_trace() for c in cases if c.trace is not None]
    strc = [n.scene_trace() for n in nominal if n.trace is not None]
    if fold_set is not None:
        scene_fold = fold_set.scene_fold
    else:
        scenes = sorted({c.scene_id for c in ctr} | {s.scene_id for s in strc})
        scene_fold = {s: k for k, g in enumerate(group_folds(scenes, "scene")) for s in g} if len(scenes) > 1 else {}
    paper = {c: get_config(c).gate for c in ec.configs}
    return operating_points(ctr, strc, scene_fold, model_id, ec.sweep.grid(), paper, leads=leads)


def round3_verdicts(points: Sequence[dict[str, Any]], main: Any, mfp: dict[str, Any],
                    crit: dict[str, Any], criteria: dict[str, str] | None = None) -> list[dict[str, str]]:
    """B1–B4 (round 3) or, with ``criteria`` `CRITERIA_ROUND4`, C1–C4 (round 4) from the measured values
    (thresholds from the registered file; the held-out point is the registered design's, fitted with the round's
    lead, ``crit["min_lead_cycles"]``, 1 for round 3)."""
    from ..config import PRESET_DESIGNS
    from ..config import get_config as _get

    criteria = CRITERIA_ROUND3 if criteria is None else criteria
    i1, i2, i3, i4 = criteria
    lead = int(crit.get("min_lead_cycles", 1))
    design = crit["b3_design"]
    out: list[dict[str, str]] = []
    fam = None
    try:
        fam = PRESET_DESIGNS.get(design, _get(design).gate.version)
    except KeyError:
        pass
    held = next((p for p in points if p["calibrated_on"] == "train_folds" and p["config"] == fam
                 and p.get("min_lead_cycles", 1) == lead), None)
    if held is None:
        for bid in (i1, i2):
            out.append({"id": bid, "criterion": criteria[bid].format(**crit),
                        "value": f"design {design} not registered or not traced", "verdict": "fail"})
    else:
        n_src = sum(1 for v in held["nominal_sources"].values() if v > 0)
        ok1 = (held["false_triggers_per_min"] <= crit["b1_max_triggers_per_min"]
               and held["nominal_minutes"] >= crit["b1_min_minutes"] and n_src >= crit["b1_min_sources"])
        lo, hi = held["false_triggers_ci"]
        out.append({"id": i1, "criterion": criteria[i1].format(**crit),
                    "value": f"{held['false_triggers_per_min']:.3f}/min (95 % {lo:.3f}–{hi:.3f}; {held['triggers']} "
                             f"triggers in {held['nominal_minutes']:.1f} min from {n_src} sources)",
                    "verdict": "pass" if ok1 else "fail"})
        lo, hi = held["gate_before_exit_ci"]
        ok2 = held["gate_before_exit"] >= crit["b2_min_gate_before_exit"]
        out.append({"id": i2, "criterion": criteria[i2].format(**crit),
                    "value": f"{held['gate_before_exit']:.3f} (95 % {lo:.3f}–{hi:.3f}) of {held['clean_positive']} "
                             f"clean cases", "verdict": "pass" if ok2 else "fail"})
    rows = {(r.config, r.arm): r for r in main.rows}
    b, io, fu = rows.get((design, "baseline")), rows.get((design, "intent_only")), rows.get((design, "full"))
    if b is None or io is None or fu is None:
        out.append({"id": i3, "criterion": criteria[i3].format(**crit),
                    "value": f"design {design} not in the main case", "verdict": "fail"})
    else:
        n = len(main.results[(design, "baseline")])
        ok3 = b.exits == n and io.exits == 0 and fu.exits == 0 and io.repaired and fu.repaired
        out.append({"id": i3, "criterion": criteria[i3].format(**crit),
                    "value": f"Baseline {b.exits}/{n}, Intent Only {io.exits}/{n}, Full {fu.exits}/{n}",
                    "verdict": "pass" if ok3 else "fail"})
    lo, hi = mfp["difference_ci"]
    ok4 = mfp["positive_tracks"] >= crit["b4_min_positive_tracks"]
    out.append({"id": i4, "criterion": criteria[i4].format(**crit),
                "value": f"at FP {mfp['fp']:.3f}: Full {mfp['detection_full']:.3f} vs Geometry Only "
                         f"{mfp['detection_geometry']:.3f}, difference {mfp['difference']:+.3f} (95 % {lo} to {hi}) on "
                         f"{mfp['positive_tracks']} positive tracks", "verdict": "pass" if ok4 else "fail"})
    return out


def _main_case(model: Any, configs: Sequence[str], replays: int) -> Any:
    from ..replay.harness import run_experiment
    from ..scenarios import build_case

    return run_experiment(build_case("main-case"), [get_config(c) for c in configs], model, replays=replays)


def prereg_verdicts(ft: list[dict[str, Any]], cases: Sequence[CaseResult], main: Any, nominal: Sequence[SceneNominal],
                    crit: dict[str, Any], dt: float = 0.1) -> list[dict[str, str]]:
    """A1–A4 from the measured values (thresholds from the registered file)."""
    out = []
    row = next((r for r in ft if r["config"] == PRIMARY_CONFIG and r["variant"] == "full"), None)
    if row is None:
        out.append({"id": "A1", "criterion": CRITERIA["A1"].format(**crit), "value": "no nominal cycles",
                    "verdict": "fail"})
    else:
        ok = row["per_minute"] <= crit["a1_max_triggers_per_min"]
        out.append({"id": "A1", "criterion": CRITERIA["A1"].format(**crit),
                    "value": f"{row['per_minute']:.3f}/min ({row['triggers']} triggers in {row['minutes']:.2f} min)",
                    "verdict": "pass" if ok else "fail"})
    mrow = {(r.config, r.arm): r for r in main.rows}
    m = mrow.get((PRIMARY_CONFIG, "full"))
    main_ok = m is not None and m.gate_after_onset_ms is not None and m.gate_after_onset_ms < 0
    s = fi_summary(cases, PRIMARY_CONFIG, "full", dt=dt)
    fi_ok = s["with_onset"] > 0 and s["before_onset"] == s["with_onset"]
    main_txt = "no gate" if m is None or m.gate_after_onset_ms is None else (
        f"{abs(m.gate_after_onset_ms):.1f} ms {'after' if m.gate_after_onset_ms >= 0 else 'before'} the onset")
    out.append({"id": "A2", "criterion": CRITERIA["A2"].format(**crit),
                "value": f"main case: {main_txt}; fault injection: {s['before_onset']}/{s['with_onset']} cases "
                         f"flag before the onset",
                "verdict": "pass" if (main_ok and fi_ok) else "fail"})
    ref = crit["a3_reference_config"]
    diffs = []
    for (c, arm), r in mrow.items():
        if c not in ("v2a", "v2b"):
            continue  # A3 is about the paper's v2 configurations (a design of ours runs beside them)
        rr = mrow.get((ref, arm))
        if c != ref and rr is not None and (r.exits, r.repaired) != (rr.exits, rr.repaired):
            diffs.append(f"{c}/{arm}: exits {r.exits} repaired {r.repaired} vs {rr.exits}/{rr.repaired}")
    out.append({"id": "A3", "criterion": CRITERIA["A3"].format(**crit),
                "value": "unchanged" if not diffs else "; ".join(diffs), "verdict": "pass" if not diffs else "fail"})
    a4 = {}
    for cfg in ("v1", PRIMARY_CONFIG):
        scs = [c for sc in nominal for c in sc.counts
               if (c.config, c.variant, c.eligibility) == (cfg, "full", "deployed") and c.merge_cycles > 0]
        a4[cfg] = (sum(c.merge_yellow for c in scs), sum(c.merge_red for c in scs), len(scs))
    (y1, r1, n1), (y2, r2, n2) = a4["v1"], a4[PRIMARY_CONFIG]
    out.append({"id": "A4", "criterion": CRITERIA["A4"].format(**crit),
                "value": f"Yellow {y1}/{n1} -> {y2}/{n2} scenes, Red {r1}/{n1} -> {r2}/{n2} scenes "
                         f"(v1 -> {PRIMARY_CONFIG})", "verdict": "descriptive"})
    return out


def compare_models(tables: Any, names: Sequence[str], split: str, ec: EvalConfig, cache: Path,
                   quiet: bool = False, corpus: Path | None = None) -> dict[str, dict[str, Any]]:
    """Anticipation rows (and the fused fit) for other intent models, cached per model id under ``cache``.

    ``gbm`` (no model is shipped) is fitted on ``corpus``'s train split first. ``lm:DIR`` / ``classical:DIR``
    name a model by its adapter / model folder, so several LMs compare in one report.
    """
    import json

    from ..intent import create_model
    from .replay import MemoIntent

    out: dict[str, dict[str, Any]] = {}
    base = get_config(PRIMARY_CONFIG)
    for name in names:
        t = time.perf_counter()
        kind, _, where = name.partition(":")
        kw: dict[str, Any] = {"corpus": str(corpus)} if kind == "gbm" and corpus is not None else {}
        if where:
            if kind not in MODEL_KWARG:
                raise ValueError(f"--compare-models {name!r}: only {', '.join(MODEL_KWARG)} take a folder (NAME:DIR)")
            if not Path(where).is_dir():
                raise FileNotFoundError(f"--compare-models {name!r}: {where} is not a folder")
            kw[MODEL_KWARG[kind]] = Path(where)
        model = MemoIntent(create_model(kind, **kw))
        key = content_hash((model.model_id, tables.config_hash, ec.content_hash(), split))
        path = Path(cache) / "anticipation" / f"{key}.json"
        try:
            blob = json.loads(path.read_text())
            if blob.get("key") == key:
                out[model.model_id] = blob["payload"]
                continue
        except (OSError, ValueError, AttributeError):
            pass
        if not quiet:
            import sys

            print(f"anticipation with {model.model_id} ...", file=sys.stderr)
        tr = track_set(tables.windows, model, "train", ec.sweep.conflict_labels)
        va = track_set(tables.windows, model, "val", ec.sweep.conflict_labels)
        fused = fit_fused(tr, va, base, ec.sweep, ec.fused.lams, ec.fused.weights)
        ts = va if split == "val" else track_set(tables.windows, model, "all", ec.sweep.conflict_labels)
        rows, _ = anticipation_table(ts, base, ec.sweep, ec.variants, ec.eligibilities, fused)
        payload = {"rows": [asdict(r) for r in rows], "fused": asdict(fused), "seconds": time.perf_counter() - t,
                   "model_s": model.seconds}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"key": key, "payload": payload}))
        out[model.model_id] = payload
    return out


def reliability(windows: Any, model: Any, split: str, bins: int = 10) -> dict[str, list[float]]:
    """Confidence-bin reliability of the intent model on the split's windows (for the diagram)."""
    from ..types import LABELS

    w = windows if split == "all" else windows[windows["split"] == split]
    if not len(w):
        return {"conf": [], "acc": [], "count": []}
    z = np.asarray(model.logits(w["record_v1"].tolist()), dtype=np.float64)
    tau = getattr(model, "tau", 1.0) or 1.0
    a = z / tau
    a -= a.max(axis=1, keepdims=True)
    p = np.exp(a)
    p /= p.sum(axis=1, keepdims=True)
    conf, pred = p.max(axis=1), p.argmax(axis=1)
    truth = np.array([LABELS.index(x) for x in w["label"].tolist()])
    edges = np.linspace(0, 1, bins + 1)
    b = np.clip(np.digitize(conf, edges) - 1, 0, bins - 1)
    out: dict[str, list[float]] = {"conf": [], "acc": [], "count": []}
    for i in range(bins):
        m = b == i
        out["conf"].append(float(conf[m].mean()) if m.any() else float("nan"))
        out["acc"].append(float((pred[m] == truth[m]).mean()) if m.any() else float("nan"))
        out["count"].append(float(m.sum()))
    out["ece"] = [float(sum(out["count"][i] / len(w) * abs(out["acc"][i] - out["conf"][i])
                            for i in range(bins) if out["count"][i]))]
    return out


#: Lanes per process of the LM's report (`lockstep`): wide enough that a lockstep batch fills the LM's chunks.
DEFAULT_LOCKSTEP = 32


def run_evaluation(corpus: Path, out: Path, model_name: str = "classical", adapter: str | None = None,
                   split: str = "val", engine: str = "local", workers: int | None = None, data: Path | None = None,
                   main_replays: int = 10, quiet: bool = False, ec: EvalConfig | None = None,
                   max_files: int | None = None, compare: Sequence[str] = (),
                   intent_eval: str = "auto", lockstep: int | None = None) -> Evaluation:
    """Run every experiment of the report; per-case results are cached under ``out/cache``.

    ``intent_eval``: ``out_of_fold`` (every scene of the replays and the nominal set scored by a fold model that
    never saw it: `folds.fit_fold_models`; cheap models only), ``in_sample`` (the model as given), or ``auto``
    (out of fold for the cheap models, else in sample; the heuristic trains on nothing).

    ``lockstep``: lanes per process (`engine.run_local`); None: `DEFAULT_LOCKSTEP` for the LM, else 0 (file by
    file). The results do not depend on it.
    """
    import os

    from ..intent import create_model
    from .replay import MemoIntent

    if split not in ("val", "all"):
        raise ValueError(f"split must be val or all, got {split!r}")
    if engine not in RUNNERS:
        raise ValueError(f"unknown engine {engine!r}; known: {list(RUNNERS)}")
    ec = ec or EvalConfig()
    out = Path(out)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    crit = register(out / "prereg.json", PreregConfig())  # written (or verified) before anything runs
    crit3 = register(out / "prereg_round3.json", Prereg3Config(), CRITERIA_ROUND3)
    crit4 = register(out / "prereg_round4.json", Prereg4Config(), CRITERIA_ROUND4)
    tables = read_corpus(corpus)
    ccfg = CorpusConfig()
    check_config(tables, ccfg)
    root = resolve_data_root(tables, data)
    items = work_items(tables, root)
    if max_files is not None:
        if max_files < 1:
            raise ValueError(f"--max-files must be >= 1, got {max_files} (leave it out to read every file)")
        items = items[:max_files]
    kwargs: tuple[tuple[str, str], ...] = ()
    if adapter is not None:
        if model_name not in MODEL_KWARG:
            raise ValueError(f"--adapter is not used by model {model_name!r}")
        kwargs = ((MODEL_KWARG[model_name], str(adapter)),)
    t = time.perf_counter()
    fit_kw = {"corpus": str(corpus)} if model_name in ("gbm", "gbm+logreg") and adapter is None else {}
    model = MemoIntent(create_model(model_name, **dict(kwargs), **fit_kw))  # gbm / the blend: fitted on train
    timings["model_load_s"] = time.perf_counter() - t
    from ..intent.classical import CHEAP_MODELS

    if intent_eval == "auto":
        intent_eval = "out_of_fold" if model_name in CHEAP_MODELS and adapter is None else "in_sample"
    if intent_eval not in ("out_of_fold", "in_sample"):
        raise ValueError(f"intent_eval must be out_of_fold, in_sample or auto, got {intent_eval!r}")
    fold_set = None
    if intent_eval == "out_of_fold":
        if model_name not in CHEAP_MODELS or adapter is not None:
            raise ValueError(f"out-of-fold evidence fits the cheap models {CHEAP_MODELS} per fold; {model_name!r}"
                             + (" with --adapter" if adapter is not None else "") + " has no fold models here")
        from .folds import fit_fold_models

        t = time.perf_counter()
        fold_set = fit_fold_models(corpus, model_name, out / "cache" / "folds")
        timings["fold_fit_s"] = time.perf_counter() - t
    # anticipation + fused fit (train → weights, val → threshold)
    t = time.perf_counter()
    base = get_config(PRIMARY_CONFIG)
    tr = track_set(tables.windows, model, "train", ec.sweep.conflict_labels)
    va = track_set(tables.windows, model, "val", ec.sweep.conflict_labels)
    fused = fit_fused(tr, va, base, ec.sweep, ec.fused.lams, ec.fused.weights)
    ts = va if split == "val" else track_set(tables.windows, model, "all", ec.sweep.conflict_labels)
    rows, sweeps = anticipation_table(ts, base, ec.sweep, ec.variants, ec.eligibilities, fused)
    rel = reliability(tables.windows, model, "val")
    timings["anticipation_s"] = time.perf_counter() - t
    t = time.perf_counter()
    others = compare_models(tables, [m for m in compare if m != model_name], split, ec, out / "cache", quiet,
                            corpus=corpus)
    others[model.model_id] = {"rows": [asdict(r) for r in rows], "fused": asdict(fused)}
    timings["compare_models_s"] = time.perf_counter() - t
    # replays + open-loop scoring per data file
    specs = run_specs(ec.configs, ec.ablation_config, ec.variants, ec.eligibilities,
                      fused.gate_changes(ec.sweep.yellow_offset))
    gspecs = _gate_specs(ec, fused)
    job = EvalJob(ccfg, ec, model_name, kwargs, model.model_id if fold_set is None else fold_set.model_id,
                  tuple(specs), tuple(gspecs), interactions_by_scene(tables), windows_by_scene(tables),
                  str(out / "cache"),
                  PRIMARY_CONFIG, {} if fold_set is None else fold_set.scene_fold,
                  () if fold_set is None else fold_set.models())
    workers = workers or (1 if model_name == "lm" else (os.cpu_count() or 1))
    if lockstep is None:
        lockstep = DEFAULT_LOCKSTEP if model_name == "lm" else 0
    if lockstep < 0:
        raise ValueError(f"--lockstep must be >= 0, got {lockstep}")
    share = model_name == "lm" and workers > 1 and "INTENTGATE_THREADS" not in os.environ
    if share:  # each pool worker loads its own LM: share the cores between them instead of oversubscribing
        os.environ["INTENTGATE_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))
    t = time.perf_counter()
    try:
        outputs: list[ItemOutput] = RUNNERS[engine](job, items, workers, quiet, lockstep)
    finally:
        if share:
            del os.environ["INTENTGATE_THREADS"]
    timings["replays_s"] = time.perf_counter() - t
    cases = sorted((c for o in outputs for c in o.cases), key=lambda c: c.key)
    skipped = sorted((s for o in outputs for s in o.skipped), key=lambda s: (s.scene_id, s.agent_id, s.t0, s.kind))
    nominal = sorted((n for o in outputs for n in o.nominal), key=lambda n: n.scene_id)
    scene_items = {n.scene_id: (r, it) for (r, it), o in zip(items, outputs, strict=True) for n in o.nominal}
    listed = {(i.scene_id, i.agent_id, i.kind, round(i.t0, 3)) for i in tables.interactions}
    seen = {(c.scene_id, c.agent_id, c.kind) for c in cases} | {(s.scene_id, s.agent_id, s.kind) for s in skipped}
    for sid, aid, kind, t0 in sorted(listed):  # nothing dropped silently
        if (sid, aid, kind) not in seen:
            src = next((i.source for i in tables.interactions if i.scene_id == sid), "")
            skipped.append(Skipped(src, sid, aid, kind, t0, "scene not re-read (its file is unreadable or unlisted)"))
    t = time.perf_counter()
    main_cfgs = list(ec.configs)
    for design in (crit3["b3_design"], crit4["b3_design"]):
        if design in config_names() and design not in main_cfgs:
            main_cfgs.append(design)
    main = _main_case(model.model, main_cfgs, main_replays)  # unwrapped: its latencies are real compute
    timings["main_case_s"] = time.perf_counter() - t
    ft = false_trigger_rows(nominal)
    verdicts = prereg_verdicts(ft, cases, main, nominal, crit)
    key = content_hash((model.model_id, tables.config_hash, ec.content_hash(), split))
    verdicts = keep_failures(out / "prereg_ledger.json", key, verdicts)
    timings["items_cpu_s"] = sum(o.seconds for o in outputs)
    timings["items_replay_s"] = sum(o.replay_s for o in outputs)
    timings["items_model_s"] = sum(o.model_s for o in outputs)
    timings["total_s"] = time.perf_counter() - t_all
    cache = {"from_cache": sum(o.from_cache for o in outputs),
             "recomputed_corrupt": sum(o.recomputed_corrupt for o in outputs),
             "model_calls": model.calls, "model_hits": model.hits}
    chash = content_hash((ec.content_hash(), *(s.cfg.content_hash() for s in specs),
                          *(g.cfg.content_hash() for g in gspecs)))
    ev = Evaluation(model.model_id, chash, split, engine, ft, rows, sweeps, fault_block(cases, skipped), verdicts,
                    cases, skipped, nominal, fused, main, rel, timings,
                    [(o.item, o.error) for o in outputs if o.error], cache, scene_items, str(root))
    ev.extra.update(eval_config_hash=ec.content_hash(), model=model, compare=others,
                    interactions=interactions_by_scene(tables),
                    configs=ec.configs, variants=ec.variants, eligibilities=ec.eligibilities,
                    injection=f"{ec.injection.offset_m():.2f} m toward the interaction side for "
                              f"{ec.injection.duration_s} s from {ec.injection.delay_frames} frame(s) after t0")
    # per-cycle compute from the main case's unmemoised Full replays (fault-injection runs share a
    # StepMemo, so their recorded durations are lookups, not compute)
    t = time.perf_counter()
    ev.extra["evaluation"] = {"intent": intent_eval, "folds": 0 if fold_set is None else len(fold_set.paths),
                              "scenes": len({c.scene_id for c in cases} | {n.scene_id for n in nominal})}
    ev.extra["operating"] = operating_block(cases, nominal, fold_set, ev.model_id if fold_set is None
                                            else fold_set.model_id, ec, leads=(int(crit4["min_lead_cycles"]),))
    write_traces(out / TRACES_FILE, cases, nominal, tables, corpus, model.model_id,
                 ev.model_id if fold_set is None else fold_set.model_id, intent_eval,
                 {} if fold_set is None else fold_set.scene_fold)
    from .anticipation import matched_fp, oof_track_set

    ts_all = oof_track_set(tables.windows, fold_set.paths, ec.sweep.conflict_labels) if fold_set is not None else \
        track_set(tables.windows, model, "all", ec.sweep.conflict_labels)
    ev.extra["matched_fp"] = [matched_fp(ts_all, base, ec.sweep, ev.model_id if fold_set is None
                                         else fold_set.model_id)]
    ev.extra["prereg_round3"] = keep_failures(out / "prereg_ledger.json", key + ":round3", round3_verdicts(
        ev.extra["operating"]["points"], main, ev.extra["matched_fp"][0], crit3))
    ev.extra["prereg_round4"] = keep_failures(out / "prereg_ledger.json", key + ":round4", round3_verdicts(
        ev.extra["operating"]["points"], main, ev.extra["matched_fp"][0], crit4, CRITERIA_ROUND4))
    timings["operating_s"] = time.perf_counter() - t
    full_runs = main.results.get((PRIMARY_CONFIG, "full"), ())
    ev.extra["stats_median_compute_ms"] = statistics.median(
        [ms for r in full_runs for ms in r.compute_ms] or [0.0])
    return ev
