"""The labelled windows intent models are fitted and scored on: corpus splits and their scene folds.

`load_split` reads one split of a corpus (``windows.parquet``, verified against its manifest) as records and
integer labels; `corpus_hash` and `data_hash` name what was read; `group_folds` cuts windows into the seeded
scene folds (or one dataset per fold) that cross-validation, distillation and the evaluation's out-of-fold
models share. Inference (`intentgate.intent.classical`'s corpus-fitted factories) and training
(`intentgate.training`) both read the corpus through here.

>>> Split(("r0", "r1"), np.array([0, 1]), ("a", "b"), ("s0", "s1")).subset(np.array([1])).scenes
('s1',)
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..types import LABELS
from .lmconfig import column_serializer

__all__ = ["DATA_COLUMNS", "Split", "corpus_file", "corpus_hash", "data_hash", "group_folds", "holdout_partition",
           "load_split", "read_records"]


@dataclass(frozen=True, slots=True)
class Split:
    """Records and integer labels of one corpus split."""

    records: tuple[str, ...]  # (n,) serialized records
    labels: np.ndarray  # (n,) int64 indices into LABELS
    sources: tuple[str, ...]  # (n,) data source of each window
    scenes: tuple[str, ...] = ()  # (n,) scene id of each window (empty where unknown)

    def subset(self, idx: np.ndarray) -> Split:
        """The windows at integer indices ``idx`` (k,)."""
        return Split(tuple(self.records[i] for i in idx), self.labels[idx], tuple(self.sources[i] for i in idx),
                     tuple(self.scenes[i] for i in idx) if self.scenes else ())


def corpus_file(corpus: str | os.PathLike[str]) -> Path:
    """``corpus/windows.parquet`` (or a parquet file given directly) once its folder matches its manifest."""
    from ..data.store import verified_file  # refuses a corpus without a manifest or with changed files

    return verified_file(corpus, "windows.parquet")


def corpus_hash(corpus: str | os.PathLike[str]) -> str:
    """12-hex SHA-256 of the corpus parquet bytes."""
    h = hashlib.sha256()
    with corpus_file(corpus).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


#: The corpus columns besides the record column whose content a run reads (`data_hash`).
DATA_COLUMNS: tuple[str, ...] = ("source", "scene_id", "split", "label")


def data_hash(corpus: str | os.PathLike[str], column: str) -> str:
    """12-hex SHA-256 of what a run on ``column`` reads from the corpus: every window's source, scene, split,
    label and ``column`` record, in corpus order.

    `corpus_hash` is over the parquet bytes, so a rebuild that only appends columns (schema 1.1 added
    ``record_v5``) changes it although a v4 run reads the same windows; this hash does not change then, and a
    checkpoint or a cross-validation fold of such a run is reused on the rebuilt corpus
    (`training.train.check_checkpoint_corpus`, `training.lm_cv.run_fold`). A derived column (``record_v4``
    from ``record_v2``) hashes as its derived text, so a corpus that stores it and one that derives it agree.
    """
    cols = read_records(corpus, column, extra=DATA_COLUMNS)
    h = hashlib.sha256()
    for name in (*DATA_COLUMNS, column):
        h.update(json.dumps([str(v) for v in cols[name]], ensure_ascii=False, separators=(",", ":")).encode())
        h.update(b"\0")
    return h.hexdigest()[:12]


def read_records(corpus: str | os.PathLike[str], column: str, extra: Sequence[str] = ()) -> dict[str, list[Any]]:
    """Columns ``extra`` + ``column`` of the corpus as lists; ``record_v3``/``record_v4`` are derived from
    ``record_v2``.

    A corpus without a ``record_v3`` (``record_v4``) column gets it from `intentgate.serialize.reencode`
    of its ``record_v2`` column (the same content, compact layout, v4 with the derived ``tx``; identical
    to serializing v3 or v4 directly).
    """
    import pyarrow.parquet as pq

    from ..serialize import reencode

    column_serializer(column)
    f = corpus_file(corpus)
    names = set(pq.read_schema(f).names)
    derived = {"record_v3": 3, "record_v4": 4}
    src = column if column in names or column not in derived else "record_v2"
    if src not in names:
        raise ValueError(f"corpus {f} has no {src!r} column (columns: {sorted(names)})")
    cols = pq.read_table(f, columns=[*extra, src]).to_pydict()
    if src != column:
        cols[column] = [reencode(r, derived[column]) for r in cols.pop(src)]
    return cols


def load_split(corpus: str | os.PathLike[str], split: str = "train", column: str = "record_v1") -> Split:
    """Read one split (``train``, ``val`` or ``all``) of the corpus; unknown labels raise, and so does ``record_v5``
    on a corpus built before v5."""
    if split not in ("train", "val", "all"):
        raise ValueError(f"split must be train, val or all, got {split!r}")
    if column == "record_v5":  # v5's rate cues are not in the older columns: it cannot be derived like v3 / v4
        import pyarrow.parquet as pq

        f = corpus_file(corpus)
        if column not in pq.read_schema(f).names:
            raise ValueError(f"corpus {f} predates record_v5 (it has no record_v5 column, and v5 cannot be "
                             "derived from the older records); rebuild it with `intentgate corpus build`")
    cols = read_records(corpus, column, extra=("source", "scene_id", "split", "label"))
    f = corpus_file(corpus)
    keep = [i for i, s in enumerate(cols["split"]) if split == "all" or s == split]
    index = {lab: i for i, lab in enumerate(LABELS)}
    bad = {cols["label"][i] for i in keep} - set(index)
    if bad:
        raise ValueError(f"corpus {f} has unknown labels {sorted(bad)}")
    return Split(tuple(cols[column][i] for i in keep),
                 np.array([index[cols["label"][i]] for i in keep], dtype=np.int64),
                 tuple(cols["source"][i] for i in keep), tuple(str(cols["scene_id"][i]) for i in keep))


def holdout_partition(split: Split, fraction: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(train_idx, held_idx, held_scenes)``: a seeded ``fraction`` of each source's scenes held out whole
    (``round(fraction · n)`` of its ``n`` scenes, none from a source with fewer than 2, never all of a source),
    so early stopping watches traffic the run never trains on; the rest of the windows train.

    >>> s = Split(tuple("abcdef"), np.zeros(6, int), ("x",) * 4 + ("y",) * 2, ("s1", "s1", "s2", "s3", "t1", "t2"))
    >>> tr, he, sc = holdout_partition(s, 0.34)
    >>> len(sc), sorted(np.concatenate([tr, he]).tolist()) == list(range(6))
    (2, True)
    """
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    if not split.scenes:
        raise ValueError("the split carries no scene ids: a scene hold-out needs them")
    by_source: dict[str, set[str]] = {}
    for src, sc in zip(split.sources, split.scenes, strict=True):
        by_source.setdefault(src, set()).add(sc)
    held: list[str] = []
    for src in sorted(by_source):
        uniq = sorted(by_source[src])
        k = min(len(uniq) - 1, int(round(fraction * len(uniq)))) if len(uniq) >= 2 else 0
        key = int(hashlib.sha256(src.encode()).hexdigest()[:8], 16)  # per source, whatever else is present
        perm = np.random.default_rng([seed, key]).permutation(len(uniq))
        held += [uniq[j] for j in perm[:k]]
    hs = set(held)
    mask = np.array([sc in hs for sc in split.scenes], dtype=bool)
    return np.flatnonzero(~mask), np.flatnonzero(mask), sorted(held)


def group_folds(keys: Sequence[str], by: str, folds: int = 5, seed: int = 0) -> list[list[str]]:
    """The held-out groups of each fold: ``folds`` seeded groups of scenes (``by="scene"``; each
    window's scene in ``keys``) or one dataset per fold (``by="source"``): the folds of every cross-validation
    (cheap models and the LM), of the distillation teacher and of the evaluation's out-of-fold models.

    >>> group_folds(["a", "a", "b", "c"], "source")
    [['a'], ['b'], ['c']]
    >>> sorted(sum(group_folds(["s1", "s2", "s3", "s4", "s5"], "scene", folds=2), []))
    ['s1', 's2', 's3', 's4', 's5']
    """
    if by not in ("scene", "source"):
        raise ValueError(f"by must be 'scene' or 'source', got {by!r}")
    if folds < 2 and by == "scene":
        raise ValueError(f"folds must be >= 2, got {folds}")
    uniq = sorted(set(keys))
    if by == "source":
        return [[u] for u in uniq]
    perm = np.random.default_rng(seed).permutation(len(uniq))
    return [[uniq[i] for i in perm[f::folds]] for f in range(min(folds, len(uniq)))]

