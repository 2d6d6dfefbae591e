"""The deterministic labelling rule (docs/spec.md §3), windowing, majority cap and the by-scene split.

For an agent at time t, over its future kinematics on [t, t + 2.0 s]. Lateral positions are measured
against the ego lane at t (`lanepath.LanePath`: map lanes / lanelets chained along the ego's route, or
the ego's recorded path without a map or off the map's lanes), never in the ego frame; longitudinal
positions and the gap are relative to the ego at each step; speeds come from the agent's positions
(`scene.position_speed`: an annotated velocity is no better than the positions it should agree with, and
a 0.5 m/s annotation artefact would flip labels at the 1.0 / 1.5 m/s thresholds). An agent is *in the ego
lane* at a step where its lateral offset from the lane centre is at most half the lane width there.

- ``merge``: it is outside the ego lane at t and enters it (stays ``merge_dwell_s``), closing laterally at
  ``merge_lateral_rate`` or faster on average from t to the entry step, but not faster than
  ``merge_max_lateral_rate`` (beyond it the lane geometry is at fault, not the agent); its heading is within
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
from collections import Counter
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


def _merge_rate(fk: FutureKinematics, cfg: LabelConfig) -> float | None:
    """m/s, mean lateral closing rate from t to the merge entry step of an agent outside the ego lane at t
    that enters it; None where it does not (or the lane is unknown)."""
    if not fk.lane_known or fk.in_lane()[0]:
        return None
    j = _merge_entry(fk, cfg)
    if j is None:
        return None
    return float((abs(fk.lat[0]) - abs(fk.lat[j])) / (j * fk.dt))


def merge_geometry_fault(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    """A merge in every other respect (heading within ``merge_max_heading_deg`` of the ego's, moving) whose
    entry into the ego lane closes faster than ``merge_max_lateral_rate``: no car moves sideways that fast
    along a lane, the lane geometry jumped (counted by the corpus; never a merge). Crossing traffic closes
    fast too, but fails the heading test and is no fault."""
    rate = _merge_rate(fk, cfg)
    if rate is None or rate <= cfg.merge_max_lateral_rate:
        return False
    j = _merge_entry(fk, cfg)
    assert j is not None
    heading = max(float(fk.heading_off[0]), float(fk.heading_off[j]))
    return bool(heading <= cfg.merge_max_heading_deg and fk.speed[j] >= cfg.merge_min_speed)


def _is_merge(fk: FutureKinematics, cfg: LabelConfig) -> bool:
    rate = _merge_rate(fk, cfg)
    if rate is None:
        return False
    j = _merge_entry(fk, cfg)
    assert j is not None
    heading = max(float(fk.heading_off[0]), float(fk.heading_off[j]))
    return bool(cfg.merge_lateral_rate <= rate <= cfg.merge_max_lateral_rate
                and heading <= cfg.merge_max_heading_deg and fk.speed[j] >= cfg.merge_min_speed)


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
    ``gap0`` / ``gap_end`` / ``dgap`` (m); and the booleans ``merge``, ``pass``, ``yield``, ``block`` and
    ``geometry_fault`` (`merge_geometry_fault`).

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
        "block": _is_block(fk, cfg), "geometry_fault": merge_geometry_fault(fk, cfg),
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


_MIX = np.uint64(0x9E3779B97F4A7C15)


def _id_tag(track_id: str) -> np.uint64:
    return np.uint64(int.from_bytes(hashlib.blake2b(track_id.encode(), digest_size=8).digest(), "little"))


def _hash_rows(tag: np.uint64, q: np.ndarray) -> np.ndarray:
    """(n,) uint64 hashes of the int64 rows (n, 2) ``q`` tagged with ``tag``."""
    if len(q) == 0:
        return np.zeros(0, np.uint64)
    with np.errstate(over="ignore"):
        h = (q[:, 0].astype(np.uint64) * _MIX) ^ (q[:, 1].astype(np.uint64) + tag)
        return (h ^ (h >> np.uint64(31))) * _MIX


@dataclass(frozen=True, slots=True)
class TrackPrint:
    """What de-duplication keeps of one track: its motion up to a rigid shift and a time offset."""

    standing: bool  # its whole displacement is under ``LabelConfig.dedup_min_motion``
    anchor: np.ndarray  # (n, 2) float m: moving — its positions at the steps of ``moves``; standing — (1, 2) median
    moves: np.ndarray  # (n, 2) int64, displacements over ``dedup_motion_lag_s`` on the ``dedup_round`` grid
    steps: np.ndarray  # (n,) int64, the scene cycles the displacements start at (empty for a standing track)


def traffic_fingerprint(tracks: Sequence[tuple[str, np.ndarray, np.ndarray]], dt: float,
                        cfg: LabelConfig) -> dict[str, TrackPrint]:
    """The `TrackPrint` of every track of a scene (for `find_shared_traffic`).

    A moving track keeps its displacements over ``dedup_motion_lag_s`` (rounded to ``dedup_round``; those
    under ``dedup_min_motion`` m dropped) and where they start; a standing one its median position.

    Args:
        tracks: (track id, xy (T, 2) m world positions, valid (T,) bool) of the ego and every agent.
    """
    lag = max(1, int(round(cfg.dedup_motion_lag_s / dt)))
    out: dict[str, TrackPrint] = {}
    for tid, xy, valid in tracks:
        xy = np.asarray(xy, float)
        ok = np.asarray(valid, bool) & np.isfinite(xy).all(1)
        if ok.sum() < 2:
            continue
        p = xy[ok]
        if float(np.hypot(*(p.max(0) - p.min(0)))) < cfg.dedup_min_motion:
            out[tid] = TrackPrint(True, np.median(p, axis=0)[None], np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
            continue
        both = ok[:-lag] & ok[lag:] if len(ok) > lag else np.zeros(0, bool)
        d = (xy[lag:] - xy[:-lag])[both]
        keep = np.hypot(d[:, 0], d[:, 1]) >= cfg.dedup_min_motion
        if keep.any():
            out[tid] = TrackPrint(False, xy[:-lag][both][keep], np.round(d[keep] / cfg.dedup_round).astype(np.int64),
                                  np.flatnonzero(both)[keep].astype(np.int64))
    return out


def _keys(prints: Mapping[str, TrackPrint]) -> list[tuple[str, np.ndarray]]:
    """Shift- and time-invariant hashes per track: a moving track's id-tagged displacements; a standing
    track's offsets (1 m grid) to every other standing track, both ids in the tag."""
    out = [(tid, np.unique(_hash_rows(_id_tag(tid), pr.moves))) for tid, pr in prints.items() if not pr.standing]
    standing = sorted((tid, pr.anchor[0]) for tid, pr in prints.items() if pr.standing)
    for tid, c in standing:
        hs = [_hash_rows(_id_tag(f"{tid}\x1f{oid}"), np.round(oc - c).astype(np.int64)[None])
              for oid, oc in standing if oid != tid]
        if hs:
            out.append((tid, np.unique(np.concatenate(hs))))
    return out


def _shift_votes(a: TrackPrint, b: TrackPrint, cell: float) -> set[tuple[int, int, int]]:
    """(shift cell x, y on a ``cell`` m grid, time offset in cycles) that carry track ``a`` onto track ``b``
    where both move equally; a standing pair votes its median offset with time offset 0 (unknown)."""
    if a.standing != b.standing:
        return set()
    if a.standing:
        d = np.floor((b.anchor[0] - a.anchor[0]) / cell).astype(int)
        return {(int(d[0]), int(d[1]), 0)}
    where: dict[tuple[int, int], list[int]] = {}
    for n, m in enumerate(a.moves.tolist()):
        where.setdefault((m[0], m[1]), []).append(n)
    votes: set[tuple[int, int, int]] = set()
    for n, m in enumerate(b.moves.tolist()):
        for i in where.get((m[0], m[1]), ()):
            d = np.floor((b.anchor[n] - a.anchor[i]) / cell).astype(int)
            votes.add((int(d[0]), int(d[1]), int(b.steps[n] - a.steps[i])))
    return votes


def find_shared_traffic(traffic: Mapping[str, tuple[str, Mapping[str, TrackPrint]]],
                        cfg: LabelConfig) -> list[dict[str, Any]]:
    """Pairs of scenes that carry the same vehicles up to a rigid shift of the frame and a time offset
    (a recording cut into scenes more than once, under another origin), across every source and folder.

    Candidate pairs are scenes whose tracks share id-tagged shift-invariant hashes (`_keys`; found through
    one sorted array of every hash, so the cost grows with the hashes, not the pairs of scenes). A pair is
    confirmed by a vote: every same-id pair of moving tracks proposes the frame shifts (1 m cells) and time
    offsets that carry one onto the other at equal displacements; the vehicles behind the most-voted (shift,
    offset) — its shift within a neighbouring cell — are shared, and so are the standing vehicles whose
    median offset falls there (standing pairs alone vote where no vehicle moves in both).

    Args:
        traffic: scene_id → (ego track id, `traffic_fingerprint` of its tracks).
    Returns:
        One entry per pair sharing at least ``dedup_min_shared_tracks`` vehicles, sorted:
        ``{"scene_id", "other", "shared", "tracks", "other_tracks", "ego_shared", "shift"}`` (``scene_id``
        the larger id; ``tracks``: its fingerprinted tracks; ``ego_shared``: its ego is one of the shared
        vehicles; ``shift``: m, the shift from ``other`` to ``scene_id``).
    """
    sids = sorted(traffic)
    keys, owner, names = [], [], []
    for si, sid in enumerate(sids):
        for tid, h in _keys(traffic[sid][1]):
            if len(h):
                keys.append(h)
                owner.append(np.full(len(h), len(names), np.int64))
                names.append((si, tid))
    if not keys:
        return []
    k, o = np.concatenate(keys), np.concatenate(owner)
    order = np.argsort(k, kind="stable")
    k, o = k[order], o[order]
    dup = np.flatnonzero(k[1:] == k[:-1])
    linked: dict[tuple[int, int], set[str]] = {}
    if len(dup):
        starts = dup[np.r_[True, np.diff(dup) > 1]]
        ends = dup[np.r_[np.diff(dup) > 1, True]] + 2
        for st, en in zip(starts.tolist(), ends.tolist(), strict=True):
            run = sorted({names[x] for x in o[st:en].tolist()})
            for x in range(len(run)):
                for y in range(x + 1, len(run)):
                    if run[x][0] != run[y][0] and run[x][1] == run[y][1]:
                        linked.setdefault((run[x][0], run[y][0]), set()).add(run[x][1])
    cell = 1.0  # m, shift vote grid
    out = []
    for (sa, sb), tids in sorted(linked.items()):
        if len(tids) < min(2, cfg.dedup_min_shared_tracks):
            continue
        pa, pb = traffic[sids[sa]][1], traffic[sids[sb]][1]
        votes = {tid: _shift_votes(pa[tid], pb[tid], cell) for tid in sorted(set(pa) & set(pb))}
        moving = {tid for tid in votes if not pa[tid].standing}
        tally: Counter[tuple[int, int, int]] = Counter(v for tid, vs in votes.items() if tid in moving for v in vs)
        if not tally:
            tally = Counter(v for vs in votes.values() for v in vs)
        if not tally:
            continue
        best = min(tally, key=lambda c: (-tally[c], c))
        near = {(best[0] + dx, best[1] + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
        shared = {tid for tid, vs in votes.items()
                  if any(v[:2] in near and (v[2] == best[2] or tid not in moving) for v in vs)}
        if len(shared) < cfg.dedup_min_shared_tracks:
            continue
        sid, other = sids[sb], sids[sa]
        out.append({"scene_id": sid, "other": other, "shared": len(shared), "tracks": len(pb),
                    "other_tracks": len(pa), "ego_shared": traffic[sid][0] in shared,
                    "shift": [round((best[0] + 0.5) * cell, 1), round((best[1] + 0.5) * cell, 1)]})
    return out


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    union = len(np.union1d(a, b))
    return len(np.intersect1d(a, b, assume_unique=True)) / union if union else 1.0


def find_duplicates(fingerprints: dict[str, tuple[str, np.ndarray, np.ndarray]],
                    cfg: LabelConfig) -> list[dict[str, Any]]:
    """Scenes carrying the same recorded traffic under different names, in any source or folder.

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
            _, kego, kall = fingerprints[kid]
            lo, hi = sorted((len(allh), len(kall)))
            if lo < cfg.dedup_min_overlap * hi:  # a Jaccard index of at least this needs sizes this close
                continue
            ov = _overlap(allh, kall)
            if ov >= cfg.dedup_min_overlap and _overlap(ego, kego) >= cfg.dedup_min_overlap:
                out.append({"scene_id": sid, "duplicate_of": kid, "source": src, "overlap": round(ov, 4)})
                break
        else:
            kept.append(sid)
    return out


def split_scenes(scenes_by_source: Mapping[str, Sequence[str]], cfg: LabelConfig,
                 groups: Mapping[str, str] | None = None) -> dict[str, str]:
    """scene_id → "train" | "val": per source, the sorted scenes are shuffled with ``cfg.seed`` and
    ``round(val_fraction · n)`` (at least 1 where a source has 2+ scenes) go to validation.

    ``groups`` maps a scene to the scene whose split it takes (scenes carrying shared traffic, pseudo-egos
    of one recording): only the group heads are drawn, in their own source, and every member follows its
    head, so no traffic is in both splits.

    >>> s = split_scenes({"a": [f"a/{i}" for i in range(10)]}, LabelConfig())
    >>> sorted(s.values()).count("val")
    2
    """
    out: dict[str, str] = {}
    head = dict(groups or {})
    for source in sorted(scenes_by_source):
        ids = sorted({sid for sid in scenes_by_source[source] if head.get(sid, sid) == sid})
        random.Random(f"{cfg.seed}/{source}").shuffle(ids)
        n_val = int(round(cfg.val_fraction * len(ids)))
        if len(ids) >= 2:
            n_val = max(1, n_val)
        for j, sid in enumerate(ids):
            out[sid] = "val" if j < n_val else "train"
    for source in sorted(scenes_by_source):
        for sid in scenes_by_source[source]:
            if head.get(sid, sid) != sid:
                out[sid] = out[head[sid]] if head[sid] in out else "train"
    return out


def group_scenes(scene_ids: Sequence[str], links: Sequence[tuple[str, str]]) -> dict[str, str]:
    """scene_id → group head (the smallest id of its connected group) for scenes joined by ``links``
    (pairs sharing traffic) or by one recording (``ID`` and ``ID#ego…``, pseudo-egos of one file).

    >>> group_scenes(["a", "b", "c", "c#ego4"], [("b", "a")])
    {'a': 'a', 'b': 'a', 'c': 'c', 'c#ego4': 'c'}
    """
    parent = {s: s for s in scene_ids}

    def find(x: str) -> str:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def join(a: str, b: str) -> None:
        ra, rb = find(a), find(b)
        if ra != rb:
            lo, hi = sorted((ra, rb))
            parent[hi] = lo

    for a, b in links:
        if a in parent and b in parent:
            join(a, b)
    for s in scene_ids:
        base = s.split("#ego", 1)[0]
        if base != s and base in parent:
            join(s, base)
    return {s: find(s) for s in sorted(scene_ids)}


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
           "label_window_explain", "merge_geometry_fault", "scene_fingerprint", "split_scenes",
           "traffic_fingerprint", "find_shared_traffic", "group_scenes"]
