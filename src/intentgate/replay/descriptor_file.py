"""Load a perception descriptors file (``intentgate perceive`` output) as a replay case.

Format: a JSON Lines file whose first line is ``{"header": {...}}`` and whose other lines are one
frame each (``frame``, ``t``, ``lane_valid``, ``lane_center_offset``, ``ego_speed``, ``agents``).

Validation at this boundary follows the rest of the loader (`AgentDescriptor` rules, nothing dropped in
silence), with the plausibility limits of `DescriptorLimits`:

- a line that is not JSON (a killed perception run's last line) or not a frame object, a frame whose
  ``frame`` is not a non-negative integer or whose ``t`` is not a finite number: the frame is dropped;
- an agent with a missing, non-finite, boolean or string numeric field, an unknown lane / phase, a bad
  id or size: the agent is dropped; ``agents`` that is not a list: the frame keeps no agents;
- the v5 rates ``speed_rate`` / ``closing_rate`` (m/s²) are optional: absent or ``null`` is None (not known;
  files written before v5 have neither), any other value that is not a finite number drops the agent as above;
- a ``lane_center_offset`` that is not a finite number or lies beyond ``max_lane_offset``: the frame's
  lane estimate is invalid; a bad per-frame ``ego_speed`` or header ``lane_width_m`` is ignored;
- refused with `DescriptorFileError`: a header that is not an object, a header ``fps`` /
  ``ego_speed_mps`` outside its limits, no readable frame, more than ``max_frames`` frames, or an implausible
  timeline (longer than ``max_duration_s``, which bounds the replay's cycle count, or a gap between
  consecutive frames beyond ``max_gap_s``).

Every drop is counted by reason in `LoadReport` (printed by ``replay`` and written into its JSON).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..perception.config import MAX_EGO_SPEED_MPS
from ..scenarios import Case, PerceptionFrame
from ..types import AgentDescriptor, DescriptorError

_AGENT_FIELDS = tuple(f.name for f in dataclasses.fields(AgentDescriptor))
_NUMERIC = ("x", "y", "closing_speed", "heading_offset", "length", "width", "history_s", "lateral_rate")
_REQUIRED = ("agent_id", "x", "y", "closing_speed", "heading_offset", "lane", "phase")
#: Optional numeric agent fields: absent or null → None (not known).
_OPTIONAL_NUMERIC = ("speed_rate", "closing_rate")


@dataclass(frozen=True, slots=True)
class DescriptorLimits:
    """Plausibility limits of a descriptors file."""

    max_fps: float = 1000.0  # frames/s, header fps above this (or <= 0) is refused
    max_ego_speed: float = MAX_EGO_SPEED_MPS  # m/s (360 km/h, as perceive), outside [0, this]: refused / ignored
    max_lane_offset: float = 20.0  # m, |lane_center_offset| beyond this (about 5 lanes) is not a lane estimate
    lane_width_range: tuple[float, float] = (2.0, 6.0)  # m, plausible header lane_width_m
    max_duration_s: float = 1800.0  # s, longest clip (bounds the replay: 18 000 cycles at 10 Hz)
    max_gap_s: float = 5.0  # s, largest gap between consecutive frames of one clip
    max_frames: int = 200_000  # frames, longest file read (about 1.9 h at 30 frames/s)
    max_reasons: int = 50  # example reasons kept (every reason is counted)


DEFAULT_LIMITS = DescriptorLimits()


class DescriptorFileError(ValueError):
    """The descriptors file cannot be replayed (named, with the reason)."""


@dataclass(frozen=True, slots=True)
class LoadReport:
    """What the loader kept and dropped."""

    frames: int  # frames kept
    bad_lines: int  # frames dropped (bad JSON, not a frame, bad frame index or t)
    dropped_agents: int  # agents dropped
    reasons: tuple[str, ...]  # the first `DescriptorLimits.max_reasons` reasons, with line numbers
    invalid_lanes: int = 0  # frames whose lane estimate was refused (set invalid)
    ignored: int = 0  # other ignored fields (bad per-frame ego_speed, agents not a list)
    counts: tuple[tuple[str, int], ...] = ()  # (reason kind, count), most frequent first

    @property
    def problems(self) -> int:
        return self.bad_lines + self.dropped_agents + self.invalid_lanes + self.ignored

    def summary(self) -> str:
        """One line for stderr."""
        head = (f"descriptors: {self.frames} frames kept, {self.bad_lines} dropped, {self.dropped_agents} agents "
                f"dropped, {self.invalid_lanes} lane estimates refused, {self.ignored} fields ignored")
        if not self.counts:
            return head
        return head + ": " + "; ".join(f"{n}x {k}" for k, n in self.counts[:8])

    def to_json(self) -> dict[str, Any]:
        return {"frames": self.frames, "dropped_frames": self.bad_lines, "dropped_agents": self.dropped_agents,
                "invalid_lanes": self.invalid_lanes, "ignored_fields": self.ignored,
                "by_reason": dict(self.counts), "examples": list(self.reasons)}


class _NotAFloat(ValueError):
    """A JSON integer literal that no finite float holds (beyond ±1.8e308, or too many digits to parse)."""


def _finite_int(text: str) -> int:
    """``parse_int`` of `json.loads`: the integer, or `_NotAFloat` where ``float()`` of it would overflow."""
    if len(text.lstrip("-")) > 309:
        raise _NotAFloat(f"an integer of {len(text.lstrip('-'))} digits")
    v = int(text)
    if abs(v) > _FLOAT_MAX:
        raise _NotAFloat(f"an integer of {len(text.lstrip('-'))} digits")
    return v


_FLOAT_MAX = int(__import__("sys").float_info.max)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _agent(d: Any) -> AgentDescriptor:
    """One agent object → `AgentDescriptor`; raises `DescriptorError` with the reason kind."""
    if not isinstance(d, dict):
        raise DescriptorError(f"not an object ({type(d).__name__})")
    missing = [k for k in _REQUIRED if k not in d]
    if missing:
        raise DescriptorError(f"missing field(s) {', '.join(missing)}")
    for k in _NUMERIC:
        if k in d and not _is_number(d[k]):
            raise DescriptorError(f"{k} must be a finite number, got {type(d[k]).__name__}")
    for k in _OPTIONAL_NUMERIC:
        if d.get(k) is not None and not _is_number(d[k]):
            raise DescriptorError(f"{k} must be a finite number or null, got {type(d[k]).__name__}")
    aid = d["agent_id"]
    if isinstance(aid, bool) or not isinstance(aid, (str, int)) or str(aid) == "":
        raise DescriptorError("agent_id must be a non-empty string or integer")
    occ = d.get("occluded", False)
    if not isinstance(occ, bool):
        raise DescriptorError("occluded must be true or false")
    kw = {k: d[k] for k in _AGENT_FIELDS if k in d}
    kw["agent_id"], kw["occluded"] = str(aid), occ
    for k in ("lane", "phase"):
        if not isinstance(kw[k], str):
            raise DescriptorError(f"{k} must be a string")
    return AgentDescriptor(**kw)


def _kind(msg: str) -> str:
    """Reason kind without the value (``lane must be one of …, got 'x'`` → ``lane must be one of …``)."""
    return msg.split(", got ")[0].split(": size")[0].removeprefix("agent ")


def load_descriptor_case(path: Path, lane_half_width: float | None = None) -> Case:
    """Read ``descriptors.jsonl`` into a `Case`; raises `FileNotFoundError` / `DescriptorFileError` clearly."""
    case, _ = load_descriptor_case_report(path, lane_half_width)
    return case


def _header_number(header: dict[str, Any], key: str, lo: float, hi: float, path: Path, lo_open: bool) -> float | None:
    v = header.get(key)
    if v is None:
        return None
    ok = _is_number(v) and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        bound = f"({lo:g}, {hi:g}]" if lo_open else f"[{lo:g}, {hi:g}]"
        raise DescriptorFileError(f"{path}: header {key} must be a number in {bound}, got {v!r}")
    return float(v)


def load_descriptor_case_report(path: Path, lane_half_width: float | None = None,
                                limits: DescriptorLimits = DEFAULT_LIMITS) -> tuple[Case, LoadReport]:
    """`load_descriptor_case` plus the `LoadReport` of what was dropped and why."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"descriptors file not found: {path}")
    header: dict[str, Any] = {}
    seen_header = False
    rows: list[tuple[int, PerceptionFrame]] = []  # (line, frame)
    bad = dropped = invalid_lanes = ignored = 0
    reasons: list[str] = []
    kinds: Counter[str] = Counter()
    frames_seen: dict[int, int] = {}  # frame index → line it was first read from
    speed = None

    def note(ln: int, kind: str, detail: str = "") -> None:
        kinds[kind] += 1
        if len(reasons) < limits.max_reasons:
            reasons.append(f"line {ln}: {kind}{detail}")

    with open(path, encoding="utf-8", errors="replace") as fh:
        for ln, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line, parse_int=_finite_int)
            except _NotAFloat as exc:
                bad += 1
                note(ln, "line dropped: a number that is not a finite float", f" ({path.name}: {exc})")
                continue
            except (ValueError, RecursionError):  # JSONDecodeError is a ValueError
                bad += 1
                note(ln, "frame dropped: not JSON (truncated?)")
                continue
            if isinstance(obj, dict) and "header" in obj:
                if seen_header or rows:
                    bad += 1
                    note(ln, "line dropped: header after the first line")
                    continue
                if obj["header"] is not None and not isinstance(obj["header"], dict):
                    raise DescriptorFileError(f"{path}: line {ln}: the header must be an object, got "
                                              f"{type(obj['header']).__name__}")
                header, seen_header = obj["header"] or {}, True
                continue
            if not isinstance(obj, dict):
                bad += 1
                note(ln, "frame dropped: not a frame object", f" ({type(obj).__name__})")
                continue
            fr_i, t = obj.get("frame", len(rows)), obj.get("t")  # t: checked by _is_number below
            if isinstance(fr_i, bool) or not isinstance(fr_i, int) or fr_i < 0:
                bad += 1
                note(ln, "frame dropped: frame must be a non-negative integer", f" (got {fr_i!r})"[:60])
                continue
            if not _is_number(t):
                bad += 1
                note(ln, "frame dropped: t must be a finite number", f" (got {t!r})"[:60])
                continue
            if fr_i in frames_seen:
                bad += 1
                note(ln, "frame dropped: frame given again", f" (frame {fr_i}, first on line {frames_seen[fr_i]})")
                continue
            frames_seen[fr_i] = ln
            agents = []
            raw_agents = obj.get("agents") or []
            if not isinstance(raw_agents, list):
                ignored += 1
                note(ln, "agents is not a list: frame kept without agents")
                raw_agents = []
            for a in raw_agents:
                try:
                    agents.append(_agent(a))
                except (DescriptorError, TypeError) as exc:
                    dropped += 1
                    note(ln, f"agent dropped: {_kind(str(exc))}")
            lco, lane_flag = obj.get("lane_center_offset"), obj.get("lane_valid", True)
            valid = lco is not None and lane_flag is True
            if lco is not None and not (_is_number(lco) and abs(lco) <= limits.max_lane_offset):
                invalid_lanes += 1
                valid = False
                note(ln, f"lane estimate refused: lane_center_offset not a finite number within "
                         f"±{limits.max_lane_offset:g} m", f" (got {lco!r})"[:60])
            elif not isinstance(lane_flag, bool):
                invalid_lanes += 1
                valid = False
                note(ln, "lane estimate refused: lane_valid must be true or false")
            elif lane_flag and lco is None and "lane_valid" in obj:
                invalid_lanes += 1
                note(ln, "lane estimate refused: lane_valid true without a lane_center_offset")
            es = obj.get("ego_speed")
            if es is not None:
                if _is_number(es) and 0.0 <= es <= limits.max_ego_speed:
                    speed = float(es) if speed is None else speed
                else:
                    ignored += 1
                    note(ln, f"ego_speed ignored: not a number in [0, {limits.max_ego_speed:g}] m/s",
                         f" (got {es!r})"[:60])
            if len(rows) >= limits.max_frames:
                raise DescriptorFileError(f"{path}: more than {limits.max_frames} frames (line {ln}); not a clip "
                                          "this loader replays")
            off = float(lco) if valid and lco is not None else 0.0
            rows.append((ln, PerceptionFrame(fr_i, float(t), off, valid, tuple(agents))))  # type: ignore[arg-type]
    if not rows:
        raise DescriptorFileError(f"{path}: no readable frames" + (f" ({reasons[0]})" if reasons else ""))
    rows.sort(key=lambda r: r[1].t)
    t_first = rows[0][1].t
    span = rows[-1][1].t - t_first
    if span > limits.max_duration_s:
        raise DescriptorFileError(f"{path}: timeline not plausible: frames span {span:g} s (line {rows[0][0]} to "
                                  f"line {rows[-1][0]}), more than {limits.max_duration_s:g} s")
    for (l0, a), (l1, b) in zip(rows, rows[1:], strict=False):
        if b.t - a.t > limits.max_gap_s:
            raise DescriptorFileError(f"{path}: timeline not plausible: {b.t - a.t:g} s between the frames of line "
                                      f"{l0} and line {l1} (at most {limits.max_gap_s:g} s)")
    frames = [PerceptionFrame(f.frame, f.t - t_first, f.lane_center_offset, f.lane_valid, f.agents) for _, f in rows]
    fps = _header_number(header, "fps", 0.0, limits.max_fps, path, lo_open=True)
    if fps is None:
        if len(frames) < 2 or span <= 0:
            raise DescriptorFileError(f"{path}: no header fps and fewer than two distinct frame times to infer it")
        fps = (len(frames) - 1) / span
        if not 0 < fps <= limits.max_fps:
            raise DescriptorFileError(f"{path}: inferred frame rate {fps:g} frames/s not plausible")
    lw, (lw_lo, lw_hi) = header.get("lane_width_m"), limits.lane_width_range
    if lw is not None and not (_is_number(lw) and lw_lo <= lw <= lw_hi):
        ignored += 1
        note(1, f"header lane_width_m ignored: not a number in [{lw_lo:g}, {lw_hi:g}] m, 3.6 m used",
             f" (got {lw!r})"[:60])
        lw = None
    lw = float(lw) if lw is not None else 3.6
    half = lane_half_width if lane_half_width is not None else lw / 2
    hs = _header_number(header, "ego_speed_mps", 0.0, limits.max_ego_speed, path, lo_open=False)
    ego_speed = hs if hs is not None else (speed if speed is not None else 25.0)
    video = header.get("video")
    name = Path(video).name if isinstance(video, str) and video else path.stem
    case = Case(name=f"video:{name}", description=f"descriptors from {path.name}", params=None,
                frames=tuple(frames), frame_rate_hz=fps, ego_speed=ego_speed, interaction_agent=None,
                interaction_kind="none", lane_half_width=half)
    counts = tuple(sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0])))
    return case, LoadReport(len(frames), bad, dropped, tuple(reasons), invalid_lanes, ignored, counts)
