"""Intent models: a protocol, a registry, and the deadline-aware wrapper.

An `IntentModel` maps a batch of serialized records to ``(n, 5)`` logits in `LABELS` order. Models are
registered by name with a factory; optional dependencies are imported inside the factory.

>>> from intentgate.intent import create_model
>>> m = create_model("heuristic")
>>> m.model_id
'heuristic-kinematic-v1'
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class IntentModel(Protocol):
    """Batch of serialized records → (n, 5) float logits in LABELS order."""

    model_id: str  # identifies model + weights/adapter; written into every log row
    tau: float  # calibrated temperature applied by the caller: p = softmax(z / tau)

    def logits(self, records: Sequence[str]) -> np.ndarray:
        """(n, 5) float64 logits for ``n`` records (``n`` may be 0)."""
        ...


_REGISTRY: dict[str, Callable[..., IntentModel]] = {}


def register_model(name: str, factory: Callable[..., IntentModel]) -> None:
    """Register a model factory under ``name``; duplicates are refused."""
    if name in _REGISTRY:
        raise ValueError(f"intent model {name!r} already registered")
    _REGISTRY[name] = factory


def model_names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def create_model(name: str, **kwargs: Any) -> IntentModel:
    """Instantiate a registered model; unknown names raise `KeyError` listing the known ones."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown intent model {name!r}; known: {list(model_names())}") from None
    return factory(**kwargs)


def _register_builtin() -> None:
    from .heuristic import KinematicHeuristic

    register_model("heuristic", KinematicHeuristic)
    try:  # models added by later modules register themselves here, lazily
        from . import lm as _lm  # noqa: F401
    except ImportError:
        pass
    try:
        from . import classical as _classical  # noqa: F401
    except ImportError:
        pass


_register_builtin()
