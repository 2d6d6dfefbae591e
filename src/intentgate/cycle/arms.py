"""Experiment arms as data (docs/spec.md §8): which stages of the cycle run, and what acts on their output.

An arm is a frozen `ArmSpec`; the cycle step reads its fields and never tests an arm's name. Adding an
arm is one `register_arm` call (or pass an unregistered `ArmSpec` straight to the step / replay).

>>> get_arm("full").envelope_tightening, get_arm("baseline").decision_layer
(True, False)
>>> [str(a) for a in arm_names()]
['baseline', 'envelope_only', 'intent_only', 'full']
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from ..config import Hashable


class Arm(StrEnum):
    """Names of the four built-in arms of the replay experiment."""

    BASELINE = "baseline"
    ENVELOPE_ONLY = "envelope_only"
    INTENT_ONLY = "intent_only"
    FULL = "full"


@dataclass(frozen=True, slots=True)
class ArmSpec(Hashable):
    """What one arm runs and acts on."""

    name: str  # an `Arm` for the built-in arms
    decision_layer: bool  # run carry → forecast → serialize → intent → gate (else: no model call, risk "off")
    gating: bool  # Red gates the planner: perceived-offset corrections removed, plan repaired
    envelope: bool  # check the committed horizon against the corridor envelope
    envelope_tightening: bool  # the envelope shrinks with the gate's risk state (Yellow / Red)

    def __post_init__(self) -> None:
        if (self.gating or self.envelope_tightening) and not self.decision_layer:
            raise ValueError(f"arm {self.name}: gating and envelope tightening need the decision layer")
        if self.envelope_tightening and not self.envelope:
            raise ValueError(f"arm {self.name}: envelope tightening needs the envelope")


_ARMS: dict[str, ArmSpec] = {}


def register_arm(spec: ArmSpec) -> None:
    """Register an arm; duplicates are refused."""
    if spec.name in _ARMS:
        raise ValueError(f"arm {spec.name!r} already registered")
    _ARMS[spec.name] = spec


def get_arm(name: str | ArmSpec) -> ArmSpec:
    """The registered spec of an arm; an unknown name raises `ValueError` listing the known ones."""
    if isinstance(name, ArmSpec):
        return name
    try:
        return _ARMS[str(name)]
    except KeyError:
        raise ValueError(f"unknown arm {name!r}; known: {tuple(str(a) for a in _ARMS)}") from None


def arm_names() -> tuple[str, ...]:
    """Registered arms, in registration order (the table order)."""
    return tuple(_ARMS)


register_arm(ArmSpec(Arm.BASELINE, decision_layer=False, gating=False, envelope=False, envelope_tightening=False))
register_arm(ArmSpec(Arm.ENVELOPE_ONLY, decision_layer=False, gating=False, envelope=True,
                     envelope_tightening=False))
register_arm(ArmSpec(Arm.INTENT_ONLY, decision_layer=True, gating=True, envelope=False, envelope_tightening=False))
register_arm(ArmSpec(Arm.FULL, decision_layer=True, gating=True, envelope=True, envelope_tightening=True))
