"""Open-loop scoring of recorded scenes: false triggers on nominal segments and the merge control (A4).

Every 100 ms cycle of a scene is scored from the recorded descriptors (the ego is not simulated: this
is the paper's nominal-set protocol on logs). Per cycle the described vehicles (nearest
``max_agents`` within range) are serialized, the intent model gives their distributions, the focal
agent is the one with the highest raw score under the gate being evaluated (as in the replay layer),
and the gate runs over the cycles with its batch path (`gate.gate_batch`).

A cycle is *nominal* when no block / merge / yield window of any agent covers it (a window at t covers
[t, t + horizon]); nominal runs of at least ``min_segment_s`` are scored, the EWMA restarting at each.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..config import ExperimentConfig
from ..data.config import CorpusConfig
from ..data.features import SceneFeatures, describe
from ..data.scene import Scene
from ..forecast import ego_forecast
from ..gate import gate_batch
from ..serialize import serialize
from ..types import LABELS, MODES, EgoState
from .config import NominalConfig
from .metrics import rising_edge_indices


@dataclass(frozen=True, slots=True)
class GateSpec:
    """One gate evaluated open-loop: a label for the tables and its experiment configuration."""

    config: str  # e.g. "v2b"
    variant: str
    eligibility: str
    cfg: ExperimentConfig


@dataclass(frozen=True, slots=True)
class Trigger:
    """Anatomy of one Red rising edge on a nominal segment."""

    scene_id: str
    t: float  # s since scene start
    agent_id: str | None  # focal agent (None: no agent, geometry fallback)
    label: str | None  # MAP label of the focal agent
    confidence: float  # c_t
    pi_pred: str
    s_bar: float
    uncertain_before: int  # cycles with MAP `uncertain` among the lookback cycles before the trigger
    routed_uncertain: bool  # the trigger cycle or most of its lookback carried `uncertain`


@dataclass(frozen=True, slots=True)
class GateCounts:
    """One gate on one scene's nominal segments (and on its merge windows, A4)."""

    config: str
    variant: str
    eligibility: str
    cycles: int  # nominal cycles scored
    triggers: int
    yellow: int  # nominal cycles Yellow
    red: int  # nominal cycles Red
    merge_cycles: int  # cycles inside merge windows (whole-scene run)
    merge_yellow: bool  # Yellow or Red rose inside a merge window
    merge_red: bool  # Red rose inside a merge window
    anatomy: tuple[Trigger, ...]


@dataclass(frozen=True, slots=True)
class SceneNominal:
    scene_id: str
    source: str
    dt: float  # s
    counts: tuple[GateCounts, ...]
    trace: dict[str, Any] | None = None  # `operating.SceneTrace.to_json` of the nominal segments, or None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(d: dict[str, Any]) -> SceneNominal:
        counts = tuple(GateCounts(**{**c, "anatomy": tuple(Trigger(**a) for a in c["anatomy"])})
                       for c in d["counts"])
        return SceneNominal(d["scene_id"], d["source"], float(d["dt"]), counts, d.get("trace"))

    def scene_trace(self) -> Any:
        """The `operating.SceneTrace` of this scene (ValueError when the result carries none)."""
        from .operating import SceneTrace

        if self.trace is None:
            raise ValueError(f"scene {self.scene_id} carries no trace")
        return SceneTrace.from_json(self.trace)


def covered(t: np.ndarray, starts: Sequence[float], span: float) -> np.ndarray:
    """(T,) bool: cycle times inside any [start, start + span] interval.

    >>> covered(np.array([0.0, 0.5, 1.0, 3.0]), [0.4], 1.0).tolist()
    [False, True, True, False]
    """
    m = np.zeros(len(t), bool)
    for s in starts:
        m |= (t >= s - 1e-9) & (t <= s + span + 1e-9)
    return m


def runs(mask: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """[start, end) index runs of True of at least ``min_len``.

    >>> runs(np.array([1, 1, 0, 1, 1, 1], bool), 3)
    [(3, 6)]
    """
    out, k, n = [], 0, len(mask)
    while k < n:
        if not mask[k]:
            k += 1
            continue
        s = k
        while k < n and mask[k]:
            k += 1
        if k - s >= min_len:
            out.append((s, k))
    return out


def _softmax(z: np.ndarray, tau: float) -> np.ndarray:
    a = z / tau
    a = a - a.max(axis=1, keepdims=True)
    e = np.exp(a)
    return e / e.sum(axis=1, keepdims=True)


def score_scene(scene: Scene, f: SceneFeatures, cfg: CorpusConfig, model: Any, windows: Sequence[tuple[float, str]],
                specs: Sequence[GateSpec], ncfg: NominalConfig, max_agents: int,
                trace_config: str | None = None) -> SceneNominal:
    """Every gate of ``specs`` over the nominal segments and the merge windows of one scene.

    Args:
        windows: (t, label) of every labelled window of this scene (any agent).
        trace_config: keep the gate-independent per-cycle inputs (`operating.SceneTrace`) as the spec of this
            configuration name scores them (its serializer), for the operating-point sweep.
    """
    dt = cfg.scene.dt
    T = len(scene.t)
    max_r = cfg.descriptors.max_range
    # per cycle: the scored agents (nearest max_agents in range, sorted by id)
    cyc_agents: list[list[int]] = []
    for k in range(T):
        near = [j for j in range(len(f.agent_ids)) if f.present[j, k] and f.rng[j, k] <= max_r] \
            if f.ego_valid[k] else []
        near.sort(key=lambda j: (float(f.rng[j, k]), f.agent_ids[j]))
        cyc_agents.append(sorted(near[:max_agents], key=lambda j: f.agent_ids[j]))
    flat_k = np.array([k for k in range(T) for _ in cyc_agents[k]], dtype=np.int64)
    flat_j = [j for k in range(T) for j in cyc_agents[k]]
    described = [describe(f, j, k, cfg) for k, j in zip(flat_k.tolist(), flat_j, strict=True)]
    mode_idx = np.array([MODES.index(pi) for _, _, pi in described], dtype=np.int64)
    ego_modes = np.array([MODES.index(ego_forecast(EgoState(float(f.ego_speed[k]), float(f.ego_lane_offset[k]),
                                                            float(f.ego_lat_rate[k])), cfg.descriptors.forecast))
                          for k in range(T)], dtype=np.int64)
    t = np.asarray(scene.t, float)
    excl = [tw for tw, lab in windows if lab in ncfg.excluded_labels]
    horizon = cfg.label.horizon_s
    nominal = ~covered(t, excl, horizon) & f.ego_valid
    segs = runs(nominal, max(1, int(round(ncfg.min_segment_s / dt))))
    merge_mask = covered(t, [tw for tw, lab in windows if lab == "merge"], ncfg.merge_window_s)
    by_ser: dict[Any, tuple[np.ndarray, np.ndarray]] = {}
    counts = []
    trace: dict[str, Any] | None = None
    for spec in specs:
        ser = spec.cfg.serializer
        if ser not in by_ser:
            recs = [serialize(a, e, pi, ser) for a, e, pi in described]
            z = np.asarray(model.logits(recs), dtype=np.float64).reshape(len(recs), len(LABELS))
            tau = getattr(model, "tau", spec.cfg.tau) or spec.cfg.tau
            by_ser[ser] = (_softmax(z, tau) if len(recs) else np.zeros((0, len(LABELS))), z)
        probs, _ = by_ser[ser]
        li = probs.argmax(axis=1) if len(probs) else np.zeros(0, np.int64)
        conf = probs.max(axis=1) if len(probs) else np.zeros(0)
        if trace is None and trace_config is not None and spec.config == trace_config:
            from .operating import SceneTrace, Trace

            tr = Trace.from_rows(flat_k, conf, li, mode_idx, [a.phase == "post" for a, _, _ in described],
                                 np.where(f.ego_valid, ego_modes, MODES.index("ambiguous")),
                                 np.where(f.ego_valid, np.nan_to_num(np.asarray(f.ego_lat_rate, float)), 0.0))
            trace = SceneTrace(scene.scene_id, scene.source, dt, tuple(segs), tr).to_json()
        g = spec.cfg.gate
        s_flat = gate_batch(conf, li, mode_idx, g).s if len(conf) else np.zeros(0)
        # focal agent per cycle: highest raw score, first in id order on ties (the replay layer's rule)
        c_conf, c_lab, c_mode = np.zeros(T), np.full(T, -1, np.int64), ego_modes.copy()
        c_agent: list[str | None] = [None] * T
        best = np.full(T, -np.inf)
        arg = np.full(T, -1, np.int64)
        for n in range(len(s_flat)):
            k = int(flat_k[n])
            if s_flat[n] > best[k] + 1e-12:
                best[k], arg[k] = s_flat[n], n
        has = arg >= 0
        c_conf[has], c_lab[has], c_mode[has] = conf[arg[has]], li[arg[has]], mode_idx[arg[has]]
        for kk in np.flatnonzero(has).tolist():
            c_agent[kk] = f.agent_ids[flat_j[int(arg[kk])]]
        n_cyc = trig = yel = red = 0
        anatomy: list[Trigger] = []
        for a, b in segs:
            gb = gate_batch(c_conf[a:b], c_lab[a:b], c_mode[a:b], g)
            n_cyc += b - a
            yel += int((gb.risk == 1).sum())
            red += int((gb.risk == 2).sum())
            edges = rising_edge_indices(gb.risk == 2)
            trig += len(edges)
            for e in edges.tolist():
                k = a + e
                lo = max(a, k - ncfg.anatomy_lookback)
                unc = int((c_lab[lo:k] == LABELS.index("uncertain")).sum())
                lab = LABELS[c_lab[k]] if c_lab[k] >= 0 else None
                anatomy.append(Trigger(scene.scene_id, round(float(t[k]), 3), c_agent[k], lab,
                                       round(float(c_conf[k]), 4), MODES[c_mode[k]], round(float(gb.s_bar[e]), 4),
                                       unc, lab == "uncertain" or unc * 2 > max(1, k - lo)))
        m_cyc, m_y, m_r = int(merge_mask.sum()), False, False
        if m_cyc:
            valid = f.ego_valid
            gb = gate_batch(c_conf[valid], c_lab[valid], c_mode[valid], g)
            risk = np.zeros(T, np.int8)
            risk[valid] = gb.risk
            m_y = bool((risk[merge_mask] >= 1).any())
            m_r = bool((risk[merge_mask] == 2).any())
        counts.append(GateCounts(spec.config, spec.variant, spec.eligibility, n_cyc, trig, yel, red, m_cyc, m_y, m_r,
                                 tuple(anatomy)))
    return SceneNominal(scene.scene_id, scene.source, dt, tuple(counts), trace)
