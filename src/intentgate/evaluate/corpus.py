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
