"""``intentgate intent {train,calibrate,eval,classical}`` and ``intentgate bench intent``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..types import LABELS

#: Seconds per optimizer step of `intent train` (batch 16, SmolLM2-135M) measured on the project's
#: 2-core CPU: 300 steps took about 27 min.
TRAIN_S_PER_STEP_2CORE = 5.4


def register(subparsers: Any) -> None:
    from .train import TrainConfig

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
    t.add_argument("--preset", default="v1", choices=("v1", "v3"),
                   help="v1: record_v1 + the v1 prompt; v3: compact record_v3 + its prompt (default: %(default)s)")
    t.add_argument("--record-column", default=None,
                   help=f"record_v1, record_v2 or record_v3 (default: the preset's, {tc.record_column} for v1)")
    t.add_argument("--seed", type=int, default=None, help=f"data order, LoRA init, dropout (default: {tc.seed})")
    t.add_argument("--warmup-steps", type=int, default=None, help=f"LR warm-up steps (default: {tc.warmup_steps})")
    t.add_argument("--lora-layers", type=int, default=None,
                   help=f"LoRA on the top N decoder layers only, 0 = all (default: {tc.lora_layers})")
    t.add_argument("--checkpoint-every", type=int, default=None,
                   help=f"steps between resumable checkpoints (default: {tc.checkpoint_every})")
    t.add_argument("--eval-every", type=int, default=0,
                   help="steps between val-loss lines in train_log.jsonl, 0 = none (default: %(default)s)")
    t.add_argument("--eval-windows", type=int, default=0,
                   help="val windows per evaluation, 0 = all (default: %(default)s)")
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

    c = sub.add_parser("calibrate", help="fit τ on the val split, store it with the adapter",
                       description="Fit the temperature τ by NLL on the val split, store it in the adapter and "
                                   "write ADAPTER/reliability.png.")
    c.add_argument("--adapter", required=True, help="adapter directory (from `intent train`)")
    c.add_argument("--corpus", required=True, help="corpus directory")
    c.add_argument("--base", default=None, help="base model directory (default: the one the adapter names)")
    c.add_argument("--max-windows", type=int, default=0, help="subsample val, 0 = all (default: %(default)s)")
    c.add_argument("--json", default=None, help="write the metrics JSON here (default: not written)")
    c.set_defaults(func=cmd_calibrate)

    e = sub.add_parser("eval", help="accuracy, ECE, NLL, per-label accuracy and confusion on a split",
                       description="Score a corpus split with a registered intent model; print accuracy, ECE, "
                                   "NLL, per-label accuracy and the confusion matrix (rows true, columns "
                                   "predicted).")
    e.add_argument("--adapter", default=None,
                   help="adapter dir for lm, model dir for classical (default: the shipped one)")
    e.add_argument("--model", default="lm", help="registered intent model: lm, classical, heuristic "
                                                 "(default: %(default)s)")
    e.add_argument("--corpus", required=True, help="corpus directory")
    e.add_argument("--split", default="val", choices=("val", "train", "all"), help="split (default: %(default)s)")
    e.add_argument("--base", default=None, help="base model directory (default: the one the adapter names)")
    e.add_argument("--max-windows", type=int, default=0, help="subsample the split, 0 = all (default: %(default)s)")
    e.add_argument("--json", default=None, help="write the metrics JSON here (default: not written)")
    e.add_argument("--png", default=None, help="write a reliability diagram here (default: not written)")
    e.set_defaults(func=cmd_eval)

    k = sub.add_parser("classical", help="fit the classical comparison model (train split, τ on val)",
                       description="Fit the classical intent model on the record fields (train split), τ on "
                                   "val; a few seconds on a 2-core CPU.")
    k.add_argument("--corpus", required=True, help="corpus directory")
    k.add_argument("--out", required=True, help="model output directory")
    k.add_argument("--kind", default="logreg", choices=("logreg", "hgb"),
                   help="logistic regression or histogram gradient boosting (default: %(default)s)")
    k.add_argument("--class-weight", default="none", choices=("none", "balanced"),
                   help="class weighting (default: %(default)s)")
    k.add_argument("--record-column", default="record_v1", help="corpus record column (default: %(default)s)")
    k.add_argument("--json", default=None, help="write the metrics JSON here (default: not written)")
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
    b.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"),
                   help="weights dtype (default: %(default)s)")
    b.add_argument("--int8", action="store_true", help="dynamic int8 quantisation of the linear layers")
    b.add_argument("--json", default=None, help="write the result JSON here (default: not written)")
    b.set_defaults(func=cmd_bench)


# -- helpers -----------------------------------------------------------------------------------
def score(model: Any, records: Sequence[str], batch_size: int = 32, progress: bool = True) -> np.ndarray:
    """(n, 5) logits of ``records`` in batches (tqdm progress)."""
    from tqdm.auto import tqdm

    out = np.zeros((len(records), len(LABELS)))
    for i in tqdm(range(0, len(records), batch_size), disable=not progress, desc="score", unit="batch"):
        out[i:i + batch_size] = model.logits(records[i:i + batch_size])
    return out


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


def _calibrate_adapter(adapter: Path, corpus: str, base: str | None, max_windows: int) -> dict[str, Any]:
    from .calibration import evaluate_logits, fit_temperature, reliability_diagram
    from .lm import LMIntentModel, read_adapter_meta
    from .train import corpus_hash, load_split, update_adapter_meta

    meta = read_adapter_meta(adapter)
    col = meta["config"]["record_column"]
    val = _subsample(load_split(corpus, "val", col), max_windows)
    if len(val.records) == 0:
        raise ValueError(f"corpus {corpus}: the val split is empty")
    model = LMIntentModel(adapter=adapter, base=base)
    z = score(model, val.records)
    fit = fit_temperature(z, val.labels)
    m = evaluate_logits(z, val.labels, fit.tau)
    m1 = evaluate_logits(z, val.labels, 1.0)
    metrics = m.to_dict() | {"split": "val", "nll_at_tau1": fit.nll_at_1, "ece_at_tau1": m1.ece,
                             "accuracy_at_tau1": m1.accuracy, "corpus_hash": corpus_hash(corpus)}
    update_adapter_meta(adapter, tau=fit.tau, metrics=metrics)
    reliability_diagram(z, val.labels, fit.tau, adapter / "reliability.png",
                        title=f"{adapter.name}: τ={fit.tau:.3f} ECE={m.ece:.3f} acc={m.accuracy:.3f}")
    return {"model": model.model_id, "adapter": str(adapter)} | metrics


# -- commands ----------------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace) -> int:
    from .train import TRAIN_V3, TrainConfig, train

    changes: dict[str, Any] = {}
    for arg, name in (("max_steps", "max_steps"), ("batch_size", "batch_size"), ("lr", "learning_rate"),
                      ("max_train_windows", "max_train_windows"), ("record_column", "record_column"),
                      ("seed", "seed"), ("warmup_steps", "warmup_steps"), ("checkpoint_every", "checkpoint_every"),
                      ("lora_layers", "lora_layers")):
        v = getattr(args, arg)
        if v is not None:
            changes[name] = v
    if args.base is not None:
        changes["base"] = Path(args.base).name if Path(args.base).is_dir() else args.base
    cfg = dataclasses.replace(TRAIN_V3 if args.preset == "v3" else TrainConfig(), **changes)
    res = train(cfg, args.corpus, args.out, base=args.base, resume=not args.no_resume, eval_every=args.eval_every,
                eval_windows=args.eval_windows)
    print(f"intentgate: trained {res.steps} steps ({res.s_per_step:.2f} s/step, resumed from {res.resumed_from})"
          f", final loss {res.final_loss:.4f} → {res.out}")
    if res.steps >= cfg.max_steps and not args.no_calibrate:
        m = _calibrate_adapter(Path(args.out), args.corpus, args.base, 0)
        print(format_metrics(m))
        _dump(m, args.json)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .train import best_checkpoint, export_checkpoint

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
    m = _calibrate_adapter(Path(args.adapter), args.corpus, args.base, args.max_windows)
    print(format_metrics(m))
    print(f"τ stored in {args.adapter}; reliability diagram {Path(args.adapter) / 'reliability.png'}")
    _dump(m, args.json)
    return 0


def record_column(model: Any) -> str:
    """The corpus column (serializer version) a model reads: its own, its adapter's, else ``record_v1``."""
    col = getattr(model, "record_column", None)
    if isinstance(col, str):
        return col
    meta = getattr(model, "meta", None)
    if isinstance(meta, dict):
        return str(meta["config"]["record_column"])
    return "record_v1"


def _make_model(name: str, adapter: str | None, base: str | None) -> tuple[Any, str, str]:
    """A registered model (through `create_model`), the adapter it runs, and the corpus column it reads."""
    from . import create_model

    kwargs = {k: v for k, v in (("adapter", adapter), ("base", base)) if v is not None}
    try:
        model = create_model(name, **kwargs)
    except TypeError as exc:  # e.g. --adapter for a model that takes none
        raise ValueError(f"intent model {name!r} does not take {sorted(kwargs)}: {exc}") from None
    source = adapter or getattr(model, "source", None) or getattr(model, "adapter_name", None) or "none"
    return model, str(source), record_column(model)


def cmd_eval(args: argparse.Namespace) -> int:
    from .calibration import evaluate_logits, reliability_diagram
    from .train import load_split

    model, adapter, col = _make_model(args.model, args.adapter, args.base)
    split = _subsample(load_split(args.corpus, args.split, col), args.max_windows)
    z = score(model, split.records)
    m = evaluate_logits(z, split.labels, model.tau)
    out = {"model": model.model_id, "adapter": adapter} | m.to_dict() | {"split": args.split}
    if args.png:
        reliability_diagram(z, split.labels, model.tau, args.png)
    print(format_metrics(out))
    _dump(out, args.json)
    return 0


def cmd_classical(args: argparse.Namespace) -> int:
    from .calibration import evaluate_logits, fit_temperature
    from .classical import ClassicalConfig, ClassicalIntentModel
    from .train import corpus_hash, load_split

    cfg = ClassicalConfig(kind=args.kind, class_weight=args.class_weight, record_column=args.record_column)
    tr = load_split(args.corpus, "train", cfg.record_column)
    val = load_split(args.corpus, "val", cfg.record_column)
    t0 = time.perf_counter()
    m = ClassicalIntentModel.fit(tr.records, tr.labels, cfg)
    fit_s = time.perf_counter() - t0
    zv = m.logits(val.records)
    fit = fit_temperature(zv, val.labels)
    m.tau = fit.tau
    metrics = evaluate_logits(zv, val.labels, fit.tau).to_dict() | {
        "split": "val", "nll_at_tau1": fit.nll_at_1, "fit_s": round(fit_s, 2),
        "corpus_hash": corpus_hash(args.corpus), "train_windows": len(tr.records)}
    m.save(args.out, metrics)
    loaded = ClassicalIntentModel.load(args.out)
    out = {"model": loaded.model_id, "adapter": str(args.out)} | metrics
    print(f"fitted {cfg.kind} on {len(tr.records)} train windows in {fit_s:.1f} s → {args.out}")
    print(format_metrics(out))
    _dump(out, args.json)
    return 0


def _bench_records(corpus: str | None, agents: int, calls: int) -> list[list[str]]:
    """``calls`` cycles of ``agents`` records: real same-cycle agents from the corpus, else synthetic."""
    if corpus:
        import pyarrow.parquet as pq

        from .train import corpus_file

        t = pq.read_table(corpus_file(corpus), columns=["scene_id", "t", "record_v1"]).to_pydict()
        groups: dict[tuple[str, float], list[str]] = {}
        for s, tt, r in zip(t["scene_id"], t["t"], t["record_v1"], strict=True):
            groups.setdefault((str(s), float(tt)), []).append(r)
        full = [g[:agents] for g in groups.values() if len(g) >= agents]
        if full:
            return [full[i % len(full)] for i in range(calls)]
    from ..config import SerializerConfig
    from ..serialize import serialize
    from ..types import AgentDescriptor, EgoState

    rng = np.random.default_rng(0)
    out = []
    for _ in range(calls):
        ego = EgoState(float(rng.uniform(5, 25)), float(rng.normal(0, 0.3)), 0.0)
        cyc = []
        for j in range(agents):
            a = AgentDescriptor(str(j), float(rng.uniform(-30, 60)), float(rng.normal(0, 4)),
                                float(rng.normal(0, 5)), float(rng.normal(0, 10)),
                                str(rng.choice(["ego", "left", "right", "oncoming"])), False,
                                str(rng.choice(["pre", "during", "post"])))
            cyc.append(serialize(a, ego, "ambiguous", SerializerConfig(version=1)))
        out.append(cyc)
    return out


def cmd_bench(args: argparse.Namespace) -> int:
    from .lm import LMIntentModel, LMOptions, default_adapter_path

    adapter = Path(args.adapter) if args.adapter else (default_adapter_path() if args.base is None else None)
    t0 = time.perf_counter()
    model = LMIntentModel(adapter=adapter, base=args.base, options=LMOptions(dtype=args.dtype, int8=args.int8))
    load_s = time.perf_counter() - t0
    cycles = _bench_records(args.corpus, args.agents, args.calls)
    for c in cycles[:3]:  # warm-up
        model.logits(c)
    ms = []
    for c in cycles:
        t = time.perf_counter()
        model.logits(c)
        ms.append((time.perf_counter() - t) * 1e3)
    naive = []
    for c in cycles[: max(1, args.naive_calls)]:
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
           "cycle_note": note}
    print(format_bench(out))
    _dump(out, args.json)
    return 0


def format_bench(r: dict[str, Any]) -> str:
    """Human summary of `bench intent`: medians, the ratio against the naive baseline, the cycle figure.

    >>> print(format_bench({"model": "m", "calls": 2, "agents_per_call": 4, "median_ms": 10.0, "p90_ms": 12.0,
    ...       "naive_median_ms": 30.0, "speedup_vs_naive": 3.0, "cycle_median_ms": 11.0, "naive_calls": 2,
    ...       "load_s": 1.0, "dtype": "float32", "int8": False, "threads": 2, "records": "synthetic",
    ...       "cycle_note": "n"}).splitlines()[2])
      batched + KV cache   median   10.0 ms  p90   12.0 ms  (2 calls)
    """
    return "\n".join([
        f"bench intent: {r['model']} ({r['dtype']}{', int8' if r['int8'] else ''}, {r['threads']} threads, "
        f"load {r['load_s']:.1f} s)",
        f"{r['agents_per_call']} agents per call, {r['records']} records",
        f"  batched + KV cache   median {r['median_ms']:6.1f} ms  p90 {r['p90_ms']:6.1f} ms  ({r['calls']} calls)",
        f"  naive, per agent     median {r['naive_median_ms']:6.1f} ms  ({r['naive_calls']} calls)",
        f"  ratio naive / batched: {r['speedup_vs_naive']:.2f}x",
        f"  cycle (intent + gate + repair) median {r['cycle_median_ms']:.1f} ms: {r['cycle_note']}",
    ])


def _threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _cycle_ms(model: Any, calls: int, intent_median: float) -> tuple[float, str]:
    from ..bench import cycle_compute_ms

    try:
        arr = np.asarray(cycle_compute_ms(model, config="v2b", cycles=min(calls, 200)))
    except Exception as exc:  # the replay is another module's; report, do not fail the bench
        return intent_median, f"replay cycle timing failed ({type(exc).__name__}: {exc}); intent forward only"
    return float(np.median(arr)), "intent + gate + repair (intentgate.bench.cycle_compute_ms, v2b)"


