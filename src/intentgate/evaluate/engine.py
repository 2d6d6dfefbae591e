"""Run the per-scene evaluation work on ``--engine local`` (process pool) or ``ray``, resumably.

A work item is one data file (one or more scenes). For each it builds the fault-injection cases,
replays them (`faults.evaluate_case`) and scores the scene open-loop (`nominal.score_scene`). Every
case and every scene result is written to its own JSON file under the cache folder, keyed by a hash
of everything that determines it; a rerun loads what is there and recomputes only what is missing.
A cache file that does not parse, has the wrong hash or the wrong fields is recomputed, never trusted.
Results are deterministic, so both engines give identical numbers.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from ..data.config import CorpusConfig
from ..data.mining import Interaction
from ..parallel import pool_map
from .cases import Skipped, build_cases, uninjected
from .config import EvalConfig
from .faults import CaseResult, RunSpec, evaluate_case
from .lockstep import Lockstep
from .nominal import GateSpec, SceneNominal, score_scene

ENGINES: tuple[str, ...] = ("local", "ray")


@dataclass(frozen=True, slots=True)
class EvalJob:
    """Everything a worker needs (picklable)."""

    corpus_cfg: CorpusConfig
    eval_cfg: EvalConfig
    model_name: str
    model_kwargs: tuple[tuple[str, str], ...]
    model_id: str
    specs: tuple[RunSpec, ...]
    gate_specs: tuple[GateSpec, ...]
    interactions: dict[str, list[Interaction]]  # scene id → mined interactions
    windows: dict[str, list[tuple[float, str]]]  # scene id → (t, label) of its windows
    cache_dir: str
    trace_config: str | None = None  # configuration whose gate-independent inputs are traced (operating points)
    #: out of fold: scene id → fold, and each fold's model as (name, kwargs); a scene scores with its fold's model
    scene_fold: dict[str, int] = field(default_factory=dict)
    fold_models: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = ()

    def job_hash(self) -> str:
        # only what determines a per-case / per-scene result (the sweep settings do not)
        from .operating import TRACE_VERSION

        parts = [self.corpus_cfg.content_hash(), self.eval_cfg.injection.content_hash(),
                 self.eval_cfg.nominal.content_hash(), self.model_id, f"trace:{self.trace_config}:{TRACE_VERSION}",
                 *(f"{s.label}:{s.cfg.content_hash()}" for s in self.specs),
                 *(f"{g.config}/{g.variant}/{g.eligibility}:{g.cfg.content_hash()}" for g in self.gate_specs)]
        return hashlib.sha256("\x1f".join(parts).encode()).hexdigest()[:16]


@dataclass(slots=True)
class ItemOutput:
    item: str
    cases: list[CaseResult] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    nominal: list[SceneNominal] = field(default_factory=list)
    error: str | None = None
    recomputed_corrupt: int = 0  # cache files found unusable and recomputed
    from_cache: int = 0  # results loaded from the cache
    seconds: float = 0.0  # s, wall clock of this item (informative)
    model_s: float = 0.0  # s, of which inside the intent model
    replay_s: float = 0.0  # s, of which in fault-injection replays (model included)


_MODELS: dict[tuple[str, tuple[tuple[str, str], ...]], Any] = {}
_MODELS_LOCK = threading.Lock()  # lockstep lanes are threads: one model per key, loaded once
_READ_LOCK = threading.Lock()  # one data file read at a time per process (see evaluate_item)


def _model(job: EvalJob, scene_id: str | None = None) -> Any:
    """The job's model; out of fold, the model of ``scene_id``'s fold (a scene no fold holds never trained any)."""
    from ..intent import create_model
    from .replay import MemoIntent

    name, kwargs = job.model_name, job.model_kwargs
    if job.fold_models:
        from . import folds  # noqa: F401  (registers the ``fold`` intent model in this process)

        if scene_id is None:
            raise ValueError("an out-of-fold job scores per scene: name the scene")
        name, kwargs = job.fold_models[job.scene_fold.get(scene_id, 0)]
    key = (name, kwargs)
    with _MODELS_LOCK:
        if key not in _MODELS:
            _MODELS[key] = MemoIntent(create_model(name, **dict(kwargs)))
        return _MODELS[key]


def _key(job_hash: str, kind: str, name: str) -> str:
    return hashlib.sha256(f"{job_hash}\x1f{kind}\x1f{name}".encode()).hexdigest()[:24]


def _payload_digest(payload: Any) -> str:
    """SHA-256 of a cache entry's payload (canonical JSON): an entry edited by hand no longer matches it."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def data_digest(item: str) -> str:
    """SHA-256 over the bytes of the data files one work item reads: the file (a folder: every file under
    it), a KITTI label's OXTS and calibration siblings, the JSON maps beside an AV2 scenario."""
    from ..data.store import _cached_sha256

    p = Path(item)
    files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    if p.parent.name == "label":
        files += [q for q in (p.parent.parent / "oxts" / p.name, p.parent.parent / "calib" / p.name) if q.is_file()]
    elif p.suffix == ".parquet":
        files += sorted(p.parent.glob("*.json"))
    h = hashlib.sha256()
    for q in files:
        h.update(f"{q.relative_to(p if p.is_dir() else p.parent.parent)}\x1f{_cached_sha256(q)}\x1e".encode())
    return h.hexdigest()


def corpus_digest(job: EvalJob) -> str:
    """SHA-256 of what the job carries from the corpus (mined interactions and window labels per scene)."""
    parts = [f"{s}\x1f{sorted(map(repr, job.interactions[s]))}" for s in sorted(job.interactions)]
    parts += [f"{s}\x1f{sorted(job.windows[s])}" for s in sorted(job.windows)]
    return hashlib.sha256("\x1e".join(parts).encode()).hexdigest()


_CORPUS_DIGESTS: dict[int, tuple[EvalJob, str]] = {}


def item_hash(job: EvalJob, item: str) -> str:
    """The cache key of one item's results: `EvalJob.job_hash` (configs, model), the corpus content
    (`corpus_digest`) and the item's data files (`data_digest`); any change recomputes the item."""
    cached = _CORPUS_DIGESTS.get(id(job))
    if cached is None or cached[0] is not job:
        cached = (job, corpus_digest(job))
        _CORPUS_DIGESTS.clear()
        _CORPUS_DIGESTS[id(job)] = cached
    parts = (job.job_hash(), cached[1], data_digest(item))
    return hashlib.sha256("\x1f".join(parts).encode()).hexdigest()[:16]


def _write(path: Path, obj: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({**obj, "payload_sha256": _payload_digest(obj["payload"])}, separators=(",", ":")))
    os.replace(tmp, path)


def _read(path: Path, expect: str) -> dict[str, Any] | None:
    """The cached payload, or None when absent; raises ValueError when present but unusable: unreadable,
    another key, or a payload that does not match its own hash (edited)."""
    if not path.exists():
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise ValueError(f"unreadable ({type(exc).__name__})") from None
    if not isinstance(d, dict) or d.get("hash") != expect or "payload" not in d:
        raise ValueError("wrong hash or layout")
    if d.get("payload_sha256") != _payload_digest(d["payload"]):
        raise ValueError("payload does not match its hash (edited)")
    return d["payload"]


def evaluate_item(job: EvalJob, reader: str, item: str, hub: Lockstep | None = None) -> ItemOutput:
    """All cases and the open-loop scoring of one data file; never raises on bad input.

    ``hub``: run as a lane of this `lockstep.Lockstep` (intent calls batched with the other lanes'; the same
    results).
    """
    from ..data.features import scene_features
    from ..data.readers import get_reader
    from ..data.scene import SceneError

    t_item = time.perf_counter()
    out = ItemOutput(item)
    jh = item_hash(job, item)  # the job, the corpus content and this item's data files' bytes
    root = Path(job.cache_dir)
    ipath = root / "items" / f"{_key(jh, 'item', item)}.json"
    # 1. a complete cached item: load every piece, recompute if any piece is unusable
    try:
        manifest = _read(ipath, jh)
    except ValueError:
        manifest, out.recomputed_corrupt = None, out.recomputed_corrupt + 1
    if manifest is not None:
        try:
            cases = [CaseResult.from_json(_req(root / "cases" / f"{_key(jh, 'case', k)}.json", jh))
                     for k in manifest["cases"]]
            nominal = [SceneNominal.from_json(_req(root / "nominal" / f"{_key(jh, 'scene', s)}.json", jh))
                       for s in manifest["scenes"]]
            out.cases, out.nominal = cases, nominal
            out.skipped = [Skipped(**s) for s in manifest["skipped"]]
            out.error = manifest.get("error")
            out.from_cache = len(cases) + len(nominal)
            # the computing run's costs, so that a resumed report still says what the work cost
            out.seconds = float(manifest.get("seconds", 0.0))
            out.replay_s = float(manifest.get("replay_s", 0.0))
            out.model_s = float(manifest.get("model_s", 0.0))
            return out
        except (ValueError, KeyError, TypeError):
            out.recomputed_corrupt += 1
            out.cases, out.nominal, out.skipped = [], [], []
    # 2. compute (reusing any per-case file that is still valid)
    cfg, ec = job.corpus_cfg, job.eval_cfg
    try:
        # some readers' libraries print; sys.stdout is process-wide, so lockstep lanes read one at a time (two
        # overlapping redirects would restore each other's buffer and leave stdout swallowed)
        with _READ_LOCK, contextlib.redirect_stdout(io.StringIO()):
            scenes = get_reader(reader).read(item, cfg)
    except SceneError as exc:
        out.error = exc.reason
        _write(ipath, {"hash": jh, "payload": {"cases": [], "scenes": [], "skipped": [], "error": exc.reason}})
        return out
    eval_hash = ec.injection.content_hash()
    trace_cfg = None
    if job.trace_config is not None:
        trace_cfg = next(s.cfg for s in job.specs if s.config == job.trace_config and s.arm == "intent_only")
    model_s = 0.0
    for sc in scenes:
        model = _model(job, sc.scene_id)
        if hub is not None:
            model = hub.lane_model(model)
        check = getattr(model.model, "check_held_out", None)
        if check is not None:
            check(sc.scene_id)  # a fold model never scores a scene it was fitted on
        m0 = model.seconds
        f = scene_features(sc, cfg)
        built, skipped = build_cases(sc, f, job.interactions.get(sc.scene_id, []), cfg, ec.injection)
        out.skipped.extend(skipped)
        for case in built:
            cpath = root / "cases" / f"{_key(jh, 'case', case.name)}.json"
            try:
                cached = _read(cpath, jh)
            except ValueError:
                cached, out.recomputed_corrupt = None, out.recomputed_corrupt + 1
            res = None
            if cached is not None:
                try:
                    res = CaseResult.from_json(cached)
                    out.from_cache += 1
                except (KeyError, TypeError):
                    out.recomputed_corrupt += 1
            if res is None:
                tr = time.perf_counter()
                res = evaluate_case(case, uninjected(case), job.specs, model, eval_hash, trace_cfg)
                out.replay_s += time.perf_counter() - tr
                _write(cpath, {"hash": jh, "payload": res.to_json()})
            out.cases.append(res)
        nom = score_scene(sc, f, cfg, model, job.windows.get(sc.scene_id, []), job.gate_specs, ec.nominal,
                          ec.injection.max_agents, job.trace_config)
        _write(root / "nominal" / f"{_key(jh, 'scene', sc.scene_id)}.json", {"hash": jh, "payload": nom.to_json()})
        out.nominal.append(nom)
        model_s += model.seconds - m0
    out.model_s = model_s
    out.seconds = time.perf_counter() - t_item
    _write(ipath, {"hash": jh, "payload": {"cases": [c.key for c in out.cases],
                                           "scenes": [n.scene_id for n in out.nominal],
                                           "skipped": [_asdict(s) for s in out.skipped], "error": None,
                                           "seconds": out.seconds, "replay_s": out.replay_s, "model_s": out.model_s}})
    return out


def _req(path: Path, jh: str) -> dict[str, Any]:
    d = _read(path, jh)
    if d is None:
        raise ValueError(f"{path.name} missing")
    return d


def _asdict(s: Skipped) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(s)


def _star(args: tuple[EvalJob, str, str]) -> ItemOutput:
    return evaluate_item(*args)


def _bar(total: int, quiet: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="file", desc="evaluate", disable=quiet, file=sys.stderr)


def shards(items: Sequence[tuple[str, str]], lockstep: int) -> list[list[int]]:
    """Item indices cut into lockstep shards of about ``2 · lockstep`` items, dealt round-robin so that large and
    small files mix (a shard's lockstep stays full for most of its run).

    >>> shards([("r", str(i)) for i in range(5)], 1)
    [[0, 3], [1, 4], [2]]
    """
    n = max(1, -(-len(items) // max(1, 2 * lockstep)))
    return [list(range(k, len(items), n)) for k in range(min(n, len(items)))]


def evaluate_shard(job: EvalJob, items: Sequence[tuple[str, str]], lockstep: int,
                   progress: Callable[[int], None] | None = None) -> list[ItemOutput]:
    """``items`` stepped together on ``lockstep`` lanes of one `lockstep.Lockstep`; results in item order."""
    hub = Lockstep()
    return hub.run([partial(evaluate_item, job, r, it, hub) for r, it in items], lockstep, progress)


def _star_shard(args: tuple[EvalJob, list[tuple[str, str]], int]) -> list[ItemOutput]:
    return evaluate_shard(*args)


def _gather(n: int, parts: Sequence[list[int]], outs: Sequence[list[ItemOutput]]) -> list[ItemOutput]:
    res: list[Any] = [None] * n
    for idx, out in zip(parts, outs, strict=True):
        for i, o in zip(idx, out, strict=True):
            res[i] = o
    return res


def run_local(job: EvalJob, items: Sequence[tuple[str, str]], workers: int, quiet: bool,
              lockstep: int = 0) -> list[ItemOutput]:
    """Items on a spawn process pool (in-process when ``workers`` ≤ 1), results in item order. ``lockstep`` > 0:
    shards of items (`shards`), each stepped in lockstep on that many lanes in one process."""
    if lockstep <= 0:
        return pool_map(_star, [(job, r, it) for r, it in items], workers, quiet, "evaluate")
    if workers <= 1:  # one lockstep over every item, a bar per item
        bar = _bar(len(items), quiet)
        try:
            return evaluate_shard(job, items, lockstep, lambda _i: bar.update(1))
        finally:
            bar.close()
    parts = shards(items, lockstep)
    outs = pool_map(_star_shard, [(job, [items[i] for i in idx], lockstep) for idx in parts], workers, quiet,
                    "evaluate (shards)")
    return _gather(len(items), parts, outs)


def run_ray(job: EvalJob, items: Sequence[tuple[str, str]], workers: int, quiet: bool,
            lockstep: int = 0) -> list[ItemOutput]:
    """Items as Ray tasks (a local Ray instance with ``workers`` CPUs unless one is running); ``lockstep`` > 0:
    one task per shard of items (`shards`), stepped in lockstep inside it."""
    try:
        import ray
    except ImportError:
        raise ValueError("--engine ray needs the optional dependency 'ray' (install the `data` extra)") from None
    started = False
    if not ray.is_initialized():
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                 configure_logging=False, logging_level="ERROR")
        started = True
    try:
        ref = ray.put(job)
        parts = shards(items, lockstep) if lockstep > 0 else []
        futures: list[Any]
        if lockstep > 0:
            shard_task = ray.remote(num_cpus=1)(evaluate_shard)
            futures = [shard_task.remote(ref, [items[i] for i in idx], lockstep) for idx in parts]
        else:
            item_task = ray.remote(num_cpus=1)(evaluate_item)
            futures = [item_task.remote(ref, r, it) for r, it in items]
        bar = _bar(len(futures), quiet)
        pending = list(futures)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            bar.update(len(done))
        bar.close()
        got = list(ray.get(futures))
        return _gather(len(items), parts, got) if lockstep > 0 else got
    finally:
        if started:
            ray.shutdown()


RUNNERS: dict[str, Callable[..., list[ItemOutput]]] = {"local": run_local, "ray": run_ray}
