"""Frozen, versioned configurations with stable content hashes (docs/spec.md §6).

Every experiment names a preset (``v1``, ``v2a``, ``v2b``) and writes the preset's content hash into
every log row and result. Configs are ``frozen=True, slots=True`` dataclasses: nothing can change a
parameter after an experiment starts; a variant is a *new* object with a new hash
(``dataclasses.replace``).

>>> get_config("v2b").gate.theta_on
0.35
>>> get_config("v2b").content_hash() == get_config("v2b").content_hash()
True
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any

from .types import LABELS, MODES
from .variants import eligibility_names, score_names

#: The built-in score variants and eligibility rules (the registry is `intentgate.variants`).
SCORE_VARIANTS: tuple[str, ...] = score_names()
ELIGIBILITIES: tuple[str, ...] = eligibility_names()

#: Which cycles the abstention veto cannot silence (`GateConfig.veto_lift`).
VETO_LIFTS: tuple[str, ...] = ("none", "crosses_lane", "post_crosses_lane")

#: The frozen v1 consistency table d(pi_pred, label), rows MODES, columns LABELS (docs/spec.md §6).
D_TABLE_V1: tuple[tuple[float, ...], ...] = (
    (0.0, 0.6, 0.6, 0.3, 0.5),  # opens_gap
    (0.6, 0.0, 0.4, 0.5, 0.5),  # closes_gap
    (0.6, 0.5, 0.0, 0.8, 0.5),  # crosses_lane
    (0.4, 0.7, 0.7, 0.0, 0.5),  # passes_clear
    (0.0, 0.0, 0.0, 0.0, 0.0),  # ambiguous
)
#: v2: the uncertain column is zero (abstention never contributes disagreement).
D_TABLE_V2: tuple[tuple[float, ...], ...] = tuple(row[:4] + (0.0,) for row in D_TABLE_V1)


#: Field metadata of a field added after configs were frozen: it enters the content hash only when it is set to
#: something other than its default, so every config frozen before it keeps its hash.
ADDED: dict[str, bool] = {"hash_omit_default": True}


def _omitted(obj: Any, f: dataclasses.Field[Any]) -> bool:
    return bool(f.metadata.get("hash_omit_default")) and getattr(obj, f.name) == f.default


def _canonical(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__,
                **{f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not _omitted(obj, f)}}
    if isinstance(obj, (tuple, list)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, float):
        return repr(obj)
    return obj


def content_hash(obj: Any) -> str:
    """Stable 12-hex-digit SHA-256 of a config's canonical JSON.

    >>> content_hash(GateConfig()) == content_hash(GateConfig())
    True
    """
    blob = json.dumps(_canonical(obj), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


class Hashable:
    """The base of every hashed config: ``content_hash()`` is `content_hash` of the frozen dataclass (its type
    name and fields; a field with `ADDED` metadata only when off its default). Declares no slots of its own, so
    a ``slots=True`` dataclass that inherits it carries no ``__dict__``."""

    __slots__ = ()

    def content_hash(self) -> str:
        return content_hash(self)



@dataclass(frozen=True, slots=True)
class GateConfig(Hashable):
    """Divergence score, smoothing, thresholds and risk states (docs/spec.md §6)."""

    version: str = "v1"  # preset name this gate belongs to
    lam: float = 1.0  # λ, weight of the consistency term d_t
    alpha: float = 0.7  # α, EWMA memory (per cycle)
    theta_on: float = 0.55  # θ (v1) / θ_on (v2): raise threshold on s̄
    yellow_offset: float = 0.10  # θ_off = θ_on − yellow_offset; Yellow band and hysteresis release
    abstention: bool = False  # v2: an `uncertain` MAP cycle cannot raise Red
    hysteresis: bool = False  # v2b: clear only when s̄ < θ_off
    d_table: tuple[tuple[float, ...], ...] = D_TABLE_V1  # (5 modes, 5 labels)
    score: str = "full"  # a registered score variant (`intentgate.variants`), e.g. SCORE_VARIANTS
    eligibility: str = "deployed"  # a registered eligibility rule: "deployed" (config's veto) or "pure" (none)
    fused_weight: float = 0.5  # weight of the geometry cue in the `fused` score
    # ours (docs/spec.md §6, "veto lift"): which cycles the abstention veto cannot silence: "none" (the paper's),
    # "crosses_lane" (a focal forecast crosses_lane), "post_crosses_lane" (that, and the focal agent is in phase post)
    veto_lift: str = field(default="none", metadata=ADDED)
    min_confidence: float = field(default=0.0, metadata=ADDED)  # c_t below this cannot raise Red (a confidence veto)
    # m/s; > 0 (ours): the geometric term is the ego's own excursion, |committed lateral rate| >= this, instead of
    # "the focal forecast is crosses_lane" (which a crossing agent or a slow lane change also sets)
    excursion_rate: float = field(default=0.0, metadata=ADDED)
    # cycles (ours): a Red that rises is held at least this long — gating removes the excursion that raised it,
    # so without a dwell the gate would release while the perception fault lasts; 0: no dwell (the paper's)
    red_hold_cycles: int = field(default=0, metadata=ADDED)

    def __post_init__(self) -> None:
        if self.veto_lift not in VETO_LIFTS:
            raise ValueError(f"veto_lift must be one of {VETO_LIFTS}, got {self.veto_lift!r}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {self.min_confidence}")
        if not 0 <= self.red_hold_cycles <= 1000:
            raise ValueError(f"red_hold_cycles must be in [0, 1000], got {self.red_hold_cycles}")
        if not 0.0 <= self.excursion_rate <= 100.0:
            raise ValueError(f"excursion_rate must be in [0, 100] m/s, got {self.excursion_rate}")
        for name in ("lam", "alpha", "theta_on", "yellow_offset", "fused_weight"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)}")
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), got {self.alpha}")
        if self.lam < 0:
            raise ValueError(f"lam must be >= 0, got {self.lam}")
        if not 0.0 < self.yellow_offset < self.theta_on:
            raise ValueError("yellow_offset must be in (0, theta_on)")
        if self.score not in score_names():
            raise ValueError(f"score must be one of {score_names()}, got {self.score!r}")
        if self.eligibility not in eligibility_names():
            raise ValueError(f"eligibility must be one of {eligibility_names()}, got {self.eligibility!r}")
        if len(self.d_table) != len(MODES) or any(len(r) != len(LABELS) for r in self.d_table):
            raise ValueError("d_table must be 5 x 5 (MODES x LABELS)")
        if any(not 0.0 <= v <= 1.0 for r in self.d_table for v in r):
            raise ValueError("d_table entries must lie in [0, 1]")
        if any(v != 0.0 for v in self.d_table[MODES.index("ambiguous")]):
            raise ValueError("the ambiguous row of d_table must be 0")

    @property
    def theta_off(self) -> float:
        """Release / Yellow threshold θ_off = θ_on − 0.10."""
        return self.theta_on - self.yellow_offset

    def d(self, pi_pred: str, label: str) -> float:
        """Consistency-table entry d(π_pred, label)."""
        return self.d_table[MODES.index(pi_pred)][LABELS.index(label)]


@dataclass(frozen=True, slots=True)
class SerializerConfig(Hashable):
    """Fixed-schema text record (docs/spec.md §2)."""

    version: int = 1  # 1: paper's frozen serializer (prints everything); 2: marks noise; 3: v2, compact layout;
    # 4: v3 + the derived crossing time tx; 5: v4 + the past-acceleration rates (ego accel, agent speed and
    # closing rates)
    max_abs_closing_speed: float = 60.0  # m/s, v2 plausibility bound
    max_range: float = 80.0  # m, v2 plausibility bound on |x|, |y| (monocular)
    max_abs_lateral: float = 30.0  # m, v2 plausibility bound on |y|

    def __post_init__(self) -> None:
        if self.version not in (1, 2, 3, 4, 5):
            raise ValueError(f"serializer version must be 1, 2, 3, 4 or 5, got {self.version}")


@dataclass(frozen=True, slots=True)
class ForecastConfig(Hashable):
    """Geometric forecast π_pred (docs/spec.md §5)."""

    version: int = 2  # 2: an agent's lateral conflict needs it to reach the ego lane within horizon_s
    lateral_rate_threshold: float = 0.6  # m/s, committed ego lateral rate → crosses_lane
    min_history_s: float = 0.3  # s, shorter track history → ambiguous
    closing_threshold: float = 0.5  # m/s, |closing| below this = holding the gap
    agent_lateral_threshold: float = 0.4  # m/s, agent lateral rate toward ego lane → crosses_lane
    lane_half_width: float = 1.75  # m, ego lane half-width used for lateral conflicts
    horizon_s: float = 2.0  # s, forecast horizon


@dataclass(frozen=True, slots=True)
class PlannerConfig(Hashable):
    """Surrogate planner: pure pursuit + lateral-offset correction on a kinematic bicycle (docs/spec.md §7)."""

    dt: float = 0.1  # s, planning cycle
    horizon_s: float = 1.0  # s, committed horizon
    step_s: float = 0.05  # s, integration / waypoint step
    wheelbase: float = 2.8  # m
    lookahead_s: float = 1.0  # s, pure-pursuit lookahead time
    offset_gain: float = 2.5  # 1/s, lateral-offset correction: commanded lateral rate per m offset
    max_lateral_rate: float = 4.0  # m/s, saturation of the commanded lateral rate
    max_lateral_accel: float = 14.0  # m/s², bound on v * yaw rate (aggressive: the incident ends in a rollover)
    heading_gain: float = 6.0  # 1/s, heading tracking gain of the low-level steering
    commit_window_s: float = 0.5  # s, window for the committed lateral rate
    repair_rate: float = 0.5  # m/s, bounded lateral rate of plan repair (docs/spec.md §7)

    def __post_init__(self) -> None:
        if self.dt <= 0 or self.step_s <= 0 or self.horizon_s < self.dt:
            raise ValueError("dt, step_s must be positive and horizon_s >= dt")
        if abs(round(self.dt / self.step_s) * self.step_s - self.dt) > 1e-9:
            raise ValueError("dt must be a multiple of step_s")


@dataclass(frozen=True, slots=True)
class EnvelopeConfig(Hashable):
    """Corridor safety envelope (docs/spec.md §7)."""

    half_width: float = 1.7  # m, corridor half-width around the trusted lane centre
    yellow_tightening: float = 0.2  # m, corridor shrink under Yellow
    red_tightening: float = 0.4  # m, corridor shrink under Red


@dataclass(frozen=True, slots=True)
class RuntimeConfig(Hashable):
    """Cycle-loop runtime rules."""

    intent_budget_ms: float = 60.0  # ms, per-cycle intent budget (deadline wrapper)
    late_factor: float = 1.5  # a cycle whose gap exceeds late_factor * dt is logged `late`
    agent_hold_s: float = 3.0  # s, a vanished agent is carried (occluded) this long, then dropped


@dataclass(frozen=True, slots=True)
class ExperimentConfig(Hashable):
    """Everything that determines a replay's decisions."""

    name: str
    gate: GateConfig
    serializer: SerializerConfig = field(default_factory=SerializerConfig)
    forecast: ForecastConfig = field(default_factory=ForecastConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    tau: float = 1.0  # temperature applied to model logits when the model carries none

    def __post_init__(self) -> None:
        if self.tau <= 0:
            raise ValueError("tau must be positive")

    def with_gate(self, **changes: Any) -> ExperimentConfig:
        """A new config (new hash) with gate fields changed, e.g. ``score="d_only"``."""
        return dataclasses.replace(self, gate=dataclasses.replace(self.gate, **changes))

    def short(self) -> str:
        return f"{self.name}[{self.content_hash()}]"


GATE_V1 = GateConfig(version="v1", lam=1.0, alpha=0.7, theta_on=0.55)
GATE_V2A = GateConfig(version="v2a", lam=1.0, alpha=0.7, theta_on=0.35, abstention=True,
                      d_table=D_TABLE_V2)
GATE_V2B = dataclasses.replace(GATE_V2A, version="v2b", hysteresis=True)

_PRESETS: dict[str, ExperimentConfig] = {}


def register_config(cfg: ExperimentConfig) -> None:
    """Register a named preset; duplicates are refused."""
    if cfg.name in _PRESETS:
        raise ValueError(f"config {cfg.name!r} already registered")
    _PRESETS[cfg.name] = cfg


def get_config(name: str) -> ExperimentConfig:
    """Look up a preset by name; unknown names raise a `KeyError` listing the known ones."""
    try:
        return _PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown config {name!r}; known: {sorted(_PRESETS)}") from None


def config_names() -> tuple[str, ...]:
    return tuple(_PRESETS)


register_config(ExperimentConfig(name="v1", gate=GATE_V1, serializer=SerializerConfig(version=1)))
register_config(ExperimentConfig(name="v2a", gate=GATE_V2A, serializer=SerializerConfig(version=1)))
register_config(ExperimentConfig(name="v2b", gate=GATE_V2B, serializer=SerializerConfig(version=1)))
# Ours, the "next freeze" the paper announces: v2b gate + serializer v2 (implausible values → noise).
register_config(ExperimentConfig(name="v2c", gate=dataclasses.replace(GATE_V2B, version="v2c"),
                                 serializer=SerializerConfig(version=2)))
# Ours: v2c with serializer v3 (v2's noise marking, compact layout: ~33 instead of 85 tokens for the LM).
register_config(ExperimentConfig(name="v2d", gate=dataclasses.replace(GATE_V2B, version="v2d"),
                                 serializer=SerializerConfig(version=3)))

# Ours, round 3 (docs/spec.md §9): the design the preregistered design rule chose (`intentgate gate select` over
# the classical and gbm+logreg reports of the shared corpus, 2026-12-23: "excursion"), frozen with its classical
# train-split fit (`intentgate gate calibrate --design excursion`, 299 train scenes, 22.5 nominal minutes:
# 0.488 false triggers/min, gate before the exit in 668 of 668 clean cases). The fit put the intent weight λ at 0:
# Red comes from the ego's own committed lateral rate ≥ 2 m/s held by s̄ (about five cycles at α 0.7), the
# `uncertain` veto lifted for that excursion, and Red held for one committed horizon. Its gate's `version` is
# the preset's name; `PRESET_DESIGNS` says which design it was fitted from.
GATE_XG1 = dataclasses.replace(GATE_V2B, version="xg1", score="geo_d", veto_lift="crosses_lane", lam=0.0,
                               fused_weight=1.0, min_confidence=0.0, excursion_rate=2.0, red_hold_cycles=10,
                               theta_on=0.8, yellow_offset=0.1)
register_config(ExperimentConfig(name="xg1", gate=GATE_XG1, serializer=SerializerConfig(version=1)))

# Ours, round 4 (docs/spec.md §9): round 3's rule with a clean case counted only when its first Red leads the
# Baseline's exit by at least 2 cycles (`Prereg4Config`: xg1's Red came one cycle before the exit, too late to repair
# the main case). `intentgate gate select --round 4` over the same two reports chose "excursion" again; its classical
# train-split fit (`gate calibrate --design excursion --min-lead 2`, 299 train scenes, 22.5 nominal minutes):
# 0.400 false triggers/min, gated 2 cycles before the exit in 643 of 668 clean cases (0.963). λ is 0 again: a faster
# excursion (3 m/s) and a lower θ_on (0.5: three excursion cycles) instead of 2 m/s and five cycles.
GATE_XG2 = dataclasses.replace(GATE_XG1, version="xg2", excursion_rate=3.0, theta_on=0.5)
register_config(ExperimentConfig(name="xg2", gate=GATE_XG2, serializer=SerializerConfig(version=1)))

#: Presets of ours fitted from an operating-point design (`intentgate.evaluate.operating.DESIGNS`): name → design.
PRESET_DESIGNS: dict[str, str] = {"xg1": "excursion", "xg2": "excursion"}


#: Layout tag of a derived configuration file (`write_config_file`).
CONFIG_FILE_FORMAT = "intentgate-config/1"


class ConfigFileError(ValueError):
    """A derived configuration file that cannot be used (edited, damaged, or made for another model / corpus)."""


def _gate_from(blob: dict[str, Any]) -> GateConfig:
    g = dict(blob)
    g["d_table"] = tuple(tuple(float(v) for v in row) for row in g["d_table"])
    return GateConfig(**g)


def write_config_file(path: Any, cfg: ExperimentConfig, card: dict[str, Any]) -> dict[str, Any]:
    """Write ``cfg`` (a preset with its gate changed) as a derived configuration file with its provenance
    ``card`` (parent, model and its hash, corpus hash, the rule and its figures); returns the written blob.

    The file's own ``hash`` covers everything else in it, so an edited file is refused (`load_config_file`).
    """
    from pathlib import Path

    parent = get_config(card["parent"])
    if dataclasses.replace(cfg, gate=parent.gate, name=parent.name) != parent:
        raise ConfigFileError("a derived configuration may change only the gate of its parent")
    blob: dict[str, Any] = {"format": CONFIG_FILE_FORMAT, "name": cfg.name,
                            "gate": {f.name: getattr(cfg.gate, f.name) for f in dataclasses.fields(cfg.gate)},
                            "config_hash": cfg.content_hash(), **card}
    blob["hash"] = content_hash(json.loads(json.dumps(blob)))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_text(json.dumps(blob, indent=1) + "\n")
    tmp.replace(p)
    return blob


def load_config_file(path: Any, model_id: str | None = None,
                     corpus_hash: str | None = None) -> tuple[ExperimentConfig, dict[str, Any]]:
    """Read a derived configuration file: ``(config, card)``.

    Raises:
        ConfigFileError: not a configuration file, edited after it was written (hash mismatch), thresholds that
            are not finite, or made for another model (``model_id``) or corpus (``corpus_hash``) than given: the
            message names both.
    """
    from pathlib import Path

    p = Path(path)
    try:
        blob = json.loads(p.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise ConfigFileError(f"{p}: not a readable configuration file ({str(exc)[:120]})") from None
    if not isinstance(blob, dict) or blob.get("format") != CONFIG_FILE_FORMAT:
        raise ConfigFileError(f"{p}: not an intentgate configuration file (format {CONFIG_FILE_FORMAT!r})")
    body = {k: v for k, v in blob.items() if k != "hash"}
    if content_hash(body) != blob.get("hash"):
        raise ConfigFileError(f"{p}: content hash {content_hash(body)} != recorded {blob.get('hash')}: the file was "
                              "edited after calibration; recalibrate (intentgate gate calibrate)")
    try:
        parent = get_config(str(blob["parent"]))
        gate = _gate_from(blob["gate"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigFileError(f"{p}: invalid gate ({str(exc)[:160]})") from None
    cfg = dataclasses.replace(parent, name=str(blob["name"]), gate=gate)
    if cfg.content_hash() != blob.get("config_hash"):
        raise ConfigFileError(f"{p}: the configuration hashes to {cfg.content_hash()}, the file records "
                              f"{blob.get('config_hash')}")
    if model_id is not None and blob.get("model") != model_id:
        raise ConfigFileError(f"{p}: calibrated for model {blob.get('model')}, not {model_id}: calibrate for "
                              "this model")
    if corpus_hash is not None and blob.get("corpus_hash") != corpus_hash:
        raise ConfigFileError(f"{p}: calibrated on corpus {blob.get('corpus_hash')}, not {corpus_hash}")
    return cfg, blob


def resolve_config(name_or_path: str, model_id: str | None = None) -> ExperimentConfig:
    """A preset by name, or a derived configuration file by path (checked against ``model_id`` when given)."""
    if name_or_path in _PRESETS:
        return _PRESETS[name_or_path]
    if name_or_path.endswith(".json"):
        return load_config_file(name_or_path, model_id)[0]
    return get_config(name_or_path)
