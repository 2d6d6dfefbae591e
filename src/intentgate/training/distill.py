"""Distillation targets: out-of-fold probabilities of a cheap teacher for every window of a train split.

`teacher_targets` fits the teacher (gradient boosting, or its blend with logistic regression) on scene folds
of the train split (`intentgate.training.cv.out_of_fold`), so each window is scored by models that never saw
its scene; `intentgate.training.train.train` mixes the tempered probabilities into the LM's loss
(`TrainConfig.distill`) and, with `TrainConfig.relabel`, rescores each augmented record with the same fold
models (`Teacher.targets_for`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..intent.calibration import fit_temperature, nll, softmax
from ..intent.classical import BLEND_CONFIGS, GBM_CONFIG, blend_logits
from ..intent.lmconfig import TEACHER_KINDS
from ..intent.splits import Split
from ..types import LABELS
from .cv import out_of_fold

__all__ = ["TEACHER_FOLDS", "Teacher", "teacher_targets"]


#: Scene folds of the distillation teacher's out-of-fold fit (`teacher_targets`).
TEACHER_FOLDS = 5


@dataclass(frozen=True)
class Teacher:
    """Soft targets of the distillation teacher for the windows of one train split."""

    probs: np.ndarray  # (n, 5) out-of-fold class probabilities at ``tau``, LABELS order
    tau: float  # temperature fitted on the out-of-fold logits against the split's labels
    accuracy: float  # out-of-fold accuracy on the split
    nll: float  # out-of-fold NLL at ``tau``
    folds: int  # scene folds actually fitted
    seconds: float
    kind: str = "gbm"  # TEACHER_KINDS
    members: dict[str, float] = field(default_factory=dict)  # an ensemble member's own out-of-fold accuracy
    fold_of: np.ndarray | None = None  # (n,) the fold that scored each window, -1 where none did (uniform)
    fold_models: tuple[tuple[Any, ...], ...] = ()  # per fold, its members fitted without that fold's scenes

    def targets_for(self, records: Sequence[str], idx: np.ndarray) -> np.ndarray:
        """(len(records), 5) teacher probabilities at ``tau`` for ``records``, each an augmented copy of
        window ``idx[i]``, scored by the fold models that did not see that window's scene — so an
        augmented record is as far out of sample for the teacher as its window. A window no fold scored
        keeps the uniform target. Raises ValueError on a teacher without its fold models."""
        if self.fold_of is None or not self.fold_models:
            raise ValueError("this teacher kept no fold models to relabel augmented records with")
        idx = np.asarray(idx)
        if len(idx) != len(records):
            raise ValueError(f"{len(records)} records for {len(idx)} window indices")
        out = np.full((len(records), len(LABELS)), 1.0 / len(LABELS))
        folds = self.fold_of[idx]
        for f in np.unique(folds[folds >= 0]):
            rows = np.flatnonzero(folds == f)
            recs = [records[int(i)] for i in rows]
            out[rows] = softmax(blend_logits([m.logits(recs) for m in self.fold_models[f]]), self.tau)
        return out

    def summary(self) -> dict[str, Any]:
        d = {"kind": self.kind, "folds": self.folds, "tau": round(self.tau, 4),
             "oof_accuracy": round(self.accuracy, 4), "oof_nll": round(self.nll, 4), "fit_s": round(self.seconds, 1)}
        if self.members:
            d["member_oof_accuracy"] = {k: round(v, 4) for k, v in self.members.items()}
        return d


def teacher_targets(split: Split, seed: int, folds: int = TEACHER_FOLDS, kind: str = "gbm") -> Teacher:
    """Out-of-fold teacher probabilities for every window of ``split`` (the LM's distillation targets):
    the split's scenes are cut into ``folds`` seeded groups (`intentgate.intent.splits.group_folds`), each group is
    scored by models fitted on the others, and one temperature is fitted on the pooled out-of-fold
    logits. ``kind="gbm"``: `GBM_CONFIG`; ``kind="gbm+logreg"``: the mean of the log-probabilities of
    `GBM_CONFIG` and the default logistic regression (a geometric mean with equal weights, not tuned),
    both fitted on the same folds. Fitted in-sample the teacher would be useless (gbm scores its own
    train windows at accuracy 1.0); out of fold it says how sure a cheap model can be about a window it
    has not seen.

    Raises ValueError without scenes, with fewer than two scenes, with fewer than two labels or for an
    unknown ``kind``.
    """
    if kind not in TEACHER_KINDS:
        raise ValueError(f"teacher must be one of {TEACHER_KINDS}, got {kind!r}")
    if not split.scenes or len(set(split.scenes)) < 2:
        raise ValueError("distillation needs the train split's scenes (at least two) for its out-of-fold teacher")
    if len(set(split.labels.tolist())) < 2:
        raise ValueError("distillation needs at least two labels in the train split")
    t0 = time.perf_counter()
    members = dict(zip(("gbm", "logreg"), BLEND_CONFIGS, strict=True)) if kind == "gbm+logreg" else {"gbm": GBM_CONFIG}
    zs = {}
    fold_of = np.full(len(split.records), -1, dtype=np.int64)
    fitted: list[list[Any]] = []  # per member, its fold models in fold order
    for name, ccfg in members.items():
        z = np.zeros((len(split.records), len(LABELS)))  # a skipped (degenerate) fold keeps a uniform target
        done = 0  # the skip rule depends on the labels only: every member fits the same folds
        models = []
        for _, test, m in out_of_fold(split, split.scenes, dataclasses.replace(ccfg, seed=seed), "scene", folds,
                                      seed):
            z[test] = m.logits(split.subset(np.flatnonzero(test)).records)
            fold_of[test] = done
            models.append(m)
            done += 1
        zs[name] = z
        fitted.append(models)
    z = blend_logits(list(zs.values()))
    fit = fit_temperature(z, split.labels, refuse_bound=False)
    acc = float((z.argmax(axis=1) == split.labels).mean())
    own = {n: float((v.argmax(axis=1) == split.labels).mean()) for n, v in zs.items()} if len(zs) > 1 else {}
    return Teacher(softmax(z, fit.tau), fit.tau, acc, nll(z, split.labels, fit.tau), done,
                   time.perf_counter() - t0, kind, own, fold_of, tuple(zip(*fitted, strict=True)))
