"""Out-of-fold intent models for the evidence (docs/spec.md §9): every scene scored by a model that never saw it.

The scene folds are `intent cv`'s (`intent.splits.group_folds`, 5 folds, seed 0, over every window of the corpus);
fold k's model is a cheap model (``classical``, ``gbm``, ``gbm+logreg``) fitted on the windows of every other
fold, with a cross-fitted τ: fitted on the held-out logits of the *other* folds' models (as `intent cv` does),
so no label of fold k's scenes enters fold k's model or its τ. Each fold is written to
``DIR/fold{k}/`` (``fold.json`` and one classical folder per member) and loads as the registered intent model
``fold`` (`FoldIntentModel`), which knows the scenes it trained on and refuses to score them
(`FoldIntentModel.check_held_out`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import content_hash
from ..intent import register_model

#: Folds and seed of the out-of-fold evidence: `intent cv`'s defaults.
FOLDS = 5
SEED = 0
FOLD_JSON = "fold.json"


class HeldOutError(ValueError):
    """A fold model was asked to score a scene it trained on."""


class FoldIntentModel:
    """One fold's cheap model (one member, or the blend of several), its cross-fitted τ and its scenes."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from ..intent.classical import BlendIntentModel, ClassicalIntentModel

        d = Path(path)
        try:
            blob = json.loads((d / FOLD_JSON).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"fold model {d}: no readable {FOLD_JSON} ({exc}); rerun `intentgate report` into a "
                             "fresh --out to refit the folds") from None
        if content_hash({k: v for k, v in blob.items() if k != "hash"}) != blob.get("hash"):
            raise ValueError(f"fold model {d / FOLD_JSON}: content hash mismatch (edited or corrupt)")
        members = [ClassicalIntentModel.load(d / m) for m in blob["members"]]
        self.model: Any = members[0] if len(members) == 1 else BlendIntentModel(members)
        self.tau = float(blob["tau"])
        self.fold = int(blob["fold"])
        self.spec = str(blob["spec"])
        self.held_out = frozenset(blob["held_out"])
        self.trained_on = frozenset(blob["trained_on"])
        self.model_id = f"fold{self.fold}/{blob['folds']}-{self.spec}@{blob['hash']}"

    def logits(self, records: Sequence[str]) -> np.ndarray:
        return np.asarray(self.model.logits(records), dtype=np.float64)

    @property
    def record_column(self) -> str:
        return str(self.model.record_column)

    def check_held_out(self, scene_id: str) -> None:
        """Raise `HeldOutError` when ``scene_id`` is one of the scenes this model was fitted on."""
        if scene_id in self.trained_on:
            raise HeldOutError(f"{self.model_id} was fitted on scene {scene_id!r}: it scores only its held-out "
                               f"scenes (fold {self.fold})")


register_model("fold", lambda path: FoldIntentModel(path))


@dataclass(frozen=True, slots=True)
class FoldSet:
    """The fold models of one cheap model on one corpus."""

    spec: str  # cheap model CLI name
    key: str  # content hash of (spec, corpus data, folds, seed)
    paths: tuple[str, ...]  # one folder per fold
    scene_fold: dict[str, int]  # every corpus scene → the fold that holds it out

    @property
    def model_id(self) -> str:
        return f"oof{len(self.paths)}({self.spec})@{self.key}"

    def models(self) -> tuple[tuple[str, tuple[tuple[str, str], ...]], ...]:
        """Each fold as the (name, kwargs) `create_model` takes."""
        return tuple(("fold", (("path", p),)) for p in self.paths)


def fit_fold_models(corpus: str | os.PathLike[str], spec: str, out: str | os.PathLike[str],
                    folds: int = FOLDS, seed: int = SEED) -> FoldSet:
    """Fit (or reuse, when ``out`` holds them for the same data) the fold models of ``spec`` on ``corpus``."""
    from ..intent.calibration import fit_temperature
    from ..intent.classical import ClassicalIntentModel, blend_logits, cheap_configs
    from ..intent.splits import data_hash, group_folds, load_split

    configs = cheap_configs(spec)
    col = configs[0].record_column
    dh = data_hash(corpus, col)
    key = content_hash((spec, dh, folds, seed, [content_hash(c) for c in configs]))
    root = Path(out) / key
    sp = load_split(corpus, "all", col)
    groups = group_folds(list(sp.scenes), "scene", folds, seed)
    scene_fold = {s: k for k, g in enumerate(groups) for s in g}
    paths = tuple(str(root / f"fold{k}") for k in range(len(groups)))
    if all((Path(p) / FOLD_JSON).is_file() for p in paths):
        try:
            for p in paths:
                FoldIntentModel(p)
            return FoldSet(spec, key, paths, scene_fold)
        except ValueError:
            pass  # damaged: refit below
    arr = np.array(sp.scenes, dtype=object)
    members: list[list[ClassicalIntentModel]] = [[] for _ in groups]
    held: list[np.ndarray] = []
    for k, g in enumerate(groups):
        test = np.isin(arr, g)
        held.append(test)
        tr = sp.subset(np.flatnonzero(~test))
        members[k] = [ClassicalIntentModel.fit(tr.records, tr.labels, c) for c in configs]
    zs, ys = [], []
    for k, test in enumerate(held):
        te = sp.subset(np.flatnonzero(test))
        z = [m.logits(te.records) for m in members[k]]
        zs.append(z[0] if len(z) == 1 else blend_logits(z))
        ys.append(te.labels)
    all_scenes = sorted(set(sp.scenes))
    for k, g in enumerate(groups):
        others = [j for j in range(len(groups)) if j != k]
        tau = fit_temperature(np.concatenate([zs[j] for j in others]), np.concatenate([ys[j] for j in others])).tau
        d = Path(paths[k])
        names = []
        for i, m in enumerate(members[k]):
            m.save(d / f"member{i}")
            names.append(f"member{i}")
        gs = set(g)
        blob: dict[str, Any] = {"spec": spec, "fold": k, "folds": len(groups), "seed": seed, "data_hash": dh,
                                "record_column": col, "tau": float(tau), "members": names, "held_out": sorted(gs),
                                "trained_on": [s for s in all_scenes if s not in gs]}
        blob["hash"] = content_hash(blob)
        (d / FOLD_JSON).write_text(json.dumps(blob, indent=1))
    return FoldSet(spec, key, paths, scene_fold)
