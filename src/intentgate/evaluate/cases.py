"""Fault-injection replay cases from mined real interactions (docs/spec.md §10.2).

A case is the recorded traffic of one scene around one mined interaction's t0: the real agents, as
the corpus describes them in the recorded ego's frame at every 100 ms cycle, in a window
[t0 − pre_s, t0 + post_s]. The ego is driven by the surrogate planner on the recorded lane (the trusted
frame's y = 0 is the recorded ego path); the perceived lane centre is displaced toward the interaction
side for a few frames after t0 (`InjectionConfig`). The same window without the displacement is the
uninjected control. A case the evaluation cannot use is returned as a `Skipped` with its reason.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..data.config import CorpusConfig
from ..data.features import LaneIndex, SceneFeatures, describe
from ..data.mining import Interaction
from ..data.scene import Scene
from ..scenarios import Case
from ..types import PerceptionFrame
from .config import InjectionConfig


@dataclass(frozen=True, slots=True)
class ReplayCase(Case):
    """A `Case` (t0 = the corpus's mined instant, ``t0_given_s``) with its provenance and disturbance."""

    source: str = ""  # dataset source of the scene
    scene_id: str = ""
    side: int = 1  # +1: disturbance to the left, −1: to the right
    disturb_start_s: float | None = None  # s since the window start; None: uninjected
    disturb_end_s: float | None = None  # s, first instant after the displacement


@dataclass(frozen=True, slots=True)
class Skipped:
    """An interaction the evaluation could not turn into a case, and why."""

    source: str
    scene_id: str
    agent_id: str
    kind: str
    t0: float  # s since scene start (the corpus's)
    reason: str


def case_key(it: Interaction) -> str:
    """Stable id of an interaction (scene, agent, kind, t0 in ms)."""
    return f"{it.scene_id}|{it.agent_id}|{it.kind}|{int(round(it.t0 * 1000))}"


def ego_lane_known(scene: Scene, f: SceneFeatures, cfg: CorpusConfig) -> np.ndarray:
    """(T,) bool: the ego is matched to a lane (map) or drives straight enough for lane bands (no map).

    Mirrors the ego-lane rule of `data.features.scene_features`.
    """
    dc, dt = cfg.descriptors, cfg.scene.dt
    ego = scene.ego
    ok = f.ego_valid
    eh = np.where(ok, ego.heading, 0.0)
    index = LaneIndex.build(scene)
    if index is None:
        T = len(scene.t)
        yaw_rate = np.abs(np.gradient(np.unwrap(eh), dt)) if T > 1 else np.zeros(T)
        return ok & (yaw_rate <= dc.band_max_yaw_rate)
    exy = np.where(ok[:, None], ego.xy, 0.0)
    idx, dist = index.match(exy, eh, dc)
    return ok & (dist <= index.widths[idx] / 2 + dc.offroad_margin)


def interaction_side(f: SceneFeatures, i: int, k0: int, kind: str) -> int:
    """+1 (left) or −1 (right): where the agent passed (at t0) or, for a merge, where it came from."""
    if kind == "merge":
        ks = [k for k in range(k0 - 1, -1, -1) if f.present[i, k]]
        y = float(f.road_lat[i, ks[0]]) if ks else float(f.road_lat[i, k0])
    else:
        y = float(f.road_lat[i, k0])
    return 1 if y >= 0.0 else -1


def uninjected(case: ReplayCase) -> ReplayCase:
    """The same window without the displacement (the false-trigger control)."""
    frames = tuple(dataclasses.replace(fr, lane_center_offset=0.0) for fr in case.frames)
    return dataclasses.replace(case, name=case.name + "|control", frames=frames, disturb_start_s=None,
                               disturb_end_s=None)


def build_cases(scene: Scene, f: SceneFeatures, interactions: list[Interaction], cfg: CorpusConfig,
                inj: InjectionConfig) -> tuple[list[ReplayCase], list[Skipped]]:
    """Injected replay cases (named by `case_key`) and skipped interactions of one scene."""
    dt = cfg.scene.dt
    T = len(scene.t)
    lane_ok = ego_lane_known(scene, f, cfg)
    ids = {a: i for i, a in enumerate(f.agent_ids)}
    out: list[ReplayCase] = []
    skipped: list[Skipped] = []
    for it in interactions:
        def skip(reason: str, it: Interaction = it) -> None:
            skipped.append(Skipped(it.source, it.scene_id, it.agent_id, it.kind, it.t0, reason))

        k0 = int(round(it.t0 / dt))
        i = ids.get(it.agent_id)
        if i is None:
            skip("interaction agent is not a described vehicle in the re-read scene")
            continue
        if not 0 <= k0 < T or not f.present[i, k0]:
            skip("agent never clears: not tracked at t0")
            continue
        pre_k = int(round(inj.pre_s / dt))
        post_k = int(round(inj.post_s / dt))
        ks, ke = max(0, k0 - pre_k), min(T - 1, k0 + post_k)
        if (k0 - ks) * dt < inj.min_pre_s - 1e-9:
            skip(f"too short: {(k0 - ks) * dt:.1f} s recorded before t0 (< {inj.min_pre_s} s)")
            continue
        if (ke - k0) * dt < inj.min_post_s - 1e-9:
            skip(f"too short: {(ke - k0) * dt:.1f} s recorded after t0 (< {inj.min_post_s} s)")
            continue
        win = slice(ks, ke + 1)
        if not f.ego_valid[win].all():
            skip("ego track invalid inside the replay window")
            continue
        if not lane_ok[k0] or (~lane_ok[win]).mean() > inj.max_unknown_lane_frac:
            skip("no lane geometry: the ego lane is unknown at t0 or in most of the window")
            continue
        v0 = float(f.ego_speed[k0])
        if not math.isfinite(v0) or v0 < inj.min_ego_speed:
            skip(f"ego near-stationary at t0 ({v0:.1f} m/s < {inj.min_ego_speed} m/s): no drift possible")
            continue
        side = interaction_side(f, i, k0, it.kind)
        n_dist = inj.n_frames(dt)
        d0, d1 = k0 + inj.delay_frames, k0 + inj.delay_frames + n_dist
        frames = []
        max_r = cfg.descriptors.max_range
        for k in range(ks, ke + 1):
            near = [j for j in range(len(f.agent_ids)) if f.present[j, k] and f.rng[j, k] <= max_r]
            near.sort(key=lambda j: (j != i, float(f.rng[j, k]), f.agent_ids[j]))
            agents = sorted((describe(f, j, k, cfg)[0] for j in near[:inj.max_agents]), key=lambda a: a.agent_id)
            disturbed = d0 <= k < d1
            lco = side * inj.offset_m() if disturbed else 0.0
            frames.append(PerceptionFrame(k, round((k - ks) * dt, 6), lco, bool(lane_ok[k]), tuple(agents)))
        t0w = round((k0 - ks) * dt, 6)
        name = case_key(it)
        out.append(ReplayCase(
            name=name, description=f"{it.kind} with agent {it.agent_id} in {it.scene_id} at t0 {it.t0:.1f} s",
            params=None, frames=tuple(frames), frame_rate_hz=1.0 / dt, ego_speed=v0,
            interaction_agent=it.agent_id, interaction_kind=it.kind,
            lane_half_width=inj.lane_width_m / 2, t0_given_s=t0w, source=it.source, scene_id=it.scene_id,
            side=side, disturb_start_s=round((d0 - ks) * dt, 6), disturb_end_s=round((d1 - ks) * dt, 6)))
    return out, skipped
