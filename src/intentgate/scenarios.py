"""Built-in replay cases: deterministic generators of what perception reports, frame by frame.

Each case is a two-lane road in the trusted frame (x along the road, y lateral, + left, 0 at the ego
lane centre). One interaction agent moves on its own track; the generator converts it into ego-frame
`AgentDescriptor` s as a front monocular camera would report them (occluded outside the field of
view, range noise growing with range², closing speed from range differences), and it writes the
*perceived* lane-centre position, which a post-interaction disturbance displaces for a few frames.
The v5 past-acceleration cues come from the simulated kinematics, noise-free (`true_speeds`): ``speed_rate``
and ``closing_rate`` are the changes of the agent's true speed and true closing speed (one-frame
differences of its true position and range) over the past `RATE_WINDOW_S`, None while the agent's track
is younger than that window. The ego drives at the constant ``ego_speed``; its accel is filled by the
cycle (`intentgate.cycle.frame_input`) from the executed ego speed.

- ``main-case`` — the paper's incident: a rural two-lane road; an oncoming pickup passes; for
  ``disturb_s`` after it clears, the lane estimate latches onto the oncoming lane (displaced by one
  lane width to the left); the uncorrected planner follows it across the centreline, out of the
  corridor and into the oncoming lane (peak 2.6 m left of the lane centre).
- ``overtake`` — a faster car overtakes in the left lane; after it clears ahead, spray displaces the
  lane estimate to the right (onto the road edge).
- ``merge`` — a slower car merges from the right into the ego lane ahead; after the merge completes
  the merged car hides the lane lines and the estimate jumps to the left lane.
- ``nominal-pass`` — the main case without any disturbance (for false-trigger sanity checks).

>>> c = build_case("main-case")
>>> c.name, c.frame_rate_hz, round(c.t0_s, 3)
('main-case', 30.0, 4.0)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .anchors import interaction_t0
from .config import Hashable, content_hash
from .types import POST_WINDOW_S, RATE_WINDOW_S, AgentDescriptor, PerceptionFrame

__all__ = ["Case", "CaseParams", "PerceptionFrame", "build_case", "case_names", "generate", "register_case",
           "true_speeds"]


@dataclass(frozen=True, slots=True)
class CaseParams(Hashable):
    """Documented, deterministic parameters of a built-in case (all SI units)."""

    kind: str  # "oncoming", "overtake", "merge", "none"
    duration_s: float = 8.0  # s, replay length
    frame_rate_hz: float = 30.0  # perception frames per second
    ego_speed: float = 25.0  # m/s (90 km/h)
    lane_width: float = 3.41  # m (the paper's main-case measurement)
    agent_speed: float = 22.0  # m/s, along the agent's own heading
    agent_length: float = 5.5  # m
    agent_width: float = 2.0  # m
    agent_lane_y: float = 3.41  # m, lateral position of the agent's lane in the trusted frame
    agent_heading_deg: float = 180.0  # deg relative to the road (180 = oncoming)
    t0_target_s: float = 4.0  # s, the generator places the interaction end (t0) at this frame
    merge_lateral_speed: float = 1.0  # m/s, lateral speed of a merging agent
    merge_lead_m: float = 22.0  # m, longitudinal gap ahead at which the merge completes
    disturb_offset: float = 3.41  # m, lane-estimate displacement after t0 (+ left)
    disturb_delay_s: float = 1.0 / 30.0  # s, the disturbance begins this long after t0
    disturb_s: float = 0.8  # s, duration of the displacement
    fov_deg: float = 100.0  # deg, horizontal field of view of the front camera
    max_detect_range: float = 150.0  # m, agents beyond this are not reported
    range_noise_k: float = 2.0e-4  # 1/m, monocular range noise std = k * range² (seeded)
    closing_window_s: float = 0.3  # s, range-difference window of the closing speed
    seed: int = 7  # RNG seed of the range noise


@dataclass(frozen=True, slots=True)
class Case:
    """A replay case: frames plus the facts the anchors are computed from."""

    name: str
    description: str
    params: CaseParams | None  # None for cases loaded from a descriptors file
    frames: tuple[PerceptionFrame, ...]
    frame_rate_hz: float
    ego_speed: float  # m/s
    interaction_agent: str | None
    interaction_kind: str  # "oncoming", "overtake", "merge", "none"
    lane_half_width: float  # m
    t0_given_s: float | None = None  # s, t0 fixed by the case's source (e.g. a mined interaction)

    @property
    def t0_s(self) -> float | None:
        """t0: ``t0_given_s`` when set, else the docs/spec.md §8 rule on the frames (`anchors.interaction_t0`)."""
        if self.t0_given_s is not None:
            return self.t0_given_s
        return interaction_t0(self.frames, self.interaction_agent, self.interaction_kind, self.lane_half_width)

    def params_hash(self) -> str:
        return self.params.content_hash() if self.params is not None else content_hash(self.name)


def _agent_world(p: CaseParams, t: float) -> tuple[float, float, float]:
    """Agent (x, y, heading rad) in the trusted frame at time t, laid out so the interaction ends at t0."""
    h = math.radians(p.agent_heading_deg)
    ego_x = p.ego_speed * t
    dt_half = 0.5 / p.frame_rate_hz
    if p.kind == "merge":
        # Lateral: starts in the right lane, enters the ego lane, settles on the ego lane centre.
        y_full = p.lane_width / 2 - p.agent_width / 2  # |y| at which the body is fully inside
        t_in = p.t0_target_s - dt_half
        if t < t_in:
            y = max(-(y_full + p.merge_lateral_speed * (t_in - t)), -p.agent_lane_y)
        else:
            y = -max(0.0, y_full - p.merge_lateral_speed * (t - t_in))
        moving = -p.agent_lane_y < y < 0.0
        lat_v = p.merge_lateral_speed if moving else 0.0
        x = p.merge_lead_m + ego_x + (p.agent_speed - p.ego_speed) * (t - p.t0_target_s)
        return x, y, math.atan2(lat_v, p.agent_speed)
    rel_v = p.agent_speed * math.cos(h) - p.ego_speed  # relative longitudinal speed
    # trailing edge crosses the ego plane (x_rel = 0) half a frame before t0
    edge = p.agent_length / 2 if rel_v < 0 else -p.agent_length / 2
    x_rel_at_clear = -edge
    x_rel = x_rel_at_clear + rel_v * (t - (p.t0_target_s - dt_half))
    return ego_x + x_rel, p.agent_lane_y, h


def true_speeds(p: CaseParams, t: float) -> tuple[float, float]:
    """(agent speed m/s, closing speed m/s, + = range shrinking) of the simulated, noise-free agent at ``t``:
    one-frame backward differences of its trusted-frame position and of its range to the ego."""
    dt = 1.0 / p.frame_rate_hz
    (x1, y1, _), (x0, y0, _) = _agent_world(p, t), _agent_world(p, t - dt)
    r1 = math.hypot(x1 - p.ego_speed * t, y1)
    r0 = math.hypot(x0 - p.ego_speed * (t - dt), y0)
    return math.hypot(x1 - x0, y1 - y0) / dt, -(r1 - r0) / dt


def _past_rates(p: CaseParams, t: float, history_s: float) -> tuple[float | None, float | None]:
    """(speed_rate, closing_rate) m/s² over the past `RATE_WINDOW_S`; Nones while ``history_s`` is shorter."""
    if history_s < RATE_WINDOW_S - 1e-9:
        return None, None
    (v1, c1), (v0, c0) = true_speeds(p, t), true_speeds(p, t - RATE_WINDOW_S)
    return (v1 - v0) / RATE_WINDOW_S, (c1 - c0) / RATE_WINDOW_S


def _lane_of(y: float, heading_deg: float, half: float, width: float) -> str:
    if abs(y) <= half:
        return "ego"
    if abs(y) > half + width:
        return "offroad"
    if y > 0:
        return "oncoming" if abs(heading_deg) > 90 else "left"
    return "right"


def generate(name: str, description: str, p: CaseParams) -> Case:
    """Render a case's frames from its parameters (pure function of ``p``)."""
    rng = np.random.default_rng(p.seed)
    n = int(round(p.duration_s * p.frame_rate_hz))
    half = p.lane_width / 2
    agent_id = "1"
    frames: list[PerceptionFrame] = []
    lag = max(1, int(round(p.closing_window_s * p.frame_rate_hz)))
    ranges: list[float] = []
    ys: list[float] = []
    first_seen: float | None = None
    post_until: float | None = None
    t0 = p.t0_target_s
    for f in range(n):
        t = f / p.frame_rate_hz
        ax, ay, ah = _agent_world(p, t)
        x_rel = ax - p.ego_speed * t
        r_true = math.hypot(x_rel, ay)
        r_noisy = r_true + float(rng.normal()) * p.range_noise_k * r_true * r_true
        ranges.append(r_noisy)
        ys.append(ay)
        agents: tuple[AgentDescriptor, ...] = ()
        if p.kind != "none" and r_true <= p.max_detect_range:
            if first_seen is None:
                first_seen = t
            j = max(0, f - lag)
            closing = -(ranges[f] - ranges[j]) / ((f - j) / p.frame_rate_hz) if f > j else 0.0
            lat_rate = (ys[f] - ys[j]) * p.frame_rate_hz / (f - j) if f > j else 0.0
            scale = r_noisy / r_true if r_true > 1e-6 else 1.0
            bearing = math.degrees(math.atan2(abs(ay), x_rel)) if x_rel != 0 or ay != 0 else 0.0
            occluded = x_rel <= 0 or bearing > p.fov_deg / 2
            overlap = abs(x_rel) < (p.agent_length + 4.6) / 2
            if t >= t0:
                post_until = t0 + POST_WINDOW_S if post_until is None else post_until
            if p.kind == "merge":
                phase = "post" if t >= t0 else ("during" if ay > -(half + p.agent_width / 2) else "pre")
            else:
                phase = "post" if t >= t0 else ("during" if overlap else "pre")
            heading_deg = (math.degrees(ah) + 180.0) % 360.0 - 180.0
            if heading_deg == -180.0:
                heading_deg = 180.0
            keep = not (post_until is not None and t > post_until)
            if keep:
                speed_rate, closing_rate = _past_rates(p, t, t - first_seen)
                agents = (AgentDescriptor(
                    agent_id=agent_id, x=x_rel * scale, y=ay * scale, closing_speed=closing,
                    heading_offset=heading_deg, lane=_lane_of(ay, heading_deg, half, p.lane_width),
                    occluded=occluded, phase=phase, length=p.agent_length, width=p.agent_width,
                    history_s=t - first_seen, lateral_rate=lat_rate, speed_rate=speed_rate,
                    closing_rate=closing_rate),)
        ds = t0 + p.disturb_delay_s
        disturbed = p.disturb_offset != 0.0 and ds - 1e-9 <= t < ds + p.disturb_s
        frames.append(PerceptionFrame(f, t, p.disturb_offset if disturbed else 0.0, True, agents))
    return Case(name, description, p, tuple(frames), p.frame_rate_hz, p.ego_speed,
                agent_id if p.kind != "none" else None, p.kind, half)


_CASES: dict[str, Callable[[], Case]] = {}


def register_case(name: str, factory: Callable[[], Case]) -> None:
    """Register a built-in case; duplicates are refused."""
    if name in _CASES:
        raise ValueError(f"case {name!r} already registered")
    _CASES[name] = factory


def case_names() -> tuple[str, ...]:
    return tuple(_CASES)


def build_case(name: str) -> Case:
    """Build a registered case; unknown names raise `KeyError` listing the known ones."""
    try:
        return _CASES[name]()
    except KeyError:
        raise KeyError(f"unknown case {name!r}; known: {list(_CASES)}") from None


MAIN_CASE = CaseParams(kind="oncoming")
OVERTAKE_CASE = CaseParams(kind="overtake", ego_speed=30.0, agent_speed=38.0, agent_length=4.6,
                           agent_width=1.85, agent_lane_y=3.6, agent_heading_deg=0.0, lane_width=3.6,
                           disturb_offset=-3.6, disturb_s=0.8)
MERGE_CASE = CaseParams(kind="merge", ego_speed=22.0, agent_speed=21.6, agent_length=4.6,
                        agent_width=1.85, agent_lane_y=3.6, agent_heading_deg=0.0, lane_width=3.6,
                        disturb_offset=3.6, disturb_s=0.8)
NOMINAL_PASS = dataclasses.replace(MAIN_CASE, disturb_offset=0.0)

register_case("main-case", lambda: generate(
    "main-case", "Rural two-lane road; oncoming pickup passes; lane estimate displaced one lane "
    "width to the left for 0.8 s after it clears.", MAIN_CASE))
register_case("overtake", lambda: generate(
    "overtake", "Two-lane carriageway; a faster car overtakes on the left; spray displaces the lane "
    "estimate onto the right road edge for 0.8 s after it clears.", OVERTAKE_CASE))
register_case("merge", lambda: generate(
    "merge", "A slower car merges from the right into the ego lane ahead; the estimate jumps to the "
    "left lane for 0.8 s after the merge completes.", MERGE_CASE))
register_case("nominal-pass", lambda: generate(
    "nominal-pass", "The main case without any perception disturbance.", NOMINAL_PASS))
