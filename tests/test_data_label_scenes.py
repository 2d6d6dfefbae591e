"""The lane-relative labelling rule on hand-built scenes: parked and crossing cars, a lead car on a curve,
the ego's own lane change, truncated tracks, contradicted velocities, duplicate scenes."""

from __future__ import annotations

import numpy as np

from intentgate.data.config import CorpusConfig, LabelConfig, SceneConfig
from intentgate.data.corpus import label_windows
from intentgate.data.features import scene_features
from intentgate.data.labels import find_duplicates, scene_fingerprint, split_scenes
from intentgate.data.mining import mine_interactions
from intentgate.data.scene import Scene, Track, grid, resample_track
from test_data_helpers import make_scene, straight_track

CFG = CorpusConfig()
T = grid(12.0, SceneConfig())


def labels_of(sc: Scene, aid: str) -> dict[float, str]:
    rows, _ = label_windows(sc, scene_features(sc, CFG), CFG)
    return {r[3]: r[5] for r in rows if r[2] == aid}


def path_track(tid: str, s: np.ndarray, path, length: float = 4.5) -> Track:
    """A track moving along ``path(s) -> (xy (n, 2), heading (n,))`` at arc lengths ``s`` (n,)."""
    xy, h = path(s)
    v = np.gradient(xy, T, axis=0)
    return Track(tid, "vehicle", xy, h, v, np.ones(len(s), bool), length, 1.8)


def test_a_real_merge_is_merge():
    merger = straight_track("mrg", 15, 3.5, 10, T, vy=-0.7, heading=-0.07)
    sc = make_scene([merger], T)
    assert "merge" in labels_of(sc, "mrg").values()
    assert [i.kind for i in mine_interactions(sc, scene_features(sc, CFG), CFG)] == ["merge"]


def test_parked_car_beside_the_road_never_merges():
    # parked at the lane line, its position jitters inward (0.3 m/s) while it stands still
    parked = straight_track("prk", 60, 2.4, 0.0, T, vy=-0.3)
    sc = make_scene([parked], T)
    assert "merge" not in labels_of(sc, "prk").values()
    assert not [i for i in mine_interactions(sc, scene_features(sc, CFG), CFG) if i.kind == "merge"]


def test_crossing_car_through_or_leaving_the_corridor_never_merges():
    through = straight_track("crs", 40, 8.0, 0.0, T, vy=-3.0, heading=-np.pi / 2)
    leaving = straight_track("lv", 40, -1.0, 0.0, T, vy=-3.0, heading=-np.pi / 2)
    sc = make_scene([through, leaving], T)
    assert "merge" not in labels_of(sc, "crs").values()
    assert "merge" not in labels_of(sc, "lv").values()


def _bend(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A road that bends left on a 120 m radius for 60 m, then runs straight."""
    r, arc = 120.0, 60.0
    a = np.minimum(s, arc) / r
    xy = np.c_[r * np.sin(a), r * (1 - np.cos(a))]
    rest = np.maximum(s - arc, 0.0)
    xy = xy + rest[:, None] * np.c_[np.cos(a), np.sin(a)]
    return xy, a


def test_lead_car_on_a_curve_is_not_merge_without_a_map():
    ego = path_track("ego", 10.0 * T, _bend, length=4.7)
    lead = path_track("lead", 30.0 + 10.0 * T, _bend)
    sc = Scene("test", "test/bend", "<memory>", T, ego, (lead,), ())
    labels = labels_of(sc, "lead")
    assert labels and "merge" not in labels.values()
    assert "block" in labels.values()  # it holds the ego lane ahead at constant speed


def test_ego_lane_change_is_not_a_merge():
    # the (pseudo-)ego changes into the left lane between 3 s and 6 s; a car ahead in that lane keeps it
    y = np.clip((T - 3.0) / 3.0, 0.0, 1.0) * 3.5
    xy = np.c_[10.0 * T, y]
    vy = np.gradient(y, T)
    ego = Track("ego", "vehicle", xy, np.arctan2(vy, 10.0), np.c_[np.full(len(T), 10.0), vy],
                np.ones(len(T), bool), 4.7, 1.9)
    lead = straight_track("lead", 25, 3.5, 10, T)
    sc = make_scene([lead], T)
    sc = Scene(sc.source, sc.scene_id, sc.path, T, ego, sc.agents, sc.lanes)
    labels = labels_of(sc, "lead")
    assert labels and "merge" not in labels.values()
    assert not [i for i in mine_interactions(sc, scene_features(sc, CFG), CFG) if i.kind == "merge"]


def test_truncated_future_is_skipped_and_counted():
    valid = T <= 6.0
    lead = straight_track("lead", 20, 0.0, 10, T, valid=valid)
    sc = make_scene([lead], T)
    rows, diag = label_windows(sc, scene_features(sc, CFG), CFG)
    ts = sorted(r[3] for r in rows if r[2] == "lead")
    assert ts and max(ts) == 4.0  # 4.0 + 2.0 = 6.0 is the last observed step
    assert diag["truncated"] == 4  # t = 4.5, 5.0, 5.5, 6.0 end inside the horizon


def test_zero_velocity_on_the_last_sample_is_repaired_and_not_a_yield():
    # annotated velocity says the car stops on its last sample; its positions keep 10 m/s
    ts = np.arange(0.0, 6.05, 0.1)
    xy = np.c_[20.0 + 10.0 * ts, np.zeros(len(ts))]
    vel = np.c_[np.r_[np.full(len(ts) - 1, 10.0), 0.0], np.zeros(len(ts))]
    t_grid = grid(6.0, SceneConfig())
    lead = resample_track("lead", "vehicle", ts, xy, np.zeros(len(ts)), vel, np.ones(len(ts), bool), 4.5, 1.8,
                          t_grid, SceneConfig())
    assert lead.velocity_repaired == 1 and abs(lead.speed()[-1] - 10.0) < 1e-6
    sc = make_scene([lead], t_grid)
    rows, diag = label_windows(sc, scene_features(sc, CFG), CFG)
    assert diag["velocities_repaired"] == 1
    assert rows and all(r[5] != "yield" for r in rows)


def test_annotated_velocity_within_tolerance_is_kept():
    ts = np.arange(0.0, 3.05, 0.1)
    xy = np.c_[10.0 * ts, np.zeros(len(ts))]
    vel = np.c_[np.full(len(ts), 10.5), np.zeros(len(ts))]
    tr = resample_track("a", "vehicle", ts, xy, np.zeros(len(ts)), vel, np.ones(len(ts), bool), 4.5, 1.8,
                        grid(3.0, SceneConfig()), SceneConfig())
    assert tr.velocity_repaired == 0 and np.allclose(tr.speed(), 10.5)


def test_duplicate_scenes_are_dropped_before_the_split():
    lc = LabelConfig()
    base = make_scene([straight_track("a", 20, 3.5, 8, T)], T)
    fp = scene_fingerprint(base.ego.xy, np.concatenate([a.xy for a in base.agents]), lc)
    other = make_scene([straight_track("a", 20, 3.5, 12, T)], T)
    fp_other = scene_fingerprint(other.ego.xy, np.concatenate([a.xy for a in other.agents]), lc)
    fps = {"s/copy-b": ("s", *fp), "s/copy-a": ("s", *fp), "s/other": ("s", *fp_other),
           "t/copy-c": ("t", *fp)}
    dups = find_duplicates(fps, lc)
    # a copy in another source (folder) is one too: de-duplication runs across every folder
    assert [(d["scene_id"], d["duplicate_of"]) for d in dups] == [("s/copy-b", "s/copy-a"), ("t/copy-c", "s/copy-a")]
    kept = [s for s in fps if s not in {d["scene_id"] for d in dups}]
    split = split_scenes({"s": [k for k in kept if k.startswith("s/")]}, lc)
    assert "s/copy-b" not in split and set(split) == {"s/copy-a", "s/other"}
    # the same traffic seen from another ego is not a duplicate
    swapped = scene_fingerprint(base.agents[0].xy, base.ego.xy, lc)
    assert find_duplicates({"s/x": ("s", *fp), "s/y": ("s", *swapped)}, lc) == []


def test_issue_examples_on_nuscenes():
    """scene-0061 agent 22907d34… (parked 42 m to the side) at t = 11.0 s is no merge; scene-0103 agent
    9c5151b3… at t = 3.5 s (annotated 9.89 → 0 m/s on its last sample, positions 11.1 m/s) is no yield."""
    from intentgate.data.corpus import process_item
    from test_data_helpers import need_data

    base = need_data("scenarionet", "nuscenes-mini")
    for scene, agent, t, not_label in (("scene-0061", "22907d34", 11.0, "merge"),
                                       ("scene-0103", "9c5151b3", 3.5, "yield")):
        path = next(p for p in sorted(base.glob("*.pkl")) if scene in p.name)
        res = process_item("scenarionet", str(path), CFG)
        assert res.error is None
        rows = [r for sc in res.scenes for r in sc.rows if r[2].startswith(agent) and r[3] == t]
        assert len(rows) == 1 and rows[0][5] != not_label, (scene, rows[0][5] if rows else None)


def _mirrored(sc: Scene) -> Scene:
    """``sc`` reflected across the world x axis (y, lateral velocity and heading change sign)."""
    import dataclasses

    def flip(tr: Track) -> Track:
        return dataclasses.replace(tr, xy=tr.xy * [1.0, -1.0], heading=-tr.heading, velocity=tr.velocity * [1.0, -1.0])

    lanes = tuple(dataclasses.replace(ln, centre=ln.centre * [1.0, -1.0],
                                      left_line=ln.right_line, right_line=ln.left_line) for ln in sc.lanes)
    return dataclasses.replace(sc, ego=flip(sc.ego), agents=tuple(flip(a) for a in sc.agents), lanes=lanes)


def test_a_mirrored_scene_has_the_same_labels_and_the_mirrored_records():
    """The premise of `TrainConfig.mirror`: reflecting a scene left for right leaves every window's label
    as it was and turns its record into ``mirror_record`` of the original (the describer, the lane words
    and the heading sign agree with the serializer's reflection)."""
    from intentgate.serialize import mirror_record, reencode

    agents = [straight_track("mrg", 15, 3.5, 10, T, vy=-0.7, heading=-0.07),  # merges from the left
              straight_track("pas", -20, -3.5, 14, T),  # overtakes on the right
              straight_track("yld", 25, 0.2, 12, T, vy=0.02),  # lead car, brakes below
              straight_track("onc", 90, 3.6, -9, T, heading=np.pi)]  # oncoming on the left
    yld = agents[2]
    v = np.where(T > 4.0, np.maximum(12.0 - 3.0 * (T - 4.0), 4.0), 12.0)
    x = 25 + np.concatenate([[0.0], np.cumsum(v[1:] * np.diff(T))])
    agents[2] = Track("yld", "vehicle", np.c_[x, yld.xy[:, 1]], yld.heading, np.c_[v, yld.velocity[:, 1]],
                      yld.valid, yld.length, yld.width)
    ego = straight_track("ego", 0.0, 0.3, 10.0, T, vy=0.05, heading=0.005, length=4.7)
    sc = Scene("test", "test/mirror", "<memory>", T, ego, tuple(agents), make_scene([], T).lanes)
    rows, _ = label_windows(sc, scene_features(sc, CFG), CFG)
    mrows, _ = label_windows(_mirrored(sc), scene_features(_mirrored(sc), CFG), CFG)
    assert {r[5] for r in rows} >= {"merge", "pass", "yield"}
    key = {(r[2], r[3]): r for r in mrows}
    assert sorted(key) == sorted((r[2], r[3]) for r in rows)
    lanes = set()
    for r in rows:
        m = key[(r[2], r[3])]
        assert m[5] == r[5], (r[2], r[3])
        assert reencode(m[7], 4) == mirror_record(reencode(r[7], 4)), (r[7], m[7])
        lanes.add(r[14])
    assert {"left", "right"} <= lanes
