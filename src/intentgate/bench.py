"""Benchmarks: gate arithmetic (per-cycle vs vectorized); the per-cycle compute of the whole layer is
`intentgate.replay.harness.cycle_compute_ms`.

Speed is measured here, never asserted in timed tests. Each benchmark prints medians and the ratio
against a baseline measured in the same run.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .config import GateConfig, get_config
from .gate import GateInput, gate_batch, gate_step
from .types import LABELS, MODES, GateState


def synthetic_log(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A long synthetic log: (confidence, label index, mode index), each (n,)."""
    rng = np.random.default_rng(seed)
    conf = rng.uniform(0.2, 1.0, n)
    labels = rng.integers(-1, len(LABELS), n)  # -1 = no model output this cycle
    modes = rng.integers(0, len(MODES), n)
    return conf, labels, modes


def gate_loop(conf: np.ndarray, labels: np.ndarray, modes: np.ndarray, cfg: GateConfig,
              state: GateState | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-cycle path: iterate `gate_step` from ``state``; returns (s_bar, raised, risk codes)."""
    st = state if state is not None else GateState()
    n = len(conf)
    s_bar = np.empty(n)
    raised = np.empty(n, dtype=bool)
    risk = np.empty(n, dtype=np.int8)
    codes = {"green": 0, "yellow": 1, "red": 2}
    cl = conf.tolist()
    ll = labels.tolist()
    ml = modes.tolist()
    for i in range(n):
        li = ll[i]
        st, d = gate_step(st, GateInput(cl[i], LABELS[li] if li >= 0 else None, MODES[ml[i]]), cfg)
        s_bar[i] = d.s_bar
        raised[i] = d.raised
        risk[i] = codes[d.risk.value]
    return s_bar, raised, risk


@dataclass(frozen=True, slots=True)
class GateBench:
    cycles: int
    repeats: int
    config_hash: str
    loop_median_s: float
    batch_median_s: float
    loop_cycles_per_s: float
    batch_cycles_per_s: float
    ratio: float  # batch speed / loop speed
    identical: bool

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def pretty(self) -> str:
        return (f"gate bench [{self.config_hash}] {self.cycles} cycles x {self.repeats} repeats\n"
                f"  per-cycle : median {self.loop_median_s * 1e3:9.2f} ms  {self.loop_cycles_per_s:12,.0f} cycles/s\n"
                f"  vectorized: median {self.batch_median_s * 1e3:9.2f} ms  {self.batch_cycles_per_s:12,.0f} cycles/s\n"
                f"  ratio vectorized/per-cycle: {self.ratio:.1f}x   identical results: {self.identical}")


#: longest synthetic log `bench_gate` builds, cycles (about a minute per repeat on 2 cores at this size)
MAX_BENCH_CYCLES = 1_000_000


def bench_gate(cycles: int = 200_000, repeats: int = 5, cfg: GateConfig | None = None) -> GateBench:
    cfg = cfg or get_config("v2b").gate
    if not 1 <= cycles <= MAX_BENCH_CYCLES:
        raise ValueError(f"--cycles must be in [1, {MAX_BENCH_CYCLES}], got {cycles}")
    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {repeats}")
    conf, labels, modes = synthetic_log(cycles)
    lt, bt = [], []
    ref = None
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        ref = gate_loop(conf, labels, modes, cfg)
        lt.append(time.perf_counter() - t)
        t = time.perf_counter()
        out = gate_batch(conf, labels, modes, cfg)
        bt.append(time.perf_counter() - t)
    assert ref is not None and out is not None
    same = bool(np.array_equal(ref[0], out.s_bar) and np.array_equal(ref[1], out.raised)
                and np.array_equal(ref[2], out.risk))
    lm, bm = statistics.median(lt), statistics.median(bt)
    return GateBench(cycles, repeats, cfg.content_hash(), lm, bm, cycles / lm, cycles / bm, lm / bm, same)

