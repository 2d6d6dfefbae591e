"""The shared process pool: results in order, and workers that end with a killed parent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from intentgate.parallel import pool_map


def _negate(x: int) -> int:
    return -x


def test_pool_map_keeps_the_order_on_two_workers() -> None:
    assert pool_map(_negate, list(range(7)), workers=2, quiet=True, desc="t") == [-x for x in range(7)]
    assert pool_map(_negate, [3], workers=2, quiet=True, desc="t") == [-3]  # one item: in-process


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/status").read_text().split("State:")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has stopped computing


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to see the workers")
def test_workers_end_when_the_parent_is_killed(tmp_path) -> None:
    (tmp_path / "slowwork.py").write_text(textwrap.dedent("""
        import os, time
        def work(d):
            open(os.path.join(d, f"pid-{os.getpid()}"), "w").close()
            time.sleep(120)
            return 0
    """))
    (tmp_path / "run.py").write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(tmp_path)!r})
        import slowwork
        from intentgate.parallel import pool_map
        if __name__ == "__main__":
            pool_map(slowwork.work, [{str(tmp_path)!r}] * 2, workers=2, quiet=True, desc="t")
    """))
    parent = subprocess.Popen([sys.executable, str(tmp_path / "run.py")])
    try:
        deadline = time.monotonic() + 90
        while len(list(tmp_path.glob("pid-*"))) < 2:
            assert parent.poll() is None, "the parent ended before both workers started"
            assert time.monotonic() < deadline, "workers did not start"
            time.sleep(0.2)
        pids = [int(p.name.split("-")[1]) for p in tmp_path.glob("pid-*")]
        assert all(_alive(p) for p in pids)
        os.kill(parent.pid, signal.SIGKILL)  # no cleanup runs in the parent
        parent.wait()
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(p) for p in pids), "pool workers kept running after their parent was killed"
    finally:
        if parent.poll() is None:
            parent.kill()
        for p in tmp_path.glob("pid-*"):
            try:
                os.kill(int(p.name.split("-")[1]), signal.SIGKILL)
            except ProcessLookupError:
                pass
