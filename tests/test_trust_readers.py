"""Bad-input suite of the corpus readers (issue 9, items 1–3): crafted or damaged copies of real files.

Each case names its expected outcome: ``skipped`` (the item is skipped with the file and a reason, a
damaged input under ``--strict``) or ``issue`` (accepted; the problem is recorded as a scene issue, so
``--strict`` fails). No case may raise, and a malicious pickle never runs anything.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from intentgate.cli import main
from intentgate.data.config import CorpusConfig
from intentgate.data.corpus import CorpusError, build_corpus, process_item
from test_data_helpers import need_data

CFG = CorpusConfig()
NUSC = ("scenarionet", "nuscenes-mini", "scene-0757.pkl")
TARGET = "pwned.txt"  # what the malicious pickles try to write (next to the data root)


class _Exec:
    """Unpickling calls builtins.exec on code that writes a file."""

    def __init__(self, target: Path) -> None:
        self.target = str(target)

    def __reduce__(self) -> tuple:
        return (exec, (f"open({self.target!r}, 'w').write('ran')",))


class _System:
    """Unpickling calls os.system (posix.system)."""

    def __init__(self, target: Path) -> None:
        self.target = str(target)

    def __reduce__(self) -> tuple:
        return (os.system, (f"touch {self.target}",))


def _scenario(payload: object) -> dict:
    """A minimal ScenarioNet-shaped dict with ``payload`` inside its metadata."""
    return {"tracks": {}, "metadata": {"dataset": "nuscenes", "ts": np.arange(0.0, 2.0, 0.1), "sdc_id": "ego",
                                       "extra": payload}, "map_features": {}}


def _write_pickle(root: Path, name: str, obj: object, protocol: int = 4) -> tuple[str, str]:
    p = root / "scenarionet" / "nuscenes-mini" / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(pickle.dumps(obj, protocol=protocol))
    return "scenarionet", str(p)


def _nusc(root: Path, name: str, edit: Callable[[dict], None]) -> tuple[str, str]:
    with open(need_data(*NUSC), "rb") as fh:
        d = pickle.load(fh)  # the real file, trusted
    edit(d)
    return _write_pickle(root, name, d)


def _ego_1e308(d: dict) -> None:
    d["tracks"][d["metadata"]["sdc_id"]]["state"]["position"][:, :2] = 1e308


def _kitti(root: Path, edit: Callable[[list[list[str]]], None] | None = None) -> tuple[str, str]:
    base = need_data("kitti-tracking")
    dst = root / "kitti-tracking"
    for sub in ("label", "oxts", "calib"):
        (dst / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(base / sub / "0003.txt", dst / sub / "0003.txt")
    lab = dst / "label" / "0003.txt"
    if edit is not None:
        rows = [ln.split(" ") for ln in lab.read_text().splitlines()]
        edit(rows)
        lab.write_text("\n".join(" ".join(r) for r in rows) + "\n")
    return "kitti", str(lab)


def _kitti_text_id(rows: list[list[str]]) -> None:
    rows[5][1] = "car_seven"


def _kitti_far_agent(rows: list[list[str]]) -> None:
    tid = next(r[1] for r in rows if r[2] == "Car")
    for r in rows:
        if r[1] == tid:
            r[13] = "1e308"  # camera x of every box of one car


def _commonroad_ego_1e308(root: Path) -> tuple[str, str]:
    src = next(need_data("commonroad").rglob("USA_Peach-1_1_T-1.xml"), None)
    if src is None:
        pytest.skip("USA_Peach-1_1_T-1.xml not in the data")
    tree = ET.parse(src)
    ego = tree.getroot().find(".//dynamicObstacle[@id='982']")  # the pseudo-ego (observed longest)
    assert ego is not None
    for x in ego.iter("x"):
        x.text = "1e308"
    p = root / "commonroad" / "ego_1e308.xml"
    p.parent.mkdir(parents=True, exist_ok=True)
    tree.write(p)
    return "commonroad", str(p)


def _av2_sensor_drop(root: Path, column: str) -> tuple[str, str]:
    import pyarrow.feather as feather

    src = next(p for p in need_data("av2", "sensor").iterdir() if p.is_dir())
    dst = root / "av2" / "sensor" / src.name
    shutil.copytree(src / "map", dst / "map")
    shutil.copy(src / "city_SE3_egovehicle.feather", dst / "city_SE3_egovehicle.feather")
    t = feather.read_table(src / "annotations.feather")
    feather.write_feather(t.drop_columns([column]), dst / "annotations.feather")
    return "av2", str(dst)


def _av2_map_segment(root: Path) -> tuple[str, str]:
    src = next(p for p in need_data("av2", "forecasting").iterdir() if p.is_dir())
    dst = root / "av2" / "forecasting" / src.name
    shutil.copytree(src, dst)
    mp = next(dst.glob("log_map_archive_*.json"))
    m = json.loads(mp.read_text())
    sid = sorted(k for k, v in m["lane_segments"].items() if v.get("lane_type") != "BIKE")[0]
    del m["lane_segments"][sid]["left_lane_boundary"]
    mp.write_text(json.dumps(m))
    return "av2", str(next(dst.glob("scenario_*.parquet")))


@dataclass(frozen=True)
class Case:
    id: str
    make: Callable[[Path], tuple[str, str]]
    outcome: str  # "skipped" (with reason) or "issue" (accepted, problem recorded)
    reason: str  # regex the reason / issue must match


CASES = [
    Case("pickle-exec", lambda r: _write_pickle(r, "exec.pkl", _scenario(_Exec(r.parent / TARGET))),
         "skipped", r"damaged file: refused global builtins\.exec.*nothing was run"),
    Case("pickle-system", lambda r: _write_pickle(r, "system.pkl", _scenario(_System(r.parent / TARGET))),
         "skipped", r"refused global (posix|os|nt)\.system"),
    Case("pickle-protocol0", lambda r: _write_pickle(r, "p0.pkl", _scenario(_Exec(r.parent / TARGET)), 0),
         "skipped", r"refused global builtins\.exec"),
    Case("pickle-not-a-dict", lambda r: _write_pickle(r, "list.pkl", [1, 2, 3]), "skipped",
         r"not a ScenarioNet scenario dict"),
    Case("scenarionet-ego-1e308", lambda r: _nusc(r, "ego1e308.pkl", _ego_1e308), "skipped",
         r"no ego track \(\d+ implausible position\(s\) \(\|x\| or \|y\| > 1e\+07 m\) marked invalid; "
         r"0 valid step\(s\) left"),
    Case("scenarionet-metadata-junk", lambda r: _nusc(r, "md.pkl", lambda d: d.__setitem__("metadata", 5)),
         "skipped", r"unreadable \(AttributeError"),
    Case("commonroad-ego-1e308", _commonroad_ego_1e308, "skipped", r"no ego track \(\d+ implausible position"),
    Case("kitti-text-track-id", lambda r: _kitti(r, _kitti_text_id), "skipped",
         r"line 6: track id 'car_seven' is not an integer"),
    Case("kitti-agent-1e308", lambda r: _kitti(r, _kitti_far_agent), "issue",
         r"track \d+: \d+ (implausible position|non-finite sample)"),
    Case("av2-no-category", lambda r: _av2_sensor_drop(r, "category"), "skipped",
         r"annotations\.feather: missing columns \['category'\]"),
    Case("av2-map-no-left-boundary", _av2_map_segment, "skipped",
         r"log_map_archive_.*\.json: lane segment \d+: malformed \(KeyError: 'left_lane_boundary'\)"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_reader_bad_input(case: Case, tmp_path: Path) -> None:
    root = tmp_path / "data"
    reader, item = case.make(root)
    res = process_item(reader, item, CFG)  # never raises
    if case.outcome == "skipped":
        assert res.error is not None and res.damaged, res
        assert re.search(case.reason, res.error), res.error
        assert "\n" not in res.error and "\x1b" not in res.error
    else:
        assert res.error is None, res.error
        issues = [i for sc in res.scenes for i in sc.issues]
        assert any(re.search(case.reason, i) for i in issues), issues
    assert not (tmp_path / TARGET).exists(), "the pickle payload ran"


def test_malicious_pickle_runs_nothing_with_or_without_strict(tmp_path: Path) -> None:
    root = tmp_path / "data"
    target = tmp_path / TARGET
    _write_pickle(root, "exec.pkl", _scenario(_Exec(target)))
    _write_pickle(root, "system.pkl", _scenario(_System(target)))
    _kitti(root)  # one good file, so the non-strict build succeeds
    out = tmp_path / "corpus"
    rep = build_corpus(root, out, workers=1, quiet=True)
    skipped = dict(rep.skipped)
    assert "refused global builtins.exec" in skipped["scenarionet/nuscenes-mini/exec.pkl"]
    assert rep.windows > 0 and not target.exists()
    assert main(["corpus", "build", str(root), "--out", str(tmp_path / "strict"), "--strict", "--quiet"]) == 1
    assert not target.exists() and not (tmp_path / "strict").exists()


def test_issues_fail_strict_and_lost_windows_are_explained(tmp_path: Path) -> None:
    """An agent at 1e308 is an issue (strict fails); a build where every file fails lists every reason."""
    root = tmp_path / "data"
    _kitti(root, _kitti_far_agent)
    with pytest.raises(CorpusError, match=r"implausible position|non-finite"):
        build_corpus(root, tmp_path / "s", workers=1, quiet=True, strict=True)
    bad = tmp_path / "bad"
    _kitti(bad, _kitti_text_id)
    _write_pickle(bad, "exec.pkl", _scenario(_Exec(tmp_path / TARGET)))
    with pytest.raises(CorpusError) as exc:
        build_corpus(bad, tmp_path / "n", workers=1, quiet=True)
    msg = str(exc.value)
    assert "no windows could be extracted" in msg
    assert "kitti-tracking/label/0003.txt: line 6: track id 'car_seven'" in msg
    assert "scenarionet/nuscenes-mini/exec.pkl: damaged file: refused global builtins.exec" in msg


def test_ray_engine_reports_reader_failures_like_local(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    root = tmp_path / "data"
    _kitti(root)
    _write_pickle(root, "exec.pkl", _scenario(_Exec(tmp_path / TARGET)))
    _write_pickle(root, "junk.pkl", {"tracks": 5, "metadata": {"dataset": "nuscenes", "ts": [0.0, 1.0]}})
    local = build_corpus(root, tmp_path / "l", workers=1, quiet=True)
    ray = build_corpus(root, tmp_path / "r", engine="ray", workers=1, quiet=True)
    assert ray.skipped == local.skipped and len(local.skipped) == 2
    assert all("\x1b" not in r and "\n" not in r and "Traceback" not in r for _, r in ray.skipped)
    assert (tmp_path / "l" / "windows.parquet").read_bytes() == (tmp_path / "r" / "windows.parquet").read_bytes()


def test_discovery_follows_linked_folders_once_and_lists_only_regular_files(tmp_path):
    """A data root made of symlinked folders is read (it was silently empty under `Path.rglob`); a link loop
    ends; a named pipe or a link to a device is not a scene file."""
    import os

    from intentgate.data.readers import commonroad, scenarionet

    real = tmp_path / "real" / "womd"
    real.mkdir(parents=True)
    (real / "a.pkl").write_bytes(b"x")
    (real / "sub").mkdir()
    (real / "sub" / "b.pkl").write_bytes(b"x")
    os.mkfifo(real / "pipe.pkl")
    os.symlink("/dev/zero", real / "zero.pkl")
    root = tmp_path / "root"
    (root / "scenarionet").mkdir(parents=True)
    os.symlink(real, root / "scenarionet" / "womd")
    os.symlink(root / "scenarionet", real / "sub" / "loop")  # a cycle through the links
    found = scenarionet.discover(root)
    assert sorted(os.path.basename(f) for f in found) == ["a.pkl", "b.pkl"]
    # found, then refused with its reason: the linked folder's target lies outside the data root
    from intentgate.data.budget import item_problem

    assert all("outside the data folder" in (item_problem(f, root) or "") for f in found)
    inside = root / "scenarionet" / "here"
    inside.mkdir()
    (inside / "c.pkl").write_bytes(b"x")
    os.symlink(inside, root / "scenarionet" / "alias")  # a link that stays inside the root is read
    assert item_problem(str(root / "scenarionet" / "alias" / "c.pkl"), root) is None
    (root / "commonroad").mkdir()
    (root / "commonroad" / "dir.xml").mkdir()  # a folder named like a scene file
    assert commonroad.discover(root) == []


def test_a_file_in_a_linked_folder_keeps_its_place_under_the_data_root(tmp_path):
    """The manifest lists data files relative to the root; one reached through a folder linked into the root is
    listed under the root (not by the link's target), so `report` finds it again."""
    import os

    from intentgate.data.corpus import relative_to_root

    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "s.pkl").write_bytes(b"x")
    root = tmp_path / "root" / "scenarionet"
    root.mkdir(parents=True)
    os.symlink(tmp_path / "elsewhere", root / "linked")
    assert relative_to_root(str(root / "linked" / "s.pkl"), tmp_path / "root") == "scenarionet/linked/s.pkl"
    assert relative_to_root(str(tmp_path / "elsewhere" / "s.pkl"), tmp_path / "root").endswith("s.pkl")
