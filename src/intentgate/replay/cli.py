"""`intentgate replay` and `intentgate bench gate`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..config import ExperimentConfig, config_names, get_config
from ..scenarios import Case, build_case, case_names
from .harness import ARMS, Experiment, format_table, run_experiment, write_json_atomic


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
    if args.video and not args.out:
        raise ValueError("--video needs --out (the gated video is written to OUT/gated.mp4)")
    if args.video and not Path(args.video).is_file():
        raise FileNotFoundError(f"video not found: {args.video}")
    model_name = args.model or _default_model_name()
    model = _make_model(model_name, args.adapter)
    print(f"model: {model.model_id} (tau={getattr(model, 'tau', 1.0):.3f})", file=sys.stderr)
    out = Path(args.out) if args.out else None
    log_dir = (out / "logs") if out else (Path(args.log_dir) if args.log_dir else None)
    with ReplayProgress(len(cfgs), len(arms), args.replays, disable=args.quiet) as bar:
        exp = run_experiment(case, cfgs, model, replays=args.replays, arms=arms, realtime=args.realtime,
                             log_dir=log_dir, progress=bar.done)
    print(describe_anchors(format_table(exp), exp))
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
        if args.video:
            paths.append(_gated_video(exp, cfgs[-1], case, Path(args.video), out / "gated.mp4"))
        print("figures: " + ", ".join(str(p) for p in paths), file=sys.stderr)
    return 0


class ReplayProgress:
    """tqdm bar on stderr over configs × arms × replays, advanced by `run_experiment`'s ``progress`` hook.

    The hook fires after each (config, arm) block of ``replays`` replays; the bar advances by the block.
    """

    def __init__(self, n_configs: int, n_arms: int, replays: int, disable: bool = False) -> None:
        from tqdm.auto import tqdm

        self.replays = replays
        self.bar = tqdm(total=n_configs * n_arms * replays, desc=f"replay {n_configs} cfg x {n_arms} arms",
                        unit="replay", file=sys.stderr, disable=True if disable else None, leave=False)

    def done(self, label: str) -> None:
        self.bar.update(self.replays)
        self.bar.set_postfix_str(f"done {label}", refresh=True)

    def __enter__(self) -> ReplayProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def describe_anchors(table: str, exp: Experiment) -> str:
    """The outcome table with its anchors line spelled out when the case has no detected interaction.

    >>> from intentgate.replay.harness import Anchors, Experiment
    >>> exp = Experiment("clip", "heuristic", Anchors(None, None, None), (), {})
    >>> describe_anchors("scenario clip\nanchors: t0 None s | x", exp).splitlines()[1][:60]
    'anchors: no interaction detected (no vehicle passed the ego pl'
    """
    a = exp.anchors
    if a.t0_s is not None:
        return table
    onset = (f"drift onset {a.drift_onset_s:.2f} s" if a.drift_onset_s is not None
             else "no drift onset (the Baseline offset never exceeds 1.0 m for 5 frames)")
    exit_ = (f"corridor exit {a.corridor_exit_s:.2f} s" if a.corridor_exit_s is not None
             else "no corridor exit (the Baseline stays in the corridor)")
    line = ("anchors: no interaction detected (no vehicle passed the ego plane), so no t0 and no latency "
            f"after t0 | {onset} | {exit_}")
    return "\n".join(line if ln.startswith("anchors:") else ln for ln in table.splitlines())


def _gated_video(exp: Experiment, cfg: ExperimentConfig, case: Case, video: Path, dest: Path) -> Path:
    """``video`` with the Full arm's per-cycle gate state (G/Y/R banner, s̄) drawn on, as H.264."""
    from ..perception.video import overlay_gate_state

    runs = exp.results.get((cfg.name, "full")) or exp.results.get((cfg.name, "intent_only"))
    if not runs:
        raise ValueError("--video needs a gated arm (full or intent_only) in --arm")
    r = runs[0]
    return overlay_gate_state(video, dest, r.risk, r.s_bar, cfg.planner.dt,
                              theta=(cfg.gate.theta_on, cfg.gate.theta_off), label=f"{cfg.name} {r.arm}",
                              t_offset=0.0, n_frames=len(case.frames))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a built-in case or a descriptors file through every arm",
                       description="Replay Baseline / Envelope Only / Intent Only / Full arms x configs x N "
                                   "replays; print the outcome table (paper Table I).")
    p.add_argument("case", nargs="?", help=f"built-in case: {', '.join(case_names())} (omit with --descriptors)")
    p.add_argument("--descriptors",
                   help="descriptors.jsonl from `intentgate perceive` (video replay; default: none, replay CASE)")
    p.add_argument("--config", action="append", help=f"config preset (repeatable): {', '.join(config_names())} "
                                                     "(default: v1, v2a, v2b; v2b with --descriptors)")
    p.add_argument("--arm", action="append", help=f"arm (repeatable): {', '.join(ARMS)} (default: all four)")
    p.add_argument("--replays", type=int, default=10, help="replays per (config, arm) (default: %(default)s)")
    p.add_argument("--model", help="intent model name (default: lm if its adapter exists, else heuristic)")
    p.add_argument("--adapter", help="LoRA adapter directory for --model lm (default: the shipped adapter)")
    p.add_argument("--realtime", action="store_true",
                   help="live mode: an intent call past its 60 ms budget falls back to geometry_only "
                        "(docs/spec.md §10.4)")
    p.add_argument("--json", help="write the result JSON here (default: not written)")
    p.add_argument("--out", help="directory for figures (timeline.png, birdseye.png) and cycle logs "
                                 "(default: no figures)")
    p.add_argument("--video", help="replayed clip (e.g. perc/annotated.mp4): write OUT/gated.mp4 with the "
                                   "gate state drawn on each frame (default: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    p.add_argument("--log-dir", help="directory for per-cycle JSONL logs (default: OUT/logs with --out, else none)")
    p.set_defaults(func=cmd_replay)


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gate", help="gate arithmetic: per-cycle vs vectorized (cycles/s and ratio)")
    p.add_argument("--cycles", type=int, default=200_000, help="length of the synthetic log (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats, median reported (default: %(default)s)")
    p.add_argument("--config", default="v2b", help="config preset whose gate is timed (default: %(default)s)")
    p.add_argument("--json", help="write the result JSON here (default: not written)")

    def run(args: argparse.Namespace) -> int:
        from ..bench import bench_gate

        res = bench_gate(args.cycles, args.repeats, get_config(args.config).gate)
        print(res.pretty())
        if args.json:
            write_json_atomic(Path(args.json), res.to_json())
        return 0

    p.set_defaults(func=run)
