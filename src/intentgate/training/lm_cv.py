"""Grouped cross-validation of the LM *recipe*: one adapter trained per fold, scored on the held-out groups.

`cv.grouped_cv` cross-validates the cheap models in seconds; this is its LM twin and
takes hours on a CPU, so it is built to be run in the background and resumed:

- the folds are the cheap models' folds (`splits.group_folds`, same seed), so ``intent cv --model lm --model gbm``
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

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..intent import create_model
from ..intent.fastpath import EXPORT_VERSION
from ..intent.lm import read_adapter_meta
from ..intent.lmconfig import TrainConfig
from ..intent.splits import corpus_hash, data_hash, group_folds, load_split
from ..parallel import pool_map
from .cv import HeldOut, cv_rows, score
from .train import train, update_adapter_meta

__all__ = ["FOLD_JSON", "HELDOUT", "LmFoldJob", "lm_cv_rows", "lm_grouped_cv", "lm_heldout", "run_fold"]

#: Held-out logits of one finished fold (``z`` (n, 5), ``y`` (n,), ``scenes`` (n,)).
HELDOUT = "heldout.npz"
#: What the fold was (config hash, corpus and data hash, held-out groups); a mismatch on rerun is refused.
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


#: Fields of a fold's identity that name how it was scored, not what was trained: a fold that differs
#: only in these is scored again with its trained adapter (e.g. after an int8 export change).
SCORING_FIELDS = ("runtime", "export_version")


def _fold_identity(job: LmFoldJob, c_hash: str, d_hash: str) -> dict[str, Any]:
    return {"fold": job.fold, "by": job.by, "held_out": sorted(job.held), "corpus_hash": c_hash,
            "data_hash": d_hash, "config_hash": TrainConfig.from_dict(job.config).content_hash(),
            "runtime": job.runtime, "export_version": EXPORT_VERSION}


def same_data(old: dict[str, Any], ident: dict[str, Any]) -> bool:
    """Whether a fold recorded as ``old`` read the data of ``ident`` from another corpus file: the corpus
    hashes differ and both record the same `splits.data_hash` (e.g. a schema-1.1 rebuild of a v4 run's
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
    cfg = TrainConfig.from_dict(read_adapter_meta(Path(adapter))["config"])
    if max_steps is not None:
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
    """`lm_heldout` summarised: one row per fold as `cv.grouped_cv` (plus config and corpus hash, runtime)."""
    return lm_cv_rows(*lm_heldout(corpus, adapter, out, by=by, **kw), by)


def lm_cv_rows(scores: list[HeldOut], idents: list[dict[str, Any]], by: str) -> list[dict[str, Any]]:
    """`cv_rows` of the LM's folds, each naming the config and corpus hash and runtime it ran."""
    rows = cv_rows(scores, by)
    for row, ident in zip(rows, idents, strict=True):
        row.update(config_hash=ident["config_hash"], corpus_hash=ident["corpus_hash"], runtime=ident["runtime"])
    return rows


