"""Descriptors and mining on hand-built scenes: lanes from the map, phase and t0, occlusion, π_pred."""

from __future__ import annotations

import numpy as np

from intentgate.data.config import CorpusConfig, SceneConfig
from intentgate.data.corpus import scene_windows
from intentgate.data.descriptors import (
    LANE_EGO,
    LANE_LEFT,
    LANE_ONCOMING,
    LANE_RIGHT,
    PHASE_DURING,
    PHASE_POST,
    PHASE_PRE,
    describe,
    scene_features,
)
from intentgate.data.mining import mine_interactions, nominal_scenes
from intentgate.data.scene import grid
from test_data_helpers import make_scene, straight_track

CFG = CorpusConfig()
T = grid(12.0, SceneConfig())


def test_lane_assignment_from_map():
    agents = [straight_track("lead", 20, 0.3, 10, T), straight_track("left", 10, 3.5, 10, T),
              straight_track("right", 10, -3.4, 10, T),
              straight_track("onc", 200, 3.5, -10, T, heading=np.pi)]
    f = scene_features(make_scene(agents, T), CFG)
    assert (f.lane[0] == LANE_EGO).all() and (f.lane[1] == LANE_LEFT).all()
    assert (f.lane[2] == LANE_RIGHT).all()
    assert (f.lane[3][f.present[3]] == LANE_ONCOMING).all()
    np.testing.assert_allclose(f.x[0], 20.0, atol=1e-9)
    np.testing.assert_allclose(f.closing[0], 0.0, atol=1e-9)


def test_overtake_phase_t0_and_interaction():
    # agent in the left lane, 30 m behind, 5 m/s faster: overlaps the ego near t = 6 s, then ahead
    agent = straight_track("ovt", -30, 3.5, 15, T)
    sc = make_scene([agent], T)
    f = scene_features(sc, CFG)
    ph = f.phase[0]
    during = np.flatnonzero(ph == PHASE_DURING)
    assert during.size and ph[0] == PHASE_PRE
    t0 = during[-1] + 1
    assert (ph[t0:t0 + 30] == PHASE_POST).all()
    assert ph[min(t0 + 30, len(T) - 1)] == PHASE_PRE or t0 + 30 >= len(T)
    inter = mine_interactions(sc, f, CFG)
    assert [(i.kind, i.t0) for i in inter] == [("overtake", float(T[t0]))]
    # and the windows before the crossing are labelled pass
    rows = scene_windows(sc, f, CFG)
    labels = {r[3]: r[5] for r in rows}
    assert labels[5.0] == "pass"


def test_oncoming_and_merge_interactions():
    onc = straight_track("onc", 100, 3.5, -10, T, heading=np.pi)
    vy = -0.7
    merger = straight_track("mrg", 15, 3.5, 10, T, vy=vy)  # drifts from the left lane into the ego lane
    sc = make_scene([onc, merger], T)
    f = scene_features(sc, CFG)
    kinds = {(i.agent_id, i.kind) for i in mine_interactions(sc, f, CFG)}
    assert ("onc", "oncoming") in kinds and ("mrg", "merge") in kinds
    rows = scene_windows(sc, f, CFG)
    assert any(r[2] == "mrg" and r[5] == "merge" for r in rows)
    assert nominal_scenes({sc.scene_id: [r[5] for r in rows]}, CFG) == []
    assert nominal_scenes({"x": ["pass", "uncertain"]}, CFG) == ["x"]


def test_occlusion_from_validity_and_pi_pred():
    valid = np.ones(len(T), bool)
    valid[40:45] = False
    lead = straight_track("lead", 20, 0.0, 10, T, valid=valid)
    f = scene_features(make_scene([lead], T), CFG)
    assert f.present[0, 42] and not f.observed[0, 42]
    agent, ego, pi = describe(f, 0, 42, CFG)
    assert agent.occluded and agent.lane == "ego" and abs(agent.x - 20.0) < 1e-6
    assert pi == "closes_gap"
    agent, _, pi = describe(f, 0, 0, CFG)
    assert not agent.occluded and pi == "ambiguous"  # no history yet


def test_no_map_falls_back_to_bands():
    sc = make_scene([straight_track("l", 10, 3.6, 10, T), straight_track("e", 10, 0.5, 10, T)], T, lanes=())
    f = scene_features(sc, CFG)
    assert (f.lane[0] == LANE_LEFT).all() and (f.lane[1] == LANE_EGO).all()
    assert np.allclose(f.ego_lane_offset, 0.0)


def test_ego_lane_offset_and_lateral_rate():
    t = T
    ego_drift = straight_track("ego", 0, 0.5, 10, t, vy=0.3)
    sc = make_scene([], t)
    sc = type(sc)(sc.source, sc.scene_id, sc.path, t, ego_drift, (), sc.lanes)
    f = scene_features(sc, CFG)
    np.testing.assert_allclose(f.ego_lat_rate[:20], 0.3, atol=1e-9)
    np.testing.assert_allclose(f.ego_lane_offset[0], 0.5, atol=1e-9)
