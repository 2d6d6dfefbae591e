"""Interaction mining (docs/spec.md §10.2): every pass / oncoming / overtake / merge with its t0, and the
nominal scenes (no block / merge / yield window).

- an overlap episode (the longitudinal extents of agent and ego overlap) that ends with the agent on
  the other side of the ego plane is an interaction at t0 = the first cycle after the overlap:
  ``oncoming`` if the agent drives the other way, ``overtake`` if it came from behind and ends ahead
  (it overtakes the ego), ``pass`` if it came from ahead and ends behind (the ego passes it);
- an agent that enters the ego lane and stays ``LabelConfig.merge_dwell_s`` is a ``merge`` at t0 = the
  first cycle in the ego lane, with the labelling rule's lane-relative definition (docs/spec.md §3): the
  ego lane of the cycle before (`lanepath.EgoLanePaths`), closing laterally, heading within
  ``LabelConfig.merge_max_heading_deg`` of the ego's at both cycles and speed at least
  ``LabelConfig.merge_min_speed``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from .config import CorpusConfig
from .features import SceneFeatures, held_state
from .lanepath import EgoLanePaths
from .scene import Scene, position_speed

KINDS: tuple[str, ...] = ("pass", "oncoming", "overtake", "merge")


@dataclass(frozen=True, slots=True)
class Interaction:
    """One mined interaction."""

    source: str
    scene_id: str
    agent_id: str
    kind: str  # one of KINDS
    t0: float  # s since scene start


def mine_interactions(scene: Scene, f: SceneFeatures, cfg: CorpusConfig,
                      paths: EgoLanePaths | None = None) -> list[Interaction]:
    """All interactions of one scene, ordered by agent then t0 (``paths``: the scene's ego-lane paths, if
    the caller has them already)."""
    mc, dc, lc = cfg.mining, cfg.descriptors, cfg.label
    paths = paths or EgoLanePaths(scene, cfg)
    tracks = {a.track_id: a for a in scene.agents if a.kind in dc.agent_kinds}
    dwell = max(1, int(round(cfg.label.merge_dwell_s / cfg.scene.dt)))
    out: list[Interaction] = []
    T = len(scene.t)
    for i, aid in enumerate(f.agent_ids):
        ov, pres = f.overlap[i], f.present[i]
        k = 0
        while k < T:
            if not ov[k]:
                k += 1
                continue
            start = k
            while k < T and ov[k]:
                k += 1
            end = k  # first cycle after the overlap episode
            if start == 0 or end >= T or not (pres[start - 1] and pres[end]):
                continue
            before, after = f.x[i, start - 1], f.x[i, end]
            if np.sign(before) == np.sign(after):
                continue
            if np.abs(f.y[i, start:end]).min() > mc.max_lateral:
                continue
            if max(f.ego_speed[end], f.speed[i, end]) < mc.min_speed:
                continue
            if abs(f.heading_offset[i, end]) > dc.oncoming_heading_deg:
                kind = "oncoming"
            else:
                kind = "overtake" if after > 0 else "pass"
            out.append(Interaction(scene.source, scene.scene_id, aid, kind, float(scene.t[end])))
        xy, _, _, _ = held_state(tracks[aid], cfg.scene.dt, dc.hold_s)
        hoff = np.abs(f.heading_offset[i])
        speed = position_speed(tracks[aid], cfg.scene)
        speed = np.where(np.isfinite(speed), speed, f.speed[i])
        for k in range(1, T - dwell + 1):
            if not (pres[k - 1] and pres[k:k + dwell].all()) or f.rng[i, k] > dc.max_range:
                continue
            if max(hoff[k - 1], hoff[k]) > lc.merge_max_heading_deg or speed[k] < lc.merge_min_speed:
                continue
            lat, half = paths.track_offsets(k - 1, aid, xy)
            lat, half = lat[k - 1:k + dwell], half[k - 1:k + dwell]
            inside = np.abs(lat) <= half
            if (not inside[0] and inside[1:].all() and abs(lat[0]) > abs(lat[1])
                    and max(f.ego_speed[k], f.speed[i, k]) >= mc.min_speed):
                out.append(Interaction(scene.source, scene.scene_id, aid, "merge", float(scene.t[k])))
    return sorted(out, key=lambda r: (r.agent_id, r.t0, r.kind))


def nominal_scenes(labels_by_scene: Mapping[str, Iterable[str]], cfg: CorpusConfig) -> list[str]:
    """Scenes none of whose windows carries a ``MiningConfig.nominal_labels`` label (sorted)."""
    bad = set(cfg.mining.nominal_labels)
    return sorted(s for s, labs in labels_by_scene.items() if not bad & set(labs))
