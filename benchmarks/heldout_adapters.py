"""Scene-disjoint held-out accuracy of the shipped LM adapters on a corpus built from more data than they saw.

The adapters were trained on the train split of the 57-scene corpus; a larger corpus reshuffles the split, so its
val split holds scenes some adapter trained on. Windows of scenes from data folders the adapters never saw
(``--new-folder``, relative to the data root, e.g. ``scenarionet/womd-gpudrive``) are held out for every adapter;
this scores them and the paired differences with a scene-bootstrap interval.

    .venv/bin/python benchmarks/heldout_adapters.py --corpus corpus/ --data ../shared/data \
        --new-folder scenarionet/womd-gpudrive --new-folder scenarionet/womd-noego \
        --new-folder commonroad/ngsim-2018b --adapter src/intentgate/adapters/default --cheap gbm+logreg
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def new_scene_ids(data: Path, folders: list[str]) -> set[str]:
    """Scene ids (``source/scene``) read from every file under the given data folders."""
    from intentgate.data.config import CorpusConfig
    from intentgate.data.readers import commonroad, scenarionet

    cfg = CorpusConfig()
    out: set[str] = set()
    for folder in folders:
        base = data / folder
        kind = folder.split("/")[0]
        reader = {"scenarionet": scenarionet, "commonroad": commonroad}[kind]
        files = sorted(str(p) for p in base.rglob("*.pkl" if kind == "scenarionet" else "*.xml"))
        for f in files:
            try:
                for sc in reader.read(f, cfg):
                    out.add(sc.scene_id)
            except Exception as exc:  # noqa: BLE001 - a file the corpus skipped is skipped here too
                print(f"skip {f}: {str(exc)[:80]}", file=sys.stderr)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--corpus", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--new-folder", action="append", required=True)
    ap.add_argument("--adapter", action="append", required=True)
    ap.add_argument("--cheap", action="append", default=[],
                    help="a cheap model fitted on the corpus train split, scored on the same windows (e.g. gbm+logreg)")
    ap.add_argument("--split", default="all", choices=("val", "all"))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from intentgate.intent import create_model
    from intentgate.intent.calibration import evaluate_logits
    from intentgate.intent.lm import read_adapter_meta
    from intentgate.intent.splits import load_split
    from intentgate.training.cv import HeldOut, paired_accuracy, score

    new = new_scene_ids(Path(args.data), args.new_folder)
    rows = {}
    held = {}
    for a in args.adapter:
        col = read_adapter_meta(Path(a))["config"]["record_column"]
        sp = load_split(args.corpus, args.split, col)
        keep = np.array([s.split("/", 1)[-1] in new or s in new for s in sp.scenes])
        recs = [r for r, k in zip(sp.records, keep, strict=True) if k]
        labels = np.asarray(sp.labels)[keep]
        scenes = np.asarray(sp.scenes)[keep]
        model = create_model("lm", adapter=Path(a))
        z = score(model, recs)
        m = evaluate_logits(z, labels, model.tau).to_dict()
        rows[Path(a).name] = {"n": int(keep.sum()), "scenes": int(len(set(scenes))), "model": model.model_id,
                              **{k: m[k] for k in ("accuracy", "nll", "ece")}}
        held[Path(a).name] = HeldOut(("new",), z, labels, tuple(str(x) for x in scenes))
        print(f"{Path(a).name}: {keep.sum()} windows from {len(set(scenes))} new scenes: accuracy {m['accuracy']:.3f}, "
              f"NLL {m['nll']:.3f}, ECE {m['ece']:.3f}", flush=True)
    for c in args.cheap:
        model = create_model(c, corpus=args.corpus)
        sp = load_split(args.corpus, args.split, model.record_column)
        keep = np.array([s.split("/", 1)[-1] in new or s in new for s in sp.scenes])
        recs = [r for r, k in zip(sp.records, keep, strict=True) if k]
        labels, scenes = np.asarray(sp.labels)[keep], np.asarray(sp.scenes)[keep]
        z = model.logits(recs)
        m = evaluate_logits(z, labels, model.tau).to_dict()
        rows[c] = {"n": int(keep.sum()), "scenes": int(len(set(scenes))), "model": model.model_id,
                   **{k: m[k] for k in ("accuracy", "nll", "ece")}}
        held[c] = HeldOut(("new",), z, labels, tuple(str(x) for x in scenes))
        print(f"{c}: {keep.sum()} windows from {len(set(scenes))} new scenes: accuracy {m['accuracy']:.3f}, "
              f"NLL {m['nll']:.3f}, ECE {m['ece']:.3f}", flush=True)
    names = list(rows)
    for b in names[1:]:
        d = paired_accuracy([held[names[0]]], [held[b]])
        rows[b]["paired_vs_" + names[0]] = d
        print(f"{names[0]} - {b}: {json.dumps(d)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
