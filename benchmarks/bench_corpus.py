"""Corpus-build throughput (windows per second), local process pool vs Ray, 2 workers.

    .venv/bin/python benchmarks/bench_corpus.py [DATA] [--workers 2] [--limit N]
    (same as `intentgate bench corpus DATA`; DATA defaults to ../shared/data or $INTENTGATE_DATA)
"""

import os
import sys
from pathlib import Path

from intentgate.cli import main

if __name__ == "__main__":
    args = sys.argv[1:]
    if not args or args[0].startswith("-"):
        default = Path(__file__).resolve().parents[1].parent / "shared" / "data"
        data = os.environ.get("INTENTGATE_DATA", str(default))
        args = [data, *args]
    sys.exit(main(["bench", "corpus", *args]))
