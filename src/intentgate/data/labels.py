"""The deterministic labelling rule (SPEC §3), windowing, majority cap and the by-scene split.

For an agent at time t, over its future annotated kinematics on [t, t + 2.0 s] relative to the ego:

- ``merge``: it enters the ego lane (stays in it ``merge_dwell_s``) while closing laterally at
  ``merge_lateral_rate`` or faster;
- ``pass``: its longitudinal position changes sign while it stays out of the ego lane (in known lanes);
- ``yield``: its speed drops by ``yield_decel`` or more while the gap does not shrink;
- ``block``: it holds the ego corridor ahead at constant speed (|Δv| < ``block_dv`` throughout) with the
  gap not growing;
- ``uncertain`` otherwise. Precedence: merge, pass, yield, block.

>>> fk = FutureKinematics.build(x=[10, 5, -1], road_lat=[3.5, 3.5, 3.5], lane=["left"] * 3,
...                             rng=[10.6, 6.1, 3.6], speed=[20, 20, 20], dt=1.0)
>>> label_future(fk, LabelConfig())
'pass'
"""

from __future__ import annotations

import hashlib
import random
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from intentgate.types import LABELS, LANES

from .config import LabelConfig

_EGO = LANES.index("ego")
_UNKNOWN = LANES.index("unknown")


@dataclass(frozen=True, slots=True)
class FutureKinematics:
    """One agent's kinematics over a labelling horizon; every array is (n,) with n = horizon/dt + 1."""

    x: np.ndarray  # m, ego-frame longitudinal position, + ahead
    road_lat: np.ndarray  # m, lateral position relative to the ego lane centre, + left
    lane: np.ndarray  # int, index into LANES
    rng: np.ndarray  # m, centre distance to the ego (the gap)
    speed: np.ndarray  # m/s, agent speed
    valid: np.ndarray  # bool, observed at this step
    dt: float  # s, step

    @staticmethod
    def build(x: Sequence[float], road_lat: Sequence[float], lane: Sequence[str | int], rng: Sequence[float],
              speed: Sequence[float], dt: float, valid: Sequence[bool] | None = None) -> FutureKinematics:
        """From plain lists; ``lane`` may name lanes (``"ego"``, ``"left"``…) or give their indices."""
        codes = np.array([LANES.index(v) if isinstance(v, str) else int(v) for v in lane], dtype=np.int8)
        n = len(codes)
        ok = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
        return FutureKinematics(np.asarray(x, float), np.asarray(road_lat, float), codes,
                                np.asarray(rng, float), np.asarray(speed, float), ok, float(dt))


def _is_merge(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    lane, ok = fk.lane, fk.valid
    if lane[0] in (_EGO, _UNKNOWN):  # it must come from a known lane other than the ego's
        return False
    dwell = max(1, int(round(cfg.merge_dwell_s / fk.dt)))
    in_ego = (lane == _EGO) & ok
    for j in range(1, len(lane) - dwell + 1):
        if in_ego[j:j + dwell].all():
            rate = (abs(fk.road_lat[0]) - abs(fk.road_lat[j])) / (j * fk.dt)
            return bool(rate >= cfg.merge_lateral_rate)
    return False


def _is_pass(fk: FutureKinematics) -> bool:
    ok = fk.valid
    if (fk.lane[ok] == _EGO).any() or (fk.lane[ok] == _UNKNOWN).any() or fk.x[0] == 0.0:
        return False
    s0 = np.sign(fk.x[0])
    return bool((np.sign(fk.x[ok]) == -s0).any())


def _is_yield(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    return bool(fk.speed[0] - fk.speed[-1] >= cfg.yield_decel and fk.rng[-1] >= fk.rng[0] - cfg.gap_tolerance)


def _is_block(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    ok = fk.valid
    if not ((fk.lane[ok] == _EGO).all() and (fk.x[ok] > 0).all()):
        return False
    if np.abs(fk.speed[ok] - fk.speed[0]).max() >= cfg.block_dv:
        return False
    return bool(fk.rng[-1] <= fk.rng[0] + cfg.gap_tolerance)


def label_future(fk: FutureKinematics, cfg: LabelConfig) -> str:
    """The SPEC §3 label of one window; steps 0 and -1 must be valid (the caller checks coverage)."""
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


def _key(seed: int, *parts: str) -> str:
    return hashlib.sha256("\x1f".join((str(seed), *parts)).encode()).hexdigest()


def split_scenes(scenes_by_source: dict[str, Sequence[str]], cfg: LabelConfig) -> dict[str, str]:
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
    labels = np.asarray(labels, dtype=object)
    keep = np.ones(len(labels), bool)
    counts = {lab: int((labels == lab).sum()) for lab in sorted(set(labels.tolist()))}
    if len(counts) < 2:
        return keep
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    (major, n_major), (_, n_second) = ranked[0], ranked[1]
    limit = int(cfg.majority_cap * n_second)
    if n_major <= limit:
        return keep
    idx = np.flatnonzero(labels == major)
    order = sorted(idx.tolist(), key=lambda i: _key(cfg.seed, keys[i]))
    keep[order[limit:]] = False
    return keep


__all__ = ["LABELS", "FutureKinematics", "cap_majority", "label_future", "split_scenes"]
