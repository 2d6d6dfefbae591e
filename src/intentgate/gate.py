"""Divergence score, EWMA, eligibility, hysteresis and risk states (SPEC §6).

The gate is a pure function ``gate_step(state, inputs, cfg) -> (state, decision)``; its memory is the
small frozen `GateState`. `gate_batch` computes the same decisions for a whole log with numpy and is
bit-identical to iterating `gate_step` (tested).

>>> from intentgate.config import GATE_V1
>>> st = GateState()
>>> st, dec = gate_step(st, GateInput(0.51, "pass", "crosses_lane"), GATE_V1)
>>> round(dec.s, 2), round(dec.s_bar, 3), dec.risk.value
(1.29, 0.387, 'green')
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .config import GateConfig
from .types import LABELS, MODES, ForecastMode, GateDecision, GateState, RiskState
from .variants import get_eligibility, get_score

_CROSSES = ForecastMode.CROSSES_LANE.value
_UNCERTAIN = "uncertain"


@dataclass(frozen=True, slots=True)
class GateInput:
    """What the gate consumes for one cycle (the focal agent's intent and forecast)."""

    confidence: float  # c_t in [0, 1]; ignored when label is None
    label: str | None  # MAP label; None = no model output this cycle (geometry fallback)
    pi_pred: str  # forecast mode
    focal_agent: str | None = None
    post: bool = False  # the focal agent is in phase post (after its interaction); read by GateConfig.veto_lift
    ego_rate: float = 0.0  # m/s, the ego's committed lateral rate; read by GateConfig.excursion_rate


def score(inp: GateInput, cfg: GateConfig) -> tuple[float, float]:
    """Raw divergence ``(s_t, d_t)`` for the configured score variant (`intentgate.variants`).

    A cycle without model output (``label is None``: no agents, deadline miss, invalid records) is
    scored by the geometry-only rule whatever the variant.
    """
    geo = _geo(inp, cfg)
    variant = get_score(cfg.score)
    if inp.label is None or not variant.uses_model:
        return geo, 0.0
    d = cfg.d(inp.pi_pred, inp.label)
    return variant.scalar(1.0 - inp.confidence, d, geo, cfg.lam, cfg.fused_weight), d


def _geo(inp: GateInput, cfg: GateConfig) -> float:
    """The geometric cue: the focal forecast crosses the lane, or (``cfg.excursion_rate`` > 0) the ego's own
    committed lateral rate is at least that fast."""
    if cfg.excursion_rate > 0.0:
        return 1.0 if abs(inp.ego_rate) >= cfg.excursion_rate else 0.0
    return 1.0 if inp.pi_pred == _CROSSES else 0.0


def is_eligible(inp: GateInput, cfg: GateConfig) -> bool:
    """May this cycle raise Red? Under abstention (v2, deployed) an `uncertain` MAP cycle may not, unless
    ``cfg.veto_lift`` lifts the veto for it (ours: a focal forecast that crosses the lane, optionally only in
    phase post); a model cycle below ``cfg.min_confidence`` may not (a cycle without model output always may)."""
    ok = bool(get_eligibility(cfg.eligibility).scalar(inp.label == _UNCERTAIN, cfg.abstention))
    if not ok and cfg.veto_lift != "none" and _geo(inp, cfg) > 0.0:
        ok = cfg.veto_lift == "crosses_lane" or inp.post
    if ok and cfg.min_confidence > 0.0 and inp.label is not None:
        ok = inp.confidence >= cfg.min_confidence
    return ok


def _risk(raised: bool, s_bar: float, cfg: GateConfig) -> RiskState:
    """Red when raised; else Yellow from θ_off up (the band [θ_off, θ_on), a vetoed cycle above θ_on,
    and a v2a cycle just released); else Green."""
    if raised:
        return RiskState.RED
    if s_bar >= cfg.theta_off:
        return RiskState.YELLOW
    return RiskState.GREEN


def gate_step(state: GateState, inp: GateInput, cfg: GateConfig) -> tuple[GateState, GateDecision]:
    """Advance the gate by one cycle."""
    if inp.pi_pred not in MODES:
        raise ValueError(f"pi_pred must be one of {MODES}, got {inp.pi_pred!r}")
    if inp.label is not None and inp.label not in LABELS:
        raise ValueError(f"label must be one of {LABELS} or None, got {inp.label!r}")
    s, d = score(inp, cfg)
    s_bar = cfg.alpha * state.s_bar + (1.0 - cfg.alpha) * s
    eligible = is_eligible(inp, cfg)
    on = s_bar >= cfg.theta_on and eligible
    held = state.raised and state.hold > 0
    if cfg.hysteresis:
        raised = True if on else (state.raised and (s_bar >= cfg.theta_off or held))
    else:
        raised = on or held
    hold = (max(cfg.red_hold_cycles - 1, 0) if not state.raised else max(state.hold - 1, 0)) if raised else 0
    risk = _risk(raised, s_bar, cfg)
    new = dataclasses.replace(state, s_bar=s_bar, raised=raised, cycles=state.cycles + 1, hold=hold)
    conf = inp.confidence if inp.label is not None else 0.0
    return new, GateDecision(s, s_bar, conf, d, inp.label, inp.pi_pred, eligible, raised, risk,
                             inp.focal_agent)


def eligible_batch(eligible: np.ndarray, crosses: np.ndarray, has_model: np.ndarray, confidence: np.ndarray,
                   cfg: GateConfig, post: np.ndarray | None = None) -> np.ndarray:
    """`is_eligible`'s veto lift and confidence veto over arrays: ``eligible`` (n,) bool from the eligibility rule,
    ``crosses`` (n,) bool focal forecast crosses_lane, ``has_model`` (n,) bool, ``confidence`` (n,) float."""
    if cfg.veto_lift != "none":
        lift = crosses if cfg.veto_lift == "crosses_lane" else crosses & (
            np.zeros(crosses.shape, bool) if post is None else np.asarray(post, dtype=bool))
        eligible = eligible | lift
    if cfg.min_confidence > 0.0:
        eligible = eligible & (~has_model | (confidence >= cfg.min_confidence))
    return eligible


@dataclass(frozen=True, slots=True)
class GateBatch:
    """Vectorized gate output for a log of n cycles; every array is (n,)."""

    s: np.ndarray  # float64
    s_bar: np.ndarray  # float64
    eligible: np.ndarray  # bool
    raised: np.ndarray  # bool
    risk: np.ndarray  # int8: 0 green, 1 yellow, 2 red


def gate_batch(confidence: np.ndarray, label_idx: np.ndarray, mode_idx: np.ndarray, cfg: GateConfig,
               s_bar0: float = 0.0, raised0: bool = False, post: np.ndarray | None = None,
               ego_rate: np.ndarray | None = None) -> GateBatch:
    """The gate over a whole log at once; identical to iterating `gate_step`.

    Args:
        confidence: (n,) float c_t.
        label_idx: (n,) int index into LABELS, or -1 for "no model output".
        mode_idx: (n,) int index into MODES.
        cfg: the gate configuration.
        s_bar0, raised0: the state before the first cycle.
        post: (n,) bool, the focal agent is in phase post (`GateInput.post`); None: never.
        ego_rate: (n,) float m/s, the ego's committed lateral rate (`GateInput.ego_rate`); None: 0.
    """
    from scipy.signal import lfilter

    c = np.asarray(confidence, dtype=np.float64)
    li = np.asarray(label_idx, dtype=np.int64)
    mi = np.asarray(mode_idx, dtype=np.int64)
    n = c.shape[0]
    if cfg.excursion_rate > 0.0:
        er = np.zeros(n) if ego_rate is None else np.abs(np.asarray(ego_rate, dtype=np.float64))
        geo = (er >= cfg.excursion_rate).astype(np.float64)
    else:
        geo = (mi == MODES.index(_CROSSES)).astype(np.float64)
    table = np.asarray(cfg.d_table, dtype=np.float64)
    has = li >= 0
    d = np.where(has, table[mi, np.where(has, li, 0)], 0.0)
    variant = get_score(cfg.score)
    s_model = variant.vector(1.0 - c, d, geo, cfg.lam, cfg.fused_weight) if variant.uses_model else geo
    s = np.where(has, np.broadcast_to(s_model, c.shape), geo)
    a = cfg.alpha
    if n:
        s_bar, _ = lfilter([1.0 - a], [1.0, -a], s, zi=[a * s_bar0])
    else:
        s_bar = np.empty(0)
    eligible = np.asarray(get_eligibility(cfg.eligibility).vector(li == LABELS.index(_UNCERTAIN), cfg.abstention),
                          dtype=bool)
    eligible = eligible_batch(eligible, geo > 0, has, c, cfg, post)
    raised = raise_batch(np.asarray(s_bar), eligible, cfg.theta_on, cfg.theta_off, cfg.hysteresis, raised0,
                         cfg.red_hold_cycles)
    yellow = ~raised & (s_bar >= cfg.theta_off)  # θ_off < θ_on: covers vetoed cycles above θ_on
    risk = np.where(raised, 2, np.where(yellow, 1, 0)).astype(np.int8)
    return GateBatch(s, np.asarray(s_bar), eligible, raised, risk)


def raise_batch(s_bar: np.ndarray, eligible: np.ndarray, theta_on: float, theta_off: float, hysteresis: bool,
                raised0: bool = False, hold: int = 0) -> np.ndarray:
    """(n,) bool Red flag from the smoothed score ``s_bar`` (n,) and ``eligible`` (n,): `gate_batch`'s raise rule
    at thresholds ``theta_on`` / ``theta_off`` (the operating-point sweep calls it once per θ); ``hold``: the
    dwell of a rising Red in cycles (`GateConfig.red_hold_cycles`; a short loop, the flag depends on its past)."""
    n = s_bar.shape[0]
    on = (s_bar >= theta_on) & eligible
    if hold > 0:
        out = np.zeros(n, bool)
        up, left = raised0, 0
        keep = (s_bar >= theta_off) if hysteresis else np.zeros(n, bool)
        for k in range(n):
            held = up and left > 0
            new = bool(on[k] or (up and (keep[k] or held)))
            left = (hold - 1 if not up else max(left - 1, 0)) if new else 0
            up = out[k] = new
        return out
    if not hysteresis:
        return np.asarray(on, dtype=bool)
    off = s_bar < theta_off
    idx = np.arange(n)
    last_on = np.maximum.accumulate(np.where(on, idx, -1)) if n else idx
    last_off = np.maximum.accumulate(np.where(off, idx, -1)) if n else idx
    # raised if the latest "on" event is newer than the latest "off" event; before any event,
    # the initial flag persists until the first "off"
    return np.asarray((last_on > last_off) | ((last_on < 0) & (last_off < 0) & raised0), dtype=bool)
