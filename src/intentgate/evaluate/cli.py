"""``intentgate report``: the evidence engine's one command (docs/spec.md §8–§10)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="fault-injection replays, false triggers, anticipation, ablation, "
                                      "preregistered verdicts: one report")
    p.add_argument("--corpus", required=True, help="corpus folder (intentgate corpus build)")
    p.add_argument("--model", default="classical", help="intent model: lm, classical (default), heuristic")
    p.add_argument("--adapter", default=None, help="adapter / model folder for lm or classical")
    p.add_argument("--split", default="val", choices=("val", "all"), help="tracks of the anticipation tables")
    p.add_argument("--engine", default="local", choices=("local", "ray"),
                   help="fault-injection replays in a local process pool or as Ray tasks (default: %(default)s)")
    p.add_argument("--workers", type=int, default=None, help="processes / Ray CPUs (default: all cores; lm: 1)")
    p.add_argument("--lockstep", type=int, default=None,
                   help="lanes per process: that many data files stepped together, their intent records scored "
                        "in one batch per lockstep (evaluate/lockstep.py; same results as 0, file by file) "
                        "(default: 32 for lm, else 0)")
    p.add_argument("--data", default=None, help="data root the corpus was built from (default: found)")
    p.add_argument("--main-replays", type=int, default=10, help="replays of the main case (docs/spec.md §8: 10)")
    p.add_argument("--compare-models", default="classical,gbm,heuristic",
                   help="comma-separated intent models whose anticipation rows are added: lm, classical, "
                        "gbm (fitted on the corpus), heuristic; lm:DIR / classical:DIR name an adapter / model "
                        "folder, so several LMs compare in one report (default: %(default)s)")
    p.add_argument("--intent-eval", default="auto", choices=("auto", "out_of_fold", "in_sample"),
                   help="out_of_fold: every scene scored by a model fitted on the other scene folds (intent cv's 5 "
                        "folds; cheap models); auto: out_of_fold for classical / gbm / gbm+logreg without --adapter, "
                        "else in_sample (default: %(default)s)")
    p.add_argument("--max-files", type=int, default=None, help="only the first N data files (a quick look)")
    p.add_argument("--out", required=True, help="report folder (index.md, index.html, cache/)")
    p.add_argument("--json", default=None, help="write the contract JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    g = sub.add_parser("gate", help="the gate's operating point: calibrate a design on a report's training scenes")
    gsub = g.add_subparsers(dest="gate_command", metavar="GATE", required=True)
    c = gsub.add_parser("calibrate", help="fit a design's thresholds (and weights) on the training scenes of a "
                                          "report's traces by the written rule; write a derived, hashed config file")
    c.add_argument("--report", required=True, help="report folder (intentgate report --out) holding traces.json.gz")
    c.add_argument("--design", default="excursion",
                   help="design to fit: excursion, v2b, veto_post, fused_lift, geo_d (default: %(default)s)")
    c.add_argument("--scenes", default="train", choices=("train", "all"),
                   help="scenes the rule sees: the corpus's train split, or every traced scene")
    c.add_argument("--max-fp", type=float, default=None, help="false triggers per minute the rule allows "
                                                                 "(default: 0.5, the B1 bound)")
    c.add_argument("--min-lead", type=int, default=1,
                   help="a clean case counts as gated when its first Red leads the Baseline's exit by at least this "
                        "many cycles (round 3: 1; round 4: 2) (default: %(default)s)")
    c.add_argument("--name", default=None, help="name of the derived config (default: DESIGN@MODEL-HASH)")
    c.add_argument("--out", required=True, help="config file to write (.json)")
    c.set_defaults(func=_calibrate)
    s = gsub.add_parser("select", help="the round-3 design rule: fit every design on the train-split scenes of "
                                       "each report (one per model) and name the winner")
    s.add_argument("--report", action="append", required=True,
                   help="report folder holding traces.json.gz; give it once per model (classical, gbm+logreg)")
    s.add_argument("--round", type=int, default=3, choices=(3, 4),
                   help="which preregistered rule: 3 (gate before the exit) or 4 (at least 2 cycles before it) "
                        "(default: %(default)s)")
    s.add_argument("--json", default=None, help="write the rule's table and winner here")
    s.set_defaults(func=_select)


def _run(args: argparse.Namespace) -> int:
    from ..replay.harness import write_json_atomic
    from .prereg import PreregError
    from .report import write_report
    from .run import run_evaluation

    t = time.perf_counter()
    try:
        ev = run_evaluation(Path(args.corpus), Path(args.out), args.model, args.adapter, args.split, args.engine,
                            args.workers, Path(args.data) if args.data else None, args.main_replays, args.quiet,
                            max_files=args.max_files,
                            compare=tuple(m for m in args.compare_models.split(",") if m),
                            intent_eval=args.intent_eval, lockstep=args.lockstep)
    except PreregError as exc:
        print(f"intentgate: error: {exc}", file=sys.stderr)
        return 3
    paths = write_report(ev, Path(args.out))
    contract = ev.contract()
    if args.json:
        write_json_atomic(Path(args.json), contract)
    fi = contract["fault_injection"]
    print(f"report: {paths['md']} and {paths['html']} ({time.perf_counter() - t:.1f} s, model {ev.model_id})")
    print(f"fault injection: {fi['cases']} cases ({fi['skipped']} skipped) from {len(fi['by_source'])} sources; "
          f"Baseline exits {fi['baseline_exit_rate']:.1%}, gate {fi['gate_detection_rate']:.1%}, "
          f"contained {fi['containment_rate']:.1%}")
    for v in contract["prereg"]:
        print(f"{v['id']} {v['verdict']:<11} {v['value']}")
    print(json.dumps(fi))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    import math

    from ..config import ConfigFileError, get_config, write_config_file
    from .operating import DESIGNS, GATE_FIT_FIELDS, MAX_FP_PER_MIN, RULE, fit_traces
    from .run import TRACES_FILE, read_traces

    max_fp = MAX_FP_PER_MIN if args.max_fp is None else args.max_fp
    if not math.isfinite(max_fp) or max_fp < 0:
        print(f"intentgate: error: --max-fp must be a finite number >= 0, got {args.max_fp}", file=sys.stderr)
        return 2
    if args.design not in DESIGNS:
        print(f"intentgate: error: unknown design {args.design!r}; known: {sorted(DESIGNS)}", file=sys.stderr)
        return 2
    if not str(args.out).endswith(".json"):
        print("intentgate: error: --out must name a .json file", file=sys.stderr)
        return 2
    if args.min_lead < 1:
        print(f"intentgate: error: --min-lead must be at least 1 cycle, got {args.min_lead}", file=sys.stderr)
        return 2
    try:
        blob = read_traces(Path(args.report) / TRACES_FILE)
    except ValueError as exc:
        print(f"intentgate: error: {exc}", file=sys.stderr)
        return 2
    try:
        f, fit_on = fit_traces(blob, args.design, args.scenes, max_fp, args.min_lead)
    except ValueError as exc:
        print(f"intentgate: error: {args.report}: {exc}", file=sys.stderr)
        return 2
    d = DESIGNS[args.design]
    parent = get_config("v2b")
    name = args.name or f"{args.design}@{blob['model']}"
    cfg = parent.with_gate(**{k: getattr(f.gate, k) for k in GATE_FIT_FIELDS})
    import dataclasses

    cfg = dataclasses.replace(cfg, name=name)
    card = {"parent": "v2b", "parent_hash": parent.content_hash(), "design": args.design,
            "design_description": d.description, "model": blob["model"], "scored_by": blob["scored_by"],
            "intent_eval": blob["intent_eval"], "corpus_hash": blob["corpus_hash"], "traces_hash": blob["hash"],
            "rule": RULE.format(max_fp_per_min=max_fp), "min_lead_cycles": args.min_lead, "scenes": args.scenes,
            "fit_scenes": len(fit_on),
            "within_bound": f.within_bound,
            "fit": {"false_triggers_per_min": round(f.train.false_triggers_per_min, 4),
                    "nominal_minutes": f.train.nominal_minutes, "clean_positive": f.train.clean_positive,
                    "gate_before_exit": round(f.train.gate_before_exit, 4)}}
    try:
        out = write_config_file(Path(args.out), cfg, card)
    except ConfigFileError as exc:
        print(f"intentgate: error: {exc}", file=sys.stderr)
        return 2
    print(f"calibrated {args.design} on {len(fit_on)} {args.scenes} scenes of {blob['model']}: theta_on "
          f"{f.gate.theta_on:g}, lambda {f.gate.lam:g}, w {f.gate.fused_weight:g}, min c {f.gate.min_confidence:g}, "
          f"excursion {f.gate.excursion_rate:g} m/s, hold {f.gate.red_hold_cycles}; "
          f"{f.train.false_triggers_per_min:.3f} false triggers/min on {f.train.nominal_minutes:.1f} min, gate before "
          f"exit {f.train.gate_before_exit:.3f} of {f.train.clean_positive} clean cases"
          + ("" if f.within_bound else f" (no point within {max_fp}/min)"))
    print(f"wrote {args.out} (config {out['config_hash']}, file {out['hash']})")
    return 0


def _select(args: argparse.Namespace) -> int:
    from ..replay.harness import write_json_atomic
    from .config import Prereg3Config, Prereg4Config
    from .operating import DESIGN_PARSIMONY, choose_design, fit_traces
    from .run import TRACES_FILE, read_traces

    blobs = {}
    for rep in args.report:
        try:
            blob = read_traces(Path(rep) / TRACES_FILE)
        except ValueError as exc:
            print(f"intentgate: error: {exc}", file=sys.stderr)
            return 2
        if blob["model"] in blobs:
            print(f"intentgate: error: two reports of model {blob['model']}; give one per model", file=sys.stderr)
            return 2
        blobs[blob["model"]] = blob
    corpora = {b["corpus_hash"] for b in blobs.values()}
    if len(corpora) > 1:
        print(f"intentgate: error: the reports were run on different corpora ({sorted(corpora)})", file=sys.stderr)
        return 2
    reg: Prereg3Config | Prereg4Config = Prereg3Config() if args.round == 3 else Prereg4Config()
    lead = getattr(reg, "min_lead_cycles", 1)
    fits = {d: {m: fit_traces(b, d, "train", min_lead=lead)[0] for m, b in blobs.items()} for d in DESIGN_PARSIMONY}
    choice = choose_design(fits)
    table = choice.table()
    for row in table:
        per = "  ".join(f"{m} {row[m]['false_triggers_per_min']:.3f}/min det {row[m]['gate_before_exit']:.3f}"
                        for m in blobs)
        print(f"{row['design']:<11} {'qualifies' if row['qualifies'] else 'no':<9} "
              f"{'WINNER' if row['winner'] else '':<6} {per}")
    print(f"winner: {choice.winner} (round {args.round}, registered as {reg.b3_design}; rule: {reg.design_rule})")
    if args.json:
        write_json_atomic(Path(args.json), {
            "round": args.round, "rule": reg.design_rule, f"prereg_round{args.round}_hash": reg.content_hash(),
            "min_lead_cycles": lead, "registers_as": reg.b3_design,
            "winner": choice.winner, "qualified": list(choice.qualified), "designs": table,
            "reports": {m: {"traces_hash": b["hash"], "corpus_hash": b["corpus_hash"], "scored_by": b["scored_by"],
                            "intent_eval": b["intent_eval"]} for m, b in blobs.items()}})
    return 0


def register_bench(sub: argparse._SubParsersAction) -> None:
    b = sub.add_parser("evidence", help="the report's per-file work file by file vs in lockstep: records/s of "
                                        "each, their ratio, identical results (evaluate/lockbench.py)")
    b.add_argument("--corpus", required=True, help="corpus folder (intentgate corpus build)")
    b.add_argument("--data", default=None, help="data root the corpus was built from (default: found)")
    b.add_argument("--model", default="lm", help="intent model (default: %(default)s, the default adapter)")
    b.add_argument("--adapter", default=None, help="adapter / model folder for lm or classical")
    b.add_argument("--files", type=int, default=6, help="data files, spread over the corpus (default: %(default)s)")
    b.add_argument("--lockstep", type=int, default=32, help="lanes of the lockstep path (default: %(default)s)")
    b.add_argument("--json", default=None, help="write the figures here")
    b.set_defaults(func=_bench_evidence)


def _bench_evidence(args: argparse.Namespace) -> int:
    from .lockbench import bench_evidence, pretty

    if args.files < 1 or args.lockstep < 1:
        raise ValueError(f"--files and --lockstep must be >= 1, got {args.files} and {args.lockstep}")
    res = bench_evidence(Path(args.corpus), Path(args.data) if args.data else None, args.model, args.adapter,
                         args.files, args.lockstep)
    print(pretty(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0 if res["identical"] else 1
