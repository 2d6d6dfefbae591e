"""Deterministic replay of the decision layer with latency anchors (SPEC §8)."""

from .harness import (
    ARMS,
    Anchors,
    ArmRow,
    Experiment,
    ReplayResult,
    check_replay_determinism,
    compute_anchors,
    format_table,
    run_experiment,
    run_replay,
)
from .layer import DeadlineIntent, LayerOutput, LayerState, layer_step

__all__ = ["ARMS", "Anchors", "ArmRow", "DeadlineIntent", "Experiment", "LayerOutput", "LayerState",
           "ReplayResult", "check_replay_determinism", "compute_anchors", "format_table", "layer_step",
           "run_experiment", "run_replay"]


def cycle_compute_ms(model, config: str = "v2b", cycles: int = 80):  # noqa: ANN001
    """Per-cycle intent + gate + repair wall clock (ms) on the main case; see `intentgate.bench`."""
    from ..bench import cycle_compute_ms as _c

    return _c(model, config, cycles)
