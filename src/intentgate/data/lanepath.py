"""The ego lane as a world-anchored reference path, for the lane-relative labelling rule (docs/spec.md §3).

A `LanePath` is a centre polyline with a width per point. Lateral positions measured against it
(`LanePath.frenet`) do not swing with road curvature or ego yaw the way an ego-frame band does, and an
agent's lateral offset from it changes only through the agent's own motion.

- With a map (ScenarioNet, Argoverse 2, CommonRoad lanelets) the ego lane at cycle k is the
  heading-compatible lane whose centre line is nearest to the ego (`EgoLanePaths._match_ego`; lanes the
  ego's recorded positions lie on first), chained with its geometric successors and predecessors
  (`LabelConfig.lane_chain_gap`, `lane_chain_heading_deg`; no map connectivity is read, so maps without
  it chain the same way) up to `LabelConfig.lane_path_reach` metres. Only lanes the ego's recorded
  positions lie on are chained (`EgoLanePaths.carries_ego`, `LabelConfig.lane_chain_min_share`): a
  lay-by, a fork branch or a cross street the ego never enters is not; where a lane has several, the one
  the ego's recorded path runs along most is taken (else the smallest turn at the joint).
- Without a map (KITTI), or where the ego is on no lane at k, the ego lane is the ego's recorded path
  (positions, standstill repeats dropped) within `LabelConfig.lane_path_reach` metres along it of the
  ego's position at k, with the default lane width.

Both ends are extended by straight lines (`LabelConfig.lane_path_extension`) so every point has a
lateral offset.

>>> p = LanePath.from_polyline(np.c_[np.arange(0.0, 50.0), np.zeros(50)], np.full(50, 3.6), 10.0)
>>> s, d, half, tangent = p.frenet(np.array([[10.0, 2.0], [70.0, -1.0]]))
>>> [round(float(v), 2) for v in d], float(half[0])
([2.0, -1.0], 1.8)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import CorpusConfig
from .scene import Scene


@dataclass(frozen=True, slots=True)
class LanePath:
    """A lane centre polyline. Arrays: points (N, 2) m, widths (N,) m, s (N,) m arc length; N ≥ 2."""

    points: np.ndarray
    widths: np.ndarray
    s: np.ndarray

    @staticmethod
    def from_polyline(points: np.ndarray, widths: np.ndarray, extension: float, spacing: float = 1.0) -> LanePath:
        """From a centre polyline (N ≥ 2 distinct points) with widths, extended straight by ``extension``
        m at both ends (points every ``spacing`` m on the extensions)."""
        p = np.asarray(points, float)
        w = np.asarray(widths, float)
        keep = np.r_[True, np.hypot(*np.diff(p, axis=0).T) > 1e-6]
        p, w = p[keep], w[keep]
        if len(p) < 2:
            raise ValueError("a lane path needs two distinct points")
        d0 = (p[0] - p[1]) / max(float(np.hypot(*(p[0] - p[1]))), 1e-9)
        d1 = (p[-1] - p[-2]) / max(float(np.hypot(*(p[-1] - p[-2]))), 1e-9)
        steps = np.arange(1, int(np.ceil(extension / spacing)) + 1) * (extension / np.ceil(extension / spacing))
        head = p[0] + steps[::-1, None] * d0
        tail = p[-1] + steps[:, None] * d1
        p = np.vstack([head, p, tail])
        w = np.r_[np.full(len(head), w[0]), w, np.full(len(tail), w[-1])]
        return LanePath(p, w, np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))])

    def frenet(self, xy: np.ndarray, tree: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Project world points onto the path (nearest segment among those next to the nearest points).

        Args:
            xy: (M, 2) m, world frame.
            tree: optional ``scipy.spatial.cKDTree`` over ``points`` (finds the nearest points faster; same
                result).
        Returns:
            s (M,) m arc length of the foot point, d (M,) m signed lateral offset (+ left of the driving
            direction), half (M,) m half lane width at the foot, tangent (M,) rad direction of the path there.
        """
        q = np.asarray(xy, float).reshape(-1, 2)
        n_seg = len(self.points) - 1
        kk = min(4, len(self.points))
        if tree is not None:
            near = np.asarray(tree.query(q, k=kk)[1]).reshape(len(q), kk)
        else:
            d2 = ((q[:, None, :] - self.points[None]) ** 2).sum(-1)
            near = np.argpartition(d2, kk - 1, axis=1)[:, :kk]
        cand = np.clip(np.concatenate([near - 1, near], axis=1), 0, n_seg - 1)  # (M, C) segment ids
        a, b = self.points[cand], self.points[cand + 1]
        seg = b - a
        ln = np.maximum(np.hypot(seg[..., 0], seg[..., 1]), 1e-12)
        u = seg / ln[..., None]
        rel = q[:, None, :] - a
        along = np.clip((rel * u).sum(-1), 0.0, ln)
        foot = a + along[..., None] * u
        dist = np.hypot(*(q[:, None, :] - foot).transpose(2, 0, 1))
        c = dist.argmin(1)
        rows = np.arange(len(q))
        j = cand[rows, c]
        uj, lj, aj = u[rows, c], ln[rows, c], along[rows, c]
        r = q - self.points[j]
        d = uj[:, 0] * r[:, 1] - uj[:, 1] * r[:, 0]
        frac = aj / lj
        half = ((1 - frac) * self.widths[j] + frac * self.widths[j + 1]) / 2
        return self.s[j] + aj, d, half, np.arctan2(uj[:, 1], uj[:, 0])


def project(centre: np.ndarray, half: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                         np.ndarray]:
    """Exact nearest-segment projection of points onto one polyline.

    Args:
        centre: (N, 2) m, N ≥ 2; half: (N,) m half widths; q: (M, 2) m.
    Returns:
        distance (M,) m, signed lateral offset (M,) m (+ left), half width at the foot (M,) m, unit
        direction of the segment (M, 2).
    """
    a, b = centre[:-1], centre[1:]
    ab = b - a
    l2 = (ab * ab).sum(1)
    live = l2 > 1e-12
    a, ab, l2, ha, hb = a[live], ab[live], l2[live], half[:-1][live], half[1:][live]
    u = np.clip(((q[:, None, :] - a[None]) * ab[None]).sum(-1) / l2[None], 0.0, 1.0)  # (M, S)
    rel = q[:, None, :] - (a[None] + u[..., None] * ab[None])
    dist = np.hypot(rel[..., 0], rel[..., 1])
    j = dist.argmin(1)
    rows = np.arange(len(q))
    dirn = ab[j] / np.sqrt(l2[j])[:, None]
    r = rel[rows, j]
    side = dirn[:, 0] * r[:, 1] - dirn[:, 1] * r[:, 0]
    uj = u[rows, j]
    return dist[rows, j], np.copysign(dist[rows, j], side), (1 - uj) * ha[j] + uj * hb[j], dirn


def within(centre: np.ndarray, half: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) bool each: point inside the lane (|offset| <= half width at the foot) and foot inside the centre
    line's extent (not before its first or beyond its last point)."""
    a, ab = centre[:-1], np.diff(centre, axis=0)
    l2 = np.maximum((ab * ab).sum(1), 1e-12)
    u_raw = ((q[:, None, :] - a[None]) * ab[None]).sum(-1) / l2[None]  # (M, S)
    u = np.clip(u_raw, 0.0, 1.0)
    rel = q[:, None, :] - (a[None] + u[..., None] * ab[None])
    dist = np.hypot(rel[..., 0], rel[..., 1])
    j = dist.argmin(1)
    rows = np.arange(len(q))
    uj, ur = u[rows, j], u_raw[rows, j]
    hw = (1 - uj) * half[:-1][j] + uj * half[1:][j]
    interior = ~(((j == 0) & (ur < 0.0)) | ((j == len(ab) - 1) & (ur > 1.0)))
    return dist[rows, j] <= hw, interior


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (deg) between two direction vectors."""
    c = float(np.dot(a, b) / max(float(np.hypot(*a) * np.hypot(*b)), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


class EgoLanePaths:
    """The ego-lane reference path of every cycle of one scene (cached per ego lane / cycle)."""

    def __init__(self, scene: Scene, cfg: CorpusConfig) -> None:
        self.scene, self.cfg = scene, cfg
        self._cache: dict[int, LanePath] = {}
        self._trees: dict[int, Any] = {}  # key → cKDTree over the path's points
        self._track_memo: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        ego = scene.ego
        ok = ego.valid & np.isfinite(ego.xy).all(1) & np.isfinite(ego.heading)
        self._ego_xy = ego.xy[ok]
        self._hits: dict[int, int] = {}
        self._carries: dict[int, bool] = {}
        # the ego's recorded path: valid positions, standstill repeats (< 5 cm) dropped, arc length per cycle
        pts: list[np.ndarray] = []
        self._arc_at = np.zeros(len(scene.t))  # (T,) m, arc length of the ego's last path point up to k
        arc = 0.0
        for k in range(len(scene.t)):
            if ok[k] and (not pts or float(np.hypot(*(ego.xy[k] - pts[-1]))) > 0.05):
                if pts:
                    arc += float(np.hypot(*(ego.xy[k] - pts[-1])))
                pts.append(np.asarray(ego.xy[k], float))
            self._arc_at[k] = arc
        self._path_xy = np.array(pts) if pts else np.zeros((0, 2))
        self._path_s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(self._path_xy, axis=0).T))] if pts else np.zeros(0)
        # (T,) index into scene.lanes of the ego's lane, -1: on no lane (or no map)
        self.lane_at = self._match_ego(ok) if scene.lanes else np.full(len(scene.t), -1, int)

    def key(self, k: int) -> int:
        """Identity of the ego lane at cycle ``k``: its index in ``Scene.lanes``, or -1 - k for the ego's
        recorded path around cycle k (no map, or the ego on no lane)."""
        lane = int(self.lane_at[k])
        return lane if lane >= 0 else -1 - k

    def path(self, k: int) -> LanePath:
        """The ego lane at cycle ``k``: the chained map lane under the ego, else the ego's recorded path
        within ``lane_path_reach`` m (along it) of its position at k."""
        key = self.key(k)
        if key not in self._cache:
            self._cache[key] = self._chain(key) if key >= 0 else self._ego_path(k)
        return self._cache[key]

    def offsets(self, k: int, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M,) lateral offsets (m, + left) and half widths (m) of world points ``xy`` (M, 2) from the ego
        lane of cycle ``k``; NaN where a point is not finite."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        ok = np.isfinite(xy).all(1)
        lat, half = np.full(len(xy), np.nan), np.full(len(xy), np.nan)
        if ok.any():
            key = self.key(k)
            path = self.path(k)
            if key not in self._trees:
                from scipy.spatial import cKDTree

                self._trees[key] = cKDTree(path.points)
            _, lat[ok], half[ok], _ = path.frenet(xy[ok], self._trees[key])
        return lat, half

    def track_offsets(self, k: int, token: str, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`offsets` of a whole track's positions ``xy`` (T, 2) from the ego lane of cycle ``k``, computed once
        per (``token``, ego lane) and reused by every window of that track on the same lane (each point's
        projection does not depend on the others, so the values are those of `offsets`)."""
        key = self.key(k)
        if key < 0:  # the recorded path around k: its own lane, not shared with other cycles
            return self.offsets(k, xy)
        if (token, key) not in self._track_memo:
            self._track_memo[(token, key)] = self.offsets(k, xy)
        return self._track_memo[(token, key)]

    def _ego_path(self, k: int) -> LanePath:
        sc, lc = self.cfg.scene, self.cfg.label
        p = self._path_xy
        if len(p) >= 2:
            p = p[np.abs(self._path_s - self._arc_at[k]) <= lc.lane_path_reach]
        if len(p) < 2 or float(np.hypot(*(p[-1] - p[0]))) < 1.0:
            # a standing ego: its lane is the line through it along its heading
            ego = self.scene.ego
            j = k if ego.valid[k] else int(np.flatnonzero(ego.valid)[0])
            h = float(ego.heading[j])
            c = ego.xy[j]
            p = np.vstack([c, c + np.array([math.cos(h), math.sin(h)])])
        return LanePath.from_polyline(p, np.full(len(p), sc.default_lane_width), lc.lane_path_extension,
                                      sc.lane_point_spacing)

    def _on_lane(self, lane: int) -> int:
        """How many of the ego's recorded path points lie inside lane ``lane`` (|offset| ≤ half width)."""
        if lane not in self._hits:
            ln = self.scene.lanes[lane]
            p = self._path_xy
            near = p[((p >= ln.centre.min(0) - 5.0) & (p <= ln.centre.max(0) + 5.0)).all(1)] if len(p) else p
            if len(near) == 0:
                self._hits[lane] = 0
            else:
                _, d, half, _ = project(ln.centre, ln.width / 2, near)
                self._hits[lane] = int((np.abs(d) <= half).sum())
        return self._hits[lane]

    def carries_ego(self, lane: int) -> bool:
        """Whether the ego's recorded positions lie on lane ``lane``: of the ego's path points whose foot on
        the lane's centre line falls inside its extent (not beyond an end), at least one and at least
        ``LabelConfig.lane_chain_min_share`` lie inside the lane (|offset| <= half width)."""
        if lane not in self._carries:
            ln = self.scene.lanes[lane]
            p = self._path_xy
            near = p[((p >= ln.centre.min(0) - 5.0) & (p <= ln.centre.max(0) + 5.0)).all(1)] if len(p) else p
            ok = False
            if len(near) and len(ln.centre) >= 2:
                inside, interior = within(ln.centre, ln.width / 2, near)
                n_in = int((inside & interior).sum())
                ok = n_in >= 1 and n_in >= self.cfg.label.lane_chain_min_share * int(interior.sum())
            self._carries[lane] = ok
        return self._carries[lane]

    def _next(self, lane: int, forward: bool, visited: set[int]) -> int | None:
        """The lane that continues ``lane`` forward (successor) or backward (predecessor): its end point
        within ``lane_chain_gap``, turn at the joint within ``lane_chain_heading_deg``; at a fork the one
        the ego's recorded path runs along most, then the smallest turn, then the lowest index."""
        lc = self.cfg.label
        lanes = self.scene.lanes
        c = lanes[lane].centre
        if forward:
            end, dirn = c[-1], c[-1] - c[-2]
        else:
            end, dirn = c[0], c[1] - c[0]
        cands = []
        for m, other in enumerate(lanes):
            if m in visited:
                continue
            oc = other.centre
            start, odir = (oc[0], oc[1] - oc[0]) if forward else (oc[-1], oc[-1] - oc[-2])
            if float(np.hypot(*(start - end))) > lc.lane_chain_gap:
                continue
            turn = _angle(dirn, odir)
            if turn > lc.lane_chain_heading_deg or not self.carries_ego(m):
                continue
            cands.append((-self._on_lane(m), turn, m))
        return min(cands)[2] if cands else None

    def _match_ego(self, ok: np.ndarray) -> np.ndarray:
        """(T,) index of the ego's lane per cycle (-1: none): the lane whose centre line is nearest to the
        ego among those whose direction there is within ``DescriptorConfig.lane_heading_tol_deg`` of the
        ego heading, if that distance is at most half the lane width + ``DescriptorConfig.offroad_margin``;
        lanes that carry the ego (`carries_ego`) before those that do not."""
        dc = self.cfg.descriptors
        ego, lanes = self.scene.ego, self.scene.lanes
        out = np.full(len(self.scene.t), -1, int)
        lo = np.array([ln.centre.min(0) for ln in lanes])
        hi = np.array([ln.centre.max(0) for ln in lanes])
        reach = np.array([float(ln.width.max()) / 2 + dc.offroad_margin for ln in lanes])
        cos_tol = math.cos(math.radians(dc.lane_heading_tol_deg))
        for k in np.flatnonzero(ok):
            q = ego.xy[k]
            hv = np.array([math.cos(ego.heading[k]), math.sin(ego.heading[k])])
            cand = np.flatnonzero(((q >= lo - reach[:, None]) & (q <= hi + reach[:, None])).all(1))
            best, best_key = -1, (True, math.inf)
            for m in cand:
                dist, _, half, u = project(lanes[m].centre, lanes[m].width / 2, q[None])
                if dist[0] > half[0] + dc.offroad_margin or float(u[0] @ hv) < cos_tol:
                    continue
                key = (not self.carries_ego(int(m)), float(dist[0]))
                if key < best_key:
                    best, best_key = int(m), key
            out[k] = best
        return out

    def _chain(self, lane: int) -> LanePath:
        lc = self.cfg.label
        lanes = self.scene.lanes
        visited = {lane}

        def length(c: np.ndarray) -> float:
            return float(np.hypot(*np.diff(c, axis=0).T).sum())

        seq = [lane]
        ahead = 0.0
        cur = lane
        while ahead < lc.lane_path_reach:
            nxt = self._next(cur, True, visited)
            if nxt is None:
                break
            visited.add(nxt)
            seq.append(nxt)
            ahead += length(lanes[nxt].centre)
            cur = nxt
        behind = 0.0
        cur = lane
        while behind < lc.lane_path_reach:
            prv = self._next(cur, False, visited)
            if prv is None:
                break
            visited.add(prv)
            seq.insert(0, prv)
            behind += length(lanes[prv].centre)
            cur = prv
        pts = np.vstack([lanes[m].centre for m in seq])
        wid = np.concatenate([lanes[m].width for m in seq])
        keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]
        return LanePath.from_polyline(pts[keep], wid[keep], lc.lane_path_extension)


__all__ = ["EgoLanePaths", "LanePath", "project"]
