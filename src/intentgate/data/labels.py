"""The deterministic labelling rule (docs/spec.md §3), windowing, majority cap and the by-scene split.

For an agent at time t, over its future kinematics on [t, t + 2.0 s]. Lateral positions are measured
against the ego lane at t (`lanepath.LanePath`: map lanes / lanelets chained along the ego's route, or
the ego's recorded path without a map or off the map's lanes), never in the ego frame; longitudinal
positions and the gap are relative to the ego at each step; speeds come from the agent's positions
(`scene.position_speed`: an annotated velocity is no better than the positions it should agree with, and
a 0.5 m/s annotation artefact would flip labels at the 1.0 / 1.5 m/s thresholds). An agent is *in the ego
lane* at a step where its lateral offset from the lane centre is at most half the lane width there.

- ``merge``: it is outside the ego lane at t and enters it (stays ``merge_dwell_s``), closing laterally at
  ``merge_lateral_rate`` or faster on average from t to the entry step; its heading is within
  ``merge_max_heading_deg`` of the ego's at t and at the entry step, and its speed at the entry step is at
  least ``merge_min_speed``;
- ``pass``: its longitudinal position changes sign while it stays out of the ego lane;
- ``yield``: its speed drops by ``yield_decel`` or more while the gap does not shrink (by more than
  ``gap_tolerance``);
- ``block``: it stays in the ego lane ahead of the ego at constant speed (|v − v(t)| < ``block_dv``
  throughout) with the gap not growing (by more than ``gap_tolerance``);
- ``uncertain`` otherwise. Precedence: merge, pass, yield, block. Where a caller marks the ego lane
  unknown (``lane_known=False``) merge, pass and block cannot hold; the corpus always has one.

>>> fk = FutureKinematics.build(x=[10, 5, -1], lat=[3.5, 3.5, 3.5], rng=[10.6, 6.1, 3.6],
...                             speed=[20, 20, 20], dt=1.0)
>>> label_future(fk, LabelConfig())
'pass'
"""

from __future__ import annotations

import hashlib
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from intentgate.types import LABELS

from .config import LabelConfig


@dataclass(frozen=True, slots=True)
class FutureKinematics:
    """One agent's kinematics over a labelling horizon; every array is (n,) with n = horizon/dt + 1."""

    x: np.ndarray  # m, longitudinal position in the ego frame of each step, + ahead
    lat: np.ndarray  # m, lateral offset from the ego-lane centre (lane at t, world-anchored), + left
    half_width: np.ndarray  # m, half the ego lane's width at the agent's foot point
    heading_off: np.ndarray  # deg, |agent heading − ego heading| at each step, in [0, 180]
    rng: np.ndarray  # m, centre distance to the ego (the gap)
    speed: np.ndarray  # m/s, agent speed (from positions in the corpus)
    valid: np.ndarray  # bool, observed at this step
    dt: float  # s, step
    lane_known: bool = True  # False: the ego lane at t is unknown (no merge / pass / block)

    @staticmethod
    def build(x: Sequence[float], lat: Sequence[float], rng: Sequence[float], speed: Sequence[float],
              dt: float, valid: Sequence[bool] | None = None, half_width: float | Sequence[float] = 1.8,
              heading_off: float | Sequence[float] = 0.0, lane_known: bool = True) -> FutureKinematics:
        """From plain lists (scalars broadcast)."""
        x_ = np.asarray(x, float)
        n = len(x_)
        ok = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
        return FutureKinematics(x_, np.broadcast_to(np.asarray(lat, float), (n,)).copy(),
                                np.broadcast_to(np.asarray(half_width, float), (n,)).copy(),
                                np.broadcast_to(np.asarray(heading_off, float), (n,)).copy(),
                                np.broadcast_to(np.asarray(rng, float), (n,)).copy(),
                                np.broadcast_to(np.asarray(speed, float), (n,)).copy(), ok, float(dt),
                                bool(lane_known))

    def in_lane(self) -> np.ndarray:
        """(n,) bool: observed and in the ego lane (|lat| ≤ half width)."""
        return self.valid & (np.abs(self.lat) <= self.half_width) & self.lane_known


def _merge_entry(fk: FutureKinematics, cfg: LabelConfig) -> int | None:
    """First step j ≥ 1 from which the agent stays ``merge_dwell_s`` in the ego lane (None: never)."""
    dwell = max(1, int(round(cfg.merge_dwell_s / fk.dt)))
    inside = fk.in_lane()
    for j in range(1, len(inside) - dwell + 1):
        if inside[j:j + dwell].all():
            return j
    return None


def _is_merge(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    if not fk.lane_known or fk.in_lane()[0]:
        return False
    j = _merge_entry(fk, cfg)
    if j is None:
        return False
    rate = (abs(fk.lat[0]) - abs(fk.lat[j])) / (j * fk.dt)
    heading = max(float(fk.heading_off[0]), float(fk.heading_off[j]))
    return bool(rate >= cfg.merge_lateral_rate and heading <= cfg.merge_max_heading_deg
                and fk.speed[j] >= cfg.merge_min_speed)


def _is_pass(fk: FutureKinematics) -> bool:
    ok = fk.valid
    if not fk.lane_known or fk.in_lane().any() or fk.x[0] == 0.0:
        return False
    s0 = np.sign(fk.x[0])
    return bool((np.sign(fk.x[ok]) == -s0).any())


def _is_yield(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    return bool(fk.speed[0] - fk.speed[-1] >= cfg.yield_decel and fk.rng[-1] >= fk.rng[0] - cfg.gap_tolerance)


def _is_block(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    ok = fk.valid
    if not (fk.lane_known and (fk.in_lane()[ok]).all() and (fk.x[ok] > 0).all()):
        return False
    if np.abs(fk.speed[ok] - fk.speed[0]).max() >= cfg.block_dv:
        return False
    return bool(fk.rng[-1] <= fk.rng[0] + cfg.gap_tolerance)


def label_future(fk: FutureKinematics, cfg: LabelConfig) -> str:
    """The docs/spec.md §3 label of one window; steps 0 and -1 must be valid (the caller checks coverage)."""
    if not (fk.valid[0] and fk.valid[-1]):
        raise ValueError("the first and last step of a labelling window must be observed")
    if _is_merge(fk, cfg):
        return "merge"
    if _is_pass(fk):
        return "pass"
    if _is_yield(fk, cfg):
        return "yield"
    if _is_block(fk, cfg):
        return "block"
    return "uncertain"


def label_window_explain(fk: FutureKinematics, cfg: LabelConfig) -> dict[str, Any]:
    """The label of one window and the quantities that decided it (for galleries and audits).

    Keys: ``label``; ``lane_known``; ``lat0`` / ``lat_end`` (m, lane-relative lateral offset at t and t + H);
    ``half_width0`` (m); ``in_lane0`` / ``in_lane_steps`` (observed steps in the ego lane);
    ``entry_step`` (merge entry step or None), ``lateral_rate`` (m/s, mean lateral closing rate to the entry),
    ``heading_off_entry`` (deg, the larger heading offset to the ego at t and at entry) and
    ``speed_entry`` (m/s); ``x0`` / ``x_end`` (m, longitudinal);
    ``speed0`` / ``speed_end`` / ``dv`` (m/s, end − start) / ``dv_max`` (m/s, max |v − v0|);
    ``gap0`` / ``gap_end`` / ``dgap`` (m); and the booleans ``merge``, ``pass``, ``yield``, ``block``.

    >>> fk = FutureKinematics.build(x=[12, 11.9, 11.8], lat=[0, 0, 0], rng=[12, 11.9, 11.8],
    ...                             speed=[8, 8, 8], dt=1.0)
    >>> e = label_window_explain(fk, LabelConfig())
    >>> e["label"], e["block"], e["dgap"]
    ('block', True, -0.2)
    """
    inside = fk.in_lane()
    j = _merge_entry(fk, cfg)
    ok = fk.valid
    out: dict[str, Any] = {
        "label": label_future(fk, cfg), "lane_known": fk.lane_known,
        "lat0": round(float(fk.lat[0]), 3), "lat_end": round(float(fk.lat[-1]), 3),
        "half_width0": round(float(fk.half_width[0]), 3), "in_lane0": bool(inside[0]),
        "in_lane_steps": int(inside.sum()), "entry_step": j, "lateral_rate": None,
        "heading_off_entry": None, "speed_entry": None,
        "x0": round(float(fk.x[0]), 3), "x_end": round(float(fk.x[-1]), 3),
        "speed0": round(float(fk.speed[0]), 3), "speed_end": round(float(fk.speed[-1]), 3),
        "dv": round(float(fk.speed[-1] - fk.speed[0]), 3),
        "dv_max": round(float(np.abs(fk.speed[ok] - fk.speed[0]).max()), 3),
        "gap0": round(float(fk.rng[0]), 3), "gap_end": round(float(fk.rng[-1]), 3),
        "dgap": round(float(fk.rng[-1] - fk.rng[0]), 3),
        "merge": _is_merge(fk, cfg), "pass": _is_pass(fk), "yield": _is_yield(fk, cfg),
        "block": _is_block(fk, cfg),
    }
    if j is not None:
        out["lateral_rate"] = round(float((abs(fk.lat[0]) - abs(fk.lat[j])) / (j * fk.dt)), 3)
        out["heading_off_entry"] = round(max(float(fk.heading_off[0]), float(fk.heading_off[j])), 2)
        out["speed_entry"] = round(float(fk.speed[j]), 3)
    return out


def _key(seed: int, *parts: str) -> str:
    return hashlib.sha256("\x1f".join((str(seed), *parts)).encode()).hexdigest()


def scene_fingerprint(xy_ego: np.ndarray, xy_agents: np.ndarray, cfg: LabelConfig) -> tuple[np.ndarray,
                                                                                             np.ndarray]:
    """Content fingerprint of a scene: sorted unique int64 hashes of its rounded ego and (ego + agent)
    world positions (m; times and track ids ignored, so a renamed or re-timed copy matches).

    Args:
        xy_ego: (n, 2) m, valid ego positions; xy_agents: (m, 2) m, valid positions of every other track.
    Returns:
        (ego hashes, all hashes).
    """
    def h(xy: np.ndarray, tag: int) -> np.ndarray:
        q = np.round(np.asarray(xy, float).reshape(-1, 2) / cfg.dedup_round).astype(np.int64)
        return np.unique((q[:, 0] * 1_000_003 + q[:, 1]) * 4 + tag)

    ego = h(xy_ego, 1)
    return ego, np.union1d(ego, h(xy_agents, 0))


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    union = len(np.union1d(a, b))
    return len(np.intersect1d(a, b, assume_unique=True)) / union if union else 1.0


def find_duplicates(fingerprints: dict[str, tuple[str, np.ndarray, np.ndarray]],
                    cfg: LabelConfig) -> list[dict[str, Any]]:
    """Scenes carrying the same recorded traffic under different names.

    Args:
        fingerprints: scene_id → (source, ego hashes, all hashes) from `scene_fingerprint`.
    Returns:
        One entry per dropped scene, sorted: ``{"scene_id", "duplicate_of", "source", "overlap"}``; of each
        group of duplicates the scene with the smallest id is kept (``duplicate_of``).

    >>> e, a = np.array([1, 2]), np.array([1, 2, 3, 4])
    >>> [d["scene_id"] for d in find_duplicates({"s/b": ("s", e, a), "s/a": ("s", e, a)}, LabelConfig())]
    ['s/b']
    """
    ids = sorted(fingerprints)
    kept: list[str] = []
    out: list[dict[str, Any]] = []
    for sid in ids:
        src, ego, allh = fingerprints[sid]
        for kid in kept:
            ksrc, kego, kall = fingerprints[kid]
            if ksrc != src:
                continue
            ov = _overlap(allh, kall)
            if ov >= cfg.dedup_min_overlap and _overlap(ego, kego) >= cfg.dedup_min_overlap:
                out.append({"scene_id": sid, "duplicate_of": kid, "source": src, "overlap": round(ov, 4)})
                break
        else:
            kept.append(sid)
    return out


def split_scenes(scenes_by_source: Mapping[str, Sequence[str]], cfg: LabelConfig) -> dict[str, str]:
    """scene_id → "train" | "val": per source, the sorted scenes are shuffled with ``cfg.seed`` and
    ``round(val_fraction · n)`` (at least 1 where a source has 2+ scenes) go to validation.

    >>> s = split_scenes({"a": [f"a/{i}" for i in range(10)]}, LabelConfig())
    >>> sorted(s.values()).count("val")
    2
    """
    out: dict[str, str] = {}
    for source in sorted(scenes_by_source):
        ids = sorted(set(scenes_by_source[source]))
        random.Random(f"{cfg.seed}/{source}").shuffle(ids)
        n_val = int(round(cfg.val_fraction * len(ids)))
        if len(ids) >= 2:
            n_val = max(1, n_val)
        for j, sid in enumerate(ids):
            out[sid] = "val" if j < n_val else "train"
    return out


def cap_majority(labels: Sequence[str], keys: Sequence[str], cfg: LabelConfig) -> np.ndarray:
    """(n,) bool keep-mask capping the majority class at ``majority_cap`` × the second class.

    Which majority windows are kept depends only on their keys (a seeded hash), never on the order or
    the engine that produced them.

    >>> cap_majority(["u"] * 5 + ["p"], [str(i) for i in range(6)], LabelConfig()).sum()
    np.int64(3)
    """
    arr = np.asarray(labels, dtype=object)
    keep = np.ones(len(arr), bool)
    counts = {lab: int((arr == lab).sum()) for lab in sorted(set(arr.tolist()))}
    if len(counts) < 2:
        return keep
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    (major, n_major), (_, n_second) = ranked[0], ranked[1]
    limit = int(cfg.majority_cap * n_second)
    if n_major <= limit:
        return keep
    idx = np.flatnonzero(arr == major)
    order = sorted(idx.tolist(), key=lambda i: _key(cfg.seed, keys[i]))
    keep[order[limit:]] = False
    return keep


__all__ = ["LABELS", "FutureKinematics", "cap_majority", "find_duplicates", "label_future",
           "label_window_explain", "scene_fingerprint", "split_scenes"]
