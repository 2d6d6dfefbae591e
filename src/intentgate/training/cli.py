"""``intentgate intent {train,export,calibrate,eval,cv,classical}`` and ``intentgate bench intent``.

The intent command group fits, calibrates and evaluates the models of `intentgate.intent` with this
package's training and cross-validation; ``bench intent`` times the LM's forward pass and, for one cycle,
the whole decision layer (`intentgate.replay.harness.cycle_compute_ms`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import SerializerConfig
from ..intent import create_model
from ..intent.calibration import (
    DegenerateFitError,
    calibration_checks,
    evaluate_logits,
    fit_temperature,
    reliability_diagram,
)
from ..intent.classical import (
    ClassicalConfig,
    ClassicalIntentModel,
    cheap_configs,
    cheap_spec,
    default_classical_path,
    fit_on_corpus,
)
from ..intent.fastpath import INT8_ACTIVATIONS
from ..intent.lm import LMIntentModel, LMOptions, default_adapter_path, encode_records, read_adapter_meta
from ..intent.lmconfig import TEACHER_KINDS, TRAIN_PRESETS, TrainConfig
from ..intent.splits import corpus_file, corpus_hash, load_split
from ..replay.harness import cycle_compute_ms
from ..serialize import serialize
from ..types import LABELS, AgentDescriptor, EgoState
from .cv import HeldOut, blend_heldout, cv_rows, grouped_cv_heldout, paired_accuracy, scene_composition, score
from .lm_cv import lm_cv_rows, lm_heldout
from .train import best_checkpoint, export_checkpoint, train, update_adapter_meta

#: Seconds per optimizer step of `intent train` (batch 16, SmolLM2-135M) measured on the project's
#: 2-core CPU: 300 steps took about 27 min.
TRAIN_S_PER_STEP_2CORE = 5.4


def register(subparsers: Any) -> None:
    tc = TrainConfig()
    p = subparsers.add_parser("intent", help="train, calibrate and evaluate the intent model",
                              description="Intent model: LoRA training, temperature calibration, evaluation "
                                          "and the classical comparison model (docs/spec.md §4).")
    sub = p.add_subparsers(dest="intent_command", metavar="ACTION", required=True)

    minutes = tc.max_steps * TRAIN_S_PER_STEP_2CORE / 60
    t = sub.add_parser("train", help="LoRA fine-tuning on the corpus train split",
                       description=f"LoRA fine-tuning of the LM intent module on the corpus train split, then τ "
                                   f"fitted on val. Default {tc.max_steps} steps of batch {tc.batch_size}: about "
                                   f"{minutes:.0f} min on a 2-core CPU ({TRAIN_S_PER_STEP_2CORE} s/step); "
                                   "`--max-steps 5` is a one-minute smoke run. Checkpoints every "
                                   f"{tc.checkpoint_every} steps; a rerun resumes.")
    t.add_argument("--corpus", required=True, help="corpus directory (windows.parquet)")
    t.add_argument("--out", required=True, help="adapter output directory")
    t.add_argument("--base", default=None,
                   help="local Hugging Face causal-LM directory (default: the embedded SmolLM2-135M)")
    t.add_argument("--max-steps", type=int, default=None, help=f"optimizer steps (default: {tc.max_steps})")
    t.add_argument("--batch-size", type=int, default=None, help=f"records per step (default: {tc.batch_size})")
    t.add_argument("--lr", type=float, default=None, help=f"peak learning rate (default: {tc.learning_rate})")
    t.add_argument("--max-train-windows", type=int, default=None,
                   help="subsample the train split to N windows (default: all)")
    t.add_argument("--preset", default="v1", choices=("v1", "v3", "v4", "v5"),
                   help="v1: record_v1 + the v1 prompt; v3: compact record_v3 + its prompt; v4: record_v4 (v3 + "
                        "the derived crossing time) + the v3 prompt; v5: record_v5 (v4 + the past-acceleration "
                        "rates; a corpus built with them) + the v3 prompt (default: %(default)s)")
    t.add_argument("--record-column", default=None,
                   help="record_v1 … record_v5 (default: the preset's, "
                        f"{tc.record_column} for v1)")
    t.add_argument("--seed", type=int, default=None, help=f"data order, LoRA init, dropout (default: {tc.seed})")
    t.add_argument("--warmup-steps", type=int, default=None, help=f"LR warm-up steps (default: {tc.warmup_steps})")
    t.add_argument("--lora-layers", type=int, default=None,
                   help=f"LoRA on the top N decoder layers only, 0 = all (default: {tc.lora_layers})")
    t.add_argument("--target-modules", default=None,
                   help="comma-separated projections that get LoRA, e.g. q_proj,k_proj,v_proj,o_proj,gate_proj,"
                        f"up_proj,down_proj (default: {','.join(tc.target_modules)})")
    t.add_argument("--base-layers", type=int, default=None,
                   help="keep only the bottom N decoder layers of the base, 0 = all; N/L of the compute per "
                        f"token at train and inference time (default: {tc.base_layers})")
    t.add_argument("--jitter", type=float, default=None,
                   help="train-time Gaussian noise on the numeric fields of compact records, in multiples of "
                        f"serialize.JITTER_SD (a few printed steps), 0 = none (default: {tc.jitter})")
    t.add_argument("--mirror", type=float, default=None,
                   help="probability that a sampled compact record is reflected left for right "
                        "(serialize.mirror_record; the label rule is symmetric, traffic is not: 0.5 cost "
                        f"fast8's recipe 0.028 val accuracy, README), 0 = never (default: {tc.mirror})")
    t.add_argument("--ema", type=float, default=None,
                   help="decay of an exponential moving average of the LoRA weights; the adapter, val "
                        f"evaluations and the best checkpoint use the average, 0 = off (default: {tc.ema})")
    t.add_argument("--distill", type=float, default=None,
                   help="weight of the teacher's soft targets (--teacher) in the loss, in [0, 1] (out-of-fold "
                        "over the train split's scenes, temperature-scaled; distill.teacher_targets), 0 = hard labels "
                        f"only (default: {tc.distill})")
    t.add_argument("--teacher", choices=TEACHER_KINDS, default=None,
                   help="the distillation teacher: gradient boosting, or the geometric mean of gradient boosting's "
                        f"and logistic regression's probabilities (needs --distill > 0; default: {tc.teacher})")
    t.add_argument("--relabel", action="store_true", default=None,
                   help="the teacher scores each jittered or mirrored record itself (with the fold models that "
                        "did not see its window) instead of handing it the original window's target (needs "
                        "--distill and --jitter or --mirror; default: off)")
    t.add_argument("--class-weighting", default=None, choices=("none", "sqrt_inv"),
                   help="loss weight of each window by its label: none, or ∝ 1/sqrt(label frequency in the train "
                        "split), mean 1 (train.class_weights; default: the preset's, "
                        f"{tc.class_weighting} for v1, none for v3/v4)")
    t.add_argument("--checkpoint-every", type=int, default=None,
                   help=f"steps between resumable checkpoints (default: {tc.checkpoint_every})")
    t.add_argument("--holdout-scenes", type=float, default=None,
                   help="early stopping: hold this fraction of each source's train scenes out of training, evaluate "
                        "on them every --eval-every steps (default 100; --eval-windows of their windows, default "
                        "600) and ship the checkpoint with the lowest held-out loss; the val split is never "
                        "looked at (default: 0, none)")
    t.add_argument("--patience", type=int, default=None,
                   help="with --holdout-scenes: stop after this many evaluations without a lower held-out loss "
                        "(default: 0, run to --max-steps)")
    t.add_argument("--eval-every", type=int, default=0,
                   help="steps between val-loss lines in train_log.jsonl, 0 = none (default: %(default)s)")
    t.add_argument("--eval-windows", type=int, default=0,
                   help="val windows per evaluation, 0 = all (default: %(default)s)")
    t.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: $INTENTGATE_THREADS or 2); two trainings side by side on 2 cores "
                        "want 1 each: with 2 each they ran 5-7x slower here (oversubscribed)")
    t.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints")
    t.add_argument("--no-calibrate", action="store_true", help="skip τ fitting on val after training")
    t.add_argument("--json", default=None, help="write the calibration metrics JSON here (default: not written)")
    t.set_defaults(func=cmd_train)

    x = sub.add_parser("export", help="write an adapter from a training checkpoint (e.g. out/checkpoints/best)",
                       description="Write a loadable adapter from a training checkpoint (its best or latest).")
    x.add_argument("--checkpoint", required=True, help="checkpoint dir, or a training --out dir (its best/latest)")
    x.add_argument("--out", required=True, help="adapter output directory")
    x.add_argument("--corpus", default=None,
                   help="the corpus it was trained on, checked against its hash (default: not checked)")
    x.add_argument("--base", default=None, help="base model directory (default: the one the checkpoint names)")
    x.set_defaults(func=cmd_export)

    c = sub.add_parser("calibrate", help="fit τ on the val split, store it with the adapter")
    c.add_argument("--adapter", required=True, help="adapter directory (from `intent train` or `intent export`)")
    c.add_argument("--corpus", required=True, help="corpus directory")
    c.add_argument("--base", default=None, help="base model directory (default: the one the adapter names)")
    c.add_argument("--max-windows", type=int, default=0, help="subsample val (0: all)")
    c.add_argument("--runtime", action="append", default=None, choices=("torch", "ort", "ort-int8"),
                   help="runtime(s) to fit τ for, side by side (default: torch and ort-int8)")
    c.add_argument("--int8-activations", default=None, choices=INT8_ACTIVATIONS,
                   help="switch the adapter's int8 graph before fitting: per_token (one activation scale per "
                        "token; what new adapters get) or per_call (quantize_dynamic, the mode of adapters "
                        "without the field); default: keep the adapter's")
    c.set_defaults(func=cmd_calibrate)

    e = sub.add_parser("eval", help="accuracy, ECE, NLL, per-label accuracy and confusion on a split")
    e.add_argument("--adapter", action="append", default=None,
                   help="LM adapter dir (default: the shipped default); repeatable with as many `--model lm`, "
                        "the k-th adapter for the k-th lm")
    e.add_argument("--model", action="append", default=None,
                   help="registered intent model, repeatable for a side-by-side table: lm (default), gbm, "
                        "classical, gbm+logreg (their blend, fitted now on the corpus train split), heuristic; a "
                        "cheap model as NAME@COLUMN reads that record column, fitted now (e.g. gbm@record_v5: the "
                        "v5 records, with the past-acceleration rates)")
    e.add_argument("--classical", default=None, help="classical model dir (default: the shipped logreg)")
    e.add_argument("--gbm", default=None, help="saved gbm dir (default: fitted now on the corpus train split)")
    e.add_argument("--runtime", default="auto", choices=("auto", "torch", "ort", "ort-int8"),
                   help="LM runtime (auto: ONNX Runtime int8 on CPU)")
    e.add_argument("--corpus", required=True, help="corpus directory")
    e.add_argument("--split", default="val", choices=("val", "train", "all"), help="split to score")
    e.add_argument("--base", default=None, help="base model directory (default: the one the adapter names)")
    e.add_argument("--max-windows", type=int, default=0, help="subsample the split (0: all)")
    e.add_argument("--json", default=None, help="write the metrics JSON here")
    e.add_argument("--png", default=None, help="write a reliability diagram here")
    e.set_defaults(func=cmd_eval)

    v = sub.add_parser("cv", help="grouped cross-validation (by scene, or leave one dataset out) of the cheap "
                                  "models and, with --model lm, of an adapter's training recipe (hours)")
    v.add_argument("--corpus", required=True, help="corpus directory")
    v.add_argument("--model", action="append", default=None, type=_cv_model,
                   help="repeatable (default: gbm and classical); gbm+logreg blends the two on the same folds; "
                        "lm retrains --adapter's recipe on every fold; a cheap model as NAME@COLUMN reads that "
                        "record column (e.g. gbm@record_v5) and is paired with NAME")
    v.add_argument("--adapter", action="append", default=None,
                   help="lm: adapter whose training config each fold trains (default: the shipped adapter); "
                        "repeatable, one --out each: the recipes are compared on the same folds")
    v.add_argument("--out", action="append", default=None,
                   help="lm: run directory (one resumable fold{k}/ each; required, one per --adapter)")
    v.add_argument("--workers", type=int, default=2, help="lm: folds trained at once (default: %(default)s)")
    v.add_argument("--threads", type=int, default=1, help="lm: torch threads per fold (default: %(default)s)")
    v.add_argument("--max-steps", type=int, default=None, help="lm: override the recipe's steps (new config hash)")
    v.add_argument("--base", default=None, help="lm: base model directory (default: the one the adapter names)")
    v.add_argument("--runtime", default="auto", choices=("auto", "torch", "ort", "ort-int8"),
                   help="lm: runtime that scores the held-out windows (auto: ONNX Runtime int8 on CPU)")
    v.add_argument("--by", default="scene", choices=("scene", "source"), help="group folds by scene or by dataset")
    v.add_argument("--folds", type=int, default=5, help="scene folds (by scene)")
    v.add_argument("--combined", action="store_true",
                   help="lm: also score each recipe combined with each cheap model (the mean of their "
                        "log-probabilities, as gbm+logreg blends its members; rows LM&CHEAP) and pair it with the "
                        "cheap model alone: what the LM adds to it")
    v.add_argument("--json", default=None, help="write the CV metrics JSON here")
    v.add_argument("--png", default=None, help="bar chart of per-fold accuracy")
    v.set_defaults(func=cmd_cv)

    k = sub.add_parser("classical", help="fit the classical comparison model (train split, τ on val)")
    k.add_argument("--corpus", required=True, help="corpus directory")
    k.add_argument("--out", required=True, help="model output directory")
    k.add_argument("--kind", default="logreg", choices=("logreg", "hgb"), help="logreg or gradient boosting")
    k.add_argument("--class-weight", default="none", choices=("none", "balanced"), help="class weighting")
    k.add_argument("--record-column", default="record_v1", help="corpus record column")
    k.add_argument("--json", default=None, help="write the metrics JSON here")
    k.set_defaults(func=cmd_classical)


def register_bench(bench_subparsers: Any) -> None:
    b = bench_subparsers.add_parser("intent", help="intent forward latency: batched+cached vs naive",
                                    description="LM intent forward latency per cycle: batched + KV-cached "
                                                "prefix vs one naive forward per agent; medians and ratio.")
    b.add_argument("--adapter", default=None, help="adapter directory (default: the shipped adapter)")
    b.add_argument("--base", default=None, help="base model directory (default: the one the adapter names)")
    b.add_argument("--calls", type=int, default=200, help="timed calls (default: %(default)s)")
    b.add_argument("--agents", type=int, default=4, help="agents per call, one cycle (default: %(default)s)")
    b.add_argument("--naive-calls", type=int, default=30, help="calls of the naive baseline (default: %(default)s)")
    b.add_argument("--corpus", default=None, help="draw records from this corpus (default: synthetic)")
    b.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"), help="torch dtype of the LM")
    b.add_argument("--int8", action="store_true", help="torch dynamic int8 (runtime torch only)")
    b.add_argument("--runtime", default="auto", choices=("auto", "torch", "ort", "ort-int8"),
                   help="auto: ONNX Runtime int8 on CPU (exported once, cached), torch where that fails")
    b.add_argument("--json", default=None, help="write the benchmark JSON here")
    b.set_defaults(func=cmd_bench)


# -- helpers -----------------------------------------------------------------------------------
def _subsample(split: Any, n: int, seed: int = 0) -> Any:
    if n < 0:
        raise ValueError(f"--max-windows must be >= 0 (0: all), got {n}")
    if not n or len(split.records) <= n:
        return split
    idx = np.sort(np.random.default_rng(seed).choice(len(split.records), n, replace=False))
    return split.subset(idx)


def _dump(obj: dict[str, Any], path: str | None) -> None:
    """Write the full JSON to ``path`` (stdout gets the human summary instead)."""
    if "confusion" in obj:
        obj = obj | {"confusion_axes": {"rows": "true label", "columns": "predicted label", "order": list(LABELS)}}
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(obj, indent=1) + "\n")
        print(f"wrote {path}")


def format_metrics(m: dict[str, Any]) -> str:
    """Human summary of an evaluation: one headline, a per-label table, the labelled confusion matrix.

    >>> z = {"model": "heuristic", "split": "val", "n": 3, "accuracy": 2 / 3, "ece": 0.1, "nll": 0.9, "tau": 1.0,
    ...      "per_label": {k: {"n": 1 if k in ("pass", "block", "yield") else 0, "accuracy": 1.0} for k in LABELS},
    ...      "confusion": [[1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0] * 5, [0, 0, 0, 0, 1], [0] * 5]}
    >>> print(format_metrics(z).splitlines()[0])
    heuristic on val (3 windows): accuracy 0.667  ECE 0.100  NLL 0.900  τ 1.000
    """
    head = (f"{m['model']} on {m.get('split', '?')} ({m['n']} windows): accuracy {m['accuracy']:.3f}  "
            f"ECE {m['ece']:.3f}  NLL {m['nll']:.3f}  τ {m['tau']:.3f}")
    lines = [head]
    if "nll_at_tau1" in m:
        lines.append(f"at τ = 1: NLL {m['nll_at_tau1']:.3f}" + (f"  ECE {m['ece_at_tau1']:.3f}"
                                                                 if "ece_at_tau1" in m else ""))
    conf = m.get("confusion")
    if conf:
        w = max(9, *(len(x) for x in LABELS)) + 1
        lines.append("")
        corner = "true / predicted"
        lines.append(f"{corner:<{w + 8}}" + "".join(f"{x:>{w}}" for x in LABELS) + f"{'n':>7}{'acc':>7}")
        for lab, row in zip(LABELS, conf, strict=True):
            pl = m.get("per_label", {}).get(lab, {})
            acc = pl.get("accuracy", float("nan"))
            acc_s = "-" if acc != acc else f"{acc:.2f}"
            lines.append(f"{lab:<{w + 8}}" + "".join(f"{v:>{w}}" for v in row) + f"{pl.get('n', sum(row)):>7}"
                         f"{acc_s:>7}")
    return "\n".join(lines)


def summary_line(name: str, m: dict[str, Any]) -> str:
    """One line: accuracy and NLL beside ECE (ECE alone rewards a near-uniform model)."""
    extra = ""
    if m.get("ece_floor") is not None:
        extra = f" (floor {m['ece_floor']:.3f}"
        extra += f", scene-crossfit {m['ece_crossfit']:.3f})" if m.get("ece_crossfit") is not None else ")"
    return (f"{name}: accuracy {m['accuracy']:.3f}  NLL {m['nll']:.4f}  ECE {m['ece']:.4f}{extra}  "
            f"tau {m['tau']:.3f}  (n={m['n']})")


def _calibrate_adapter(adapter: Path, corpus: str, base: str | None, max_windows: int,
                       runtimes: Sequence[str] = ("torch", "ort-int8")) -> dict[str, Any]:
    """Fit τ on val for each runtime (fp torch, int8 ONNX, ...); store them; metrics side by side.

    The adapter's ``tau``/``metrics`` are the first runtime's; ``tau_by_runtime`` and
    ``metrics_by_runtime`` hold every runtime's (the model picks the τ of the runtime it runs).
    """
    import sys


    meta = read_adapter_meta(adapter)
    col = meta["config"]["record_column"]
    val = _subsample(load_split(corpus, "val", col), max_windows)
    if len(val.records) == 0:
        raise ValueError(f"corpus {corpus}: the val split is empty")
    c_hash = corpus_hash(corpus)
    taus: dict[str, float] = dict(meta.get("tau_by_runtime") or {})
    by_rt: dict[str, Any] = dict(meta.get("metrics_by_runtime") or {})
    first: dict[str, Any] | None = None
    model_id = ""
    for rt in runtimes:
        model = LMIntentModel(adapter=adapter, base=base, options=LMOptions(runtime=rt))
        if model.runtime != rt:
            print(f"intentgate: runtime {rt} unavailable ({model.fallback_reason}); skipped", file=sys.stderr)
            continue
        z = score(model, val.records)
        fit = fit_temperature(z, val.labels)
        m = evaluate_logits(z, val.labels, fit.tau)
        m1 = evaluate_logits(z, val.labels, 1.0)
        metrics = m.to_dict() | {"split": "val", "nll_at_tau1": fit.nll_at_1, "ece_at_tau1": m1.ece,
                                 "accuracy_at_tau1": m1.accuracy, "corpus_hash": c_hash, "runtime": rt}
        taus[rt], by_rt[rt] = fit.tau, metrics
        print(summary_line(f"{adapter.name} [{rt}]", metrics), file=sys.stderr)
        if first is None:
            first, model_id = metrics, model.model_id
            reliability_diagram(z, val.labels, fit.tau, adapter / "reliability.png",
                                title=f"{adapter.name} [{rt}]: τ={fit.tau:.3f} ECE={m.ece:.3f} acc={m.accuracy:.3f}")
    if first is None:
        raise ValueError(f"none of the runtimes {list(runtimes)} could run")
    update_adapter_meta(adapter, tau=taus[first["runtime"]], metrics=first, tau_by_runtime=taus,
                        metrics_by_runtime=by_rt)
    return {"model": model_id, "adapter": str(adapter)} | first | {
        "by_runtime": {rt: {k: v[k] for k in ("accuracy", "nll", "ece", "tau")} for rt, v in by_rt.items()}}


# -- commands ----------------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace) -> int:
    changes: dict[str, Any] = {}
    for arg, name in (("max_steps", "max_steps"), ("batch_size", "batch_size"), ("lr", "learning_rate"),
                      ("max_train_windows", "max_train_windows"), ("record_column", "record_column"),
                      ("seed", "seed"), ("warmup_steps", "warmup_steps"), ("checkpoint_every", "checkpoint_every"),
                      ("lora_layers", "lora_layers"), ("base_layers", "base_layers"), ("jitter", "jitter"),
                      ("ema", "ema"), ("mirror", "mirror"), ("distill", "distill"), ("teacher", "teacher"),
                      ("relabel", "relabel"), ("class_weighting", "class_weighting")):
        v = getattr(args, arg)
        if v is not None:
            changes[name] = v
    if args.target_modules:
        changes["target_modules"] = tuple(m.strip() for m in args.target_modules.split(",") if m.strip())
    if args.base is not None:
        changes["base"] = Path(args.base).name if Path(args.base).is_dir() else args.base
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        os.environ["INTENTGATE_THREADS"] = str(args.threads)  # read by train() and the calibration runtimes
    if args.holdout_scenes:
        changes["holdout_scenes"] = args.holdout_scenes
        if args.eval_every:
            changes["holdout_every"] = args.eval_every
        if args.eval_windows:
            changes["holdout_windows"] = args.eval_windows
    if args.patience is not None:
        changes["patience"] = args.patience
    cfg = dataclasses.replace(TRAIN_PRESETS[args.preset], **changes)
    res = train(cfg, args.corpus, args.out, base=args.base, resume=not args.no_resume, eval_every=args.eval_every,
                eval_windows=args.eval_windows)
    print(f"intentgate: trained {res.steps} steps ({res.s_per_step:.2f} s/step, resumed from {res.resumed_from})"
          f", final loss {res.final_loss:.4f} → {res.out}")
    if res.complete and not args.no_calibrate:
        try:
            _dump(_calibrate_adapter(Path(args.out), args.corpus, args.base, 0, ("torch",)), None)
        except DegenerateFitError as exc:  # the adapter is trained; its τ fit is refused, not reported
            import sys

            print(f"intentgate: adapter written but not calibrated: {exc}", file=sys.stderr)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    ck = Path(args.checkpoint)
    if not (ck / "state.json").is_file():
        found = best_checkpoint(ck)
        if found is None:
            raise FileNotFoundError(f"{ck}: not a checkpoint and holds no checkpoints/")
        ck = found
    out = export_checkpoint(ck, args.out, args.corpus, base=args.base)
    print(f"intentgate: exported {ck} → {out}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    if args.int8_activations:
        update_adapter_meta(Path(args.adapter), int8_activations=args.int8_activations)
    _dump(_calibrate_adapter(Path(args.adapter), args.corpus, args.base, args.max_windows,
                             args.runtime or ("torch", "ort-int8")), None)
    return 0


def _make_model(name: str, args: argparse.Namespace, adapter: str | None = None) -> tuple[Any, str, str]:
    """``(model, where it came from, record column it reads)`` for one ``--model`` of `cmd_eval`."""
    if name == "lm":
        path = Path(adapter) if adapter else (default_adapter_path() if args.base is None else None)
        if path is None and args.base is None:
            raise FileNotFoundError("no adapter given and no default adapter shipped; pass --adapter")
        col = read_adapter_meta(path)["config"]["record_column"] if path else "record_v1"
        model = create_model("lm", adapter=path, base=args.base, runtime=getattr(args, "runtime", "auto"))
        return model, str(path) if path else "none", col
    if "@" in name:  # a cheap model on another record column, fitted now on the corpus train split

        kind, _ = cheap_spec(name)
        members = cheap_configs(name)
        col = members[0].record_column
        m = create_model(kind, corpus=args.corpus, record_column=col) if kind != "classical" else \
            fit_on_corpus(args.corpus, members[0], name="classical")[0]
        return m, f"fitted on the train split of {args.corpus}", col
    if name in ("classical", "gbm"):
        given = args.classical if name == "classical" else args.gbm
        if name == "gbm":
            m = create_model("gbm", path=given) if given else create_model("gbm", corpus=args.corpus)
            col = m.config.record_column  # type: ignore[attr-defined]
            return m, str(given) if given else f"fitted on the train split of {args.corpus}", col
        path = Path(given) if given else default_classical_path()
        if path is None:
            raise FileNotFoundError("no classical model given or shipped; fit one with `intent classical`")
        m = ClassicalIntentModel.load(path)
        return m, str(path), m.config.record_column
    if name == "gbm+logreg":
        m = create_model(name, corpus=args.corpus)
        return m, f"fitted on the train split of {args.corpus}", m.record_column  # type: ignore[attr-defined]
    return create_model(name), "none", "record_v1"


#: Per-label LM accuracies the paper reports (yield, merge), printed beside ours.
PAPER_PER_LABEL = {"yield": 0.05, "merge": 0.23}


def cmd_eval(args: argparse.Namespace) -> int:
    import sys


    kinds = args.model or ["lm"]
    given = list(args.adapter or [])
    n_lm = kinds.count("lm")
    if len(given) > 1 and len(given) != n_lm:
        raise ValueError(f"{len(given)} --adapter for {n_lm} --model lm: give one adapter, or one per lm")
    lm_adapters = iter(given if len(given) > 1 else (given or [None]) * n_lm)  # one adapter serves every lm
    jobs = [(k, next(lm_adapters) if k == "lm" else None) for k in kinds]
    # one row per model; several LMs are told apart by their adapter directory's name
    names = [lm_row_name(a) if k == "lm" and n_lm > 1 else k for k, a in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"two models of this eval would have the same name: {names}")
    rows = []
    held: list[HeldOut] = []
    for name, (kind, adapter_arg) in zip(names, jobs, strict=True):
        model, adapter, col = _make_model(kind, args, adapter_arg)
        split = _subsample(load_split(args.corpus, args.split, col), args.max_windows)
        z = score(model, split.records)
        held.append(HeldOut((args.split,), z, split.labels, split.scenes))
        m = evaluate_logits(z, split.labels, model.tau)
        out = {"model": model.model_id, "adapter": adapter} | m.to_dict() | {"split": args.split} | \
            calibration_checks(z, split.labels, model.tau, split.scenes) | scene_composition(split.scenes)
        if kind == "lm":
            out["runtime"] = getattr(model, "runtime", None)
        if args.png and len(names) == 1:
            reliability_diagram(z, split.labels, model.tau, args.png)
        print(summary_line(name, out), file=sys.stderr)
        rows.append((name, out))
    comp = rows[0][1]
    if comp["scenes"]:
        print(f"{args.split}: {comp['n']} windows from {comp['scenes']} scenes; the largest, {comp['largest_scene']}, "
              f"holds {comp['largest_windows']} ({100 * comp['largest_share']:.0f} %) of them"
              + (" — a figure here is largely that scene's; `intent cv` is the wider check"
                 if comp["largest_share"] >= 0.25 else ""), file=sys.stderr)
    if len(rows) == 1:
        _dump(rows[0][1], args.json)
        return 0
    print(side_by_side(rows))
    paired = {}
    for (name, _), h in zip(rows[1:], held[1:], strict=True):  # the first model against each other one
        paired[f"{names[0]}-{name}"] = p = paired_accuracy([held[0]], [h])
        print(paired_line(names[0], name, p))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        blob = {"split": args.split, "models": {n: o for n, o in rows}, "paired": paired}
        Path(args.json).write_text(json.dumps(blob, indent=1) + "\n")
    return 0


def side_by_side(rows: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """A text table of several models' metrics on the same split (accuracy, NLL, ECE, τ, per label); the name
    column is as wide as the longest name (at least 14)."""
    w = max([14] + [len(name) for name, _ in rows])
    head = f"{'model':<{w}} {'n':>5} {'acc':>6} {'NLL':>7} {'ECE':>6} {'floor':>6} {'xfit':>6} {'tau':>6} " + \
        " ".join(f"{lab:>9}" for lab in LABELS)
    lines = [head, "-" * len(head)]
    for name, o in rows:
        per = " ".join(f"{o['per_label'][lab]['accuracy']:>9.3f}" for lab in LABELS)
        lines.append(f"{name:<{w}} {o['n']:>5} {o['accuracy']:>6.3f} {o['nll']:>7.4f} {o['ece']:>6.3f} "
                     f"{_fmt3(o.get('ece_floor'))} {_fmt3(o.get('ece_crossfit'))} {o['tau']:>6.3f} {per}")
    paper = " ".join(f"{PAPER_PER_LABEL[lab]:>9.2f}" if lab in PAPER_PER_LABEL else f"{'':>9}" for lab in LABELS)
    lines.append(f"{'paper LM':<{w}} {'':>5} {'':>6} {'':>7} {'':>6} {'':>6} {'':>6} {'':>6} {paper}")
    lines.append("floor: mean ECE of a perfectly calibrated model with the same confidences on this many windows; "
                 "xfit: ECE with tau fitted leave-one-scene-out")
    return "\n".join(lines)


def _fmt3(v: float | None) -> str:
    return f"{v:>6.3f}" if v is not None else f"{'-':>6}"


def _cv_model(spec: str) -> str:
    """argparse type of `intent cv --model`: lm, or a cheap model (`classical.cheap_spec`)."""
    if spec != "lm":
        try:
            cheap_spec(spec)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return spec


def cmd_cv(args: argparse.Namespace) -> int:
    names = args.model or ["gbm", "classical"]
    if args.combined and ("lm" not in names or names.count("lm") == len(names)):
        raise ValueError("--combined blends each LM recipe with each cheap model: give --model lm and a cheap --model")
    scores: dict[str, Any] = {}
    res: dict[str, list[dict[str, Any]]] = {}
    lms = _cv_recipes(names, args.adapter, args.out)
    if lms:
        now = corpus_hash(args.corpus)
        for name, adapter, out in lms:
            scores[name], idents = lm_heldout(args.corpus, adapter, out, by=args.by, folds=args.folds,
                                              workers=args.workers, threads=args.threads, base=args.base,
                                              runtime=args.runtime, max_steps=args.max_steps)
            res[name] = lm_cv_rows(scores[name], idents, args.by)
            moved = [i for i in idents if i["corpus_hash"] != now]
            if moved:
                folds = ", ".join(str(i["fold"]) for i in moved)
                print(f"intentgate: {name}: fold(s) {folds} of {out} were trained on corpus "
                      f"{', '.join(sorted({i['corpus_hash'] for i in moved}))}, reused on {now}: the same "
                      f"windows, labels, splits and records (data hash {moved[0]['data_hash']})")
        names = [n for n in names if n != "lm"]
    done: dict[ClassicalConfig, list[Any]] = {}  # each config's folds fitted once (the blend reuses its members)

    def heldout(c: ClassicalConfig) -> list[Any]:
        if c not in done:
            done[c] = grouped_cv_heldout(args.corpus, c, by=args.by, folds=args.folds)
        return done[c]

    for name in names:
        if name != "lm":
            members = cheap_configs(name)
            scores[name] = blend_heldout([heldout(c) for c in members]) if len(members) > 1 else heldout(members[0])
            res[name] = cv_rows(scores[name], args.by)
    for name, rows in res.items():
        print(cv_line(name, args.by, rows))
    paired = {}
    lm_names = [n for n, _, _ in lms]
    for i, a in enumerate(lm_names):  # what each recipe adds over the cheap models and the later recipes
        for b in [n for n in scores if n not in lm_names] + lm_names[i + 1:]:
            paired[f"{a}-{b}"] = p = paired_accuracy(scores[a], scores[b])
            print(paired_line(a, b, p))
    for a in [n for n in scores if "@" in n]:  # a cheap model on another record column against its default
        b = a.partition("@")[0]
        if b in scores:
            paired[f"{a}-{b}"] = p = paired_accuracy(scores[a], scores[b])
            print(paired_line(a, b, p))
    if args.combined:  # what each recipe adds to each cheap model: their blend against the cheap model alone
        cheap = [n for n in scores if n not in lm_names]
        for a in lm_names:
            for b in cheap:
                ab = f"{a}&{b}"
                scores[ab] = blend_heldout([scores[a], scores[b]])
                res[ab] = cv_rows(scores[ab], args.by)
                print(cv_line(ab, args.by, res[ab]))
                paired[f"{ab}-{b}"] = p = paired_accuracy(scores[ab], scores[b])
                print(paired_line(ab, b, p))
    if args.png:
        _cv_figure(res, args.by, args.png)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"by": args.by, "folds": res, "paired": paired}, indent=1,
                                              default=str) + "\n")
    return 0


def lm_row_name(adapter: str | os.PathLike[str] | None) -> str:
    """The row name of one of several LMs in `cmd_eval` and `cmd_cv`: ``lm:<adapter directory name>``."""
    return f"lm:{Path(adapter).name if adapter else 'default'}"


def _cv_recipes(names: Sequence[str], adapters: Sequence[str] | None,
                outs: Sequence[str] | None) -> list[tuple[str, Path, str]]:
    """``(name, adapter, run dir)`` of each LM recipe an ``intent cv`` cross-validates: none without
    ``--model lm``; one named ``lm`` (the given or shipped adapter); several, one per ``--adapter`` with
    its own ``--out`` in the same order, named ``lm:<adapter directory name>`` like `cmd_eval`'s rows."""

    if "lm" not in names:
        if adapters or outs:
            raise ValueError("--adapter and --out belong to --model lm")
        return []
    given = [Path(a) for a in adapters or []]
    if not given:
        shipped = default_adapter_path()
        if shipped is None:
            raise FileNotFoundError("no adapter given and none shipped: pass --adapter (its recipe is retrained)")
        given = [shipped]
    outs = list(outs or [])
    if not outs:
        raise ValueError("--model lm trains one adapter per fold: give --out DIR (resumable)")
    if len(outs) != len(given):
        raise ValueError(f"{len(given)} --adapter for {len(outs)} --out: give one run directory per recipe")
    n_lm = list(names).count("lm")
    if n_lm > 1 and n_lm != len(given):
        raise ValueError(f"{n_lm} --model lm for {len(given)} --adapter: give one lm, or one per adapter")
    if len({str(Path(o).resolve()) for o in outs}) != len(outs):
        raise ValueError("two recipes would share a run directory: give each --adapter its own --out")
    if len(given) == 1:
        return [("lm", given[0], outs[0])]
    tags = [lm_row_name(a) for a in given]
    if len(set(tags)) != len(tags):
        raise ValueError(f"two recipes would have the same name: {tags} (adapter directories need distinct names)")
    return list(zip(tags, given, outs, strict=True))


def paired_line(a: str, b: str, p: dict[str, Any]) -> str:
    """One `paired_accuracy` result: a − b, its scene-bootstrap interval, the windows only each gets right."""
    return (f"{a} − {b}: accuracy {p['diff']:+.3f} (95 % scene-bootstrap CI {p['ci95'][0]:+.3f} to "
            f"{p['ci95'][1]:+.3f}, {p['scenes']} scenes; {p['a_only_right']} windows only {a} gets right, "
            f"{p['b_only_right']} only {b})")


def cv_line(name: str, by: str, rows: Sequence[dict[str, Any]]) -> str:
    """One model's CV summary: pooled and per-fold accuracy, pooled NLL and ECE (n-weighted)."""
    accs = [r["accuracy"] for r in rows]
    n = sum(r["n"] for r in rows)
    w = [r["n"] / max(n, 1) for r in rows]
    pooled = sum(r["accuracy"] * wi for r, wi in zip(rows, w, strict=True))
    nll = sum(r["nll"] * wi for r, wi in zip(rows, w, strict=True))
    ece = sum(r["ece"] * wi for r, wi in zip(rows, w, strict=True))
    rare = []
    for lab in PAPER_PER_LABEL:  # the labels the paper reports per label, pooled over the folds
        k = sum(r.get("per_label", {}).get(lab, {}).get("n", 0) for r in rows)
        if k:
            hit = sum(r["per_label"][lab]["accuracy"] * r["per_label"][lab]["n"] for r in rows
                      if r.get("per_label", {}).get(lab, {}).get("n", 0))  # a fold without the label: NaN × 0
            rare.append(f"{lab} {hit / k:.3f} of {k}")
    return (f"{name}: grouped-by-{by} CV accuracy {pooled:.3f} pooled, {np.mean(accs):.3f} ± {np.std(accs):.3f} "
            f"over {len(rows)} folds (n {n}; NLL {nll:.3f}, ECE {ece:.3f}, n-weighted" +
            (f"; {', '.join(rare)}" if rare else "") + "); " +
            ", ".join(f"{r['held_out'] if by == 'source' else i}: {r['accuracy']:.3f}" for i, r in enumerate(rows)))


def _cv_figure(res: dict[str, list[dict[str, Any]]], by: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    width = 0.8 / max(1, len(res))
    for j, (name, rows) in enumerate(res.items()):
        x = np.arange(len(rows)) + j * width
        ax.bar(x, [r["accuracy"] for r in rows], width=width, label=name)
    names = [str(r["held_out"][0]) if by == "source" else f"fold {i}" for i, r in
             enumerate(next(iter(res.values())))]
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=20, fontsize=7)
    ax.set_ylabel("held-out accuracy")
    ax.set_ylim(0, 1)
    ax.set_title("leave one dataset out" if by == "source" else "grouped-by-scene CV")
    ax.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_classical(args: argparse.Namespace) -> int:
    import time


    cfg = ClassicalConfig(kind=args.kind, class_weight=args.class_weight, record_column=args.record_column)
    t0 = time.perf_counter()
    m, metrics = fit_on_corpus(args.corpus, cfg, name=Path(args.out).name)
    fit_s = time.perf_counter() - t0
    m.save(args.out, metrics)
    loaded = ClassicalIntentModel.load(args.out)
    out = {"model": loaded.model_id, "adapter": str(args.out)} | metrics
    print(f"fitted {cfg.kind} in {fit_s:.1f} s → {args.out}")
    print(format_metrics(out))
    _dump(out, args.json)
    return 0


def _bench_records(corpus: str | None, agents: int, calls: int, column: str = "record_v1") -> list[list[str]]:
    """``calls`` cycles of ``agents`` records: real same-cycle agents from the corpus, else synthetic; the
    records of ``column`` (record_v1 or record_v5: the same descriptors, the same cycles either way)."""
    if column not in ("record_v1", "record_v5"):
        raise ValueError(f"bench records are record_v1 or record_v5, got {column!r}")
    if corpus:
        import pyarrow.parquet as pq


        t = pq.read_table(corpus_file(corpus), columns=["scene_id", "t", column]).to_pydict()
        groups: dict[tuple[str, float], list[str]] = {}
        for s, tt, r in zip(t["scene_id"], t["t"], t[column], strict=True):
            groups.setdefault((str(s), float(tt)), []).append(r)
        full = [g[:agents] for g in groups.values() if len(g) >= agents]
        if full:
            return [full[i % len(full)] for i in range(calls)]

    rng, rates = np.random.default_rng(0), np.random.default_rng(1)  # v1 records as before the rates existed
    ser = SerializerConfig(version=5 if column == "record_v5" else 1)
    out = []
    for _ in range(calls):
        ego = EgoState(float(rng.uniform(5, 25)), float(rng.normal(0, 0.3)), 0.0, float(rates.normal(0, 1)))
        cyc = []
        for j in range(agents):
            a = AgentDescriptor(str(j), float(rng.uniform(-30, 60)), float(rng.normal(0, 4)),
                                float(rng.normal(0, 5)), float(rng.normal(0, 10)),
                                str(rng.choice(["ego", "left", "right", "oncoming"])), False,
                                str(rng.choice(["pre", "during", "post"])), speed_rate=float(rates.normal(0, 1)),
                                closing_rate=float(rates.normal(0, 1)))
            cyc.append(serialize(a, ego, "ambiguous", ser))
        out.append(cyc)
    return out


def cmd_bench(args: argparse.Namespace) -> int:
    adapter = Path(args.adapter) if args.adapter else (default_adapter_path() if args.base is None else None)
    t0 = time.perf_counter()
    model = LMIntentModel(adapter=adapter, base=args.base,
                          options=LMOptions(dtype=args.dtype, int8=args.int8, runtime=args.runtime))
    load_s = time.perf_counter() - t0
    # a v5 adapter reads the rates, which no v1 record carries: its cycles are the v5 records of the same
    # descriptors; the naive baseline reads v1 records either way
    naive_cycles = _bench_records(args.corpus, args.agents, args.calls)
    cycles = _bench_records(args.corpus, args.agents, args.calls, "record_v5") if model.record_layout == 5 \
        else naive_cycles
    per_rec, per_cycle = zip(*(model.tokens_per_record(c) for c in cycles), strict=True)

    naive_tokens = float(np.mean([len(e) + len(model._prefix_ids) for e in
                                  encode_records(model.tokenizer, naive_cycles[0], model.prompt, check=False)]))
    for c in cycles[:3]:  # warm-up
        model.logits(c)
    ms = []
    for c in cycles:
        t = time.perf_counter()
        model.logits(c)
        ms.append((time.perf_counter() - t) * 1e3)
    naive = []
    for c in naive_cycles[: max(1, args.naive_calls)]:
        t = time.perf_counter()
        model.logits_naive(c)
        naive.append((time.perf_counter() - t) * 1e3)
    med, naive_med = float(np.median(ms)), float(np.median(naive))
    cycle_ms, note = _cycle_ms(model, args.calls, med)
    out = {"model": model.model_id, "calls": len(ms), "agents_per_call": args.agents, "median_ms": med,
           "p90_ms": float(np.percentile(ms, 90)), "naive_median_ms": naive_med,
           "speedup_vs_naive": naive_med / med if med > 0 else float("nan"), "cycle_median_ms": cycle_ms,
           "naive_calls": len(naive), "load_s": round(load_s, 3), "dtype": str(model.dtype).replace("torch.", ""),
           "int8": args.int8, "threads": _threads(), "records": "corpus" if args.corpus else "synthetic",
           "cycle_note": note, "runtime": model.runtime, "fallback_reason": model.fallback_reason,
           "tokens_per_record": float(np.mean(per_rec)), "tokens_per_cycle": float(np.mean(per_cycle)),
           "naive_tokens_per_record": naive_tokens,
           "naive": "per-agent torch forward of prefix + v1 record + cue, no batching or cache",
           "load_avg_1min": _loadavg()}
    print(bench_summary(out))
    _dump(out, args.json)
    return 0


def bench_summary(b: dict[str, Any]) -> str:
    """The human lines of `bench intent`: medians, the ratio to the naive path measured in the same run, the conditions.

    >>> lines = bench_summary({"model": "m", "runtime": "ort-int8", "threads": 1, "calls": 200, "agents_per_call": 4,
    ...                        "median_ms": 30.0, "p90_ms": 40.0, "naive_median_ms": 600.0, "naive_calls": 30,
    ...                        "speedup_vs_naive": 20.0, "cycle_median_ms": 14.5, "tokens_per_record": 30.1,
    ...                        "tokens_per_cycle": 128.0, "load_s": 2.5, "records": "corpus",
    ...                        "load_avg_1min": 0.4}).splitlines()
    >>> head = lines[0]
    >>> head.split(": ", 1)[0], "median 30.0 ms (p90 40.0)" in head, head.endswith("600.0 ms (30 calls): 20.0x")
    ('m (ort-int8, 1 thread)', True, True)
    >>> lines[1].startswith("cycle (intent + gate + repair) median 14.5 ms; 30.1 tokens per record, 128.0 run per call")
    True
    """
    lines = [f"{b['model']} ({b['runtime']}, {b['threads']} thread{'s' if b['threads'] != 1 else ''}): "
             f"{b['agents_per_call']} agents per call, median {b['median_ms']:.1f} ms (p90 {b['p90_ms']:.1f}) over "
             f"{b['calls']} calls; naive per-agent path {b['naive_median_ms']:.1f} ms ({b['naive_calls']} calls): "
             f"{b['speedup_vs_naive']:.1f}x",
             f"cycle (intent + gate + repair) median {b['cycle_median_ms']:.1f} ms; "
             f"{b['tokens_per_record']:.1f} tokens per record, {b['tokens_per_cycle']:.1f} run per call; "
             f"{b['records']} records; load {b['load_s']:.1f} s; load average {b['load_avg_1min']}"]
    if b.get("fallback_reason"):
        lines.append(f"runtime fell back: {b['fallback_reason']}")
    return "\n".join(lines)


def _loadavg() -> float | None:
    try:
        import os

        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _cycle_ms(model: Any, calls: int, intent_median: float) -> tuple[float, str]:
    try:
        arr = np.asarray(cycle_compute_ms(model, config="v2b", cycles=min(calls, 200)))
    except Exception as exc:  # the replay is another module's; report, do not fail the bench
        return intent_median, f"replay cycle timing failed ({type(exc).__name__}: {exc}); intent forward only"
    return float(np.median(arr)), "intent + gate + repair (intentgate.replay.harness.cycle_compute_ms, v2b)"


