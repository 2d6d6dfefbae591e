"""The intent-model protocol and its registry: all the decision cycle knows of intent models.

An `IntentModel` maps a batch of serialized records to ``(n, 5)`` logits in `LABELS` order. Models are
registered by name with a factory (`register_model`); `intentgate.intent` registers the built-in ones.

>>> class Uniform:
...     model_id, tau = "uniform", 1.0
...     def logits(self, records):
...         return np.zeros((len(records), 5))
>>> isinstance(Uniform(), IntentModel)
True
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
