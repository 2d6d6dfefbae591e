"""Bad-input suites of ``replay``: the descriptor JSONL boundary (issue 9, item 5), per-cycle model
fallbacks (item 6) and the replay / corpus / intent CLI arguments (item 8).

Each case names its expected outcome: ``error`` (a clear one-line error, nothing run), ``warned``
(accepted; the drop is counted by reason on stderr and in the result JSON) or ``ok``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from intentgate.cli import main
from intentgate.intent import register_model
from intentgate.intent.heuristic import KinematicHeuristic
from intentgate.replay import cli as replay_cli
from intentgate.replay.descriptor_file import DescriptorFileError, load_descriptor_case_report

AGENT = {"agent_id": "3", "x": 12.0, "y": 0.2, "closing_speed": 1.0, "heading_offset": 0.0, "lane": "ego",
         "occluded": False, "phase": "pre", "length": 4.5, "width": 1.8, "history_s": 1.0, "lateral_rate": 0.0}
HEADER = {"header": {"fps": 10.0, "lane_width_m": 3.6, "ego_speed_mps": 25.0, "video": "clip.mp4"}}
N = 30  # frames of a clean file (3 s at 10 Hz)


def _frame(i: int, **kw: Any) -> dict[str, Any]:
    f = {"frame": i, "t": i / 10.0, "lane_valid": True, "lane_center_offset": 0.05, "ego_speed": 25.0,
         "agents": [dict(AGENT)]}
    f.update(kw)
    return f


def _write(path: Path, header: Any = HEADER, frames: Sequence[Any] | None = None, raw: Sequence[str] = ()) -> Path:
    frames = [_frame(i) for i in range(N)] if frames is None else frames
    lines = ([json.dumps(header)] if header is not None else []) + [json.dumps(f) for f in frames] + list(raw)
    path.write_text("\n".join(lines) + "\n")
    return path


def _with(i: int, **kw: Any) -> list[dict[str, Any]]:
    """The clean frames with frame ``i`` changed."""
    return [_frame(k, **kw) if k == i else _frame(k) for k in range(N)]


def _agent_frames(**kw: Any) -> list[dict[str, Any]]:
    """Every frame's agent changed (the NaN-x file of the issue: dropped on every frame)."""
    return [_frame(k, agents=[dict(AGENT, **kw)]) for k in range(N)]


INF = float("inf")
# id → (header, frames, extra raw lines, outcome, what: regex of the error / the counted reason kind)
CASES: dict[str, tuple[Any, Any, tuple[str, ...], str, str]] = {
    "clean": (HEADER, None, (), "ok", ""),
    "agent-x-nan": (HEADER, _agent_frames(x=float("nan")), (), "warned", "agent dropped: x must be a finite number"),
    "agent-x-inf": (HEADER, _agent_frames(x=INF), (), "warned", "agent dropped: x must be a finite number"),
    "agent-x-string": (HEADER, _agent_frames(x="12"), (), "warned", "agent dropped: x must be a finite number"),
    "agent-x-bool": (HEADER, _agent_frames(x=True), (), "warned", "agent dropped: x must be a finite number"),
    "agent-lane-junk": (HEADER, _agent_frames(lane="sky"), (), "warned", "agent dropped: lane must be one of"),
    "agent-missing-y": (HEADER, [_frame(k, agents=[{k2: v for k2, v in AGENT.items() if k2 != "y"}])
                                 for k in range(N)], (), "warned", "agent dropped: missing field(s) y"),
    "agent-not-object": (HEADER, _with(3, agents=[5]), (), "warned", "agent dropped: not an object"),
    "agents-5": (HEADER, _with(3, agents=5), (), "warned", "agents is not a list"),
    "frame-null": (HEADER, _with(3, frame=None), (), "warned", "frame dropped: frame must be a non-negative"),
    "frame-string": (HEADER, _with(3, frame="3"), (), "warned", "frame dropped: frame must be a non-negative"),
    "t-string": (HEADER, _with(3, t="0.3"), (), "warned", "frame dropped: t must be a finite number"),
    "t-nan": (HEADER, _with(3, t=float("nan")), (), "warned", "frame dropped: t must be a finite number"),
    "line-a-list": (HEADER, None, ("[1, 2]",), "warned", "frame dropped: not a frame object"),
    "truncated-last-line": (HEADER, None, ('{"frame": 30, "t": 3.0, "age',), "warned", "frame dropped: not JSON"),
    "lane-offset-1e308": (HEADER, _with(3, lane_center_offset=1e308), (), "warned", "lane estimate refused"),
    "lane-offset-string": (HEADER, _with(3, lane_center_offset="0.1"), (), "warned", "lane estimate refused"),
    "lane-valid-string": (HEADER, _with(3, lane_valid="yes"), (), "warned",
                          "lane estimate refused: lane_valid must be"),
    "frame-ego-speed-negative": (HEADER, _with(0, ego_speed=-3.0), (), "warned", "ego_speed ignored"),
    "header-lane-width-0": ({"header": dict(HEADER["header"], lane_width_m=0.0)}, None, (), "warned",
                            "header lane_width_m ignored"),
    "header-a-list": ([1, 2], None, (), "warned", "frame dropped: not a frame object"),
    "header-value-a-list": ({"header": [1, 2]}, None, (), "error", r"the header must be an object"),
    "fps-negative": ({"header": dict(HEADER["header"], fps=-5.0)}, None, (), "error", r"header fps must be"),
    "fps-absurd": ({"header": dict(HEADER["header"], fps=1e9)}, None, (), "error", r"header fps must be"),
    "fps-string": ({"header": dict(HEADER["header"], fps="30")}, None, (), "error", r"header fps must be"),
    "ego-speed-negative": ({"header": dict(HEADER["header"], ego_speed_mps=-25.0)}, None, (), "error",
                           r"header ego_speed_mps must be a number in \[0, 100\]"),
    "ego-speed-absurd": ({"header": dict(HEADER["header"], ego_speed_mps=3e8)}, None, (), "error",
                         r"header ego_speed_mps must be"),
    "t-1e308": (HEADER, _with(N - 1, t=1e308), (), "error", r"timeline not plausible: frames span 1e\+308 s"),
    "t-1e6-one-frame": (HEADER, _with(N - 1, t=1e6), (), "error", r"timeline not plausible"),
    "gap-60s": (HEADER, _with(N - 1, t=60.0), (), "error", r"timeline not plausible: 57.2 s between"),
    "no-frames": (HEADER, [], ("garbage",), "error", r"no readable frames \(line 2: frame dropped: not JSON"),
    "one-frame-no-fps": ({"header": {}}, [_frame(0)], (), "error", r"no header fps"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_descriptor_file_bad_input(case: str, tmp_path: Path, capsys) -> None:
    header, frames, raw, outcome, what = CASES[case]
    p = _write(tmp_path / "d.jsonl", header, frames, raw)
    out = tmp_path / "r.json"
    rc = main(["replay", "--descriptors", str(p), "--model", "heuristic", "--replays", "1", "--json", str(out)])
    err = capsys.readouterr().err
    if outcome == "error":
        assert rc == 2 and not out.exists()
        line = next(ln for ln in err.splitlines() if ln.startswith("intentgate: error:"))
        assert __import__("re").search(what, line), err
        assert "Traceback" not in err
        with pytest.raises(DescriptorFileError):
            load_descriptor_case_report(p)
        return
    assert rc == 0, err
    res = json.loads(out.read_text())
    d = res["descriptors"]
    _, rep = load_descriptor_case_report(p)
    if outcome == "ok":
        assert rep.problems == 0 and d["by_reason"] == {} and "warning" not in err
        assert rep.frames == N
        return
    assert rep.problems > 0 and "intentgate: warning:" in err
    assert any(k.startswith(what) for k in d["by_reason"]), d["by_reason"]
    assert what in err  # the counts with reasons are on stderr too
    dropped = d["dropped_frames"] + d["dropped_agents"] + d["invalid_lanes"] + d["ignored_fields"]
    assert dropped == sum(d["by_reason"].values())


def test_nan_agents_are_counted_not_hidden(tmp_path: Path, capsys) -> None:
    """The issue's file: NaN x on every frame gave 0 triggers and rc 0 with nothing said."""
    p = _write(tmp_path / "d.jsonl", HEADER, _agent_frames(x=float("nan")))
    assert main(["replay", "--descriptors", str(p), "--model", "heuristic", "--replays", "1",
                 "--json", str(tmp_path / "r.json")]) == 0
    err = capsys.readouterr().err
    assert f"{N} agents dropped" in err and f"{N}x agent dropped: x must be a finite number" in err
    assert json.loads((tmp_path / "r.json").read_text())["descriptors"]["dropped_agents"] == N


def test_lane_offset_1e308_does_not_count_as_valid(tmp_path: Path) -> None:
    p = _write(tmp_path / "d.jsonl", HEADER, [_frame(k, lane_center_offset=1e308) for k in range(N)])
    case, rep = load_descriptor_case_report(p)
    assert rep.invalid_lanes == N and not any(f.lane_valid for f in case.frames)
    assert all(math.isfinite(f.lane_center_offset) for f in case.frames)


# -- model fallbacks -----------------------------------------------------------------------------
class _Flaky(KinematicHeuristic):
    """A heuristic whose every ``period``-th call raises (after a clean load check) or gives NaN."""

    period = 2
    nan = False

    def __init__(self) -> None:
        super().__init__()
        self.n = 0
        self.model_id = f"flaky-{self.period}-{self.nan}"

    def logits(self, records: Sequence[str]) -> np.ndarray:
        self.n += 1
        if self.n > 1 and self.n % self.period == 0:
            if self.nan:
                return np.full((len(records), 5), np.nan)
            raise RuntimeError("CUDA error: device-side assert triggered\n\x1b[31mnoise\x1b[0m")
        return super().logits(records)


class _FlakyRare(_Flaky):
    period = 1000


class _FlakyNaN(_Flaky):
    nan = True


class _Broken(KinematicHeuristic):
    def logits(self, records: Sequence[str]) -> np.ndarray:
        raise OSError("adapter_model.safetensors: header too large")


for _name, _cls in (("test-flaky", _Flaky), ("test-flaky-rare", _FlakyRare), ("test-flaky-nan", _FlakyNaN),
                    ("test-broken", _Broken)):
    try:
        register_model(_name, _cls)
    except ValueError:
        pass  # re-imported module


@pytest.mark.parametrize("model,extra,rc,expect", [
    ("test-flaky", [], 1, r"fell back on \d+ of \d+ calls \(50\.0%\) in v2b/intent_only, above --max-fallback-rate "
                          r"0\.05"),
    ("test-flaky", ["--max-fallback-rate", "0.6"], 0, r"warning: \d+ of \d+ intent calls failed .* model_error"),
    ("test-flaky-nan", [], 1, r"above --max-fallback-rate 0\.05"),
    ("test-flaky-rare", [], 0, r"^(?!.*warning)"),
    ("test-flaky-rare", ["--strict-model"], 0, r"^(?!.*warning)"),
    ("test-flaky", ["--strict-model", "--max-fallback-rate", "0.9"], 1, r"above --max-fallback-rate 0"),
    ("test-broken", [], 2, r"intentgate: error: intent model 'test-broken' failed|failed its load check: OSError"),
])
def test_model_fallbacks_are_counted_and_fail_above_the_rate(model, extra, rc, expect, tmp_path, capsys) -> None:
    out = tmp_path / "r.json"
    got = main(["replay", "main-case", "--config", "v2b", "--arm", "intent_only", "--replays", "2", "--model", model,
                "--json", str(out), *extra])
    cap = capsys.readouterr()
    assert got == rc, cap.err
    assert __import__("re").search(expect, cap.err, __import__("re").S), cap.err
    assert "\x1b" not in cap.err and "Traceback" not in cap.err
    if rc == 2:
        assert not out.exists()
        return
    res = json.loads(out.read_text())
    row = next(r for r in res["rows"] if r["arm"] == "intent_only")
    assert row["model_calls"] > 0 and res["model_check"]["passed"] == (rc == 0)
    if model in ("test-flaky", "test-flaky-nan"):
        assert row["model_fallbacks"] == row["model_calls"] // 2 and row["model_fallback_rate"] == 0.5
        table_row = next(ln for ln in cap.out.splitlines() if ln.startswith("v2b   intent_only"))
        assert table_row.endswith(f"  {row['model_fallbacks']}/{row['model_calls']}")
    else:
        assert row["model_fallbacks"] == 0


def test_load_errors_fail_instead_of_falling_back_to_the_heuristic(monkeypatch, capsys) -> None:
    """Only a missing LM extra picks the heuristic; any other error of the LM check is the command's error."""
    import intentgate.intent.lm as lm

    def boom() -> None:
        raise PermissionError("adapters/default: permission denied")

    monkeypatch.setattr(lm, "default_adapter_path", boom)
    assert main(["replay", "main-case", "--replays", "1", "--config", "v2b"]) == 2
    assert "permission denied" in capsys.readouterr().err
    assert replay_cli.DEFAULT_MAX_FALLBACK_RATE == 0.05


# -- CLI arguments -------------------------------------------------------------------------------
CLI_CASES: dict[str, tuple[list[str], str]] = {
    "replays-huge": (["replay", "main-case", "--replays", "100000000"], r"--replays must be between 1 and 1000"),
    "replays-zero": (["replay", "main-case", "--replays", "0"], r"--replays must be between 1 and 1000"),
    "json-a-folder": (["replay", "main-case", "--replays", "1", "--json", "{tmp}"], r"--json .* is a folder"),
    "out-a-file": (["replay", "main-case", "--replays", "1", "--out", "{tmp}/f.txt"], r"--out .*f\.txt is a file"),
    "case-and-descriptors": (["replay", "main-case", "--descriptors", "{tmp}/d.jsonl"],
                             r"give one of a case name, --descriptors FILE or --corpus-case KEY, not a case name and "
                             r"--descriptors"),
    "fallback-rate-2": (["replay", "main-case", "--max-fallback-rate", "2"], r"--max-fallback-rate must lie in"),
    "adapter-without-lm": (["replay", "main-case", "--model", "heuristic", "--adapter", "{tmp}"],
                           r"--adapter is for --model lm"),
    "bench-gate-json-folder": (["bench", "gate", "--cycles", "10", "--json", "{tmp}"], r"--json .* is a folder"),
    "max-windows-negative": (["intent", "eval", "--model", "heuristic", "--corpus", "{corpus}", "--max-windows",
                              "-5"], r"--max-windows must be >= 0"),
    "stats-json-folder": (["corpus", "stats", "{corpus}", "--json", "{tmp}"], r"--json .* is a folder"),
}


@pytest.mark.parametrize("case", list(CLI_CASES))
def test_cli_argument_errors(case: str, tmp_path: Path, capsys) -> None:
    from test_intent_synth import make_corpus

    argv, msg = CLI_CASES[case]
    (tmp_path / "f.txt").write_text("x")
    _write(tmp_path / "d.jsonl")
    corpus = make_corpus(tmp_path / "corpus", n_scenes=5) if "{corpus}" in " ".join(argv) else tmp_path
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = main([a.format(tmp=tmp_path, corpus=corpus) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert err.count("\n") == 0 and __import__("re").search(msg, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no temp file left


def test_frame_count_is_bounded(tmp_path: Path) -> None:
    from intentgate.replay.descriptor_file import DescriptorLimits

    p = _write(tmp_path / "d.jsonl")
    with pytest.raises(DescriptorFileError, match=r"more than 10 frames \(line 12\)"):
        load_descriptor_case_report(p, limits=DescriptorLimits(max_frames=10))
    assert load_descriptor_case_report(p)[1].frames == N
