"""Build the rule-labelled interaction corpus and read its statistics.

Layout of a corpus folder (other stages depend on it):

- ``windows.parquet``: one row per window (`WINDOW_COLUMNS`), file metadata ``schema_version`` and
  ``config_hash``;
- ``interactions.parquet``: source, scene_id, agent_id, kind, t0;
- ``nominal_scenes.json``: sorted scene ids without a block / merge / yield window;
- ``manifest.json``: schema version, config hash, sources, counts, split, skipped files with reasons.

The build reads every item first (``--engine local``: a process pool; ``--engine ray``: Ray tasks),
then splits, caps and writes; `store.commit_corpus` writes every file into a new folder and swaps it in
as one unit, so an interrupted or failed build never leaves a partial corpus or a mix of two builds,
and every reader checks the files against the content hashes in the manifest.
Nothing engine- or time-dependent is written, so both engines give byte-identical files.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from intentgate.config import SerializerConfig
from intentgate.serialize import serialize
from intentgate.types import LABELS, LANES, PHASES

from ..parallel import pool_map
from .budget import OVER_BUDGET, item_problem
from .config import SCHEMA_VERSION, CorpusConfig
from .features import SceneFeatures, describe, held_state, scene_features
from .labels import (
    FutureKinematics,
    TrackPrint,
    cap_majority,
    find_duplicates,
    find_shared_traffic,
    group_scenes,
    label_future,
    merge_geometry_fault,
    scene_fingerprint,
    split_scenes,
    traffic_fingerprint,
)
from .lanepath import EgoLanePaths
from .mining import Interaction, mine_interactions, nominal_scenes
from .readers import discover_all, get_reader
from .scene import Scene, SceneError, position_speed
from .store import check_out, commit_corpus, verified_file

#: windows.parquet columns, in order, with their Arrow types.
WINDOW_COLUMNS: tuple[tuple[str, str], ...] = (
    ("source", "string"), ("scene_id", "string"), ("agent_id", "string"), ("t", "float64"),
    ("split", "string"), ("label", "string"), ("record_v1", "string"), ("record_v2", "string"),
    ("x", "float64"), ("y", "float64"), ("closing_speed", "float64"), ("heading_offset", "float64"),
    ("lateral_rate", "float64"), ("history_s", "float64"), ("lane", "string"), ("phase", "string"),
    ("pi_pred", "string"), ("occluded", "bool"), ("ego_speed", "float64"), ("ego_lane_offset", "float64"),
    ("ego_lat_rate", "float64"),
    # v5 (appended, so the older columns keep their positions): the v5 record and its past-acceleration cues,
    # m/s² over the past RATE_WINDOW_S, NaN where not known
    ("record_v5", "string"), ("speed_rate", "float64"), ("closing_rate", "float64"), ("ego_accel", "float64"),
)
INTERACTION_COLUMNS: tuple[tuple[str, str], ...] = (
    ("source", "string"), ("scene_id", "string"), ("agent_id", "string"), ("kind", "string"),
    ("t0", "float64"),
)
ENGINES: tuple[str, ...] = ("local", "ray")
#: labels whose tracks count as positive (the agent acts on the ego's lane)
POSITIVE_LABELS: tuple[str, ...] = ("block", "merge")
_SER_V1, _SER_V2 = SerializerConfig(version=1), SerializerConfig(version=2)
_SER_V5 = SerializerConfig(version=5)


class CorpusError(RuntimeError):
    """The build failed (``--strict`` problem, nothing usable); no file was written."""


@dataclass(frozen=True, slots=True)
class SceneResult:
    """Windows (without split; rows in WINDOW_COLUMNS order, split = "") and interactions of one scene."""

    source: str
    scene_id: str
    path: str
    rows: list[tuple[Any, ...]]
    interactions: list[Interaction]
    issues: tuple[str, ...]
    diagnostics: dict[str, int] = field(default_factory=dict)  # `label_windows` diagnostics
    fingerprint: tuple[np.ndarray, np.ndarray] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    ego_id: str = ""  # track id of the ego (a pseudo-ego's where ``pseudo_ego``)
    pseudo_ego: bool = False  # the reader chose the ego (no ego in the source)
    traffic: dict[str, TrackPrint] = field(default_factory=dict)  # `labels.traffic_fingerprint`


@dataclass(frozen=True, slots=True)
class ItemResult:
    """What one work item (file or log folder) gave."""

    reader: str
    item: str
    scenes: list[SceneResult] = field(default_factory=list)
    error: str | None = None  # reason the item was skipped
    damaged: bool = True  # the error is a damaged / unusable input (fails --strict)
    seconds: float = 0.0  # s, wall-clock of this item (reported, never written)


def _window_kinematics(f: SceneFeatures, i: int, k: int, obs: np.ndarray, paths: EgoLanePaths, xy: np.ndarray,
                       speed: np.ndarray, cfg: CorpusConfig) -> FutureKinematics:
    """The labelling future of agent ``i`` from cycle ``k``: lateral offsets against the ego lane at ``k``
    (world-anchored for the whole window) of its world positions ``xy`` (T, 2), heading offsets to the ego,
    the ego-relative longitudinal position and gap, and its speed ``speed`` (T,) from positions
    (`scene.position_speed`; the descriptor speed where that is undefined) at each step."""
    H = int(round(cfg.label.horizon_s / cfg.scene.dt))
    sl = slice(k, k + H + 1)
    lat, half = paths.track_offsets(k, f.agent_ids[i], xy)
    lat, half = lat[sl], half[sl]
    sp = np.where(np.isfinite(speed[sl]), speed[sl], f.speed[i, sl])
    return FutureKinematics(f.x[i, sl], lat, half, np.abs(f.heading_offset[i, sl]), f.rng[i, sl], sp, obs,
                            cfg.scene.dt)


def window_kinematics(scene: Scene, f: SceneFeatures, paths: EgoLanePaths, i: int, k: int,
                      cfg: CorpusConfig) -> FutureKinematics:
    """The labelling future of described agent ``i`` (index into ``f.agent_ids``) from cycle ``k``, exactly
    as `label_windows` builds it (for explanations and galleries; the caller checks the window exists)."""
    H = int(round(cfg.label.horizon_s / cfg.scene.dt))
    tr = next(a for a in scene.agents if a.track_id == f.agent_ids[i])
    xy, _, _, _ = held_state(tr, cfg.scene.dt, cfg.descriptors.hold_s)
    obs = f.observed[i, k:k + H + 1].copy()
    obs[0] = True
    return _window_kinematics(f, i, k, obs, paths, xy, position_speed(tr, cfg.scene), cfg)


def _nan(v: float | None) -> float:
    return math.nan if v is None else v


def label_windows(scene: Scene, f: SceneFeatures, cfg: CorpusConfig,
                  paths: EgoLanePaths | None = None) -> tuple[list[tuple[Any, ...]], dict[str, int]]:
    """Labelled windows of one scene (docs/spec.md §3): every ``window_step_s`` for every described agent.

    Returns the rows and diagnostics: ``truncated`` (windows skipped because the agent's track ends inside
    the horizon), ``velocities_repaired`` (track steps of the scene whose annotated velocity the positions
    contradicted), ``ego_path_windows`` (labelled windows whose ego lane is the ego's recorded path: no map,
    or the ego on no map lane at t), ``merge_geometry_faults`` (windows whose entry into the ego lane was
    faster than ``merge_max_lateral_rate``: not merges), ``lane_width_fallbacks`` (the scene's lanes whose
    map width left the plausible range).
    """
    lc, dc, dt = cfg.label, cfg.descriptors, cfg.scene.dt
    H = int(round(lc.horizon_s / dt))
    step = int(round(lc.window_step_s / dt))
    T = len(scene.t)
    rows: list[tuple[Any, ...]] = []
    tracks = {a.track_id: a for a in scene.agents if a.kind in dc.agent_kinds}
    paths = paths or EgoLanePaths(scene, cfg)
    truncated = on_path = faults = 0
    for i, aid in enumerate(f.agent_ids):
        tr = tracks[aid]
        seen = np.flatnonzero(tr.valid)
        last = int(seen[-1]) if seen.size else -1
        xy, _, _, _ = held_state(tr, dt, dc.hold_s)
        speed = position_speed(tr, cfg.scene)
        for k in range(0, T - H, step):
            if not (f.present[i, k] and f.ego_valid[k:k + H + 1].all()) or f.rng[i, k] > dc.max_range:
                continue
            if last < k:  # the track ended before t (a held estimate with no future at all)
                continue
            if last < k + H:  # the track ends inside the horizon: a truncated future, never labelled
                truncated += 1
                continue
            if not f.observed[i, k + H]:
                continue
            obs = f.observed[i, k:k + H + 1].copy()
            if obs.mean() < lc.min_future_valid:
                continue
            obs[0] = True  # the held (occluded) estimate is the current state
            fk = _window_kinematics(f, i, k, obs, paths, xy, speed, cfg)
            label = label_future(fk, lc)
            on_path += paths.key(k) < 0
            faults += merge_geometry_fault(fk, lc)
            agent, ego, pi = describe(f, i, k, cfg)
            rows.append((scene.source, scene.scene_id, aid, float(scene.t[k]), "", label,
                         serialize(agent, ego, pi, _SER_V1), serialize(agent, ego, pi, _SER_V2),
                         agent.x, agent.y, agent.closing_speed, agent.heading_offset, agent.lateral_rate,
                         agent.history_s, agent.lane, agent.phase, pi, agent.occluded, ego.speed,
                         ego.lane_offset, ego.committed_lateral_rate, serialize(agent, ego, pi, _SER_V5),
                         _nan(agent.speed_rate), _nan(agent.closing_rate), _nan(ego.accel)))
    repaired = scene.ego.velocity_repaired + sum(a.velocity_repaired for a in scene.agents)
    return rows, {"truncated": truncated, "velocities_repaired": int(repaired),
                  "library_warnings": int(getattr(scene, "library_warnings", 0)),
                  "ego_path_windows": int(on_path), "merge_geometry_faults": int(faults),
                  "lane_width_fallbacks": int(getattr(scene, "lane_width_fallbacks", 0))}


def scene_windows(scene: Scene, f: SceneFeatures, cfg: CorpusConfig) -> list[tuple[Any, ...]]:
    """The labelled window rows of one scene (`label_windows` without its diagnostics)."""
    return label_windows(scene, f, cfg)[0]


def process_item(reader: str, item: str, cfg: CorpusConfig) -> ItemResult:
    """Read one item and extract its windows and interactions; never raises on bad input."""
    t0 = time.perf_counter()
    try:
        scenes = get_reader(reader).read(item, cfg)
        out = []
        for sc in scenes:
            f = scene_features(sc, cfg)
            paths = EgoLanePaths(sc, cfg)  # shared by the labels and the mining
            rows, diag = label_windows(sc, f, cfg, paths)
            others = [a.xy[a.valid] for a in sc.agents]
            fp = scene_fingerprint(sc.ego.xy[sc.ego.valid],
                                   np.concatenate(others) if others else np.zeros((0, 2)), cfg.label)
            traffic = traffic_fingerprint([(t.track_id, t.xy, t.valid) for t in (sc.ego, *sc.agents)
                                           if t.kind == "vehicle"], cfg.scene.dt, cfg.label)
            out.append(SceneResult(sc.source, sc.scene_id, sc.path, rows, mine_interactions(sc, f, cfg, paths),
                                   sc.issues, diag, fp, sc.ego.track_id, bool(getattr(sc, "pseudo_ego", False)),
                                   traffic))
    except SceneError as exc:
        where = "" if os.path.abspath(exc.path) == os.path.abspath(item) else f"{os.path.basename(exc.path)}: "
        return ItemResult(reader, item, error=where + exc.reason, damaged=getattr(exc, "damaged", True),
                          seconds=time.perf_counter() - t0)
    except Exception as exc:  # noqa: BLE001 - one bad file never costs the build: it is skipped with a reason
        return ItemResult(reader, item, error=f"unreadable ({one_line(exc)})", seconds=time.perf_counter() - t0)
    return ItemResult(reader, item, out, seconds=time.perf_counter() - t0)


def one_line(exc: BaseException, limit: int = 300) -> str:
    """``Type: message`` on one line, without ANSI colour codes, at most ``limit`` characters."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip().splitlines()
    msg = f"{type(exc).__name__}: {text[-1] if text else ''}".rstrip(": ")
    return msg if len(msg) <= limit else msg[: limit - 1] + "…"


def _process_star(args: tuple[str, str, CorpusConfig]) -> ItemResult:
    return process_item(*args)


def _progress(total: int, quiet: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, unit="file", desc="corpus", disable=quiet, file=sys.stderr)


def _crashed(args: tuple[str, str, CorpusConfig], why: str) -> ItemResult:
    """The result of an item whose worker died (`pool_map`'s ``on_crash``): skipped, a damaged input."""
    return ItemResult(args[0], args[1], error=why)


def run_local(items: Sequence[tuple[str, str]], cfg: CorpusConfig, workers: int,
              quiet: bool) -> list[ItemResult]:
    """Process items with a multiprocessing pool (in-process when ``workers`` ≤ 1), in item order; an item
    whose worker dies (a signal) is skipped with the reason, the others go on."""
    return pool_map(_process_star, [(r, it, cfg) for r, it in items], workers, quiet, "corpus", _crashed)


def run_ray(items: Sequence[tuple[str, str]], cfg: CorpusConfig, workers: int,
            quiet: bool) -> list[ItemResult]:
    """Process items as Ray tasks (a local Ray instance with ``workers`` CPUs unless one is running)."""
    try:
        import ray
    except ImportError:
        raise CorpusError("--engine ray needs the optional dependency 'ray' (install the `data` extra)") \
            from None
    started = False
    if not ray.is_initialized():
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False,
                 configure_logging=False, logging_level="ERROR")
        started = True
    try:
        task = ray.remote(num_cpus=1)(process_item)
        cfg_ref = ray.put(cfg)
        futures = [task.remote(r, it, cfg_ref) for r, it in items]
        bar = _progress(len(futures), quiet)
        pending = list(futures)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            bar.update(len(done))
        bar.close()
        results: list[ItemResult] = []
        for (r, it), fut in zip(items, futures, strict=True):
            try:
                results.append(ray.get(fut))
            except Exception as exc:  # noqa: BLE001 - a crashed worker: the item is skipped, as locally
                cause = getattr(exc, "cause", None)
                if type(exc).__name__ in ("WorkerCrashedError", "NodeDiedError"):
                    results.append(ItemResult(r, it, error=f"the worker reading it died (Ray {type(exc).__name__})"))
                    continue
                results.append(ItemResult(r, it, error=f"unreadable ({one_line(cause or exc)})"))
        return results
    finally:
        if started:
            ray.shutdown()


RUNNERS: dict[str, Callable[..., list[ItemResult]]] = {"local": run_local, "ray": run_ray}


@dataclass(frozen=True, slots=True)
class BuildReport:
    """What a build did (printed by the CLI, never written into the corpus)."""

    out: Path
    windows: int
    scenes: int
    interactions: int
    skipped: list[tuple[str, str]]  # (file, reason)
    seconds: float  # s, wall-clock of the whole build
    read_seconds: float  # s, wall-clock of reading + extraction (the engine's part)


def _schema(cols: Sequence[tuple[str, str]], meta: dict[str, str] | None = None) -> Any:
    import pyarrow as pa

    types = {"string": pa.string(), "float64": pa.float64(), "bool": pa.bool_()}
    return pa.schema([pa.field(n, types[t], nullable=False) for n, t in cols], metadata=meta)


def label_diagnostics(scenes: Sequence[SceneResult], before_cap: Sequence[tuple[str, str]],
                      after_cap: Sequence[tuple[str, str]], duplicates: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per-source label diagnostics for the manifest.

    Args:
        scenes: the kept (de-duplicated) scenes; before_cap: (source, label) of every window
        before the majority cap; after_cap: (source, label) of every written window; duplicates: from
        `find_duplicates`.
    Returns:
        source → ``windows_truncated`` (skipped: the agent's track ends inside the horizon),
        ``velocities_repaired`` (track steps whose annotated velocity the positions contradicted),
        ``windows_on_ego_path`` (labelled windows measured against the ego's recorded path instead of a
        map lane), ``merge_geometry_faults`` (entries into the ego lane too fast to be a merge),
        ``lane_width_fallbacks`` (lanes whose map width left the plausible range), ``pseudo_ego_scenes``,
        ``labels_before_cap`` / ``labels_after_cap`` (label → windows), ``duplicate_scenes`` (dropped),
        ``library_warnings_silenced`` (notices a reader's library printed and the reader counted instead).
    """
    out: dict[str, Any] = {}
    sources = sorted({sc.source for sc in scenes} | {d["source"] for d in duplicates})
    for src in sources:
        mine = [sc for sc in scenes if sc.source == src]
        before = Counter(lab for s, lab in before_cap if s == src)
        after = Counter(lab for s, lab in after_cap if s == src)
        out[src] = {
            "windows_truncated": sum(sc.diagnostics.get("truncated", 0) for sc in mine),
            "velocities_repaired": sum(sc.diagnostics.get("velocities_repaired", 0) for sc in mine),
            "labels_before_cap": {lab: before.get(lab, 0) for lab in LABELS},
            "labels_after_cap": {lab: after.get(lab, 0) for lab in LABELS},
            "duplicate_scenes": sum(1 for d in duplicates if d["source"] == src),
            "library_warnings_silenced": sum(sc.diagnostics.get("library_warnings", 0) for sc in mine),
            "windows_on_ego_path": sum(sc.diagnostics.get("ego_path_windows", 0) for sc in mine),
            "merge_geometry_faults": sum(sc.diagnostics.get("merge_geometry_faults", 0) for sc in mine),
            "lane_width_fallbacks": sum(sc.diagnostics.get("lane_width_fallbacks", 0) for sc in mine),
            "pseudo_ego_scenes": sum(1 for sc in mine if sc.pseudo_ego),
        }
    return out


def relative_to_root(path: str, root: Path) -> str:
    """``path`` relative to the data root: lexically first (a file inside a folder linked into the root keeps
    its place under the root), else after resolving links, else as given."""
    try:
        return str(Path(os.path.abspath(path)).relative_to(os.path.abspath(root)))
    except ValueError:
        pass
    try:
        return str(Path(path).resolve().relative_to(root.resolve()))
    except ValueError:
        return str(path)


def build_corpus(root: Path, out: Path, cfg: CorpusConfig | None = None, engine: str = "local",
                 workers: int | None = None, strict: bool = False, readers: tuple[str, ...] | None = None,
                 items: Sequence[tuple[str, str]] | None = None, quiet: bool = False) -> BuildReport:
    """Read every dataset under ``root``, label, split, cap and write the corpus into ``out``.

    Args:
        root: data folder (the layout of ``../shared/data``).
        engine: "local" or "ray"; workers: processes / Ray CPUs (default: all cores).
        strict: any skipped file or track problem fails the build (`CorpusError`), nothing is written.
        readers: restrict to these reader names; items: explicit (reader, path) work items.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    cfg = cfg or CorpusConfig()
    if engine not in RUNNERS:
        raise ValueError(f"unknown engine {engine!r}; known: {list(ENGINES)}")
    root = Path(root)
    check_out(Path(out))  # a file or an unrelated folder is refused before any data is read
    if items is None:
        if not root.is_dir():
            raise FileNotFoundError(f"data folder {root} does not exist")
        items = discover_all(root, readers)
    if not items:
        raise CorpusError(f"no readable dataset files under {root}")
    workers = workers or os.cpu_count() or 1
    t_start = time.perf_counter()
    refused = {}  # special files, symlinks out of the data folder, files over the byte budget: never read
    for r, it in items:
        why = item_problem(it, root)
        if why is not None:
            refused[(r, it)] = ItemResult(r, it, error=OVER_BUDGET + why)
    ran = iter(RUNNERS[engine]([x for x in items if x not in refused], cfg, workers, quiet))
    results = [refused[x] if x in refused else next(ran) for x in items]
    read_seconds = time.perf_counter() - t_start
    skipped: list[tuple[str, str]] = []
    problems: list[str] = []
    issues: list[dict[str, str]] = []
    scenes: list[SceneResult] = []
    seen: set[str] = set()
    for res in results:
        if res.error is not None:
            skipped.append((relative_to_root(res.item, root), res.error))
            if res.damaged:
                problems.append(f"{res.item}: {res.error}")
            continue
        for sc in res.scenes:
            if sc.scene_id in seen:
                skipped.append((relative_to_root(sc.path, root), f"duplicate scene id {sc.scene_id}"))
                problems.append(f"{sc.path}: duplicate scene id {sc.scene_id}")
                continue
            seen.add(sc.scene_id)
            scenes.append(sc)
            for msg in sc.issues:
                issues.append({"file": relative_to_root(sc.path, root), "issue": msg})
                problems.append(f"{sc.path}: {msg}")
    if strict and problems:
        raise CorpusError("strict build failed, nothing written:\n  " + "\n  ".join(problems))
    duplicates = find_duplicates({sc.scene_id: (sc.source, *sc.fingerprint) for sc in scenes}, cfg.label)
    dropped = {d["scene_id"] for d in duplicates}
    source_of = {sc.scene_id: sc.source for sc in scenes}
    shared = find_shared_traffic({sc.scene_id: (sc.ego_id, sc.traffic) for sc in scenes}, cfg.label)
    for pair in shared:  # the same ego and (nearly) all of its traffic under a shift: a copy, dropped
        sid, other = pair["scene_id"], pair["other"]
        if sid in dropped or other in dropped or not pair["ego_shared"]:
            continue
        if pair["shared"] >= cfg.label.dedup_min_overlap * pair["tracks"]:
            duplicates.append({"scene_id": sid, "duplicate_of": other, "source": source_of[sid],
                               "overlap": round(pair["shared"] / max(pair["tracks"], 1), 4)})
            dropped.add(sid)
    duplicates.sort(key=lambda d: d["scene_id"])
    for d in duplicates:
        d["file"] = next(relative_to_root(sc.path, root) for sc in scenes if sc.scene_id == d["scene_id"])
    scenes = [sc for sc in scenes if sc.scene_id not in dropped]  # de-duplicated before the split
    rows = [r for sc in scenes for r in sc.rows]
    if not rows:
        why = [f"{f}: {r}" for f, r in sorted(skipped)] + [f"{d['file']}: {d['issue']}" for d in issues]
        raise CorpusError("no windows could be extracted; nothing written" + (
            ":\n  " + "\n  ".join(why[:50]) + (f"\n  … and {len(why) - 50} more" if len(why) > 50 else "")
            if why else f" ({len(scenes)} scene(s) read, none gave a window)"))
    rows.sort(key=lambda r: (r[1], r[2], r[3]))
    by_source: dict[str, list[str]] = defaultdict(list)
    for sc in scenes:
        if sc.rows:
            by_source[sc.source].append(sc.scene_id)
    with_rows = sorted(s for ids in by_source.values() for s in ids)
    groups = group_scenes(with_rows, [(p["scene_id"], p["other"]) for p in shared])  # shared traffic: one split
    split = split_scenes(by_source, cfg.label, groups)
    keys = [f"{r[1]}\x1f{r[2]}\x1f{r[3]!r}" for r in rows]
    keep = cap_majority([r[5] for r in rows], keys, cfg.label)
    labels_by_scene: dict[str, list[str]] = defaultdict(list)
    for r in rows:  # nominal scenes use every window, before the cap
        labels_by_scene[r[1]].append(r[5])
    rows = [r[:4] + (split[r[1]],) + r[5:] for r, k in zip(rows, keep, strict=True) if k]
    inter = sorted((i for sc in scenes for i in sc.interactions),
                   key=lambda i: (i.scene_id, i.agent_id, i.t0))
    nominal = nominal_scenes(labels_by_scene, cfg)
    chash = cfg.content_hash()
    meta = {"schema_version": SCHEMA_VERSION, "config_hash": chash}
    cols = list(zip(*rows, strict=True))
    wschema = _schema(WINDOW_COLUMNS, meta)
    wtab = pa.Table.from_arrays([pa.array(list(c), type=f.type) for c, f in zip(cols, wschema, strict=True)],
                                schema=wschema)
    icols = [[getattr(i, n) for i in inter] for n, _ in INTERACTION_COLUMNS]
    ischema = _schema(INTERACTION_COLUMNS, meta)
    itab = pa.Table.from_arrays([pa.array(c, type=f.type) for c, f in zip(icols, ischema, strict=True)],
                                schema=ischema)
    label_counts = Counter(r[5] for r in rows)
    source_counts = Counter(r[0] for r in rows)
    diagnostics = label_diagnostics(scenes, [(r[0], r[5]) for sc in scenes for r in sc.rows],
                                    [(r[0], r[5]) for r in rows], duplicates)
    merged = {s: h for s, h in groups.items() if s != h}
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "config_hash": chash,
        "sources": sorted(source_counts),
        "counts": {
            "windows": len(rows),
            "tracks": len({(r[1], r[2]) for r in rows}),
            "scenes": len(split),
            "by_label": {lab: label_counts.get(lab, 0) for lab in LABELS},
            "by_source": dict(sorted(source_counts.items())),
            "windows_before_cap": len(keep),
            "interactions": len(inter),
            "interactions_by_kind": dict(sorted(Counter(i.kind for i in inter).items())),
            "nominal_scenes": len(nominal),
            "positive_tracks": len({(r[1], r[2]) for r in rows if r[5] in POSITIVE_LABELS}),
            "merged_scenes": len(merged),
            "pseudo_ego_scenes": sum(1 for sc in scenes if sc.pseudo_ego and sc.scene_id in split),
            "skipped_files": len(skipped),
            "skipped_over_budget": sum(r.startswith(OVER_BUDGET) for _, r in skipped),
            "issues": len(issues),
        },
        "split": {"train_scenes": sorted(s for s, v in split.items() if v == "train"),
                  "val_scenes": sorted(s for s, v in split.items() if v == "val")},
        "split_by_source": split_composition([(r[0], r[1], r[2], r[4], r[5]) for r in rows]),
        "split_groups": dict(sorted(merged.items())),  # scene → the scene whose split it shares (shared traffic)
        "shared_traffic": [p for p in shared if p["scene_id"] not in dropped and p["other"] not in dropped],
        "pseudo_egos": {sc.scene_id: sc.ego_id for sc in scenes if sc.pseudo_ego and sc.scene_id in split},
        "files": sorted(relative_to_root(it, root) for _, it in items),
        "skipped": [{"file": f, "reason": r} for f, r in sorted(skipped)],
        "duplicates": duplicates,
        "label_diagnostics": diagnostics,
        "issues": sorted(issues, key=lambda d: (d["file"], d["issue"])),
        "vocab": {"labels": list(LABELS), "lanes": list(LANES), "phases": list(PHASES)},
    }
    pq_opts = {"compression": "zstd", "write_statistics": True}
    commit_corpus(Path(out), {  # one unit: a new folder swapped in whole (data/store.py)
        "windows.parquet": lambda p: pq.write_table(wtab, p, **pq_opts),
        "interactions.parquet": lambda p: pq.write_table(itab, p, **pq_opts),
        "nominal_scenes.json": lambda p: p.write_text(json.dumps(nominal, indent=2, sort_keys=False) + "\n"),
    }, manifest)
    return BuildReport(out, len(rows), len(split), len(inter), skipped, time.perf_counter() - t_start,
                       read_seconds)


def split_composition(rows: Sequence[tuple[str, str, str, str, str]]) -> dict[str, dict[str, dict[str, int]]]:
    """split → source → ``scenes``, ``windows``, ``positive_tracks`` (tracks with a block or merge window) of
    (source, scene_id, agent_id, split, label) rows.

    >>> split_composition([("s", "s/a", "1", "train", "merge"), ("s", "s/a", "1", "train", "pass")])
    {'train': {'s': {'scenes': 1, 'windows': 2, 'positive_tracks': 1}}}
    """
    scenes: dict[tuple[str, str], set[str]] = defaultdict(set)
    pos: dict[tuple[str, str], set[tuple[str, str]]] = defaultdict(set)
    windows: Counter[tuple[str, str]] = Counter()
    for src, sid, aid, sp, lab in rows:
        scenes[(sp, src)].add(sid)
        windows[(sp, src)] += 1
        if lab in POSITIVE_LABELS:
            pos[(sp, src)].add((sid, aid))
    out: dict[str, dict[str, dict[str, int]]] = {}
    for sp, src in sorted(windows):
        out.setdefault(sp, {})[src] = {"scenes": len(scenes[(sp, src)]), "windows": windows[(sp, src)],
                                       "positive_tracks": len(pos[(sp, src)])}
    return out


def format_composition(comp: dict[str, dict[str, dict[str, int]]]) -> str:
    """The per-source composition of each split as a table (scenes / windows / positive tracks)."""
    lines = [f"{'split':<6}{'source':<24}{'scenes':>8}{'windows':>9}{'positive tracks':>17}"]
    for sp in sorted(comp):
        tot: Counter[str] = Counter()
        for src, c in sorted(comp[sp].items()):
            lines.append(f"{sp:<6}{src:<24}{c['scenes']:>8}{c['windows']:>9}{c['positive_tracks']:>17}")
            tot.update(c)
        lines.append(f"{sp:<6}{'all':<24}{tot['scenes']:>8}{tot['windows']:>9}{tot['positive_tracks']:>17}")
    return "\n".join(lines)


def corpus_stats(folder: Path) -> dict[str, Any]:
    """The statistics of a built corpus (the `corpus stats --json` contract)."""
    import pyarrow.parquet as pq

    folder = Path(folder)
    wpath = verified_file(folder, "windows.parquet")  # manifest present, every file matches its hash
    try:
        pf = pq.ParquetFile(wpath)
        meta = {k.decode(): v.decode() for k, v in (pf.schema_arrow.metadata or {}).items()}
        t = pf.read(columns=["source", "scene_id", "agent_id", "split", "label"]).to_pydict()
        manifest = json.loads((folder / "manifest.json").read_text())
        inter = pq.read_metadata(folder / "interactions.parquet").num_rows
        nominal = json.loads((folder / "nominal_scenes.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{folder}: unreadable corpus ({exc})") from None
    labels = Counter(t["label"])
    scenes_split: dict[str, set[str]] = {"train": set(), "val": set()}
    for s, sp in zip(t["scene_id"], t["split"], strict=True):
        scenes_split[sp].add(s)
    return {
        "windows": len(t["label"]),
        "tracks": len(set(zip(t["scene_id"], t["agent_id"], strict=True))),
        "scenes": len(set(t["scene_id"])),
        "by_label": {lab: labels.get(lab, 0) for lab in LABELS},
        "by_source": dict(sorted(Counter(t["source"]).items())),
        "split": {"train_scenes": sorted(scenes_split["train"]), "val_scenes": sorted(scenes_split["val"])},
        "interactions": int(inter),
        "nominal_scenes": len(nominal),
        "schema_version": meta.get("schema_version", ""),
        "config_hash": meta.get("config_hash", ""),
        "positive_tracks": len({(s, a) for s, a, lab in zip(t["scene_id"], t["agent_id"], t["label"], strict=True)
                                if lab in POSITIVE_LABELS}),
        "split_by_source": split_composition(list(zip(t["source"], t["scene_id"], t["agent_id"], t["split"],
                                                      t["label"], strict=True))),
        "merged_scenes": len(manifest.get("split_groups", {})),
        "duplicate_scenes": len(manifest.get("duplicates", [])),
        "pseudo_ego_scenes": len(manifest.get("pseudo_egos", {})),
    }


def format_table(folder: Path) -> str:
    """Label distribution per source, like the paper's table (windows and share)."""
    import pyarrow.parquet as pq

    t = pq.read_table(Path(folder) / "windows.parquet", columns=["source", "label", "split"]).to_pydict()
    sources = sorted(set(t["source"]))
    cnt = Counter(zip(t["label"], t["source"], strict=True))
    tot = Counter(t["label"])
    n = len(t["label"])
    head = f"{'label':<10}" + "".join(f"{s[:22]:>24}" for s in sources) + f"{'total':>9}{'share':>8}"
    lines = [head, "-" * len(head)]
    for lab in sorted(LABELS, key=lambda lab: -tot.get(lab, 0)):
        lines.append(f"{lab:<10}" + "".join(f"{cnt.get((lab, s), 0):>24}" for s in sources)
                     + f"{tot.get(lab, 0):>9}{tot.get(lab, 0) / max(n, 1):>8.1%}")
    per_src = Counter(t["source"])
    lines.append("-" * len(head))
    lines.append(f"{'all':<10}" + "".join(f"{per_src[s]:>24}" for s in sources) + f"{n:>9}{1:>8.0%}")
    split = Counter(t["split"])
    lines.append(f"windows: train {split.get('train', 0)}, val {split.get('val', 0)}")
    return "\n".join(lines)


def windows_per_second(report: BuildReport) -> float:
    return report.windows / max(report.seconds, 1e-9)


__all__ = ["WINDOW_COLUMNS", "BuildReport", "CorpusError", "build_corpus", "corpus_stats", "format_composition",
           "format_table", "label_windows", "np", "split_composition", "window_kinematics"]
