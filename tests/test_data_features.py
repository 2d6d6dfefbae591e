"""Descriptors and mining on hand-built scenes: lanes from the map, phase and t0, occlusion, π_pred."""

from __future__ import annotations

import numpy as np

from intentgate.data.config import CorpusConfig, SceneConfig
from intentgate.data.corpus import scene_windows
from intentgate.data.features import (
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


def _accel_track(tid: str, x0: float, v0: float, a: float, t: np.ndarray, valid: np.ndarray | None = None,
                 length: float = 4.5):
    """A track along +x (y = 0) at constant acceleration ``a`` (m/s²) from speed ``v0``."""
    from intentgate.data.scene import Track

    ok = np.ones(len(t), bool) if valid is None else valid
    x, vx = x0 + v0 * t + 0.5 * a * t**2, v0 + a * t
    return Track(tid, "vehicle", np.where(ok[:, None], np.c_[x, np.zeros(len(t))], np.nan),
                 np.where(ok, 0.0, np.nan), np.where(ok[:, None], np.c_[vx, np.zeros(len(t))], np.nan), ok,
                 length, 1.8)


def test_v5_rates_are_past_finite_differences():
    from intentgate.data.features import rate_lag
    from intentgate.types import RATE_WINDOW_S

    t = grid(6.0, SceneConfig())  # 6 s: the braking ego (10 m/s, -1 m/s²) keeps moving
    lag = rate_lag(CFG.scene.dt)
    assert lag == 5 and abs(lag * CFG.scene.dt - RATE_WINDOW_S) < 1e-12
    young = np.zeros(len(t), bool)
    young[20:] = True  # first observed at step 20: no rate until step 20 + lag
    ego = _accel_track("ego", 0.0, 10.0, -1.0, t, length=4.7)
    sc = make_scene([], t)
    sc = type(sc)(sc.source, sc.scene_id, sc.path, t, ego,
                  (_accel_track("acc", 15.0, 8.0, 2.0, t), _accel_track("yng", 40.0, 10.0, 0.0, t, valid=young)),
                  sc.lanes)
    f = scene_features(sc, CFG)
    assert f.speed_rate.shape == f.closing_rate.shape == f.speed.shape and f.ego_accel.shape == t.shape
    # the first lag cycles have no past: unknown for everyone
    assert np.isnan(f.speed_rate[:, :lag]).all() and np.isnan(f.closing_rate[:, :lag]).all()
    assert np.isnan(f.ego_accel[:lag]).all()
    # hand-computed finite differences equal the known accelerations
    hand = (f.speed[0, lag:] - f.speed[0, :-lag]) / (lag * CFG.scene.dt)
    np.testing.assert_allclose(f.speed_rate[0, lag:], hand, atol=1e-12)
    np.testing.assert_allclose(f.speed_rate[0, lag:], 2.0, atol=1e-9)
    np.testing.assert_allclose(f.ego_accel[lag:], -1.0, atol=1e-9)  # braking ego: negative
    # the agent ahead speeds up while the ego brakes: the closing speed falls by 2 + 1 m/s per second
    assert (f.x[0] > 0).all()
    np.testing.assert_allclose(f.closing_rate[0, lag:], -3.0, atol=1e-9)
    # the young track: NaN until its history covers the window, then its (zero) acceleration
    assert np.isnan(f.speed_rate[1, :20 + lag]).all() and np.isnan(f.closing_rate[1, :20 + lag]).all()
    np.testing.assert_allclose(f.speed_rate[1, 20 + lag:], 0.0, atol=1e-9)
    np.testing.assert_allclose(f.closing_rate[1, 20 + lag:], -1.0, atol=1e-9)  # ego decelerates, agent does not
    # describe(): floats where known, None where not
    agent, eg, _ = describe(f, 0, 30, CFG)
    assert agent.speed_rate is not None and abs(agent.speed_rate - 2.0) < 1e-9
    assert agent.closing_rate is not None and abs(agent.closing_rate + 3.0) < 1e-9
    assert eg.accel is not None and abs(eg.accel + 1.0) < 1e-9
    agent, eg, _ = describe(f, 0, lag - 1, CFG)
    assert agent.speed_rate is None and agent.closing_rate is None and eg.accel is None
    agent, _, _ = describe(f, 1, 20 + lag - 1, CFG)
    assert agent.speed_rate is None and agent.closing_rate is None


def test_v5_rates_need_presence_at_the_window_start_and_a_valid_ego():
    t = T
    valid = np.ones(len(t), bool)
    valid[40:80] = False  # unseen for 4 s: held for hold_s = 3 s, then absent
    ego_valid = np.ones(len(t), bool)
    ego_valid[60] = False
    ego = straight_track("ego", 0.0, 0.0, 10.0, t, valid=ego_valid, length=4.7)
    sc = make_scene([], t)
    sc = type(sc)(sc.source, sc.scene_id, sc.path, t, ego, (straight_track("gap", 20, 0.0, 12, t, valid=valid),),
                  sc.lanes)
    f = scene_features(sc, CFG)
    absent = ~f.present[0]
    assert absent[75] and f.present[0, 80]
    # ego invalid at 60: its accel is unknown at 60 (now) and 65 (the window start), known at 59, 61..64, 66
    nan_ego = np.flatnonzero(np.isnan(f.ego_accel[5:])) + 5
    assert list(nan_ego) == [60, 65]
    assert not f.present[0, 60] and np.isnan(f.speed_rate[0, [60, 65]]).all()  # no agent state without the ego
    assert np.isnan(f.closing_rate[0, [60, 65]]).all() and np.isfinite(f.speed_rate[0, [59, 61, 66]]).all()
    # the agent is back at step 80 with a history of 8 s, but was absent at 75: unknown until 85
    assert np.isnan(f.speed_rate[0, 80:85]).all() and np.isfinite(f.speed_rate[0, 85])
    assert np.isnan(f.speed_rate[0][absent]).all()
