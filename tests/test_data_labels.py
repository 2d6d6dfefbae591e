"""Golden tests of the SPEC §3 labelling rule on hand-built 2.0 s futures, precedence, cap and split."""

from __future__ import annotations

import numpy as np
import pytest

from intentgate.data.config import LabelConfig
from intentgate.data.labels import FutureKinematics, cap_majority, label_future, label_window_explain, split_scenes

CFG = LabelConfig()
N = 21  # 2.0 s at 10 Hz, both ends included
DT = 0.1
T = np.arange(N) * DT


def fk(x, lat, speed, rng=None, valid=None, heading_off=0.0, half_width=1.75, lane_known=True):
    x, lat = np.broadcast_to(np.asarray(x, float), (N,)), np.broadcast_to(np.asarray(lat, float), (N,))
    rng = np.hypot(x, lat) if rng is None else rng
    return FutureKinematics.build(x, lat, rng, speed, DT, valid, half_width, heading_off, lane_known)


def test_merge_enters_ego_lane_closing_laterally():
    lat = 3.5 - 2.0 * T  # 2 m/s toward the ego lane centre
    assert label_future(fk(15.0, lat, 10.0), CFG) == "merge"
    e = label_window_explain(fk(15.0, lat, 10.0), CFG)
    assert e["label"] == "merge" and e["entry_step"] == 9 and e["lateral_rate"] >= CFG.merge_lateral_rate


def test_entering_ego_lane_without_lateral_closing_is_not_merge():
    half = np.r_[1.75, np.full(N - 1, 1.85)]  # the lane widens under a car at 1.8 m: no lateral motion
    assert label_future(fk(15.0, 1.8, 10.0, rng=np.full(N, 15.0), half_width=half), CFG) != "merge"


def test_merge_needs_the_ego_direction_and_motion():
    lat = 3.5 - 2.0 * T
    assert label_future(fk(15.0, lat, 10.0, heading_off=80.0), CFG) != "merge"  # crossing traffic
    assert label_future(fk(15.0, lat, 0.5), CFG) != "merge"  # not actually moving
    assert label_future(fk(15.0, lat, 10.0, lane_known=False), CFG) != "merge"  # ego lane unknown


def test_pass_sign_change_out_of_ego_lane():
    assert label_future(fk(5.0 - 8.0 * T, 3.5, 15.0), CFG) == "pass"
    assert label_future(fk(-6.0 + 8.0 * T, -3.5, 15.0), CFG) == "pass"
    assert label_future(fk(20.0 - 25.0 * T, -3.5, 12.0, heading_off=180.0), CFG) == "pass"  # oncoming


def test_sign_change_in_ego_lane_is_not_pass():
    assert label_future(fk(5.0 - 8.0 * T, 0.0, 15.0), CFG) != "pass"


def test_yield_decelerates_gap_not_shrinking():
    speed = 10.0 - 1.0 * T  # 2.0 m/s drop over 2 s
    x = 20.0 + 0.5 * T
    assert label_future(fk(x, 0.0, speed), CFG) == "yield"
    assert label_future(fk(20.0 - 3.0 * T, 0.0, speed), CFG) != "yield"  # gap shrinks


def test_block_holds_corridor_ahead_constant_speed_gap_not_growing():
    assert label_future(fk(12.0 - 0.5 * T, 0.0, 8.0), CFG) == "block"
    assert label_future(fk(12.0 + 3.0 * T, 0.0, 8.0), CFG) == "uncertain"  # gap grows
    assert label_future(fk(12.0, 0.0, 8.0 + 0.8 * T), CFG) == "uncertain"  # |Δv| = 1.6 m/s
    assert label_future(fk(-12.0, 0.0, 8.0), CFG) == "uncertain"  # behind, not ahead
    assert label_future(fk(12.0, 0.0, 8.0, lane_known=False), CFG) == "uncertain"


def test_uncertain_otherwise():
    assert label_future(fk(30.0, 7.0, 10.0), CFG) == "uncertain"


def test_precedence_merge_over_pass_yield_block():
    lat = 3.5 - 2.0 * T
    x = 3.0 - 4.0 * T  # also changes sign
    speed = 10.0 - 1.0 * T  # also decelerates
    assert label_future(fk(x, lat, speed), CFG) == "merge"


def test_precedence_pass_over_yield():
    x = 2.0 - 2.0 * T  # sign change, range: |x| shrinks then grows
    speed = 10.0 - 1.0 * T
    f = fk(x, 3.5, speed, rng=np.full(N, 5.0))  # gap constant → yield also holds
    e = label_window_explain(f, CFG)
    assert e["pass"] and e["yield"] and e["label"] == "pass"


def test_precedence_yield_over_block():
    speed = 10.0 - 0.4 * T  # 0.8 m/s: not a yield at the default threshold
    f = fk(15.0, 0.0, speed, rng=np.full(N, 15.0))
    assert label_future(f, CFG) == "block"
    lowered = LabelConfig(yield_decel=0.5)
    assert label_future(f, lowered) == "yield"


def test_unknown_ego_lane_blocks_pass():
    assert label_future(fk(5.0 - 8.0 * T, 3.5, 15.0, lane_known=False), CFG) != "pass"


def test_unobserved_end_is_refused():
    valid = np.ones(N, bool)
    valid[-1] = False
    with pytest.raises(ValueError):
        label_future(fk(10.0, 0.0, 5.0, valid=valid), CFG)


def test_cap_is_deterministic_and_order_free():
    labels = ["uncertain"] * 50 + ["pass"] * 10 + ["block"] * 3
    keys = [f"k{i}" for i in range(len(labels))]
    keep = cap_majority(labels, keys, CFG)
    assert keep[:50].sum() == 20 and keep[50:].all()
    perm = np.random.default_rng(0).permutation(len(labels))
    keep_p = cap_majority([labels[i] for i in perm], [keys[i] for i in perm], CFG)
    kept_p = {keys[i] for i, k in zip(perm, keep_p, strict=True) if k}
    assert kept_p == {k for k, m in zip(keys, keep, strict=True) if m}
    assert cap_majority(labels, keys, LabelConfig(majority_cap=10.0)).all()


def test_split_by_scene_fixed_seed_disjoint():
    scenes = {"a": [f"a/{i}" for i in range(10)], "b": [f"b/{i}" for i in range(5)], "c": ["c/0"]}
    s1, s2 = split_scenes(scenes, CFG), split_scenes(scenes, CFG)
    assert s1 == s2
    assert sum(v == "val" for k, v in s1.items() if k.startswith("a/")) == 2
    assert sum(v == "val" for k, v in s1.items() if k.startswith("b/")) == 1
    assert s1["c/0"] == "train"
    other = split_scenes(scenes, LabelConfig(seed=1))
    assert sum(v == "val" for v in other.values()) == 3
