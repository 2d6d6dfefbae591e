"""Descriptor extraction from a `Scene` (docs/spec.md §2): ego-frame kinematics, lane assignment from the map,
interaction phase and t0, occlusion from validity, and π_pred from the core forecast (docs/spec.md §5).

`scene_features` computes every per-agent, per-cycle quantity once, vectorised; `describe` turns one
(agent, cycle) into the core `AgentDescriptor` / `EgoState` pair.

Lane assignment: every lane centre line is sampled every ``SceneConfig.lane_point_spacing`` m. The ego
and each agent are matched to the nearest heading-compatible centre point. The agent's lateral position
relative to the ego's lane is the cross product of (agent − ego-lane point) with the mean of the two
lane directions, which is exact for two points on one circular arc, so a car ahead in the ego lane on a
bend stays in the ego lane. Without a map (KITTI), lanes are lateral bands of the default width around
the ego.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from intentgate.forecast import forecast
from intentgate.types import LANES, RATE_WINDOW_S, AgentDescriptor, EgoState

from .config import CorpusConfig, DescriptorConfig
from .scene import Scene, Track, wrap_angle

LANE_EGO, LANE_LEFT, LANE_RIGHT, LANE_ONCOMING, LANE_OFFROAD, LANE_UNKNOWN = range(len(LANES))
PHASE_PRE, PHASE_DURING, PHASE_POST = 0, 1, 2


@dataclass(frozen=True, slots=True)
class LaneIndex:
    """Dense lane-centre points with a KD-tree."""

    points: np.ndarray  # (N, 2) float, m
    dirs: np.ndarray  # (N, 2) float, unit driving direction
    widths: np.ndarray  # (N,) float, m
    tree: Any  # scipy.spatial.cKDTree over points
    lane_of: np.ndarray  # (N,) int, index into Scene.lanes of the lane each point belongs to

    @staticmethod
    def build(scene: Scene) -> LaneIndex | None:
        if not scene.lanes:
            return None
        from scipy.spatial import cKDTree

        pts, dirs, wid, of = [], [], [], []
        for li, lane in enumerate(scene.lanes):
            c = lane.centre
            d = np.gradient(c, axis=0)
            n = np.hypot(d[:, 0], d[:, 1])
            ok = n > 1e-9
            pts.append(c[ok])
            dirs.append(d[ok] / n[ok, None])
            wid.append(lane.width[ok])
            of.append(np.full(int(ok.sum()), li))
        p = np.concatenate(pts)
        return LaneIndex(p, np.concatenate(dirs), np.concatenate(wid), cKDTree(p), np.concatenate(of))

    def match(self, xy: np.ndarray, heading: np.ndarray, cfg: DescriptorConfig) -> tuple[np.ndarray,
                                                                                       np.ndarray]:
        """Nearest heading-compatible lane point per query.

        Args:
            xy: (M, 2) m, finite; heading: (M,) rad.
        Returns:
            (M,) int point index, (M,) float distance to it (m).
        """
        k = min(cfg.lane_search_k, len(self.points))
        dist, idx = self.tree.query(xy, k=k)
        dist, idx = dist.reshape(len(xy), k), idx.reshape(len(xy), k)
        hv = np.stack([np.cos(heading), np.sin(heading)], -1)
        compat = (self.dirs[idx] * hv[:, None, :]).sum(-1) > math.cos(math.radians(cfg.lane_heading_tol_deg))
        first = np.where(compat.any(1), compat.argmax(1), 0)
        rows = np.arange(len(xy))
        return idx[rows, first], dist[rows, first]


@dataclass(frozen=True, slots=True)
class SceneFeatures:
    """Per-agent, per-cycle descriptors of one scene. Agent arrays are (A, T); ego arrays (T,)."""

    agent_ids: tuple[str, ...]  # (A,) ids of the described agents (kinds in DescriptorConfig.agent_kinds)
    lengths: np.ndarray  # (A,) m
    widths: np.ndarray  # (A,) m
    present: np.ndarray  # (A, T) bool, observed or held (occluded) at this cycle
    observed: np.ndarray  # (A, T) bool, observed at this cycle
    x: np.ndarray  # (A, T) m, ego frame, + ahead
    y: np.ndarray  # (A, T) m, ego frame, + left
    rng: np.ndarray  # (A, T) m, centre distance
    closing: np.ndarray  # (A, T) m/s, + = distance shrinking
    heading_offset: np.ndarray  # (A, T) deg, wrapped to (-180, 180]
    lateral_rate: np.ndarray  # (A, T) m/s, relative lateral velocity in the ego frame, + left
    lane: np.ndarray  # (A, T) int, index into LANES
    road_lat: np.ndarray  # (A, T) m, lateral position relative to the ego lane centre (+ left)
    speed: np.ndarray  # (A, T) m/s, agent speed
    history: np.ndarray  # (A, T) s, time since the agent's first observation
    phase: np.ndarray  # (A, T) int, PHASE_PRE / PHASE_DURING / PHASE_POST
    overlap: np.ndarray  # (A, T) bool, longitudinal extents overlap the ego's
    ego_valid: np.ndarray  # (T,) bool
    ego_speed: np.ndarray  # (T,) m/s
    ego_lane_offset: np.ndarray  # (T,) m, + left of the ego lane centre
    ego_lat_rate: np.ndarray  # (T,) m/s, lateral rate relative to the ego lane, + left
    ego_length: float  # m
    # v5 past-acceleration cues: finite differences over the past RATE_WINDOW_S (`rate_lag` steps), NaN = not known
    speed_rate: np.ndarray  # (A, T) m/s², change of `speed` over the window; NaN unless the agent was present
    #                         at the window start and its history at this cycle covers the window
    closing_rate: np.ndarray  # (A, T) m/s², change of `closing` over the window; NaN as speed_rate
    ego_accel: np.ndarray  # (T,) m/s², change of `ego_speed` over the window; NaN unless the ego is valid at both ends


def rate_lag(dt: float) -> int:
    """Steps of the v5 rate window: ``round(RATE_WINDOW_S / dt)``, at least one.

    >>> rate_lag(0.1)
    5
    """
    return max(1, int(round(RATE_WINDOW_S / dt)))


def past_rate(v: np.ndarray, ok_then: np.ndarray, ok_now: np.ndarray, dt: float) -> np.ndarray:
    """``(v[..., k] - v[..., k - lag]) / (lag * dt)`` along the last axis where ``k >= lag``, ``ok_then[..., k - lag]``
    and ``ok_now[..., k]``; NaN elsewhere (`rate_lag` steps)."""
    lag = rate_lag(dt)
    out = np.full(v.shape, np.nan)
    if v.shape[-1] > lag:
        ok = ok_then[..., :-lag] & ok_now[..., lag:]
        out[..., lag:] = np.where(ok, (v[..., lag:] - v[..., :-lag]) / (lag * dt), np.nan)
    return out


def held_state(tr: Track, dt: float, hold_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fill unobserved steps up to ``hold_s`` after the last observation by constant-velocity
    extrapolation (a tracker's held state). Returns xy (T, 2), heading (T,), velocity (T, 2), present."""
    xy, h, v = tr.xy.copy(), tr.heading.copy(), tr.velocity.copy()
    present = tr.valid.copy()
    last = -1
    max_hold = int(round(hold_s / dt))
    for k in range(len(present)):
        if tr.valid[k]:
            last = k
        elif last >= 0 and k - last <= max_hold:
            xy[k] = tr.xy[last] + tr.velocity[last] * (k - last) * dt
            h[k], v[k] = tr.heading[last], tr.velocity[last]
            present[k] = True
    return xy, h, v, present


def scene_features(scene: Scene, cfg: CorpusConfig) -> SceneFeatures:
    """Every agent descriptor of every cycle of ``scene``."""
    dc, dt = cfg.descriptors, cfg.scene.dt
    T = len(scene.t)
    ego = scene.ego
    ego_ok = ego.valid & np.isfinite(ego.xy).all(1) & np.isfinite(ego.heading)
    exy = np.where(ego_ok[:, None], ego.xy, 0.0)
    eh = np.where(ego_ok, ego.heading, 0.0)
    ev = np.where(ego_ok[:, None] & np.isfinite(ego.velocity), ego.velocity, 0.0)
    ce, se = np.cos(eh), np.sin(eh)
    index = LaneIndex.build(scene)
    # ego lane
    if index is not None:
        e_idx, e_dist = index.match(exy, eh, dc)
        e_c, e_d, e_w = index.points[e_idx], index.dirs[e_idx], index.widths[e_idx]
        e_on = e_dist <= e_w / 2 + dc.offroad_margin
        ego_off = e_d[:, 0] * (exy[:, 1] - e_c[:, 1]) - e_d[:, 1] * (exy[:, 0] - e_c[:, 0])
        ego_lat = e_d[:, 0] * ev[:, 1] - e_d[:, 1] * ev[:, 0]
        ego_off = np.where(e_on, ego_off, 0.0)
        ego_lat = np.where(e_on, ego_lat, -se * ev[:, 0] + ce * ev[:, 1])
    else:
        yaw_rate = np.abs(np.gradient(np.unwrap(eh), dt)) if T > 1 else np.zeros(T)
        e_on = yaw_rate <= dc.band_max_yaw_rate
        ego_off = np.zeros(T)
        ego_lat = -se * ev[:, 0] + ce * ev[:, 1]
    tracks = [a for a in scene.agents if a.kind in dc.agent_kinds]
    A = len(tracks)
    shape = (A, T)
    out = {k: np.zeros(shape) for k in ("x", "y", "rng", "closing", "heading_offset", "lateral_rate",
                                        "road_lat", "speed", "history")}
    lane = np.full(shape, LANE_UNKNOWN, dtype=np.int8)
    present = np.zeros(shape, bool)
    observed = np.zeros(shape, bool)
    for i, tr in enumerate(tracks):
        xy, h, v, pres = held_state(tr, dt, dc.hold_s)
        pres &= ego_ok
        present[i], observed[i] = pres, tr.valid & ego_ok
        xy0, h0 = np.where(pres[:, None], xy, 0.0), np.where(pres, h, 0.0)
        v0 = np.where(pres[:, None], v, 0.0)
        d = xy0 - exy
        x = ce * d[:, 0] + se * d[:, 1]
        y = -se * d[:, 0] + ce * d[:, 1]
        dv = v0 - ev
        rvx, rvy = ce * dv[:, 0] + se * dv[:, 1], -se * dv[:, 0] + ce * dv[:, 1]
        r = np.hypot(x, y)
        closing = np.where(r > 1e-6, -(x * rvx + y * rvy) / np.maximum(r, 1e-6), 0.0)
        hoff = np.degrees(wrap_angle(h0 - eh))
        out["x"][i], out["y"][i], out["rng"][i], out["closing"][i] = x, y, r, closing
        out["heading_offset"][i], out["lateral_rate"][i] = hoff, rvy
        out["speed"][i] = np.hypot(v0[:, 0], v0[:, 1])
        first = np.flatnonzero(tr.valid)
        if first.size:
            out["history"][i] = np.where(pres, np.maximum(0.0, scene.t - scene.t[first[0]]), 0.0)
        oncoming = np.abs(hoff) > dc.oncoming_heading_deg
        if index is not None:
            a_idx, a_dist = index.match(xy0, h0, dc)
            a_d, a_w = index.dirs[a_idx], index.widths[a_idx]
            m = a_d + e_d
            mn = np.hypot(m[:, 0], m[:, 1])
            m = np.where(mn[:, None] > 1e-6, m / np.maximum(mn, 1e-6)[:, None], e_d)
            rel = xy0 - e_c
            rl = m[:, 0] * rel[:, 1] - m[:, 1] * rel[:, 0]
            offroad = a_dist > a_w / 2 + dc.offroad_margin
            half = e_w / 2
        else:  # lateral bands around the ego; undefined while the ego turns
            rl = y
            half = np.full(T, cfg.scene.default_lane_width / 2)
            offroad = np.abs(y) > dc.band_offroad_lanes * cfg.scene.default_lane_width
        code = np.where(rl > half, LANE_LEFT, np.where(rl < -half, LANE_RIGHT, LANE_EGO))
        code = np.where(oncoming, LANE_ONCOMING, code)
        code = np.where(offroad, LANE_OFFROAD, code)
        code = np.where(e_on, code, LANE_UNKNOWN)
        lane[i] = np.where(pres, code, LANE_UNKNOWN)
        out["road_lat"][i] = rl
    lengths = np.array([t.length for t in tracks])
    widths = np.array([t.width for t in tracks])
    overlap = present & (np.abs(out["x"]) < (lengths[:, None] + ego.length) / 2)
    phase = np.full(shape, PHASE_PRE, dtype=np.int8)
    post_steps = int(round(dc.post_window_s / dt))
    for i in range(A):
        last_end = -10**9
        for k in range(T):
            if overlap[i, k]:
                phase[i, k] = PHASE_DURING
                continue
            if k > 0 and overlap[i, k - 1]:
                last_end = k  # t0: the extents stop overlapping (the rear edge clears the ego plane)
            if k - last_end < post_steps:
                phase[i, k] = PHASE_POST
    ego_speed = np.hypot(ev[:, 0], ev[:, 1])
    covered = out["history"] >= RATE_WINDOW_S - 1e-9  # the track's own history spans the rate window
    return SceneFeatures(tuple(t.track_id for t in tracks), lengths, widths, present, observed,
                         out["x"], out["y"], out["rng"], out["closing"], out["heading_offset"],
                         out["lateral_rate"], lane, out["road_lat"], out["speed"], out["history"], phase,
                         overlap, ego_ok, ego_speed, ego_off, ego_lat, ego.length,
                         past_rate(out["speed"], present, covered, dt),
                         past_rate(out["closing"], present, covered, dt),
                         past_rate(ego_speed, ego_ok, ego_ok, dt))


def _known(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def describe(f: SceneFeatures, i: int, k: int, cfg: CorpusConfig) -> tuple[AgentDescriptor, EgoState, str]:
    """Core records for agent ``i`` at cycle ``k`` plus its π_pred (docs/spec.md §5)."""
    from intentgate.types import PHASES

    agent = AgentDescriptor(
        agent_id=f.agent_ids[i], x=float(f.x[i, k]), y=float(f.y[i, k]), closing_speed=float(f.closing[i, k]),
        heading_offset=float(f.heading_offset[i, k]), lane=LANES[int(f.lane[i, k])],
        occluded=not bool(f.observed[i, k]), phase=PHASES[int(f.phase[i, k])], length=float(f.lengths[i]),
        width=float(f.widths[i]), history_s=float(f.history[i, k]), lateral_rate=float(f.lateral_rate[i, k]),
        speed_rate=_known(f.speed_rate[i, k]), closing_rate=_known(f.closing_rate[i, k]))
    ego = EgoState(float(f.ego_speed[k]), float(f.ego_lane_offset[k]), float(f.ego_lat_rate[k]),
                   accel=_known(f.ego_accel[k]))
    return agent, ego, forecast(agent, ego, cfg.descriptors.forecast)
