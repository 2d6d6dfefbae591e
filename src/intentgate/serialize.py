r"""The fixed-schema text record: the only thing the intent model sees (SPEC §2).

Same field order, units and number formatting every time. Version 1 prints every value (the paper's
frozen serializer: a 299.7 m/s closing speed reaches the model); version 2 writes ``noise`` for values
outside the plausibility bounds of `SerializerConfig`. Version 3 (ours) is version 2's content in a
compact layout: the same fields in the same order, positional, without keys, units or ``+`` signs,
every number a signed integer in the unit of its printed precision (speed dm/s, offset cm, lateral
rate cm/s, lon/lat dm, closing dm/s, heading deg), the forecast mode by its first word. A v1 record is
85 SmolLM2 tokens, the same content in v3 about 33 (`tests/test_serialize_v3.py` measures it). The
digits of a v3 number are the digits of the v1/v2 number without its decimal point, so `reencode`
turns a v1/v2 record into v3 (and back) losslessly: ``serialize(.., v3) == reencode(serialize(.., v2), 3)``.

Version 4 (ours) is v3 plus one derived field after the closing speed: ``tx``, the time in 0.1 s until
the agent reaches the ego's plane (longitudinal position 0) at its current closing speed, from the
*printed* lon and closing (so re-encoding a v2/v3 record gives the same digits), capped at 99 (9.9 s
or more, or not closing at all), ``noise`` where lon or closing is. The cheap models' feature vector
carries the same quantity (``ttc_inv``); the labelling rule's `pass` asks whether that crossing
happens within 2 s, a division an LM reading digits otherwise has to learn.

Version 5 (ours) is v4 plus the past-acceleration cues, which no earlier version carries: the ego's
``accel`` after its speed, and the agent's ``speed_rate`` and ``closing_rate`` after ``tx``, each the change
over the past `~intentgate.types.RATE_WINDOW_S` in 0.1 m/s² (`AgentDescriptor.speed_rate` …), ``noise``
where the describer does not know it (a track younger than the window) or beyond `MAX_ABS_RATE`. The §3
``yield`` rule reads a future speed drop; a record without any rate of change shows a braking agent only
through where it is. A v5 record re-encodes to v1–v4 by dropping the rates; the reverse is refused.

>>> from intentgate.types import AgentDescriptor, EgoState
>>> a = AgentDescriptor("7", 12.0, 3.5, 39.8, 180.0, "oncoming", False, "pre")
>>> e = EgoState(20.0, -0.1, 0.0)
>>> print(serialize(a, e, "passes_clear", SerializerConfig(version=1)).replace(" | ", "\n"))
ego speed=+20.0m/s offset=-0.10m lat_rate=+0.00m/s
agent lon=+12.0m lat=+3.5m closing=+39.8m/s heading=+180deg lane=oncoming occluded=0 phase=pre
pi_pred=passes_clear
>>> serialize(a, e, "passes_clear", SerializerConfig(version=3))
'200 -10 0 | 120 35 398 180 oncoming 0 pre passes'
>>> serialize(a, e, "passes_clear", SerializerConfig(version=4))
'200 -10 0 | 120 35 398 3 180 oncoming 0 pre passes'
>>> import dataclasses
>>> a5, e5 = dataclasses.replace(a, speed_rate=-2.04, closing_rate=None), dataclasses.replace(e, accel=0.3)
>>> serialize(a5, e5, "passes_clear", SerializerConfig(version=5))
'200 3 -10 0 | 120 35 398 3 -20 noise 180 oncoming 0 pre passes'
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import SerializerConfig
from .types import LANES, MODES, PHASES, AgentDescriptor, EgoState

NOISE = "noise"
SCHEMA = "ego speed={speed} offset={offset} lat_rate={lat_rate} | agent lon={lon} lat={lat} " \
         "closing={closing} heading={heading} lane={lane} occluded={occluded} phase={phase} " \
         "| pi_pred={pi_pred}"
#: v3 layout: ego block, ``|``, agent block and the forecast word (positional, space separated).
SCHEMA_V3 = "{speed} {offset} {lat_rate} | {lon} {lat} {closing} {heading} {lane} {occluded} {phase} {pi_pred}"
#: v4 layout: v3 with the derived crossing time ``tx`` (0.1 s, capped) after the closing speed.
SCHEMA_V4 = "{speed} {offset} {lat_rate} | {lon} {lat} {closing} {tx} {heading} {lane} {occluded} {phase} {pi_pred}"
#: v5 layout: v4 with the ego's ``accel`` after its speed and the agent's ``speed_rate`` and ``closing_rate``
#: after ``tx`` (0.1 m/s² each).
SCHEMA_V5 = "{speed} {accel} {offset} {lat_rate} | {lon} {lat} {closing} {tx} {speed_rate} {closing_rate} " \
            "{heading} {lane} {occluded} {phase} {pi_pred}"
#: m/s², v5 plausibility bound on each rate: beyond it the value is printed as ``noise`` (a car's braking peaks
#: near 10 m/s²; a larger finite difference is a tracking or ranging jump, not a manoeuvre).
MAX_ABS_RATE = 15.0
#: The v5 rate fields, in printed order, each with one decimal in m/s² (printed as 0.1 m/s² integers).
RATE_FIELDS: tuple[str, ...] = ("accel", "speed_rate", "closing_rate")
#: v4 cap of ``tx`` in 0.1 s: "9.9 s or more, or never" (an agent holding its gap or receding).
TX_CAP = 99
#: v3 word of each forecast mode (its first word; a bijection with MODES).
MODE_WORD_V3: dict[str, str] = {m: m.split("_")[0] for m in MODES}
_WORD_MODE_V3 = {w: m for m, w in MODE_WORD_V3.items()}
#: Printed decimals of each numeric field in v1/v2 (v3 prints the same digits as an integer).
DECIMALS: dict[str, int] = {"speed": 1, "offset": 2, "lat_rate": 2, "lon": 1, "lat": 1, "closing": 1, "heading": 0}
#: Unit of each numeric field: v1/v2 (SI) and v3 (the printed precision).
UNITS_V1: dict[str, str] = {"speed": "m/s", "offset": "m", "lat_rate": "m/s", "lon": "m", "lat": "m",
                            "closing": "m/s", "heading": "deg"}
UNITS_V3: dict[str, str] = {"speed": "dm/s", "offset": "cm", "lat_rate": "cm/s", "lon": "dm", "lat": "dm",
                            "closing": "dm/s", "heading": "deg"}
_FIELDS = ("speed", "offset", "lat_rate", "lon", "lat", "closing", "heading")
assert len(set(MODE_WORD_V3.values())) == len(MODES)


def _num(v: float, fmt: str, unit: str) -> str:
    return f"{v:{fmt}}{unit}"


def _int_digits(v: float, decimals: int) -> str:
    """The v1/v2 digits of ``v`` at ``decimals`` without the point, as an integer (``-0`` → ``0``).

    >>> _int_digits(-0.004, 2), _int_digits(12.04, 1), _int_digits(-3.25, 2)
    ('0', '120', '-325')
    """
    return str(int(f"{v:.{decimals}f}".replace(".", "")))


def crossing_tx(lon: str, closing: str) -> str:
    """v4's ``tx`` from the printed v3 digits of lon (dm) and closing (dm/s): 0.1 s to lon = 0, capped.

    >>> crossing_tx("120", "398"), crossing_tx("-85", "70"), crossing_tx("120", "-5"), crossing_tx("noise", "3")
    ('3', '12', '99', 'noise')
    """
    if lon == NOISE or closing == NOISE:
        return NOISE
    lon_dm, closing_dms = abs(int(lon)), int(closing)
    if closing_dms <= 0:
        return str(TX_CAP)
    # tenths of a second = 10 · |lon| / closing (both in tenths of their SI unit), rounded half up
    return str(min(TX_CAP, (20 * lon_dm + closing_dms) // (2 * closing_dms)))


def _values(agent: AgentDescriptor, ego: EgoState) -> dict[str, float]:
    return {"speed": ego.speed, "offset": ego.lane_offset, "lat_rate": ego.committed_lateral_rate,
            "lon": agent.x, "lat": agent.y, "closing": agent.closing_speed, "heading": agent.heading_offset}


def rate_digits(v: float | None) -> str:
    """A v5 rate (m/s²) as printed: 0.1 m/s² integer, ``noise`` where unknown or beyond `MAX_ABS_RATE`.

    >>> rate_digits(-2.04), rate_digits(0.04), rate_digits(None), rate_digits(16.0)
    ('-20', '0', 'noise', 'noise')
    """
    if v is None or not math.isfinite(v) or abs(v) > MAX_ABS_RATE:
        return NOISE
    return _int_digits(v, 1)


def serialize(agent: AgentDescriptor, ego: EgoState, pi_pred: str, cfg: SerializerConfig) -> str:
    """One agent's record as fixed-schema text (no trailing newline)."""
    if pi_pred not in MODES:
        raise ValueError(f"pi_pred must be one of {MODES}, got {pi_pred!r}")
    vals = _values(agent, ego)
    bounds = {"lon": cfg.max_range, "lat": cfg.max_abs_lateral, "closing": cfg.max_abs_closing_speed}

    def field(name: str) -> str:
        v = vals[name]
        if cfg.version >= 2 and name in bounds and abs(v) > bounds[name]:
            return NOISE
        if cfg.version >= 3:
            return _int_digits(v, DECIMALS[name])
        return _num(v, f"+.{DECIMALS[name]}f", UNITS_V1[name])

    if cfg.version >= 3:
        f = {k: field(k) for k in _FIELDS}
        cats = {"lane": agent.lane, "occluded": int(agent.occluded), "phase": agent.phase,
                "pi_pred": MODE_WORD_V3[pi_pred]}
        rates = {"accel": rate_digits(ego.accel), "speed_rate": rate_digits(agent.speed_rate),
                 "closing_rate": rate_digits(agent.closing_rate)} if cfg.version == 5 else None
        return _compact(f, cats, cfg.version, rates)
    return SCHEMA.format(**{k: field(k) for k in _FIELDS}, lane=agent.lane, occluded=int(agent.occluded),
                         phase=agent.phase, pi_pred=pi_pred)


@dataclass(frozen=True, slots=True)
class ParsedRecord:
    """A record read back from its text, in SI units; ``None`` marks a ``noise`` field."""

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
    layout: int = 1  # 1: the v1/v2 keyed layout; 3: the v3 positional layout; 4: v3 + tx; 5: v4 + rates
    # v5 only (None before v5, or a ``noise`` rate), m/s²:
    ego_accel: float | None = None
    speed_rate: float | None = None
    closing_rate: float | None = None


_RE = re.compile(
    r"ego speed=(?P<speed>\S+?)m/s offset=(?P<offset>\S+?)m lat_rate=(?P<lat_rate>\S+?)m/s \| "
    r"agent lon=(?P<lon>noise|\S+?m) lat=(?P<lat>noise|\S+?m) closing=(?P<closing>noise|\S+?m/s) "
    r"heading=(?P<heading>\S+?)deg lane=(?P<lane>\w+) occluded=(?P<occ>[01]) phase=(?P<phase>\w+) "
    r"\| pi_pred=(?P<pi>\w+)$"
)
_INT = r"-?\d+"
_RE_V3 = re.compile(
    rf"(?P<speed>{_INT}) (?P<offset>{_INT}) (?P<lat_rate>{_INT}) \| (?P<lon>noise|{_INT}) (?P<lat>noise|{_INT}) "
    rf"(?P<closing>noise|{_INT}) (?P<heading>{_INT}) (?P<lane>\w+) (?P<occ>[01]) (?P<phase>\w+) (?P<pi>\w+)$"
)
_RE_V4 = re.compile(
    rf"(?P<speed>{_INT}) (?P<offset>{_INT}) (?P<lat_rate>{_INT}) \| (?P<lon>noise|{_INT}) (?P<lat>noise|{_INT}) "
    rf"(?P<closing>noise|{_INT}) (?P<tx>noise|\d+) (?P<heading>{_INT}) (?P<lane>\w+) (?P<occ>[01]) (?P<phase>\w+) "
    rf"(?P<pi>\w+)$"
)
_RE_V5 = re.compile(
    rf"(?P<speed>{_INT}) (?P<accel>noise|{_INT}) (?P<offset>{_INT}) (?P<lat_rate>{_INT}) \| (?P<lon>noise|{_INT}) "
    rf"(?P<lat>noise|{_INT}) (?P<closing>noise|{_INT}) (?P<tx>noise|\d+) (?P<speed_rate>noise|{_INT}) "
    rf"(?P<closing_rate>noise|{_INT}) (?P<heading>{_INT}) (?P<lane>\w+) (?P<occ>[01]) (?P<phase>\w+) (?P<pi>\w+)$"
)
_LAYOUTS = ((1, _RE), (3, _RE_V3), (4, _RE_V4), (5, _RE_V5))
#: Compact layouts (`mirror_record`, `jitter_record`, the LM's compact presets).
COMPACT_LAYOUTS: tuple[int, ...] = (3, 4, 5)


def _tx_follows(m: re.Match[str]) -> bool:
    """A v4 match's ``tx`` is the one its lon and closing give."""
    return m["tx"] == crossing_tx(m["lon"], m["closing"])


def _match(text: str) -> tuple[int, re.Match[str]]:
    """``(layout, match)`` of a record in any known layout; raises `ValueError` if none fits."""
    s = text.strip()
    for layout, rx in _LAYOUTS:
        m = rx.match(s)
        if m is not None:
            return layout, m
    raise ValueError(f"record does not match the fixed schema: {text[:120]!r}")


def _f(tok: str, unit: str) -> float | None:
    if tok == NOISE:
        return None
    v = float(tok[: -len(unit)] if unit and tok.endswith(unit) else tok)
    if not math.isfinite(v):
        raise ValueError(f"non-finite value in record: {tok!r}")
    return v


def record_layout(text: str) -> int:
    """1 for the keyed v1/v2 layout (``ego speed=…``), 5 for a positional record with four ego fields and a
    consistent ``tx``, 4 for one with three ego fields and a consistent ``tx`` (v4), 3 for any other positional
    one (v3; malformed ones fail later, in parsing); raises if neither."""
    s = text.strip()
    if s.startswith("ego speed="):
        return 1
    if re.match(r"-?\d", s):
        m5 = _RE_V5.match(s)
        if m5 is not None and _tx_follows(m5):
            return 5
        m = _RE_V4.match(s)
        return 4 if m is not None and _tx_follows(m) else 3
    raise ValueError(f"record is in no known serializer layout: {text[:120]!r}")


def parse_record(text: str) -> ParsedRecord:
    """Inverse of `serialize` (to the printed precision), either layout; raises `ValueError` on malformed text."""
    layout, m = _match(text)
    g = m.groupdict()
    lane, phase, pi = g["lane"], g["phase"], g["pi"]
    if layout >= 3:
        pi = _WORD_MODE_V3.get(pi, "?")
    if lane not in LANES or phase not in PHASES or pi not in MODES:
        raise ValueError(f"record has an unknown category: {text[:120]!r}")
    if layout >= 4 and not _tx_follows(m):
        raise ValueError(f"record's derived tx={g['tx']} does not follow from lon={g['lon']} and "
                         f"closing={g['closing']} (expected {crossing_tx(g['lon'], g['closing'])}): {text[:120]!r}")
    if layout >= 3:
        num = {k: (None if g[k] == NOISE else int(g[k]) / 10 ** DECIMALS[k]) for k in _FIELDS}
    else:
        num = {k: _f(g[k], UNITS_V1[k]) if k in ("lon", "lat", "closing")
               else float(g[k]) for k in _FIELDS}
    for k in ("speed", "offset", "lat_rate", "heading"):
        if not math.isfinite(num[k]):  # type: ignore[arg-type]
            raise ValueError(f"non-finite value in record: {text[:120]!r}")
    rates = {k: (None if g[k] == NOISE else int(g[k]) / 10) for k in RATE_FIELDS} if layout == 5 else \
        dict.fromkeys(RATE_FIELDS)
    return ParsedRecord(num["speed"], num["offset"], num["lat_rate"], num["lon"],  # type: ignore[arg-type]
                        num["lat"], num["closing"], num["heading"], lane, g["occ"] == "1",  # type: ignore[arg-type]
                        phase, pi, layout, rates["accel"], rates["speed_rate"], rates["closing_rate"])


def _digits(g: dict[str, str], k: str, layout: int) -> str:
    """One numeric field's text moved out of source ``layout`` (1 → the v3/v4 integer, 3 or 4 → the v1/v2
    text): the digits are unchanged, only the point and unit move."""
    tok = g[k]
    if tok == NOISE:
        return NOISE
    d = DECIMALS[k]
    if layout == 1:  # → v3/v4
        body = tok[: -len(UNITS_V1[k])] if tok.endswith(UNITS_V1[k]) else tok
        return str(int(body.replace(".", "")))
    n = int(tok)  # → v1/v2
    sign = "-" if n < 0 else "+"
    a = str(abs(n)).rjust(d + 1, "0")
    body = f"{a[:-d]}.{a[-d:]}" if d else a
    return f"{sign}{body}{UNITS_V1[k]}"


def _compact(ints: dict[str, str], cats: dict[str, Any], layout: int, rates: dict[str, str] | None = None) -> str:
    """A v3 (``layout`` 3), v4 (4, with ``tx`` derived from lon and closing) or v5 (5, v4 + ``rates``) record
    from its field texts."""
    if layout == 5:
        if rates is None:
            raise ValueError("a v5 record needs its rates (accel, speed_rate, closing_rate)")
        return SCHEMA_V5.format(**ints, tx=crossing_tx(ints["lon"], ints["closing"]), **rates, **cats)
    if layout == 4:
        return SCHEMA_V4.format(**ints, tx=crossing_tx(ints["lon"], ints["closing"]), **cats)
    return SCHEMA_V3.format(**ints, **cats)


def reencode(text: str, layout: int) -> str:
    """The same record in ``layout`` (1: keyed v1/v2, 3: compact v3, 4: v3 + the derived ``tx``, 5: v4 + the
    rates), digit for digit; ``noise`` stays; v4's ``tx`` is computed from the digits (and dropped going back).
    A v5 record goes to any older layout by dropping its rates; no older record becomes v5 (the rates are
    not in it: `ValueError`).

    Only the layout changes, never the content (up to the sign of a printed zero: v1's ``-0.00m`` comes back
    as ``+0.00m``): a v1 record's implausible value stays a number.

    >>> r = "ego speed=+20.0m/s offset=-0.10m lat_rate=+0.00m/s | agent lon=+12.0m lat=noise " \\
    ...     "closing=+39.8m/s heading=-5deg lane=left occluded=1 phase=post | pi_pred=closes_gap"
    >>> reencode(r, 3)
    '200 -10 0 | 120 noise 398 -5 left 1 post closes'
    >>> reencode(reencode(r, 3), 1) == r
    True
    >>> reencode(r, 4)
    '200 -10 0 | 120 noise 398 3 -5 left 1 post closes'
    """
    if layout not in (1, 3, 4, 5):
        raise ValueError(f"layout must be 1 (v1/v2), 3 (v3), 4 (v4) or 5 (v5), got {layout}")
    src, m = _match(text)
    if src == layout:
        return text.strip()
    if layout == 5:
        raise ValueError(f"a v{'1/2' if src == 1 else src} record has no past-acceleration rates to re-encode as "
                         f"v5; serialize the descriptors with SerializerConfig(version=5): {text[:120]!r}")
    g = m.groupdict()
    if layout >= 3:
        ints = {k: _digits(g, k, 1) for k in _FIELDS} if src == 1 else {k: g[k] for k in _FIELDS}
        pi = g["pi"] if src >= 3 else MODE_WORD_V3.get(g["pi"])
        if pi not in _WORD_MODE_V3:
            raise ValueError(f"record has an unknown forecast mode: {text[:120]!r}")
        return _compact(ints, {"lane": g["lane"], "occluded": g["occ"], "phase": g["phase"], "pi_pred": pi}, layout)
    num = {k: _digits(g, k, src) for k in _FIELDS}
    if g["pi"] not in _WORD_MODE_V3:
        raise ValueError(f"record has an unknown forecast word: {text[:120]!r}")
    return SCHEMA.format(**num, lane=g["lane"], occluded=g["occ"], phase=g["phase"], pi_pred=_WORD_MODE_V3[g["pi"]])


#: Fields `mirror_record` negates: the lateral ones (+ left) and the heading offset.
MIRRORED: tuple[str, ...] = ("offset", "lat_rate", "lat", "heading")
#: Lane words `mirror_record` swaps; every other lane word (ego, oncoming, offroad, unknown) stays.
MIRROR_LANE: dict[str, str] = {"left": "right", "right": "left"}


def mirror_record(text: str) -> str:
    """A compact (v3 or v4) record of the same window reflected left for right: the ego's offset and
    lateral rate, the agent's lateral position and heading offset change sign (a printed 180° becomes
    −180°, as the serializer prints a reflected 179.7°), ``left`` and ``right`` lanes swap; speeds, lon,
    closing, ``tx``, the other categories and ``noise`` fields stay.

    The labelling rule (docs/spec.md §3) reads lateral positions only through their magnitude and the
    heading only through |offset|, so a window and its mirror image have the same label: train-time
    augmentation (`TrainConfig.mirror`) that doubles the geometry the model sees without a new label
    (traffic itself is not symmetric: on fast8's recipe it cost val accuracy, README "Measured"). Its own
    inverse.

    >>> mirror_record('200 -10 5 | 120 35 398 3 -5 left 1 post closes')
    '200 10 -5 | 120 -35 398 3 5 right 1 post closes'
    >>> mirror_record('150 33 -125 | noise noise 140 noise 180 oncoming 0 pre passes')
    '150 -33 125 | noise noise 140 noise -180 oncoming 0 pre passes'
    """
    layout, m = _match(text)
    if layout < 3:
        raise ValueError(f"mirror_record needs a compact (v3/v4/v5) record, got layout {layout}: {text[:80]!r}")
    g = m.groupdict()
    ints = {k: str(-int(g[k])) if k in MIRRORED and g[k] != NOISE else g[k] for k in _FIELDS}
    cats = {"lane": MIRROR_LANE.get(g["lane"], g["lane"]), "occluded": g["occ"], "phase": g["phase"],
            "pi_pred": g["pi"]}
    return _compact(ints, cats, layout, {k: g[k] for k in RATE_FIELDS} if layout == 5 else None)


#: Standard deviation of `jitter_record`'s noise per numeric field at scale 1, in v3's printed units
#: (0.1 m/s, 1 cm, 1 cm/s, 0.1 m, 0.1 m, 0.1 m/s, 1°): a few printed steps, below the perception noise.
JITTER_SD: dict[str, float] = {"speed": 1.0, "offset": 2.0, "lat_rate": 1.0, "lon": 3.0, "lat": 1.0,
                               "closing": 2.0, "heading": 1.0, "accel": 1.0, "speed_rate": 2.0, "closing_rate": 2.0}


def jitter_record(text: str, scale: float, rng: Any) -> str:
    """A compact (v3 or v4) record with each numeric field moved by rounded Gaussian noise of
    ``scale`` · `JITTER_SD`; ``noise`` fields and the categories stay, v4's ``tx`` is recomputed.

    Training-time augmentation: the same window reaches the model in nearby digits, so it has to read
    the numbers as magnitudes rather than remember digit strings. ``rng`` is a `numpy.random.Generator`.

    >>> import numpy as np
    >>> r = jitter_record('200 -10 0 | 120 noise 398 3 -5 left 1 post closes', 1.0, np.random.default_rng(0))
    >>> parse_record(r).layout, r.split()[5], r.split()[-4:]
    (4, 'noise', ['left', '1', 'post', 'closes'])
    """
    layout, m = _match(text)
    if layout < 3:
        raise ValueError(f"jitter_record needs a compact (v3/v4/v5) record, got layout {layout}: {text[:80]!r}")
    if not (math.isfinite(scale) and scale >= 0):
        raise ValueError(f"jitter scale must be finite and >= 0, got {scale}")
    g = m.groupdict()
    fields = _FIELDS + (RATE_FIELDS if layout == 5 else ())
    ints = {k: g[k] if g[k] == NOISE else str(int(g[k]) + int(np.rint(rng.normal(0.0, scale * JITTER_SD[k]))))
            for k in fields}
    rates = {k: ints.pop(k) for k in RATE_FIELDS} if layout == 5 else None
    return _compact(ints, {"lane": g["lane"], "occluded": g["occ"], "phase": g["phase"], "pi_pred": g["pi"]}, layout,
                    rates)
