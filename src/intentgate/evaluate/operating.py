"""Operating points of the gate on real traffic: detection against false triggers per minute (docs/spec.md §9).

The decisions of a gate are a function of a few gate-independent per-cycle inputs: for each cycle, the
scored agents' calibrated confidence, MAP label, forecast mode and phase (the layer's `Perception`), and the
geometry mode of a cycle without model output. A `Trace` keeps exactly those. Any gate configuration —
score variant, λ, w, veto rule, thresholds — then gives its per-cycle Red flag from the trace
(`trace_raised`), without replaying:

- a fault-injection case is traced along the Baseline's path (the Intent Only arm under a gate that never
  raises: before its first Red every gated arm drives that path, so the first Red of the Intent Only arm under
  any gate is read off the trace exactly; tested against the closed-loop runs);
- its uninjected control the same way (the control "goes Red" iff its trace raises anywhere);
- a recorded scene's nominal segments open-loop, as `nominal.score_scene` scores them (the EWMA restarts at each
  segment).

`sweep` turns traces into `Point`s (false triggers per nominal minute, clean-case gate-before-exit) per θ_on,
with per-scene aggregates so that `bootstrap_ci` can resample scenes. `calibrate` applies the written rule
(`RULE`) on training scenes only.

>>> from intentgate.config import get_config
>>> tr = Trace.from_rows([0, 1, 2], [0.4] * 3, [4] * 3, [2] * 3, [True] * 3, [4] * 3)  # uncertain, crosses_lane, post
>>> trace_raised(tr, get_config("v2b").gate).tolist()  # s̄ 0.18, 0.31, 0.39: above θ_on at cycle 2, but vetoed
[False, False, False]
>>> trace_raised(tr, DESIGNS["veto_post"].base).tolist()
[False, False, True]
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import GateConfig
from ..gate import gate_batch, raise_batch
from ..types import LABELS, MODES

#: Version of the trace layout (enters the report cache key: a new layout recomputes, never misreads).
TRACE_VERSION = 2
#: The written calibration rule (docs/spec.md §9); `calibrate` implements it and every card quotes it.
RULE = ("maximise clean-case gate-before-exit on the training scenes subject to false triggers <= "
        "{max_fp_per_min}/min on their nominal minutes; ties: fewer false triggers, then the higher theta_on; "
        "no point within the bound: the one with the fewest false triggers (the bound fails)")
#: False triggers per nominal minute the rule allows (the issue's and B1's bound).
MAX_FP_PER_MIN = 0.5
_UNC = LABELS.index("uncertain")
_CROSSES = MODES.index("crosses_lane")


@dataclass(frozen=True, slots=True)
class Trace:
    """Gate-independent inputs of ``cycles`` consecutive cycles; agent rows sorted by (cycle, agent id).

    Rows: ``cycle`` (n,) int, ``conf`` (n,) float c_t, ``label`` (n,) int into LABELS, ``mode`` (n,) int into MODES,
    ``post`` (n,) bool phase post. ``geo_mode`` (cycles,) int: the forecast mode the gate uses on a cycle with no
    rows (no agents, model fallback). ``ego_rate`` (cycles,) float m/s: the ego's committed lateral rate.
    """

    cycle: np.ndarray
    conf: np.ndarray
    label: np.ndarray
    mode: np.ndarray
    post: np.ndarray
    geo_mode: np.ndarray
    ego_rate: np.ndarray

    @property
    def cycles(self) -> int:
        return int(self.geo_mode.shape[0])

    @staticmethod
    def from_rows(cycle: Any, conf: Any, label: Any, mode: Any, post: Any, geo_mode: Any,
                  ego_rate: Any = None) -> Trace:
        """From array-likes: (n,) rows, (cycles,) geometry modes and ego rates (None: 0)."""
        g = np.asarray(geo_mode, np.int64)
        er = np.zeros(len(g)) if ego_rate is None else np.asarray(ego_rate, np.float64)
        if er.shape != g.shape or not np.all(np.isfinite(er)):
            raise ValueError("ego_rate must be finite, one per cycle")
        return Trace(np.asarray(cycle, np.int64), np.asarray(conf, np.float64), np.asarray(label, np.int64),
                     np.asarray(mode, np.int64), np.asarray(post, bool), g, er)

    def to_json(self) -> dict[str, Any]:
        return {"cycle": self.cycle.tolist(), "conf": [round(float(c), 9) for c in self.conf],
                "label": self.label.tolist(), "mode": self.mode.tolist(), "post": self.post.astype(int).tolist(),
                "geo_mode": self.geo_mode.tolist(), "ego_rate": [round(float(r), 6) for r in self.ego_rate]}

    @staticmethod
    def from_json(d: dict[str, Any]) -> Trace:
        tr = Trace.from_rows(d["cycle"], d["conf"], d["label"], d["mode"], [bool(p) for p in d["post"]],
                             d["geo_mode"], d["ego_rate"])
        n = len(tr.cycle)
        if not (len(tr.conf) == len(tr.label) == len(tr.mode) == len(tr.post) == n):
            raise ValueError("trace rows disagree in length")
        if n and (tr.cycle.min() < 0 or tr.cycle.max() >= tr.cycles or np.any(np.diff(tr.cycle) < 0)):
            raise ValueError("trace cycles out of range or unsorted")
        return tr

    def window(self, a: int, b: int) -> Trace:
        """The cycles [a, b) as a trace of their own (cycle numbers from 0)."""
        m = (self.cycle >= a) & (self.cycle < b)
        return Trace(self.cycle[m] - a, self.conf[m], self.label[m], self.mode[m], self.post[m], self.geo_mode[a:b],
                     self.ego_rate[a:b])


def trace_from_outputs(outputs: Iterable[Any], ego_rates: Sequence[float]) -> Trace:
    """A trace from the `layer.LayerOutput` of each cycle (in cycle order) and the ego's committed lateral rate
    (m/s) the cycle's input carried."""
    cyc: list[int] = []
    conf: list[float] = []
    lab: list[int] = []
    mode: list[int] = []
    post: list[bool] = []
    geo: list[int] = []
    for k, out in enumerate(outputs):
        geo.append(MODES.index(out.decision.pi_pred))
        if not out.dists:
            continue
        for a, m, dist in zip(out.agents, out.pi_pred, out.dists, strict=True):
            cyc.append(k)
            conf.append(float(dist.confidence))
            lab.append(LABELS.index(dist.label))
            mode.append(MODES.index(m))
            post.append(a.phase == "post")
    return Trace.from_rows(cyc, conf, lab, mode, post, geo, ego_rates)


@dataclass(frozen=True, slots=True)
class CaseTrace:
    """A fault-injection case traced along the Baseline's path, injected and uninjected."""

    key: str
    source: str
    scene_id: str
    k0: int  # cycle of t0 (the first cycle at or after it)
    exit_cycle: int | None  # Baseline's corridor exit (None: it stays inside)
    injected: Trace
    control: Trace

    def to_json(self) -> dict[str, Any]:
        return {"key": self.key, "source": self.source, "scene_id": self.scene_id, "k0": self.k0,
                "exit_cycle": self.exit_cycle, "injected": self.injected.to_json(), "control": self.control.to_json()}

    @staticmethod
    def from_json(d: dict[str, Any]) -> CaseTrace:
        return CaseTrace(d["key"], d["source"], d["scene_id"], int(d["k0"]),
                         None if d["exit_cycle"] is None else int(d["exit_cycle"]),
                         Trace.from_json(d["injected"]), Trace.from_json(d["control"]))


@dataclass(frozen=True, slots=True)
class SceneTrace:
    """A recorded scene's nominal segments (each [a, b) cycles, the EWMA restarting at a)."""

    scene_id: str
    source: str
    dt: float  # s
    segments: tuple[tuple[int, int], ...]
    trace: Trace

    @property
    def minutes(self) -> float:
        return sum(b - a for a, b in self.segments) * self.dt / 60.0

    def to_json(self) -> dict[str, Any]:
        return {"scene_id": self.scene_id, "source": self.source, "dt": self.dt,
                "segments": [list(s) for s in self.segments], "trace": self.trace.to_json()}

    @staticmethod
    def from_json(d: dict[str, Any]) -> SceneTrace:
        return SceneTrace(d["scene_id"], d["source"], float(d["dt"]), tuple((int(a), int(b)) for a, b in d["segments"]),
                          Trace.from_json(d["trace"]))


def never_raise(gate: GateConfig) -> GateConfig:
    """``gate`` with a θ_on no score reaches: its Intent Only arm drives the Baseline's path (the tracing gate)."""
    return dataclasses.replace(gate, theta_on=1e9)


def focal_inputs(tr: Trace, gate: GateConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per cycle the focal agent's (conf, label or −1, mode, post), each (cycles,): the layer's rule (the highest
    raw score s_t, ties within 1e-12 to the first row in id order); a cycle without rows uses ``geo_mode``."""
    T = tr.cycles
    conf, lab, mode, post = np.zeros(T), np.full(T, -1, np.int64), tr.geo_mode.copy(), np.zeros(T, bool)
    if len(tr.cycle):
        s = gate_batch(tr.conf, tr.label, tr.mode, gate, ego_rate=tr.ego_rate[tr.cycle]).s
        pick = np.empty(0, np.int64)
        starts = np.flatnonzero(np.r_[True, tr.cycle[1:] != tr.cycle[:-1]])
        ends = np.r_[starts[1:], len(tr.cycle)]
        single = ends - starts == 1
        picks = [starts[single]]
        for a, b in zip(starts[~single].tolist(), ends[~single].tolist(), strict=True):
            best, arg = s[a], a
            for i in range(a + 1, b):
                if s[i] > best + 1e-12:
                    best, arg = s[i], i
            picks.append(np.array([arg]))
        pick = np.concatenate(picks)
        k = tr.cycle[pick]
        conf[k], lab[k], mode[k], post[k] = tr.conf[pick], tr.label[pick], tr.mode[pick], tr.post[pick]
    return conf, lab, mode, post


@dataclass(frozen=True, slots=True)
class Smoothed:
    """A gate's θ-independent per-cycle series on one trace (or segment): s̄ and eligibility, (cycles,)."""

    s_bar: np.ndarray
    eligible: np.ndarray


def smoothed(tr: Trace, gate: GateConfig, segments: Sequence[tuple[int, int]] | None = None) -> list[Smoothed]:
    """s̄ and eligibility of ``gate`` on the whole trace, or per segment (EWMA restarting at each)."""
    c, li, mi, po = focal_inputs(tr, gate)
    segs = [(0, tr.cycles)] if segments is None else list(segments)
    out = []
    for a, b in segs:
        gb = gate_batch(c[a:b], li[a:b], mi[a:b], gate, post=po[a:b], ego_rate=tr.ego_rate[a:b])
        out.append(Smoothed(gb.s_bar, gb.eligible))
    return out


def trace_raised(tr: Trace, gate: GateConfig) -> np.ndarray:
    """(cycles,) bool Red flag of ``gate`` over a whole trace (from a fresh gate state)."""
    sm = smoothed(tr, gate)[0]
    return raise_batch(sm.s_bar, sm.eligible, gate.theta_on, gate.theta_off, gate.hysteresis, False,
                       gate.red_hold_cycles)


def theta_off_of(theta_on: float, gate: GateConfig) -> float:
    return theta_on - min(gate.yellow_offset, theta_on / 2)


@dataclass(frozen=True, slots=True)
class SceneAgg:
    """Per-scene aggregates of one gate at one θ: nominal (cycles, triggers) and cases (clean, positive, gated)."""

    scene_id: str
    source: str
    nominal_cycles: int
    triggers: int
    clean: int  # cases whose control never goes Red and that are not Red at t0
    clean_positive: int  # of which the Baseline leaves the corridor
    gated_before_exit: int  # of which the first Red at or after t0 comes before that exit


@dataclass(frozen=True, slots=True)
class Point:
    """One operating point: a gate at one θ over a set of scenes."""

    theta_on: float
    theta_off: float
    false_triggers_per_min: float
    nominal_minutes: float
    triggers: int
    clean_cases: int
    clean_positive: int
    gate_before_exit: float  # fraction of clean positive cases gated before the Baseline's exit
    scenes: tuple[SceneAgg, ...]

    def minutes_by_source(self, dt: float = 0.1) -> dict[str, float]:
        out: dict[str, float] = {}
        for s in self.scenes:
            out[s.source] = out.get(s.source, 0.0) + s.nominal_cycles * dt / 60.0
        return {k: round(v, 4) for k, v in sorted(out.items()) if v > 0}


def raise_grid(s_bar: np.ndarray, eligible: np.ndarray, theta_on: np.ndarray, theta_off: np.ndarray,
               hysteresis: bool, hold: int = 0) -> np.ndarray:
    """(len(theta_on), n) bool: `gate.raise_batch` at every threshold pair at once (tested identical)."""
    n = s_bar.shape[0]
    if hold > 0:
        return np.array([raise_batch(s_bar, eligible, float(a), float(b), hysteresis, False, hold)
                         for a, b in zip(theta_on, theta_off, strict=True)]).reshape(len(theta_on), n)
    on = (s_bar[None, :] >= theta_on[:, None]) & eligible[None, :]
    if not hysteresis or n == 0:
        return on
    off = s_bar[None, :] < theta_off[:, None]
    idx = np.broadcast_to(np.arange(n), on.shape)
    last_on = np.maximum.accumulate(np.where(on, idx, -1), axis=1)
    last_off = np.maximum.accumulate(np.where(off, idx, -1), axis=1)
    return np.asarray(last_on > last_off, dtype=bool)


def sweep(gate: GateConfig, cases: Sequence[CaseTrace], scenes: Sequence[SceneTrace],
          thetas: Sequence[float], dt: float = 0.1, min_lead: int = 1) -> list[Point]:
    """The gate at each θ_on of ``thetas`` (θ_off = θ_on − yellow_offset, capped at θ_on / 2) over the traces.

    A clean positive case counts as gated before the exit when its first Red comes at least ``min_lead`` cycles
    before the Baseline's exit cycle (1: any cycle before it; round 4 asks 2, the lead the main case's repair
    needs)."""
    return sweep_leads(gate, cases, scenes, thetas, (min_lead,), dt)[min_lead]


def sweep_leads(gate: GateConfig, cases: Sequence[CaseTrace], scenes: Sequence[SceneTrace],
                thetas: Sequence[float], leads: Sequence[int], dt: float = 0.1) -> dict[int, list[Point]]:
    """`sweep` for several ``leads`` at once (one smoothing pass; each lead's points identical to its own sweep)."""
    leads = tuple(dict.fromkeys(int(x) for x in leads))
    if not leads or min(leads) < 1:
        raise ValueError(f"min_lead must be at least 1 cycle, got {leads}")
    per: dict[str, dict[str, Any]] = {}

    def slot(sid: str, src: str) -> dict[str, Any]:
        return per.setdefault(sid, {"source": src, "cyc": 0, "trig": np.zeros(len(thetas), np.int64),
                                    "clean": np.zeros(len(thetas), np.int64), "pos": np.zeros(len(thetas), np.int64),
                                    "det": {ld: np.zeros(len(thetas), np.int64) for ld in leads}})

    th_on = np.asarray(thetas, np.float64)
    th_off = np.array([theta_off_of(t, gate) for t in thetas])
    for sc in scenes:
        d = slot(sc.scene_id, sc.source)
        d["cyc"] += sum(b - a for a, b in sc.segments)
        for sm in smoothed(sc.trace, gate, sc.segments):
            r = raise_grid(sm.s_bar, sm.eligible, th_on, th_off, gate.hysteresis, gate.red_hold_cycles)
            if r.shape[1]:
                d["trig"] += r[:, 0].astype(np.int64) + (r[:, 1:] & ~r[:, :-1]).sum(axis=1)
    for ct in cases:
        d = slot(ct.scene_id, ct.source)
        inj, ctl = smoothed(ct.injected, gate)[0], smoothed(ct.control, gate)[0]
        ctl_red = raise_grid(ctl.s_bar, ctl.eligible, th_on, th_off, gate.hysteresis, gate.red_hold_cycles).any(axis=1)
        r = raise_grid(inj.s_bar, inj.eligible, th_on, th_off, gate.hysteresis, gate.red_hold_cycles)[:, ct.k0:]
        has = r.any(axis=1)
        first = np.where(has, r.argmax(axis=1) + ct.k0, -1)
        clean = ~ctl_red & (first != ct.k0)  # Red already up at t0: not an answer to the disturbance
        d["clean"] += clean
        if ct.exit_cycle is not None:
            d["pos"] += clean
            for ld in leads:
                d["det"][ld] += clean & has & (first <= ct.exit_cycle - ld)
    out: dict[int, list[Point]] = {}
    for ld in leads:
        points = []
        for i, th in enumerate(thetas):
            aggs = tuple(SceneAgg(sid, d["source"], int(d["cyc"]), int(d["trig"][i]), int(d["clean"][i]),
                                  int(d["pos"][i]), int(d["det"][ld][i])) for sid, d in sorted(per.items()))
            cyc = sum(a.nominal_cycles for a in aggs)
            trig = sum(a.triggers for a in aggs)
            pos = sum(a.clean_positive for a in aggs)
            minutes = cyc * dt / 60.0
            points.append(Point(float(th), theta_off_of(th, gate), trig / minutes if minutes else math.inf,
                                round(minutes, 4), trig, sum(a.clean for a in aggs), pos,
                                sum(a.gated_before_exit for a in aggs) / pos if pos else 0.0, aggs))
        out[ld] = points
    return out


def bootstrap_ci(aggs: Sequence[SceneAgg], draws: int = 2000, seed: int = 0,
                 dt: float = 0.1) -> tuple[tuple[float, float], tuple[float, float]]:
    """95 % scene-bootstrap intervals of (false triggers per minute, clean-case gate-before-exit)."""
    if not aggs:
        return (math.nan, math.nan), (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    a = np.array([[s.nominal_cycles, s.triggers, s.clean_positive, s.gated_before_exit] for s in aggs], np.float64)
    w = rng.multinomial(len(aggs), np.full(len(aggs), 1.0 / len(aggs)), size=draws).astype(np.float64)
    tot = w @ a
    with np.errstate(divide="ignore", invalid="ignore"):
        fp = tot[:, 1] / (tot[:, 0] * dt / 60.0)
        det = tot[:, 3] / tot[:, 2]
    fp, det = fp[np.isfinite(fp)], det[np.isfinite(det)]

    def q(x: np.ndarray) -> tuple[float, float]:
        return (round(float(np.quantile(x, 0.025)), 4), round(float(np.quantile(x, 0.975)), 4)) if len(x) else (
            math.nan, math.nan)

    return q(fp), q(det)


def select(points: Sequence[Point], max_fp_per_min: float = MAX_FP_PER_MIN) -> tuple[Point, bool]:
    """The point `RULE` picks, and whether it meets the false-trigger bound."""
    if not points:
        raise ValueError("no operating points to select from")
    ok = [p for p in points if p.false_triggers_per_min <= max_fp_per_min]
    if ok:
        return max(ok, key=lambda p: (p.gate_before_exit, -p.false_triggers_per_min, p.theta_on)), True
    return min(points, key=lambda p: (p.false_triggers_per_min, -p.gate_before_exit, -p.theta_on)), False


def at_theta(gate: GateConfig, theta_on: float) -> GateConfig:
    """``gate`` at θ_on (θ_off as the sweep sets it: θ_on − yellow_offset, capped at θ_on / 2)."""
    return dataclasses.replace(gate, theta_on=theta_on, yellow_offset=min(gate.yellow_offset, theta_on / 2))


@dataclass(frozen=True, slots=True)
class Design:
    """A gate design whose thresholds (and weights) the rule fits: a base gate and its candidate settings."""

    name: str
    description: str
    base: GateConfig
    grid: tuple[tuple[tuple[str, Any], ...], ...] = ((),)  # candidate gate-field changes besides θ

    def candidates(self) -> list[GateConfig]:
        return [dataclasses.replace(self.base, **dict(ch)) for ch in self.grid]


#: cycles: the excursion design holds a rising Red for one committed horizon (`PlannerConfig.horizon_s` 1.0 s at
#: dt 0.1 s): gating flattens the committed path, so the excursion that raised Red is gone the next cycle.
EXCURSION_HOLD_CYCLES = 10


def _designs() -> dict[str, Design]:
    from ..config import GATE_V2B

    v2b = dataclasses.replace(GATE_V2B, version="v2b")
    fused = tuple((("score", "fused"), ("veto_lift", "crosses_lane"), ("lam", lam), ("fused_weight", w))
                  for lam in (0.5, 1.0) for w in (0.5, 1.0, 2.0))
    geo_d = tuple((("score", "geo_d"), ("veto_lift", "crosses_lane"), ("lam", lam), ("fused_weight", 1.0),
                   ("min_confidence", c)) for lam in (0.0, 0.5, 1.0) for c in (0.0, 0.5, 0.6))
    excursion = tuple((("score", sc), ("veto_lift", "crosses_lane"), ("lam", lam), ("fused_weight", w),
                       ("excursion_rate", r), ("red_hold_cycles", EXCURSION_HOLD_CYCLES))
                      for r in (1.0, 1.5, 2.0, 3.0) for sc, lam, w in (("geo_d", 0.0, 1.0), ("geo_d", 0.5, 1.0),
                                                                      ("fused", 1.0, 2.0)))
    return {d.name: d for d in (
        Design("excursion", "ours: the geometric term is the ego's own committed lateral rate beyond r m/s (an "
                            "abnormal excursion), outside the veto; λ d + w geo or (1 − c) + λ d + w geo; r, λ, θ "
                            "fitted", v2b, excursion),
        Design("v2b", "the paper's v2b score and veto, θ_on refitted per model (candidate d)", v2b),
        Design("veto_post", "v2b, the veto lifted for a focal crosses_lane forecast in phase post (candidate a)",
               dataclasses.replace(v2b, veto_lift="post_crosses_lane")),
        Design("fused_lift", "(1 − c) + λ d + w geo, the geometric term outside the veto; λ, w, θ fitted "
                             "(candidate b)", v2b, fused),
        Design("geo_d", "λ d + w geo, the veto lifted for crosses_lane, confidence only as a veto (min c); "
                        "λ, min c, θ fitted (candidate c)", v2b, geo_d))}


#: The designs the operating-point search compares (docs/spec.md §9), by name.
DESIGNS: dict[str, Design] = _designs()


@dataclass(frozen=True, slots=True)
class Fitted:
    """A design's candidate at the θ the rule chose on some scenes, and how it does there."""

    design: str
    gate: GateConfig
    train: Point  # on the scenes it was fitted on
    within_bound: bool


def _pool(aggs: Iterable[SceneAgg], theta_on: float, theta_off: float, dt: float = 0.1) -> Point:
    aggs = tuple(aggs)
    cyc = sum(a.nominal_cycles for a in aggs)
    trig = sum(a.triggers for a in aggs)
    pos = sum(a.clean_positive for a in aggs)
    minutes = cyc * dt / 60.0
    return Point(theta_on, theta_off, trig / minutes if minutes else math.inf, round(minutes, 4), trig,
                 sum(a.clean for a in aggs), pos, sum(a.gated_before_exit for a in aggs) / pos if pos else 0.0, aggs)


def restrict(p: Point, scenes: set[str] | frozenset[str], dt: float = 0.1) -> Point:
    """The point pooled over ``scenes`` only."""
    return _pool((a for a in p.scenes if a.scene_id in scenes), p.theta_on, p.theta_off, dt)


def fit_design(curves: Sequence[tuple[GateConfig, Sequence[Point]]], scenes: set[str] | frozenset[str],
               design: str, max_fp_per_min: float = MAX_FP_PER_MIN) -> Fitted:
    """`RULE` over every candidate × θ of a design, on ``scenes`` only (``curves``: each candidate's sweep)."""
    best: tuple[Point, bool, GateConfig] | None = None
    for gate, pts in curves:
        p, ok = select([restrict(q, scenes) for q in pts], max_fp_per_min)
        if best is None or _better(p, ok, best[0], best[1]):
            best = (p, ok, gate)
    assert best is not None
    p, ok, gate = best
    return Fitted(design, at_theta(gate, p.theta_on), p, ok)


def _better(p: Point, ok: bool, q: Point, q_ok: bool) -> bool:
    """`RULE`'s order between two selected points (strictly better only: the first candidate wins ties)."""
    if ok != q_ok:
        return ok
    if ok:
        return (p.gate_before_exit, -p.false_triggers_per_min) > (q.gate_before_exit, -q.false_triggers_per_min)
    return (-p.false_triggers_per_min, p.gate_before_exit) > (-q.false_triggers_per_min, q.gate_before_exit)


def _point_json(p: Point, gate: GateConfig, design: str, model: str, calibrated_on: str, selected: bool,
                draws: int = 2000) -> dict[str, Any]:
    fci, dci = bootstrap_ci(p.scenes, draws)
    return {"config": design, "variant": gate.score, "eligibility": gate.eligibility, "veto_lift": gate.veto_lift,
            "lam": gate.lam, "fused_weight": gate.fused_weight, "min_confidence": gate.min_confidence,
            "excursion_rate": gate.excursion_rate, "red_hold_cycles": gate.red_hold_cycles, "model": model,
            "theta_on": round(p.theta_on, 6), "theta_off": round(p.theta_off, 6),
            "calibrated_on": calibrated_on,
            "false_triggers_per_min": round(p.false_triggers_per_min, 4), "false_triggers_ci": list(fci),
            "triggers": p.triggers, "nominal_minutes": p.nominal_minutes, "nominal_sources": p.minutes_by_source(),
            "clean_cases": p.clean_cases, "clean_positive": p.clean_positive,
            "gate_before_exit": round(p.gate_before_exit, 4), "gate_before_exit_ci": list(dci),
            "selected": selected, "gate_hash": gate.content_hash(), "min_lead_cycles": 1}


def heldout_point(curves: Sequence[tuple[GateConfig, Sequence[Point]]], cases: Sequence[CaseTrace],
                  scenes: Sequence[SceneTrace], scene_fold: dict[str, int], design: Design, model: str,
                  min_lead: int = 1) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """A design calibrated out of fold: for each fold, `fit_design` on the other folds' scenes (``curves``: the
    design's candidates swept with the same ``min_lead``), that gate scored on the fold's own scenes; the held-out
    aggregates of all folds pooled. Returns the pooled point's JSON (``calibrated_on`` "train_folds") and the
    per-fold fits."""
    all_scenes = frozenset({c.scene_id for c in cases} | {s.scene_id for s in scenes})
    folds = sorted(set(scene_fold.get(s, 0) for s in all_scenes))
    held: list[SceneAgg] = []
    per_fold: list[dict[str, Any]] = []
    for k in folds:
        test = frozenset(s for s in all_scenes if scene_fold.get(s, 0) == k)
        f = fit_design(curves, all_scenes - test, design.name)
        gk = f.gate
        hp = sweep(gk, [c for c in cases if c.scene_id in test], [s for s in scenes if s.scene_id in test],
                   [gk.theta_on], min_lead=min_lead)[0]
        held.extend(hp.scenes)
        per_fold.append({"fold": k, "gate": _gate_json(gk), "train_fp_per_min": round(
            f.train.false_triggers_per_min, 4), "train_gate_before_exit": round(f.train.gate_before_exit, 4),
            "within_bound": f.within_bound, "heldout_scenes": len(test)})
    pooled = _pool(held, math.nan, math.nan)
    rep = per_fold[0]["gate"]
    p_json = _point_json(pooled, at_theta(dataclasses.replace(design.base, **{
        k: v for k, v in rep.items() if k not in ("theta_on", "yellow_offset")}), rep["theta_on"]), design.name,
        model, "train_folds", True)
    p_json["theta_on"] = [pf["gate"]["theta_on"] for pf in per_fold]
    p_json["theta_off"] = [round(pf["gate"]["theta_on"] - pf["gate"]["yellow_offset"], 6) for pf in per_fold]
    p_json["min_lead_cycles"] = min_lead
    return p_json, per_fold


def operating_points(cases: Sequence[CaseTrace], scenes: Sequence[SceneTrace], scene_fold: dict[str, int],
                     model: str, thetas: Sequence[float], paper: dict[str, GateConfig],
                     designs: dict[str, Design] | None = None, curve_draws: int = 200,
                     leads: Sequence[int] = ()) -> dict[str, Any]:
    """The operating curve, the paper's points and each design calibrated out of fold.

    Every design × candidate is swept over ``thetas`` on every traced scene (the curve; each scene is scored by
    its held-out fold's model when the run is out of fold). Calibrated points: for each fold, `fit_design` on the
    other folds' scenes, then that gate on the fold's own scenes; the held-out aggregates of all folds pooled.
    ``scene_fold`` maps scenes to folds (empty: one pseudo-fold per scene is not made — every scene is then
    fitted and scored in sample, and the points say so). ``leads``: further detection leads (cycles before the
    exit, `sweep`) at which each design is also calibrated out of fold (round 4: 2); those held-out points carry
    ``min_lead_cycles``, the others 1.
    """
    designs = DESIGNS if designs is None else designs
    all_scenes = frozenset({c.scene_id for c in cases} | {s.scene_id for s in scenes})
    folds = sorted(set(scene_fold.get(s, 0) for s in all_scenes)) if scene_fold else []
    out: list[dict[str, Any]] = []
    fitted: dict[str, Any] = {}
    for name, g in paper.items():
        pts = sweep(g, cases, scenes, [g.theta_on])
        out.append(_point_json(pts[0], g, name, model, "paper", False))
    for dname, d in designs.items():
        by_lead = [(g, sweep_leads(g, cases, scenes, thetas, (1, *leads))) for g in d.candidates()]
        curves = [(g, pl[1]) for g, pl in by_lead]
        for g, pts in curves:
            for p in pts:
                out.append(_point_json(p, at_theta(g, p.theta_on), dname, model, "curve", False, curve_draws))
        per_fold: list[dict[str, Any]] = []
        if folds:
            p_json, per_fold = heldout_point(curves, cases, scenes, scene_fold, d, model)
            out.append(p_json)
            for ld in leads:
                if ld != 1:
                    out.append(heldout_point([(g, pl[ld]) for g, pl in by_lead], cases, scenes, scene_fold, d, model,
                                             ld)[0])
        fitted[dname] = {"description": d.description, "folds": per_fold,
                         "all_scenes": _gate_json(fit_design(curves, all_scenes, dname).gate)}
    return {"points": out, "designs": fitted}


def _gate_json(g: GateConfig) -> dict[str, Any]:
    return {"score": g.score, "veto_lift": g.veto_lift, "lam": g.lam, "fused_weight": g.fused_weight,
            "min_confidence": g.min_confidence, "excursion_rate": g.excursion_rate,
            "red_hold_cycles": g.red_hold_cycles, "theta_on": round(g.theta_on, 6),
            "yellow_offset": round(g.yellow_offset, 6)}


#: The gate fields a design fit sets (what `gate calibrate` copies into the derived config).
GATE_FIT_FIELDS = ("score", "veto_lift", "lam", "fused_weight", "min_confidence", "excursion_rate",
                   "red_hold_cycles", "theta_on", "yellow_offset")

#: The design rule's tie order (round-3 preregistration): fewer fitted parameters first.
DESIGN_PARSIMONY = ("v2b", "veto_post", "geo_d", "excursion", "fused_lift")


def fit_traces(blob: dict[str, Any], design: str, scenes: str = "train",
               max_fp_per_min: float = MAX_FP_PER_MIN, min_lead: int = 1) -> tuple[Fitted, frozenset[str]]:
    """`fit_design` of ``design`` on a report's traces (`run.read_traces`), on its ``scenes`` ("train": the
    corpus's train split; "all": every traced scene), detection counted ``min_lead`` cycles before the exit
    (`sweep`); returns the fit and the scenes it saw."""
    from .config import SweepConfig

    if design not in DESIGNS:
        raise ValueError(f"unknown design {design!r}; known: {sorted(DESIGNS)}")
    cases = [CaseTrace.from_json(c) for c in blob["cases"]]
    traced = [SceneTrace.from_json(s) for s in blob["scenes"]]
    split = blob["scene_split"]
    fit_on = frozenset(s for s in {c.scene_id for c in cases} | {s.scene_id for s in traced}
                       if scenes == "all" or split.get(s) == "train")
    if not fit_on:
        raise ValueError(f"no traced {scenes} scenes to calibrate on")
    d = DESIGNS[design]
    curves = [(g, sweep(g, cases, traced, SweepConfig().grid(), min_lead=min_lead)) for g in d.candidates()]
    return fit_design(curves, fit_on, design, max_fp_per_min), fit_on


@dataclass(frozen=True, slots=True)
class DesignChoice:
    """The round-3 design rule's outcome: the winner and every design's fits per model."""

    winner: str
    qualified: tuple[str, ...]
    fits: dict[str, dict[str, Fitted]]  # design -> model -> fit on the train-split scenes

    def table(self) -> list[dict[str, Any]]:
        rows = []
        for d, per in self.fits.items():
            rows.append({"design": d, "qualifies": d in self.qualified, "winner": d == self.winner,
                         "mean_gate_before_exit": round(float(np.mean([f.train.gate_before_exit
                                                                       for f in per.values()])), 4),
                         "mean_false_triggers_per_min": round(float(np.mean([f.train.false_triggers_per_min
                                                                             for f in per.values()])), 4),
                         **{f"{m}": {"false_triggers_per_min": round(f.train.false_triggers_per_min, 4),
                                     "gate_before_exit": round(f.train.gate_before_exit, 4),
                                     "clean_positive": f.train.clean_positive,
                                     "nominal_minutes": f.train.nominal_minutes, "within_bound": f.within_bound,
                                     "gate": _gate_json(f.gate)} for m, f in per.items()}})
        return rows


def choose_design(fits: dict[str, dict[str, Fitted]], tie: float = 0.01) -> DesignChoice:
    """The round-3 design rule (`Prereg3Config.design_rule`) over ``fits`` (design -> model -> train-split fit):
    a design qualifies when every model's fit is within the bound; the highest mean gate-before-exit wins, ties
    within ``tie`` to the earlier design of `DESIGN_PARSIMONY`; none qualifying: the lowest mean false-trigger
    rate (ties: parsimony)."""
    if not fits:
        raise ValueError("no design fits to choose from")
    order = {d: i for i, d in enumerate(DESIGN_PARSIMONY)}
    rank = sorted(fits, key=lambda d: (order.get(d, len(order)), d))
    qual = tuple(d for d in rank if all(f.within_bound for f in fits[d].values()))

    def mean(d: str, attr: str) -> float:
        return float(np.mean([getattr(f.train, attr) for f in fits[d].values()]))

    if qual:
        best = max(mean(d, "gate_before_exit") for d in qual)
        winner = next(d for d in qual if mean(d, "gate_before_exit") >= best - tie)
    else:
        low = min(mean(d, "false_triggers_per_min") for d in rank)
        winner = next(d for d in rank if mean(d, "false_triggers_per_min") <= low)
    return DesignChoice(winner, qual, {d: fits[d] for d in rank})
