"""Language-model intent module on a tiny random Llama with the real SmolLM2 tokenizer."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
pytest.importorskip("peft")

from intentgate.intent import create_model  # noqa: E402
from intentgate.intent.lm import (  # noqa: E402
    AdapterError,
    ContextLengthError,
    LMIntentModel,
    LMOptions,
    PromptConfig,
    cache_dir,
    label_token_ids,
)
from intentgate.intent.lmconfig import TRAIN_V4, TrainConfig  # noqa: E402
from intentgate.intent.splits import load_split  # noqa: E402
from intentgate.training.train import (  # noqa: E402
    CheckpointError,
    build_lora_model,
    latest_checkpoint,
    train,
)
from intentgate.types import LABELS  # noqa: E402
from test_intent_synth import make_corpus  # noqa: E402

FP32 = LMOptions(dtype="float32", threads=2, runtime="torch")
REC = ("ego speed=+20.0m/s offset=+0.00m lat_rate=+0.00m/s | agent lon=+25.0m lat=+0.1m "
       "closing=+0.2m/s heading=+0deg lane=ego occluded=0 phase=pre | pi_pred=closes_gap")


@pytest.fixture(scope="module")
def tokenizer():
    return real_tokenizer()


def real_tokenizer():
    """The real SmolLM2 tokenizer: from the dequantized cache, else from the GGUF (a few seconds)."""
    from intentgate.intent.lm import DEFAULT_BASE, smollm2_gguf_path

    cached = cache_dir() / f"{DEFAULT_BASE}-q4_1-dequant"
    if (cached / "tokenizer.json").is_file():
        return transformers.AutoTokenizer.from_pretrained(cached)
    try:
        g = smollm2_gguf_path()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    return transformers.AutoTokenizer.from_pretrained(g.parent, gguf_file=g.name)


def _tiny(tokenizer, hidden: int = 32, seed: int = 0):
    torch.manual_seed(seed)
    cfg = transformers.LlamaConfig(vocab_size=len(tokenizer), hidden_size=hidden, intermediate_size=2 * hidden,
                                   num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2,
                                   max_position_embeddings=512, tie_word_embeddings=True,
                                   bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
                                   pad_token_id=tokenizer.pad_token_id)
    return transformers.LlamaForCausalLM(cfg)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory, tokenizer) -> Path:
    d = tmp_path_factory.mktemp("base") / "tiny-llama"
    _tiny(tokenizer).save_pretrained(d)
    tokenizer.save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    return make_corpus(tmp_path_factory.mktemp("corpus"))


TINY_CFG = TrainConfig(base="tiny-llama", max_steps=6, batch_size=8, checkpoint_every=3, warmup_steps=2,
                       learning_rate=3e-3, autocast_bf16=False)


@pytest.fixture(scope="module")
def adapter(tmp_path_factory, tiny_dir, corpus) -> Path:
    out = tmp_path_factory.mktemp("adapters") / "tiny"
    train(TINY_CFG, corpus, out, base=tiny_dir, progress=False)
    return out


# -- tokenization --------------------------------------------------------------------------------
def test_labels_are_single_tokens_with_leading_space(tokenizer) -> None:
    lt = label_token_ids(tokenizer, PromptConfig())
    assert all(lt.single) and len(set(lt.ids)) == 5
    for lab, i in zip(LABELS, lt.ids, strict=True):
        assert tokenizer.decode([i]) == " " + lab


def test_multi_token_label_scored_by_first_token(tokenizer) -> None:
    lt = label_token_ids(tokenizer, PromptConfig(label_lead=""))  # "uncertain" splits without the space
    k = LABELS.index("uncertain")
    assert not lt.single[k]
    assert lt.ids[k] == tokenizer.encode("uncertain", add_special_tokens=False)[0]


def test_colliding_first_tokens_rejected(tokenizer) -> None:
    with pytest.raises(ValueError, match="share a first token"):
        label_token_ids(tokenizer, PromptConfig(label_words=("a b", "a c", "merge", "pass", "uncertain")))


# -- scoring ---------------------------------------------------------------------------------------
def _cycle(n: int) -> list[str]:
    return [REC.replace("+25.0m", f"+{10 + 7 * i:.1f}m").replace("lane=ego", "lane=left" if i % 2 else "lane=ego")
            for i in range(n)]


def test_batched_cached_scoring_equals_naive(tiny_dir) -> None:
    m = LMIntentModel(base=tiny_dir, options=FP32)
    recs = _cycle(5)
    z = m.logits(recs)
    assert z.shape == (5, 5) and z.dtype == np.float64
    np.testing.assert_allclose(z, m.logits_naive(recs), atol=1e-4)
    # batch invariance, and the common-prefix path gives the same numbers as the unshared one
    np.testing.assert_allclose(z[2:3], m.logits(recs[2:3]), atol=1e-4)
    h_shared = m.hidden_at_answer(recs, share_prefix=True)
    h_plain = m.hidden_at_answer(recs, share_prefix=False)
    np.testing.assert_allclose(h_shared.detach().numpy(), h_plain.detach().numpy(), atol=1e-4)
    assert m.logits([]).shape == (0, 5)


def test_record_exceeding_context_is_rejected(tiny_dir) -> None:
    m = LMIntentModel(base=tiny_dir, options=FP32, prompt=PromptConfig(max_record_tokens=16))
    with pytest.raises(ContextLengthError, match="max_record_tokens"):
        m.logits([REC])


# -- LoRA ----------------------------------------------------------------------------------------
def test_lora_wiring_targets_qkvo_only(tokenizer) -> None:
    pm, _, _, _ = build_lora_model(TINY_CFG, model=_tiny(tokenizer), tokenizer=tokenizer)
    trainable = {n: p for n, p in pm.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    mods = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in trainable}
    assert mods == {"q_proj", "k_proj", "v_proj", "o_proj"}
    a = next(p for n, p in trainable.items() if "q_proj.lora_A" in n)
    assert a.shape[0] == 16
    assert pm.peft_config["default"].lora_alpha == 32


def test_training_lowers_loss_and_adapter_loads(adapter, tiny_dir, corpus) -> None:
    meta = json.loads((adapter / "intentgate_adapter.json").read_text())
    assert meta["config_hash"] and meta["base_id"] == "tiny-llama" and meta["corpus_hash"]
    assert (adapter / "adapter_model.safetensors").is_file() and (adapter / "README.md").is_file()
    card = json.loads((adapter / "model_card.json").read_text())
    assert "nuscenes" in card["data_sources"] and "non-commercial" in card["data_sources"]["nuscenes"]["licence"]
    base = LMIntentModel(base=tiny_dir, options=FP32)
    tuned = LMIntentModel(adapter=adapter, base=tiny_dir, options=FP32)
    assert "tiny-llama" in tuned.model_id and meta["config_hash"] in tuned.model_id
    split = load_split(corpus, "train")
    from intentgate.intent.calibration import nll

    recs, y = list(split.records[:48]), split.labels[:48]
    assert nll(tuned.logits(recs), y) < nll(base.logits(recs), y)
    # the registry factory builds the same model
    z = create_model("lm", adapter=adapter, base=tiny_dir, dtype="float32", runtime="torch").logits(recs[:3])
    np.testing.assert_allclose(z, tuned.logits(recs[:3]), atol=1e-4)


def test_resume_continues_from_last_checkpoint(tmp_path, tiny_dir, corpus, adapter) -> None:
    out = tmp_path / "resumed"
    r1 = train(TINY_CFG, corpus, out, base=tiny_dir, progress=False, stop_after=4)  # "interrupted" at step 4
    assert r1.steps == 4 and not (out / "adapter_model.safetensors").exists()
    assert latest_checkpoint(out).name == "step-000003"
    r2 = train(TINY_CFG, corpus, out, base=tiny_dir, progress=False)
    assert r2.resumed_from == 3 and r2.steps == TINY_CFG.max_steps
    from safetensors.torch import load_file

    a, b = load_file(str(out / "adapter_model.safetensors")), load_file(str(adapter / "adapter_model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)


def test_corrupt_checkpoint_is_a_clear_error(tmp_path, tiny_dir, corpus) -> None:
    out = tmp_path / "corrupt"
    train(TINY_CFG, corpus, out, base=tiny_dir, progress=False, stop_after=3)
    ck = latest_checkpoint(out)
    (ck / "adapter.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="corrupt"):
        train(TINY_CFG, corpus, out, base=tiny_dir, progress=False)
    other = TrainConfig(**{**TINY_CFG.to_dict(), "seed": 1, "prompt": TINY_CFG.prompt,
                           "target_modules": TINY_CFG.target_modules})
    (ck / "adapter.safetensors").unlink()
    with pytest.raises(CheckpointError, match="config"):
        train(other, corpus, out, base=tiny_dir, progress=False)


def test_missing_or_mismatched_adapter(tmp_path, adapter, tokenizer) -> None:
    with pytest.raises(AdapterError, match="does not exist"):
        LMIntentModel(adapter=tmp_path / "nope", base=adapter, options=FP32)
    other = tmp_path / "other-base"
    _tiny(tokenizer, hidden=48).save_pretrained(other)
    tokenizer.save_pretrained(other)
    with pytest.raises(AdapterError, match="trained on base"):
        LMIntentModel(adapter=adapter, base=other, options=FP32)
    import shutil

    edited = tmp_path / "edited"
    shutil.copytree(adapter, edited)
    meta = json.loads((edited / "intentgate_adapter.json").read_text())
    meta["config"]["lora_r"] = 8
    (edited / "intentgate_adapter.json").write_text(json.dumps(meta))
    with pytest.raises(AdapterError, match="config hash"):
        LMIntentModel(adapter=edited, options=FP32)


def test_cli_calibrate_and_eval_contract(tmp_path, adapter, tiny_dir, corpus, monkeypatch, capsys) -> None:
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    import shutil

    from intentgate.cli import main

    ad = tmp_path / "cal"
    shutil.copytree(adapter, ad)
    assert main(["intent", "calibrate", "--adapter", str(ad), "--corpus", str(corpus), "--base", str(tiny_dir)]) == 0
    meta = json.loads((ad / "intentgate_adapter.json").read_text())
    assert meta["tau"] > 0 and meta["metrics"]["nll"] <= meta["metrics"]["nll_at_tau1"] + 1e-12
    assert (ad / "reliability.png").stat().st_size > 1000
    out = tmp_path / "eval.json"
    assert main(["intent", "eval", "--adapter", str(ad), "--corpus", str(corpus), "--base", str(tiny_dir),
                 "--json", str(out)]) == 0
    ev = json.loads(out.read_text())
    assert {"model", "adapter", "n", "accuracy", "ece", "tau", "nll", "per_label", "confusion"} <= set(ev)
    assert set(meta["tau_by_runtime"]) == {"torch", "ort-int8"} and meta["tau"] == meta["tau_by_runtime"]["torch"]
    assert meta["int8_activations"] == "per_token"  # what train() writes
    assert ev["tau"] == pytest.approx(meta["tau_by_runtime"][ev["runtime"]])
    assert ev["n"] == sum(v["n"] for v in ev["per_label"].values())
    assert len(ev["confusion"]) == 5 and sum(map(sum, ev["confusion"])) == ev["n"]

    # several adapters side by side: the k-th --adapter for the k-th --model lm, rows named after them
    twin = tmp_path / "twin"
    shutil.copytree(ad, twin)
    both = tmp_path / "both.json"
    assert main(["intent", "eval", "--corpus", str(corpus), "--base", str(tiny_dir), "--model", "lm", "--adapter",
                 str(ad), "--model", "lm", "--adapter", str(twin), "--model", "heuristic", "--json", str(both)]) == 0
    bb = json.loads(both.read_text())
    assert list(bb["models"]) == ["lm:cal", "lm:twin", "heuristic"]
    assert bb["models"]["lm:cal"]["accuracy"] == bb["models"]["lm:twin"]["accuracy"] == ev["accuracy"]
    assert bb["paired"]["lm:cal-lm:twin"]["diff"] == 0.0 and set(bb["paired"]) == {"lm:cal-lm:twin", "lm:cal-heuristic"}
    assert main(["intent", "calibrate", "--adapter", str(twin), "--corpus", str(corpus), "--base", str(tiny_dir),
                 "--int8-activations", "per_call"]) == 0  # switch the int8 graph, τ refitted under it
    tw = json.loads((twin / "intentgate_adapter.json").read_text())
    assert tw["int8_activations"] == "per_call" and "per_call" in (twin / "README.md").read_text()
    capsys.readouterr()
    assert main(["intent", "eval", "--corpus", str(corpus), "--base", str(tiny_dir), "--model", "lm",
                 "--adapter", str(ad), "--adapter", str(twin)]) != 0
    assert "2 --adapter for 1 --model lm" in capsys.readouterr().err


@pytest.mark.slow
def test_real_default_model_scores_a_record() -> None:
    """Loads SmolLM2-135M (dequantizing once into the cache) and scores one record (bounded by the CI timeout)."""
    pytest.importorskip("gguf")
    from intentgate.intent.lm import default_adapter_path

    m = LMIntentModel(adapter=default_adapter_path(), options=LMOptions(threads=int(os.environ.get("N", "2"))))
    z = m.logits([REC, REC.replace("lane=ego", "lane=left")])
    assert z.shape == (2, 5) and np.all(np.isfinite(z))
    assert all(m.tokens.single)


def test_cli_train_refuses_bad_threads_and_mirror_before_training(tmp_path, tiny_dir, corpus, capsys,
                                                                   monkeypatch) -> None:
    """A thread count below 1, a mirror probability or a distillation weight outside [0, 1] is a clear
    error (rc 2), no run dir."""
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("INTENTGATE_THREADS", raising=False)
    from intentgate.cli import main

    base = ["intent", "train", "--corpus", str(corpus), "--base", str(tiny_dir), "--max-steps", "2",
            "--preset", "v4"]
    assert main(base + ["--out", str(tmp_path / "t"), "--threads", "0"]) == 2
    assert "--threads must be >= 1" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "m"), "--mirror", "1.5"]) == 2
    assert "mirror must be a probability" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "d"), "--distill", "nan"]) == 2
    assert "distill must be in [0, 1]" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "e"), "--teacher", "gbm+logreg"]) == 2
    assert "has no effect without distill" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "r"), "--distill", "0.9", "--relabel"]) == 2
    assert "relabel needs distill > 0 and an augmentation" in capsys.readouterr().err
    assert not any((tmp_path / d).exists() for d in "tmder")
    assert "INTENTGATE_THREADS" not in os.environ


def test_cli_train_and_bench_contract(tmp_path, tiny_dir, corpus, capsys, monkeypatch) -> None:
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    from intentgate.cli import main

    out = tmp_path / "ad"
    assert main(["intent", "train", "--corpus", str(corpus), "--out", str(out), "--base", str(tiny_dir),
                 "--max-steps", "2", "--batch-size", "4", "--class-weighting", "none"]) == 0
    meta = json.loads((out / "intentgate_adapter.json").read_text())
    assert meta["config"]["max_steps"] == 2 and meta["base_id"] == "tiny-llama"
    assert meta["config"]["class_weighting"] == "none" != TrainConfig().class_weighting  # the flag, not v1's
    assert "nll" in meta["metrics"] or "not calibrated" in capsys.readouterr().err  # a degenerate τ is refused
    bench = tmp_path / "bench.json"
    assert main(["bench", "intent", "--adapter", str(out), "--base", str(tiny_dir), "--calls", "6", "--agents", "3",
                 "--naive-calls", "2", "--dtype", "float32", "--json", str(bench)]) == 0
    b = json.loads(bench.read_text())
    keys = {"model", "calls", "agents_per_call", "median_ms", "p90_ms", "naive_median_ms", "speedup_vs_naive",
            "cycle_median_ms"}
    assert keys <= set(b) and b["calls"] == 6 and b["agents_per_call"] == 3 and b["median_ms"] > 0
    assert b["p90_ms"] >= b["median_ms"] and meta["config_hash"] in b["model"]


def test_a_v5_adapter_trains_scores_v5_records_and_benches_on_them(tmp_path, tiny_dir, capsys, monkeypatch) -> None:
    """`--preset v5` reads record_v5 (v4 + the rates); the adapter scores v5 records, refuses to turn an older
    record into v5 (the rates are not in it), and `bench intent` times it on v5 records of the same cycles
    its naive v1 baseline reads."""
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    from intentgate.cli import main
    from intentgate.serialize import parse_record, record_layout

    c5 = make_corpus(tmp_path / "c5", rates=True)
    out = tmp_path / "ad5"
    assert main(["intent", "train", "--corpus", str(c5), "--out", str(out), "--base", str(tiny_dir),
                 "--max-steps", "2", "--batch-size", "4", "--preset", "v5", "--jitter", "1", "--no-calibrate"]) == 0
    meta = json.loads((out / "intentgate_adapter.json").read_text())
    assert meta["config"]["record_column"] == "record_v5"
    m = LMIntentModel(adapter=out, base=tiny_dir, options=FP32)
    assert m.record_layout == 5
    v5 = load_split(c5, "val", "record_v5").records[:3]
    assert m.logits(v5).shape == (3, 5)
    with pytest.raises(ValueError, match="no past-acceleration rates"):
        m.logits(load_split(c5, "val", "record_v2").records[:1])
    bench = tmp_path / "b.json"
    assert main(["bench", "intent", "--adapter", str(out), "--base", str(tiny_dir), "--calls", "4", "--agents", "2",
                 "--naive-calls", "2", "--dtype", "float32", "--runtime", "torch", "--json", str(bench)]) == 0
    b = json.loads(bench.read_text())
    assert b["tokens_per_record"] > 0 and b["naive_tokens_per_record"] > b["tokens_per_record"]
    from intentgate.training.cli import _bench_records

    v1c, v5c = _bench_records(None, 2, 3), _bench_records(None, 2, 3, "record_v5")
    assert {record_layout(r) for c in v5c for r in c} == {5} and {record_layout(r) for c in v1c for r in c} == {1}
    assert [[parse_record(r).lon for r in c] for c in v1c] == [[parse_record(r).lon for r in c] for c in v5c]


def test_cache_dir_override_and_base_resolution(tmp_path, monkeypatch) -> None:
    from intentgate.intent.lm import default_adapter_path, read_adapter_meta, resolve_base

    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    monkeypatch.delenv("INTENTGATE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert cache_dir() == tmp_path / "x" / "intentgate"
    with pytest.raises(FileNotFoundError, match="config.json"):
        resolve_base(tmp_path / "no-model-here")
    shipped = default_adapter_path()
    if shipped is not None:  # the shipped adapter is self-consistent and names its provenance
        meta = read_adapter_meta(shipped)
        assert meta["base_id"] == "smollm2-135m-instruct" and meta["tau"] > 0 and meta["corpus_hash"]
        card = json.loads((shipped / "model_card.json").read_text())
        assert card["data_sources"] and all(v["licence"] for v in card["data_sources"].values())


def test_base_cache_key_follows_content_not_mtime(tmp_path) -> None:
    """Two installs of one wheel (new mtimes) share the dequantized cache; other bytes do not."""
    from intentgate.intent.lm import _file_fingerprint

    a, b, c = tmp_path / "a.gguf", tmp_path / "b.gguf", tmp_path / "c.gguf"
    a.write_bytes(b"GGUF" + bytes(range(256)) * 64)
    b.write_bytes(a.read_bytes())
    c.write_bytes(a.read_bytes()[:-1] + b"\x00")
    os.utime(b, (1_000_000_000, 1_000_000_000))
    assert _file_fingerprint(a) == _file_fingerprint(b)
    assert _file_fingerprint(a) != _file_fingerprint(c)
    assert _file_fingerprint(a).startswith(f"{a.stat().st_size}-")
    a.write_bytes(c.read_bytes())  # rewritten in place: new size/mtime key, so the memo is not reused
    os.utime(a, (2_000_000_000, 2_000_000_000))
    assert _file_fingerprint(a) == _file_fingerprint(c)


def test_a_cache_written_twice_never_deletes_the_one_a_reader_holds(tmp_path) -> None:
    """Two processes that build the same cache (two trainings started together): the second finds the
    first's complete directory and drops its own copy instead of deleting the first's under its reader;
    a stale or half-written cache is replaced, with nothing left beside it."""
    from intentgate.intent.fastpath import publish_cache_dir

    def written(name: str, stamp: str | None) -> Path:
        d = tmp_path / name
        d.mkdir()
        (d / "weights.bin").write_text(name)
        if stamp is not None:
            (d / "stamp").write_text(stamp)
        return d

    def complete(d: Path) -> bool:
        return (d / "stamp").is_file() and (d / "stamp").read_text() == "v1"

    out = tmp_path / "cache"
    assert publish_cache_dir(written("tmp1", "v1"), out, complete)
    held = (out / "weights.bin").open()  # a reader of the first cache
    assert not publish_cache_dir(written("tmp2", "v1"), out, complete)
    assert held.read() == "tmp1" and (out / "weights.bin").read_text() == "tmp1"
    held.close()
    (out / "stamp").write_text("v0")  # stale: another GGUF
    assert publish_cache_dir(written("tmp3", "v1"), out, complete)
    assert (out / "weights.bin").read_text() == "tmp3"
    (out / "stamp").unlink()  # half-written
    assert publish_cache_dir(written("tmp4", "v1"), out, complete)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "cache.lock"]


def test_writers_finishing_together_publish_one_cache(tmp_path) -> None:
    """Eight writers publishing the same complete cache at once: exactly one moves its copy in."""
    from concurrent.futures import ThreadPoolExecutor

    from intentgate.intent.fastpath import publish_cache_dir

    for i in range(8):
        d = tmp_path / f"tmp{i}"
        d.mkdir()
        (d / "stamp").write_text(str(i))
    tmps = sorted(tmp_path.glob("tmp*"))
    out = tmp_path / "cache"
    with ThreadPoolExecutor(8) as ex:
        won = list(ex.map(lambda d: publish_cache_dir(d, out, lambda o: (o / "stamp").is_file()), tmps))
    assert sum(won) == 1
    assert (out / "stamp").read_text() == str(won.index(True))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "cache.lock"]


def test_export_intermediate_checkpoint(tmp_path, tiny_dir, corpus) -> None:
    from intentgate.training.train import export_checkpoint

    run = tmp_path / "run"
    train(TINY_CFG, corpus, run, base=tiny_dir, progress=False, stop_after=3)
    out = export_checkpoint(latest_checkpoint(run), tmp_path / "exported", corpus, base=tiny_dir)
    meta = json.loads((out / "intentgate_adapter.json").read_text())
    assert meta["steps_done"] == 3 and meta["config"]["max_steps"] == TINY_CFG.max_steps
    assert LMIntentModel(adapter=out, base=tiny_dir, options=FP32).logits([REC]).shape == (1, 5)


def test_bad_depth_or_target_modules_are_clear_errors(tokenizer) -> None:
    """More layers than the base has, or a projection the base lacks, fail before any training."""
    import dataclasses

    from intentgate.intent.lm import truncate_layers

    with pytest.raises(ValueError, match="base_layers=5 but the base has 2"):
        truncate_layers(_tiny(tokenizer), 5)
    with pytest.raises(ValueError, match="base_layers=3 but the base has 2"):
        build_lora_model(dataclasses.replace(TINY_CFG, base_layers=3), model=_tiny(tokenizer), tokenizer=tokenizer)
    with pytest.raises(ValueError, match="base_layers must be >= 0"):
        dataclasses.replace(TINY_CFG, base_layers=-1)
    with pytest.raises(ValueError, match="no_such_proj"):
        build_lora_model(dataclasses.replace(TINY_CFG, target_modules=("no_such_proj",)), model=_tiny(tokenizer),
                         tokenizer=tokenizer)


@pytest.mark.parametrize(("field", "value"), [("jitter", 2.0), ("mirror", 0.5), ("distill", 0.5)])
def test_augmented_training_resumes_exactly_and_changes_the_updates(tmp_path, tiny_dir, corpus, adapter,
                                                                    field, value) -> None:
    """Jitter and mirroring are drawn per step from the seed, the distillation teacher from the split:
    interrupted and resumed equals uninterrupted; none is a no-op."""
    from safetensors.torch import load_file

    cfg = dataclasses.replace(TINY_CFG, record_column="record_v4", prompt=TRAIN_V4.prompt, **{field: value})
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    train(cfg, corpus, whole, base=tiny_dir, progress=False)
    train(cfg, corpus, parts, base=tiny_dir, progress=False, stop_after=4)
    assert train(cfg, corpus, parts, base=tiny_dir, progress=False).resumed_from == 3
    plain = tmp_path / "plain"
    train(dataclasses.replace(cfg, **{field: 0.0}), corpus, plain, base=tiny_dir, progress=False)
    a, b, c = (load_file(str(d / "adapter_model.safetensors")) for d in (whole, parts, plain))
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)
    assert max(float((a[k] - c[k]).abs().max()) for k in a) > 1e-4
    meta = json.loads((whole / "intentgate_adapter.json").read_text())
    assert meta["config"][field] == value and meta["config_hash"] == cfg.content_hash()
    assert ("teacher" in meta) == (field == "distill")
    if field == "distill":
        assert meta["teacher"]["kind"] == "gbm" and 0.0 <= meta["teacher"]["oof_accuracy"] <= 1.0
        card = json.loads((whole / "model_card.json").read_text())
        assert card["teacher"] == meta["teacher"]
        assert "0.5 × CE to a gbm teacher scored out of fold" in (whole / "README.md").read_text()
        from intentgate.training.train import export_checkpoint

        ex = export_checkpoint(parts / "checkpoints" / "step-000006", tmp_path / "ex", corpus, base=tiny_dir)
        ex_meta = json.loads((ex / "intentgate_adapter.json").read_text())
        assert {k: v for k, v in ex_meta["teacher"].items() if k != "fit_s"} == \
            {k: v for k, v in meta["teacher"].items() if k != "fit_s"}


def test_ema_adapter_is_the_average_and_resumes_exactly(tmp_path, tiny_dir, corpus) -> None:
    """With `TrainConfig.ema` the adapter holds the EMA, not the last step: recomputed from the raw
    checkpoints it matches; interrupted and resumed equals uninterrupted; an exported checkpoint holds
    the EMA too; a checkpoint whose EMA file is lost is a clear error."""
    from safetensors.torch import load_file

    from intentgate.training.train import EMA_FILE, CheckpointError, export_checkpoint

    cfg = dataclasses.replace(TINY_CFG, ema=0.6, max_steps=6, checkpoint_every=1)
    assert cfg.content_hash() != TINY_CFG.content_hash()
    assert dataclasses.replace(cfg, ema=0.0).content_hash() == dataclasses.replace(TINY_CFG, checkpoint_every=1
                                                                                   ).content_hash()
    whole, parts, plain = tmp_path / "whole", tmp_path / "parts", tmp_path / "plain"
    train(cfg, corpus, whole, base=tiny_dir, progress=False, eval_every=2, eval_windows=8)
    train(cfg, corpus, parts, base=tiny_dir, progress=False, stop_after=4)
    assert train(cfg, corpus, parts, base=tiny_dir, progress=False).resumed_from == 4
    train(dataclasses.replace(cfg, ema=0.0), corpus, plain, base=tiny_dir, progress=False)
    a, b, c = (load_file(str(d / "adapter_model.safetensors")) for d in (whole, parts, plain))
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)
    assert max(float((a[k] - c[k]).abs().max()) for k in a) > 1e-4  # the average is not the last step
    # the same average, recomputed from the raw weights of the kept step checkpoints (5 and 6)
    ck = whole / "checkpoints"
    e5 = load_file(str(ck / "step-000005" / EMA_FILE))
    raw6 = load_file(str(ck / "step-000006" / "adapter.safetensors"))
    e6 = load_file(str(ck / "step-000006" / EMA_FILE))
    d = min(0.6, 6 / 15)  # the 6th update (step index 5)
    for name, v in e6.items():
        raw = next(t for k, t in raw6.items() if k.replace(".weight", "") in name.replace(".default", ""))
        torch.testing.assert_close(v, d * e5[name] + (1 - d) * raw.float(), atol=1e-6, rtol=1e-5)
    ex = export_checkpoint(ck / "step-000006", tmp_path / "ex", corpus, base=tiny_dir)
    x = load_file(str(ex / "adapter_model.safetensors"))
    for k in a:
        torch.testing.assert_close(x[k], a[k], atol=1e-6, rtol=1e-5)
    assert (ck / "best" / EMA_FILE).is_file()
    rows = [json.loads(ln) for ln in (whole / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6] and {r["weights"] for r in rows} == {"ema"}
    (ck / "step-000006" / EMA_FILE).unlink()
    with pytest.raises(CheckpointError, match="corrupt"):
        export_checkpoint(ck / "step-000006", tmp_path / "ex2", corpus, base=tiny_dir)
    with pytest.raises(ValueError, match="ema"):
        TrainConfig(ema=1.0)


def test_distillation_teacher_is_out_of_fold(corpus) -> None:
    """`teacher_targets` scores every window by a gbm that never saw its scene: relabelling one scene
    leaves that scene's own targets unchanged and moves other scenes'; the targets are a temperature-scaled
    distribution, reproducible from the seed; a split without scenes is refused."""
    from intentgate.intent.classical import GBM_CONFIG, ClassicalIntentModel
    from intentgate.intent.splits import Split, group_folds, load_split
    from intentgate.training.distill import teacher_targets

    sp = load_split(corpus, "train", "record_v4")
    t = teacher_targets(sp, seed=3)
    np.testing.assert_allclose(t.probs.sum(axis=1), 1.0, atol=1e-9)
    assert t.folds == 5 and t.tau > 0 and 0.0 < t.accuracy <= 1.0
    np.testing.assert_array_equal(teacher_targets(sp, seed=3).probs, t.probs)
    keys = np.array(sp.scenes, dtype=object)
    held = group_folds(keys.tolist(), "scene", 5, 3)[0]
    test = np.isin(keys, held)
    m = ClassicalIntentModel.fit(sp.subset(np.flatnonzero(~test)).records, sp.labels[~test],
                                 dataclasses.replace(GBM_CONFIG, seed=3))
    from intentgate.intent.calibration import softmax

    np.testing.assert_allclose(t.probs[test], softmax(m.logits(sp.subset(np.flatnonzero(test)).records), t.tau),
                               atol=1e-9)
    one = held[0]
    y2 = sp.labels.copy()
    mine = keys == one
    y2[mine] = (y2[mine] + 1) % 5  # another label for every window of one scene
    t2 = teacher_targets(Split(sp.records, y2, sp.sources, sp.scenes), seed=3)
    # its own windows are scored by the same trees (only τ, fitted on the pooled labels, moves)
    np.testing.assert_allclose(np.log(t2.probs[mine]) * t2.tau - np.log(t.probs[mine]) * t.tau
                               - (np.log(t2.probs[mine]) * t2.tau - np.log(t.probs[mine]) * t.tau)[:, :1], 0.0,
                               atol=1e-6)
    assert np.abs(t2.probs[~test] - t.probs[~test]).max() > 1e-3  # the folds that trained on it change
    with pytest.raises(ValueError, match="scenes"):
        teacher_targets(Split(sp.records, sp.labels, sp.sources), seed=0)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="distill"):
            TrainConfig(distill=bad)


def test_ensemble_teacher_is_the_geometric_mean_of_its_out_of_fold_members(corpus) -> None:
    """``teacher="gbm+logreg"``: every window's target is softmax at one τ of the mean log-probability of
    a gbm and a logistic regression both fitted without its scene fold; the summary names the kind and
    each member's own out-of-fold accuracy; the field counts in the config hash only off its default and
    is refused where it would do nothing."""
    from intentgate.intent.calibration import softmax
    from intentgate.intent.classical import GBM_CONFIG, ClassicalConfig, ClassicalIntentModel, log_softmax
    from intentgate.intent.splits import group_folds, load_split
    from intentgate.training.distill import teacher_targets

    sp = load_split(corpus, "train", "record_v4")
    t = teacher_targets(sp, seed=3, kind="gbm+logreg")
    g = teacher_targets(sp, seed=3)
    assert t.kind == "gbm+logreg" and t.folds == 5 and t.tau > 0
    assert set(t.summary()["member_oof_accuracy"]) == {"gbm", "logreg"} and "member_oof_accuracy" not in g.summary()
    assert t.summary()["member_oof_accuracy"]["gbm"] == pytest.approx(g.accuracy, abs=1e-4)
    keys = np.array(sp.scenes, dtype=object)
    test = np.isin(keys, group_folds(keys.tolist(), "scene", 5, 3)[2])
    rest, held = sp.subset(np.flatnonzero(~test)), sp.subset(np.flatnonzero(test))
    gbm = dataclasses.replace(GBM_CONFIG, seed=3)
    zg = ClassicalIntentModel.fit(rest.records, rest.labels, gbm).logits(held.records)
    zl = ClassicalIntentModel.fit(rest.records, rest.labels, ClassicalConfig(seed=3)).logits(held.records)
    want = softmax(0.5 * (log_softmax(zg) + log_softmax(zl)), t.tau)
    np.testing.assert_allclose(t.probs[test], want, atol=1e-9)
    assert np.abs(t.probs - g.probs).max() > 1e-2  # the logistic member moves the targets
    with pytest.raises(ValueError, match="teacher"):
        teacher_targets(sp, seed=3, kind="knn")
    with pytest.raises(ValueError, match="teacher"):
        TrainConfig(teacher="knn", distill=0.5)
    with pytest.raises(ValueError, match="no effect"):
        TrainConfig(teacher="gbm+logreg")
    base = TrainConfig(distill=0.9)
    assert dataclasses.replace(base, teacher="gbm").content_hash() == base.content_hash()
    assert dataclasses.replace(base, teacher="gbm+logreg").content_hash() != base.content_hash()
    assert TrainConfig.from_dict(base.to_dict()).content_hash() == base.content_hash()


def test_relabel_scores_augmented_records_with_the_fold_models_that_never_saw_their_window(
        tmp_path, tiny_dir, corpus, monkeypatch) -> None:
    """``relabel``: `Teacher.targets_for` gives the split's own records exactly their out-of-fold targets,
    and a jittered copy of a window the softmax at the teacher's τ of the blend of the members refitted
    without that window's fold; training with it hands the loss the teacher's view of the jittered records
    actually shown (not the original windows' targets), which changes the adapter; the field is refused
    where it would do nothing and counts in the hash only when on."""
    from safetensors.torch import load_file

    from intentgate.intent.calibration import softmax
    from intentgate.intent.classical import GBM_CONFIG, ClassicalConfig, ClassicalIntentModel, log_softmax
    from intentgate.intent.splits import group_folds, load_split
    from intentgate.serialize import jitter_record
    from intentgate.training.distill import Teacher, teacher_targets

    sp = load_split(corpus, "train", "record_v4")
    t = teacher_targets(sp, seed=3, kind="gbm+logreg")
    idx = np.arange(len(sp.records))
    np.testing.assert_array_equal(t.targets_for(sp.records, idx), t.probs)
    keys = np.array(sp.scenes, dtype=object)
    test = np.isin(keys, group_folds(keys.tolist(), "scene", 5, 3)[1])
    rest = sp.subset(np.flatnonzero(~test))
    rng = np.random.default_rng(0)
    win = np.flatnonzero(test)[:6]
    recs = [jitter_record(sp.records[i], 2.0, rng) for i in win]
    assert recs != [sp.records[i] for i in win]
    zg = ClassicalIntentModel.fit(rest.records, rest.labels, dataclasses.replace(GBM_CONFIG, seed=3)).logits(recs)
    zl = ClassicalIntentModel.fit(rest.records, rest.labels, ClassicalConfig(seed=3)).logits(recs)
    np.testing.assert_allclose(t.targets_for(recs, win), softmax(0.5 * (log_softmax(zg) + log_softmax(zl)), t.tau),
                               atol=1e-9)
    assert np.abs(t.targets_for(recs, win) - t.probs[win]).max() > 1e-4  # the jittered copies are rescored
    with pytest.raises(ValueError, match="indices"):
        t.targets_for(recs, win[:2])
    with pytest.raises(ValueError, match="fold models"):
        Teacher(t.probs, t.tau, t.accuracy, t.nll, t.folds, t.seconds).targets_for(recs, win)
    # in training: every step's kd targets are the teacher's scores of that step's jittered records
    seen: list[tuple[list[str], np.ndarray]] = []
    real = Teacher.targets_for

    def spy(self, records, ix):
        seen.append((list(records), np.asarray(ix).copy()))
        return real(self, records, ix)

    monkeypatch.setattr(Teacher, "targets_for", spy)
    cfg = dataclasses.replace(TINY_CFG, record_column="record_v4", max_steps=3, jitter=2.0, distill=0.9,
                              teacher="gbm+logreg")
    train(dataclasses.replace(cfg, relabel=True), corpus, tmp_path / "rl", base=tiny_dir, progress=False)
    assert len(seen) == 3
    full = load_split(corpus, "train", "record_v4")
    for records, ix in seen:
        assert len(records) == len(ix) == cfg.batch_size
        assert records != [full.records[i] for i in ix]  # jittered, not the stored records
    assert "rescored by the teacher's fold models" in (tmp_path / "rl" / "README.md").read_text()
    train(cfg, corpus, tmp_path / "plain", base=tiny_dir, progress=False)
    assert "rescored" not in (tmp_path / "plain" / "README.md").read_text()
    assert len(seen) == 3  # without relabel the stored targets pass to the jittered records
    a, b = (load_file(str(tmp_path / d / "adapter_model.safetensors")) for d in ("rl", "plain"))
    assert max(float((a[k] - b[k]).abs().max()) for k in a) > 1e-6
    for bad in ({"relabel": True}, {"relabel": True, "distill": 0.9}, {"relabel": True, "jitter": 1.0}):
        with pytest.raises(ValueError, match="relabel"):
            dataclasses.replace(cfg, **{"distill": 0.0, "jitter": 0.0, "teacher": "gbm"} | bad)
    assert dataclasses.replace(cfg, relabel=False).content_hash() == cfg.content_hash()
    assert dataclasses.replace(cfg, relabel=True).content_hash() != cfg.content_hash()


def test_every_shipped_adapter_names_a_configuration_that_hashes_to_its_hash() -> None:
    """Each adapter under ``intentgate/adapters`` is frozen: its recorded config hashes to the recorded
    hash (fields added later count only off their defaults), its card names the data and licences, its
    τ per runtime is positive, and it names a teacher exactly when it was distilled."""
    import intentgate
    from intentgate.intent.lm import read_adapter_meta

    root = Path(intentgate.__file__).resolve().parent / "adapters"
    found = sorted(p.parent for p in root.glob("*/intentgate_adapter.json"))
    assert {p.name for p in found} == {"default"}  # the default and the classical model (no LM card) ship
    for d in found:
        meta = read_adapter_meta(d)
        cfg = TrainConfig.from_dict(meta["config"])
        assert cfg.content_hash() == meta["config_hash"], d.name
        assert meta["corpus_hash"] and meta["tau"] > 0 and all(t > 0 for t in meta.get("tau_by_runtime", {}).values())
        card = json.loads((d / "model_card.json").read_text())
        assert card["config_hash"] == meta["config_hash"] and card["data_sources"], d.name
        assert all(v["licence"] for v in card["data_sources"].values())
        assert ("teacher" in meta) == bool(cfg.distill), d.name


def test_early_stopping_watches_held_out_train_scenes(tmp_path, tiny_dir, corpus) -> None:
    """`TrainConfig.holdout_scenes`: whole train scenes leave training and are evaluated; the adapter is the
    held-out-best checkpoint (not the last step), training stops after `patience` evaluations without
    improvement, the val split is never read, a resumed run keeps its patience count, and the fields hash."""
    from safetensors.torch import load_file

    from intentgate.intent.splits import holdout_partition, load_split

    sp = load_split(corpus, "train", TINY_CFG.record_column)
    tr, he, scenes = holdout_partition(sp, 0.3, TINY_CFG.seed)
    assert scenes and len(tr) and len(he) and set(np.array(sp.scenes)[he]) == set(scenes)
    assert not set(np.array(sp.scenes)[tr]) & set(scenes)  # whole scenes
    np.testing.assert_array_equal(holdout_partition(sp, 0.3, TINY_CFG.seed)[1], he)
    # a huge learning rate: the held-out loss rises after the first evaluations, so patience stops the run
    cfg = dataclasses.replace(TINY_CFG, max_steps=40, checkpoint_every=1, learning_rate=0.5, holdout_scenes=0.3,
                              holdout_every=2, holdout_windows=8, patience=2)
    assert cfg.content_hash() != dataclasses.replace(cfg, holdout_scenes=0.0, patience=0).content_hash()
    assert dataclasses.replace(cfg, holdout_scenes=0.0, patience=0, holdout_every=100, holdout_windows=600
                               ).content_hash() == dataclasses.replace(TINY_CFG, max_steps=40, checkpoint_every=1,
                                                                       learning_rate=0.5).content_hash()
    out = tmp_path / "es"
    res = train(cfg, corpus, out, base=tiny_dir, progress=False)
    rows = [json.loads(ln) for ln in (out / "train_log.jsonl").read_text().splitlines()]
    losses = [r["val_loss"] for r in rows]
    best = int(np.argmin(losses))
    assert res.complete and res.steps < cfg.max_steps and len(rows) == best + 1 + cfg.patience
    assert all(r["eval_set"].startswith("holdout") for r in rows)
    meta = json.loads((out / "intentgate_adapter.json").read_text())
    es = meta["early_stop"]
    assert es["stopped_early"] and es["best_step"] == rows[best]["step"] and es["held_out_scene_ids"] == scenes
    assert meta["train_windows"] == len(tr)
    ad = load_file(str(out / "adapter_model.safetensors"))
    ck = load_file(str(out / "checkpoints" / "best" / "adapter.safetensors"))
    last = load_file(str(sorted((out / "checkpoints").glob("step-*"))[-1] / "adapter.safetensors"))
    key = lambda k: k.replace(".default", "")  # noqa: E731
    ck, last = {key(k): v for k, v in ck.items()}, {key(k): v for k, v in last.items()}
    for k, v in ad.items():
        torch.testing.assert_close(v, ck[key(k)])
    assert any(float((v - last[key(k)]).abs().max()) > 1e-6 for k, v in ad.items())
    assert "Early stopping" in (out / "README.md").read_text()
    # a rerun finds its patience spent: it stops at once, no new step
    again = train(cfg, corpus, out, base=tiny_dir, progress=False)
    assert again.complete and again.steps == res.steps
    with pytest.raises(ValueError, match="patience needs holdout_scenes"):
        TrainConfig(patience=2)
    with pytest.raises(ValueError, match="holdout_scenes"):
        TrainConfig(holdout_scenes=0.9)
