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


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("intent", help="train, calibrate and evaluate the intent model")
    sub = p.add_subparsers(dest="intent_command", metavar="ACTION", required=True)

    t = sub.add_parser("train", help="LoRA fine-tuning on the corpus train split")
    t.add_argument("--corpus", required=True, help="corpus directory (windows.parquet)")
    t.add_argument("--out", required=True, help="adapter output directory")
    t.add_argument("--base", default=None, help="local base model directory (default: SmolLM2-135M)")
    t.add_argument("--max-steps", type=int, default=None)
    t.add_argument("--batch-size", type=int, default=None)
    t.add_argument("--lr", type=float, default=None, help="peak learning rate")
    t.add_argument("--max-train-windows", type=int, default=None, help="subsample the train split")
    t.add_argument("--preset", default="v1", choices=("v1", "v3"),
                   help="v1: record_v1 + the v1 prompt (default); v3: compact record_v3 + its prompt (TRAIN_V3)")
    t.add_argument("--record-column", default=None, help="record_v1, record_v2 or record_v3")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--warmup-steps", type=int, default=None)
    t.add_argument("--lora-layers", type=int, default=None, help="LoRA on the top N decoder layers only (0: all)")
    t.add_argument("--checkpoint-every", type=int, default=None, help="steps between resumable checkpoints")
    t.add_argument("--eval-every", type=int, default=0, help="steps between val-loss lines in train_log.jsonl")
    t.add_argument("--eval-windows", type=int, default=0, help="val windows per evaluation (0: all)")
    t.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints")
    t.add_argument("--no-calibrate", action="store_true", help="skip τ fitting on val after training")
    t.set_defaults(func=cmd_train)

    x = sub.add_parser("export", help="write an adapter from a training checkpoint (e.g. out/checkpoints/best)")
    x.add_argument("--checkpoint", required=True, help="checkpoint dir, or a training --out dir (its best/latest)")
    x.add_argument("--out", required=True, help="adapter output directory")
    x.add_argument("--corpus", default=None, help="the corpus it was trained on (checked against its hash)")
    x.add_argument("--base", default=None)
    x.set_defaults(func=cmd_export)

    c = sub.add_parser("calibrate", help="fit τ on the val split, store it with the adapter")
    c.add_argument("--adapter", required=True)
    c.add_argument("--corpus", required=True)
    c.add_argument("--base", default=None)
    c.add_argument("--max-windows", type=int, default=0, help="subsample val (0: all)")
    c.set_defaults(func=cmd_calibrate)

    e = sub.add_parser("eval", help="accuracy, ECE, NLL, per-label accuracy and confusion on a split")
    e.add_argument("--adapter", default=None, help="adapter dir (default: the shipped default)")
    e.add_argument("--model", default="lm", help="registered intent model: lm (default), classical, heuristic")
    e.add_argument("--corpus", required=True)
    e.add_argument("--split", default="val", choices=("val", "train", "all"))
    e.add_argument("--base", default=None)
    e.add_argument("--max-windows", type=int, default=0, help="subsample the split (0: all)")
    e.add_argument("--json", default=None, help="write the metrics JSON here")
    e.add_argument("--png", default=None, help="write a reliability diagram here")
    e.set_defaults(func=cmd_eval)

    k = sub.add_parser("classical", help="fit the classical comparison model (train split, τ on val)")
    k.add_argument("--corpus", required=True)
    k.add_argument("--out", required=True)
    k.add_argument("--kind", default="logreg", choices=("logreg", "hgb"))
    k.add_argument("--class-weight", default="none", choices=("none", "balanced"))
    k.add_argument("--record-column", default="record_v1")
    k.set_defaults(func=cmd_classical)


def register_bench(bench_subparsers: Any) -> None:
    b = bench_subparsers.add_parser("intent", help="intent forward latency: batched+cached vs naive")
    b.add_argument("--adapter", default=None)
    b.add_argument("--base", default=None)
    b.add_argument("--calls", type=int, default=200)
    b.add_argument("--agents", type=int, default=4, help="agents per call (one cycle)")
    b.add_argument("--naive-calls", type=int, default=30, help="calls of the naive baseline")
    b.add_argument("--corpus", default=None, help="draw records from this corpus (default: synthetic)")
    b.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"))
    b.add_argument("--int8", action="store_true")
    b.add_argument("--json", default=None)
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
    if not n or len(split.records) <= n:
        return split
    idx = np.sort(np.random.default_rng(seed).choice(len(split.records), n, replace=False))
    return split.subset(idx)


def _dump(obj: dict[str, Any], path: str | None) -> None:
    text = json.dumps(obj, indent=1)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text + "\n")
    print(text)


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
        _dump(_calibrate_adapter(Path(args.out), args.corpus, args.base, 0), None)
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
    _dump(_calibrate_adapter(Path(args.adapter), args.corpus, args.base, args.max_windows), None)
    return 0


def _make_model(name: str, adapter: str | None, base: str | None) -> tuple[Any, str, str]:
    from . import create_model

    if name == "lm":
        from .lm import default_adapter_path, read_adapter_meta

        path = Path(adapter) if adapter else (default_adapter_path() if base is None else None)
        if path is None and base is None:
            raise FileNotFoundError("no adapter given and no default adapter shipped; pass --adapter")
        col = read_adapter_meta(path)["config"]["record_column"] if path else "record_v1"
        return create_model("lm", adapter=path, base=base), str(path) if path else "none", col
    if name == "classical":
        from .classical import ClassicalIntentModel, default_classical_path

        path = Path(adapter) if adapter else default_classical_path()
        if path is None:
            raise FileNotFoundError("no classical model given or shipped; fit one with `intent classical`")
        m = ClassicalIntentModel.load(path)
        return m, str(path), m.config.record_column
    return create_model(name), "none", "record_v1"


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
    _dump({"model": loaded.model_id, "adapter": str(args.out)} | metrics, None)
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
    _dump(out, args.json)
    return 0


def _threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _cycle_ms(model: Any, calls: int, intent_median: float) -> tuple[float, str]:
    try:
        from ..replay import cycle_compute_ms  # type: ignore[attr-defined]
    except ImportError:
        return intent_median, "intentgate.replay.cycle_compute_ms unavailable: intent forward only"
    try:
        arr = np.asarray(cycle_compute_ms(model, config="v2b", cycles=min(calls, 200)))
    except Exception as exc:  # the replay is another module's; report, do not fail the bench
        return intent_median, f"replay cycle timing failed ({type(exc).__name__}: {exc}); intent forward only"
    return float(np.median(arr)), "intent + gate + repair (intentgate.replay.cycle_compute_ms, v2b)"


