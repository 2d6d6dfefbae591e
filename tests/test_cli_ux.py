"""The command line reads like a tool: help with defaults, summaries, progress, H.264 video, quiet readers."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from intentgate.cli import build_parser, is_flag, main


def _walk(parser: argparse.ArgumentParser, prog: str = "intentgate"):
    """(command path, parser) of the top parser and every subcommand, depth first."""
    yield prog, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, f"{prog} {name}")


PARSERS = list(_walk(build_parser()))


def test_every_command_is_walked() -> None:
    names = {p for p, _ in PARSERS}
    assert {"intentgate replay", "intentgate corpus build", "intentgate intent train", "intentgate intent classical",
            "intentgate bench gate", "intentgate perceive", "intentgate bench perception"} <= names


@pytest.mark.parametrize(("prog", "parser"), PARSERS, ids=[p for p, _ in PARSERS])
def test_help_has_description_and_a_default_per_option(prog: str, parser: argparse.ArgumentParser) -> None:
    text = parser.format_help()  # also catches a bad %-format in any help string
    if prog != "intentgate":
        assert parser.description, f"{prog}: no description"
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) or action.help == argparse.SUPPRESS:
            continue
        name = "/".join(action.option_strings) or action.dest
        assert action.help, f"{prog} {name}: no help"
        if not action.option_strings or is_flag(action):
            continue
        shown = parser._get_formatter()._expand_help(action)
        assert "default" in shown or "required" in shown, f"{prog} {name}: help shows no default: {shown!r}"
        assert "default: None" not in shown, f"{prog} {name}: say what None means: {shown!r}"
    assert "SPEC" + " §" not in text


def test_train_help_states_steps_and_runtime(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["intent", "train", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "Default 300 steps" in out and "min on a 2-core CPU" in out


def _descriptor_file(path: Path, n: int = 30) -> Path:
    """A clip where one car stays 20 m ahead in the ego lane: no interaction, no t0."""
    rows = [json.dumps({"header": {"fps": 10.0, "lane_width_m": 3.6}})]
    for i in range(n):
        rows.append(json.dumps({"frame": i, "t": i / 10, "lane_valid": True, "lane_center_offset": 0.0,
                                "ego_speed": 20.0, "agents": [{
                                    "agent_id": "1", "x": 20.0, "y": 0.0, "closing_speed": 0.0,
                                    "heading_offset": 0.0, "lane": "ego", "occluded": False, "phase": "pre",
                                    "length": 4.5, "width": 1.8, "history_s": 1.0, "lateral_rate": 0.0}]}))
    path.write_text("\n".join(rows) + "\n")
    return path


def test_replay_without_interaction_says_what_was_not_found(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    d = _descriptor_file(tmp_path / "d.jsonl")
    assert main(["replay", "--descriptors", str(d), "--model", "heuristic", "--replays", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "t0 None" not in out
    assert "no interaction detected" in out and "no t0" in out


def test_replay_progress_on_stderr(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from intentgate.replay import cli as rcli

    seen: list[str] = []
    real = rcli.ReplayProgress.done
    monkeypatch.setattr(rcli.ReplayProgress, "done", lambda self, label: (seen.append(label), real(self, label)))
    assert main(["replay", "--descriptors", str(_descriptor_file(tmp_path / "d.jsonl")), "--model", "heuristic",
                 "--replays", "2", "--config", "v1", "--config", "v2b"]) == 0
    # one step per replay (a long LM replay moves the bar), in run order
    assert seen == [f"{c}/{a} {i}/2" for c in ("v1", "v2b") for a in ("baseline", "envelope_only", "intent_only",
                                                                      "full") for i in (1, 2)]


def test_h264_writer_and_gate_overlay(tmp_path: Path) -> None:
    pytest.importorskip("av", reason="the H.264 writer needs PyAV (perception extra)")
    pytest.importorskip("cv2", reason="the overlay needs OpenCV (perception extra)")
    from intentgate.perception.video import (
        RISK_STYLE,
        VideoWriter,
        banner_height,
        overlay_gate_state,
        probe_codec,
        read_frames,
    )

    src = tmp_path / "src.mp4"
    with VideoWriter(src, 10.0, (161, 121)) as w:  # odd sizes are cropped to even for yuv420p
        for i in range(12):
            w.write(np.full((121, 161, 3), 20 * i, np.uint8))
    assert w.codec == "h264" and probe_codec(src) == "h264"
    frames = list(read_frames(src))
    assert len(frames) == 12 and frames[0].shape == (120, 160, 3)
    risk = ["green"] * 4 + ["yellow"] * 4 + ["red"] * 4
    dest = overlay_gate_state(src, tmp_path / "gated.mp4", risk, [0.1] * 4 + [0.3] * 4 + [0.6] * 4, 0.1,
                              theta=(0.35, 0.25), label="v2b full")
    assert probe_codec(dest) == "h264"
    out = list(read_frames(dest))
    bh = banner_height(120)
    assert len(out) == 12 and out[0].shape == (120 + bh, 160, 3)
    for k, state in ((1, "green"), (5, "yellow"), (10, "red")):
        banner = out[k][1:3, 90:100].reshape(-1, 3).mean(0)  # a patch of the banner left of the s̄ bar
        assert np.abs(banner - np.array(RISK_STYLE[state][0], float)).max() < 25, (state, banner)
        body = out[k][bh + 10:, :].mean()  # the frame below the banner is untouched (grey level 20 k)
        assert abs(body - 20 * k) < 12, (k, body)  # lossy x264 at crf 23
    with pytest.raises(ValueError):
        overlay_gate_state(src, tmp_path / "x.mp4", [], [], 0.1, theta=(0.35, 0.25))


def test_commonroad_notices_are_silenced_and_counted(shared_data: Path, capfd: pytest.CaptureFixture[str],
                                                     caplog: pytest.LogCaptureFixture) -> None:
    pytest.importorskip("commonroad", reason="needs the data extra (commonroad-io)")
    from intentgate.data.config import CorpusConfig
    from intentgate.data.readers import get_reader

    f = next(iter(sorted((shared_data / "commonroad").rglob("USA_Peach-4_8_T-1.xml"))), None)
    if f is None:
        pytest.skip("USA_Peach-4_8_T-1.xml not in the shared data")
    with caplog.at_level(logging.WARNING):
        scenes = get_reader("commonroad").read(str(f), CorpusConfig())
    assert scenes[0].library_warnings > 0
    assert not [r for r in caplog.records if "deprecated format" in r.getMessage()]
    assert "deprecated format" not in capfd.readouterr().err


def test_bench_perception_ultralytics_or_reason(shared_data: Path) -> None:
    """YOLOv8n track() runs on the same frames when the extra is installed; otherwise the skip says why."""
    pytest.importorskip("cv2", reason="needs the perception extra")
    from intentgate.perception.bench import ultralytics_track
    from intentgate.perception.config import PERCEPTION_V2
    from intentgate.perception.pipeline import FrameSource

    imgs = [im for _, im in zip(range(3), FrameSource.open(shared_data / "video" / "solidWhiteRight.mp4"),
                                strict=False) if im is not None]
    weights = shared_data / "weights" / "yolov8n_int8.tflite"
    res = ultralytics_track(imgs, weights, PERCEPTION_V2, ours_fps=10.0)
    try:
        import ultralytics  # noqa: F401
    except ImportError:
        assert "not installed" in res["skipped"]
        pytest.skip("ultralytics extra not installed: " + res["skipped"])
    if not weights.is_file():
        assert "not found" in res["skipped"]
        pytest.skip(res["skipped"])
    assert res["fps"] > 0 and res["track_ids"] >= 0 and res["ratio_ours_vs_ultralytics"] > 0


def test_intent_eval_prints_a_labelled_confusion_matrix() -> None:
    from intentgate.training.cli import format_metrics
    from intentgate.types import LABELS

    conf = [[5 if i == j else 1 for j in range(5)] for i in range(5)]
    text = format_metrics({"model": "m", "split": "val", "n": 45, "accuracy": 5 / 9, "ece": 0.1, "nll": 1.0,
                           "tau": 1.2, "per_label": {k: {"n": 9, "accuracy": 5 / 9} for k in LABELS},
                           "confusion": conf})
    lines = text.splitlines()
    header = next(ln for ln in lines if ln.startswith("true / predicted"))
    assert all(lab in header for lab in LABELS)
    rows = [ln for ln in lines if ln.split() and ln.split()[0] in LABELS]
    assert [r.split()[0] for r in rows] == list(LABELS)
    assert rows[2].split()[1:6] == ["1", "1", "5", "1", "1"]
