"""Score variants and eligibility rules of the gate, each registered once as a (scalar, vectorized) pair.

`gate.score` / `gate.gate_step` use the scalar half, `gate.gate_batch` the vectorized half; the
identity test iterates this registry, so a new variant is one `register_score` call and is covered
automatically. The built-in variants are single expressions valid for floats and numpy arrays alike,
so their two halves are the same function and bit-identical by construction.

Score terms (docs/spec.md §6): ``conf`` = 1 − c_t, ``d`` = d(π_pred, label), ``geo`` = 1 if π_pred is
``crosses_lane`` else 0.

>>> round(get_score("full").scalar(0.49, 0.8, 1.0, 1.0, 0.5), 6)
1.29
>>> sorted(score_names())
['conf_only', 'd_only', 'full', 'fused', 'geo_d', 'geometry_only']
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: (conf_term, d, geo, lam, fused_weight) -> s; floats or (n,) float64 arrays.
ScoreFn = Callable[[Any, Any, Any, float, float], Any]
#: (MAP label is ``uncertain``, config has abstention) -> eligible; bools, or an (n,) bool array.
EligibilityFn = Callable[[Any, bool], Any]


@dataclass(frozen=True, slots=True)
class ScoreVariant:
    """One divergence-score variant."""

    name: str
    scalar: ScoreFn  # per-cycle half (floats)
    vector: ScoreFn  # vectorized half ((n,) float64 arrays), bit-identical to `scalar` elementwise
    uses_model: bool = True  # False: the score ignores the model (d is reported as 0)
    description: str = ""


@dataclass(frozen=True, slots=True)
class EligibilityRule:
    """May a cycle raise Red? (the abstention veto and its ablation)."""

    name: str
    scalar: EligibilityFn
    vector: EligibilityFn
    description: str = ""


_SCORES: dict[str, ScoreVariant] = {}
_ELIGIBILITY: dict[str, EligibilityRule] = {}


def register_score(v: ScoreVariant) -> None:
    """Register a score variant; duplicates are refused."""
    if v.name in _SCORES:
        raise ValueError(f"score variant {v.name!r} already registered")
    _SCORES[v.name] = v


def register_eligibility(r: EligibilityRule) -> None:
    """Register an eligibility rule; duplicates are refused."""
    if r.name in _ELIGIBILITY:
        raise ValueError(f"eligibility {r.name!r} already registered")
    _ELIGIBILITY[r.name] = r


def score_names() -> tuple[str, ...]:
    return tuple(_SCORES)


def eligibility_names() -> tuple[str, ...]:
    return tuple(_ELIGIBILITY)


def get_score(name: str) -> ScoreVariant:
    try:
        return _SCORES[name]
    except KeyError:
        raise ValueError(f"unknown score variant {name!r}; known: {score_names()}") from None


def get_eligibility(name: str) -> EligibilityRule:
    try:
        return _ELIGIBILITY[name]
    except KeyError:
        raise ValueError(f"unknown eligibility {name!r}; known: {eligibility_names()}") from None


def _pair(name: str, fn: ScoreFn, description: str, uses_model: bool = True) -> ScoreVariant:
    return ScoreVariant(name, fn, fn, uses_model, description)


def _conf_only(c: Any, d: Any, g: Any, lam: float, w: float) -> Any:
    return c


def _geometry_only(c: Any, d: Any, g: Any, lam: float, w: float) -> Any:
    return g


register_score(_pair("full", lambda c, d, g, lam, w: c + lam * d, "(1 − c) + λ d (the paper's score)"))
register_score(_pair("d_only", lambda c, d, g, lam, w: lam * d, "λ d (consistency only)"))
register_score(_pair("conf_only", _conf_only, "1 − c (confidence only)"))
register_score(_pair("geometry_only", _geometry_only, "1 if π_pred is crosses_lane (model-free)",
                     uses_model=False))
register_score(_pair("fused", lambda c, d, g, lam, w: c + lam * d + w * g,
                     "ours: (1 − c) + λ d + w · geo (the paper's future work)"))
register_score(_pair("geo_d", lambda c, d, g, lam, w: lam * d + w * g,
                     "ours: λ d + w · geo (the fused score without its confidence term; confidence only as a veto)"))


register_eligibility(EligibilityRule(
    "deployed", lambda unc, abstention: not (abstention and unc),
    lambda unc, abstention: ~(np.asarray(unc, dtype=bool) & abstention),
    "the config's veto applies: under abstention an uncertain MAP cycle cannot raise Red"))
register_eligibility(EligibilityRule(
    "pure", lambda unc, abstention: True, lambda unc, abstention: np.ones(np.shape(unc), dtype=bool),
    "no veto (ablation)"))
