"""Deterministic replay of the decision layer with latency anchors (docs/spec.md §8)."""

from ..bench import cycle_compute_ms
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
           "ReplayResult", "check_replay_determinism", "compute_anchors", "cycle_compute_ms", "format_table",
           "layer_step", "run_experiment", "run_replay"]
