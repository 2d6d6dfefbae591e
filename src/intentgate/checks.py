"""Conformance checks as library functions, parametrised over registered components in the tests."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .config import ExperimentConfig
from .intent import IntentModel
from .replay.harness import ReplayResult, check_replay_determinism, run_replay
from .scenarios import Case
from .types import LABELS, IntentDistribution

__all__ = ["check_probabilities", "check_replay_determinism", "check_case_determinism"]


def check_probabilities(model: IntentModel, records: Sequence[str], atol: float = 1e-9) -> None:
    """Raise `AssertionError` unless the model gives finite (n, 5) logits whose calibrated softmax is a
    distribution (non-negative, sums to 1) with the MAP label's probability as its confidence."""
    z = np.asarray(model.logits(list(records)))
    assert z.shape == (len(records), len(LABELS)), f"logits shape {z.shape}"
    assert np.all(np.isfinite(z)), "non-finite logits"
    for i, row in enumerate(z):
        d = IntentDistribution.from_logits(str(i), tuple(map(float, row)), model.tau)
        p = np.asarray(d.probs)
        assert np.all(p >= 0) and abs(p.sum() - 1.0) < atol, f"record {i}: probs {p}"
        assert d.confidence == p.max() and d.label == LABELS[int(p.argmax())]


def check_case_determinism(case: Case, cfg: ExperimentConfig, arm: str, model: IntentModel,
                           replays: int = 3) -> list[ReplayResult]:
    """Replay ``replays`` times and assert identical decisions; returns the results."""
    runs = [run_replay(case, cfg, arm, model) for _ in range(replays)]
    assert check_replay_determinism(runs), f"{case.name}/{cfg.name}/{arm}: decisions differ across replays"
    return runs
