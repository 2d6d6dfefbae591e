"""Read a built corpus back for evaluation: its tables, and the scenes re-read from the files it lists.

The corpus manifest lists the data files relative to the data root it was built from. The root is
``--data`` when given, else the first of `DATA_ROOT_CANDIDATES` (relative to the working directory)
that holds the manifest's first file. Re-reading uses the same readers and the same `CorpusConfig`
(its hash must equal the manifest's, otherwise the re-derived descriptors would not be the corpus's).
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..data.config import CorpusConfig
from ..data.mining import Interaction

#: Where the data root is looked for when ``--data`` is not given (relative to the working directory).
DATA_ROOT_CANDIDATES: tuple[str, ...] = ("../shared/data", "data", "../data")
#: Environment variable naming the data root (overrides the candidates).
DATA_ROOT_ENV = "INTENTGATE_DATA"


@dataclass(frozen=True, slots=True)
class CorpusTables:
    """What the evaluation needs from a corpus folder."""

    folder: Path
    manifest: dict[str, Any]
    interactions: tuple[Interaction, ...]
    windows: Any  # pandas.DataFrame of windows.parquet
    nominal_scenes: tuple[str, ...]

    @property
    def config_hash(self) -> str:
        return str(self.manifest.get("config_hash", ""))


def read_corpus(folder: Path) -> CorpusTables:
    """Load manifest, interactions and windows after every file matched its manifest hash
    (`store.verify_corpus`); a missing, unreadable or changed corpus raises a one-line error."""
    import pyarrow.parquet as pq

    from ..data.store import verify_corpus

    folder = Path(folder)
    man = folder / "manifest.json"
    if not man.is_file():
        raise FileNotFoundError(f"{man} does not exist (build the corpus first: intentgate corpus build)")
    manifest = verify_corpus(folder)  # CorpusIntegrityError (a ValueError) names the file that changed
    try:
        it = pq.read_table(folder / "interactions.parquet").to_pydict()
        windows = pq.read_table(folder / "windows.parquet").to_pandas()
        nominal = tuple(json.loads((folder / "nominal_scenes.json").read_text()))
    except (OSError, ValueError) as exc:
        raise ValueError(f"{folder}: unreadable corpus ({exc})") from None
    inter = tuple(Interaction(s, sc, a, k, float(t)) for s, sc, a, k, t in
                  zip(it["source"], it["scene_id"], it["agent_id"], it["kind"], it["t0"], strict=True))
    return CorpusTables(folder, manifest, inter, windows, nominal)


def resolve_data_root(tables: CorpusTables, data: Path | None) -> Path:
    """The data root the manifest's file list is relative to."""
    files = tables.manifest.get("files") or []
    if not files:
        raise ValueError(f"{tables.folder}/manifest.json lists no data files")
    cands = [Path(data)] if data is not None else (
        [Path(os.environ[DATA_ROOT_ENV])] if os.environ.get(DATA_ROOT_ENV) else
        [Path(c) for c in DATA_ROOT_CANDIDATES])
    for c in cands:
        if (c / files[0]).exists():
            return c
    raise FileNotFoundError(f"cannot find the data files the corpus lists (e.g. {files[0]}) under "
                            f"{', '.join(map(str, cands))}; pass --data DIR")


def check_config(tables: CorpusTables, cfg: CorpusConfig) -> None:
    """Refuse a corpus built under another corpus configuration."""
    if tables.config_hash and tables.config_hash != cfg.content_hash():
        raise ValueError(f"corpus {tables.folder} was built under corpus config {tables.config_hash}, this "
                         f"code has {cfg.content_hash()}: rebuild it (intentgate corpus build)")


def work_items(tables: CorpusTables, root: Path) -> list[tuple[str, str]]:
    """(reader, item path) for every file the manifest lists that a reader discovers, in manifest order."""
    from ..data.readers import discover_all

    listed = set(tables.manifest.get("files") or [])
    items = []
    from ..data.corpus import relative_to_root

    for reader, item in discover_all(root):
        rel = relative_to_root(item, root)
        if rel in listed:
            items.append((reader, item))
    return items


def interactions_by_scene(tables: CorpusTables) -> dict[str, list[Interaction]]:
    out: dict[str, list[Interaction]] = defaultdict(list)
    for it in tables.interactions:
        out[it.scene_id].append(it)
    return dict(out)


def windows_by_scene(tables: CorpusTables) -> dict[str, list[tuple[float, str]]]:
    """(t, label) of every labelled window, per scene id (what the open-loop scoring excludes and counts)."""
    out: dict[str, list[tuple[float, str]]] = defaultdict(list)
    for sid, tt, lab in zip(tables.windows["scene_id"].tolist(), tables.windows["t"].tolist(),
                            tables.windows["label"].tolist(), strict=True):
        out[sid].append((float(tt), lab))
    return dict(out)


def load_corpus_case(folder: Path, key: str, data: Path | None = None, control: bool = False,
                     progress: Any = None) -> Any:
    """One fault-injection case of ``intentgate report`` rebuilt from a corpus, to replay it with cycle logs.

    ``key`` is ``SOURCE/SCENE/AGENT`` (the scene id and the agent id of a mined interaction), optionally
    ``@T0`` in seconds when the agent has several interactions, or the report's case key
    ``SCENE|AGENT|KIND|T0_MS``. The scene is re-read from the data file the corpus lists (scanning that source's files),
    the case built exactly as the report builds it (`cases.build_cases`); ``control``: its uninjected
    control. Every failure is a one-line error naming the key.
    """
    from ..data.features import scene_features
    from ..data.readers import get_reader
    from .cases import build_cases, uninjected
    from .config import EvalConfig

    if "|" in key:  # the report's case key: SCENE|AGENT|KIND|T0_MS
        parts = key.split("|")
        if len(parts) != 4 or not parts[3].lstrip("-").isdigit():
            raise ValueError(f"corpus case {key!r}: expected SCENE|AGENT|KIND|T0_MS (the report's case key)")
        base, t_s = f"{parts[0]}/{parts[1]}", f"{int(parts[3]) / 1000:g}"
    else:
        base, _, t_s = key.partition("@")
    scene_id, _, agent = base.rpartition("/")
    if not scene_id or not agent:
        raise ValueError(f"corpus case {key!r}: expected SOURCE/SCENE/AGENT[@T0] (e.g. from the report's cases.csv)")
    tables = read_corpus(Path(folder))
    cfg = CorpusConfig()
    check_config(tables, cfg)
    mine = [it for it in tables.interactions if it.scene_id == scene_id and it.agent_id == agent]
    if t_s:
        try:
            t0 = float(t_s)
        except ValueError:
            raise ValueError(f"corpus case {key!r}: T0 {t_s!r} is not a number of seconds") from None
        mine = [it for it in mine if abs(it.t0 - t0) < 0.051]
    if not mine:
        near = sorted({f"{it.scene_id}/{it.agent_id}@{it.t0:g}" for it in tables.interactions
                       if it.scene_id == scene_id})[:8]
        raise ValueError(f"corpus case {key!r}: no mined interaction of agent {agent!r} in scene {scene_id!r}"
                         + (f"; that scene has {', '.join(near)}" if near else f" (no scene {scene_id!r} in "
                                                                             f"{tables.folder})"))
    if len(mine) > 1:
        raise ValueError(f"corpus case {key!r}: {len(mine)} interactions of that agent; add @T0, one of "
                         + ", ".join(f"{it.t0:g}" for it in mine))
    it = mine[0]
    root = resolve_data_root(tables, data)
    items = work_items(tables, root)
    cands = [(r, p) for r, p in items if r == it.source.split("-")[0]] or items  # that source's reader first
    ec = EvalConfig()
    for r, p in cands:
        if progress is not None:
            progress(p)
        try:
            scenes = get_reader(r).read(p, cfg)
        except Exception:  # noqa: BLE001 - a file the corpus skipped: not the one
            continue
        for sc in scenes:
            if sc.scene_id != scene_id:
                continue
            built, skipped = build_cases(sc, scene_features(sc, cfg), [it], cfg, ec.injection)
            if not built:
                why = skipped[0].reason if skipped else "not built"
                raise ValueError(f"corpus case {key!r}: the report skips it ({why})")
            return uninjected(built[0]) if control else built[0]
    raise FileNotFoundError(f"corpus case {key!r}: scene {scene_id!r} is in the corpus but in none of its data files "
                            f"under {root} (pass --data DIR: the data it was built from)")
