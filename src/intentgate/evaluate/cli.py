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
    p.add_argument("--data", default=None, help="data root the corpus was built from (default: found)")
    p.add_argument("--main-replays", type=int, default=10, help="replays of the main case (docs/spec.md §8: 10)")
    p.add_argument("--compare-models", default="classical,gbm,heuristic",
                   help="comma-separated intent models whose anticipation rows are added: lm, classical, "
                        "gbm (fitted on the corpus), heuristic (default: %(default)s)")
    p.add_argument("--max-files", type=int, default=None, help="only the first N data files (a quick look)")
    p.add_argument("--out", required=True, help="report folder (index.md, index.html, cache/)")
    p.add_argument("--json", default=None, help="write the contract JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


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
                            compare=tuple(m for m in args.compare_models.split(",") if m))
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
