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
                      "nominal_scenes", "schema_version", "config_hash", "positive_tracks", "split_by_source",
                      "merged_scenes", "duplicate_scenes", "pseudo_ego_scenes"}
    comp = s["split_by_source"]  # the per-source composition of each split
    assert sum(c["windows"] for sp in comp.values() for c in sp.values()) == s["windows"]
    assert sum(c["scenes"] for sp in comp.values() for c in sp.values()) == s["scenes"]
    assert sum(c["positive_tracks"] for sp in comp.values() for c in sp.values()) == s["positive_tracks"]
    assert set(s["by_label"]) == set(LABELS) and sum(s["by_label"].values()) == s["windows"]
    assert sum(s["by_source"].values()) == s["windows"]
    assert len(s["by_source"]) == 4
    assert not set(s["split"]["train_scenes"]) & set(s["split"]["val_scenes"])
    assert s["scenes"] == len(s["split"]["train_scenes"]) + len(s["split"]["val_scenes"])
    assert s["interactions"] > 0
    out = capsys.readouterr().out
    assert "uncertain" in out and "share" in out and "positive tracks" in out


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


V5_COLUMNS = (("record_v5", "string"), ("speed_rate", "float64"), ("closing_rate", "float64"),
              ("ego_accel", "float64"))


def test_v5_columns_are_appended_after_the_v1_schema():
    from test_intent_synth import COLUMNS as V1_COLUMNS  # the pre-v5 schema, in order

    assert tuple(c for c, _ in WINDOW_COLUMNS[:len(V1_COLUMNS)]) == V1_COLUMNS
    assert WINDOW_COLUMNS[len(V1_COLUMNS):] == V5_COLUMNS
    assert SCHEMA_VERSION == "1.1"


def test_built_corpus_has_v5_columns(built: Path):
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(built / "windows.parquet")
    types = {f.name: f.type for f in pf.schema_arrow}
    assert types["record_v5"] == pa.string()
    assert all(types[c] == pa.float64() for c in ("speed_rate", "closing_rate", "ego_accel"))
    t = pf.read(columns=["record_v5", "speed_rate", "closing_rate", "ego_accel", "history_s"]).to_pydict()
    sr, cr, ea = (np.array(t[c], float) for c in ("speed_rate", "closing_rate", "ego_accel"))
    assert all(isinstance(r, str) and r for r in t["record_v5"])
    assert (np.isnan(sr) == np.isnan(cr)).all()  # both need the same past state
    assert 0.0 < np.isnan(sr).mean() < 0.5 and np.isfinite(ea).mean() > 0.5
    assert (np.array(t["history_s"])[np.isfinite(sr)] >= 0.5 - 1e-9).all()  # a known rate has a full window
    assert np.nanmax(np.abs(sr)) < 50  # m/s², finite differences of resampled speeds, not garbage


def test_label_windows_writes_v5_record_and_rates():
    import math

    import numpy as np

    from intentgate.config import SerializerConfig
    from intentgate.data.config import SceneConfig
    from intentgate.data.corpus import label_windows
    from intentgate.data.features import describe, scene_features
    from intentgate.data.scene import grid
    from intentgate.serialize import serialize
    from test_data_helpers import make_scene, straight_track

    cfg = CorpusConfig()
    t = grid(12.0, SceneConfig())
    young = np.zeros(len(t), bool)
    young[3:] = True  # first seen at 0.3 s: the window at t = 0.5 s has no full rate window yet
    sc = make_scene([straight_track("lead", 20, 0.0, 12, t, valid=young)], t)
    f = scene_features(sc, cfg)
    rows, _ = label_windows(sc, f, cfg)
    names = [c for c, _ in WINDOW_COLUMNS]
    assert rows and all(len(r) == len(names) for r in rows)
    by_t = {r[3]: dict(zip(names, r, strict=True)) for r in rows}
    first, later = by_t[0.5], by_t[2.0]
    assert all(math.isnan(first[c]) for c in ("speed_rate", "closing_rate")) and first["ego_accel"] == 0.0
    assert later["speed_rate"] == 0.0 and later["closing_rate"] == 0.0 and later["ego_accel"] == 0.0
    k = int(round(2.0 / cfg.scene.dt))
    agent, ego, pi = describe(f, 0, k, cfg)
    assert later["record_v5"] == serialize(agent, ego, pi, SerializerConfig(version=5))
    assert later["record_v2"] == serialize(agent, ego, pi, SerializerConfig(version=2))


def test_old_corpus_refuses_record_v5_but_still_derives_v3(tmp_path: Path):
    from intentgate.intent.splits import load_split
    from test_intent_synth import make_corpus

    old = make_corpus(tmp_path / "old")  # the pre-v5 schema: no record_v5 column
    with pytest.raises(ValueError, match=r"predates record_v5.*rebuild it with `intentgate corpus build`"):
        load_split(old, "train", "record_v5")
    assert len(load_split(old, "train", "record_v3").records) == len(load_split(old, "train").records) > 0


def test_bench_corpus_compares_the_engines_outputs(subset: Path, built: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch):
    """`bench corpus` prints windows/s per engine and whether their outputs are byte-identical (the SHA-256 of every
    data file); outputs that differ are named and exit 1."""
    import intentgate.data.cli as dcli

    j = tmp_path / "b.json"
    assert main(["bench", "corpus", str(subset), "--engines", "local,local", "--workers", "1", "--json", str(j)]) == 0
    res = json.loads(j.read_text())
    want = json.loads((built / "manifest.json").read_text())["content_sha256"]
    assert res["identical"] is True and res["local#1"]["content_sha256"] == want == res["local#2"]["content_sha256"]
    assert res["local#1"]["windows_per_s"] > 0
    assert "outputs identical across local#1, local#2" in capsys.readouterr().out

    real, calls = dcli.build_corpus, []

    def flaky(data: Path, out: Path, **kw):  # the second build's windows differ
        rep = real(data, out, **kw)
        calls.append(out)
        if len(calls) == 2:
            m = json.loads((out / "manifest.json").read_text())
            m["content_sha256"]["windows.parquet"] = "0" * 64
            (out / "manifest.json").write_text(json.dumps(m))
        return rep

    monkeypatch.setattr(dcli, "build_corpus", flaky)
    assert main(["bench", "corpus", str(subset), "--engines", "local,local", "--workers", "1"]) == 1
    assert "outputs DIFFER across local#1, local#2: windows.parquet" in capsys.readouterr().out
