r"""The fixed-schema text record: the only thing the intent model sees (SPEC §2).

Same field order, units and number formatting every time. Version 1 prints every value (the paper's
frozen serializer: a 299.7 m/s closing speed reaches the model); version 2 writes ``noise`` for values
outside the plausibility bounds of `SerializerConfig`.

>>> from intentgate.types import AgentDescriptor, EgoState
>>> a = AgentDescriptor("7", 12.0, 3.5, 39.8, 180.0, "oncoming", False, "pre")
>>> e = EgoState(20.0, -0.1, 0.0)
>>> print(serialize(a, e, "passes_clear", SerializerConfig(version=1)).replace(" | ", "\n"))
ego speed=+20.0m/s offset=-0.10m lat_rate=+0.00m/s
agent lon=+12.0m lat=+3.5m closing=+39.8m/s heading=+180deg lane=oncoming occluded=0 phase=pre
pi_pred=passes_clear
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from .config import SerializerConfig
from .types import LANES, MODES, PHASES, AgentDescriptor, EgoState

NOISE = "noise"
SCHEMA = "ego speed={speed} offset={offset} lat_rate={lat_rate} | agent lon={lon} lat={lat} " \
         "closing={closing} heading={heading} lane={lane} occluded={occluded} phase={phase} " \
         "| pi_pred={pi_pred}"


def _num(v: float, fmt: str, unit: str) -> str:
    return f"{v:{fmt}}{unit}"


def serialize(agent: AgentDescriptor, ego: EgoState, pi_pred: str, cfg: SerializerConfig) -> str:
    """One agent's record as fixed-schema text (no trailing newline)."""
    if pi_pred not in MODES:
        raise ValueError(f"pi_pred must be one of {MODES}, got {pi_pred!r}")

    def bounded(v: float, bound: float, fmt: str, unit: str) -> str:
        if cfg.version >= 2 and abs(v) > bound:
            return NOISE
        return _num(v, fmt, unit)

    return SCHEMA.format(
        speed=_num(ego.speed, "+.1f", "m/s"),
        offset=_num(ego.lane_offset, "+.2f", "m"),
        lat_rate=_num(ego.committed_lateral_rate, "+.2f", "m/s"),
        lon=bounded(agent.x, cfg.max_range, "+.1f", "m"),
        lat=bounded(agent.y, cfg.max_abs_lateral, "+.1f", "m"),
        closing=bounded(agent.closing_speed, cfg.max_abs_closing_speed, "+.1f", "m/s"),
        heading=_num(agent.heading_offset, "+.0f", "deg"),
        lane=agent.lane,
        occluded=int(agent.occluded),
        phase=agent.phase,
        pi_pred=pi_pred,
    )


@dataclass(frozen=True, slots=True)
class ParsedRecord:
    """A record read back from its text; ``None`` marks a ``noise`` field."""

    ego_speed: float  # m/s
    ego_offset: float  # m
    ego_lat_rate: float  # m/s
    lon: float | None  # m
    lat: float | None  # m
    closing: float | None  # m/s
    heading: float  # deg
    lane: str
    occluded: bool
    phase: str
    pi_pred: str


_RE = re.compile(
    r"ego speed=(?P<speed>\S+?)m/s offset=(?P<offset>\S+?)m lat_rate=(?P<lat_rate>\S+?)m/s \| "
    r"agent lon=(?P<lon>noise|\S+?m) lat=(?P<lat>noise|\S+?m) closing=(?P<closing>noise|\S+?m/s) "
    r"heading=(?P<heading>\S+?)deg lane=(?P<lane>\w+) occluded=(?P<occ>[01]) phase=(?P<phase>\w+) "
    r"\| pi_pred=(?P<pi>\w+)$"
)


def _f(tok: str, unit: str) -> float | None:
    if tok == NOISE:
        return None
    v = float(tok[: -len(unit)] if unit and tok.endswith(unit) else tok)
    if not math.isfinite(v):
        raise ValueError(f"non-finite value in record: {tok!r}")
    return v


def parse_record(text: str) -> ParsedRecord:
    """Inverse of `serialize` (to the printed precision); raises `ValueError` on malformed text."""
    m = _RE.match(text.strip())
    if m is None:
        raise ValueError(f"record does not match the fixed schema: {text[:120]!r}")
    g = m.groupdict()
    lane, phase, pi = g["lane"], g["phase"], g["pi"]
    if lane not in LANES or phase not in PHASES or pi not in MODES:
        raise ValueError(f"record has an unknown category: {text[:120]!r}")
    speed, offset, lat_rate, heading = (float(g[k]) for k in ("speed", "offset", "lat_rate", "heading"))
    return ParsedRecord(speed, offset, lat_rate, _f(g["lon"], "m"), _f(g["lat"], "m"),
                        _f(g["closing"], "m/s"), heading, lane, g["occ"] == "1", phase, pi)
