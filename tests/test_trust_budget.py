"""Reader budgets (issue 29): crafted bombs, special files and shape errors, generated here.

Every bomb is refused before its allocation (`data.budget`): each test runs under an address-space
limit well below what the bomb asks for, so a regression fails with MemoryError instead of swapping.
"""

from __future__ import annotations

import faulthandler
import functools
import json
import operator
import os
import pickle
import re
import resource
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from intentgate.data.budget import BudgetError, check_polyline, check_timeline, file_problem, scan_pickle
from intentgate.data.config import CorpusConfig
from intentgate.data.corpus import CorpusError, build_corpus, process_item
from intentgate.data.readers.scenarionet import admitted, safe_load
from intentgate.parallel import pool_map
from test_data_helpers import need_data

CFG = CorpusConfig()
AS_LIMIT = 3 * 2**30  # bytes of address space a test may use (every bomb asks for more)


@pytest.fixture()
def bounded_memory() -> Iterator[None]:
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    cur = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    lim = max(AS_LIMIT, 4 * cur) if hard == resource.RLIM_INFINITY else min(hard, max(AS_LIMIT, 4 * cur))
    try:
        resource.setrlimit(resource.RLIMIT_AS, (lim, hard))
    except (ValueError, OSError):  # pragma: no cover - a platform without RLIMIT_AS
        pass
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


class _Call:
    """Pickles as ``fn(*args)`` (a REDUCE of an admitted global)."""

    def __init__(self, fn: object, *args: object) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self) -> tuple:
        return (self.fn, self.args)


def _scenario(extra: object) -> dict:
    return {"tracks": {}, "metadata": {"dataset": "nuscenes", "ts": [0.0, 0.1], "sdc_id": "ego", "x": extra},
            "map_features": {}}


#: a dict whose key is a tuple nested 10⁶ deep (hashing it overflows the C stack)
NESTED = b"\x80\x04}" + b")" + b"\x85" * 10**6 + b"K\x01s."

BOMBS = {
    "list-range": (pickle.dumps(_scenario(_Call(list, _Call(range, 10**8)))), r"range of 100000000 elements"),
    "bytearray": (pickle.dumps(_scenario(_Call(bytearray, 3 * 10**9))), r"bytearray of 3000000000 bytes"),
    "bytes": (pickle.dumps(_scenario(_Call(bytes, 3 * 10**9))), r"bytes of 3000000000 bytes"),
    "ndarray": (pickle.dumps(_scenario(_Call(np.ndarray, (4 * 10**8,)))), r"ndarray of 400000000 elements"),
    "nested-tuple-key": (NESTED, r"nests containers more than 64 deep"),
    "dtype-item": (pickle.dumps(_scenario(_Call(np.dtype, "V600000000"))), r"dtype item of \d+ bytes"),
}


@pytest.mark.usefixtures("bounded_memory")
@pytest.mark.parametrize("name", sorted(BOMBS))
def test_pickle_bombs_are_refused_before_allocation(name: str) -> None:
    data, why = BOMBS[name]
    assert len(data) < 2_000_000
    with pytest.raises(BudgetError, match=why):
        safe_load(data, "bomb.pkl")


def test_real_pickles_pass_the_scan() -> None:
    for p in sorted(need_data("scenarionet").rglob("*.pkl"), key=lambda q: q.stat().st_size)[:3]:
        scan_pickle(p.read_bytes(), str(p), admitted)


def _write(root: Path, name: str, data: bytes) -> Path:
    p = root / "scenarionet" / "nuscenes-mini" / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(data)
    return p


def test_special_files_and_oversized_files_are_refused_by_stat(tmp_path: Path) -> None:
    root = tmp_path / "data"
    fifo = root / "kitti-tracking" / "label" / "0001.txt"
    fifo.parent.mkdir(parents=True)
    os.mkfifo(fifo)
    assert re.search(r"not a regular file \(named pipe\)", file_problem(fifo) or "")
    zero = root / "kitti-tracking" / "label" / "0002.txt"
    zero.symlink_to("/dev/zero")
    assert "symlink to /dev/zero, outside the data folder" in (file_problem(zero, within=root) or "")
    assert "not a regular file (device)" in (file_problem(zero) or "")
    big = _write(root, "big.pkl", b"")
    with open(big, "r+b") as fh:
        fh.truncate(65 * 2**20)  # sparse: nothing is written to disk
    assert re.search(r"68157440 bytes \(at most 67108864 per file\)", file_problem(big) or "")
    res = process_item("scenarionet", str(big), CFG)
    assert res.error is not None and res.error.startswith("over budget: ") and res.damaged


def test_timeline_and_map_budgets() -> None:
    with pytest.raises(BudgetError, match=r"scene lasts 1e\+06 s"):
        check_timeline("a", 1e6, 10)
    with pytest.raises(BudgetError, match=r"time step 100000 s outside"):
        check_timeline("a", 0.0, 0, 1e5)
    with pytest.raises(BudgetError, match=r"lane 7 is 3e\+08 m long"):
        check_polyline("a", "lane 7", np.array([[0.0, 0.0], [3e8, 0.0]]))
    assert check_polyline("a", "lane 7", np.array([[0.0, 0.0], [30.0, 40.0]])) == pytest.approx(50.0)
    # a real city-wide drivable-area outline (nuScenes-mini scene-0796 / scene-0916: 27 km zig-zag) is not a fault
    zigzag = np.array([[0.0, 0.0], [9000.0, 0.0], [0.0, 10.0], [9000.0, 20.0]])
    assert check_polyline("a", "boundary_0", zigzag) == pytest.approx(27000.0, rel=1e-3)


def _nusc(root: Path, name: str, edit) -> tuple[str, str]:  # noqa: ANN001 - a callable on the scenario dict
    with open(need_data("scenarionet", "nuscenes-mini", "scene-0757.pkl"), "rb") as fh:
        d = pickle.load(fh)  # the real file, trusted
    edit(d)
    return "scenarionet", str(_write(root, name, pickle.dumps(d, protocol=4)))


def _late_ts(d: dict) -> None:
    d["metadata"]["ts"] = d["metadata"]["ts"].copy()
    d["metadata"]["ts"][-1] += 1e6


def _heading_t2(d: dict) -> None:
    st = d["tracks"][d["metadata"]["sdc_id"]]["state"]
    st["heading"] = np.c_[st["heading"], st["heading"]]


def _long_lane(d: dict) -> None:
    fid = next(k for k, f in d["map_features"].items() if str(f.get("type", "")).startswith("LANE"))
    d["map_features"][fid]["polyline"] = np.array([[0.0, 0.0, 0.0], [3e8, 0.0, 0.0]])


@pytest.mark.parametrize(("edit", "why"), [
    (_late_ts, r"over budget: scene lasts 1\.00\d+e\+06 s"),
    (_heading_t2, r"track \S+: heading has shape \(\d+, 2\), expected \(T,\)"),
    (_long_lane, r"over budget: map feature .* is 3e\+08 m long"),
], ids=["late-timestamp", "ego-heading-T2", "lane-3e8-m"])
def test_scenarionet_extent_and_shape(tmp_path: Path, edit, why: str) -> None:  # noqa: ANN001
    reader, item = _nusc(tmp_path, "edited.pkl", edit)
    res = process_item(reader, item, CFG)
    assert res.error is not None and re.search(why, res.error), res.error


def _kitti(root: Path, seq: str = "0003") -> Path:
    base = need_data("kitti-tracking")
    for sub in ("label", "oxts", "calib"):
        (root / "kitti-tracking" / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(base / sub / f"{seq}.txt", root / "kitti-tracking" / sub / f"{seq}.txt")
    return root / "kitti-tracking" / "label" / f"{seq}.txt"


def test_kitti_duplicate_boxes_and_empty_label_file_are_issues(tmp_path: Path) -> None:
    lab = _kitti(tmp_path)
    rows = [ln.split(" ") for ln in lab.read_text().splitlines()]
    car = next(r for r in rows if r[2] == "Car")
    clash = list(car)
    clash[13] = str(float(car[13]) + 5.0)  # the same (frame, track) 5 m further along x
    lab.write_text("\n".join(" ".join(r) for r in [*rows, clash, list(car)]) + "\n")
    res = process_item("kitti", str(lab), CFG)
    issues = [i for sc in res.scenes for i in sc.issues]
    assert any(re.search(rf"track {car[1]}: 1 frame\(s\) with more than one box \(1 at contradicting", i)
               for i in issues), issues
    lab.write_text("")
    res = process_item("kitti", str(lab), CFG)
    assert res.error is None and any("label file is empty (0 bytes)" in i for sc in res.scenes for i in sc.issues)


def _bad_root(root: Path) -> None:
    _kitti(root)
    for name, (data, _) in BOMBS.items():
        _write(root, f"{name}.pkl", data)
    fifo = root / "kitti-tracking" / "label" / "0001.txt"
    os.mkfifo(fifo)
    (root / "kitti-tracking" / "label" / "0002.txt").symlink_to("/dev/zero")


@pytest.mark.usefixtures("bounded_memory")
def test_same_skip_list_in_process_and_on_the_pool(tmp_path: Path) -> None:
    """One worker (in-process) and the local pool skip the same files for the same reasons, counted in
    the manifest; --strict fails."""
    root = tmp_path / "data"
    _bad_root(root)
    one = build_corpus(root, tmp_path / "one", workers=1, quiet=True)
    pool = build_corpus(root, tmp_path / "pool", workers=2, quiet=True)
    assert one.skipped == pool.skipped
    assert len(one.skipped) == len(BOMBS) + 2 and all(r.startswith("over budget: ") for _, r in one.skipped)
    counts = json.loads((tmp_path / "one" / "manifest.json").read_text())["counts"]
    assert counts["skipped_files"] == counts["skipped_over_budget"] == len(BOMBS) + 2
    with pytest.raises(CorpusError, match="over budget: pickle nests containers"):
        build_corpus(root, tmp_path / "strict", workers=1, quiet=True, strict=True)


@pytest.mark.slow  # a Ray start takes half a minute here
def test_ray_skips_what_the_local_engine_skips(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    root = tmp_path / "data"
    _bad_root(root)
    one = build_corpus(root, tmp_path / "one", workers=1, quiet=True)
    ray = build_corpus(root, tmp_path / "ray", engine="ray", workers=1, quiet=True)
    assert ray.skipped == one.skipped


def test_a_worker_killed_by_a_signal_costs_only_its_item() -> None:
    """Item 3 segfaults its worker (as a C stack overflow would); the others are computed, in order.
    The items are stdlib callables, so a worker imports nothing of this test module."""
    items = [functools.partial(abs, -i) for i in range(5)]
    items[3] = faulthandler._sigsegv  # type: ignore[attr-defined]  # private: raises SIGSEGV
    out = pool_map(operator.call, items, 2, True, "t", on_crash=lambda a, why: why)
    assert out[:3] == [0, 1, 2] and out[4] == 4
    assert out[3] == "the worker reading it died (killed by SIGSEGV)"
