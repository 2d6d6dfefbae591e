"""Per-cycle JSON Lines logs and atomic JSON results (kept out of the cycle step)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

from ..cycle import CycleInput, CycleOutcome, EgoSim, FallbackReason, LogRisk


@dataclass(frozen=True, slots=True)
class CycleLogRow:
    """One row of the per-cycle JSON Lines log (field order = JSON key order)."""

    cycle: int
    t: float  # s, rounded to 1e-6
    config_hash: str
    model_id: str
    arm: str
    s: float | None  # None in arms that run no gate (Baseline, Envelope Only)
    s_bar: float | None
    confidence: float | None
    label: str | None
    pi_pred: str | None
    risk: LogRisk  # "green" | "yellow" | "red" | "off" (no gate in this arm)
    gate: bool  # Red acted on this cycle (correction issued)
    envelope_reject: bool
    ego_y: float  # m, executed lateral position in the trusted frame at the end of the cycle
    committed_y: tuple[float, ...]  # m, committed horizon lateral positions (rounded to 1e-6)
    committed_mode: str  # "nominal" | "repair"
    compute_ms: float  # wall-clock intent + gate + repair
    intent_ms: float
    deadline_miss: bool  # intent call exceeded its budget
    fallback: FallbackReason | None  # why the model was bypassed
    n_agents: int
    notes: tuple[str, ...]
    focal_agent: str | None
    eligible: bool | None
    raised: bool
    records: tuple[str, ...]  # serialized records the model saw
    probs: tuple[tuple[float, ...], ...]  # (n_agents, 5) calibrated probabilities


def cycle_log_row(inp: CycleInput, out: CycleOutcome, pose_after: EgoSim, config_hash: str,
                  model_id: str) -> CycleLogRow:
    """The log row of one stepped cycle (``pose_after``: the executed pose at the end of the cycle)."""
    lay, dec = out.layer, out.decision
    return CycleLogRow(
        cycle=out.cycle, t=round(out.t, 6), config_hash=config_hash, model_id=model_id, arm=out.arm,
        s=dec.s if dec else None, s_bar=dec.s_bar if dec else None,
        confidence=dec.confidence if dec else None, label=dec.label if dec else None,
        pi_pred=dec.pi_pred if dec else None, risk=out.risk, gate=out.record.gated,
        envelope_reject=out.record.envelope_reject, ego_y=pose_after.y, committed_y=out.record.committed_y,
        committed_mode=out.trajectory.mode, compute_ms=out.compute_ms, intent_ms=out.intent_ms,
        deadline_miss=out.deadline_miss, fallback=lay.fallback if lay else None,
        n_agents=len(lay.agents) if lay else len(inp.agents), notes=lay.notes if lay else (),
        focal_agent=dec.focal_agent if dec else None, eligible=dec.eligible if dec else None,
        raised=out.raised, records=lay.records if lay else (),
        probs=tuple(x.probs for x in lay.dists) if lay else ())


class JsonlLog:
    """JSON Lines writer flushed every row, so a killed run leaves a readable prefix."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = open(path, "w", encoding="utf-8")
        self.write({"header": header})

    def write(self, row: dict[str, Any]) -> None:
        self._fh.write(json.dumps(row, separators=(",", ":")) + "\n")
        self._fh.flush()

    def write_row(self, row: CycleLogRow) -> None:
        self.write(asdict(row))

    def close(self) -> None:
        self._fh.close()


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf: "no value") replaced by None, so that the file is
    standard JSON (``null``) that every parser reads.

    >>> json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": (2, "x")})
    {'a': None, 'b': [1.0, None], 'c': [2, 'x']}
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write standard JSON (non-finite floats as ``null``) via a temp file + rename (never a truncated result)."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(json_safe(obj), fh, indent=2, allow_nan=False)
        fh.write("\n")
    os.replace(tmp, path)
