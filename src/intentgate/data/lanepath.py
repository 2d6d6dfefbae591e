"""The ego lane as a world-anchored reference path, for the lane-relative labelling rule (SPEC §3).

A `LanePath` is a centre polyline with a width per point. Lateral positions measured against it
(`LanePath.frenet`) do not swing with road curvature or ego yaw the way an ego-frame band does, and an
agent's lateral offset from it changes only through the agent's own motion.

- With a map (ScenarioNet, Argoverse 2, CommonRoad lanelets) the ego lane at cycle k is the lane of the
  ego's heading-compatible nearest centre point, chained with its geometric successors and predecessors
  (`LabelConfig.lane_chain_gap`, `lane_chain_heading_deg`) up to `LabelConfig.lane_path_reach` metres;
  where a lane has several, the one the ego's recorded trajectory runs along is taken (else the
  straightest). Where the ego is on no lane at k, the ego lane is unknown.
- Without a map (KITTI) the ego lane is the ego's whole recorded path with the default lane width.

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

import numpy as np

from .config import CorpusConfig
from .scene import Scene, resample_polyline


@dataclass(frozen=True, slots=True)
class LanePath:
    """A lane centre polyline. Arrays: points (N, 2) m, widths (N,) m; N ≥ 2."""

    points: np.ndarray
    widths: np.ndarray

    @staticmethod
    def from_polyline(points: np.ndarray, widths: np.ndarray, extension: float) -> LanePath:
        """From a centre polyline (N ≥ 2 distinct points) with widths, extended straight by ``extension``
        m at both ends."""
        p = np.asarray(points, float)
        w = np.asarray(widths, float)
        keep = np.r_[True, np.hypot(*np.diff(p, axis=0).T) > 1e-6]
        p, w = p[keep], w[keep]
        if len(p) < 2:
            raise ValueError("a lane path needs two distinct points")
        d0 = (p[0] - p[1]) / max(float(np.hypot(*(p[0] - p[1]))), 1e-9)
        d1 = (p[-1] - p[-2]) / max(float(np.hypot(*(p[-1] - p[-2]))), 1e-9)
        p = np.vstack([p[0] + d0 * extension, p, p[-1] + d1 * extension])
        w = np.r_[w[0], w, w[-1]]
        return LanePath(p, w)

    def frenet(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Project world points onto the path (nearest segment).

        Args:
            xy: (M, 2) m, world frame.
        Returns:
            s (M,) m arc length of the foot point, d (M,) m signed lateral offset (+ left of the driving
            direction), half (M,) m half lane width at the foot, tangent (M,) rad direction of the path there.
        """
        q = np.asarray(xy, float).reshape(-1, 2)
        a, b = self.points[:-1], self.points[1:]
        seg = b - a
        ln = np.hypot(seg[:, 0], seg[:, 1])
        u = seg / ln[:, None]
        rel = q[:, None, :] - a[None, :, :]  # (M, S, 2)
        along = np.clip((rel * u[None]).sum(-1), 0.0, ln[None, :])
        foot = a[None] + along[..., None] * u[None]
        dist = np.hypot(*(q[:, None, :] - foot).transpose(2, 0, 1))
        j = dist.argmin(1)
        rows = np.arange(len(q))
        uj = u[j]
        r = q - a[j]
        d = uj[:, 0] * r[:, 1] - uj[:, 1] * r[:, 0]
        s0 = np.r_[0.0, np.cumsum(ln)]
        s = s0[j] + along[rows, j]
        frac = along[rows, j] / ln[j]
        half = ((1 - frac) * self.widths[j] + frac * self.widths[j + 1]) / 2
        return s, d, half, np.arctan2(uj[:, 1], uj[:, 0])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (deg) between two direction vectors."""
    c = float(np.dot(a, b) / max(float(np.hypot(*a) * np.hypot(*b)), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


class EgoLanePaths:
    """The ego-lane reference path of every cycle of one scene (cached per ego lane)."""

    def __init__(self, scene: Scene, cfg: CorpusConfig) -> None:
        from .descriptors import LaneIndex

        self.scene, self.cfg = scene, cfg
        self._cache: dict[int, LanePath] = {}
        ego = scene.ego
        ok = ego.valid & np.isfinite(ego.xy).all(1) & np.isfinite(ego.heading)
        self._ego_xy = ego.xy[ok]
        self.index = LaneIndex.build(scene)
        self.lane_at = np.full(len(scene.t), -1, int)  # (T,) index into scene.lanes, -1: no ego lane
        if self.index is not None and ok.any():
            dc = cfg.descriptors
            idx, dist = self.index.match(ego.xy[ok], ego.heading[ok], dc)
            on = dist <= self.index.widths[idx] / 2 + dc.offroad_margin
            self.lane_at[np.flatnonzero(ok)] = np.where(on, self.index.lane_of[idx], -1)
        self._no_map: LanePath | None = None

    def path(self, k: int) -> LanePath | None:
        """The ego lane at cycle ``k``; None where it is unknown (a map, but the ego is on no lane)."""
        if self.index is None:
            if self._no_map is None:
                self._no_map = self._ego_path()
            return self._no_map
        lane = int(self.lane_at[k])
        if lane < 0:
            return None
        if lane not in self._cache:
            self._cache[lane] = self._chain(lane)
        return self._cache[lane]

    def _ego_path(self) -> LanePath:
        sc, lc = self.cfg.scene, self.cfg.label
        p = resample_polyline(self._ego_xy, sc.lane_point_spacing) if len(self._ego_xy) else self._ego_xy
        if len(p) < 2 or float(np.hypot(*(p[-1] - p[0]))) < sc.lane_point_spacing:
            # a standing ego: its lane is the line through it along its heading
            ego = self.scene.ego
            k = int(np.flatnonzero(ego.valid)[0])
            h = float(ego.heading[k])
            c = ego.xy[k]
            p = np.vstack([c, c + np.array([math.cos(h), math.sin(h)])])
        return LanePath.from_polyline(p, np.full(len(p), sc.default_lane_width), lc.lane_path_extension)

    def _on_lane(self, lane: int) -> int:
        """How many ego trajectory points lie within half a lane width of lane ``lane``'s centre."""
        ln = self.scene.lanes[lane]
        if not len(self._ego_xy):
            return 0
        from scipy.spatial import cKDTree

        d, _ = cKDTree(ln.centre).query(self._ego_xy)
        return int((d <= float(np.median(ln.width)) / 2).sum())

    def _next(self, lane: int, forward: bool, visited: set[int]) -> int | None:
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
            if turn > lc.lane_chain_heading_deg:
                continue
            whole = (oc[-1] - oc[0]) if len(oc) > 1 else odir
            cands.append((-self._on_lane(m), _angle(dirn, whole), m))
        return min(cands)[2] if cands else None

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


__all__ = ["EgoLanePaths", "LanePath"]
