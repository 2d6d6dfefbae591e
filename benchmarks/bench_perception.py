"""End-to-end and per-stage frames per second of the perception stack on 2 cores.

Usage (from the repository root)::

    python benchmarks/bench_perception.py [VIDEO] [--frames 100] [--repeats 3]

Defaults to ``../shared/data/video/solidWhiteRight.mp4`` and the YOLOX-nano weights beside it;
``INTENTGATE_DATA`` overrides the data folder. Prints per-stage median milliseconds and fps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from intentgate.perception.bench import run_bench
from intentgate.perception.config import PERCEPTION_V1


def main(argv: list[str] | None = None) -> int:
    data = Path(os.environ.get("INTENTGATE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("video", nargs="?", default=str(data / "video" / "solidWhiteRight.mp4"))
    p.add_argument("--weights", default=str(data / "weights" / "yolox_nano.onnx"))
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    if not Path(a.video).is_file() or not Path(a.weights).is_file():
        print(f"skip: video or weights absent ({a.video}, {a.weights})", file=sys.stderr)
        return 0
    import dataclasses

    cfg = PERCEPTION_V1.replace(detector=dataclasses.replace(PERCEPTION_V1.detector, threads=a.threads))
    res = run_bench(a.video, a.weights, cfg, frames=a.frames, repeats=a.repeats)
    print(f"{'stage':<12} {'median ms':>10} {'fps':>8}")
    for s, ms in res["median_ms"].items():
        print(f"{s:<12} {ms:>10.2f} {res['stage_fps'][s]:>8.1f}")
    print(f"{'end-to-end':<12} {'':>10} {res['end_to_end_fps']:>8.2f}")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
