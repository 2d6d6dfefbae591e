"""An independent, deliberately simple reference implementation of the SPEC §3 labelling rule.

Written from SPEC §3 alone, to check the corpus labels (``tests/test_labels_reference.py``). It shares
nothing with the fast path (``intentgate.data.descriptors`` / ``labels`` / ``corpus``): it takes a
`Scene` from the readers (world-frame positions only), and for one agent at one time t

- recomputes the ego frame at every future step from the ego's own pose at that step;
- takes every speed from position differences (never the annotated velocity);
- decides lane membership against the map lane centre lines (the ego's lane and the lanes that
  continue it, joined by shared end points), or, where a scene has no map or the ego is on no lane,
  against a band of ± half a lane width around the ego's recorded path.

The rule (SPEC §3), with precedence merge, pass, yield, block, uncertain:

- ``merge``: the agent is outside the ego lane at t, is inside it for ``merge_dwell_s`` from some later
  step, its own lateral distance to *that* lane shrank at ``merge_lateral_rate`` or faster, its heading
  is within ``MERGE_HEADING_DEG`` of the ego's and it moves at ``min_speed`` or faster;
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

#: deg, a merging agent's heading must be within this of the ego's (SPEC §3: "within 45°").
MERGE_HEADING_DEG = 45.0
#: deg, a lane matches the ego only where its direction is within this of the ego heading.
EGO_LANE_HEADING_DEG = 45.0
#: m, the ego is on a lane when its distance to the centre line is at most half the width plus this.
EGO_LANE_MARGIN = 0.5
#: m, a lane continues another when its first point lies this close to the other's last point.
CONNECT_TOL = 1.0
#: m, how far along the lane graph (forward and backward) the ego lane is followed.
LANE_REACH = 120.0
#: m, lane width for the path band where the scene has no map (SPEC §3 KITTI: ±1.75 m band).
PATH_LANE_WIDTH = 3.5
#: m, how far along the ego's recorded path (each way) the path band reaches; extended straight.
PATH_REACH = 150.0
#: steps, half-window of the position difference that gives a speed (0.2 s each side at 10 Hz).
SPEED_HALF_STEPS = 2
#: m/s, "actually moving" where the label config names no minimum speed.
DEFAULT_MIN_SPEED = 0.5


def _cfg(cfg: Any, name: str, default: float) -> float:
    return float(getattr(cfg, name, default))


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
        a, b = self.pts[:-1], self.pts[1:]
        ab = b - a
        L2 = np.maximum((ab * ab).sum(1), 1e-12)
        u = np.clip(((p - a) * ab).sum(1) / L2, 0.0, 1.0)
        foot = a + u[:, None] * ab
        rel = p - foot
        d = np.hypot(rel[:, 0], rel[:, 1])
        d = np.where((ab * ab).sum(1) < 1e-12, np.inf, d)  # degenerate segments never match
        i = int(np.argmin(d))
        direction = ab[i] / math.sqrt(L2[i])
        side = float(direction[0] * rel[i, 1] - direction[1] * rel[i, 0])
        half = float((1 - u[i]) * self.half[i] + u[i] * self.half[i + 1])
        dist = float(d[i])
        return dist, (math.copysign(dist, side) if dist > 0 else 0.0), half, direction

    def length(self) -> float:
        return float(np.hypot(*np.diff(self.pts, axis=0).T).sum()) if len(self.pts) > 1 else 0.0

    def far_from(self, p: np.ndarray, margin: float) -> bool:
        """True when ``p`` is more than ``margin`` m outside the bounding box (a cheap pre-check)."""
        lo, hi = self.pts.min(0) - margin, self.pts.max(0) + margin
        return bool((p < lo).any() or (p > hi).any())


@dataclass
class EgoLane:
    """The ego lane at one step: a set of centre lines (map) or the ego-path band."""

    lines: list[Polyline]
    mode: str  # "map" or "path"

    def offset(self, p: np.ndarray) -> tuple[float, float]:
        """Signed lateral offset (m, + left) of ``p`` from the nearest centre line, and the half width."""
        best_d, best = math.inf, (math.inf, 0.0)
        for line in self.lines:
            d, off, half, _ = line.project(p)
            if d < best_d:
                best_d, best = d, (off, half)
        return best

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
    """

    def __init__(self, scene: Any, cfg: Any) -> None:
        self.scene = scene
        self.cfg = cfg
        self.dt = float(scene.t[1] - scene.t[0])
        self.H = int(round(cfg.horizon_s / self.dt))
        self.agents = {a.track_id: a for a in scene.agents}
        self.lanes = [Polyline(np.asarray(lane.centre, float), np.asarray(lane.width, float) / 2, lane.lane_id)
                      for lane in scene.lanes]
        self.lengths = [ln.length() for ln in self.lanes]
        self.successors, self.predecessors = self._connect()
        self._ego_lane_cache: dict[int, EgoLane] = {}
        self._path = self._ego_path()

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
            for j in np.flatnonzero(d <= CONNECT_TOL):
                if j != i:
                    succ[i].append(int(j))
                    pred[int(j)].append(i)
        return succ, pred

    def _ego_path(self) -> np.ndarray:
        """(n, 2) the ego's recorded positions, standstill repeats dropped."""
        ego = self.scene.ego
        pts: list[np.ndarray] = []
        for k in range(len(self.scene.t)):
            if ego.valid[k] and np.isfinite(ego.xy[k]).all():
                if not pts or np.hypot(*(ego.xy[k] - pts[-1])) > 0.05:
                    pts.append(np.asarray(ego.xy[k], float))
        return np.array(pts) if pts else np.zeros((0, 2))

    def _reach(self, start: int, graph: dict[int, list[int]]) -> list[int]:
        """Lanes reachable from ``start`` along ``graph`` within LANE_REACH metres (start excluded)."""
        out: list[int] = []
        frontier = [(start, 0.0)]
        seen = {start}
        while frontier:
            i, dist = frontier.pop()
            for j in graph[i]:
                if j in seen:
                    continue
                seen.add(j)
                out.append(j)
                d = dist + self.lengths[j]
                if d < LANE_REACH:
                    frontier.append((j, d))
        return out

    def ego_lane(self, k: int) -> EgoLane:
        """The ego lane at scene step ``k`` (cached)."""
        if k in self._ego_lane_cache:
            return self._ego_lane_cache[k]
        ego = self.scene.ego
        p, h = np.asarray(ego.xy[k], float), float(ego.heading[k])
        hv = np.array([math.cos(h), math.sin(h)])
        best, best_d = None, math.inf
        for i, ln in enumerate(self.lanes):
            if ln.far_from(p, 10.0):
                continue
            d, _, half, direction = ln.project(p)
            if d > half + EGO_LANE_MARGIN:
                continue
            if float(direction @ hv) < math.cos(math.radians(EGO_LANE_HEADING_DEG)):
                continue
            if d < best_d:
                best, best_d = i, d
        if best is not None:
            ids = [best] + self._reach(best, self.successors) + self._reach(best, self.predecessors)
            lane = EgoLane([self.lanes[i] for i in ids], "map")
        else:
            lane = EgoLane([self._path_band(k)], "path")
        self._ego_lane_cache[k] = lane
        return lane

    def _path_band(self, k: int) -> Polyline:
        """The ego's recorded path within PATH_REACH of its position at step ``k``, extended straight."""
        ego = self.scene.ego
        p0 = np.asarray(ego.xy[k], float)
        path = self._path
        h = float(ego.heading[k])
        if len(path) < 2:
            hv = np.array([math.cos(h), math.sin(h)])
            pts = np.array([p0 - PATH_REACH * hv, p0 + PATH_REACH * hv])
        else:
            s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
            i0 = int(np.argmin(np.hypot(*(path - p0).T)))
            keep = np.abs(s - s[i0]) <= PATH_REACH
            pts = path[keep]
            if len(pts) < 2:
                hv = np.array([math.cos(h), math.sin(h)])
                pts = np.array([p0 - PATH_REACH * hv, p0 + PATH_REACH * hv])
            else:
                d0 = (pts[0] - pts[min(1, len(pts) - 1)])
                d1 = (pts[-1] - pts[max(len(pts) - 2, 0)])
                d0 = d0 / max(np.hypot(*d0), 1e-9)
                d1 = d1 / max(np.hypot(*d1), 1e-9)
                pts = np.vstack([pts[0] + PATH_REACH * d0, pts, pts[-1] + PATH_REACH * d1])
        return Polyline(pts, np.full(len(pts), PATH_LANE_WIDTH / 2), "ego-path")

    def ego_frame(self, k: int, p: np.ndarray) -> tuple[float, float]:
        """World point → (x forward, y left) in the ego frame of step ``k``, m."""
        ego = self.scene.ego
        c, s = math.cos(ego.heading[k]), math.sin(ego.heading[k])
        d = np.asarray(p, float) - ego.xy[k]
        return float(c * d[0] + s * d[1]), float(-s * d[0] + c * d[1])

    def speed(self, track: Any, k: int) -> float:
        """m/s at step ``k`` from the positions ±SPEED_HALF_STEPS around it (one contiguous valid run)."""
        lo = hi = k
        T = len(self.scene.t)
        while lo > 0 and k - lo < SPEED_HALF_STEPS and track.valid[lo - 1]:
            lo -= 1
        while hi < T - 1 and hi - k < SPEED_HALF_STEPS and track.valid[hi + 1]:
            hi += 1
        if hi == lo:
            return 0.0
        return float(np.hypot(*(track.xy[hi] - track.xy[lo]))) / ((hi - lo) * self.dt)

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
        if np.mean(obs) < _cfg(cfg, "min_future_valid", 0.8):
            return RefLabel(None, "future mostly unobserved", {"observed": float(np.mean(obs))})
        ok = [s for s, o in zip(steps, obs, strict=True) if o]

        # per-step quantities, ego frame recomputed at each step
        in_lane = {s: self.ego_lane(s).contains(agent.xy[s]) for s in ok}
        x = {s: self.ego_frame(s, agent.xy[s])[0] for s in ok}
        gap = {s: float(np.hypot(*(agent.xy[s] - sc.ego.xy[s]))) for s in ok}
        v = {s: self.speed(agent, s) for s in ok}
        mode = self.ego_lane(k).mode
        tol = cfg.gap_tolerance
        q: dict[str, Any] = {"lane": mode, "in_lane_t": in_lane[k],
                             "x0": x[k], "xH": x[k + H], "v0": v[k], "vH": v[k + H],
                             "gap0": gap[k], "gapH": gap[k + H]}

        merge = self._merge(agent, k, ok, in_lane, v)
        q.update(merge[1])
        if merge[0]:
            return RefLabel("merge", "merge", q)
        s0 = math.copysign(1.0, x[k]) if x[k] != 0 else 0.0
        flips = s0 != 0 and any(math.copysign(1.0, x[s]) == -s0 and x[s] != 0 for s in ok)
        never_in = not any(in_lane.values())
        q["x_sign_change"], q["never_in_lane"] = flips, never_in
        if flips and never_in:
            return RefLabel("pass", "pass", q)
        drop = v[k] - v[k + H]
        q["dv"] = drop
        if drop >= cfg.yield_decel and gap[k + H] >= gap[k] - tol:
            return RefLabel("yield", "yield", q)
        dv_max = max(abs(v[s] - v[k]) for s in ok)
        q["dv_max"] = dv_max
        holds = all(in_lane[s] and x[s] > 0 for s in ok)
        q["holds_corridor"] = holds
        if holds and dv_max < cfg.block_dv and gap[k + H] <= gap[k] + tol:
            return RefLabel("block", "block", q)
        return RefLabel("uncertain", "uncertain", q)

    def _merge(self, agent: Any, k: int, ok: list[int], in_lane: dict[int, bool],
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
        target = self.ego_lane(entry)  # the lane it enters, measured at t and at entry
        off0, half0 = target.offset(agent.xy[k])
        off1, _ = target.offset(agent.xy[entry])
        rate = (abs(off0) - abs(off1)) / ((entry - k) * self.dt)
        ego_h = self.scene.ego.heading
        head = max(abs(wrap_deg(math.degrees(agent.heading[s] - ego_h[s]))) for s in (k, entry))
        moving = float(np.mean([v[s] for s in ok if s <= entry]))
        q.update({"lat0": off0, "lat_entry": off1, "lat_rate": rate, "heading_off": head, "mean_speed": moving,
                  "outside_target_at_t": abs(off0) > half0})
        holds = (abs(off0) > half0 and rate >= cfg.merge_lateral_rate and head <= MERGE_HEADING_DEG
                 and moving >= _cfg(cfg, "min_speed", DEFAULT_MIN_SPEED))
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


def compare_corpus(corpus_dir: Any, data_root: Any, cfg: Any = None,
                   sources: Any = None) -> tuple[dict[tuple[str, str], tuple[int, int]], list[Disagreement]]:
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
                labellers[sid] = ReferenceLabeller(scenes[sid], cfg.label)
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
    import sys
    from collections import Counter

    counts, bad = compare_corpus(sys.argv[1], sys.argv[2])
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
