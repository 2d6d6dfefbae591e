"""Corpus build / stats on a bounded real subset (4 sources): layout, schema, metadata, CLI contract,
atomic writes, byte-identical rebuilds, local vs Ray identity; the full build is marked slow."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from intentgate.cli import main
from intentgate.data.config import SCHEMA_VERSION, CorpusConfig
from intentgate.data.corpus import WINDOW_COLUMNS, build_corpus
from intentgate.serialize import parse_record
from intentgate.types import LABELS
from test_data_helpers import DATA, need_data

FILES = (
    "scenarionet/waymo",
    "commonroad/ngsim/USA_US101-11_1_T-1.xml",
    "commonroad/ngsim/USA_Lanker-2_4_T-1.xml",
    "kitti-tracking/label/0004.txt", "kitti-tracking/oxts/0004.txt", "kitti-tracking/calib/0004.txt",
    "av2/forecasting",
)


@pytest.fixture(scope="module")
def subset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("subset")
    for rel in FILES:
        src = need_data(*rel.split("/"))
        dst = root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy(src, dst)
    return root


@pytest.fixture(scope="module")
def built(subset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corpus")
    assert main(["corpus", "build", str(subset), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    return out


def test_layout_schema_and_metadata(built: Path):
    import pyarrow.parquet as pq

    assert sorted(p.name for p in built.iterdir()) == ["interactions.parquet", "manifest.json",
                                                       "nominal_scenes.json", "windows.parquet"]
    pf = pq.ParquetFile(built / "windows.parquet")
    assert [f.name for f in pf.schema_arrow] == [c for c, _ in WINDOW_COLUMNS]
    meta = pf.schema_arrow.metadata
    assert meta[b"schema_version"].decode() == SCHEMA_VERSION
    assert meta[b"config_hash"].decode() == CorpusConfig().content_hash()
    t = pf.read().to_pydict()
    assert set(t["label"]) <= set(LABELS) and set(t["split"]) <= {"train", "val"}
    for v1, v2, lane, occ in list(zip(t["record_v1"], t["record_v2"], t["lane"], t["occluded"],
                                      strict=True))[::50]:
        r1, r2 = parse_record(v1), parse_record(v2)
        assert r1.lane == lane == r2.lane and r1.occluded == occ
    it = pq.read_table(built / "interactions.parquet")
    assert it.column_names == ["source", "scene_id", "agent_id", "kind", "t0"]
    assert it.schema.metadata[b"config_hash"] == meta[b"config_hash"]


def test_stats_contract(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    js = tmp_path / "stats.json"
    assert main(["corpus", "stats", str(built), "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert set(s) == {"windows", "tracks", "scenes", "by_label", "by_source", "split", "interactions",
                      "nominal_scenes", "schema_version", "config_hash"}
    assert set(s["by_label"]) == set(LABELS) and sum(s["by_label"].values()) == s["windows"]
    assert sum(s["by_source"].values()) == s["windows"]
    assert len(s["by_source"]) == 4
    assert not set(s["split"]["train_scenes"]) & set(s["split"]["val_scenes"])
    assert s["scenes"] == len(s["split"]["train_scenes"]) + len(s["split"]["val_scenes"])
    assert s["interactions"] > 0
    out = capsys.readouterr().out
    assert "uncertain" in out and "share" in out


def test_rebuild_is_byte_identical_and_leaves_no_temp_files(subset: Path, built: Path, tmp_path: Path):
    out = tmp_path / "again"
    build_corpus(subset, out, workers=2, quiet=True)  # a process pool this time
    for name in ("windows.parquet", "interactions.parquet", "nominal_scenes.json", "manifest.json"):
        assert (out / name).read_bytes() == (built / name).read_bytes(), name
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_ray_engine_identical_to_local(subset: Path, built: Path, tmp_path: Path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    assert main(["corpus", "build", str(subset), "--out", str(out), "--engine", "ray", "--workers", "2",
                 "--quiet"]) == 0
    for name in ("windows.parquet", "interactions.parquet", "nominal_scenes.json", "manifest.json"):
        assert (out / name).read_bytes() == (built / name).read_bytes(), name


@pytest.mark.parametrize("argv", [["corpus", "--help"], ["corpus", "build", "--help"],
                                  ["corpus", "stats", "--help"], ["bench", "corpus", "--help"]])
def test_help(argv: list[str], capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0 and "usage" in capsys.readouterr().out


def test_missing_data_folder_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    assert main(["corpus", "build", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_full_corpus_on_shared_data(tmp_path: Path):
    need_data()
    rep = build_corpus(DATA, tmp_path / "full", quiet=True)
    from intentgate.data.corpus import corpus_stats

    s = corpus_stats(tmp_path / "full")
    assert len(s["by_source"]) >= 4 and all(s["by_label"][lab] > 0 for lab in LABELS)
    assert s["windows"] >= 3000 and s["nominal_scenes"] >= 1 and rep.interactions > 100
    assert not set(s["split"]["train_scenes"]) & set(s["split"]["val_scenes"])
