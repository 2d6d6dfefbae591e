"""Regenerate the golden replay outcomes (run deliberately, review the diff, commit).

    .venv/bin/python tests/golden/regenerate.py
"""

import json
from pathlib import Path

from intentgate.config import get_config
from intentgate.intent import create_model
from intentgate.replay import run_experiment
from intentgate.scenarios import build_case, case_names


def golden(case_name: str) -> dict:
    exp = run_experiment(build_case(case_name), [get_config(n) for n in ("v1", "v2a", "v2b")],
                         create_model("heuristic"), replays=2)
    return {
        "scenario": exp.scenario,
        "model": exp.model_id,
        "anchors": {k: (None if v is None else round(v, 6)) for k, v in exp.to_json()["anchors"].items()},
        "rows": [{k: r[k] for k in ("config", "arm", "exits", "repaired", "identical_decisions", "gate_cycle",
                                     "config_hash")}
                 for r in exp.to_json()["rows"]],
    }


if __name__ == "__main__":
    out = Path(__file__).parent
    for name in case_names():
        (out / f"replay_{name}.json").write_text(json.dumps(golden(name), indent=1) + "\n")
        print("wrote", name)
