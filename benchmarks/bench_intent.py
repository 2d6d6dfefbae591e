"""Intent forward latency: batched + KV-cached label-token scoring vs one plain forward per agent.

    .venv/bin/python benchmarks/bench_intent.py [--calls 200] [--agents 4] [--corpus corpus] [--json bench.json]

Same as `intentgate bench intent`; the JSON names model, calls, agents per call, median/p90 ms, the
naive median, the speedup and the cycle (intent + gate + repair) median.
"""

import sys

from intentgate.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "intent", *sys.argv[1:]]))
