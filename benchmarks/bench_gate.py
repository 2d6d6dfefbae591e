"""Gate arithmetic benchmark: per-cycle `gate_step` vs vectorized `gate_batch` on a long synthetic log.

    .venv/bin/python benchmarks/bench_gate.py [--cycles 200000]   (same as `intentgate bench gate`)
"""

import sys

from intentgate.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", "gate", *sys.argv[1:]]))
