"""The lockstep evidence engine: lanes share batched intent calls and decide what they decide alone."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from intentgate.evaluate.lockstep import Lockstep
from intentgate.evaluate.replay import MemoIntent


class CountingModel:
    """Logits from the record text alone (row by row); remembers every batch it was sent; fails on 'bad'."""

    model_id, tau = "counting", 1.0

    def __init__(self) -> None:
        self.batches: list[list[str]] = []
        self.lock = threading.Lock()

    def logits(self, records):
        with self.lock:
            self.batches.append(list(records))
        if any("bad" in r for r in records):
            raise RuntimeError("cannot score a bad record")
        return np.array([[len(r) % 7, r.count("a"), hash(r) % 5, 0.5, -1.0] for r in records], dtype=float)


def _lane_script(model, calls):
    """A lane: its calls in order, each answer kept (an error kept as its message)."""
    out = []
    for recs in calls:
        try:
            out.append(model.logits(recs).tolist())
        except RuntimeError as exc:
            out.append(str(exc))
    return out


def test_lanes_share_one_model_call_per_lockstep_and_get_their_own_rows() -> None:
    inner = CountingModel()
    shared = MemoIntent(inner)
    hub = Lockstep()
    scripts = [[[f"l{k}c{c}a{i}" for i in range(k + 1)] for c in range(5)] for k in range(4)]
    tasks = [lambda s=s: _lane_script(hub.lane_model(shared), s) for s in scripts]
    got = hub.run(tasks, width=4)
    alone = MemoIntent(CountingModel())
    assert got == [_lane_script(alone, s) for s in scripts]  # every lane's rows are its own
    # 4 lanes × 5 calls in 5 locksteps: one model call each, holding every lane's records of that step
    assert len(inner.batches) == hub.stats.locksteps == 5
    assert sorted(len(b) for b in inner.batches) == [10] * 5
    assert hub.stats.requests == 20 and hub.stats.records == 50


def test_memoised_calls_do_not_wait_and_records_are_scored_once() -> None:
    inner = CountingModel()
    shared = MemoIntent(inner)
    shared.logits(["seen", "also seen"])
    hub = Lockstep()
    res = hub.run([lambda: _lane_script(hub.lane_model(shared), [["seen"], ["also seen", "seen"]]),
                   lambda: _lane_script(hub.lane_model(shared), [["x", "seen"], ["x"]])], width=2)
    assert res[0] == [shared.logits(["seen"]).tolist(), shared.logits(["also seen", "seen"]).tolist()]
    assert hub.stats.immediate == 3 and hub.stats.requests == 1
    assert [b for b in inner.batches[1:]] == [["x"]]  # "seen" never went to the model again


def test_a_failing_batch_is_retried_call_by_call() -> None:
    """One lane's bad record fails the lockstep batch; the others still get their rows, the bad lane its error,
    exactly as each would alone."""
    inner = CountingModel()
    hub = Lockstep()
    shared = MemoIntent(inner)
    scripts = [[["ok1"], ["ok2"]], [["bad one"], ["fine"]], [["ok3", "ok4"], ["ok5"]]]
    got = hub.run([lambda s=s: _lane_script(hub.lane_model(shared), s) for s in scripts], width=3)
    alone = MemoIntent(CountingModel())
    assert got == [_lane_script(alone, s) for s in scripts]
    assert got[1][0] == "cannot score a bad record" and hub.stats.retried == 1


def test_a_raising_task_is_reraised_after_the_others_finish() -> None:
    hub = Lockstep()
    shared = MemoIntent(CountingModel())
    done = []

    def ok(k):
        _lane_script(hub.lane_model(shared), [[f"r{k}"], [f"s{k}"]])
        done.append(k)
        return k

    def boom():
        hub.lane_model(shared).logits(["first"])
        raise KeyError("task failed")

    with pytest.raises(KeyError, match="task failed"):
        hub.run([lambda: ok(0), boom, lambda: ok(2), lambda: ok(3)], width=2)
    assert sorted(done) == [0, 2, 3]  # the lanes went on; nothing hung
    with pytest.raises(ValueError, match="width"):
        Lockstep().run([lambda: 1], width=0)


def test_shards_cover_every_item_once() -> None:
    from intentgate.evaluate.engine import shards

    items = [("r", str(i)) for i in range(23)]
    parts = shards(items, 4)
    assert sorted(i for p in parts for i in p) == list(range(23)) and len(parts) == 3
    assert shards([], 4) == []


# --- real data: the report's per-file work, file by file vs in lockstep ---------------------------

@pytest.fixture(scope="module")
def lock_corpus(tmp_path_factory, shared_data):
    """A corpus of a few real files from different sources (a handful of fault-injection cases)."""
    from intentgate.data.corpus import build_corpus
    from intentgate.data.readers import discover_all

    items = discover_all(shared_data)
    pick = []
    for src in ("av2", "nuscenes", "kitti", "scenarionet"):
        pick += [it for it in items if it[0].startswith(src)][:1]
    if len(pick) < 2:
        pytest.skip("fewer than two sources in the shared data")
    out = tmp_path_factory.mktemp("lockcorpus")
    build_corpus(shared_data, out, items=pick, workers=1, quiet=True)
    return out


def _compare(corpus_dir: Path, data: Path, shared: MemoIntent, name: str, kwargs, tmp_path: Path, width: int):
    from intentgate.evaluate import engine
    from intentgate.evaluate.config import EvalConfig
    from intentgate.evaluate.lockbench import bench_job, compare_paths

    engine._MODELS[(name, kwargs)] = shared
    try:
        ec = EvalConfig(configs=("v1", "v2b", "xg2"), variants=("full", "geometry_only"),
                        eligibilities=("deployed",))
        job, items = bench_job(corpus_dir, data, name, kwargs, shared.model_id, tmp_path / "job", ec)
        return compare_paths(job, items, shared, width, tmp_path)
    finally:
        engine._MODELS.pop((name, kwargs), None)


@pytest.mark.slow
def test_lockstep_gives_the_per_file_results_on_real_cases(lock_corpus, shared_data, tmp_path) -> None:
    from intentgate.intent import create_model

    res = _compare(lock_corpus, shared_data, MemoIntent(create_model("heuristic")), "heuristic", (), tmp_path, 3)
    assert res["cases"] >= 3 and res["scenes"] >= 2
    assert res["identical"], res["differing_items"]
    per, lock = res["paths"]
    assert per["records"] == lock["records"] > 0  # the same distinct records, scored once each
    assert lock["lockstep"]["locksteps"] < lock["lockstep"]["requests"]  # calls were merged


@pytest.mark.slow
def test_lockstep_gives_the_per_file_results_with_the_int8_lm(lock_corpus, shared_data, tmp_path, monkeypatch,
                                                              adapter_v3, tiny_dir) -> None:  # noqa: F811
    """With the LM's int8 graph (tiny random Llama): a record's logits do not depend on its batch, so merging
    every lane's records into one call per lockstep leaves every decision as it was."""
    pytest.importorskip("onnxruntime")
    from intentgate.intent.lm import LMIntentModel, LMOptions

    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    lm = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=LMOptions(dtype="float32", threads=1,
                                                                            runtime="ort-int8"))
    assert lm.runtime == "ort-int8"
    res = _compare(lock_corpus, shared_data, MemoIntent(lm), "lm", (("adapter", str(adapter_v3)),), tmp_path, 3)
    assert res["identical"], res["differing_items"]
    assert res["paths"][1]["lockstep"]["max_batch"] > 8  # lanes' records did share calls


from test_intent_lm import corpus, tiny_dir, tokenizer  # noqa: E402, F401
from test_intent_v3 import adapter_v3  # noqa: E402, F401


@pytest.mark.slow
def test_report_in_lockstep_local_shards_and_ray_gives_the_same_contract(lock_corpus, shared_data, tmp_path) -> None:
    """`report --lockstep`: in process, as process-pool shards and as Ray shard tasks, the report's contract is
    the per-file report's."""
    from intentgate.evaluate.config import EvalConfig
    from intentgate.evaluate.run import run_evaluation
    from test_evaluate import _comparable

    ec = EvalConfig(configs=("v2b", "xg2"), variants=("full", "geometry_only"), eligibilities=("deployed",))
    kw = dict(model_name="heuristic", data=shared_data, main_replays=1, quiet=True, ec=ec)
    base = _comparable(run_evaluation(lock_corpus, tmp_path / "file", workers=1, lockstep=0, **kw).contract())
    assert _comparable(run_evaluation(lock_corpus, tmp_path / "lock", workers=1, lockstep=2, **kw).contract()) == base
    assert _comparable(run_evaluation(lock_corpus, tmp_path / "shards", workers=2, lockstep=1, **kw).contract()) \
        == base
    pytest.importorskip("ray", reason="ray is not installed (optional `data` extra)")
    assert _comparable(run_evaluation(lock_corpus, tmp_path / "ray", engine="ray", workers=2, lockstep=1,
                                      **kw).contract()) == base
    with pytest.raises(ValueError, match="lockstep"):
        run_evaluation(lock_corpus, tmp_path / "bad", workers=1, lockstep=-1, **kw)


def test_wrappers_keep_the_record_layout_the_layer_serializes_for() -> None:
    """`layer.model_serializer` reads a model's ``record_layout`` / ``record_column``: a v5 model behind the
    evaluation's memo (and a lockstep lane) still gets v5 records, not the config's v1."""
    from intentgate.config import SerializerConfig
    from intentgate.cycle.layer import model_serializer

    class V5(CountingModel):
        record_column = "record_v5"

    class Layout5(CountingModel):
        record_layout = 5

    hub = Lockstep()
    for m in (V5(), Layout5()):
        memo = MemoIntent(m)
        assert model_serializer(memo, SerializerConfig(version=1)).version == 5
        assert model_serializer(hub.lane_model(memo), SerializerConfig(version=1)).version == 5
    plain = MemoIntent(CountingModel())
    assert model_serializer(plain, SerializerConfig(version=1)).version == 1
    assert not hasattr(plain, "record_column")


def test_bench_evidence_refuses_bad_sizes_in_one_line(tmp_path, capsys) -> None:
    from intentgate.cli import main

    assert main(["bench", "evidence", "--corpus", str(tmp_path), "--files", "0"]) == 2
    assert "--files and --lockstep must be >= 1" in capsys.readouterr().err
    assert main(["bench", "evidence", "--corpus", str(tmp_path), "--lockstep", "0"]) == 2
    assert main(["bench", "evidence", "--corpus", str(tmp_path / "missing")]) == 2  # no corpus: a clear error
    assert "Traceback" not in capsys.readouterr().err
