"""Metric functions of the evidence engine (docs/spec.md §8–§9), pure and hand-checkable.

>>> rising_edges(["green", "red", "red", "yellow", "red"])
2
>>> youden(0.8, 0.3)
0.5
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def rising_edges(risk: Sequence[str]) -> int:
    """Number of Red rising edges in a per-cycle risk sequence (a trigger = a rise into Red)."""
    return sum(1 for i, r in enumerate(risk) if r == "red" and (i == 0 or risk[i - 1] != "red"))


def rising_edge_indices(red: np.ndarray) -> np.ndarray:
    """(m,) indices where a (n,) bool Red mask rises (index 0 counts when Red)."""
    red = np.asarray(red, bool)
    if red.size == 0:
        return np.zeros(0, dtype=np.int64)
    prev = np.r_[False, red[:-1]]
    return np.flatnonzero(red & ~prev)


def red_clear_ms(risk: Sequence[str], k0: int, disturb_end_s: float, dt: float) -> tuple[float | None, bool]:
    """Time (ms) from the disturbance end until Red clears, and whether it never clears.

    Returns ``(None, False)`` when no Red is raised at or after ``k0``; ``(None, True)`` when Red is
    still raised at the end of the window; 0 when Red had already cleared when the disturbance ended.

    >>> red_clear_ms(["green", "red", "red", "red", "green"], 1, 0.2, 0.1)
    (200.0, False)
    """
    if "red" not in risk[k0:]:
        return None, False
    ke = int(math.ceil(disturb_end_s / dt - 1e-9))
    for k in range(max(ke, k0), len(risk)):
        if risk[k] != "red":
            return round((k - ke) * dt * 1e3, 3), False
    return None, True


def youden(detection: float, fp: float) -> float:
    """Youden's J = detection rate − false-positive rate."""
    return round(detection - fp, 12)


def median_or_none(values: Sequence[float]) -> float | None:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(statistics.median(vals)) if vals else None


def rate(num: int, den: int) -> float:
    """num / den, 0.0 when den is 0 (the denominator is always reported beside it)."""
    return float(num) / den if den else 0.0


@dataclass(frozen=True, slots=True)
class TrackScores:
    """Per-window gate quantities of a set of tracks, concatenated; arrays are (n,) over windows."""

    track: np.ndarray  # int, track index (windows of one track are contiguous and in time order)
    t: np.ndarray  # float, s, window time
    s_bar: np.ndarray  # float, EWMA of the score (restarted per track)
    eligible: np.ndarray  # bool
    conflict: np.ndarray  # bool, window labelled block/merge


@dataclass(frozen=True, slots=True)
class SweepPoint:
    """Track-level detection at one θ."""

    theta: float
    detection: float  # fraction of positive tracks flagged anywhere
    fp: float  # fraction of negative tracks flagged anywhere
    anticipated: int  # positive tracks flagged strictly before their first conflict window
    lead_s: float | None  # median lead of the anticipated tracks, s
    positives: int
    negatives: int

    @property
    def j(self) -> float:
        return youden(self.detection, self.fp)


def theta_sweep(ts: TrackScores, thetas: Sequence[float]) -> list[SweepPoint]:
    """Detection / FP / anticipation at every θ (flag = first eligible window with s̄ ≥ θ).

    The first rise of the flag does not depend on hysteresis (which only delays clearing), so the
    sweep is exact for v1, v2a and v2b gates alike.
    """
    track = np.asarray(ts.track)
    if track.size == 0:
        return [SweepPoint(float(th), 0.0, 0.0, 0, None, 0, 0) for th in thetas]
    n_tr = int(track.max()) + 1
    big = np.inf
    first_conf = np.full(n_tr, big)
    np.minimum.at(first_conf, track[ts.conflict], ts.t[ts.conflict])
    positive = np.isfinite(first_conf)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    out = []
    for th in thetas:
        hit = ts.eligible & (ts.s_bar >= th)
        first = np.full(n_tr, big)
        np.minimum.at(first, track[hit], ts.t[hit])
        flagged = np.isfinite(first)
        det = rate(int((flagged & positive).sum()), n_pos)
        fp = rate(int((flagged & ~positive).sum()), n_neg)
        ant = flagged & positive & (first < first_conf - 1e-9)
        leads = first_conf[ant] - first[ant]
        out.append(SweepPoint(float(th), det, fp, int(ant.sum()), median_or_none(leads.tolist()), n_pos, n_neg))
    return out


def best_youden(points: Sequence[SweepPoint]) -> SweepPoint:
    """The sweep point with the highest J (ties: the higher θ, the more conservative flag)."""
    return max(points, key=lambda p: (round(p.j, 12), p.theta))


def matched_fp_point(points: Sequence[SweepPoint], target_fp: float) -> SweepPoint:
    """Highest detection with FP ≤ target (ties: the higher θ); the highest θ if none qualifies."""
    ok = [p for p in points if p.fp <= target_fp + 1e-12]
    if not ok:
        return max(points, key=lambda p: p.theta)
    return max(ok, key=lambda p: (p.detection, p.theta))


def matched_fp_target(best_points: Sequence[SweepPoint]) -> float:
    """The common FP level of the matched rows: the lowest FP among the variants' best-J points."""
    return min(p.fp for p in best_points) if best_points else 0.0


def interp_detection(fp: Sequence[float] | np.ndarray, detection: Sequence[float] | np.ndarray, target: float) -> float:
    """Detection at false-positive rate ``target`` along a swept curve, linearly interpolated.

    The curve is anchored at (0, 0) (a flag that never rises) and (1, 1) (one that always does); at each FP
    the best detection reached at or below it counts (a rule may always be made more conservative).

    >>> interp_detection([0.1, 0.3], [0.5, 0.9], 0.2)
    0.7
    >>> interp_detection([0.1, 0.3], [0.5, 0.9], 0.05)
    0.25
    """
    f = np.r_[0.0, np.asarray(fp, float), 1.0]
    d = np.r_[0.0, np.asarray(detection, float), 1.0]
    order = np.lexsort((d, f))
    f, d = f[order], np.maximum.accumulate(d[order])
    uf, last = np.unique(f[::-1], return_index=True)  # the last (highest) detection at each FP
    ud = d[::-1][last]
    return round(float(np.interp(target, uf, ud)), 12)


def track_flags(ts: TrackScores, thetas: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """``(flagged (len(thetas), n_tracks) bool, positive (n_tracks,) bool)``: `theta_sweep`'s flag per track."""
    track = np.asarray(ts.track)
    if track.size == 0:
        return np.zeros((len(thetas), 0), bool), np.zeros(0, bool)
    n_tr = int(track.max()) + 1
    positive = np.zeros(n_tr, bool)
    positive[track[ts.conflict]] = True
    out = np.zeros((len(thetas), n_tr), bool)
    for i, th in enumerate(thetas):
        out[i, track[ts.eligible & (ts.s_bar >= th)]] = True
    return out, positive


def curve_at(flags: np.ndarray, positive: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(fp, detection) per θ of ``flags`` with per-track ``weights`` (a bootstrap draw; ones: the sample)."""
    wp, wn = weights * positive, weights * ~positive
    det = flags.astype(float) @ wp / max(float(wp.sum()), 1e-12)
    fp = flags.astype(float) @ wn / max(float(wn.sum()), 1e-12)
    return fp, det
