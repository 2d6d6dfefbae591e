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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..types import LABELS

__all__ = ["HELDOUT", "LmFoldJob", "lm_grouped_cv", "summarize_folds"]

#: Held-out logits of one finished fold (``z`` (n, 5), ``y`` (n,), ``scenes`` (n,)).
HELDOUT = "heldout.npz"
#: What the fold was (config hash, corpus hash, held-out groups); a mismatch on rerun is refused.
FOLD_JSON = "fold.json"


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


def _fold_identity(job: LmFoldJob, c_hash: str) -> dict[str, Any]:
    from .lmconfig import TrainConfig

    return {"fold": job.fold, "by": job.by, "held_out": sorted(job.held), "corpus_hash": c_hash,
            "config_hash": TrainConfig.from_dict(job.config).content_hash(), "runtime": job.runtime}


def run_fold(job: LmFoldJob) -> dict[str, Any]:
    """Train (or resume) and score one fold; returns its identity plus the held-out count."""
    os.environ["INTENTGATE_THREADS"] = str(job.threads)
    from . import create_model
    from .cli import score
    from .lmconfig import TrainConfig
    from .train import corpus_hash, load_split, train, update_adapter_meta

    cfg = TrainConfig.from_dict(job.config)
    out = Path(job.out)
    c_hash = corpus_hash(job.corpus)
    ident = _fold_identity(job, c_hash)
    out.mkdir(parents=True, exist_ok=True)
    fj = out / FOLD_JSON
    if fj.is_file():
        old = json.loads(fj.read_text())
        if old != ident:
            diff = {k: (old.get(k), v) for k, v in ident.items() if old.get(k) != v}
            raise ValueError(f"{out} holds another fold (was → now: {diff}); use a fresh --out")
    else:
        fj.write_text(json.dumps(ident, indent=1) + "\n")
    if (out / HELDOUT).is_file():
        return ident | {"n": int(len(np.load(out / HELDOUT)["y"]))}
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


def lm_grouped_cv(corpus: str | os.PathLike[str], adapter: str | os.PathLike[str], out: str | os.PathLike[str],
                  by: str = "scene", folds: int = 5, seed: int = 0, workers: int = 2, threads: int = 1,
                  base: str | None = None, runtime: str = "auto", max_steps: int | None = None,
                  quiet: bool = False) -> list[dict[str, Any]]:
    """Cross-validate the training recipe of ``adapter`` with groups kept whole; rows as `grouped_cv`.

    ``max_steps`` overrides the recipe's step count (a changed config: a different config hash, recorded
    per fold). Returns one row per fold (held-out groups, n, accuracy, NLL, ECE, cross-fitted τ, per label).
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
    held = [dict(np.load(Path(j.out) / HELDOUT, allow_pickle=False)) for j in jobs]
    rows = summarize_folds([h["z"] for h in held], [h["y"] for h in held])
    for row, ident, job in zip(rows, idents, jobs):
        row["held_out"] = list(job.held) if by == "source" else f"{len(job.held)} scenes"
        row["config_hash"] = ident["config_hash"]
        row["corpus_hash"] = ident["corpus_hash"]
        row["runtime"] = str(held[job.fold]["runtime"])
    return rows


def summarize_folds(zs: list[np.ndarray], ys: list[np.ndarray]) -> list[dict[str, Any]]:
    """Per-fold metrics with τ of each fold fitted on the other folds' held-out logits (cross-fitted).

    With one fold there is nothing to cross-fit from: τ = 1. A degenerate fit (`DegenerateFitError`) keeps
    τ = 1 and sets ``tau_degenerate``.
    """
    from .calibration import DegenerateFitError, evaluate_logits, fit_temperature

    if len(zs) != len(ys):
        raise ValueError(f"{len(zs)} logit arrays but {len(ys)} label arrays")
    rows = []
    for k, (z, y) in enumerate(zip(zs, ys)):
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
