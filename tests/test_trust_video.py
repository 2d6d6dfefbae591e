"""Bad-input suite of ``perceive`` (issue 9, item 7): bad options are clear one-line errors before
anything is written; a truncated MP4 is accepted with a counted warning on stderr and in ``--json``."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")

from intentgate.cli import main  # noqa: E402
from intentgate.perception.detect import Detections, detector_names, register_detector  # noqa: E402

DATA = Path(os.environ.get("INTENTGATE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
VIDEO = DATA / "video" / "solidWhiteRight.mp4"


class _Null:
    name = "test-null"

    def __call__(self, frame: np.ndarray) -> Detections:
        return Detections.empty()


if "test-null" not in detector_names():
    register_detector("test-null", lambda weights, cfg: _Null())


def _need_video() -> None:
    if not VIDEO.is_file():
        pytest.skip(f"shared video absent under {DATA} (set INTENTGATE_DATA)")


def _argv(tmp: Path, video: Path, *extra: str) -> list[str]:
    (tmp / "w.onnx").write_bytes(b"weights")  # the test detector ignores it; it must only exist
    return ["perceive", str(video), "--out", str(tmp / "o"), "--json", str(tmp / "p.json"), "--weights",
            str(tmp / "w.onnx"), "--detector", "test-null", "--no-figures", "--no-video", "--quiet", *extra]


ERRORS: dict[str, tuple[list[str], str]] = {
    "fps-negative": (["--fps", "-5"], r"frame rate must be a finite number in \(0, 1000\] frames/s, got -5"),
    "fps-zero": (["--fps", "0"], r"frame rate must be a finite number in \(0, 1000\]"),
    "fps-nan": (["--fps", "nan"], r"frame rate must be a finite number"),
    "fx-zero": (["--fx", "0"], r"focal length fx must be a finite number > 0 px, got 0"),
    "fx-inf": (["--fx", "inf"], r"focal length fx must be a finite number > 0 px"),
    "cx-nan": (["--cx", "nan"], r"principal point cx must be a finite number"),
    "ego-speed-nan": (["--ego-speed", "nan"], r"ego speed must be a finite number in \[0, 100\] m/s, got nan"),
    "ego-speed-negative": (["--ego-speed", "-3"], r"ego speed must be a finite number in \[0, 100\] m/s"),
    "camera-height-nan": (["--camera-height", "nan"], r"camera height must be a finite number > 0 m"),
    "max-frames-negative": (["--max-frames", "-5"], r"--max-frames must be >= 1"),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_bad_option_is_a_clear_error_and_writes_nothing(case: str, tmp_path: Path, capsys) -> None:
    _need_video()
    extra, msg = ERRORS[case]
    rc = main(_argv(tmp_path, VIDEO, *extra))
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and re.search(msg, err), err
    assert not (tmp_path / "o").exists() and not (tmp_path / "p.json").exists()  # no 0-byte descriptors.jsonl


@pytest.mark.parametrize("where,msg", [("out", r"--out .*o is a file; give a folder"),
                                       ("json", r"--json .*p\.json is a folder; give a file path")])
def test_output_path_of_the_wrong_kind(where: str, msg: str, tmp_path: Path, capsys) -> None:
    _need_video()
    if where == "out":
        (tmp_path / "o").write_text("x")
    else:
        (tmp_path / "p.json").mkdir()
    rc = main(_argv(tmp_path, VIDEO))
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and re.search(msg, err), err


def test_truncated_mp4_is_said_on_stderr_and_in_json(tmp_path: Path, capsys) -> None:
    _need_video()
    half = tmp_path / "half.mp4"
    data = VIDEO.read_bytes()
    half.write_bytes(data[: len(data) // 2])
    assert main(_argv(tmp_path, half)) == 0
    err = capsys.readouterr().err
    res = json.loads((tmp_path / "p.json").read_text())
    assert res["truncated"] is True and 0 < res["frames"] < res["frames_expected"] == 221
    assert f"decoding stopped after {res['frames']} of 221 frames (truncated or damaged file)" in err
    full = tmp_path / "full"
    full.mkdir()
    assert main(_argv(full, VIDEO, "--max-frames", "5")) == 0
    assert "warning" not in capsys.readouterr().err
    assert json.loads((full / "p.json").read_text())["truncated"] is False
