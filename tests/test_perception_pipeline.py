"""The ``perceive`` command on the real clip, and bad input: missing, truncated, resized, no lanes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from intentgate.perception.config import PERCEPTION_V1, PERCEPTION_V2
from intentgate.perception.detect import Detections
from intentgate.types import AgentDescriptor

cv2 = pytest.importorskip("cv2")
pytest.importorskip("onnxruntime")
pytest.importorskip("supervision")

from intentgate.cli import main  # noqa: E402
from intentgate.perception.pipeline import FrameSource, VideoError, perceive  # noqa: E402

DATA = Path(os.environ.get("INTENTGATE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
VIDEO = DATA / "video" / "solidWhiteRight.mp4"
WEIGHTS = DATA / "weights" / "yolox_nano.onnx"
KEYS = {"video": str, "frames": int, "fps_video": float, "lane_fit_rate": float, "horizon_px": float,
        "lane_width_m": float, "tracks": int, "detections": int, "descriptors_path": str, "stage_fps": dict,
        "detector": str, "truncated": bool, "frames_expected": int, "unreadable_frames": int}


def _need_data() -> None:
    if not VIDEO.is_file() or not WEIGHTS.is_file():
        pytest.skip(f"shared video or weights absent under {DATA} (set INTENTGATE_DATA)")


def read_descriptors(path: Path) -> tuple[dict, list[dict]]:
    lines = path.read_text().splitlines()
    header = json.loads(lines[0])["header"]
    return header, [json.loads(s) for s in lines[1:]]


class NullDetector:
    """A detector that sees nothing (keeps bad-input tests fast and model-free)."""

    name = "null"

    def __call__(self, frame: np.ndarray) -> Detections:
        return Detections.empty()


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    _need_data()
    out = tmp_path_factory.mktemp("perc")
    js = out / "perc.json"
    rc = main(["perceive", str(VIDEO), "--out", str(out / "perc"), "--json", str(js), "--weights", str(WEIGHTS),
               "--quiet"])
    assert rc == 0
    return json.loads(js.read_text()), out / "perc"


def test_contract_keys_and_expectations(full_run: tuple[dict, Path]) -> None:
    res, _ = full_run
    assert set(res) == set(KEYS)
    for k, t in KEYS.items():
        assert isinstance(res[k], t), k
    assert set(res["stage_fps"]) == {"detect", "track", "lanes", "total"}
    assert all(v > 0 for v in res["stage_fps"].values())
    assert res["frames"] == 221 and res["fps_video"] == 25.0 and res["detector"] == "yolox-onnx"
    assert res["lane_fit_rate"] >= 0.8  # lane fits on most frames
    assert 3.4 <= res["lane_width_m"] <= 3.8  # near 3.5-3.7 m
    assert 290 <= res["horizon_px"] <= 325  # the stills' hand-measured vanishing points: 305-317 px
    assert res["tracks"] >= 1 and res["detections"] >= 200


def test_descriptor_file_every_frame_and_valid_agents(full_run: tuple[dict, Path]) -> None:
    res, out = full_run
    header, frames = read_descriptors(Path(res["descriptors_path"]))
    assert set(header) == {"video", "fps", "frames", "detector", "config_hash", "lane_width_m", "horizon_px",
                           "ego_speed_mps"}
    assert header["config_hash"] == PERCEPTION_V2.content_hash() and header["ego_speed_mps"] == 25.0
    assert [f["frame"] for f in frames] == list(range(221))
    assert frames[10]["t"] == pytest.approx(0.4)
    per_track: dict[str, int] = {}
    for f in frames:
        assert f["ego_speed"] == 25.0
        assert (f["lane_center_offset"] is None) == (not f["lane_valid"])
        for a in f["agents"]:
            AgentDescriptor(**a)  # raises on anything the replay could not use
            if not a["occluded"]:
                per_track[a["agent_id"]] = per_track.get(a["agent_id"], 0) + 1
    assert max(per_track.values()) >= 50  # at least one vehicle tracked over many frames
    offsets = [f["ego_lane_offset"] for f in frames if f["ego_lane_offset"] is not None]
    assert max(abs(v) for v in offsets) < 0.6  # the clip keeps its lane


def test_pictures_are_written(full_run: tuple[dict, Path]) -> None:
    _, out = full_run
    figs = sorted(out.glob("figure_frame_*.png"))
    assert len(figs) == 3 and all(p.stat().st_size > 50_000 for p in figs)
    cap = cv2.VideoCapture(str(out / "annotated.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 221
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pictures"]["figures"] and summary["truncated"] is False


def test_missing_video_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["perceive", str(tmp_path / "none.mp4"), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2 and "video not found" in capsys.readouterr().err


def test_unreadable_file_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "junk.mp4"
    bad.write_bytes(os.urandom(5000))
    rc = main(["perceive", str(bad), "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and ("cannot open as a video" in err or "no decodable frame" in err)


def test_missing_or_wrong_weights_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _need_data()
    rc = main(["perceive", str(VIDEO), "--out", str(tmp_path / "o"), "--weights", str(tmp_path / "w.onnx"),
               "--quiet"])
    assert rc == 2 and "weights not found" in capsys.readouterr().err
    wrong = tmp_path / "w.onnx"
    wrong.write_text("not a model")
    rc = main(["perceive", str(VIDEO), "--out", str(tmp_path / "o"), "--weights", str(wrong), "--quiet"])
    assert rc == 2 and "not an ONNX model" in capsys.readouterr().err
    rc = main(["perceive", str(VIDEO), "--out", str(tmp_path / "o"), "--weights", str(WEIGHTS),
               "--detector", "ultralytics", "--quiet"])
    try:
        import ultralytics  # noqa: F401
    except ImportError:
        assert rc == 2 and "ultralytics" in capsys.readouterr().err


def test_truncated_video_gives_a_readable_partial_result(tmp_path: Path) -> None:
    _need_data()
    data = VIDEO.read_bytes()
    tiny = tmp_path / "tiny.mp4"
    tiny.write_bytes(data[:3000])
    with pytest.raises(VideoError):
        FrameSource.open(tiny)
    half = tmp_path / "half.mp4"
    half.write_bytes(data[: len(data) // 2])
    src = FrameSource.open(half)
    res = perceive(src, NullDetector(), PERCEPTION_V1, tmp_path / "o", figures=False, video=False)
    header, frames = read_descriptors(Path(res.descriptors_path))
    assert 50 < res.frames < 221 and len(frames) == res.frames == header["frames"]
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["truncated"] is True
    assert res.lane_fit_rate > 0.8


def _write_frames(folder: Path, frames: list[np.ndarray]) -> None:
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), f)


def test_frames_of_varying_size_are_resized(tmp_path: Path) -> None:
    _need_data()
    cap = cv2.VideoCapture(str(VIDEO))
    frames = [cap.read()[1] for _ in range(12)]
    cap.release()
    frames[4] = cv2.resize(frames[4], (640, 360))
    frames[7] = cv2.resize(frames[7], (1280, 720))
    _write_frames(tmp_path / "seq", frames)
    (tmp_path / "seq" / "0009.png").write_bytes(b"broken")  # an undecodable frame mid-sequence
    src = FrameSource.open(tmp_path / "seq", fps=25.0)
    res = perceive(src, NullDetector(), PERCEPTION_V1, tmp_path / "o", figures=False, video=False)
    header, recs = read_descriptors(Path(res.descriptors_path))
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert len(recs) == 12 and summary["resized_frames"] == 2 and summary["unreadable_frames"] == 1
    assert recs[4]["lane_valid"] and recs[7]["lane_valid"] and not recs[9]["lane_valid"]


def test_frames_without_lanes_are_flagged_not_fatal(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [np.zeros((540, 960, 3), np.uint8) for _ in range(6)]  # night
    frames += [rng.integers(0, 60, (540, 960, 3), dtype=np.uint8) for _ in range(4)]  # sensor noise
    frames += [np.full((540, 960, 3), 255, np.uint8) for _ in range(3)]  # glare
    _write_frames(tmp_path / "night", frames)
    res = perceive(FrameSource.open(tmp_path / "night"), NullDetector(), PERCEPTION_V1, tmp_path / "o",
                   figures=True, video=True)
    header, recs = read_descriptors(Path(res.descriptors_path))
    assert res.lane_fit_rate == 0.0 and res.lane_width_m is None
    assert header["lane_width_m"] is None and header["horizon_px"] == pytest.approx(0.56 * 540)
    assert all(not r["lane_valid"] and r["lane_center_offset"] is None and r["ego_lane_offset"] is None
               for r in recs)
    assert "NaN" not in Path(res.descriptors_path).read_text()


def test_interrupted_run_leaves_a_readable_prefix(tmp_path: Path) -> None:
    _need_data()

    class Dies(NullDetector):
        n = 0

        def __call__(self, frame: np.ndarray) -> Detections:
            self.n += 1
            if self.n > 15:
                raise KeyboardInterrupt
            return super().__call__(frame)

    with pytest.raises(KeyboardInterrupt):
        perceive(FrameSource.open(VIDEO), Dies(), PERCEPTION_V1, tmp_path / "o", figures=False, video=False,
                 max_frames=40)
    header, recs = read_descriptors(tmp_path / "o" / "descriptors.jsonl")
    assert header["frames"] == 40 and [r["frame"] for r in recs] == list(range(15))


@pytest.mark.parametrize("cmd", [["perceive", "--help"], ["bench", "perception", "--help"]])
def test_help(cmd: list[str]) -> None:
    r = subprocess.run([sys.executable, "-m", "intentgate.cli", *cmd], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "--weights" in r.stdout


@pytest.mark.slow
def test_second_clip_runs(tmp_path: Path) -> None:
    clip = DATA / "video" / "test_video.mp4"
    if not clip.is_file() or not WEIGHTS.is_file():
        pytest.skip("test_video.mp4 or weights absent")
    rc = main(["perceive", str(clip), "--out", str(tmp_path / "o"), "--json", str(tmp_path / "r.json"),
               "--weights", str(WEIGHTS), "--quiet", "--no-video"])
    res = json.loads((tmp_path / "r.json").read_text())
    assert rc == 0 and res["frames"] == 38 and res["tracks"] >= 1 and res["lane_fit_rate"] > 0.5


def test_bench_command_prints_medians(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _need_data()
    rc = main(["bench", "perception", str(VIDEO), "--weights", str(WEIGHTS), "--max-frames", "8",
               "--repeats", "1", "--json", str(tmp_path / "b.json")])
    text = capsys.readouterr().out
    out = json.loads((tmp_path / "b.json").read_text())
    assert rc == 0 and out["frames"] == 8 and set(out["median_ms"]) >= {"lanes", "detect", "track"}
    assert out["end_to_end_fps"] > 0 and out["ratio_end_to_end_vs_detector_only"] > 0
    assert "ratio end to end / detector alone" in text and "ultralytics" in text  # human table, a ratio, why
    shutil.rmtree(tmp_path, ignore_errors=True)
