"""`intentgate replay` and `intentgate bench gate`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..config import config_names, get_config
from ..scenarios import build_case, case_names
from .harness import ARMS, format_table, run_experiment, write_json_atomic


def _default_model_name() -> str:
    """The LM when its shipped adapter exists, else the kinematic heuristic."""
    try:
        from ..intent import lm  # noqa: F401

        if lm.default_adapter_path() is not None:
            return "lm"
    except Exception:  # noqa: BLE001 - the LM extra is optional
        pass
    return "heuristic"


def _make_model(name: str, adapter: str | None):
    from ..intent import create_model

    if name == "lm":
        return create_model("lm", adapter=adapter)
    return create_model(name)


def cmd_replay(args: argparse.Namespace) -> int:
    if args.descriptors:
        from .descriptors import load_descriptor_case

        case = load_descriptor_case(Path(args.descriptors))
    elif args.case:
        case = build_case(args.case)
    else:
        raise ValueError("give a case name (e.g. main-case) or --descriptors FILE")
    names = args.config or (["v1", "v2a", "v2b"] if not args.descriptors else ["v2b"])
    cfgs = [get_config(n) for n in names]
    arms = args.arm or list(ARMS)
    for a in arms:
        if a not in ARMS:
            raise ValueError(f"unknown arm {a!r}; known: {ARMS}")
    model_name = args.model or _default_model_name()
    model = _make_model(model_name, args.adapter)
    print(f"model: {model.model_id} (tau={getattr(model, 'tau', 1.0):.3f})", file=sys.stderr)
    out = Path(args.out) if args.out else None
    log_dir = (out / "logs") if out else (Path(args.log_dir) if args.log_dir else None)
    exp = run_experiment(case, cfgs, model, replays=args.replays, arms=arms, realtime=args.realtime,
                         log_dir=log_dir)
    print(format_table(exp))
    if args.json:
        write_json_atomic(Path(args.json), exp.to_json())
    if out is not None:
        from ..viz import plot_birdseye, plot_timeline

        th = {c.name: (c.gate.theta_on, c.gate.theta_off) for c in cfgs}
        tl = plot_timeline(exp, [c.name for c in cfgs if (c.name, "full") in exp.results], out /
                           "timeline.png", cfgs[0].planner.dt, th)
        paths = [tl]
        if all(a in arms for a in ("baseline", "full")):
            perceived = tuple((f.t, f.lane_center_offset) for f in case.frames)
            paths.append(plot_birdseye(exp, cfgs[-1].name, out / "birdseye.png",
                                       cfgs[-1].envelope.half_width, 2 * case.lane_half_width,
                                       speed=case.ego_speed, perceived=perceived))
        print("figures: " + ", ".join(str(p) for p in paths), file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a built-in case or a descriptors file through every arm",
                       description="Replay Baseline / Envelope Only / Intent Only / Full arms x configs x N "
                                   "replays; print the outcome table (paper Table I).")
    p.add_argument("case", nargs="?", help=f"built-in case: {', '.join(case_names())}")
    p.add_argument("--descriptors", help="descriptors.jsonl from `intentgate perceive` (video replay)")
    p.add_argument("--config", action="append", help=f"config preset (repeatable): {', '.join(config_names())}")
    p.add_argument("--arm", action="append", help=f"arm (repeatable): {', '.join(ARMS)}")
    p.add_argument("--replays", type=int, default=10, help="replays per (config, arm) (default 10)")
    p.add_argument("--model", help="intent model name (default: lm if its adapter exists, else heuristic)")
    p.add_argument("--adapter", help="LoRA adapter directory for --model lm")
    p.add_argument("--realtime", action="store_true",
                   help="live mode: an intent call past its budget falls back to geometry_only")
    p.add_argument("--json", help="write the result JSON here")
    p.add_argument("--out", help="directory for figures (timeline.png, birdseye.png) and cycle logs")
    p.add_argument("--log-dir", help="directory for per-cycle JSONL logs (default OUT/logs)")
    p.set_defaults(func=cmd_replay)


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gate", help="gate arithmetic: per-cycle vs vectorized (cycles/s and ratio)")
    p.add_argument("--cycles", type=int, default=200_000, help="length of the synthetic log")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats (median reported)")
    p.add_argument("--config", default="v2b")
    p.add_argument("--json", help="write the result JSON here")

    def run(args: argparse.Namespace) -> int:
        from ..bench import bench_gate

        res = bench_gate(args.cycles, args.repeats, get_config(args.config).gate)
        print(res.pretty())
        if args.json:
            write_json_atomic(Path(args.json), res.to_json())
        return 0

    p.set_defaults(func=run)
