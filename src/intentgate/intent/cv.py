"""Grouped cross-validation of the LM *recipe*: one adapter trained per fold, scored on the held-out groups.

`grouped_cv` in :mod:`.classical` cross-validates the cheap models in seconds; this is its LM twin and
takes hours on a CPU, so it is built to be run in the background and resumed:

- the folds are the cheap models' folds (`group_folds`, same seed), so ``intent cv --model lm --model gbm``
  compares the models window for window;
- each fold trains the recipe of a given adapter (its stored `TrainConfig`, unchanged: same config hash) on
  the other folds' windows into ``out/fold{k}`` with resumable checkpoints, then scores its held-out windows
  with the shipped runtime (ONNX Runtime int8 on CPU) and saves the logits to ``out/fold{k}/heldout.npz``;
  a rerun skips finished folds and resumes unfinished ones;
- τ of fold k is fitted on the *other* folds' held-out logits (cross-fitted): no held-out label of fold
  k touches its model or its τ, and the model still trains on every window outside fold k. Accuracy does
  not depend on τ; NLL and ECE do.

Folds run on a process pool (`pool_map`), each worker with ``threads`` torch threads: two one-thread
workers give this project's 2-core CPU the most throughput.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..types import LABELS

__all__ = ["HELDOUT", "HeldOut", "LmFoldJob", "cv_rows", "lm_cv_rows", "lm_grouped_cv", "lm_heldout", "paired_accuracy",
           "scene_composition", "summarize_folds"]

#: Held-out logits of one finished fold (``z`` (n, 5), ``y`` (n,), ``scenes`` (n,)).
HELDOUT = "heldout.npz"
#: What the fold was (config hash, corpus and data hash, held-out groups); a mismatch on rerun is refused.
FOLD_JSON = "fold.json"


@dataclass(frozen=True)
class HeldOut:
    """One fold's held-out windows as scored by one model."""

    held: tuple[str, ...]  # held-out scene ids or source names
    z: np.ndarray  # (n, 5) logits
    y: np.ndarray  # (n,) labels
    scenes: tuple[str, ...]  # (n,) scene of each window


@dataclass(frozen=True)
class LmFoldJob:
    """One fold: train ``config`` on everything but ``held`` groups, score ``held``."""

    corpus: str
    config: dict[str, Any]  # TrainConfig.to_dict()
    out: str  # fold directory
    fold: int
    by: str  # "scene" or "source"
    held: tuple[str, ...]  # held-out scene ids or source names
    base: str | None = None
    threads: int = 1
    runtime: str = "auto"


#: Fields of a fold's identity that name how it was scored, not what was trained: a fold that differs
#: only in these is scored again with its trained adapter (e.g. after an int8 export change).
SCORING_FIELDS = ("runtime", "export_version")


def _fold_identity(job: LmFoldJob, c_hash: str, d_hash: str) -> dict[str, Any]:
    from .fastpath import EXPORT_VERSION
    from .lmconfig import TrainConfig

    return {"fold": job.fold, "by": job.by, "held_out": sorted(job.held), "corpus_hash": c_hash,
            "data_hash": d_hash, "config_hash": TrainConfig.from_dict(job.config).content_hash(),
            "runtime": job.runtime, "export_version": EXPORT_VERSION}


def same_data(old: dict[str, Any], ident: dict[str, Any]) -> bool:
    """Whether a fold recorded as ``old`` read the data of ``ident`` from another corpus file: the corpus
    hashes differ and both record the same `train.data_hash` (e.g. a schema-1.1 rebuild of a v4 run's
    corpus). Such a fold is reused as it is, named by the corpus it was trained on."""
    return (old.get("corpus_hash") != ident["corpus_hash"] and old.get("data_hash") is not None
            and old.get("data_hash") == ident["data_hash"])


def run_fold(job: LmFoldJob) -> dict[str, Any]:
    """Train (or resume) and score one fold with ``job.threads`` torch threads; its identity plus count.

    Run in-process (one worker), it leaves the caller's torch thread count at ``job.threads``.
    """
    old_env = os.environ.get("INTENTGATE_THREADS")
    os.environ["INTENTGATE_THREADS"] = str(job.threads)  # read by train() and the LM runtimes
    try:
        return _run_fold(job)
    finally:
        if old_env is None:
            os.environ.pop("INTENTGATE_THREADS", None)
        else:
            os.environ["INTENTGATE_THREADS"] = old_env


def _run_fold(job: LmFoldJob) -> dict[str, Any]:
    from . import create_model
    from .cli import score
    from .lmconfig import TrainConfig
    from .train import corpus_hash, data_hash, load_split, train, update_adapter_meta

    cfg = TrainConfig.from_dict(job.config)
    out = Path(job.out)
    c_hash = corpus_hash(job.corpus)
    ident = _fold_identity(job, c_hash, data_hash(job.corpus, cfg.record_column))
    out.mkdir(parents=True, exist_ok=True)
    fj = out / FOLD_JSON
    try:
        old = json.loads(fj.read_text()) if fj.is_file() else None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{fj} is unreadable ({exc}): use a fresh --out, or delete that fold to retrain it") from None
    if old is not None and not isinstance(old, dict):
        raise ValueError(f"{fj} is not a fold record (a JSON object): use a fresh --out, or delete that fold")
    if old is not None and same_data(old, ident):
        ident["corpus_hash"] = old["corpus_hash"]  # the corpus its adapter was trained on
    if old is not None:
        diff = {k: (old.get(k), v) for k, v in ident.items() if old.get(k) != v}
        if "data_hash" not in old and "corpus_hash" not in diff:  # a fold from before data hashes: same bytes
            diff.pop("data_hash", None)
        if set(diff) - set(SCORING_FIELDS):
            raise ValueError(f"{out} holds another fold (was → now: {diff}); use a fresh --out")
        if diff:  # same training, scored another way: score again, keep the adapter
            (out / HELDOUT).unlink(missing_ok=True)
    if old != ident:
        fj.write_text(json.dumps(ident, indent=1) + "\n")
    if (out / HELDOUT).is_file():
        with np.load(out / HELDOUT, allow_pickle=False) as f:
            return ident | {"n": len(f["y"])}
    sp = load_split(job.corpus, "all", cfg.record_column)
    keys = np.array(sp.scenes if job.by == "scene" else sp.sources, dtype=object)
    test = np.isin(keys, list(job.held))
    tr, te = sp.subset(np.flatnonzero(~test)), sp.subset(np.flatnonzero(test))
    res = train(cfg, job.corpus, out, base=job.base, resume=True, progress=False, train_split=tr)
    if res.steps < cfg.max_steps:
        raise RuntimeError(f"fold {job.fold}: training stopped at step {res.steps}/{cfg.max_steps}")
    update_adapter_meta(out, cv_fold=ident)
    model = create_model("lm", adapter=out, base=job.base, runtime=job.runtime)
    z = score(model, te.records, progress=False)
    tmp = out / (HELDOUT + ".tmp.npz")
    np.savez(tmp, z=z, y=te.labels, scenes=np.array(te.scenes, dtype=object).astype(str),
             runtime=np.array(getattr(model, "runtime", job.runtime)))
    tmp.replace(out / HELDOUT)  # a killed scoring leaves no half-written held-out file
    return ident | {"n": len(te.labels)}


def lm_heldout(corpus: str | os.PathLike[str], adapter: str | os.PathLike[str], out: str | os.PathLike[str],
               by: str = "scene", folds: int = 5, seed: int = 0, workers: int = 2, threads: int = 1,
               base: str | None = None, runtime: str = "auto", max_steps: int | None = None,
               quiet: bool = False) -> tuple[list[HeldOut], list[dict[str, Any]]]:
    """Train and score every fold of the recipe of ``adapter`` (resumable); ``(held-out scores, identities)``.

    ``max_steps`` overrides the recipe's step count (a changed config: a different config hash, recorded
    per fold).
    """
    from ..parallel import pool_map
    from .classical import group_folds
    from .lm import read_adapter_meta
    from .lmconfig import TrainConfig
    from .train import load_split

    cfg = TrainConfig.from_dict(read_adapter_meta(Path(adapter))["config"])
    if max_steps is not None:
        import dataclasses

        cfg = dataclasses.replace(cfg, max_steps=max_steps)
    sp = load_split(corpus, "all", cfg.record_column)
    groups = group_folds(sp.scenes if by == "scene" else sp.sources, by, folds, seed)
    jobs = [LmFoldJob(str(corpus), cfg.to_dict(), str(Path(out) / f"fold{k}"), k, by, tuple(g), base, threads,
                      runtime) for k, g in enumerate(groups)]
    Path(out).mkdir(parents=True, exist_ok=True)
    idents = pool_map(run_fold, jobs, workers, quiet, "lm folds")
    scores = []
    for job, ident in zip(jobs, idents, strict=True):
        with np.load(Path(job.out) / HELDOUT, allow_pickle=False) as f:
            scores.append(HeldOut(job.held, f["z"], f["y"], tuple(f["scenes"].tolist())))
            ident["runtime"] = str(f["runtime"])
    return scores, idents


def lm_grouped_cv(corpus: str | os.PathLike[str], adapter: str | os.PathLike[str], out: str | os.PathLike[str],
                  by: str = "scene", **kw: Any) -> list[dict[str, Any]]:
    """`lm_heldout` summarised: one row per fold as `grouped_cv` (plus config and corpus hash, runtime)."""
    return lm_cv_rows(*lm_heldout(corpus, adapter, out, by=by, **kw), by)


def lm_cv_rows(scores: list[HeldOut], idents: list[dict[str, Any]], by: str) -> list[dict[str, Any]]:
    """`cv_rows` of the LM's folds, each naming the config and corpus hash and runtime it ran."""
    rows = cv_rows(scores, by)
    for row, ident in zip(rows, idents, strict=True):
        row.update(config_hash=ident["config_hash"], corpus_hash=ident["corpus_hash"], runtime=ident["runtime"])
    return rows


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
    from .calibration import DegenerateFitError, evaluate_logits, fit_temperature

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
