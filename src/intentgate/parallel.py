"""One process-pool map shared by the corpus build and the evaluation engine.

>>> pool_map(abs, [-1, 2, -3], workers=1, quiet=True, desc="demo")
[1, 2, 3]
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

#: s between a pool worker's checks that the process that started it is still alive
PARENT_POLL_S = 0.5


def die_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this worker when ``parent_pid`` dies (a killed run leaves no worker computing).

    On Linux the kernel sends SIGTERM at the parent's death (``PR_SET_PDEATHSIG``); everywhere a daemon
    thread also polls the parent pid, which covers a parent that died before the initializer ran.
    """
    import threading
    import time

    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):  # pragma: no cover - no libc prctl: the poll below still works
            pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(PARENT_POLL_S)

    threading.Thread(target=watch, name="intentgate-parent-watch", daemon=True).start()


def pool_map(fn: Callable[[T], R], args: Sequence[T], workers: int, quiet: bool, desc: str) -> list[R]:
    """``fn`` over ``args`` on a spawn process pool (in-process when ``workers`` ≤ 1), results in order.

    A tqdm bar (unit "file", on stderr) advances per finished item; ``fn`` must be picklable. Workers
    end with the calling process (`die_with_parent`): killing a run does not leave them computing.
    """
    from tqdm import tqdm

    bar: Any = tqdm(total=len(args), unit="file", desc=desc, disable=quiet, file=sys.stderr)
    out: list[R] = []
    try:
        if workers <= 1 or len(args) <= 1:
            for a in args:
                out.append(fn(a))
                bar.update(1)
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(workers, initializer=die_with_parent,
                                              initargs=(os.getpid(),)) as pool:
                for r in pool.imap(fn, args, chunksize=1):
                    out.append(r)
                    bar.update(1)
    finally:
        bar.close()
    return out
