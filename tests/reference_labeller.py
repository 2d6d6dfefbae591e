"""An independent, deliberately simple reference implementation of the SPEC §3 labelling rule.

Written from SPEC §3 alone, to check the corpus labels (``tests/test_labels_reference.py``). It shares
nothing with the fast path (``intentgate.data.features`` / ``labels`` / ``corpus``): it takes a
`Scene` from the readers (world-frame positions only), and for one agent at one time t

- recomputes the ego frame at every future step from the ego's own pose at that step;
- takes every speed from position differences (``speed_source="spec"``: the annotated speed unless it
  contradicts the positions by more than ``velocity_check_tol``);
- decides lane membership against the ego lane at t, world-anchored for the whole window (never the
  ego frame): the map lane the ego is on at t (lanes the ego's recorded positions lie on first, then the
  nearest) and the lanes that continue it forward and backward (joined by shared end points; only lanes
  the ego's recorded positions lie on; at a fork the lane the ego drives along, else the straightest), or,
  where a scene has no map or the ego is on no lane, a band of ± half a lane width around the ego's
  recorded path.

The rule (SPEC §3), with precedence merge, pass, yield, block, uncertain:

- ``merge``: the agent is outside the ego lane at t, is inside it for ``merge_dwell_s`` from some later
  (entry) step, its own lateral distance to that lane shrank at
  ``merge_lateral_rate`` or faster, its heading is within ``merge_max_heading_deg`` of the ego's at t and at
  the entry step (crossing and turning-in traffic are not merges), and it moves at ``merge_min_speed`` or
  faster at the entry step; a closing rate above ``merge_max_lateral_rate`` is a lane-geometry fault, never a
  merge;
- ``pass``: its ego-frame longitudinal position changes sign while it is never inside the ego lane;
- ``yield``: its speed drops by ``yield_decel`` or more while the gap (centre distance) does not
  shrink by more than ``gap_tolerance``;
- ``block``: it is inside the ego lane and ahead at every observed step, its speed stays within
  ``block_dv`` of its speed at t and the gap does not grow by more than ``gap_tolerance``.

A window whose agent track ends inside the horizon (a truncated future) gets no label (``None``).

Speed is slow here on purpose: plain loops over steps, one lane at a time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: steps, half-window of the position difference that gives a speed (0.2 s each side at 10 Hz).
SPEED_HALF_STEPS = 2


def wrap_deg(a: float) -> float:
    """Degrees wrapped to (-180, 180]."""
    a = math.fmod(a + 180.0, 360.0)
    if a <= 0:
        a += 360.0
    return a - 180.0


@dataclass
class Polyline:
    """A centre line with a half width per point; projection of a point onto it."""

    pts: np.ndarray  # (N, 2) m
    half: np.ndarray  # (N,) m, half lane width at each point
    name: str = ""

    def project(self, p: np.ndarray) -> tuple[float, float, float, np.ndarray]:
        """Nearest point of the polyline to ``p``.

        Returns:
            distance (m), signed lateral offset (m, + left of the driving direction), half width there
            (m), unit direction (2,) there.
        """
        return Polyline.nearest(self.pts[:-1], self.pts[1:], self.half[:-1], self.half[1:], np.asarray(p, float))

    @staticmethod
    def nearest(a: np.ndarray, b: np.ndarray, ha: np.ndarray, hb: np.ndarray,
                p: np.ndarray) -> tuple[float, float, float, np.ndarray]:
        """Nearest of the segments a[i] → b[i] (M, 2) to ``p``, with half widths ha → hb (M,)."""
        ab = b - a
        L2 = (ab * ab).sum(1)
        u = np.clip(((p - a) * ab).sum(1) / np.maximum(L2, 1e-12), 0.0, 1.0)
        rel = p - (a + u[:, None] * ab)
        d = np.where(L2 < 1e-12, np.inf, np.hypot(rel[:, 0], rel[:, 1]))  # degenerate segments never match
        i = int(np.argmin(d))
        direction = ab[i] / math.sqrt(max(L2[i], 1e-12))
        side = float(direction[0] * rel[i, 1] - direction[1] * rel[i, 0])
        half = float((1 - u[i]) * ha[i] + u[i] * hb[i])
        dist = float(d[i])
        return dist, (math.copysign(dist, side) if dist > 0 else 0.0), half, direction

    def length(self) -> float:
        return float(np.hypot(*np.diff(self.pts, axis=0).T).sum()) if len(self.pts) > 1 else 0.0



class EgoLane:
    """The ego lane at one step: a set of centre lines (map) or the ego-path band.

    Args:
        lines: the centre lines; all their segments are searched together for the nearest one.
        mode: "map" or "path".
    """

    def __init__(self, lines: list[Polyline], mode: str) -> None:
        self.lines = lines
        self.mode = mode
        pts = np.vstack([np.vstack([ln.pts, [np.nan, np.nan]]) for ln in lines])  # NaN rows split lines
        half = np.concatenate([np.r_[ln.half, np.nan] for ln in lines])
        keep = np.isfinite(pts[:-1, 0]) & np.isfinite(pts[1:, 0])  # segments inside one line only
        self.a, self.b = pts[:-1][keep], pts[1:][keep]
        self.ha, self.hb = half[:-1][keep], half[1:][keep]

    def offset(self, p: np.ndarray) -> tuple[float, float]:
        """Signed lateral offset (m, + left) of ``p`` from the nearest centre line, and the half width."""
        return Polyline.nearest(self.a, self.b, self.ha, self.hb, np.asarray(p, float))[1:3]

    def contains(self, p: np.ndarray) -> bool:
        off, half = self.offset(p)
        return abs(off) <= half


@dataclass
class RefLabel:
    """The reference label of one window and the quantities that decided it."""

    label: str | None  # None: no label (truncated future, agent or ego unobserved)
    reason: str
    q: dict[str, Any] = field(default_factory=dict)

    def details(self) -> str:
        parts = [self.reason] + [f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in self.q.items()]
        return "; ".join(parts)


class ReferenceLabeller:
    """SPEC §3 labels for the agents of one `Scene`, straight from world positions.

    Args:
        scene: a `Scene` from the project's readers.
        cfg: the frozen `LabelConfig` (only its documented constants are read).
        lane_width: m, width of the ego-path band (default: ``SceneConfig.default_lane_width``).
        speed_source: "positions" (default: every speed from position differences) or "spec" (the annotated
            speed unless the positions contradict it by more than ``velocity_check_tol``).
    """

    def __init__(self, scene: Any, cfg: Any, lane_width: float | None = None,
                 speed_source: str = "positions") -> None:
        from intentgate.data.config import DescriptorConfig, SceneConfig

        self.lane_width = SceneConfig().default_lane_width if lane_width is None else lane_width  # m, path band
        # the ego is on a lane within half its width + this (m), heading within this (deg) of its direction
        self.lane_margin = DescriptorConfig().offroad_margin
        self.lane_heading_deg = DescriptorConfig().lane_heading_tol_deg
        if speed_source not in ("spec", "positions"):
            raise ValueError(f"speed_source must be 'spec' or 'positions', not {speed_source!r}")
        self.speed_source = speed_source
        self.velocity_tol = SceneConfig().velocity_check_tol  # m/s, annotation vs positions
        self.scene = scene
        self.cfg = cfg
        self.dt = float(scene.t[1] - scene.t[0])
        self.H = int(round(cfg.horizon_s / self.dt))
        self.agents = {a.track_id: a for a in scene.agents}
        self.lanes = [Polyline(np.asarray(lane.centre, float), np.asarray(lane.width, float) / 2, lane.lane_id)
                      for lane in scene.lanes]
        self.lengths = [ln.length() for ln in self.lanes]
        self.box_lo = np.array([ln.pts.min(0) for ln in self.lanes]).reshape(-1, 2)  # (n_lanes, 2) m
        self.box_hi = np.array([ln.pts.max(0) for ln in self.lanes]).reshape(-1, 2)
        self.successors, self.predecessors = self._connect()
        self._ego_lane_cache: dict[int, EgoLane] = {}
        self._path, self._path_steps = self._ego_path()
        self._hits: dict[int, int] = {}
        self._carries: dict[int, bool] = {}
        self.lane_ids: dict[int, list[str]] = {}  # step → lane ids of the ego lane chain (map scenes)

    # --- geometry -------------------------------------------------------------------------------
    def _connect(self) -> tuple[dict[int, list[int]], dict[int, list[int]]]:
        """Lane graph from shared end points: j succeeds i where j starts where i ends."""
        succ: dict[int, list[int]] = {i: [] for i in range(len(self.lanes))}
        pred: dict[int, list[int]] = {i: [] for i in range(len(self.lanes))}
        if not self.lanes:
            return succ, pred
        starts = np.array([ln.pts[0] for ln in self.lanes])
        for i, ln in enumerate(self.lanes):
            d = np.hypot(*(starts - ln.pts[-1]).T)
            for j in np.flatnonzero(d <= self.cfg.lane_chain_gap):
                if j != i:
                    succ[i].append(int(j))
                    pred[int(j)].append(i)
        return succ, pred

    def _ego_path(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) the ego's recorded positions (standstill repeats dropped) and (n,) their scene steps."""
        ego = self.scene.ego
        pts: list[np.ndarray] = []
        steps: list[int] = []
        for k in range(len(self.scene.t)):
            if ego.valid[k] and np.isfinite(ego.xy[k]).all():
                if not pts or np.hypot(*(ego.xy[k] - pts[-1])) > 0.05:
                    pts.append(np.asarray(ego.xy[k], float))
                    steps.append(k)
        return (np.array(pts) if pts else np.zeros((0, 2))), np.array(steps, int)

    def _ego_hits(self, i: int) -> int:
        """How many of the ego's recorded positions lie inside lane ``i`` (cached)."""
        if i not in self._hits:
            ln = self.lanes[i]
            near = self._path[((self._path >= ln.pts.min(0) - 5.0) & (self._path <= ln.pts.max(0) + 5.0)).all(1)]
            self._hits[i] = sum(1 for p in near if abs(ln.project(p)[1]) <= ln.project(p)[2])
        return self._hits[i]

    def carries_ego(self, i: int) -> bool:
        """Do the ego's recorded positions lie on lane ``i``? Of the path points whose nearest point on the
        lane is not beyond one of its ends, at least one and at least ``lane_chain_min_share`` are inside it."""
        if i not in self._carries:
            ln = self.lanes[i]
            inside = interior = 0
            for p in self._path:
                if not ((p >= ln.pts.min(0) - 5.0) & (p <= ln.pts.max(0) + 5.0)).all():
                    continue
                d, off, half, _ = ln.project(p)
                first, last = ln.pts[1] - ln.pts[0], ln.pts[-1] - ln.pts[-2]
                before = float((p - ln.pts[0]) @ first) < 0 and np.isclose(d, np.hypot(*(p - ln.pts[0])))
                beyond = float((p - ln.pts[-1]) @ last) > 0 and np.isclose(d, np.hypot(*(p - ln.pts[-1])))
                if before or beyond:
                    continue
                interior += 1
                inside += abs(off) <= half
            self._carries[i] = inside >= 1 and inside >= self.cfg.lane_chain_min_share * interior
        return self._carries[i]

    def _turn(self, i: int, j: int, forward: bool) -> float:
        """Heading change (deg) where lane ``j`` joins lane ``i`` (``j`` after ``i`` when ``forward``)."""
        a, b = (self.lanes[i], self.lanes[j]) if forward else (self.lanes[j], self.lanes[i])
        d1, d2 = a.pts[-1] - a.pts[-2], b.pts[1] - b.pts[0]
        return abs(wrap_deg(math.degrees(math.atan2(d2[1], d2[0]) - math.atan2(d1[1], d1[0]))))

    def _chain(self, start: int, graph: dict[int, list[int]], forward: bool) -> list[int]:
        """One line of lanes from ``start`` along ``graph`` up to ``lane_path_reach`` m (start excluded).

        At a fork the lane the ego's recorded path runs along is taken, else the straightest one."""
        out: list[int] = []
        i, dist = start, 0.0
        while dist < self.cfg.lane_path_reach:
            options = [j for j in graph[i] if j != start and j not in out
                       and self._turn(i, j, forward) <= self.cfg.lane_chain_heading_deg and self.carries_ego(j)]
            if not options:
                break
            i = max(options, key=lambda j: (self._ego_hits(j), -self._turn(i, j, forward), -j))
            out.append(i)
            dist += self.lengths[i]
        return out

    def ego_lane(self, k: int) -> EgoLane:
        """The ego lane at scene step ``k`` (cached)."""
        if k in self._ego_lane_cache:
            return self._ego_lane_cache[k]
        ego = self.scene.ego
        p, h = np.asarray(ego.xy[k], float), float(ego.heading[k])
        hv = np.array([math.cos(h), math.sin(h)])
        near = np.flatnonzero(((p >= self.box_lo - 10.0) & (p <= self.box_hi + 10.0)).all(1)) if self.lanes else []
        candidates = []  # heading-compatible lanes the ego is on: (carries the ego, -distance, -index)
        for i in near:
            ln = self.lanes[i]
            d, _, half, direction = ln.project(p)
            if d > half + self.lane_margin:
                continue
            if float(direction @ hv) < math.cos(math.radians(self.lane_heading_deg)):
                continue
            candidates.append((self.carries_ego(int(i)), -d, -int(i)))
        # lanes the ego's recorded positions lie on first, then the nearest; ties (overlapping lanes): the lowest index
        best = -max(candidates)[2] if candidates else None
        if best is not None:
            ids = self._chain(best, self.predecessors, False)[::-1] + [best] + self._chain(best, self.successors, True)
            self.lane_ids[k] = [self.lanes[i].name for i in ids]
            lane = EgoLane([self._extend(Polyline(np.vstack([self.lanes[i].pts for i in ids]),
                                                  np.concatenate([self.lanes[i].half for i in ids]), "ego-lane"))],
                           "map")
        else:
            lane = EgoLane([self._path_band(k)], "path")
        self._ego_lane_cache[k] = lane
        return lane

    def _extend(self, line: Polyline) -> Polyline:
        """``line`` with straight extensions of ``lane_path_extension`` m beyond both ends."""
        pts, half, ext = line.pts, line.half, self.cfg.lane_path_extension
        d0 = (pts[0] - pts[1]) / max(float(np.hypot(*(pts[0] - pts[1]))), 1e-9)
        d1 = (pts[-1] - pts[-2]) / max(float(np.hypot(*(pts[-1] - pts[-2]))), 1e-9)
        return Polyline(np.vstack([pts[0] + ext * d0, pts, pts[-1] + ext * d1]), np.r_[half[0], half, half[-1]],
                        line.name)

    def _path_band(self, k: int) -> Polyline:
        """The ego's recorded path within ``lane_path_reach`` m (along it) of its position at step ``k``,
        both ends extended straight by ``lane_path_extension`` m."""
        ego, cfg = self.scene.ego, self.cfg
        reach = cfg.lane_path_reach
        path, steps = self._path, self._path_steps
        if len(path) >= 2:
            s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
            here = s[max(0, int(np.searchsorted(steps, k, side="right")) - 1)]  # arc length at step k
            pts = path[np.abs(s - here) <= reach]
        else:
            pts = path
        if len(pts) < 2 or float(np.hypot(*(pts[-1] - pts[0]))) < 1.0:  # a standing ego: along its heading
            h = float(ego.heading[k])
            pts = np.array([ego.xy[k], ego.xy[k] + np.array([math.cos(h), math.sin(h)])])
        return self._extend(Polyline(pts, np.full(len(pts), self.lane_width / 2), "ego-path"))

    def ego_frame(self, k: int, p: np.ndarray) -> tuple[float, float]:
        """World point → (x forward, y left) in the ego frame of step ``k``, m."""
        ego = self.scene.ego
        c, s = math.cos(ego.heading[k]), math.sin(ego.heading[k])
        d = np.asarray(p, float) - ego.xy[k]
        return float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1])

    def position_velocity(self, track: Any, k: int) -> np.ndarray:
        """(2,) m/s at step ``k`` from the positions ±SPEED_HALF_STEPS around it (one contiguous valid run)."""
        lo = hi = k
        T = len(self.scene.t)
        while lo > 0 and k - lo < SPEED_HALF_STEPS and track.valid[lo - 1]:
            lo -= 1
        while hi < T - 1 and hi - k < SPEED_HALF_STEPS and track.valid[hi + 1]:
            hi += 1
        if hi == lo:
            return np.zeros(2)
        return (track.xy[hi] - track.xy[lo]) / ((hi - lo) * self.dt)

    def speed(self, track: Any, k: int) -> float:
        """m/s at step ``k``. ``speed_source="positions"``: from the positions only; ``"spec"`` (SPEC §3:
        kinematics come from positions where the annotated velocity contradicts them): the annotated speed
        unless its vector differs from the position velocity by more than ``velocity_check_tol``."""
        v_pos = self.position_velocity(track, k)
        if self.speed_source == "spec":
            v_ann = np.asarray(track.velocity[k], float)
            if np.isfinite(v_ann).all() and float(np.hypot(*(v_ann - v_pos))) <= self.velocity_tol:
                return float(np.hypot(*v_ann))
        return float(np.hypot(*v_pos))

    # --- the rule -------------------------------------------------------------------------------
    def label(self, agent_id: str, t: float) -> RefLabel:
        """The SPEC §3 label of agent ``agent_id`` at scene time ``t`` (s)."""
        cfg, sc = self.cfg, self.scene
        agent = self.agents.get(str(agent_id))
        if agent is None:
            return RefLabel(None, "agent not in scene")
        k = int(round(t / self.dt))
        H = self.H
        T = len(sc.t)
        steps = list(range(k, k + H + 1))
        if k + H >= T or not sc.ego.valid[k:k + H + 1].all():
            return RefLabel(None, "ego not observed over the horizon")
        if not agent.valid[k]:
            return RefLabel(None, "agent not observed at t")
        last_valid = int(np.flatnonzero(agent.valid)[-1])
        if last_valid < k + H:
            return RefLabel(None, "truncated future", {"track_end_t": float(sc.t[last_valid])})
        obs = [bool(agent.valid[s]) for s in steps]
        if np.mean(obs) < cfg.min_future_valid:
            return RefLabel(None, "future mostly unobserved", {"observed": float(np.mean(obs))})
        ok = [s for s, o in zip(steps, obs, strict=True) if o]

        # per-step quantities, ego frame recomputed at each step
        lane = self.ego_lane(k)  # the ego lane at t, world-anchored for the whole window
        in_lane = {s: lane.contains(agent.xy[s]) for s in ok}
        x = {s: self.ego_frame(s, agent.xy[s])[0] for s in ok}
        gap = {s: float(np.hypot(*(agent.xy[s] - sc.ego.xy[s]))) for s in ok}
        v = {s: self.speed(agent, s) for s in ok}
        mode = self.ego_lane(k).mode
        tol = cfg.gap_tolerance
        q: dict[str, Any] = {"lane": mode, "in_lane_t": in_lane[k],
                             "x0": x[k], "xH": x[k + H], "v0": v[k], "vH": v[k + H],
                             "gap0": gap[k], "gapH": gap[k + H]}

        is_merge, mq = self._merge(agent, k, lane, in_lane, v)
        q.update(mq)
        # pass: the longitudinal position changes sign, never inside the ego lane
        s0 = math.copysign(1.0, x[k]) if x[k] != 0 else 0.0
        flips = s0 != 0 and any(x[s] != 0 and math.copysign(1.0, x[s]) == -s0 for s in ok)
        never_in = not any(in_lane.values())
        is_pass = flips and never_in
        # yield: slows by yield_decel or more, the gap does not shrink
        drop = v[k] - v[k + H]
        is_yield = drop >= cfg.yield_decel and gap[k + H] >= gap[k] - tol
        # block: inside the ego lane and ahead throughout, constant speed, the gap not growing
        dv_max = max(abs(v[s] - v[k]) for s in ok)
        holds = all(in_lane[s] and x[s] > 0 for s in ok)
        is_block = holds and dv_max < cfg.block_dv and gap[k + H] <= gap[k] + tol
        q.update({"x_sign_change": flips, "never_in_lane": never_in, "drop": drop, "dv_max": dv_max,
                  "holds_corridor": holds, "merge": is_merge, "pass": is_pass, "yield": is_yield,
                  "block": is_block})
        for name, holds_rule in (("merge", is_merge), ("pass", is_pass), ("yield", is_yield), ("block", is_block)):
            if holds_rule:
                return RefLabel(name, name, q)
        return RefLabel("uncertain", "uncertain", q)

    def _merge(self, agent: Any, k: int, lane: EgoLane, in_lane: dict[int, bool],
               v: dict[int, float]) -> tuple[bool, dict[str, Any]]:
        """Merge test; returns (holds, quantities)."""
        cfg = self.cfg
        q: dict[str, Any] = {}
        if in_lane[k]:
            return False, q
        dwell = max(1, int(round(cfg.merge_dwell_s / self.dt)))
        end = k + self.H
        entry = None
        for j in range(k + 1, end - dwell + 2):
            if all(s in in_lane and in_lane[s] for s in range(j, j + dwell)):
                entry = j
                break
        if entry is None:
            return False, q
        q["entry_dt"] = round((entry - k) * self.dt, 3)
        off0, half0 = lane.offset(agent.xy[k])
        off1, _ = lane.offset(agent.xy[entry])
        rate = (abs(off0) - abs(off1)) / ((entry - k) * self.dt)
        ego_h = self.scene.ego.heading
        head = max(abs(wrap_deg(math.degrees(agent.heading[s] - ego_h[s]))) for s in (k, entry))
        moving = v[entry] if entry in v else 0.0
        q.update({"lat0": off0, "lat_entry": off1, "lat_rate": rate, "heading_off": head, "speed_entry": moving,
                  "outside_target_at_t": abs(off0) > half0})
        holds = (abs(off0) > half0 and cfg.merge_lateral_rate <= rate <= cfg.merge_max_lateral_rate
                 and head <= cfg.merge_max_heading_deg and moving >= cfg.merge_min_speed)
        return holds, q


def reference_label(scene: Any, agent_id: str, t: float, cfg: Any) -> RefLabel:
    """One window's reference label (builds a `ReferenceLabeller`; use the class for many windows)."""
    return ReferenceLabeller(scene, cfg).label(agent_id, t)


# --- corpus comparison ----------------------------------------------------------------------------
@dataclass
class Disagreement:
    """One window whose corpus label the reference does not reproduce."""

    source: str
    scene_id: str
    agent_id: str
    t: float  # s
    corpus: str
    reference: str | None
    details: str

    def line(self) -> str:
        return (f"{self.scene_id} agent {self.agent_id} t={self.t:.1f}: corpus {self.corpus}, "
                f"reference {self.reference}: {self.details}")


def read_scenes(data_root: Any, files: Any, cfg: Any) -> dict[str, Any]:
    """scene_id → `Scene` for the data files ``files`` (paths relative to ``data_root``), via the readers."""
    from pathlib import Path

    from intentgate.data.readers import discover_all, get_reader

    root = Path(data_root)
    wanted = {str((root / f).resolve()) for f in files}
    scenes: dict[str, Any] = {}
    for reader, item in discover_all(root):
        if str(Path(item).resolve()) not in wanted:
            continue
        try:
            got = get_reader(reader).read(item, cfg)
        except ValueError:  # SceneError: the corpus build skipped it as well
            continue
        for sc in got:
            scenes[sc.scene_id] = sc
    return scenes


def compare_corpus(corpus_dir: Any, data_root: Any, cfg: Any = None, sources: Any = None,
                   speed_source: str = "positions",
                   ) -> tuple[dict[tuple[str, str], tuple[int, int]], list[Disagreement]]:
    """Re-derive every window label of a built corpus with the reference labeller.

    Returns:
        ``{(source, corpus label): (agreeing, total)}`` and the disagreements.
    """
    import json
    from pathlib import Path

    import pyarrow.parquet as pq

    from intentgate.data.config import CorpusConfig

    cfg = cfg or CorpusConfig()
    corpus_dir = Path(corpus_dir)
    manifest = json.loads((corpus_dir / "manifest.json").read_text())
    rows = pq.read_table(corpus_dir / "windows.parquet",
                         columns=["source", "scene_id", "agent_id", "t", "label"]).to_pylist()
    if sources is not None:
        rows = [r for r in rows if r["source"] in set(sources)]
    scenes = read_scenes(data_root, manifest["files"], cfg)
    labellers: dict[str, ReferenceLabeller] = {}
    counts: dict[tuple[str, str], list[int]] = {}
    bad: list[Disagreement] = []
    for r in rows:
        sid = r["scene_id"]
        if sid not in scenes:
            ref = RefLabel(None, "scene not re-read")
        else:
            if sid not in labellers:
                labellers[sid] = ReferenceLabeller(scenes[sid], cfg.label, speed_source=speed_source)
            ref = labellers[sid].label(r["agent_id"], r["t"])
        c = counts.setdefault((r["source"], r["label"]), [0, 0])
        c[1] += 1
        if ref.label == r["label"]:
            c[0] += 1
        else:
            bad.append(Disagreement(r["source"], sid, r["agent_id"], r["t"], r["label"], ref.label, ref.details()))
    return {key: (a, n) for key, (a, n) in sorted(counts.items())}, bad


def agreement_table(counts: dict[tuple[str, str], tuple[int, int]]) -> str:
    """Markdown table: source × corpus label → agreement share (n)."""
    labels = ["merge", "pass", "yield", "block", "uncertain"]
    sources = sorted({s for s, _ in counts})
    out = ["| source | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for s in sources:
        cells = []
        for lab in labels:
            a, n = counts.get((s, lab), (0, 0))
            cells.append(f"{a / n:.2f} ({a}/{n})" if n else "—")
        out.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":  # python tests/reference_labeller.py CORPUS DATA [OUT.md]
    import os
    import sys
    from collections import Counter

    counts, bad = compare_corpus(sys.argv[1], sys.argv[2], speed_source=os.environ.get("REF_SPEED", "positions"))
    table = agreement_table(counts)
    kinds = Counter((d.source, d.corpus, d.reference) for d in bad)
    text = ["## Agreement (share of corpus-labelled windows the reference reproduces)", "", table, "",
            "## Disagreements by (source, corpus → reference)", ""]
    text += [f"- {s}: {c} → {r}: {n}" for (s, c, r), n in kinds.most_common()]
    text += ["", f"## Disagreements ({len(bad)}; first 30 per source)", ""]
    by_src: dict[str, list[Disagreement]] = {}
    for d in bad:
        by_src.setdefault(d.source, []).append(d)
    for s, ds in sorted(by_src.items()):
        text += [f"### {s}", ""] + [f"- {d.line()}" for d in ds[:30]] + [""]
    out_text = "\n".join(text) + "\n"
    print(out_text if len(sys.argv) < 4 else table)
    if len(sys.argv) >= 4:
        from pathlib import Path

        Path(sys.argv[3]).write_text(out_text)
