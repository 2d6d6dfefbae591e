"""Bad-input suite of the corpus files (issue 9, item 4): a corpus commits as one unit, and every reader
refuses a folder whose files do not match its manifest. Each case names its expected outcome (here
always a clear one-line error, or a clean recovery); kills are real (``os._exit`` in a child process).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest

from intentgate.cli import main
from intentgate.data import corpus as corpus_mod
from intentgate.data.config import CorpusConfig
from intentgate.data.corpus import build_corpus, corpus_stats
from intentgate.data.store import CorpusIntegrityError, OutDirError, check_out, verify_corpus
from intentgate.intent.splits import corpus_hash, load_split
from test_data_helpers import need_data

OTHER = dataclasses.replace(CorpusConfig(), label=dataclasses.replace(CorpusConfig().label, window_step_s=0.3))


def _kitti_root(root: Path) -> Path:
    base = need_data("kitti-tracking")
    for sub in ("label", "oxts", "calib"):
        (root / "kitti-tracking" / sub).mkdir(parents=True, exist_ok=True)
        shutil.copy(base / sub / "0003.txt", root / "kitti-tracking" / sub / "0003.txt")
    return root


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(data root, corpus, a second corpus of the same data under another config)."""
    base = tmp_path_factory.mktemp("trust_corpus")
    root = _kitti_root(base / "data")
    build_corpus(root, base / "a", workers=1, quiet=True)
    build_corpus(root, base / "b", cfg=OTHER, workers=1, quiet=True)
    return root, base / "a", base / "b"


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _set_manifest(c: Path, edit: Callable[[dict], None]) -> None:
    m = json.loads((c / "manifest.json").read_text())
    edit(m)
    (c / "manifest.json").write_text(json.dumps(m))


DAMAGE: dict[str, tuple[Callable[[Path, Path], None], str]] = {
    "no-manifest": (lambda c, o: (c / "manifest.json").unlink(), r"no manifest\.json, so not a committed corpus"),
    "manifest-not-json": (lambda c, o: (c / "manifest.json").write_text("{trunc"), r"unreadable manifest\.json"),
    "manifest-without-hashes": (lambda c, o: _set_manifest(c, lambda m: m.pop("content_sha256")),
                                r"has no content_sha256 file hashes"),
    "windows-from-another-build": (lambda c, o: shutil.copy(o / "windows.parquet", c / "windows.parquet"),
                                   r"windows\.parquet does not match its manifest hash"),
    "windows-one-byte-changed": (lambda c, o: (c / "windows.parquet").write_bytes(
        (c / "windows.parquet").read_bytes()[:-1] + b"\0"), r"windows\.parquet does not match"),
    "interactions-missing": (lambda c, o: (c / "interactions.parquet").unlink(),
                             r"interactions\.parquet is missing"),
    "nominal-edited": (lambda c, o: (c / "nominal_scenes.json").write_text("[\"kitti/9999\"]\n"),
                       r"nominal_scenes\.json does not match"),
    "file-not-listed": (lambda c, o: _set_manifest(c, lambda m: m["content_sha256"].pop("interactions.parquet")),
                        r"interactions\.parquet not listed in its manifest\.json"),
    "manifest-lists-a-path": (lambda c, o: _set_manifest(c, lambda m: m["content_sha256"].__setitem__(
        "../../etc/passwd", "0")), r"lists an unknown file '\.\./\.\./etc/passwd'"),
}
READERS: dict[str, Callable[[Path], object]] = {
    "corpus_stats": corpus_stats,
    "load_split": lambda c: load_split(c, "val"),
    "corpus_hash": corpus_hash,
    "load_split(windows.parquet path)": lambda c: load_split(c / "windows.parquet", "train"),
}


@pytest.mark.parametrize("reader", list(READERS))
@pytest.mark.parametrize("damage", list(DAMAGE))
def test_readers_refuse_a_corpus_that_does_not_match_its_manifest(damage: str, reader: str, built, tmp_path):
    _, good, other = built
    c = tmp_path / "c"
    shutil.copytree(good, c)
    READERS[reader](c)  # the intact copy reads
    make, msg = DAMAGE[damage]
    make(c, other)
    with pytest.raises(CorpusIntegrityError, match=msg):
        READERS[reader](c)


@pytest.mark.parametrize("cmd", [["corpus", "stats", "{c}"], ["intent", "eval", "--model", "heuristic", "--corpus",
                                                             "{c}"]])
def test_cli_readers_give_one_line_errors(cmd: list[str], built, tmp_path, capsys):
    _, good, other = built
    c = tmp_path / "c"
    shutil.copytree(good, c)
    shutil.copy(other / "windows.parquet", c / "windows.parquet")  # the mix a killed old-style commit left
    assert main([a.format(c=c) for a in cmd]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "windows.parquet does not match its manifest hash" in err


def _no_read(*a, **k):
    raise AssertionError("data was read before --out was checked")


def _with(folder: str, name: str | None) -> Callable[[Path], Path]:
    """A maker of ``tmp/folder`` (a file when ``name`` is None, else a folder holding ``name``)."""

    def make(t: Path) -> Path:
        p = t / folder
        if name is None:
            p.write_text("x")
        else:
            p.mkdir()
            (p / name).write_text("x")
        return p

    return make


OUT_CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    "out-is-a-file": (_with("f.txt", None), r"is a file, not a corpus folder"),
    "out-parent-is-a-file": (lambda t: _with("f.txt", None)(t) / "corpus", r"f\.txt is a file"),
    "out-unrelated-folder": (_with("home", "thesis.tex"),
                             r"non-empty folder with files that are not part of a corpus \(thesis\.tex\)"),
    "out-folder-without-manifest": (_with("w", "windows.parquet"), r"non-empty folder with no manifest\.json"),
}


@pytest.mark.parametrize("case", list(OUT_CASES))
def test_out_is_checked_before_any_data_is_read(case: str, built, tmp_path, monkeypatch, capsys):
    root = built[0]
    make, msg = OUT_CASES[case]
    out = make(tmp_path)
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    monkeypatch.setitem(corpus_mod.RUNNERS, "local", _no_read)
    with pytest.raises(OutDirError, match=msg):
        build_corpus(root, out, workers=1, quiet=True)
    assert main(["corpus", "build", str(root), "--out", str(out), "--quiet"]) == 2
    assert "intentgate: error: --out" in capsys.readouterr().err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing touched


@pytest.mark.parametrize("umask", [0o022, 0o002])
def test_files_get_the_users_umask(umask: int, built, tmp_path):
    old = os.umask(umask)
    try:
        build_corpus(built[0], tmp_path / "c", workers=1, quiet=True)
    finally:
        os.umask(old)
    assert (tmp_path / "c").stat().st_mode & 0o777 == 0o777 & ~umask
    for p in (tmp_path / "c").iterdir():
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, p.name


def test_rebuild_cleans_stale_tmp_files_and_dead_staging_folders(built, tmp_path):
    c = tmp_path / "c"
    shutil.copytree(built[1], c)
    (c / ".windows.parquet.abc123.tmp").write_bytes(b"half")  # left by a kill of the old per-file commit
    (tmp_path / ".c.new-999999999-deadbeef").mkdir()  # a staging folder of a dead build
    build_corpus(built[0], c, workers=1, quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
    assert _files(c) == _files(built[1])  # same data, same config: the same bytes
    verify_corpus(c)


_KILL = textwrap.dedent("""
    import os, sys, dataclasses
    from intentgate.data import store
    from intentgate.data.config import CorpusConfig
    from intentgate.data.corpus import build_corpus
    point, exchange, root, out = sys.argv[1], sys.argv[2] == "1", sys.argv[3], sys.argv[4]
    if not exchange:
        store._exchange = lambda a, b: False
    store._fault = lambda p: os._exit(137) if p == point else None
    cfg = dataclasses.replace(CorpusConfig(), label=dataclasses.replace(CorpusConfig().label, window_step_s=0.3))
    build_corpus(root, out, cfg=cfg, workers=1, quiet=True)
    os._exit(0)
""")


def _killed_build(point: str, exchange: bool, root: Path, out: Path) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    rc = subprocess.run([sys.executable, "-c", _KILL, point, "1" if exchange else "0", str(root), str(out)],
                        env=env, timeout=300, capture_output=True, text=True)
    assert rc.returncode == 137, rc.stderr[-2000:]


@pytest.mark.parametrize("point,exchange,survivor", [
    ("between_renames", False, "old"),  # two-rename swap killed between its renames
    ("staged", True, "old"),  # killed after writing the new folder, before the swap
    ("swapped", True, "new"),  # killed after the atomic exchange, before the old folder was removed
    ("swapped", False, "new"),
])
def test_kill_during_commit_leaves_one_whole_corpus(point: str, exchange: bool, survivor: str, built, tmp_path):
    root, good, other = built
    c = tmp_path / "c"
    shutil.copytree(good, c)
    old = _files(c)
    _killed_build(point, exchange, root, c)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert len(left) == 2, left  # the corpus (or nothing) plus the interrupted commit's folder
    if point == "between_renames":
        assert not c.exists()
        backup = next(p for p in tmp_path.iterdir() if p.name.startswith(".c.old-"))
        assert _files(backup) == old  # the old corpus survives whole
    stats = corpus_stats(c)  # a reader finishes or undoes the interrupted commit
    want = old if survivor == "old" else _files(other)
    assert _files(c) == want and stats["windows"] > 0
    check_out(c)  # the start of the next build removes what is left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
    assert _files(c) == want
