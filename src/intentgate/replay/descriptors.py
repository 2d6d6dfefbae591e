"""Load a perception descriptors file (``intentgate perceive`` output) as a replay case.

Format: a JSON Lines file whose first line is ``{"header": {...}}`` and whose other lines are one
frame each (``frame``, ``t``, ``lane_valid``, ``lane_center_offset``, ``ego_speed``, ``agents``).
Bad lines never abort the load: a truncated last line (a killed perception run) is dropped, an agent
with non-finite or invalid fields is dropped, and every drop is counted in `LoadReport`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

from ..scenarios import Case, PerceptionFrame
from ..types import AgentDescriptor, DescriptorError

_AGENT_FIELDS = tuple(f.name for f in dataclasses.fields(AgentDescriptor))


@dataclass(frozen=True, slots=True)
class LoadReport:
    frames: int
    bad_lines: int
    dropped_agents: int
    reasons: tuple[str, ...]


def _agent(d: dict) -> AgentDescriptor:
    kw = {k: d[k] for k in _AGENT_FIELDS if k in d}
    kw["agent_id"] = str(kw.get("agent_id", ""))
    kw["occluded"] = bool(kw.get("occluded", False))
    return AgentDescriptor(**kw)


def load_descriptor_case(path: Path, lane_half_width: float | None = None) -> Case:
    """Read ``descriptors.jsonl`` into a `Case`; raises `FileNotFoundError`/`ValueError` clearly."""
    case, _ = load_descriptor_case_report(path, lane_half_width)
    return case


def load_descriptor_case_report(path: Path, lane_half_width: float | None = None) -> tuple[Case, LoadReport]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"descriptors file not found: {path}")
    header: dict = {}
    frames: list[PerceptionFrame] = []
    bad = dropped = 0
    reasons: list[str] = []
    speed = None
    with open(path, encoding="utf-8", errors="replace") as fh:
        for ln, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                bad += 1
                reasons.append(f"line {ln}: not JSON (truncated?)")
                continue
            if "header" in obj:
                header = obj["header"] or {}
                continue
            try:
                t = float(obj["t"])
                if not math.isfinite(t):
                    raise ValueError("t not finite")
            except (KeyError, TypeError, ValueError) as exc:
                bad += 1
                reasons.append(f"line {ln}: bad frame ({exc})")
                continue
            agents = []
            for a in obj.get("agents") or []:
                try:
                    agents.append(_agent(a))
                except (DescriptorError, TypeError, KeyError) as exc:
                    dropped += 1
                    reasons.append(f"line {ln}: agent dropped ({exc})")
            lco = obj.get("lane_center_offset")
            valid = bool(obj.get("lane_valid", lco is not None)) and lco is not None and \
                math.isfinite(float(lco))
            if speed is None and obj.get("ego_speed") is not None:
                speed = float(obj["ego_speed"])
            frames.append(PerceptionFrame(int(obj.get("frame", len(frames))), t,
                                          float(lco) if valid else 0.0, valid, tuple(agents)))
    if not frames:
        raise ValueError(f"{path}: no readable frames")
    frames.sort(key=lambda f: f.t)
    t_first = frames[0].t
    frames = [PerceptionFrame(f.frame, f.t - t_first, f.lane_center_offset, f.lane_valid, f.agents)
              for f in frames]
    fps = float(header.get("fps") or (len(frames) - 1) / max(frames[-1].t, 1e-6))
    lw = float(header.get("lane_width_m") or 3.6)
    half = lane_half_width if lane_half_width is not None else lw / 2
    speed = float(header.get("ego_speed_mps") or speed or 25.0)
    case = Case(name=f"video:{Path(header.get('video', path.stem)).name}",
                description=f"descriptors from {path.name}", params=None, frames=tuple(frames),
                frame_rate_hz=fps, ego_speed=speed, interaction_agent=None, interaction_kind="none",
                lane_half_width=half)
    return case, LoadReport(len(frames), bad, dropped, tuple(reasons[:50]))
