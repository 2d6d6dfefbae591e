"""Bad input: damaged copies of real files in a temp dir are reported (file + reason), skipped, or fail
the build under --strict; a failed build never writes a partial corpus."""

from __future__ import annotations

import json
import pickle
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from intentgate.cli import main
from intentgate.data.config import CorpusConfig
from intentgate.data.corpus import CorpusError, build_corpus, process_item
from intentgate.data.readers import get_reader
from intentgate.data.scene import SceneError
from test_data_helpers import need_data

NUSC = ("scenarionet", "nuscenes-mini", "scene-0757.pkl")
CFG = CorpusConfig()


def _load(p: Path) -> dict:
    with open(p, "rb") as fh:
        return pickle.load(fh)


def _dump(d: dict, p: Path) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as fh:
        pickle.dump(d, fh)
    return p


@pytest.fixture()
def damaged_root(tmp_path: Path) -> Path:
    """A data root with one good scene and one damaged file of each kind."""
    src = need_data(*NUSC)
    root = tmp_path / "data"
    base = root / "scenarionet" / "nuscenes-mini"
    base.mkdir(parents=True)
    shutil.copy(src, base / "good.pkl")
    raw = src.read_bytes()
    (base / "truncated.pkl").write_bytes(raw[: len(raw) // 2])
    d = _load(src)
    del d["tracks"][d["metadata"]["sdc_id"]]
    _dump(d, base / "noego.pkl")
    return root


def test_truncated_pickle_reports_file_and_reason(damaged_root: Path):
    p = damaged_root / "scenarionet" / "nuscenes-mini" / "truncated.pkl"
    with pytest.raises(SceneError) as exc:
        get_reader("scenarionet").read(str(p), CFG)
    assert exc.value.path == str(p) and "unpickle" in exc.value.reason


def test_no_ego_track(damaged_root: Path):
    p = damaged_root / "scenarionet" / "nuscenes-mini" / "noego.pkl"
    res = process_item("scenarionet", str(p), CFG)
    assert res.error == "no ego track" and res.damaged


def test_nan_gaps_and_unknown_types_are_issues(tmp_path: Path):
    src = need_data(*NUSC)
    d = _load(src)
    vid = sorted(k for k, v in d["tracks"].items() if v["type"] == "VEHICLE" and k != d["metadata"]["sdc_id"])
    d["tracks"][vid[0]]["state"]["position"][10:20] = np.nan
    d["tracks"][vid[1]]["type"] = "HOVERCRAFT"
    p = _dump(d, tmp_path / "scenarionet" / "nuscenes-mini" / "nan.pkl")
    sc = get_reader("scenarionet").read(str(p), CFG)[0]
    assert any("non-finite" in i and vid[0] in i for i in sc.issues)
    assert any("HOVERCRAFT" in i for i in sc.issues)
    assert vid[1] not in {a.track_id for a in sc.agents}
    tr = next(a for a in sc.agents if a.track_id == vid[0])
    assert not np.isnan(tr.xy[tr.valid]).any()
    with pytest.raises(CorpusError, match="HOVERCRAFT"):
        build_corpus(tmp_path, tmp_path / "out", strict=True, workers=1, quiet=True)
    assert not (tmp_path / "out" / "windows.parquet").exists()
    rep = build_corpus(tmp_path, tmp_path / "out", strict=False, workers=1, quiet=True)
    man = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert rep.windows > 0 and any("HOVERCRAFT" in i["issue"] for i in man["issues"])


def test_non_strict_skips_and_records_strict_fails_without_writing(damaged_root: Path, tmp_path: Path):
    out = tmp_path / "corpus"
    rep = build_corpus(damaged_root, out, workers=1, quiet=True)
    skipped = dict(rep.skipped)
    assert "unpickle" in skipped["scenarionet/nuscenes-mini/truncated.pkl"]
    assert skipped["scenarionet/nuscenes-mini/noego.pkl"] == "no ego track"
    man = json.loads((out / "manifest.json").read_text())
    assert {s["file"] for s in man["skipped"]} == set(skipped)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    rc = main(["corpus", "build", str(damaged_root), "--out", str(out), "--strict", "--quiet"])
    assert rc == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # untouched, no temp files left
    out2 = tmp_path / "never"
    assert main(["corpus", "build", str(damaged_root), "--out", str(out2), "--strict", "--quiet"]) == 1
    assert not out2.exists() or not any(out2.iterdir())


def test_truncated_commonroad_xml(tmp_path: Path):
    src = need_data("commonroad", "ngsim", "USA_US101-11_1_T-1.xml")
    p = tmp_path / "commonroad" / "broken.xml"
    p.parent.mkdir(parents=True)
    raw = src.read_bytes()
    p.write_bytes(raw[: len(raw) // 3])
    res = process_item("commonroad", str(p), CFG)
    assert res.error and "XML" in res.error and res.damaged


def test_missing_optional_dependency(monkeypatch: pytest.MonkeyPatch):
    src = need_data("commonroad", "ngsim", "USA_US101-11_1_T-1.xml")
    monkeypatch.setitem(sys.modules, "commonroad.common.file_reader", None)
    res = process_item("commonroad", str(src), CFG)
    assert res.error and "commonroad-io" in res.error and "not installed" in res.error


def _kitti_copy(tmp_path: Path) -> Path:
    base = need_data("kitti-tracking")
    root = tmp_path / "kitti-tracking"
    for sub in ("label", "oxts", "calib"):
        (root / sub).mkdir(parents=True)
        shutil.copy(base / sub / "0003.txt", root / sub / "0003.txt")
    return root


def test_kitti_missing_oxts_is_no_ego(tmp_path: Path):
    root = _kitti_copy(tmp_path)
    (root / "oxts" / "0003.txt").unlink()
    res = process_item("kitti", str(root / "label" / "0003.txt"), CFG)
    assert res.error and res.error.startswith("no ego track")


def test_kitti_truncated_label_line(tmp_path: Path):
    root = _kitti_copy(tmp_path)
    lab = root / "label" / "0003.txt"
    text = lab.read_text()
    lab.write_text(text[: len(text) // 2 + 7])
    res = process_item("kitti", str(lab), CFG)
    assert res.error and "truncated" in res.error


def test_corrupt_av2_feather(tmp_path: Path):
    src = need_data("av2", "sensor")
    log = next(p for p in src.iterdir() if p.is_dir())
    dst = tmp_path / "av2" / "sensor" / log.name
    shutil.copytree(log / "map", dst / "map")
    raw = (log / "annotations.feather").read_bytes()
    (dst / "annotations.feather").write_bytes(raw[:1000])
    shutil.copy(log / "city_SE3_egovehicle.feather", dst / "city_SE3_egovehicle.feather")
    res = process_item("av2", str(dst), CFG)
    assert res.error and "feather" in res.error
