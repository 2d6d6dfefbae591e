"""One process-pool map shared by the corpus build and the evaluation engine.

Each worker is a spawn process that takes one item at a time over its own pipe, so a worker that dies
(a signal: a crash in native code, the OOM killer) costs the item it was on, never the map: the item's
result is ``on_crash(item, reason)`` (or the map raises `WorkerDied` naming it), and a fresh worker takes
the next item.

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


class WorkerDied(RuntimeError):
    """A pool worker died while on an item and the map was given no ``on_crash``."""


def exit_reason(code: int | None) -> str:
    """A dead worker's exit code in words: ``killed by SIGSEGV`` / ``exited with status 3``.

    >>> exit_reason(-11), exit_reason(3)
    ('killed by SIGSEGV', 'exited with status 3')
    """
    import signal

    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with status {code}"


def _worker(conn: Any, fn: Callable[[Any], Any], parent_pid: int) -> None:
    """Pool worker: items from ``conn`` one at a time, ``(ok, result or exception)`` back; None ends it."""
    die_with_parent(parent_pid)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        try:
            out: tuple[bool, Any] = (True, fn(msg))
        except Exception as exc:  # noqa: BLE001 - re-raised in the calling process
            out = (False, exc)
        try:
            conn.send(out)
        except Exception as exc:  # noqa: BLE001 - an unpicklable result or exception
            conn.send((False, RuntimeError(f"{type(exc).__name__}: {exc}")))


def _pool(fn: Callable[[T], R], args: Sequence[T], workers: int, bar: Any,
          on_crash: Callable[[T, str], R] | None) -> list[R]:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    out: dict[int, R] = {}
    todo = list(range(len(args)))[::-1]
    live: dict[Any, tuple[Any, Any, int | None]] = {}  # sentinel → (process, conn, item index or None)

    def start() -> None:
        mine, theirs = ctx.Pipe()
        p = ctx.Process(target=_worker, args=(theirs, fn, os.getpid()), daemon=True)
        p.start()
        theirs.close()
        live[p.sentinel] = (p, mine, None)

    def feed(key: Any) -> None:
        p, conn, _ = live[key]
        if todo:
            i = todo.pop()
            conn.send(args[i])
            live[key] = (p, conn, i)
        else:
            conn.send(None)
            live[key] = (p, conn, None)

    try:
        for _ in range(min(workers, len(args))):
            start()
        for key in list(live):
            feed(key)
        while len(out) < len(args):
            conns = {live[k][1]: k for k in live if live[k][2] is not None}
            ready = wait(list(conns) + [k for k in live if live[k][2] is not None])
            for obj in ready:
                key = conns.get(obj, obj)
                if key not in live or live[key][2] is None:
                    continue
                p, conn, i = live[key]
                assert i is not None
                msg: tuple[bool | None, Any] = (None, None)
                try:
                    if conn.poll():
                        msg = conn.recv()
                except Exception:  # noqa: BLE001 - a pipe cut mid-message: the worker died
                    msg = (None, None)
                ok, val = msg
                if ok is None:  # the worker died on item i
                    p.join()
                    conn.close()
                    del live[key]
                    why = f"the worker reading it died ({exit_reason(p.exitcode)})"
                    if on_crash is None:
                        raise WorkerDied(f"{args[i]!r}: {why}")
                    out[i] = on_crash(args[i], why)
                    bar.update(1)
                    if todo:
                        start()
                        feed(next(reversed(live)))
                    continue
                if not ok:
                    raise val
                out[i] = val
                bar.update(1)
                feed(key)
    finally:
        for p, conn, _ in live.values():
            with _quiet():
                conn.send(None)
            p.join(timeout=1.0)
            if p.is_alive():
                p.terminate()
                p.join()
            conn.close()
    return [out[i] for i in range(len(args))]


def _quiet() -> Any:
    import contextlib

    return contextlib.suppress(OSError, ValueError, BrokenPipeError)


def pool_map(fn: Callable[[T], R], args: Sequence[T], workers: int, quiet: bool, desc: str,
             on_crash: Callable[[T, str], R] | None = None) -> list[R]:
    """``fn`` over ``args`` on spawn worker processes (in-process when ``workers`` ≤ 1), results in order.

    A tqdm bar (unit "file", on stderr) advances per finished item; ``fn`` must be picklable. An exception
    of ``fn`` is raised here. A worker that dies on an item gives ``on_crash(item, reason)`` for it (the
    others go on) or, without ``on_crash``, raises `WorkerDied`. Workers end with the calling process
    (`die_with_parent`): killing a run does not leave them computing.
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
            out = _pool(fn, args, workers, bar, on_crash)
    finally:
        bar.close()
    return out
