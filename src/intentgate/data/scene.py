"""The unified scene model every reader produces, resampled onto the 10 Hz cycle grid.

A `Scene` holds the ego `Track`, the agent tracks, the lane geometry (centre lines with widths and the
kinds of their boundary lines) and the road lines, all in one world frame (m, right-handed, x east or
the source's x). `resample_track` puts any source rate onto the grid; `to_ego_frame` converts world
points into the ego frame of one cycle (x forward, y left).

>>> import numpy as np
>>> t = np.arange(0.0, 1.0, 0.25)
>>> tr = resample_track("a", "vehicle", t, np.c_[t * 10, t * 0], np.zeros(4), None,
...                     np.ones(4, bool), 4.5, 1.8, np.arange(0.0, 0.8, 0.1), SceneConfig())
>>> [round(float(v), 2) for v in tr.xy[:3, 0]]
[0.0, 1.0, 2.0]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .config import SceneConfig

#: Kinds an agent track can have; readers map their raw type strings onto these.
KINDS: tuple[str, ...] = ("vehicle", "pedestrian", "cyclist", "static", "other")
#: Road-line kinds: "<style>_<colour>", style in solid/broken/double/edge/none, colour white/yellow/unknown.
LINE_STYLES: tuple[str, ...] = ("solid", "broken", "double", "edge", "none", "unknown")
LINE_COLOURS: tuple[str, ...] = ("white", "yellow", "unknown")


@dataclass(frozen=True, slots=True)
class Track:
    """One object on the cycle grid. Arrays have length T = len(Scene.t)."""

    track_id: str  # source track id
    kind: str  # one of KINDS
    xy: np.ndarray  # (T, 2) float, m, world position of the box centre (NaN where invalid)
    heading: np.ndarray  # (T,) float, rad, world yaw
    velocity: np.ndarray  # (T, 2) float, m/s, world velocity
    valid: np.ndarray  # (T,) bool, observed at this step
    length: float  # m
    width: float  # m
    velocity_repaired: int = 0  # steps whose annotated velocity the positions contradicted (replaced)

    def speed(self) -> np.ndarray:
        """(T,) float, m/s."""
        return np.hypot(self.velocity[:, 0], self.velocity[:, 1])


@dataclass(frozen=True, slots=True)
class Lane:
    """A lane centre line with its width and boundary kinds."""

    lane_id: str
    centre: np.ndarray  # (N, 2) float, m, world frame, in driving direction
    width: np.ndarray  # (N,) float, m
    left_line: str = "unknown_unknown"  # kind of the left boundary (see LINE_STYLES / LINE_COLOURS)
    right_line: str = "unknown_unknown"


@dataclass(frozen=True, slots=True)
class RoadLine:
    """A painted line or road edge."""

    line_id: str
    polyline: np.ndarray  # (N, 2) float, m
    kind: str  # "<style>_<colour>"


@dataclass(frozen=True, slots=True)
class Scene:
    """One recorded scene on the cycle grid."""

    source: str  # e.g. "scenarionet-nuscenes"
    scene_id: str  # globally unique, prefixed by the source
    path: str  # file or folder it was read from (for reports)
    t: np.ndarray  # (T,) float, s since scene start, step SceneConfig.dt
    ego: Track
    agents: tuple[Track, ...]
    lanes: tuple[Lane, ...] = ()
    lines: tuple[RoadLine, ...] = ()
    issues: tuple[str, ...] = field(default_factory=tuple)  # non-fatal problems met while reading
    library_warnings: int = 0  # known, harmless notices of a reader's library, silenced and counted
    pseudo_ego: bool = False  # the ego is a logged vehicle chosen by a reader (no ego in the source)
    lane_width_fallbacks: int = 0  # lanes whose map width left the plausible range somewhere (`bound_lane_width`)

    @property
    def has_map(self) -> bool:
        return len(self.lanes) > 0


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians to (-π, π]."""
    return -((-np.asarray(a) + math.pi) % (2 * math.pi) - math.pi)


def grid(duration: float, cfg: SceneConfig) -> np.ndarray:
    """(T,) cycle times 0, dt, … ≤ duration."""
    n = int(math.floor(duration / cfg.dt + 1e-6)) + 1
    return np.round(np.arange(n) * cfg.dt, 6)


def derive_velocity(xy: np.ndarray, valid: np.ndarray, dt: float, half: int,
                    undefined: float = 0.0) -> np.ndarray:
    """(T, 2) central-difference velocity over ±half steps inside runs of valid steps.

    Single-step runs (no difference possible) get ``undefined`` (0 by default, NaN to mark them)."""
    T = len(xy)
    v = np.full((T, 2), np.nan)
    valid = np.asarray(valid, bool)
    if T == 0:
        return v
    idx = np.arange(T)
    # run id: steps of one contiguous valid run share it; each step's run starts / ends here
    run = np.cumsum(np.r_[True, valid[1:] != valid[:-1]]) - 1
    starts = np.flatnonzero(np.r_[True, valid[1:] != valid[:-1]])
    ends = np.r_[starts[1:] - 1, T - 1]
    k = idx[valid]
    lo = np.maximum(k - half, starts[run[k]])
    hi = np.minimum(k + half, ends[run[k]])
    ok = hi > lo
    k, lo, hi = k[ok], lo[ok], hi[ok]
    v[k] = (xy[hi] - xy[lo]) / ((hi - lo) * dt)[:, None]
    v[valid & np.isnan(v[:, 0])] = undefined
    return v


def position_speed(tr: Track, cfg: SceneConfig) -> np.ndarray:
    """(T,) m/s speed of a track from its positions: the central difference over
    ±``cfg.velocity_check_half_window`` steps inside runs of valid steps (one-sided at run ends, 0 for a
    single valid step, NaN where invalid). The labelling rule reads speeds from here (docs/spec.md §3)."""
    v = derive_velocity(tr.xy, tr.valid, cfg.dt, cfg.velocity_check_half_window)
    return np.where(tr.valid, np.hypot(v[:, 0], v[:, 1]), np.nan)


def validate_velocity(xy: np.ndarray, velocity: np.ndarray, valid: np.ndarray,
                      cfg: SceneConfig) -> tuple[np.ndarray, int]:
    """Replace annotated velocities the positions contradict.

    Args:
        xy: (T, 2) m on the cycle grid; velocity: (T, 2) m/s annotated; valid: (T,) bool.
    Returns:
        (T, 2) m/s velocity where every valid step whose annotation differs from the central-difference
        velocity of the positions by more than ``cfg.velocity_check_tol`` (vector norm) carries the
        position-derived value instead, and the number of such steps.

    >>> xy = np.c_[np.arange(6.0), np.zeros(6)] * 1.0   # 10 m/s at dt 0.1
    >>> v = np.c_[np.r_[np.full(5, 10.0), 0.0], np.zeros(6)]  # the last sample says "stopped"
    >>> out, n = validate_velocity(xy, v, np.ones(6, bool), SceneConfig())
    >>> n, round(float(out[-1, 0]), 1)
    (1, 10.0)
    """
    pos_v = derive_velocity(xy, valid, cfg.dt, cfg.velocity_check_half_window, undefined=np.nan)
    known = valid & np.isfinite(pos_v).all(1) & np.isfinite(velocity).all(1)
    err = np.full(len(xy), 0.0)
    err[known] = np.hypot(*(velocity[known] - pos_v[known]).T)
    bad = known & (err > cfg.velocity_check_tol)
    out = velocity.copy()
    out[bad] = pos_v[bad]
    return out, int(bad.sum())


def resample_track(track_id: str, kind: str, t_src: np.ndarray, xy: np.ndarray, heading: np.ndarray,
                   velocity: np.ndarray | None, valid: np.ndarray, length: float, width: float,
                   t_grid: np.ndarray, cfg: SceneConfig) -> Track:
    """Resample one source track onto ``t_grid`` (linear in position, unwrapped heading).

    Args:
        t_src: (n,) s, source timestamps (need not be uniform).
        xy: (n, 2) m; heading: (n,) rad; velocity: (n, 2) m/s or None (derived from positions);
        valid: (n,) bool, source validity; NaN samples are treated as invalid.

    An annotated velocity is checked against the resampled positions (`validate_velocity`); the steps
    it replaced are counted in ``Track.velocity_repaired``.
    """
    t_src = np.asarray(t_src, float)
    xy = np.asarray(xy, float)[:, :2]
    heading = np.asarray(heading, float)
    ok = np.asarray(valid, bool) & np.isfinite(xy).all(1) & np.isfinite(heading) & np.isfinite(t_src)
    if velocity is not None:
        velocity = np.asarray(velocity, float)[:, :2]
        ok &= np.isfinite(velocity).all(1)
    T = len(t_grid)
    out_xy = np.full((T, 2), np.nan)
    out_h = np.full(T, np.nan)
    out_v = np.full((T, 2), np.nan)
    out_ok = np.zeros(T, bool)
    if ok.sum() >= 1:
        ts, order = np.unique(t_src[ok], return_index=True)
        pxy, ph = xy[ok][order], np.unwrap(heading[ok][order])
        pv = velocity[ok][order] if velocity is not None else None
        j = np.searchsorted(ts, t_grid)  # ts[j-1] < t <= ts[j]
        tol = cfg.dt * 0.25
        n = len(ts)
        jc, jp = np.minimum(j, n - 1), np.maximum(j - 1, 0)
        at_j = (j < n) & (np.abs(ts[jc] - t_grid) <= tol)  # a source sample on the grid step (first choice)
        at_prev = ~at_j & (j > 0) & (np.abs(ts[jp] - t_grid) <= tol)
        between = ~at_j & ~at_prev & (j > 0) & (j < n) & (ts[jc] - ts[jp] <= cfg.max_interp_gap_s)
        a = np.where(at_j, jc, jp)
        b = np.where(between, jc, a)
        out_ok = at_j | at_prev | between
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(between, (t_grid - ts[a]) / np.where(between, ts[b] - ts[a], 1.0), 0.0)
        k = np.flatnonzero(out_ok)
        a, b, wk = a[k], b[k], w[k]
        out_xy[k] = (1 - wk)[:, None] * pxy[a] + wk[:, None] * pxy[b]
        out_h[k] = (1 - wk) * ph[a] + wk * ph[b]
        if pv is not None:
            out_v[k] = (1 - wk)[:, None] * pv[a] + wk[:, None] * pv[b]
    repaired = 0
    if velocity is None:
        out_v = derive_velocity(out_xy, out_ok, cfg.dt, cfg.velocity_half_window)
    else:
        out_v, repaired = validate_velocity(out_xy, out_v, out_ok, cfg)
    out_h = np.where(out_ok, wrap_angle(out_h), np.nan)
    return Track(track_id, kind, out_xy, out_h, out_v, out_ok, float(length), float(width), repaired)


def to_ego_frame(scene: Scene, k: int, xy: np.ndarray) -> np.ndarray:
    """World points (…, 2) → ego frame of cycle ``k`` (x forward, y left), m."""
    c, s = math.cos(scene.ego.heading[k]), math.sin(scene.ego.heading[k])
    d = np.asarray(xy, float) - scene.ego.xy[k]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def resample_polyline(p: np.ndarray, spacing: float) -> np.ndarray:
    """(N, 2) polyline → points every ``spacing`` m along it (endpoints kept)."""
    p = np.asarray(p, float)[:, :2]
    p = p[np.isfinite(p).all(1)]
    if len(p) < 2:
        return p
    seg = np.hypot(*np.diff(p, axis=0).T)
    keep = np.r_[True, seg > 1e-6]
    p = p[keep]
    if len(p) < 2:
        return p
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))]
    n = max(2, int(math.ceil(s[-1] / spacing)) + 1)
    q = np.linspace(0.0, s[-1], n)
    return np.c_[np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])]


def bound_lane_width(width: np.ndarray, cfg: SceneConfig) -> tuple[np.ndarray, bool]:
    """(N,) m lane widths from a map with every value outside [``lane_width_min``, ``lane_width_max``] (or
    not finite) replaced by ``default_lane_width``; and whether any was.

    >>> w, fell_back = bound_lane_width(np.array([3.2, 97.0, 1.0]), SceneConfig())
    >>> w.tolist(), fell_back
    ([3.2, 3.6, 3.6], True)
    """
    w = np.asarray(width, float)
    bad = ~np.isfinite(w) | (w < cfg.lane_width_min) | (w > cfg.lane_width_max)
    return np.where(bad, cfg.default_lane_width, w), bool(bad.any())


def line_kind(style: str, colour: str) -> str:
    """Normalised road-line kind string; unknown parts become ``unknown``."""
    style = style if style in LINE_STYLES else "unknown"
    colour = colour if colour in LINE_COLOURS else "unknown"
    return f"{style}_{colour}"


class SceneError(ValueError):
    """A file cannot give a usable scene (corrupt, truncated, no ego track, …)."""

    def __init__(self, path: str, reason: str, damaged: bool = True) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason
        self.damaged = damaged  # False: a valid file with nothing usable (not a --strict failure)
