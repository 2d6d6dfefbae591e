"""Preregistered acceptance criteria A1–A4 (docs/spec.md §9) as a frozen, hashed file.

`register(path, cfg)` writes the thresholds with their content hash before anything runs; every later
run re-reads the file and refuses to go on (`PreregError`) when the file was edited (its hash no longer
matches its content) or when the code's thresholds differ from the registered ones. Verdicts are kept
in a ledger beside it: a criterion that failed stays failed for the same inputs (it is never
redefined afterwards).

>>> import tempfile, pathlib
>>> from intentgate.evaluate.config import PreregConfig
>>> p = pathlib.Path(tempfile.mkdtemp()) / "prereg.json"
>>> register(p, PreregConfig())["a1_max_triggers_per_min"]
0.5
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

CRITERIA: dict[str, str] = {
    "A1": "false triggers (v2b, full, deployed) <= {a1_max_triggers_per_min}/min on the nominal segments",
    "A2": "flag (v2b Full, Red) before the drift onset in all replay cases (main case and fault injection)",
    "A3": "main-case outcomes (exits, repaired) under v2a and v2b unchanged from {a3_reference_config}",
    "A4": "merge control (descriptive): Yellow and Red inside merge windows, v1 vs v2b",
}


#: Round 3 (the operating point, docs/spec.md §9): registered in its own file beside A1–A4's.
CRITERIA_ROUND3: dict[str, str] = {
    "B1": "held-out false triggers (design {b3_design}, thresholds fitted on training folds) <= "
          "{b1_max_triggers_per_min}/min on >= {b1_min_minutes} nominal minutes from >= {b1_min_sources} sources",
    "B2": "held-out clean-case gate-before-exit (design {b3_design}) >= {b2_min_gate_before_exit}",
    "B3": "main case under {b3_design}: Baseline exits, Intent Only and Full 0/10 and repaired, with this model",
    "B4": "Full vs Geometry Only detection at matched FP with a 95 % interval, on >= {b4_min_positive_tracks} "
          "positive tracks (descriptive beyond the count)",
}


#: Round 4 (round 3 with a repair lead, docs/spec.md §9): registered in its own file; ids C1–C4.
CRITERIA_ROUND4: dict[str, str] = {
    "C1": "held-out false triggers (design {b3_design}, thresholds fitted on training folds with a "
          "{min_lead_cycles}-cycle lead) <= {b1_max_triggers_per_min}/min on >= {b1_min_minutes} nominal minutes "
          "from >= {b1_min_sources} sources",
    "C2": "held-out clean-case gate at least {min_lead_cycles} cycles before the exit (design {b3_design}) >= "
          "{b2_min_gate_before_exit}",
    "C3": "main case under {b3_design}: Baseline exits, Intent Only and Full 0/10 and repaired, with this model",
    "C4": "Full vs Geometry Only detection at matched FP with a 95 % interval, on >= {b4_min_positive_tracks} "
          "positive tracks (descriptive beyond the count)",
}


class PreregError(ValueError):
    """The preregistration file was edited after registration or disagrees with the code."""


def _digest(criteria: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(criteria, sort_keys=True).encode()).hexdigest()


def register(path: Path, cfg: Any, criteria: dict[str, str] | None = None) -> dict[str, Any]:
    """Write the thresholds (first run) or verify them (later runs); returns the registered thresholds.

    ``cfg``: a frozen `PreregConfig` (A1–A4, ``criteria`` `CRITERIA`) or `Prereg3Config` (``CRITERIA_ROUND3``).
    """
    criteria = CRITERIA if criteria is None else criteria
    path = Path(path)
    want = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    if path.exists():
        try:
            blob = json.loads(path.read_text())
            crit, stored = blob["criteria"], blob["sha256"]
        except (OSError, ValueError, KeyError, TypeError):
            raise PreregError(f"{path}: preregistration file is unreadable or was edited; refusing to run "
                              "(restore it or use a new --out)") from None
        if _digest(crit) != stored:
            raise PreregError(f"{path}: preregistration file was edited after registration (sha256 mismatch); "
                              "refusing to run")
        if crit != want:
            raise PreregError(f"{path}: registered thresholds {crit} differ from this code's {want}; "
                              "refusing to redefine a preregistered criterion")
        return crit
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"criteria": want, "sha256": _digest(want), "config_hash": cfg.content_hash(),
            "text": {k: v.format(**want) for k, v in criteria.items()}}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(blob, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return want


def keep_failures(ledger: Path, key: str, verdicts: list[dict[str, str]]) -> list[dict[str, str]]:
    """Apply the ledger: a criterion recorded as failed under ``key`` stays failed; new verdicts are recorded."""
    ledger = Path(ledger)
    try:
        book = json.loads(ledger.read_text()) if ledger.exists() else {}
    except (OSError, ValueError):
        book = {}
    old = book.get(key, {})
    out = []
    for v in verdicts:
        prev = old.get(v["id"])
        if prev == "fail" and v["verdict"] == "pass":
            v = {**v, "verdict": "fail", "value": v["value"] + " (a recorded failure is not redefined)"}
        out.append(v)
        old.setdefault(v["id"], v["verdict"])
    book[key] = old
    tmp = ledger.with_name(ledger.name + ".tmp")
    tmp.write_text(json.dumps(book, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, ledger)
    return out
