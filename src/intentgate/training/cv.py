"""Grouped cross-validation: held-out scores of models fitted without the held-out scenes or datasets.

The folds are `intentgate.intent.splits.group_folds` (seeded scene folds, or one dataset per fold). The cheap
models (`intentgate.intent.classical`) are cross-validated here in seconds (`grouped_cv`, `out_of_fold`); the
LM's recipe, one adapter trained per fold, is `intentgate.training.lm_cv` (hours). Both give `HeldOut` scores,
summarised by `summarize_folds` with τ of each fold fitted on the other folds' held-out logits (cross-fitted)
and compared window for window by `paired_accuracy`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..intent.calibration import DegenerateFitError, evaluate_logits, fit_temperature
from ..intent.classical import ClassicalConfig, ClassicalIntentModel, blend_logits
from ..intent.splits import Split, group_folds, load_split
from ..types import LABELS

__all__ = ["HeldOut", "blend_heldout", "cv_rows", "grouped_cv", "grouped_cv_heldout", "out_of_fold",
           "paired_accuracy", "scene_composition", "score", "summarize_folds"]


@dataclass(frozen=True)
class HeldOut:
    """One fold's held-out windows as scored by one model."""

    held: tuple[str, ...]  # held-out scene ids or source names
    z: np.ndarray  # (n, 5) logits
    y: np.ndarray  # (n,) labels
    scenes: tuple[str, ...]  # (n,) scene of each window


def score(model: Any, records: Sequence[str], batch_size: int = 32, progress: bool = True) -> np.ndarray:
    """(n, 5) logits of ``records`` in batches (tqdm progress)."""
    from tqdm.auto import tqdm

    out = np.zeros((len(records), len(LABELS)))
    for i in tqdm(range(0, len(records), batch_size), disable=not progress, desc="score", unit="batch"):
        out[i:i + batch_size] = model.logits(records[i:i + batch_size])
    return out


def grouped_cv(corpus: str | os.PathLike[str], config: ClassicalConfig, by: str = "scene",
               folds: int = 5, seed: int = 0) -> list[dict[str, Any]]:
    """Cross-validation over all windows with groups kept whole: ``by="scene"`` (``folds`` folds of
    scenes, `group_folds`) or ``by="source"`` (leave one dataset out).

    τ of each fold is fitted on the other folds' held-out logits (`summarize_folds`), as in the LM's
    CV: fitted on the training fold itself it would be the in-sample τ of a model that fits its training
    windows far better than new ones (gbm's NLL came out 1.7 that way). Accuracy does not depend on τ.
    Returns one row per fold: held-out group(s), n, accuracy, NLL, ECE, τ, per-label accuracy.
    """
    return cv_rows(grouped_cv_heldout(corpus, config, by, folds, seed), by)


def grouped_cv_heldout(corpus: str | os.PathLike[str], config: ClassicalConfig, by: str = "scene",
                       folds: int = 5, seed: int = 0) -> list[HeldOut]:
    """Each fold's held-out `HeldOut` scores (a model fitted on the other folds); see `grouped_cv`."""
    sp = load_split(corpus, "all", config.record_column)
    keys = sp.scenes if by == "scene" else sp.sources
    out = []
    for g, test, m in out_of_fold(sp, keys, config, by, folds, seed):
        te = sp.subset(np.flatnonzero(test))
        out.append(HeldOut(tuple(g), m.logits(te.records), te.labels, te.scenes))
    return out


def out_of_fold(sp: Split, keys: Sequence[str], config: ClassicalConfig, by: str = "scene", folds: int = 5,
                seed: int = 0) -> Iterator[tuple[list[str], np.ndarray, ClassicalIntentModel]]:
    """``(held-out groups, held-out mask (n,), model fitted on the rest)`` for each `group_folds` fold of
    the split ``sp`` (a `Split`; ``keys`` its windows' scenes or sources). A fold is skipped where
    the rest holds fewer than two labels or the held-out part is empty."""
    arr = np.array(keys, dtype=object)
    for g in group_folds(list(keys), by, folds, seed):
        test = np.isin(arr, g)
        rest = np.flatnonzero(~test)
        if len(set(sp.labels[rest].tolist())) < 2 or not test.any():
            continue
        tr = sp.subset(rest)
        yield g, test, ClassicalIntentModel.fit(tr.records, tr.labels, config)


def blend_heldout(parts: Sequence[Sequence[HeldOut]]) -> list[HeldOut]:
    """The blend's `HeldOut` scores from its members' (`grouped_cv_heldout` of each of
    `classical.BLEND_CONFIGS`, same corpus, grouping and folds): per fold, the mean of the log-probabilities."""
    out = []
    for folds in zip(*parts, strict=True):
        f0 = folds[0]
        if any(f.held != f0.held or not np.array_equal(f.y, f0.y) for f in folds):
            raise ValueError("blend members were cross-validated on different folds")
        out.append(HeldOut(f0.held, blend_logits([f.z for f in folds]), f0.y, f0.scenes))
    return out


def cv_rows(scores: list[HeldOut], by: str) -> list[dict[str, Any]]:
    """`summarize_folds` of held-out scores, each row naming its held-out group(s)."""
    rows = summarize_folds([h.z for h in scores], [h.y for h in scores])
    for row, h in zip(rows, scores, strict=True):
        row["held_out"] = list(h.held) if by == "source" else f"{len(h.held)} scenes"
    return rows


def scene_composition(scenes: Sequence[str]) -> dict[str, Any]:
    """How many scenes a split's windows come from and how much of it the largest one is.

    The val split's figures are means over windows, so a scene holding half the windows is half of
    every figure (the shared corpus's val split: 546 of 1,178 windows from one nuScenes scene).

    >>> scene_composition(["a", "a", "a", "b"])
    {'scenes': 2, 'largest_scene': 'a', 'largest_windows': 3, 'largest_share': 0.75}
    >>> scene_composition([])["scenes"]
    0
    """
    if len(scenes) == 0:
        return {"scenes": 0, "largest_scene": None, "largest_windows": 0, "largest_share": 0.0}
    names, counts = np.unique(np.asarray(scenes, dtype=object).astype(str), return_counts=True)
    i = int(np.argmax(counts))
    return {"scenes": len(names), "largest_scene": str(names[i]), "largest_windows": int(counts[i]),
            "largest_share": round(float(counts[i]) / len(scenes), 4)}


def paired_accuracy(a: list[HeldOut], b: list[HeldOut], draws: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Accuracy of ``a`` minus ``b`` on the same held-out windows, with a scene-cluster bootstrap 95 % CI.

    Windows of one scene are correlated, so scenes (not windows) are resampled; ``a`` and ``b`` must hold
    the same folds, windows and labels in the same order (both from `group_folds` with the same seed).
    """
    if len(a) != len(b):
        raise ValueError(f"{len(a)} folds against {len(b)}")
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    diff: list[np.ndarray] = []
    scenes: list[str] = []
    for k, (fa, fb) in enumerate(zip(a, b, strict=True)):
        if fa.scenes != fb.scenes or not np.array_equal(fa.y, fb.y):
            raise ValueError(f"fold {k}: the two models were scored on different windows or labels")
        diff.append((fa.z.argmax(1) == fa.y).astype(float) - (fb.z.argmax(1) == fb.y).astype(float))
        scenes += [str(sc) for sc in fa.scenes]
    d = np.concatenate(diff) if diff else np.zeros(0)
    if not len(d):
        raise ValueError("no held-out windows to compare")
    keys = sorted(set(scenes))
    index = {sc: i for i, sc in enumerate(keys)}
    inv = np.array([index[sc] for sc in scenes], dtype=np.int64)
    per_sum, per_n = np.bincount(inv, weights=d), np.bincount(inv).astype(float)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(keys), size=(draws, len(keys)))
    boot = per_sum[pick].sum(1) / per_n[pick].sum(1)
    lo, hi = np.quantile(boot, [0.025, 0.975])
    return {"diff": float(d.mean()), "ci95": [float(lo), float(hi)], "n": int(len(d)), "scenes": int(len(keys)),
            "a_only_right": int((d > 0).sum()), "b_only_right": int((d < 0).sum()), "draws": draws}


def summarize_folds(zs: list[np.ndarray], ys: list[np.ndarray]) -> list[dict[str, Any]]:
    """Per-fold metrics with τ of each fold fitted on the other folds' held-out logits (cross-fitted).

    With one fold there is nothing to cross-fit from: τ = 1. A degenerate fit (`DegenerateFitError`) keeps
    τ = 1 and sets ``tau_degenerate``.
    """
    if len(zs) != len(ys):
        raise ValueError(f"{len(zs)} logit arrays but {len(ys)} label arrays")
    rows = []
    for k, (z, y) in enumerate(zip(zs, ys, strict=True)):
        if len(z) != len(y) or (len(z) and np.shape(z)[1] != len(LABELS)):
            raise ValueError(f"fold {k}: logits {np.shape(z)} do not match {len(y)} labels × {len(LABELS)}")
        others = [i for i in range(len(zs)) if i != k and len(zs[i])]
        tau, degenerate = 1.0, False
        if others:
            try:
                tau = fit_temperature(np.concatenate([zs[i] for i in others]),
                                      np.concatenate([ys[i] for i in others])).tau
            except DegenerateFitError:  # kept at τ = 1 and flagged: its NLL/ECE are not calibrated figures
                degenerate = True
        met = evaluate_logits(z, y, tau)
        rows.append({"fold": k, "n": met.n, "accuracy": met.accuracy, "nll": met.nll, "ece": met.ece, "tau": tau,
                     "tau_degenerate": degenerate, "per_label": met.per_label})
    return rows
