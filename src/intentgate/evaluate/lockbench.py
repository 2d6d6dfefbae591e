"""``intentgate bench evidence``: the evidence engine's per-item work file by file vs in lockstep, in one run.

Both paths run the report's replays and open-loop scoring (`engine.evaluate_item`: every arm × configuration,
the ablation, the controls and the traces) on the same data files with the same model, each from a cold memo
and its own cache folder. It prints, per path, the wall clock, the distinct records the model scored and the
records per second, the ratio of the lockstep's rate to the per-file rate, what the locksteps looked like
(calls, median batch), and whether every case's and scene's results are identical (the recorded per-cycle wall
clock ``compute_ms_median``, informative only, left out of the comparison).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

from ..data.config import CorpusConfig
from .anticipation import FusedFit
from .config import PRIMARY_CONFIG, EvalConfig
from .corpus import (
    check_config,
    interactions_by_scene,
    read_corpus,
    resolve_data_root,
    windows_by_scene,
    work_items,
)
from .engine import _MODELS, EvalJob, ItemOutput, evaluate_item
from .faults import run_specs
from .lockstep import Lockstep


@dataclass(frozen=True, slots=True)
class PathTiming:
    path: str  # "per-file" or "lockstep N"
    seconds: float  # wall clock of the items
    records: int  # distinct records the model scored
    model_s: float  # s inside the model

    @property
    def records_per_s(self) -> float:
        return self.records / self.seconds if self.seconds > 0 else 0.0


def spread(items: Sequence[tuple[str, str]], n: int) -> list[tuple[str, str]]:
    """``n`` items evenly spaced over ``items`` (every source of a sorted list appears).

    >>> spread([("r", str(i)) for i in range(10)], 3)
    [('r', '0'), ('r', '3'), ('r', '6')]
    """
    if n >= len(items):
        return list(items)
    step = len(items) / n
    return [items[int(k * step)] for k in range(n)]


def comparable(out: ItemOutput) -> dict[str, Any]:
    """An item's results without the informative wall-clock fields (what must not depend on the path)."""
    cases = []
    for c in out.cases:
        d = c.to_json()
        d["runs"] = [{k: v for k, v in r.items() if k != "compute_ms_median"} for r in d["runs"]]
        cases.append(d)
    return {"item": out.item, "error": out.error, "cases": cases, "nominal": [n.to_json() for n in out.nominal],
            "skipped": [asdict(s) for s in out.skipped]}


def warm_up(job: EvalJob, items: Sequence[tuple[str, str]]) -> None:
    """Read every item once (its bytes' digest and its scenes) and evaluate the first, so that neither timed path
    pays the first read or the process's first replay (imports, lazily built tables, the model's first call)."""
    import contextlib
    import io

    from ..data.readers import get_reader
    from ..data.scene import SceneError
    from .engine import data_digest

    for reader, item in items:
        data_digest(item)
        with contextlib.suppress(SceneError), contextlib.redirect_stdout(io.StringIO()):
            get_reader(reader).read(item, job.corpus_cfg)
    if items:
        evaluate_item(job, *items[0])


def bench_job(corpus: Path, data: Path | None, model_name: str, kwargs: tuple[tuple[str, str], ...],
              model_id: str, cache: Path, ec: EvalConfig | None = None) -> tuple[EvalJob, list[tuple[str, str]]]:
    """The report's per-item job (in sample, the fused score at its default weights) and every work item."""
    ec = ec or EvalConfig()
    tables = read_corpus(corpus)
    ccfg = CorpusConfig()
    check_config(tables, ccfg)
    items = work_items(tables, resolve_data_root(tables, data))
    fused = FusedFit(1.0, 0.5, 0.35, 0.0, 0.0)
    specs = run_specs(ec.configs, ec.ablation_config, ec.variants, ec.eligibilities,
                      fused.gate_changes(ec.sweep.yellow_offset))
    from .run import _gate_specs

    job = EvalJob(ccfg, ec, model_name, kwargs, model_id, tuple(specs), tuple(_gate_specs(ec, fused)),
                  interactions_by_scene(tables), windows_by_scene(tables), str(cache), PRIMARY_CONFIG)
    return job, items


def compare_paths(job: EvalJob, items: Sequence[tuple[str, str]], shared: Any, lockstep: int,
                  scratch: Path) -> dict[str, Any]:
    """Both paths over ``items`` with the engine model ``shared`` (a `replay.MemoIntent` registered for ``job``),
    each from a cold memo into its own cache folder under ``scratch``: timings, lockstep stats, identity."""
    import dataclasses

    warm_up(dataclasses.replace(job, cache_dir=str(scratch / "warm")), items)
    timings, results = [], []
    for label, width in (("per-file", 0), (f"lockstep {lockstep}", lockstep)):
        shared.clear()
        j = dataclasses.replace(job, cache_dir=str(scratch / label.replace(" ", "-")))
        calls0, s0 = shared.calls, shared.seconds
        t = time.perf_counter()
        stats: dict[str, Any] = {}
        if width:
            hub = Lockstep()
            outs = hub.run([partial(evaluate_item, j, r, it, hub) for r, it in items], width)
            stats = hub.stats.to_json()
        else:
            outs = [evaluate_item(j, r, it) for r, it in items]
        dt = time.perf_counter() - t
        timings.append((PathTiming(label, dt, shared.calls - calls0, shared.seconds - s0), stats))
        results.append([comparable(o) for o in outs])
    differ = [a["item"] for a, b in zip(results[0], results[1], strict=True) if a != b]
    base, lock = timings[0][0], timings[1][0]
    return {"model": shared.model_id, "files": len(items), "cases": sum(len(r["cases"]) for r in results[0]),
            "scenes": sum(len(r["nominal"]) for r in results[0]),
            "paths": [{"path": p.path, "seconds": round(p.seconds, 2), "records": p.records,
                       "records_per_s": round(p.records_per_s, 1), "model_s": round(p.model_s, 2)} | (
                          {"lockstep": st} if st else {}) for p, st in timings],
            "ratio": round(lock.records_per_s / base.records_per_s, 3) if base.records_per_s else None,
            "identical": not differ, "differing_items": differ}


def bench_evidence(corpus: Path, data: Path | None, model_name: str = "lm", adapter: str | None = None,
                   files: int = 6, lockstep: int = 32) -> dict[str, Any]:
    """Time both paths on ``files`` data files spread over the corpus (see the module docstring)."""
    from ..intent import create_model
    from .replay import MemoIntent
    from .run import MODEL_KWARG

    kwargs: tuple[tuple[str, str], ...] = ((MODEL_KWARG[model_name], str(adapter)),) if adapter else ()
    shared = MemoIntent(create_model(model_name, **dict(kwargs)))
    _MODELS[(model_name, kwargs)] = shared  # the engine's model for this job, loaded once for both paths
    with tempfile.TemporaryDirectory(prefix="intentgate-bench-") as tmp:
        job, items = bench_job(corpus, data, model_name, kwargs, shared.model_id, Path(tmp) / "job")
        return compare_paths(job, spread(items, files), shared, lockstep, Path(tmp))


def pretty(res: dict[str, Any]) -> str:
    lines = [f"bench evidence: {res['model']}, {res['files']} data files ({res['cases']} cases, {res['scenes']} "
             "scenes), every report run per case and the open-loop scoring per scene"]
    for p in res["paths"]:
        extra = ""
        if "lockstep" in p:
            s = p["lockstep"]
            extra = (f"; {s['locksteps']} lockstep calls, median batch {s['median_batch']:.0f} (max {s['max_batch']}),"
                     f" {s['immediate']} calls answered from the memo")
        lines.append(f"  {p['path']:>12}: {p['seconds']:8.1f} s wall, {p['records']} records scored, "
                     f"{p['records_per_s']:.1f} records/s ({p['model_s']:.1f} s in the model){extra}")
    lines.append(f"  ratio lockstep / per-file records/s: {res['ratio']}")
    lines.append("  results identical: " + ("yes" if res["identical"] else f"NO ({res['differing_items']})"))
    return "\n".join(lines)
