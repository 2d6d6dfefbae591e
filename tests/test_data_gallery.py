"""`intentgate corpus gallery` on a tiny synthetic corpus (a hand-built ScenarioNet scenario pickle)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from intentgate.cli import main
from intentgate.data.corpus import build_corpus
from intentgate.data.gallery import GalleryConfig, GalleryError, build_gallery, sample_windows

DT = 0.1
T = np.round(np.arange(0.0, 8.01, DT), 6)


def _track(xy: np.ndarray, heading: float = 0.0) -> dict:
    n = len(xy)
    vel = np.gradient(xy, DT, axis=0)
    return {"type": "VEHICLE", "state": {
        "position": np.c_[xy, np.zeros(n)], "heading": np.full(n, heading), "velocity": vel,
        "valid": np.ones(n, bool), "length": np.full((n, 1), 4.5), "width": np.full((n, 1), 1.8),
        "height": np.full((n, 1), 1.5)}}


def write_scenario(path: Path) -> None:
    """Three straight lanes, an ego at 10 m/s, and a merging, a passing, a blocking and a parked car."""
    xs = np.arange(-50.0, 200.0, 2.0)
    lanes = {f"lane{j}": {"type": "LANE_SURFACE_STREET", "polyline": np.c_[xs, np.full(len(xs), y), np.zeros(len(xs))]}
             for j, y in enumerate((-3.6, 0.0, 3.6))}
    lines = {f"line{j}": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE",
                          "polyline": np.c_[xs, np.full(len(xs), y), np.zeros(len(xs))]}
             for j, y in enumerate((-5.4, -1.8, 1.8, 5.4))}
    y_merge = 3.6 - 3.6 * np.clip((T - 2.0) / 1.5, 0.0, 1.0)
    tracks = {
        "ego": _track(np.c_[10.0 * T, np.zeros(len(T))]),
        "merger": _track(np.c_[15.0 + 10.0 * T, y_merge]),
        "passer": _track(np.c_[-12.0 + 15.0 * T, np.full(len(T), -3.6)]),
        "leader": _track(np.c_[25.0 + 9.8 * T, np.zeros(len(T))]),
        "parked": _track(np.c_[np.full(len(T), 60.0), np.full(len(T), 7.0)]),
    }
    scenario = {"tracks": tracks, "map_features": {**lanes, **lines},
                "metadata": {"dataset": "nuscenes", "ts": T, "sdc_id": "ego", "scenario_id": "synthetic-0001"}}
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(scenario, fh)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("data")
    write_scenario(root / "scenarionet" / "synthetic" / "synthetic-0001.pkl")
    corpus = tmp_path_factory.mktemp("corpus")
    build_corpus(root, corpus, workers=1, quiet=True)
    return root, corpus


def test_gallery_writes_one_grid_per_source_and_label(tiny: tuple[Path, Path], tmp_path: Path):
    import pyarrow.parquet as pq

    root, corpus = tiny
    labels = set(pq.read_table(corpus / "windows.parquet", columns=["label"]).column("label").to_pylist())
    assert {"merge", "pass", "block"} <= labels
    log: list[str] = []
    paths = build_gallery(corpus, tmp_path / "g", root, GalleryConfig(per_cell=4, seed=3), log=log.append)
    assert log and not any("not reproducible" in line for line in log)  # every window re-explained
    assert sorted(p.name for p in paths) == sorted(f"scenarionet-nuscenes__{lab}.png" for lab in labels)
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size < 200_000


def test_gallery_is_deterministic_for_a_seed(tiny: tuple[Path, Path], tmp_path: Path):
    root, corpus = tiny
    a = build_gallery(corpus, tmp_path / "a", root, GalleryConfig(per_cell=2, seed=7))
    b = build_gallery(corpus, tmp_path / "b", root, GalleryConfig(per_cell=2, seed=7))
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]


def test_sampling_depends_on_the_seed_only():
    from intentgate.data.gallery import WindowRef

    rows = [WindowRef("s", f"s/{i % 3}", str(i), float(i % 5), "uncertain") for i in range(40)]
    one = sample_windows(rows, 5, 1)[("s", "uncertain")]
    assert one == sample_windows(rows[::-1], 5, 1)[("s", "uncertain")]
    assert one != sample_windows(rows, 5, 2)[("s", "uncertain")]


def test_corpus_without_manifest_is_a_clear_error(tiny: tuple[Path, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]):
    root, _ = tiny
    (tmp_path / "empty").mkdir()
    with pytest.raises(GalleryError, match="no manifest.json"):
        build_gallery(tmp_path / "empty", tmp_path / "g", root)
    rc = main(["corpus", "gallery", str(tmp_path / "empty"), "--out", str(tmp_path / "g"), "--data", str(root)])
    err = capsys.readouterr().err
    assert rc == 1 and "no manifest.json" in err and "Traceback" not in err


def test_wrong_data_folder_is_a_clear_error(tiny: tuple[Path, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]):
    _, corpus = tiny
    rc = main(["corpus", "gallery", str(corpus), "--out", str(tmp_path / "g"), "--data", str(tmp_path)])
    assert rc == 1 and "pass --data" in capsys.readouterr().err
    manifest = json.loads((corpus / "manifest.json").read_text())
    assert manifest["files"]  # the gallery re-reads exactly these


def test_help_names_every_default(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit):
        main(["corpus", "gallery", "--help"])
    out = capsys.readouterr().out
    for opt in ("--out", "--data", "--per-cell", "--seed", "--columns", "--dpi"):
        assert opt in out
    assert out.count("(default:") >= 6


def test_source_and_label_filters(tiny: tuple[Path, Path], tmp_path: Path):
    root, corpus = tiny
    paths = build_gallery(corpus, tmp_path / "g", root, GalleryConfig(per_cell=1, labels=("merge",)))
    assert [p.name for p in paths] == ["scenarionet-nuscenes__merge.png"]
    with pytest.raises(GalleryError, match="no windows"):
        build_gallery(corpus, tmp_path / "g", root, GalleryConfig(sources=("kitti",)))


def test_a_chosen_window_is_drawn_with_axes_and_its_label(tiny: tuple[Path, Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]):
    from intentgate.data.gallery import parse_window

    root, corpus = tiny
    out = tmp_path / "win"
    spec = "scenarionet-nuscenes/synthetic-0001/merg@1.5"  # an agent id prefix is enough
    assert main(["corpus", "gallery", str(corpus), "--out", str(out), "--data", str(root), "--window", spec]) == 0
    pngs = sorted(out.glob("window__*.png"))
    assert len(pngs) == 1 and pngs[0].stat().st_size > 5_000
    assert "label merge" in capsys.readouterr().out
    with pytest.raises(GalleryError, match="SOURCE/SCENE/AGENT@T"):
        parse_window("scene-only@1.0")
    assert main(["corpus", "gallery", str(corpus), "--out", str(out), "--data", str(root),
                 "--window", "scenarionet-nuscenes/synthetic-0001/nobody@1.0"]) == 1
