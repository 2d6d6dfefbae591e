"""`intentgate replay` and `intentgate bench gate`.

Model trust: a model that fails to load, or fails its load check (a short batch of probe records must
give finite ``(n, 5)`` logits), fails the command. During the run a model failure (exception or invalid
logits) makes that cycle fall back to the geometry-only cue, as the layer must never stop; those
fallbacks are counted per (config, arm) in the table, the JSON rows and a warning line, and the run
fails (rc 1, after writing its outputs) when any row's fallback rate exceeds ``--max-fallback-rate``
(default `DEFAULT_MAX_FALLBACK_RATE`; ``--strict-model``: any fallback fails).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ExperimentConfig, config_names, get_config, load_config_file, resolve_config
from ..intent import IntentModel
from ..scenarios import Case, build_case, case_names
from .harness import ARMS, Experiment, format_table, run_experiment, write_json_atomic

#: Most replays per (config, arm): decisions are deterministic, so more only repeats them.
MAX_REPLAYS = 1000
#: Configurations a case replays by default: the paper's three and ours (docs/spec.md §9, rounds 3 and 4).
MAIN_CONFIGS: tuple[str, ...] = ("v1", "v2a", "v2b", "xg1", "xg2")
#: Default ceiling of the share of intent calls per (config, arm) that may fall back (model failures).
DEFAULT_MAX_FALLBACK_RATE = 0.05


class ModelCheckError(ValueError):
    """The intent model could not be loaded or failed its load check."""


def _one_line(exc: BaseException) -> str:
    """``Type: first line of the message``, without ANSI colour codes, at most 300 characters."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:300]


def _default_model_name() -> str:
    """The LM when its shipped adapter exists, else the kinematic heuristic (said on stderr)."""
    try:
        from ..intent import lm
    except ImportError as exc:  # only a missing optional extra falls back; any other error is raised
        print(f"model: heuristic (the LM extra is not installed: {_one_line(exc)})", file=sys.stderr)
        return "heuristic"
    if lm.default_adapter_path() is not None:
        return "lm"
    print("model: heuristic (no default LM adapter shipped)", file=sys.stderr)
    return "heuristic"


def _probe_records(cfgs: Sequence[ExperimentConfig]) -> list[str]:
    from ..forecast import forecast
    from ..serialize import serialize
    from ..types import AgentDescriptor, EgoState

    ego = EgoState(25.0, 0.0, 0.0)
    agents = (AgentDescriptor("probe-1", 30.0, 3.4, 45.0, 180.0, "oncoming", False, "pre"),
              AgentDescriptor("probe-2", 20.0, 0.1, 0.5, 0.0, "ego", False, "pre"))
    return [serialize(a, ego, forecast(a, ego, c.forecast), c.serializer) for c in cfgs for a in agents]


def _make_model(name: str, adapter: str | None, cfgs: Sequence[ExperimentConfig]) -> IntentModel:
    """Create the model and run its load check; any failure raises `ModelCheckError` (no fallback)."""
    from ..intent import create_model

    if adapter is not None and name != "lm":
        raise ValueError(f"--adapter is for --model lm, not {name!r}")
    try:
        model = create_model("lm", adapter=adapter) if name == "lm" else create_model(name)
    except KeyError:
        raise
    except Exception as exc:  # noqa: BLE001 - every load failure fails the command, with one line
        raise ModelCheckError(f"intent model {name!r} could not be loaded: {_one_line(exc)}") from None
    recs = _probe_records(cfgs)
    try:
        z = np.asarray(model.logits(recs), dtype=np.float64)
    except Exception as exc:  # noqa: BLE001
        raise ModelCheckError(f"intent model {model.model_id} failed its load check: {_one_line(exc)}") from None
    if z.shape != (len(recs), 5) or not np.isfinite(z).all():
        raise ModelCheckError(f"intent model {model.model_id} failed its load check: logits of shape {z.shape}"
                              f"{'' if z.shape != (len(recs), 5) else ' with non-finite values'} for "
                              f"{len(recs)} probe records (corrupt weights?)")
    return model


class CountingModel:
    """An `IntentModel` proxy that counts calls and failures (exception or invalid logits)."""

    def __init__(self, model: IntentModel) -> None:
        self.inner = model
        self.model_id = model.model_id
        self.calls = 0
        self.failures: Counter[str] = Counter()
        self.example: dict[str, str] = {}

    @property
    def tau(self) -> float:
        return float(getattr(self.inner, "tau", 1.0))

    def logits(self, records: Sequence[str]) -> np.ndarray:
        self.calls += 1
        try:
            z = self.inner.logits(records)
        except Exception as exc:
            self.failures["model_error"] += 1
            self.example.setdefault("model_error", _one_line(exc))
            raise
        try:
            arr = np.asarray(z, dtype=np.float64)
            ok = arr.shape == (len(records), 5) and bool(np.isfinite(arr).all())
        except (TypeError, ValueError):
            ok = False
        if not ok:
            self.failures["invalid"] += 1
            self.example.setdefault("invalid", "logits of the wrong shape or non-finite")
        return z

    def snapshot(self) -> tuple[int, int]:
        return self.calls, sum(self.failures.values())


def _check_out_path(flag: str, value: str | None, want_dir: bool) -> None:
    """Clear errors for an output path of the wrong kind, before anything runs."""
    if value is None:
        return
    p = Path(value)
    if want_dir and p.exists() and not p.is_dir():
        raise ValueError(f"{flag} {p} is a file; give a folder")
    if not want_dir and p.is_dir():
        raise ValueError(f"{flag} {p} is a folder; give a file path")
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"{flag} {p}: {parent} is a file")
            break


def _fallback_rows(exp: Any, marks: list[tuple[int, int]]) -> list[dict[str, Any]]:
    """Per table row: model calls, fallbacks and rate (from the counter snapshots after each row)."""
    out, prev = [], (0, 0)
    for cur in marks:
        calls, fails = cur[0] - prev[0], cur[1] - prev[1]
        out.append({"model_calls": calls, "model_fallbacks": fails,
                    "model_fallback_rate": round(fails / calls, 4) if calls else 0.0})
        prev = cur
    return out


def _table_with_fallbacks(table: str, exp: Any, fb: list[dict[str, Any]]) -> str:
    lines = table.split("\n")
    keys = [f"{r.config:<5} {r.arm:<14} " for r in exp.rows]
    idx = [next((i for i, ln in enumerate(lines) if ln.startswith(k)), None) for k in keys]
    if len(fb) == len(keys) and all(i is not None for i in idx) and len(set(idx)) == len(idx):
        head = min(i for i in idx if i is not None) - 1
        lines[head] += "  model fb"
        for i, f in zip(idx, fb, strict=True):
            if i is not None:
                lines[i] += f"  {f['model_fallbacks']}/{f['model_calls']}" if f["model_calls"] else "  -"
        return "\n".join(lines)
    extra = [f"{r.config}/{r.arm}: {f['model_fallbacks']}/{f['model_calls']}"
             for r, f in zip(exp.rows, fb, strict=False)]
    return table + "\nmodel fallbacks (failed intent calls / calls): " + ", ".join(extra)


def cmd_replay(args: argparse.Namespace) -> int:
    report = None
    given = [x for x in (args.case and "a case name", args.descriptors and "--descriptors",
                         args.corpus_case and "--corpus-case") if x]
    if len(given) > 1:
        raise ValueError(f"give one of a case name, --descriptors FILE or --corpus-case KEY, not {' and '.join(given)}")
    if args.corpus_case and not args.corpus:
        raise ValueError("--corpus-case needs --corpus DIR (the corpus the report ran on)")
    if args.control and not args.corpus_case:
        raise ValueError("--control replays a corpus case's uninjected control: give --corpus-case")
    if not 1 <= args.replays <= MAX_REPLAYS:
        raise ValueError(f"--replays must be between 1 and {MAX_REPLAYS}, got {args.replays}")
    max_rate = 0.0 if args.strict_model else args.max_fallback_rate
    if not 0.0 <= max_rate <= 1.0:
        raise ValueError(f"--max-fallback-rate must lie in [0, 1], got {args.max_fallback_rate}")
    _check_out_path("--json", args.json, want_dir=False)
    _check_out_path("--out", args.out, want_dir=True)
    _check_out_path("--log-dir", args.log_dir, want_dir=True)
    if args.descriptors:
        from .descriptor_file import load_descriptor_case_report

        case, report = load_descriptor_case_report(Path(args.descriptors))
        print(report.summary(), file=sys.stderr)
        if report.problems:
            print(f"intentgate: warning: {args.descriptors}: {report.problems} descriptor problem(s), see the "
                  f"counts above (the JSON's 'descriptors' holds them all)", file=sys.stderr)
    elif args.corpus_case:
        from ..evaluate.corpus import load_corpus_case

        case = load_corpus_case(Path(args.corpus), args.corpus_case, Path(args.data) if args.data else None,
                                args.control)
        print(f"corpus case {args.corpus_case}{' (uninjected control)' if args.control else ''}: {case.name}, "
              f"{len(case.frames)} frames", file=sys.stderr)
    elif args.case:
        case = build_case(args.case)
    else:
        raise ValueError("give a case name (e.g. main-case), --descriptors FILE or --corpus-case KEY")
    names = args.config or (list(MAIN_CONFIGS) if not args.descriptors else ["v2b"])
    cfgs = [resolve_config(n) for n in names]
    arms = args.arm or list(ARMS)
    for a in arms:
        if a not in ARMS:
            raise ValueError(f"unknown arm {a!r}; known: {ARMS}")
    if args.video and not args.out:
        raise ValueError("--video needs --out (the gated video is written to OUT/gated.mp4)")
    if args.video and not Path(args.video).is_file():
        raise FileNotFoundError(f"video not found: {args.video}")
    model_name = args.model or _default_model_name()
    model = CountingModel(_make_model(model_name, args.adapter, cfgs))
    print(f"model: {model.model_id} (tau={model.tau:.3f})", file=sys.stderr)
    for n in names:
        if n.endswith(".json"):  # a derived config serves the model it was calibrated for, and only that one
            load_config_file(n, model.model_id)
    out = Path(args.out) if args.out else None
    log_dir = (out / "logs") if out else (Path(args.log_dir) if args.log_dir else None)
    marks: list[tuple[int, int]] = []

    with ReplayProgress(len(cfgs), len(arms), args.replays, disable=args.quiet) as bar:
        def _progress(name: str) -> None:
            done, _, total = name.rpartition(" ")[2].partition("/")
            if done == total:  # the last replay of a (config, arm) block: the block's fallback counts end here
                marks.append(model.snapshot())
            bar.done(name)

        exp = run_experiment(case, cfgs, model, replays=args.replays, arms=arms,  # type: ignore[arg-type]
                             realtime=args.realtime, log_dir=log_dir, progress=_progress)
    fb = _fallback_rows(exp, marks)
    print(describe_anchors(_table_with_fallbacks(format_table(exp), exp, fb), exp))
    worst = max(fb, key=lambda f: f["model_fallback_rate"], default=None)
    total = sum(f["model_fallbacks"] for f in fb)
    if total:
        why = "; ".join(f"{k} x{n} ({model.example.get(k, '')})" for k, n in model.failures.most_common())
        print(f"intentgate: warning: {total} of {sum(f['model_calls'] for f in fb)} intent calls failed and fell "
              f"back to the geometry-only cue: {why}", file=sys.stderr)
    failed = worst is not None and worst["model_fallback_rate"] > max_rate
    if args.json:
        res = exp.to_json()
        for row, f in zip(res.get("rows", []), fb, strict=False):
            row.update(f)
        res["model_check"] = {"max_fallback_rate": max_rate, "passed": not failed}
        if report is not None:
            res["descriptors"] = report.to_json()
        write_json_atomic(Path(args.json), res)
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
    if failed and worst is not None:
        i = fb.index(worst)
        print(f"intentgate replay: error: the intent model fell back on {worst['model_fallbacks']} of "
              f"{worst['model_calls']} calls ({worst['model_fallback_rate']:.1%}) in {exp.rows[i].config}/"
              f"{exp.rows[i].arm}, above --max-fallback-rate {max_rate:g}", file=sys.stderr)
        return 1
    return 0


class ReplayProgress:
    """tqdm bar on stderr over configs × arms × replays, advanced by `run_experiment`'s ``progress`` hook.

    The hook fires after every replay, so a long LM replay moves the bar replay by replay (and the ETA with it).
    """

    def __init__(self, n_configs: int, n_arms: int, replays: int, disable: bool = False) -> None:
        from tqdm.auto import tqdm

        self.replays = replays
        self.bar = tqdm(total=n_configs * n_arms * replays, desc=f"replay {n_configs} cfg x {n_arms} arms",
                        unit="replay", file=sys.stderr, disable=True if disable else None, leave=False)

    def done(self, label: str) -> None:
        self.bar.update(1)
        self.bar.set_postfix_str(f"done {label}", refresh=True)

    def __enter__(self) -> ReplayProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


def describe_anchors(table: str, exp: Experiment) -> str:
    r"""The outcome table with its anchors line spelled out when the case has no detected interaction.

    >>> from intentgate.replay.harness import Anchors, Experiment
    >>> exp = Experiment("clip", "heuristic", Anchors(None, None, None), (), {})
    >>> describe_anchors("scenario clip\nanchors: t0 None s | x", exp).splitlines()[1][:60]
    'anchors: no interaction detected (no vehicle passed the ego '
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
    p.add_argument("--corpus-case", default=None,
                   help="replay one fault-injection case of `intentgate report` rebuilt from --corpus: "
                        "SOURCE/SCENE/AGENT[@T0] or the report's key SCENE|AGENT|KIND|T0_MS (default: not set)")
    p.add_argument("--corpus", default=None, help="corpus folder of --corpus-case (default: not set)")
    p.add_argument("--data", default=None, help="data root the corpus was built from (default: found)")
    p.add_argument("--control", action="store_true", help="with --corpus-case: its uninjected control")
    p.add_argument("--config", action="append", help=f"config preset (repeatable): {', '.join(config_names())}, "
                                                     "or a config file from `intentgate gate calibrate` "
                                                     "(default: v1, v2a, v2b, xg1, xg2; v2b with --descriptors)")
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
    p.add_argument("--max-fallback-rate", type=float, default=DEFAULT_MAX_FALLBACK_RATE,
                   help="fail (rc 1) when the intent model fails on more than this share of its calls in any "
                        "(config, arm); those cycles use the geometry-only cue (default: %(default)s)")
    p.add_argument("--strict-model", action="store_true",
                   help="fail on any intent-model fallback (same as --max-fallback-rate 0) (default: %(default)s)")
    p.set_defaults(func=cmd_replay)


def register_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gate", help="gate arithmetic: per-cycle vs vectorized (cycles/s and ratio)")
    p.add_argument("--cycles", type=int, default=200_000, help="length of the synthetic log (default: %(default)s)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats, median reported (default: %(default)s)")
    p.add_argument("--config", default="v2b", help="config preset whose gate is timed (default: %(default)s)")
    p.add_argument("--json", help="write the result JSON here (default: not written)")

    def run(args: argparse.Namespace) -> int:
        from ..bench import bench_gate

        _check_out_path("--json", args.json, want_dir=False)

        res = bench_gate(args.cycles, args.repeats, get_config(args.config).gate)
        print(res.pretty())
        if args.json:
            write_json_atomic(Path(args.json), res.to_json())
        return 0

    p.set_defaults(func=run)
