"""LM intent module on serializer v3 records: training, re-encoding, shared prefix, refusals (tiny model)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("peft")

from intentgate.config import SerializerConfig  # noqa: E402
from intentgate.intent.lm import AdapterError, ContextLengthError, LMIntentModel  # noqa: E402
from intentgate.intent.lmconfig import TRAIN_V3, PromptConfig  # noqa: E402
from intentgate.intent.splits import load_split  # noqa: E402
from intentgate.serialize import reencode, serialize  # noqa: E402
from intentgate.training.train import (  # noqa: E402
    CheckpointError,
    best_checkpoint,
    export_checkpoint,
    latest_checkpoint,
    train,
)
from intentgate.types import AgentDescriptor, EgoState  # noqa: E402
from test_intent_lm import FP32, corpus, tiny_dir, tokenizer  # noqa: E402, F401
from test_intent_synth import make_corpus  # noqa: E402

TINY_V3 = dataclasses.replace(TRAIN_V3, base="tiny-llama", max_steps=6, batch_size=8, checkpoint_every=3,
                              warmup_steps=2, learning_rate=3e-3, autocast_bf16=False)


@pytest.fixture(scope="module")
def adapter_v3(tmp_path_factory, tiny_dir, corpus) -> Path:  # noqa: F811
    out = tmp_path_factory.mktemp("adapters") / "tiny-v3"
    train(TINY_V3, corpus, out, base=tiny_dir, progress=False, eval_every=3)
    return out


def _cycle_v3(n: int) -> list[str]:
    ego = EgoState(14.2, -0.12, 0.05)
    lanes = ("ego", "left", "right", "oncoming")
    return [serialize(AgentDescriptor(str(i), 5.0 + 9 * i, (-1) ** i * 1.7 * i, 2.5 - i, 3.0 * i, lanes[i % 4],
                                      False, "pre"), ego, "closes_gap", SerializerConfig(version=3))
            for i in range(n)]


def test_v3_split_is_the_v2_column_reencoded(corpus) -> None:  # noqa: F811
    v2, v3 = load_split(corpus, "val", "record_v2"), load_split(corpus, "val", "record_v3")
    assert v3.records == tuple(reencode(r, 3) for r in v2.records) and np.array_equal(v2.labels, v3.labels)
    assert v3.scenes and len(v3.scenes) == len(v3.records)
    with pytest.raises(ValueError, match="unknown record column"):
        load_split(corpus, "val", "record_v9")


def test_v3_adapter_metadata_log_and_best_checkpoint(adapter_v3) -> None:
    meta = json.loads((adapter_v3 / "intentgate_adapter.json").read_text())
    assert meta["serializer"]["version"] == 3 and meta["serializer_hash"] == SerializerConfig(version=3).content_hash()
    assert meta["prompt"]["cue"] == TRAIN_V3.prompt.cue
    rows = [json.loads(x) for x in (adapter_v3 / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [3, 6]
    assert all(np.isfinite(r["val_loss"]) and 0 <= r["val_accuracy"] <= 1 for r in rows)
    best = best_checkpoint(adapter_v3)
    assert best.name == "best"
    state = json.loads((best / "state.json").read_text())
    assert state["val_loss"] == pytest.approx(min(r["val_loss"] for r in rows))


def test_shared_prefix_equals_full_prompt_on_v3(adapter_v3, tiny_dir) -> None:  # noqa: F811
    """Instruction (cached) + ego block once per cycle + batched suffixes = one full forward per agent."""
    m = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=FP32)
    recs = _cycle_v3(4)
    z = m.logits(recs)
    np.testing.assert_allclose(z, m.logits_naive(recs), atol=1e-4)  # fp32 tolerance 1e-4
    h_shared = m.hidden_at_answer(recs, share_prefix=True)
    h_plain = m.hidden_at_answer(recs, share_prefix=False)
    np.testing.assert_allclose(h_shared.numpy(), h_plain.numpy(), atol=1e-4)


def test_v1_records_are_reencoded_or_refused(adapter_v3, tiny_dir) -> None:  # noqa: F811
    m = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=FP32)
    v3 = _cycle_v3(3)
    v1 = [reencode(r, 1) for r in v3]
    np.testing.assert_allclose(m.logits(v1), m.logits(v3), atol=1e-6)
    assert m.reencoded == 3
    strict = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=dataclasses.replace(FP32, reencode=False))
    h1, h3 = SerializerConfig(version=1).content_hash(), SerializerConfig(version=3).content_hash()
    with pytest.raises(AdapterError, match=f"{h1}.*{h3}"):
        strict.logits(v1)
    assert strict.logits(v3).shape == (3, 5)


def test_serializer_or_prompt_mismatch_is_refused(tmp_path, adapter_v3, tiny_dir) -> None:  # noqa: F811
    edited = tmp_path / "edited"
    shutil.copytree(adapter_v3, edited)
    meta = json.loads((edited / "intentgate_adapter.json").read_text())
    meta["serializer_hash"] = "0123456789ab"
    (edited / "intentgate_adapter.json").write_text(json.dumps(meta))
    with pytest.raises(AdapterError, match=f"0123456789ab.*{SerializerConfig(version=3).content_hash()}"):
        LMIntentModel(adapter=edited, base=tiny_dir, options=FP32)
    other = PromptConfig()
    with pytest.raises(AdapterError, match=f"{TRAIN_V3.prompt.content_hash()}.*{other.content_hash()}"):
        LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=FP32, prompt=other)


def test_base_named_differently_is_refused(tmp_path, adapter_v3, tiny_dir) -> None:  # noqa: F811
    renamed = tmp_path / "some-other-model"
    shutil.copytree(tiny_dir, renamed)
    with pytest.raises(AdapterError, match="names another model"):
        LMIntentModel(adapter=adapter_v3, base=renamed, options=FP32)


def test_record_longer_than_context_is_refused(adapter_v3, tiny_dir) -> None:  # noqa: F811
    m = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=dataclasses.replace(FP32, reencode=False))
    long = _cycle_v3(1)[0].replace(" | ", " | " + "1" * 80 + " ", 1)
    with pytest.raises(ContextLengthError, match="max_record_tokens=64"):
        m.logits([long])


def test_checkpoint_from_another_corpus_is_refused(tmp_path, tiny_dir, corpus) -> None:  # noqa: F811
    from intentgate.intent.splits import corpus_hash

    run = tmp_path / "run"
    train(TINY_V3, corpus, run, base=tiny_dir, progress=False, stop_after=3)
    other = make_corpus(tmp_path / "other", seed=1)
    msg = f"{corpus_hash(corpus)}.*{corpus_hash(other)}"
    with pytest.raises(CheckpointError, match=msg):
        train(TINY_V3, other, run, base=tiny_dir, progress=False)
    with pytest.raises(CheckpointError, match=msg):
        export_checkpoint(latest_checkpoint(run), tmp_path / "x", other, base=tiny_dir)
    out = export_checkpoint(latest_checkpoint(run), tmp_path / "ok", corpus, base=tiny_dir)
    assert json.loads((out / "intentgate_adapter.json").read_text())["steps_done"] == 3


def test_checkpoint_resumes_and_exports_on_a_rebuild_with_the_same_data(tmp_path, tiny_dir, corpus) -> None:  # noqa: F811
    from intentgate.intent.splits import corpus_hash, data_hash
    from test_intent_synth import rebuilt_corpus

    run = tmp_path / "run"
    train(TINY_V3, corpus, run, base=tiny_dir, progress=False, stop_after=3)
    same = rebuilt_corpus(corpus, tmp_path / "same")  # other bytes, the windows TINY_V3 reads unchanged
    out = export_checkpoint(latest_checkpoint(run), tmp_path / "x", same, base=tiny_dir)
    meta = json.loads((out / "intentgate_adapter.json").read_text())
    assert meta["corpus_hash"] == corpus_hash(same) and meta["data_hash"] == data_hash(corpus, "record_v3")
    assert json.loads((out / "model_card.json").read_text())["data_hash"] == meta["data_hash"]
    assert f"data hash: `{meta['data_hash']}`" in (out / "README.md").read_text()
    res = train(TINY_V3, same, run, base=tiny_dir, progress=False)  # its later checkpoints name ``same``
    assert res.resumed_from == 3 and res.steps == TINY_V3.max_steps
    other = rebuilt_corpus(corpus, tmp_path / "other", relabel=0)  # one label differs: refused, hashes named
    with pytest.raises(CheckpointError, match=f"{corpus_hash(same)}.*{corpus_hash(other)}.*data "
                                              f"{data_hash(corpus, 'record_v3')}.*{data_hash(other, 'record_v3')}"):
        train(TINY_V3, other, run, base=tiny_dir, progress=False)


def test_training_prefix_sharing_gives_the_same_loss_and_gradients(tokenizer) -> None:  # noqa: F811
    from intentgate.intent.lm import encode_prefix, encode_records, label_token_ids
    from intentgate.training.train import answer_logits, build_lora_model
    from test_intent_lm import _tiny

    pm, tok, _, _ = build_lora_model(TINY_V3, model=_tiny(tokenizer), tokenizer=tokenizer)
    pm.eval()  # no dropout: both paths see the same function
    enc = encode_records(tok, _cycle_v3(4), TINY_V3.prompt)
    pre, ids = encode_prefix(tok, TINY_V3.prompt), label_token_ids(tok, TINY_V3.prompt).ids
    y = torch.tensor([0, 1, 3, 4])
    grads = []
    for share in (True, False):
        pm.zero_grad()
        z = answer_logits(pm, pre, enc, ids, 0, share_prefix=share)
        torch.nn.functional.cross_entropy(z, y).backward()
        grads.append({n: p.grad.clone() for n, p in pm.named_parameters() if p.requires_grad})
        grads[-1]["z"] = z.detach()
    for k in grads[0]:
        torch.testing.assert_close(grads[0][k], grads[1][k], atol=1e-5, rtol=1e-4)  # fp32
