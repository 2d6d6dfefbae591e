"""Scene model: resampling onto the 10 Hz grid, derived velocity, ego-frame conversion."""

from __future__ import annotations

import math

import numpy as np

from intentgate.data.config import SceneConfig
from intentgate.data.scene import derive_velocity, grid, resample_polyline, resample_track, to_ego_frame
from test_data_helpers import make_scene, straight_track


def test_resample_2hz_keyframes_to_10hz_interpolates():
    cfg = SceneConfig()
    t_src = np.arange(0.0, 4.01, 0.5)
    xy = np.c_[3.0 * t_src, np.zeros_like(t_src)]
    tr = resample_track("a", "vehicle", t_src, xy, np.zeros_like(t_src), None, np.ones(len(t_src), bool),
                        4.5, 1.8, grid(4.0, cfg), cfg)
    assert len(tr.xy) == 41 and tr.valid.all()
    np.testing.assert_allclose(tr.xy[:, 0], 3.0 * np.arange(41) * 0.1, atol=1e-9)
    np.testing.assert_allclose(tr.velocity[5:-5, 0], 3.0, atol=1e-9)


def test_long_gap_stays_invalid_and_nan_samples_are_dropped():
    cfg = SceneConfig()
    t_src = np.r_[np.arange(0, 1.01, 0.1), np.arange(2.5, 3.01, 0.1)]
    xy = np.c_[t_src, t_src * 0]
    xy[3] = np.nan
    tr = resample_track("a", "vehicle", t_src, xy, np.zeros(len(t_src)), None, np.ones(len(t_src), bool),
                        4.5, 1.8, grid(3.0, cfg), cfg)
    g = grid(3.0, cfg)
    assert not tr.valid[(g > 1.05) & (g < 2.45)].any()
    assert tr.valid[3]  # the NaN sample is bridged from its neighbours (gap 0.2 s < max_interp_gap_s)
    assert abs(tr.xy[3, 0] - 0.3) < 1e-9


def test_heading_interpolates_across_the_wrap():
    cfg = SceneConfig()
    t_src = np.array([0.0, 0.2])
    tr = resample_track("a", "vehicle", t_src, np.zeros((2, 2)), np.array([math.pi - 0.1, -math.pi + 0.1]),
                        None, np.ones(2, bool), 4.5, 1.8, grid(0.2, cfg), cfg)
    assert abs(abs(tr.heading[1]) - math.pi) < 1e-9


def test_to_ego_frame_rotates_into_heading():
    t = grid(1.0, SceneConfig())
    sc = make_scene([], t)
    ego = sc.ego
    turned = type(ego)(ego.track_id, ego.kind, ego.xy, np.full(len(t), math.pi / 2), ego.velocity, ego.valid,
                       ego.length, ego.width)
    sc2 = type(sc)(sc.source, sc.scene_id, sc.path, t, turned, ())
    p = to_ego_frame(sc2, 0, np.array([0.0, 10.0]))  # 10 m north of an ego heading north → ahead
    np.testing.assert_allclose(p, [10.0, 0.0], atol=1e-9)
    p = to_ego_frame(sc2, 0, np.array([-5.0, 0.0]))  # west of it → left
    np.testing.assert_allclose(p, [0.0, 5.0], atol=1e-9)


def test_derive_velocity_respects_runs():
    valid = np.array([1, 1, 1, 0, 1, 1], bool)
    xy = np.c_[np.arange(6.0), np.zeros(6)]
    v = derive_velocity(xy, valid, 0.1, 2)
    np.testing.assert_allclose(v[valid][:, 0], 10.0)
    assert np.isnan(v[3]).all()


def test_resample_polyline_spacing():
    p = resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0]]), 1.0)
    assert len(p) == 11 and np.allclose(np.diff(p[:, 0]), 1.0)


def test_straight_track_factory_is_consistent():
    t = grid(2.0, SceneConfig())
    tr = straight_track("a", 0, 0, 5.0, t)
    assert np.allclose(tr.speed(), 5.0)
