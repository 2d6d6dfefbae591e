"""Memo of the pure parts of the cycle step, shared by the runs of one case (docs/spec.md §10.2).

The evaluation replays every case under 17 arm × configuration × score-variant runs plus three
uninjected controls. Those runs consume identical inputs until their executed trajectories diverge
(before the first Red every arm drives the Baseline's path), and runs whose gate raises on the same
cycles drive identical paths to the end. Three parts of a cycle are pure functions of values that the
runs share, so `StepMemo` computes each once per distinct argument and hands the same frozen result to
every run that asks again:

- ``frame``: `step.frame_input` — the perception frame made ego-relative at the executed pose;
- ``perceive``: carry → forecast → serialize → intent → calibrated distributions (`layer.perceive`),
  keyed by the layer's agent memory, the cycle input and the configuration parts it reads;
- ``plan``: the planner's committed horizon (and its rounded waypoints) for a pose, a perceived lane
  centre and the gating flag.

The gate, its state and everything per-run stay outside the memo, so a memoised run decides exactly
what an unmemoised one decides (tested bit for bit). What differs is the recorded wall clock: a hit
costs a lookup, so ``compute_ms`` of a memoised cycle is not the cycle's compute time. The memo is
therefore for batch evaluation only; replays that report latency (the main case, ``--realtime``)
never use one, and a realtime `DeadlineIntent` bypasses it (its deadline depends on the clock).

>>> m = StepMemo()
>>> m.get("plan", (1, 2), lambda: "computed"), m.get("plan", (1, 2), lambda: "again")
('computed', 'computed')
>>> m.stats()["plan"]
{'hits': 1, 'misses': 1}
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any, TypeVar

T = TypeVar("T")

#: Tables of a `StepMemo`.
TABLES: tuple[str, ...] = ("frame", "perceive", "plan")


class StepMemo:
    """Per-case memo tables; bounded (a table that fills up is cleared, never grows without limit)."""

    def __init__(self, max_entries: int = 100_000) -> None:
        self.max_entries = max_entries
        self._tables: dict[str, dict[Hashable, Any]] = {name: {} for name in TABLES}
        self._hits = dict.fromkeys(TABLES, 0)
        self._misses = dict.fromkeys(TABLES, 0)

    def get(self, table: str, key: Hashable, compute: Callable[[], T]) -> T:
        """The value stored under ``key`` in ``table``, computing (and storing) it on a miss."""
        tab = self._tables[table]
        try:
            value: T = tab[key]
        except KeyError:
            self._misses[table] += 1
            value = compute()
            if len(tab) >= self.max_entries:
                tab.clear()
            tab[key] = value
            return value
        self._hits[table] += 1
        return value

    def stats(self) -> dict[str, dict[str, int]]:
        """Hits and misses per table."""
        return {t: {"hits": self._hits[t], "misses": self._misses[t]} for t in TABLES}
