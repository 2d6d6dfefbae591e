"""The evidence engine (SPEC §8–§10): fault-injection replays on real interactions, false triggers on
nominal segments, anticipation on tracks at matched false positives, ablations, the fused score,
preregistered verdicts, and one report (``intentgate report``)."""

from .config import EvalConfig, InjectionConfig, PreregConfig, SweepConfig

__all__ = ["EvalConfig", "InjectionConfig", "PreregConfig", "SweepConfig"]
