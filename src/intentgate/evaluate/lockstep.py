"""Lockstep evaluation: many work items stepped together, their intent records scored in one batch per lockstep.

Each work item (one data file: its fault-injection cases and its open-loop scoring, `engine.evaluate_item`)
runs in a *lane*, a thread of this process, exactly as it runs alone. A lane's intent call does not go to the
model: it waits until every live lane is waiting too (or has finished), and then all the pending calls are
sent to the model as **one** call, the union of their records less those the memo (`replay.MemoIntent`)
already holds. Each lane gets back the rows of its own records and steps on. So one lockstep advances every
lane by one model call; the cycle step, the memo and the per-case decisions are the per-case path's own.

Decisions equal the per-case path's because an intent model's logits of a record do not depend on the other
records of its call: the LM's per-token int8 graph gives bit-identical logits alone, beside the other agents
of its cycle or in a mixed batch (tested), and the cheap models score each row on its own. Where a batch
fails, each of its calls is retried alone, so a model error falls back exactly where the per-case path's
would. Lanes that only need memoised records never wait.

Threads suit this because a lane holds the GIL only for its cycle logic: while the model scores a lockstep
every lane is waiting, so one process keeps one model busy; `engine.run_local` / `engine.run_ray` run one
lockstep per process over a shard of the items, which spreads the work over the cores.

>>> hub = Lockstep()
>>> hub.run([lambda: 1, lambda: 2], width=2)
[1, 2]
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")


@dataclass(slots=True)
class _Request:
    model: Any  # the shared (memoising) model the lane asked
    records: list[str]
    lane: int
    result: np.ndarray | None = None
    error: BaseException | None = None
    done: bool = False


@dataclass(slots=True)
class LockstepStats:
    """What one `Lockstep` did (informative; never part of a result)."""

    locksteps: int = 0  # model calls made for a lockstep (one per distinct model per lockstep)
    requests: int = 0  # lane calls that waited for a lockstep
    immediate: int = 0  # lane calls answered from the memo without waiting
    records: int = 0  # records sent to the model (after the memo)
    retried: int = 0  # lockstep batches that failed and were scored call by call
    model_s: float = 0.0  # s inside the model
    batch_sizes: list[int] = field(default_factory=list)  # records per lockstep model call

    def to_json(self) -> dict[str, Any]:
        b = self.batch_sizes
        return {"locksteps": self.locksteps, "requests": self.requests, "immediate": self.immediate,
                "records": self.records, "retried": self.retried, "model_s": round(self.model_s, 3),
                "median_batch": float(np.median(b)) if b else 0.0, "max_batch": max(b, default=0)}


class LaneModel:
    """The `IntentModel` a lane's cycle loop sees: ``logits`` goes through the lockstep; ``model``, ``model_id``,
    ``tau`` and ``seconds`` read like the `replay.MemoIntent` it stands for (``seconds``: this lane's share of
    the model time of the locksteps it took part in, by records)."""

    def __init__(self, hub: Lockstep, shared: Any, lane: int) -> None:
        self.hub, self.shared, self.lane = hub, shared, lane
        self.model = shared.model
        self.model_id = shared.model_id
        self.tau = shared.tau
        self.seconds = 0.0
        for name in ("record_layout", "record_column"):  # read by `layer.model_serializer`
            if hasattr(shared, name):
                setattr(self, name, getattr(shared, name))

    def logits(self, records: Sequence[str]) -> np.ndarray:
        return self.hub.request(self, list(records))


class Lockstep:
    """Run callables in lanes that share lockstepped intent calls (see the module docstring)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._pending: list[_Request] = []
        self._live = 0
        self._lanes: dict[tuple[int, int], LaneModel] = {}
        self.stats = LockstepStats()

    def lane_model(self, shared: Any) -> LaneModel:
        """This thread's view of ``shared`` (a `replay.MemoIntent`), created once per lane and model."""
        lane = threading.get_ident()
        key = (lane, id(shared))
        with self._cv:
            m = self._lanes.get(key)
            if m is None:
                m = self._lanes[key] = LaneModel(self, shared, lane)
        return m

    def request(self, lane: LaneModel, records: list[str]) -> np.ndarray:
        """The logits of ``records``: at once when the memo holds them all, else at the next lockstep."""
        shared = lane.shared
        with self._cv:
            if not records or shared.holds(records):  # memoised: no model call, no wait
                self.stats.immediate += 1
                return np.asarray(shared.logits(records))
            req = _Request(shared, records, lane.lane)
            self.stats.requests += 1
            self._pending.append(req)
            if len(self._pending) >= self._live:
                self._flush()
            while not req.done:
                self._cv.wait()
        if req.error is not None:
            raise req.error
        assert req.result is not None
        return req.result

    def _flush(self) -> None:
        """Score every pending call (the caller holds the lock; every other live lane is waiting)."""
        reqs, self._pending = self._pending, []
        by_model: dict[int, list[_Request]] = {}
        for q in reqs:
            by_model.setdefault(id(q.model), []).append(q)
        for group in by_model.values():
            shared = group[0].model
            union = list(dict.fromkeys(r for q in group for r in q.records))
            fresh = [r for r in union if not shared.holds([r])]
            t = time.perf_counter()
            try:
                shared.logits(fresh)  # one call: the memo keeps every row
                for q in group:
                    q.result = np.asarray(shared.logits(q.records))
            except Exception:  # noqa: BLE001 - confine a failure to the calls that would have failed alone
                self.stats.retried += 1
                for q in group:
                    try:
                        q.result = np.asarray(shared.logits(q.records))
                    except Exception as exc:  # noqa: BLE001 - the lane's own DeadlineIntent handles it
                        q.error = exc
            dt = time.perf_counter() - t
            self.stats.locksteps += 1
            self.stats.records += len(fresh)
            self.stats.model_s += dt
            self.stats.batch_sizes.append(len(fresh))
            n = sum(len(q.records) for q in group) or 1
            for q in group:
                lane = self._lanes.get((q.lane, id(shared)))
                if lane is not None:
                    lane.seconds += dt * len(q.records) / n
        for q in reqs:
            q.done = True
        self._cv.notify_all()

    def _lane_exit(self) -> None:
        with self._cv:
            self._live -= 1
            if self._pending and len(self._pending) >= self._live:
                self._flush()

    def run(self, tasks: Sequence[Callable[[], T]], width: int,
            on_done: Callable[[int], None] | None = None) -> list[T]:
        """Run ``tasks`` on ``width`` lanes (each lane takes the next task when its last one ends); results in
        task order. A task that raises is re-raised here after every lane has finished (the first in task
        order). ``on_done(i)`` is called as task ``i`` finishes (a progress bar)."""
        if width < 1:
            raise ValueError(f"width must be >= 1, got {width}")
        n = len(tasks)
        results: list[Any] = [None] * n
        errors: dict[int, BaseException] = {}
        nxt = iter(range(n))
        take = threading.Lock()
        lanes = min(width, n)
        with self._cv:
            self._live = lanes

        def lane() -> None:
            try:
                while True:
                    with take:
                        i = next(nxt, None)
                    if i is None:
                        return
                    try:
                        results[i] = tasks[i]()
                    except BaseException as exc:  # noqa: BLE001 - re-raised by run() in task order
                        errors[i] = exc
                    if on_done is not None:
                        on_done(i)
            finally:
                self._lane_exit()

        threads = [threading.Thread(target=lane, name=f"intentgate-lane-{k}", daemon=True) for k in range(lanes)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        if errors:
            raise errors[min(errors)]
        return results
