"""The one entry point through which the evaluation replays a case (the replay's own cycle loop).

`MemoIntent` memoises an intent model's logits by record text: runs of one case share every cycle
until their trajectories diverge (before the first Red every arm drives the Baseline's path), so the
model is asked once per distinct record. The logits are the model's own, bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..config import ExperimentConfig
from ..cycle.memo import StepMemo
from ..intent import IntentModel


class MemoIntent:
    """An `IntentModel` that caches another model's logits per record string."""

    def __init__(self, model: IntentModel, max_entries: int = 2_000_000) -> None:
        self.model = model
        self.model_id = model.model_id
        self.tau = model.tau
        # what `layer.model_serializer` reads: a model of v5 records must get v5 records through the memo too
        for name in ("record_layout", "record_column"):
            if hasattr(model, name):
                setattr(self, name, getattr(model, name))
        self._cache: dict[str, np.ndarray] = {}
        self.max_entries = max_entries
        self.seconds = 0.0  # s, wall clock spent inside the wrapped model
        self.calls = 0  # records actually sent to the model
        self.hits = 0  # records answered from the cache

    def clear(self) -> None:
        """Forget every memoised row (a benchmark that times a second path from a cold memo)."""
        self._cache.clear()

    def holds(self, records: Sequence[str]) -> bool:
        """Every one of ``records`` is memoised (a call would not reach the model)."""
        return all(r in self._cache for r in records)

    def logits(self, records: Sequence[str]) -> np.ndarray:
        """(n, 5) logits; unseen records go to the model in one batch."""
        miss = [r for r in dict.fromkeys(records) if r not in self._cache]
        if miss:
            t = time.perf_counter()
            z = np.asarray(self.model.logits(miss), dtype=np.float64)
            self.seconds += time.perf_counter() - t
            if len(self._cache) + len(miss) > self.max_entries:
                self._cache.clear()
            for r, row in zip(miss, z, strict=True):
                self._cache[r] = row
        self.calls += len(miss)
        self.hits += len(records) - len(miss)
        if not records:
            return np.zeros((0, 5))
        return np.stack([self._cache[r] for r in records])


def replay_case(case: Any, cfg: ExperimentConfig, arm: str, model: IntentModel, memo: StepMemo | None = None) -> Any:
    """One closed-loop replay of ``case`` under ``cfg`` and ``arm`` (the replay harness's step).

    ``memo``: a `intentgate.cycle.memo.StepMemo` shared by the runs of one case (same decisions,
    computed once per distinct input).
    """
    from ..replay.harness import run_replay

    return run_replay(case, cfg, arm, model, memo=memo)
