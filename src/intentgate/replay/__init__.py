"""Deterministic replay of the cycle step with latency anchors (docs/spec.md §8).

The cycle itself is `intentgate.cycle`; this package is the closed loop around it (`harness`), the
per-cycle logs (`log`), the outcome table (`summary`) and descriptor-file cases (`descriptor_file`).
"""

from ..cycle import DeadlineIntent, LayerOutput, LayerState, layer_step
from .harness import (
    ARMS,
    Anchors,
    ArmRow,
    Experiment,
    ReplayResult,
    SimCycle,
    check_replay_determinism,
    closed_loop,
    compute_anchors,
    cycle_compute_ms,
    format_table,
    run_experiment,
    run_replay,
)

__all__ = ["ARMS", "Anchors", "ArmRow", "DeadlineIntent", "Experiment", "LayerOutput", "LayerState",
           "ReplayResult", "SimCycle", "check_replay_determinism", "closed_loop", "compute_anchors",
           "cycle_compute_ms", "format_table", "layer_step", "run_experiment", "run_replay"]
