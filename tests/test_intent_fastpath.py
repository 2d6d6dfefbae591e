"""ONNX Runtime fast path of the LM intent module on the tiny random Llama (export, cache, int8, fallback)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("peft")
pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from intentgate.intent.lm import LMIntentModel, LMOptions  # noqa: E402
from test_intent_lm import corpus, tiny_dir, tokenizer  # noqa: E402, F401
from test_intent_v3 import _cycle_v3, adapter_v3  # noqa: E402, F401

TORCH = LMOptions(dtype="float32", threads=2, runtime="torch")
ORT = dataclasses.replace(TORCH, runtime="ort")
INT8 = dataclasses.replace(TORCH, runtime="ort-int8")


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("INTENTGATE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_export_decoder_matches_the_hf_model(adapter_v3, tiny_dir, tokenizer) -> None:  # noqa: F811
    from intentgate.intent.fastpath import build_export_decoder, empty_past
    from intentgate.intent.lm import encode_prefix, encode_records

    m = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=TORCH)
    dec = build_export_decoder(m.model, m.tokens.ids)
    recs = _cycle_v3(3)
    ids = [encode_prefix(m.tokenizer, m.prompt) + e for e in encode_records(m.tokenizer, recs, m.prompt)]
    z_ref = m.logits_naive(recs)
    for i, seq in enumerate(ids):
        e = torch.from_numpy(empty_past(dec))
        z, k, v = dec(torch.tensor([seq]), e, e.clone())
        np.testing.assert_allclose(z[0, -1].numpy(), z_ref[i], atol=1e-4)  # fp32
        assert k.shape == (dec.n_layers, 1, dec.n_kv, len(seq), dec.head_dim)


def test_ort_fp32_equals_torch_and_int8_is_close(cache, adapter_v3, tiny_dir) -> None:  # noqa: F811
    ref = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=TORCH)
    fast = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=ORT)
    assert fast.runtime == "ort" and fast.fallback_reason is None
    assert fast.onnx_path.is_relative_to(cache / "onnx")
    for n in (1, 2, 4):
        recs = _cycle_v3(n)
        np.testing.assert_allclose(fast.logits(recs), ref.logits(recs), atol=1e-4)  # fp32, shared ego prefix
    assert fast.logits([]).shape == (0, 5)
    q = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=INT8)
    assert q.runtime == "ort-int8"
    recs = _cycle_v3(4)
    zq, zr = q.logits(recs), ref.logits(recs)
    assert np.abs(zq - zr).max() < 0.1 * (np.abs(zr).max() + 1e-3) + 0.05  # int8 weights: close, not equal
    auto = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=dataclasses.replace(TORCH, runtime="auto"))
    assert auto.runtime == "ort-int8"


def test_int8_logits_of_a_record_do_not_depend_on_its_batch(cache, adapter_v3, tiny_dir) -> None:  # noqa: F811
    """Per-token activation scales: an agent scored beside others gets the logits it gets alone (the
    quantize_dynamic graph shared one scale over the whole batch, so its neighbours moved them)."""
    q = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=INT8)
    assert q.runtime == "ort-int8"
    recs = _cycle_v3(4)
    alone = np.concatenate([q.logits([r]) for r in recs])
    np.testing.assert_array_equal(q.logits(recs), alone)  # bit for bit: the canonical shapes (_logits_ort)
    np.testing.assert_array_equal(q.logits(recs[::-1])[::-1], alone)
    # a lockstep batch: several cycles (other ego blocks, other lengths) mixed, 64 records in all
    from intentgate.config import SerializerConfig
    from intentgate.serialize import serialize
    from intentgate.types import AgentDescriptor, EgoState

    mixed = [serialize(AgentDescriptor(str(i), 3.0 + 7 * i, 0.4 * i - 2.0, 1.5 - 0.3 * i, 2.0 * i, "left", i % 3 == 0,
                                       "pre"), EgoState(v, off, 0.1), "closes_gap", SerializerConfig(version=3))
             for v, off in ((14.2, -0.12), (3.1, 0.4), (27.9, -1.5), (9.0, 0.0)) for i in range(12)]
    mixed += [r for n in (1, 3, 6) for r in _cycle_v3(n)]
    rng = np.random.default_rng(0).permutation(len(mixed))
    z = np.empty((len(mixed), 5))
    z[rng] = q.logits([mixed[i] for i in rng])
    np.testing.assert_array_equal(z, np.concatenate([q.logits([r]) for r in mixed]))
    assert 0 < q.ego_split(q.tokenizer(q.adapt_records(recs[:1])[0])["input_ids"]) < 20


def test_int8_mode_follows_the_adapter(cache, adapter_v3, tiny_dir, tmp_path) -> None:  # noqa: F811
    """New adapters run per-token int8; one whose metadata names no mode keeps per-call, the mode its τ was
    fitted under; the two graphs are cached apart."""
    import json
    import shutil

    new = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=INT8)
    assert new.int8_activations == "per_token"
    old = tmp_path / "legacy"
    shutil.copytree(adapter_v3, old)
    meta = json.loads((old / "intentgate_adapter.json").read_text())
    del meta["int8_activations"]
    (old / "intentgate_adapter.json").write_text(json.dumps(meta))
    legacy = LMIntentModel(adapter=old, base=tiny_dir, options=INT8)
    assert legacy.int8_activations == "per_call" and legacy.onnx_path != new.onnx_path
    assert json.loads((legacy.onnx_path.parent / "export.json").read_text())["int8_activations"] == "per_call"
    recs = _cycle_v3(3)
    assert np.abs(legacy.logits(recs) - new.logits(recs)).max() < 0.5  # both int8 of the same weights
    meta["int8_activations"] = "int4-please"  # damaged metadata: a clear reason, the torch path, no crash
    (old / "intentgate_adapter.json").write_text(json.dumps(meta))
    bad = LMIntentModel(adapter=old, base=tiny_dir, options=INT8)
    assert bad.runtime == "torch" and "int8 activations must be one of" in bad.fallback_reason
    np.testing.assert_allclose(bad.logits(recs), LMIntentModel(adapter=old, base=tiny_dir, options=TORCH).logits(recs),
                               atol=1e-5)


def test_per_token_quantizer_matches_a_numpy_reference(tmp_path) -> None:
    """One MatMul through quantize_per_token equals the same arithmetic in numpy, and tracks fp32."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from intentgate.intent.fastpath import INT8_WEIGHT_MAX, ONNX_OPSET, quantize_per_token

    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.05, (24, 10)).astype(np.float32)
    graph = helper.make_graph([helper.make_node("MatMul", ["x", "w"], ["y"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", "s", 24])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", "s", 10])],
                              [numpy_helper.from_array(w, "w")])
    src, dst = tmp_path / "m.onnx", tmp_path / "m.int8.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)]), str(src))
    assert quantize_per_token(src, dst) == 1
    x = rng.normal(0, 1, (3, 5, 24)).astype(np.float32)
    x[1, 2] *= 50  # an outlier token: it must not coarsen the others
    y = ort.InferenceSession(str(dst), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    s = np.abs(x).max(-1, keepdims=True) / 127 + 1e-12
    xq = np.clip(np.rint(x / s), -127, 127)  # round half to even, as QuantizeLinear
    ws = np.abs(w).max(0) / INT8_WEIGHT_MAX
    wq = np.clip(np.rint(w / ws), -INT8_WEIGHT_MAX, INT8_WEIGHT_MAX)
    np.testing.assert_allclose(y, (xq @ wq) * s * ws, rtol=1e-5, atol=1e-5)
    def rel(yq: np.ndarray) -> np.ndarray:
        return np.abs(yq - x @ w).max(-1) / np.abs(x @ w).max(-1)

    shared = np.abs(x).max() / 127  # one scale for the whole batch, as quantize_dynamic took
    per_batch = (np.clip(np.rint(x / shared), -127, 127) @ wq) * shared * ws
    others = np.ones((3, 5), bool)
    others[1, 2] = False
    assert rel(y).max() < 0.03 and rel(per_batch)[others].mean() > 5 * rel(y)[others].mean()
    from intentgate.intent.fastpath import ExportError

    nothing = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                                [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2])],
                                [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2])])
    onnx.save(helper.make_model(nothing, opset_imports=[helper.make_opsetid("", ONNX_OPSET)]), str(src))
    with pytest.raises(ExportError, match="no MatMul"):
        quantize_per_token(src, dst)


def test_export_is_cached_and_keyed_by_the_adapter(cache, adapter_v3, tiny_dir, tmp_path) -> None:  # noqa: F811
    import shutil

    a = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=ORT)
    stamp = (a.onnx_path.parent / "export.json").stat().st_mtime_ns
    b = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=ORT)
    assert b.onnx_path == a.onnx_path and (a.onnx_path.parent / "export.json").stat().st_mtime_ns == stamp
    other = tmp_path / "tiny-v3"
    shutil.copytree(adapter_v3, other)
    from safetensors.torch import load_file, save_file

    w = load_file(str(other / "adapter_model.safetensors"))
    save_file({k: v + 0.01 for k, v in w.items()}, str(other / "adapter_model.safetensors"))
    c = LMIntentModel(adapter=other, base=tiny_dir, options=ORT)
    assert c.onnx_path != a.onnx_path


def test_export_failure_falls_back_to_torch_with_a_reason(cache, adapter_v3, tiny_dir,  # noqa: F811
                                                          monkeypatch, capsys) -> None:
    from intentgate.intent import fastpath

    def broken(*a, **k):
        raise fastpath.ExportError("simulated exporter failure")

    monkeypatch.setattr(fastpath, "export_onnx", broken)
    m = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=dataclasses.replace(TORCH, runtime="auto"))
    assert m.runtime == "torch" and "simulated exporter failure" in m.fallback_reason
    assert "simulated exporter failure" in capsys.readouterr().err
    assert m.describe()["fallback_reason"] == m.fallback_reason
    assert m.logits(_cycle_v3(2)).shape == (2, 5)


def test_truncated_base_trains_loads_and_exports(cache, tmp_path, tiny_dir, corpus) -> None:  # noqa: F811
    """An adapter trained on the bottom N layers runs on those only, in torch and in the ONNX export."""
    from intentgate.intent.lm import read_adapter_meta
    from intentgate.training.train import train
    from test_intent_v3 import TINY_V3

    cfg = dataclasses.replace(TINY_V3, base_layers=1, max_steps=3)
    assert cfg.content_hash() != TINY_V3.content_hash()  # a truncated adapter is another configuration
    assert dataclasses.replace(TINY_V3, base_layers=0).content_hash() == TINY_V3.content_hash()  # old hashes kept
    out = tmp_path / "trunc"
    train(cfg, corpus, out, base=tiny_dir, progress=False)
    assert read_adapter_meta(out)["config"]["base_layers"] == 1
    ref = LMIntentModel(adapter=out, base=tiny_dir, options=TORCH)
    assert len(ref.model.model.layers) == 1 and ref.model.config.num_hidden_layers == 1
    fast = LMIntentModel(adapter=out, base=tiny_dir, options=ORT)
    assert fast.runtime == "ort"
    recs = _cycle_v3(3)
    np.testing.assert_allclose(fast.logits(recs), ref.logits(recs), atol=1e-4)
    np.testing.assert_allclose(ref.logits(recs), ref.logits_naive(recs), atol=1e-4)
    with pytest.raises(ValueError, match="base_layers"):
        dataclasses.replace(TINY_V3, base_layers=1, lora_layers=2)


def test_long_calls_are_scored_in_bounded_chunks(cache, adapter_v3, tiny_dir) -> None:  # noqa: F811
    """A corpus-sized call runs max_batch records per forward and gives the same logits as one batch."""
    recs = _cycle_v3(4) + _cycle_v3(3)
    for opt in (TORCH, ORT):
        whole = LMIntentModel(adapter=adapter_v3, base=tiny_dir, options=opt).logits(recs)
        chunked = LMIntentModel(adapter=adapter_v3, base=tiny_dir,
                                options=dataclasses.replace(opt, max_batch=2)).logits(recs)
        assert chunked.shape == (7, 5)
        np.testing.assert_allclose(chunked, whole, atol=1e-4)
    with pytest.raises(ValueError, match="max_batch"):
        LMOptions(max_batch=0)
