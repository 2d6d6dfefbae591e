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
    t.add_argument("--record-column", default=None, help="record_v1 (default) or record_v2")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--no-resume", action="store_true", help="ignore existing checkpoints")
    t.add_argument("--no-calibrate", action="store_true", help="skip τ fitting on val after training")
    t.set_defaults(func=cmd_train)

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
    from .train import Split

    if not n or len(split.records) <= n:
        return split
    idx = np.sort(np.random.default_rng(seed).choice(len(split.records), n, replace=False))
    return Split(tuple(split.records[i] for i in idx), split.labels[idx], tuple(split.sources[i] for i in idx))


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
    from .train import TrainConfig, train

    changes: dict[str, Any] = {}
    for arg, name in (("max_steps", "max_steps"), ("batch_size", "batch_size"), ("lr", "learning_rate"),
                      ("max_train_windows", "max_train_windows"), ("record_column", "record_column"),
                      ("seed", "seed")):
        v = getattr(args, arg)
        if v is not None:
            changes[name] = v
    if args.base is not None:
        changes["base"] = Path(args.base).name if Path(args.base).is_dir() else args.base
    cfg = dataclasses.replace(TrainConfig(), **changes)
    res = train(cfg, args.corpus, args.out, base=args.base, resume=not args.no_resume)
    print(f"intentgate: trained {res.steps} steps ({res.s_per_step:.2f} s/step, resumed from {res.resumed_from})"
          f", final loss {res.final_loss:.4f} → {res.out}")
    if res.steps >= cfg.max_steps and not args.no_calibrate:
        _dump(_calibrate_adapter(Path(args.out), args.corpus, args.base, 0), None)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    _dump(_calibrate_adapter(Path(args.adapter), args.corpus, args.base, args.max_windows), None)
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
    from ..bench import cycle_compute_ms

    try:
        arr = np.asarray(cycle_compute_ms(model, config="v2b", cycles=min(calls, 200)))
    except Exception as exc:  # the replay is another module's; report, do not fail the bench
        return intent_median, f"replay cycle timing failed ({type(exc).__name__}: {exc}); intent forward only"
    return float(np.median(arr)), "intent + gate + repair (intentgate.bench.cycle_compute_ms, v2b)"


