"""Intent models: the protocol and registry (`protocol`), the models, and their calibration.

An `IntentModel` maps a batch of serialized records to ``(n, 5)`` logits in `LABELS` order. Models are
registered by name with a factory; optional dependencies are imported inside the factory. Importing this
package registers the built-in models (``heuristic``, ``lm``, ``classical``, ``gbm``, ``gbm+logreg``).
Training, cross-validation and distillation are `intentgate.training`: nothing here imports them.

>>> from intentgate.intent import create_model
>>> m = create_model("heuristic")
>>> m.model_id
'heuristic-kinematic-v1'
"""

from __future__ import annotations

from .protocol import IntentModel, create_model, model_names, register_model

__all__ = ["IntentModel", "create_model", "model_names", "register_model"]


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
