"""Per-frame, per-vehicle descriptors (docs/spec.md §2) from tracks, lane fits and the ground plane.

For each confirmed track the box's bottom edge gives the contact range; the agent's centre is half a
class length beyond it. The lateral position comes from one bottom corner of the box put on the
ground plane (``lateral_contact``, see `agent_lateral`): by default the *outer* corner, with the agent
centre half a class width inward, because the box's inner side includes the car's visible flank
(receding toward the vanishing point) and its bottom centre therefore reads the car too near the lane
centre; the inner corner (centre half a width further out) when the outer side is clipped by the
border. A box whose bottom edge spans the lane centre is ahead of the ego: its bottom centre is used.
Closing speed is a least-squares slope over ``rate_window_s`` of the track's history; the lateral rate
a Theil-Sen slope (median of pairwise slopes) over the longer ``lateral_rate_window_s``, since monocular
lateral positions jitter with the box edges. The v5 past-acceleration cues are Theil-Sen slopes over the past
`RATE_WINDOW_S` (the one window of every descriptor source, so not a config field): ``closing_rate`` of the
track's closing-speed history, ``speed_rate`` of its own-speed history, the agent's longitudinal ground speed
``|ego_speed_mps - closing|`` (the estimate the oncoming test uses; monocular video has no odometry, so the
nominal ego speed is taken as constant and ``speed_rate`` is ``-closing_rate`` for an agent moving with the
ego, ``+closing_rate`` for an oncoming one). Only closing speeds fitted over the full ``rate_window_s`` enter
that history, and both rates are None (not known) until it spans `RATE_WINDOW_S` with at least
`MIN_PAST_RATE_SAMPLES` samples in it: a track's rates are known from an age of ``rate_window_s`` +
`RATE_WINDOW_S` (1.1 s by default). A track that left the view keeps its last rates. The frame's ego
speed is the nominal constant, not a time series, so no ego accel is estimated here (`EgoState.accel`
stays None where a frame's ego is built). The lane comes from the fitted boundaries at the agent
centre's column on the box's row (the clip lane width when the frame has no fit). A track
whose last box touched the left, right or bottom border and then disappears has *left the field of
view*: from the next frame (its t0) it is reported ``occluded`` in phase ``post`` for
``post_window_s``, extrapolated at constant rates. A box closer than ``during_range_m``, or on the
border with a contact range below ``during_edge_range_m``, is in phase ``during``; otherwise ``pre``
(a distant car clipped by the border has not reached the ego).

State is explicit: ``step(state, inputs, cfg) -> (state, FrameRecord)``.

>>> slope([0.0, 0.1, 0.2, 0.3], [10.0, 9.0, 8.0, 7.0])
-10.0
>>> past_rate(((0.0, 5.0), (0.25, 5.25), (0.5, 5.5)), 0.5)  # closing speed growing by 1 m/s per s
1.0
>>> past_rate(((0.25, 5.25), (0.5, 5.5)), 0.5) is None  # history shorter than RATE_WINDOW_S
True
>>> theil_sen([0.0, 0.1, 0.2, 0.3, 0.4], [0.0, 0.1, 5.0, 0.3, 0.4])  # one outlier: slope kept
1.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from intentgate.types import RATE_WINDOW_S, AgentDescriptor, DescriptorError

from .config import DescriptorConfig
from .ground import GroundPlane
from .lanes import LaneFrame
from .track import Tracks

#: Decimal places written to the descriptor file.
DECIMALS = 4
#: Samples a v5 past rate (`past_rate`) needs inside `RATE_WINDOW_S`.
MIN_PAST_RATE_SAMPLES = 3
#: s, tolerance of the window tests (frame times are sums of float frame periods).
_EPS_S = 1e-6


def slope(t: Sequence[float], v: Sequence[float]) -> float:
    """Least-squares slope dv/dt of samples ``v`` at times ``t`` (units of v per s); 0 if degenerate."""
    ta, va = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    if ta.size < 2:
        return 0.0
    tc = ta - ta.mean()
    den = float(np.dot(tc, tc))
    if den <= 0:
        return 0.0
    return float(np.dot(tc, va - va.mean()) / den)


def theil_sen(t: Sequence[float], v: Sequence[float]) -> float:
    """Theil-Sen slope dv/dt: median of the pairwise slopes (units of v per s); 0 if degenerate."""
    ta, va = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    i, j = np.triu_indices(ta.size, k=1)
    dt = ta[j] - ta[i]
    ok = dt > 0
    if not ok.any():
        return 0.0
    return float(np.median((va[j] - va[i])[ok] / dt[ok]))


def rate(t: Sequence[float], v: Sequence[float], estimator: str) -> float:
    """Slope of ``v`` over ``t`` with the named estimator (``"theil-sen"`` or ``"least-squares"``)."""
    return theil_sen(t, v) if estimator == "theil-sen" else slope(t, v)


def past_rate(samples: Sequence[tuple[float, float]], t: float, window: float = RATE_WINDOW_S,
              min_samples: int = MIN_PAST_RATE_SAMPLES) -> float | None:
    """Theil-Sen slope (units of v per s) of ``(t, v)`` samples, oldest first, over the past ``window`` s up to
    ``t``; None when the samples reach back less than ``window`` or fewer than ``min_samples`` lie within it."""
    if not samples or t - samples[0][0] < window - _EPS_S:
        return None
    near = [s for s in samples if t - s[0] <= window + _EPS_S]
    if len(near) < min_samples:
        return None
    return theil_sen([s[0] for s in near], [s[1] for s in near])


def lane_center_column(v: float, rng: float, lane: LaneFrame, gp: GroundPlane, ego_center_m: float) -> float:
    """Image column (px) of the ego-lane centre at row ``v``: the lane fit's, else ``ego_center_m`` projected."""
    c = lane.center_x(v)
    if c is not None and math.isfinite(float(c)):
        return float(c)
    return gp.to_image(rng, ego_center_m)[0]


def agent_lateral(box: tuple[float, float, float, float], rng: float, width_m: float, lane: LaneFrame,
                  gp: GroundPlane, shape: tuple[int, int], ego_center_m: float, cfg: DescriptorConfig) -> \
        tuple[float, float]:
    """(agent-centre lateral m + left, its image column px) of a box (px xyxy) at contact range ``rng``.

    A box beside the lane centre column shows the car's rear face plus, on its *inner* side, the flank,
    which recedes toward the vanishing point. ``outer-corner``: the outer bottom corner is the rear face's
    outer edge at the contact row; the centre is half ``width_m`` inward (a box clipped by the left/right
    border has no outer corner and falls back to the inner one). ``inner-corner``: the bottom-edge point
    nearest the lane centre, centre half ``width_m`` further out (that point is the flank's far end, so
    it reads the car nearer the lane centre). A bottom edge spanning the lane centre (a car ahead) and
    ``bottom-centre`` use the box's bottom centre.
    """
    x1, _, x2, v = box
    uc = 0.5 * (x1 + x2)
    mode = cfg.lateral_contact
    if mode != "bottom-centre":
        c = lane_center_column(v, rng, lane, gp, ego_center_m)
        side = 1.0 if x2 < c else (-1.0 if x1 > c else 0.0)  # +1: box left of the lane centre
        if side:
            outer, inner = (x1, x2) if side > 0 else (x2, x1)
            clipped = outer <= cfg.edge_margin_px or outer >= shape[1] - 1 - cfg.edge_margin_px
            if mode == "outer-corner" and not clipped:
                y = gp.lateral_m(outer, v) - side * 0.5 * width_m
            else:
                y = gp.lateral_m(inner, v) + side * 0.5 * width_m
            return y, gp.to_image(rng, y)[0]
    return gp.lateral_m(uc, v), uc


@dataclass(frozen=True, slots=True)
class TrackMemory:
    """What the descriptor stage remembers about one track between frames."""

    track_id: int
    cls: str  # COCO class name
    first_t: float  # s, first observation
    last_t: float  # s, last observation
    history: tuple[tuple[float, float, float], ...]  # (t s, contact range m, agent-centre lateral m)
    x: float  # m, last centre range (+ ahead)
    y: float  # m, last lateral position (+ left)
    closing: float  # m/s, last closing speed
    lateral_rate: float  # m/s, last lateral rate (+ left)
    heading: float  # deg, last heading offset
    lane: str  # last lane
    at_edge: bool  # last box touched the left/right/bottom border
    t0: float | None = None  # s, first frame after the track left the field of view
    # (t s, closing speed m/s) of the frames whose closing speed was fitted over the full rate_window_s
    closing_history: tuple[tuple[float, float], ...] = ()
    speed_rate: float | None = None  # m/s², last v5 speed rate (None: not known)
    closing_rate: float | None = None  # m/s², last v5 closing rate (None: not known)


@dataclass(frozen=True, slots=True)
class DescriptorState:
    """Track memories keyed by track id (a fresh dict each step; never mutated in place)."""

    tracks: dict[int, TrackMemory] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class AgentObservation:
    """One agent of a frame: its descriptor plus what the pictures need."""

    descriptor: AgentDescriptor
    box: tuple[float, float, float, float] | None  # px xyxy; None when occluded
    cls: str
    range_noise: bool  # contact range beyond the ground plane's noise bound


@dataclass(frozen=True, slots=True)
class FrameInputs:
    """Everything the descriptor stage consumes for one frame."""

    frame: int  # frame index
    t: float  # s since the clip start
    shape: tuple[int, int]  # (H, W) px
    tracks: Tracks
    lane: LaneFrame
    ground: GroundPlane
    trusted_center_m: float | None  # m, clip-held lane-centre lateral position (+ left); None unknown
    lane_width_m: float | None  # m, clip median lane width; None unknown


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """Descriptors of one frame (one line of ``descriptors.jsonl``)."""

    frame: int
    t: float  # s
    lane_valid: bool
    lane_center_offset: float | None  # m, perceived lane centre relative to the trusted centre, + left
    ego_lane_offset: float | None  # m, ego offset from the perceived lane centre, + left
    ego_speed: float  # m/s, nominal (monocular: no odometry)
    agents: tuple[AgentObservation, ...]
    dropped: int  # agents dropped this frame for non-finite values
    lane_width_m: float | None  # m, this frame's lane width at the reference row (None: no fit)

    def to_json(self) -> dict[str, Any]:
        """The descriptor-file object of this frame (fixed keys, no NaN / inf)."""
        return {
            "frame": self.frame,
            "t": round(self.t, 6),
            "lane_valid": self.lane_valid,
            "lane_center_offset": _opt(self.lane_center_offset),
            "ego_lane_offset": _opt(self.ego_lane_offset),
            "ego_speed": round(self.ego_speed, DECIMALS),
            "agents": [agent_json(a.descriptor) for a in self.agents],
        }


def _opt(v: float | None) -> float | None:
    return round(v, DECIMALS) if v is not None and math.isfinite(v) else None


def agent_json(a: AgentDescriptor) -> dict[str, Any]:
    """An `AgentDescriptor` as the descriptor file writes it (field order of the record; an unknown v5 rate
    is ``null``)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(a):
        v = getattr(a, f.name)
        out[f.name] = round(float(v), DECIMALS) if isinstance(v, float) else v
    return out


def ego_lane_geometry(lane: LaneFrame, gp: GroundPlane, shape: tuple[int, int], cfg: DescriptorConfig) -> \
        tuple[float | None, float | None]:
    """(lane-centre lateral position m + left, lane width m) at the reference row; Nones when no fit."""
    v = cfg.ref_row * shape[0]
    cx, w = lane.center_x(v), lane.width_px(v)
    if cx is None or w is None:
        return None, None
    yc = gp.lateral_m(float(cx), v)
    wm = gp.width_m(float(w), v)
    return (yc if math.isfinite(yc) else None), (wm if math.isfinite(wm) else None)


def assign_lane(u: float, v: float, y_lat: float, heading: float, lane: LaneFrame,
                lane_width_m: float | None, ego_center_m: float, cfg: DescriptorConfig) -> str:
    """Lane label of a contact point at pixel (u, v), lateral ``y_lat`` m.

    With a lane fit the position is measured in lane widths from the fitted centre at that row; without
    one, in clip lane widths from the ego-lane centre at ``ego_center_m`` (m, + left).
    """
    s: float | None = None
    c, w = lane.center_x(v), lane.width_px(v)
    if c is not None and w is not None and float(w) > 1.0:
        s = (u - float(c)) / float(w)  # lane widths, + right
    elif lane_width_m and math.isfinite(y_lat):
        s = -(y_lat - ego_center_m) / lane_width_m
    if s is None or not math.isfinite(s):
        return "unknown"
    if abs(s) <= cfg.ego_lane_half:
        return "ego"
    if abs(s) > cfg.offroad_lanes:
        return "offroad"
    if s < 0:
        return "oncoming" if heading == 180.0 else "left"
    return "right"


def _descriptor(agent_id: str, **kw: Any) -> AgentDescriptor | None:
    try:
        return AgentDescriptor(agent_id=agent_id, **kw)
    except DescriptorError:
        return None


def step(state: DescriptorState, inp: FrameInputs, cfg: DescriptorConfig) -> tuple[DescriptorState, FrameRecord]:
    """Descriptors of one frame and the advanced memory."""
    h, w = inp.shape
    gp, t = inp.ground, inp.t
    yc, wm = ego_lane_geometry(inp.lane, gp, inp.shape, cfg)
    ego_offset = -yc if yc is not None else None
    center_off = (yc - inp.trusted_center_m) if (yc is not None and inp.trusted_center_m is not None) else None
    ego_center = yc if yc is not None else (inp.trusted_center_m or 0.0)
    lane_valid = inp.lane.valid and yc is not None

    memo: dict[int, TrackMemory] = {}
    agents: list[AgentObservation] = []
    dropped = 0
    m = cfg.edge_margin_px
    seen: set[int] = set()
    names = inp.tracks.names()
    for k in range(len(inp.tracks)):
        x1, y1, x2, y2 = (float(v) for v in inp.tracks.xyxy[k])
        tid, cls = int(inp.tracks.track_id[k]), names[k]
        seen.add(tid)
        v = y2
        rng, _, noise = gp.to_ground(0.5 * (x1 + x2), v)
        length, width = cfg.size_of(cls)
        lat, u = agent_lateral((x1, y1, x2, y2), rng, width, inp.lane, gp, inp.shape, ego_center, cfg) \
            if math.isfinite(rng) else (math.nan, math.nan)
        if not (math.isfinite(rng) and math.isfinite(lat)):
            dropped += 1
            continue
        prev = state.tracks.get(tid)
        hist = ((prev.history if prev else ()) + ((t, rng, lat),))
        hist = tuple(s for s in hist if t - s[0] <= cfg.history_window_s + 1e-9)
        near = [s for s in hist if t - s[0] <= cfg.rate_window_s + 1e-9]
        has_closing = len(near) >= cfg.min_rate_samples
        closing = -slope([s[0] for s in near], [s[1] for s in near]) if has_closing else 0.0
        # only closing speeds fitted over the full rate_window_s enter the v5 history: while that window is
        # still filling, the fit's lag grows with it, which would read as a spurious (halved) closing rate
        full = has_closing and t - hist[0][0] >= cfg.rate_window_s - _EPS_S
        c_hist = (prev.closing_history if prev else ()) + (((t, closing),) if full else ())
        c_hist = tuple(s for s in c_hist if t - s[0] <= max(cfg.history_window_s, 2 * RATE_WINDOW_S) + _EPS_S)
        closing_rate = past_rate(c_hist, t)
        speed_rate = past_rate([(s[0], abs(inp_ego_speed(cfg) - s[1])) for s in c_hist], t)
        lat_hist = [s for s in hist if t - s[0] <= cfg.lateral_rate_window_s + 1e-9]
        lat_rate = rate([s[0] for s in lat_hist], [s[2] for s in lat_hist], cfg.lateral_rate_estimator) \
            if len(lat_hist) >= cfg.min_rate_samples else 0.0
        first_t = prev.first_t if prev else t
        history_s = t - first_t
        ground_speed = inp_ego_speed(cfg) - closing
        heading = 180.0 if (history_s >= cfg.min_oncoming_history_s and not noise
                            and ground_speed < -cfg.oncoming_speed_mps) else 0.0
        at_edge = x1 <= m or x2 >= w - 1 - m or y2 >= h - 1 - m
        edge_during = at_edge and (cfg.during_edge_range_m is None or rng < cfg.during_edge_range_m)
        phase = "during" if (edge_during or rng < cfg.during_range_m) else "pre"
        lane = assign_lane(u, v, lat, heading, inp.lane, wm or inp.lane_width_m, ego_center, cfg)
        xc = rng + 0.5 * length
        d = _descriptor(str(tid), x=xc, y=lat, closing_speed=closing, heading_offset=heading, lane=lane,
                        occluded=False, phase=phase, length=length, width=width, history_s=history_s,
                        lateral_rate=lat_rate, speed_rate=speed_rate, closing_rate=closing_rate)
        if d is None:
            dropped += 1
            continue
        agents.append(AgentObservation(d, (x1, y1, x2, y2), cls, noise))
        memo[tid] = TrackMemory(tid, cls, first_t, t, hist, xc, lat, closing, lat_rate, heading, lane, at_edge,
                                closing_history=c_hist, speed_rate=speed_rate, closing_rate=closing_rate)

    for tid, mem in state.tracks.items():
        if tid in seen:
            continue
        if mem.at_edge:  # left the field of view: occluded, phase post, for the post window
            t0 = mem.t0 if mem.t0 is not None else t
            if t - t0 > cfg.post_window_s:
                continue
            dt = t - mem.last_t
            length, width = cfg.size_of(mem.cls)
            d = _descriptor(str(tid), x=mem.x - mem.closing * dt, y=mem.y + mem.lateral_rate * dt,
                            closing_speed=mem.closing, heading_offset=mem.heading, lane=mem.lane,
                            occluded=True, phase="post", length=length, width=width,
                            history_s=mem.last_t - mem.first_t, lateral_rate=mem.lateral_rate,
                            speed_rate=mem.speed_rate, closing_rate=mem.closing_rate)
            if d is None:
                dropped += 1
                continue
            agents.append(AgentObservation(d, None, mem.cls, False))
            memo[tid] = dataclasses.replace(mem, t0=t0)
        elif t - mem.last_t <= cfg.forget_s:  # lost mid-view: remembered for re-identification, not reported
            memo[tid] = mem
    agents.sort(key=lambda a: int(a.descriptor.agent_id))
    rec = FrameRecord(inp.frame, t, lane_valid, center_off, ego_offset, cfg.ego_speed_mps, tuple(agents),
                      dropped, wm)
    return DescriptorState(memo), rec


def inp_ego_speed(cfg: DescriptorConfig) -> float:
    """Ego speed m/s used for the oncoming test (the configured nominal speed)."""
    return cfg.ego_speed_mps
