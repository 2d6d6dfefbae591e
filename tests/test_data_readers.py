"""Every reader on the real files under ../shared/data (skipped with a reason where absent)."""

from __future__ import annotations

import numpy as np
import pytest

from intentgate.data.config import CorpusConfig
from intentgate.data.features import scene_features
from intentgate.data.readers import Reader, get_reader, reader_names, register_reader
from intentgate.data.scene import KINDS, to_ego_frame
from test_data_helpers import DATA, need_data

CFG = CorpusConfig()


def _check_scene(sc, source: str) -> None:
    assert sc.source == source and sc.scene_id.startswith(source + "/")
    np.testing.assert_allclose(np.diff(sc.t), 0.1, atol=1e-6)
    assert sc.ego.valid.mean() >= 0.9 and len(sc.ego.xy) == len(sc.t)
    assert sc.agents and all(a.kind in KINDS for a in sc.agents)
    assert any(a.kind == "vehicle" for a in sc.agents)
    for a in sc.agents:
        assert np.isfinite(a.xy[a.valid]).all() and np.isfinite(a.velocity[a.valid]).all()
    f = scene_features(sc, CFG)
    assert f.present.any()


def test_registry_refuses_duplicates():
    assert set(reader_names()) == {"scenarionet", "av2", "commonroad", "kitti"}
    with pytest.raises(ValueError):  # reserved before its module is imported …
        register_reader(Reader("kitti", lambda root: [], lambda item, cfg: []))
    get_reader("kitti")
    with pytest.raises(ValueError):  # … and taken after
        register_reader(Reader("kitti", lambda root: [], lambda item, cfg: []))
    with pytest.raises(KeyError):
        get_reader("nope")


@pytest.mark.parametrize("sub,source", [("nuscenes-mini", "scenarionet-nuscenes"),
                                        ("waymo", "scenarionet-waymo")])
def test_scenarionet(sub: str, source: str):
    need_data("scenarionet", sub)
    items = [i for i in get_reader("scenarionet").discover(DATA) if f"/{sub}/" in i]
    assert items
    sc = get_reader("scenarionet").read(items[0], CFG)[0]
    _check_scene(sc, source)
    assert sc.lanes and sc.lines
    kinds = {ln.kind for ln in sc.lines}
    assert any(k.endswith("_white") for k in kinds) and any(k.endswith("_yellow") for k in kinds)
    assert any(k.startswith("broken") for k in kinds) and any(k.startswith("solid") for k in kinds)


def test_scenarionet_nuscenes_all_ten_scenes():
    need_data("scenarionet", "nuscenes-mini")
    items = [i for i in get_reader("scenarionet").discover(DATA) if "/nuscenes-mini/" in i]
    assert len(items) == 10


def test_av2_sensor_and_forecasting():
    need_data("av2")
    items = get_reader("av2").discover(DATA)
    got = {get_reader("av2").read(i, CFG)[0].source for i in items}
    assert got == {"av2-sensor", "av2-forecasting"}
    for it in items:
        sc = get_reader("av2").read(it, CFG)[0]
        _check_scene(sc, sc.source)
        assert sc.lanes and (np.concatenate([ln.width for ln in sc.lanes]) > 1.5).mean() > 0.9


def test_av2_sensor_boxes_into_city_frame():
    """An annotation at (tx, ty) in the ego frame lands back at (tx, ty) after to_ego_frame."""
    pf = pytest.importorskip("pyarrow.feather")
    log = next(p for p in need_data("av2", "sensor").iterdir() if p.is_dir())
    sc = get_reader("av2").read(str(log), CFG)[0]
    ann = pf.read_table(log / "annotations.feather").to_pandas()
    first = ann[ann.timestamp_ns == ann.timestamp_ns.min()]
    row = first[first.category == "REGULAR_VEHICLE"].iloc[0]
    tr = next(a for a in sc.agents if a.track_id == row.track_uuid)
    p = to_ego_frame(sc, 0, tr.xy[0])
    np.testing.assert_allclose(p, [row.tx_m, row.ty_m], atol=0.05)


def test_commonroad_ngsim():
    need_data("commonroad", "ngsim")
    items = get_reader("commonroad").discover(DATA)
    # 30 files of the 2020a collections; the 2018b folder (36 files, where present) is found by the same walk
    assert len([i for i in items if "/ngsim-2018b/" not in i]) == 30
    if (DATA / "commonroad" / "ngsim-2018b").is_dir():
        assert len([i for i in items if "/ngsim-2018b/" in i]) == 36
    sc = get_reader("commonroad").read(next(i for i in items if "US101-11" in i), CFG)[0]
    _check_scene(sc, "commonroad-ngsim")
    assert sc.lanes


def test_kitti_camera_to_ego_frame():
    need_data("kitti-tracking")
    items = get_reader("kitti").discover(DATA)
    assert len(items) == 21
    sc = get_reader("kitti").read(items[0], CFG)[0]
    _check_scene(sc, "kitti")
    assert not sc.lanes
    # seq 0000, frame 0, track 0 (Van): camera x=-4.55 (left), z=13.41 (ahead), y=1.86 (down, box bottom)
    tr = next(a for a in sc.agents if a.track_id == "0")
    p = to_ego_frame(sc, 0, tr.xy[0])
    assert 13.5 < p[0] < 15.5  # camera→IMU adds the ~1 m lever arm forward
    assert 4.0 < p[1] < 4.8  # + left
