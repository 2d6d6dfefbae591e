"""One process-pool map shared by the corpus build and the evaluation engine.

>>> pool_map(abs, [-1, 2, -3], workers=1, quiet=True, desc="demo")
[1, 2, 3]
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def pool_map(fn: Callable[[T], R], args: Sequence[T], workers: int, quiet: bool, desc: str) -> list[R]:
    """``fn`` over ``args`` on a spawn process pool (in-process when ``workers`` ≤ 1), results in order.

    A tqdm bar (unit "file", on stderr) advances per finished item; ``fn`` must be picklable.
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

            with mp.get_context("spawn").Pool(workers) as pool:
                for r in pool.imap(fn, args, chunksize=1):
                    out.append(r)
                    bar.update(1)
    finally:
        bar.close()
    return out
