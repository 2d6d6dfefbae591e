"""Grouped cross-validation: fold assignment, cross-fitted τ, and the LM recipe's CV on a tiny Llama."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from intentgate.intent.calibration import fit_temperature
from intentgate.intent.classical import ClassicalConfig
from intentgate.intent.splits import group_folds
from intentgate.training.cv import HeldOut, grouped_cv, paired_accuracy, summarize_folds
from intentgate.training.lm_cv import HELDOUT
from intentgate.types import LABELS
from test_intent_synth import make_corpus


def test_group_folds_partition_scenes_deterministically() -> None:
    keys = [f"s{i % 13}" for i in range(100)]
    g = group_folds(keys, "scene", folds=4, seed=3)
    flat = sum(g, [])
    assert len(g) == 4 and sorted(flat) == sorted(set(keys)) and len(flat) == len(set(flat))
    assert g == group_folds(keys, "scene", folds=4, seed=3) and g != group_folds(keys, "scene", folds=4, seed=4)
    assert group_folds(["b", "a", "b"], "source") == [["a"], ["b"]]
    with pytest.raises(ValueError, match="by must be"):
        group_folds(keys, "dataset")
    with pytest.raises(ValueError, match="folds must be"):
        group_folds(keys, "scene", folds=1)


def _logits(rng: np.random.Generator, n: int, sharp: float) -> tuple[np.ndarray, np.ndarray]:
    y = rng.integers(0, len(LABELS), n)
    z = rng.normal(size=(n, len(LABELS)))
    z[np.arange(n), y] += 1.0
    return z * sharp, y


def test_summarize_folds_fits_tau_on_the_other_folds_only() -> None:
    rng = np.random.default_rng(0)
    folds = [_logits(rng, 300, 3.0) for _ in range(3)]
    zs, ys = [f[0] for f in folds], [f[1] for f in folds]
    rows = summarize_folds(zs, ys)
    want = fit_temperature(np.concatenate(zs[1:]), np.concatenate(ys[1:])).tau
    assert rows[0]["tau"] == pytest.approx(want) and rows[0]["tau"] > 1.5  # overconfident logits → τ > 1
    # fold 0's own labels never reach its τ: scrambling them changes its accuracy, not its τ
    scrambled = summarize_folds(zs, [rng.permutation(ys[0])] + ys[1:])
    assert scrambled[0]["tau"] == pytest.approx(rows[0]["tau"])
    assert scrambled[0]["accuracy"] < rows[0]["accuracy"] - 0.2
    assert [r["n"] for r in rows] == [300, 300, 300] and not any(r["tau_degenerate"] for r in rows)
    assert summarize_folds(zs[:1], ys[:1])[0]["tau"] == 1.0  # nothing to cross-fit from
    with pytest.raises(ValueError, match="do not match"):
        summarize_folds([zs[0][:10]], [ys[0]])
    with pytest.raises(ValueError, match="label arrays"):
        summarize_folds(zs, ys[:2])


def _heldout(y: np.ndarray, pred: np.ndarray, scenes: list[str]) -> HeldOut:
    z = np.zeros((len(y), len(LABELS)))
    z[np.arange(len(y)), pred] = 1.0
    return HeldOut(("x",), z, y, tuple(scenes))


def test_paired_accuracy_resamples_scenes_and_checks_alignment() -> None:
    rng = np.random.default_rng(1)
    y = rng.integers(0, len(LABELS), 400)
    scenes = [f"s{i // 20}" for i in range(400)]  # 20 scenes of 20 windows
    a_pred = np.where(rng.random(400) < 0.8, y, (y + 1) % len(LABELS))
    b_pred = np.where(rng.random(400) < 0.6, y, (y + 1) % len(LABELS))
    a, b = [_heldout(y, a_pred, scenes)], [_heldout(y, b_pred, scenes)]
    p = paired_accuracy(a, b)
    assert p["diff"] == pytest.approx(np.mean(a_pred == y) - np.mean(b_pred == y))
    assert p["ci95"][0] < p["diff"] < p["ci95"][1] and p["ci95"][0] > 0 and p["scenes"] == 20
    assert p["a_only_right"] - p["b_only_right"] == int((a_pred == y).sum() - (b_pred == y).sum())
    same = paired_accuracy(a, a)
    assert same["diff"] == 0 and same["ci95"] == [0.0, 0.0]
    # one scene carrying the whole difference: the scene bootstrap is wider than a window bootstrap would be
    lumpy = b_pred.copy()
    lumpy[:20] = (y[:20] + 1) % len(LABELS)
    lumpy[20:] = a_pred[20:]
    w = paired_accuracy(a, [_heldout(y, lumpy, scenes)])
    assert w["ci95"][0] <= 0.0 < w["diff"]
    with pytest.raises(ValueError, match="different windows"):
        paired_accuracy(a, [_heldout(y, b_pred, scenes[::-1])])
    with pytest.raises(ValueError, match="folds against"):
        paired_accuracy(a, a + a)


def test_cheap_model_cv_holds_every_window_out_once(tmp_path) -> None:
    corpus = make_corpus(tmp_path / "c")
    rows = grouped_cv(corpus, ClassicalConfig(), by="scene", folds=3)
    assert len(rows) == 3 and sum(r["n"] for r in rows) == 24 * 4 * 4  # make_corpus: scenes × agents × steps
    assert all(0 <= r["accuracy"] <= 1 and np.isfinite(r["nll"]) and r["tau"] > 0 for r in rows)
    by_source = grouped_cv(corpus, ClassicalConfig(), by="source")
    assert sorted(sum((r["held_out"] for r in by_source), [])) == ["commonroad", "nuscenes"]


def test_blend_cv_averages_its_members_folds(tmp_path, capsys) -> None:
    """``intent cv --model gbm+logreg``: per fold, the mean of gbm's and logistic regression's held-out
    log-probabilities on the same windows; members scored on other folds are refused."""
    from intentgate.cli import main
    from intentgate.intent.classical import BLEND_CONFIGS, log_softmax
    from intentgate.training.cv import blend_heldout, grouped_cv_heldout

    corpus = make_corpus(tmp_path / "c")
    parts = [grouped_cv_heldout(corpus, c, folds=3) for c in BLEND_CONFIGS]
    b = blend_heldout(parts)
    assert [f.held for f in b] == [f.held for f in parts[0]]
    for f, g, lr in zip(b, *parts, strict=True):
        np.testing.assert_allclose(f.z, (log_softmax(g.z) + log_softmax(lr.z)) / 2)
        np.testing.assert_array_equal(f.y, g.y)
    with pytest.raises(ValueError, match="different folds"):
        blend_heldout([parts[0], parts[1][::-1]])
    out = tmp_path / "cv.json"
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "gbm", "--model", "gbm+logreg",
                 "--folds", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "gbm+logreg: grouped-by-scene CV accuracy" in printed
    # the paper's per-label figures, pooled over the folds, on the printed line
    zs, ys = np.concatenate([f.z for f in b]), np.concatenate([f.y for f in b])
    for lab in ("yield", "merge"):
        k = LABELS.index(lab)
        if (ys == k).any():
            want = f"{lab} {float((zs[ys == k].argmax(axis=1) == k).mean()):.3f} of {int((ys == k).sum())}"
            assert want in next(ln for ln in printed.splitlines() if ln.startswith("gbm+logreg:"))
    rows = json.loads(out.read_text())["folds"]["gbm+logreg"]
    assert len(rows) == 3 and sum(r["n"] for r in rows) == sum(len(f.y) for f in b)


# -- the LM recipe's CV on a tiny random Llama (needs torch, transformers, peft and the SmolLM2 tokenizer) --
@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory):
    for mod in ("torch", "transformers", "peft"):
        pytest.importorskip(mod)
    from intentgate.training.train import train
    from test_intent_lm import TINY_CFG, _tiny, real_tokenizer

    tok = real_tokenizer()
    root = tmp_path_factory.mktemp("cv")
    base = root / "tiny-llama"
    _tiny(tok).save_pretrained(base)
    tok.save_pretrained(base)
    corpus = make_corpus(root / "corpus")
    adapter = root / "recipe"
    train(TINY_CFG, corpus, adapter, base=base, progress=False)
    return base, corpus, adapter


def test_lm_cv_trains_one_adapter_per_fold_and_resumes(tmp_path, tiny_setup, monkeypatch, capsys) -> None:
    from intentgate.cli import main
    from intentgate.intent.lm import read_adapter_meta
    from intentgate.training.lm_cv import lm_grouped_cv

    base, corpus, adapter = tiny_setup
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    rows = lm_grouped_cv(corpus, adapter, out, folds=2, workers=1, threads=1, base=str(base), runtime="torch",
                         max_steps=2, quiet=True)
    assert len(rows) == 2 and sum(r["n"] for r in rows) == 24 * 4 * 4
    recipe = read_adapter_meta(adapter)["config"]
    for k, row in enumerate(rows):
        meta = read_adapter_meta(out / f"fold{k}")
        assert meta["config"] == recipe | {"max_steps": 2}  # the recipe, with only the override changed
        assert meta["cv_fold"]["held_out"] and meta["train_windows"] == 24 * 4 * 4 - row["n"]
        assert row["config_hash"] == meta["config_hash"] and row["runtime"] == "torch"
    stamp = (out / "fold0" / HELDOUT).stat().st_mtime_ns
    again = lm_grouped_cv(corpus, adapter, out, folds=2, workers=1, base=str(base), runtime="torch", max_steps=2,
                          quiet=True)
    assert (out / "fold0" / HELDOUT).stat().st_mtime_ns == stamp  # a finished fold is not retrained
    assert [r["accuracy"] for r in again] == [r["accuracy"] for r in rows]
    ckpt = sorted((out / "fold0" / "checkpoints").iterdir())[-1]
    ck_stamp = (ckpt / "adapter.safetensors").stat().st_mtime_ns
    other = lm_grouped_cv(corpus, adapter, out, folds=2, workers=1, base=str(base), runtime="ort", max_steps=2,
                          quiet=True)  # scored another way: scored again, not retrained
    assert all(r["runtime"] == "ort" for r in other) and (out / "fold0" / HELDOUT).stat().st_mtime_ns != stamp
    assert (ckpt / "adapter.safetensors").stat().st_mtime_ns == ck_stamp
    np.testing.assert_allclose([r["accuracy"] for r in other], [r["accuracy"] for r in rows], atol=0.02)
    with pytest.raises(ValueError, match="holds another fold"):  # same run dir, other folds
        lm_grouped_cv(corpus, adapter, out, folds=3, workers=1, base=str(base), runtime="torch", max_steps=2,
                      quiet=True)
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "lm", "--adapter", str(adapter)]) != 0
    assert "give --out DIR" in capsys.readouterr().err
    js = tmp_path / "cv.json"
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "lm", "--model", "classical", "--adapter",
                 str(adapter), "--out", str(out), "--folds", "2", "--workers", "1", "--base", str(base),
                 "--runtime", "torch", "--max-steps", "2", "--json", str(js), "--combined"]) == 0
    blob = json.loads(js.read_text())
    assert set(blob["folds"]) == {"lm", "classical", "lm&classical"} and len(blob["folds"]["lm"]) == 2
    assert set(blob["paired"]) == {"lm-classical", "lm&classical-classical"}
    assert blob["paired"]["lm-classical"]["n"] == 24 * 4 * 4
    printed = capsys.readouterr().out
    assert "lm − classical: accuracy" in printed and "lm&classical − classical: accuracy" in printed
    # the combined rows are the mean of the two models' held-out log-probabilities, fold by fold
    from intentgate.intent.classical import ClassicalConfig, blend_logits
    from intentgate.training.cv import grouped_cv_heldout
    from intentgate.training.lm_cv import lm_heldout

    lm_scores, _ = lm_heldout(corpus, adapter, out, folds=2, workers=1, base=str(base), runtime="torch",
                              max_steps=2, quiet=True)
    cl = grouped_cv_heldout(corpus, ClassicalConfig(), folds=2)
    both = np.concatenate([np.argmax(blend_logits([a.z, c.z]), 1) == a.y for a, c in zip(lm_scores, cl, strict=True)])
    pooled = sum(r["accuracy"] * r["n"] for r in blob["folds"]["lm&classical"]) / (24 * 4 * 4)
    assert pooled == pytest.approx(both.mean(), abs=1e-9)
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "classical", "--combined"]) != 0
    assert "give --model lm and a cheap --model" in capsys.readouterr().err
    # two recipes on the same folds: each named by its directory, each against the cheap models and each other
    twin = tmp_path / "twin"
    shutil.copytree(adapter, twin, ignore=shutil.ignore_patterns("checkpoints"))
    two = ["intent", "cv", "--corpus", str(corpus), "--model", "lm", "--model", "classical", "--adapter",
           str(adapter), "--adapter", str(twin), "--folds", "2", "--workers", "1", "--base", str(base),
           "--runtime", "torch", "--max-steps", "2"]
    assert main(two + ["--out", str(out), "--out", str(tmp_path / "run2"), "--json", str(js)]) == 0
    blob = json.loads(js.read_text())
    a, b = f"lm:{adapter.name}", "lm:twin"
    assert set(blob["folds"]) == {a, b, "classical"}
    assert set(blob["paired"]) == {f"{a}-classical", f"{b}-classical", f"{a}-{b}"}
    pooled = {k: sum(r["accuracy"] * r["n"] for r in v) / sum(r["n"] for r in v) for k, v in blob["folds"].items()}
    assert blob["paired"][f"{a}-{b}"]["diff"] == pytest.approx(pooled[a] - pooled[b], abs=1e-9)
    assert (out / "fold0" / HELDOUT).is_file() and (tmp_path / "run2" / "fold1" / HELDOUT).is_file()
    capsys.readouterr()
    for bad, msg in ((["--out", str(out)], "one run directory per recipe"),
                     (["--out", str(out), "--out", str(out)], "share a run directory")):
        assert main(two + bad) != 0
        assert msg in capsys.readouterr().err
    namesake = tmp_path / "o" / adapter.name
    shutil.copytree(twin, namesake)
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "lm", "--adapter", str(adapter), "--adapter",
                 str(namesake), "--out", str(out), "--out", str(tmp_path / "run3")]) != 0
    assert "same name" in capsys.readouterr().err
    assert main(["intent", "cv", "--corpus", str(corpus), "--model", "gbm", "--adapter", str(adapter)]) != 0
    assert "belong to --model lm" in capsys.readouterr().err


def test_lm_cv_reuses_folds_on_a_rebuild_with_the_same_data(tmp_path, tiny_setup, monkeypatch, capsys) -> None:
    from intentgate.cli import main
    from intentgate.intent.splits import corpus_hash, data_hash
    from intentgate.training.lm_cv import FOLD_JSON, lm_grouped_cv
    from test_intent_synth import rebuilt_corpus

    base, corpus, adapter = tiny_setup
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "run"
    kw = {"folds": 2, "workers": 1, "threads": 1, "base": str(base), "runtime": "torch", "max_steps": 2,
          "quiet": True}
    rows = lm_grouped_cv(corpus, adapter, out, **kw)
    stamp = (out / "fold0" / HELDOUT).stat().st_mtime_ns
    same = rebuilt_corpus(corpus, tmp_path / "same")
    again = lm_grouped_cv(same, adapter, out, **kw)
    assert (out / "fold0" / HELDOUT).stat().st_mtime_ns == stamp  # reused, not retrained or rescored
    assert [r["accuracy"] for r in again] == [r["accuracy"] for r in rows]
    assert {r["corpus_hash"] for r in again} == {corpus_hash(corpus)}  # named by the corpus it trained on
    fold = json.loads((out / "fold0" / FOLD_JSON).read_text())
    assert fold["data_hash"] == data_hash(same, "record_v1") and fold["corpus_hash"] == corpus_hash(corpus)
    assert main(["intent", "cv", "--corpus", str(same), "--model", "lm", "--adapter", str(adapter), "--out", str(out),
                 "--folds", "2", "--workers", "1", "--base", str(base), "--runtime", "torch", "--max-steps", "2"]) == 0
    assert f"trained on corpus {corpus_hash(corpus)}, reused on {corpus_hash(same)}" in capsys.readouterr().out
    with pytest.raises(ValueError, match="holds another fold.*data_hash"):  # one label differs
        lm_grouped_cv(rebuilt_corpus(corpus, tmp_path / "other", relabel=0), adapter, out, **kw)
    # a fold recorded before data hashes: reused on its own corpus (and given one), refused on a rebuild
    for k in (0, 1):
        fj = out / f"fold{k}" / FOLD_JSON
        fj.write_text(json.dumps({key: v for key, v in json.loads(fj.read_text()).items() if key != "data_hash"}))
    lm_grouped_cv(corpus, adapter, out, **kw)
    assert (out / "fold0" / HELDOUT).stat().st_mtime_ns == stamp
    assert "data_hash" in json.loads((out / "fold0" / FOLD_JSON).read_text())
    for k in (0, 1):
        fj = out / f"fold{k}" / FOLD_JSON
        fj.write_text(json.dumps({key: v for key, v in json.loads(fj.read_text()).items() if key != "data_hash"}))
    with pytest.raises(ValueError, match="holds another fold.*corpus_hash"):
        lm_grouped_cv(same, adapter, out, **kw)
    for bad, msg in (("{not json", "is unreadable"), ("[1, 2]", "is not a fold record")):  # a damaged record
        (out / "fold0" / FOLD_JSON).write_text(bad)
        with pytest.raises(ValueError, match=msg):
            lm_grouped_cv(corpus, adapter, out, **kw)


def test_cv_line_pools_a_rare_label_over_the_folds_that_hold_it() -> None:
    """Leave one dataset out: a source without merge windows has merge accuracy NaN on n 0; the pooled merge figure
    is over the folds that have merges, never NaN (the 2026-12-23 `--by source` run printed ``merge nan of 352``)."""
    from intentgate.training.cli import cv_line

    def row(src: str, merge_n: int, merge_acc: float) -> dict:
        per = {lab: {"n": 0, "accuracy": float("nan")} for lab in LABELS}
        per["yield"] = {"n": 4, "accuracy": 0.25}
        per["merge"] = {"n": merge_n, "accuracy": merge_acc}
        return {"held_out": [src], "n": 10, "accuracy": 0.8, "nll": 0.5, "ece": 0.05, "per_label": per}

    line = cv_line("gbm", "source", [row("a", 0, float("nan")), row("b", 3, 1 / 3), row("c", 1, 1.0)])
    assert "merge 0.500 of 4" in line and "yield 0.250 of 12" in line and "nan" not in line
