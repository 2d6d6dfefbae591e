"""Anticipation on tracks (docs/spec.md §9) and the fused-score fit (docs/spec.md §10.3).

A track is one (scene, agent) sequence of corpus windows (every 0.5 s, the paper's 2 Hz protocol);
it is positive when any window is labelled block or merge. Each score variant runs through the gate's
batch path per track (EWMA restarted per track) under the primary gate (v2b) with the variant's score
and eligibility; its θ_on is swept (`metrics.theta_sweep`), and each variant is read at its own best
Youden J and at a common matched false-positive level.

The fused score s = (1 − c) + λ·d + w·geo (`gate.score`, variant ``fused``) gets (λ, w) from a grid
search maximising the best-J on the **train** split, then θ_on from the best J on **val**.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..config import ExperimentConfig
from ..gate import gate_batch
from ..types import LABELS, MODES
from .config import SweepConfig
from .metrics import SweepPoint, TrackScores, best_youden, matched_fp_point, matched_fp_target, theta_sweep


@dataclass(frozen=True, slots=True)
class TrackSet:
    """Windows of a set of tracks with the model's per-window output; arrays are (n,)."""

    track: np.ndarray  # int, contiguous per track, time-ordered
    t: np.ndarray  # s
    conflict: np.ndarray  # bool
    confidence: np.ndarray  # c_t
    label_idx: np.ndarray  # MAP label index
    mode_idx: np.ndarray  # π_pred index
    starts: np.ndarray  # (n_tracks + 1,) offsets of each track's windows


def track_set(windows: Any, model: Any, split: str, conflict_labels: Sequence[str], record_col: str = "record_v1",
              tau_default: float = 1.0) -> TrackSet:
    """Tracks of ``split`` ("train", "val" or "all") with the model's distributions."""
    w = windows if split == "all" else windows[windows["split"] == split]
    w = w.sort_values(["scene_id", "agent_id", "t"], kind="stable")
    recs = w[record_col].tolist()
    z = np.asarray(model.logits(recs), dtype=np.float64).reshape(len(recs), len(LABELS)) if recs else \
        np.zeros((0, len(LABELS)))
    tau = getattr(model, "tau", tau_default) or tau_default
    return _tracks(w, _probs(z, tau), conflict_labels)


def _probs(z: np.ndarray, tau: float) -> np.ndarray:
    a = z / tau
    a -= a.max(axis=1, keepdims=True) if len(a) else 0.0
    p = np.exp(a)
    p /= p.sum(axis=1, keepdims=True) if len(p) else 1.0
    return p


def oof_track_set(windows: Any, fold_paths: Sequence[str], conflict_labels: Sequence[str],
                  record_col: str = "record_v1") -> TrackSet:
    """Every track of the corpus, each window scored by the fold model that held its scene out
    (`folds.FoldIntentModel`, its cross-fitted τ); a scene no fold holds out is refused."""
    from .folds import FoldIntentModel

    w = windows.sort_values(["scene_id", "agent_id", "t"], kind="stable")
    scenes = w["scene_id"].to_numpy(object)
    p = np.full((len(w), len(LABELS)), np.nan)
    for path in fold_paths:
        m = FoldIntentModel(path)
        mask = np.isin(scenes, sorted(m.held_out))
        if mask.any():
            p[mask] = _probs(m.logits(w[record_col].to_numpy(object)[mask].tolist()), m.tau)
    if np.isnan(p).any():
        missing = sorted(set(scenes[np.isnan(p).any(axis=1)].tolist()))[:3]
        raise ValueError(f"scenes no fold holds out (e.g. {missing}): refit the folds on this corpus")
    return _tracks(w, p, conflict_labels)


def _tracks(w: Any, p: np.ndarray, conflict_labels: Sequence[str]) -> TrackSet:
    keys = list(zip(w["scene_id"].tolist(), w["agent_id"].tolist(), strict=True))
    track = np.zeros(len(keys), np.int64)
    starts = [0]
    for n in range(1, len(keys)):
        track[n] = track[n - 1] + (keys[n] != keys[n - 1])
        if keys[n] != keys[n - 1]:
            starts.append(n)
    starts.append(len(keys))
    return TrackSet(track, w["t"].to_numpy(float), w["label"].isin(list(conflict_labels)).to_numpy(bool),
                    p.max(axis=1) if len(p) else np.zeros(0), p.argmax(axis=1) if len(p) else np.zeros(0, np.int64),
                    np.array([MODES.index(m) for m in w["pi_pred"].tolist()], np.int64), np.asarray(starts))


def gate_scores(ts: TrackSet, cfg: ExperimentConfig) -> TrackScores:
    """s̄ and eligibility per window under ``cfg``'s gate, the EWMA restarted per track.

    The raw score and eligibility come from `gate_batch` over all windows at once (both are per
    window); the EWMA is advanced for all tracks together, one in-track position at a time (identical
    to `gate_batch` per track: tested).
    """
    n = len(ts.t)
    if n == 0:
        return TrackScores(ts.track, ts.t, np.zeros(0), np.zeros(0, bool), ts.conflict)
    gb = gate_batch(ts.confidence, ts.label_idx, ts.mode_idx, cfg.gate)
    a = cfg.gate.alpha
    starts, ends = ts.starts[:-1], ts.starts[1:]
    s_bar = np.zeros(n)
    prev = np.zeros(len(starts))
    for i in range(int((ends - starts).max())):
        live = starts + i < ends
        idx = (starts + i)[live]
        cur = a * prev[live] + (1.0 - a) * gb.s[idx]
        s_bar[idx] = cur
        prev[live] = cur
    return TrackScores(ts.track, ts.t, s_bar, gb.eligible, ts.conflict)


def sweep_gate(cfg: ExperimentConfig, sc: SweepConfig) -> ExperimentConfig:
    """The gate used for sweeping: θ_off offset small enough for the lowest θ of the grid."""
    off = min(sc.yellow_offset, sc.theta_min / 2)
    return cfg.with_gate(yellow_offset=off, theta_on=max(cfg.gate.theta_on, 2 * off + 1e-9))


@dataclass(frozen=True, slots=True)
class FusedFit:
    """Fitted fused score: weights on train, threshold on val."""

    lam: float
    weight: float
    theta: float
    train_j: float
    val_j: float
    grid: tuple[tuple[float, float, float], ...] = ()  # (λ, w, best train J) of every grid point

    @property
    def is_full(self) -> bool:
        """The fit chose no geometric weight and λ = 1: the fused score is then the full score itself."""
        return self.weight == 0.0 and self.lam == 1.0

    def gate_changes(self, yellow_offset: float = 0.10) -> dict[str, float]:
        """The gate fields of the fit; θ_off as the sweep sets it (θ_on − ``yellow_offset``, capped at θ_on / 2),
        so a θ the sweep chose at the bottom of its grid (0.05–0.20) stays a valid gate."""
        return {"lam": self.lam, "fused_weight": self.weight, "theta_on": self.theta,
                "yellow_offset": min(yellow_offset, self.theta / 2)}


def fit_fused(train: TrackSet, val: TrackSet, base: ExperimentConfig, sc: SweepConfig, lams: Sequence[float],
              weights: Sequence[float]) -> FusedFit:
    """Grid-search (λ, w) on train by best J, then θ by best J on val."""
    grid = sc.grid()
    best: tuple[float, float, float] | None = None
    surface: list[tuple[float, float, float]] = []
    for lam in lams:
        for w in weights:
            cfg = sweep_gate(base, sc).with_gate(score="fused", lam=lam, fused_weight=w)
            j = best_youden(theta_sweep(gate_scores(train, cfg), grid)).j
            surface.append((float(lam), float(w), round(float(j), 6)))
            if best is None or j > best[0] + 1e-12:
                best = (j, lam, w)
    assert best is not None
    j_tr, lam, w = best
    cfg = sweep_gate(base, sc).with_gate(score="fused", lam=lam, fused_weight=w)
    pt = best_youden(theta_sweep(gate_scores(val, cfg), grid))
    theta = max(pt.theta, cfg.gate.yellow_offset + 1e-6)
    return FusedFit(lam, w, round(theta, 6), round(j_tr, 6), round(pt.j, 6), tuple(surface))


@dataclass(frozen=True, slots=True)
class AnticipationRow:
    """One row of the anticipation table (the JSON contract's fields plus J and counts)."""

    variant: str
    eligibility: str
    theta: float
    detection: float
    fp: float
    anticipated: int
    lead_s: float | None
    matched_fp: bool
    j: float
    positives: int
    negatives: int


def anticipation_table(ts: TrackSet, base: ExperimentConfig, sc: SweepConfig, variants: Sequence[str],
                       eligibilities: Sequence[str], fused: FusedFit | None
                       ) -> tuple[list[AnticipationRow], dict[tuple[str, str], list[SweepPoint]]]:
    """Best-J and matched-FP rows for every variant × eligibility, and the full sweeps (for the ROC)."""
    grid = sc.grid()
    sweeps: dict[tuple[str, str], list[SweepPoint]] = {}
    for v in variants:
        for e in eligibilities:
            ch: dict[str, Any] = {"score": v, "eligibility": e}
            if v == "fused" and fused is not None:
                ch.update(lam=fused.lam, fused_weight=fused.weight)
            cfg = sweep_gate(base, sc).with_gate(**ch)
            sweeps[(v, e)] = theta_sweep(gate_scores(ts, cfg), grid)
    bests = {k: best_youden(p) for k, p in sweeps.items()}
    pair = [bests[k] for k in sc.matched_pair if k in bests]
    target = matched_fp_target(pair or list(bests.values()))
    rows = []
    for (v, e), pts in sweeps.items():
        b = bests[(v, e)]
        if v == "fused" and fused is not None:  # its threshold comes from val, not from this sweep
            b = min(pts, key=lambda p: abs(p.theta - fused.theta))
        m = matched_fp_point(pts, target)
        for p, matched in ((b, False), (m, True)):
            rows.append(AnticipationRow(v, e, p.theta, round(p.detection, 6), round(p.fp, 6), p.anticipated,
                                        None if p.lead_s is None else round(p.lead_s, 3), matched, round(p.j, 6),
                                        p.positives, p.negatives))
    return rows, sweeps


def to_dict(row: AnticipationRow) -> dict[str, Any]:
    return dataclasses.asdict(row)


def matched_fp(ts: TrackSet, base: ExperimentConfig, sc: SweepConfig, model: str, draws: int = 1000,
               seed: int = 0) -> dict[str, Any]:
    """The paper's Table IV question at a matched false-positive rate: Full (deployed) against Geometry Only (pure)
    detection, each interpolated along its θ sweep at the same FP — the lower of the two best-J FPs — with a 95 %
    track-bootstrap interval of their difference (Full − Geometry Only)."""
    from .metrics import curve_at, interp_detection, track_flags

    grid = sc.grid()
    full = sweep_gate(base, sc).with_gate(score="full", eligibility="deployed")
    geo = sweep_gate(base, sc).with_gate(score="geometry_only", eligibility="pure")
    ff, pos = track_flags(gate_scores(ts, full), grid)
    fg, _ = track_flags(gate_scores(ts, geo), grid)
    ones = np.ones(len(pos))
    fp_f, det_f = curve_at(ff, pos, ones)
    fp_g, det_g = curve_at(fg, pos, ones)
    j_f, j_g = det_f - fp_f, det_g - fp_g
    target = float(min(fp_f[int(np.argmax(j_f))], fp_g[int(np.argmax(j_g))])) if len(pos) else 0.0
    d_f, d_g = interp_detection(fp_f, det_f, target), interp_detection(fp_g, det_g, target)
    rng = np.random.default_rng(seed)
    diffs = []
    for _ in range(draws if len(pos) else 0):
        w = rng.multinomial(len(pos), np.full(len(pos), 1.0 / len(pos))).astype(float)
        a, b = curve_at(ff, pos, w), curve_at(fg, pos, w)
        diffs.append(interp_detection(*a, target) - interp_detection(*b, target))
    ci = [round(float(np.quantile(diffs, q)), 4) for q in (0.025, 0.975)] if diffs else [None, None]
    return {"model": model, "fp": round(target, 6), "detection_full": round(d_f, 4),
            "detection_geometry": round(d_g, 4),
            "difference": round(d_f - d_g, 4), "difference_ci": ci, "positive_tracks": int(pos.sum()),
            "negative_tracks": int((~pos).sum()), "interval": "track bootstrap, 95 %"}
