"""Issue 29, integrity of what is read back: the report cache keyed by content and self-hashed entries,
corpus reads that verify the manifest hashes, and one-line errors for bad bench / report options."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from intentgate.data.config import CorpusConfig
from intentgate.data.mining import Interaction
from intentgate.evaluate.config import EvalConfig
from intentgate.evaluate.engine import EvalJob, _read, _write, data_digest, item_hash


def _job(tmp_path: Path, windows: dict[str, list[tuple[float, str]]]) -> EvalJob:
    inter = {"s": [Interaction("kitti", "s", "1", "pass", 1.0)]}
    return EvalJob(CorpusConfig(), EvalConfig(), "heuristic", (), "heuristic", (), (), inter, windows,
                   str(tmp_path / "cache"))


def test_cache_key_follows_the_data_file_and_the_corpus_content(tmp_path: Path) -> None:
    base = tmp_path / "kitti-tracking"
    for sub in ("label", "oxts", "calib"):
        (base / sub).mkdir(parents=True)
        (base / sub / "0003.txt").write_text(f"{sub} 1\n")
    item = str(base / "label" / "0003.txt")
    job = _job(tmp_path, {"s": [(1.0, "pass")]})
    key = item_hash(job, item)
    assert item_hash(job, item) == key
    (base / "oxts" / "0003.txt").write_text("oxts 2\n")  # one data file of the item changes
    assert data_digest(item) != "" and item_hash(job, item) != key
    key2 = item_hash(job, item)
    assert item_hash(_job(tmp_path, {"s": [(1.0, "yield")]}), item) != key2  # a corpus label changes


def test_an_edited_cache_entry_is_recomputed(tmp_path: Path) -> None:
    p = tmp_path / "c.json"
    _write(p, {"hash": "k", "payload": {"exit_rate": 1.0}})
    assert _read(p, "k") == {"exit_rate": 1.0}
    d = json.loads(p.read_text())
    d["payload"]["exit_rate"] = 0.0  # Baseline exit rate 1.0 → 0.0 by hand
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="does not match its hash"):
        _read(p, "k")
    with pytest.raises(ValueError, match="wrong hash"):
        _read(p, "other")


def test_read_corpus_verifies_the_manifest_hashes(tmp_path: Path) -> None:
    from intentgate.data.store import CorpusIntegrityError, commit_corpus
    from intentgate.evaluate.corpus import read_corpus

    d = tmp_path / "c"
    commit_corpus(d, {"windows.parquet": lambda p: p.write_bytes(b"one"),
                      "interactions.parquet": lambda p: p.write_bytes(b"two"),
                      "nominal_scenes.json": lambda p: p.write_text("[]")}, {"schema_version": "1.1"})
    (d / "windows.parquet").write_bytes(b"swapped in from another corpus")
    with pytest.raises(CorpusIntegrityError, match=r"windows\.parquet does not match its manifest hash"):
        read_corpus(d)
    (d / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CorpusIntegrityError, match=r"unreadable manifest\.json \(RecursionError\); rebuild"):
        read_corpus(d)


@pytest.mark.parametrize(("argv", "msg"), [
    (["bench", "gate", "--cycles", "10000000000"], "--cycles must be in [1, 1000000], got 10000000000"),
    (["bench", "gate", "--repeats", "0"], "--repeats must be >= 1, got 0"),
])
def test_bench_gate_options_are_one_line(argv: list[str], msg: str, capsys: pytest.CaptureFixture[str]) -> None:
    from intentgate.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"intentgate: error: {msg}"
