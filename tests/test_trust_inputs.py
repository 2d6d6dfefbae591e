"""Issue 29, descriptor files and perception inputs: crafted files generated here, each a counted drop
with its line or a one-line refusal naming the file."""

from __future__ import annotations

import json
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from intentgate.replay.descriptor_file import load_descriptor_case_report

AGENT = {"agent_id": 1, "x": 20.0, "y": 0.0, "closing_speed": 1.0, "heading_offset": 0.0, "lane": "ego",
         "phase": "pre"}


def _descriptors(tmp_path: Path, extra: list[str]) -> Path:
    lines = [json.dumps({"header": {"fps": 10}})]
    lines += [json.dumps({"frame": i, "t": i / 10, "lane_valid": True, "lane_center_offset": 0.1, "agents": [AGENT]})
              for i in range(20)]
    p = tmp_path / "d.jsonl"
    p.write_text("\n".join(lines + extra) + "\n")
    return p


@pytest.mark.parametrize("literal", ["1" + "0" * 400, "-" + "9" * 320, "1" + "0" * 5000])
@pytest.mark.parametrize("field", ["x", "t", "lane_center_offset", "ego_speed", "speed_rate"])
def test_integer_beyond_float_range_drops_its_line_with_file_and_line(tmp_path: Path, field: str,
                                                                      literal: str) -> None:
    agent = {**AGENT, "speed_rate": 0.0}
    frame = {"frame": 20, "t": 2.0, "lane_center_offset": 0.1, "ego_speed": 10.0, "agents": [agent]}
    (agent if field in ("x", "speed_rate") else frame)[field] = "@N@"
    text = json.dumps(frame).replace('"@N@"', literal)
    p = _descriptors(tmp_path, [text])
    case, rep = load_descriptor_case_report(p)
    assert rep.frames == 20 and rep.bad_lines == 1
    assert re.search(r"line 22: line dropped: a number that is not a finite float \(d\.jsonl: an integer of "
                     r"\d+ digits\)", rep.reasons[0]), rep.reasons


def test_duplicated_frames_and_lane_valid_without_offset_are_counted(tmp_path: Path) -> None:
    dup = {"frame": 5, "t": 0.5, "lane_valid": True, "lane_center_offset": 3.0, "agents": [{**AGENT, "x": 2.0}]}
    p = _descriptors(tmp_path, [json.dumps(dup), json.dumps({"frame": 20, "t": 2.0, "lane_valid": True})])
    case, rep = load_descriptor_case_report(p)
    assert rep.frames == 21 and rep.bad_lines == 1 and rep.invalid_lanes == 1
    counts = dict(rep.counts)
    assert counts["frame dropped: frame given again"] == 1
    assert counts["lane estimate refused: lane_valid true without a lane_center_offset"] == 1
    assert [f.agents[0].x for f in case.frames if f.frame == 5] == [20.0]  # the first copy, not the later one


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header says ``width`` × ``height`` px (its pixel data is a stub: never decoded)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


@pytest.mark.parametrize(("size", "msg"), [
    ((30000, 30000), r"more than 40000000 px per frame"), ((2, 2), r"2 x 2 px is too small"),
    ((16, 540), r"16 x 540 px is too small")])
def test_frames_folder_image_budget(tmp_path: Path, size: tuple[int, int], msg: str) -> None:
    pytest.importorskip("cv2")
    from intentgate.perception.pipeline import FrameSource, VideoError

    folder = tmp_path / "frames"
    folder.mkdir()
    if size == (30000, 30000):
        (folder / "0000.png").write_bytes(_png_header(*size))
    else:
        import cv2

        cv2.imwrite(str(folder / "0000.png"), np.zeros((size[1], size[0], 3), np.uint8))
    with pytest.raises(VideoError, match=msg):
        FrameSource.open(folder)


@pytest.mark.parametrize("size", [(2, 2), (16, 540), (540, 16)])
def test_tiny_video_is_one_line(tmp_path: Path, size: tuple[int, int], capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("cv2")
    from intentgate.cli import main
    from intentgate.perception.video import VideoWriter

    src = tmp_path / "tiny.mp4"
    try:
        with VideoWriter(src, 10.0, size) as w:
            for _ in range(5):
                w.write(np.full((size[1], size[0], 3), 80, np.uint8))
    except Exception as exc:  # noqa: BLE001 - an encoder that refuses the size: nothing to test
        pytest.skip(f"cannot encode a {size} px clip here ({exc})")
    (tmp_path / "w.onnx").write_bytes(b"w")
    rc = main(["perceive", str(src), "--out", str(tmp_path / "o"), "--weights", str(tmp_path / "w.onnx"),
               "--no-figures", "--no-video", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "tiny.mp4" in err and "too small" in err, err


def _classical(tmp_path: Path, edit) -> Path:  # noqa: ANN001 - a callable on the JSON text
    from intentgate.intent.classical import default_classical_path

    src = default_classical_path()
    if src is None:
        pytest.skip("no shipped classical model")
    d = tmp_path / "cls"
    d.mkdir()
    (d / "classical.json").write_text(edit((src / "classical.json").read_text()))
    return d


def _blob(change):  # noqa: ANN001, ANN202 - a callable on the parsed JSON
    def edit(text: str) -> str:
        b = json.loads(text)
        change(b)
        return json.dumps(b)
    return edit


def _hgb_with_coef(b: dict) -> None:
    from intentgate.config import content_hash
    from intentgate.intent.classical import ClassicalConfig

    b["config"]["kind"] = "hgb"
    b["config_hash"] = content_hash(ClassicalConfig(**b["config"]))


@pytest.mark.parametrize(("edit", "msg"), [
    (lambda t: "[" * 100_000 + "]" * 100_000, r"classical\.json is corrupt \(RecursionError\); refit it"),
    (lambda t: "[1, 2]", r"classical\.json is not a JSON object \(list\)"),
    (_blob(lambda b: b["config"].__setitem__("extra", 1)), r"malformed \(TypeError: .*extra"),
    (_blob(lambda b: b.__setitem__("tau", 1e-300)), r"temperature tau 1e-300 outside the plausible range"),
    (_blob(_hgb_with_coef), r"names kind 'hgb' but carries coefficients"),
], ids=["nested-1e5", "a-list", "extra-config-key", "tau-1e-300", "hgb-with-coefficients"])
def test_classical_folder_is_exactly_what_its_json_names(tmp_path: Path, edit, msg: str) -> None:  # noqa: ANN001
    """Each is a one-line ValueError naming the file (what every command prints as ``intentgate: error:``)."""
    from intentgate.intent.classical import ClassicalIntentModel

    d = _classical(tmp_path, edit)
    with pytest.raises(ValueError) as exc:
        ClassicalIntentModel.load(d)
    line = str(exc.value)
    assert "\n" not in line and str(d / "classical.json") in line and re.search(msg, line), line
