"""Fast CPU inference of the LM intent module: merged LoRA → ONNX (cached) → int8 weights → ONNX Runtime.

At first load the merged model (base + LoRA folded into the weights) is rewritten as `ExportDecoder`, a
plain-tensor Llama decoder whose inputs are the new token ids and the stacked KV cache of everything
before them, and whose outputs are the five label-token logits at every new position and the updated
KV cache. It is exported once with ``torch.onnx.export`` and its MatMuls rewritten to int8 by
`quantize_per_token` (or, for adapters calibrated before it, ``quantize_dynamic``: `INT8_ACTIVATIONS`);
both files are cached beside the dequantized base under
``cache_dir()/onnx/<key>``, where the key hashes the base weights, the adapter weights, the label token
ids and `EXPORT_VERSION` (never committed; a half-written export is never used).

One cycle then costs two graph runs (`lm.LMIntentModel._logits_ort`): the cycle's ego block (every record's
tokens up to the ``|`` that ends it) on top of the cached instruction prefix, batch 1; then the agents'
remainders on top of that cache, each right-padded to a multiple of `lm.CANON_PAD` tokens of its own length,
batched by padded width. Right padding needs no attention mask: a causal query never sees the pads after it.
Because every shape a record meets depends on that record alone, its logits are bit for bit the same alone, in
its cycle or in a lockstep batch of many cycles (whose distinct ego blocks run batched by length, each remainder
on its own block's cache).

>>> export_key({"a": "1"}) == export_key({"a": "1"})
True
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: Bumped whenever `ExportDecoder` or the export settings change (part of the cache key).
#: 2: the int8 activation mode (`INT8_ACTIVATIONS`) is chosen per adapter.
EXPORT_VERSION = 2
#: How the int8 graph scales activations: ``per_token`` (`quantize_per_token`) or ``per_call``
#: (``quantize_dynamic``: one scale per MatMul call, shared by every record of a batch).
INT8_ACTIVATIONS: tuple[str, ...] = ("per_token", "per_call")
#: The mode of adapters written from now on (`intentgate.training.train.write_adapter`).
DEFAULT_INT8_ACTIVATIONS = "per_token"
#: The mode of an adapter whose metadata names none: it was calibrated (τ of ``ort-int8``) under it.
LEGACY_INT8_ACTIVATIONS = "per_call"
ONNX_OPSET = 17
#: Opset of the int8 graph (blocked ``QuantizeLinear``: one activation scale per token).
INT8_OPSET = 21
#: Largest |weight| code of the int8 MatMuls: 7 bits, so that u8 × s8 pair sums fit the int16 of the
#: AVX2 / AVX-512 u8s8 kernels without saturating (2 · 255 · 63 < 2¹⁵).
INT8_WEIGHT_MAX = 63
#: Runtimes of `LMOptions.runtime`.
RUNTIMES: tuple[str, ...] = ("auto", "torch", "ort", "ort-int8")


class ExportError(RuntimeError):
    """The model cannot take the ONNX path (architecture, missing package, export or check failure)."""


def export_key(parts: dict[str, str]) -> str:
    """16-hex SHA-256 of the identity parts of an export (base, adapter, label ids, version)."""
    blob = json.dumps(parts | {"export_version": str(EXPORT_VERSION)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def file_digest(paths: Sequence[Path]) -> str:
    """12-hex SHA-256 over the bytes of ``paths`` (in order)."""
    h = hashlib.sha256()
    for p in paths:
        with Path(p).open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:12]


def _rope(config: Any) -> float:
    rp = getattr(config, "rope_parameters", None) or getattr(config, "rope_scaling", None) or {}
    kind = rp.get("rope_type", rp.get("type", "default")) if isinstance(rp, dict) else "default"
    if kind != "default":
        raise ExportError(f"rope type {kind!r} is not supported by the ONNX path")
    theta = rp.get("rope_theta") if isinstance(rp, dict) else None
    return float(theta if theta is not None else getattr(config, "rope_theta", 10000.0))


def check_exportable(model: Any) -> None:
    """Raise `ExportError` unless ``model`` is a bias-free Llama decoder `ExportDecoder` reproduces."""
    cfg = model.config
    if cfg.model_type != "llama":
        raise ExportError(f"model type {cfg.model_type!r}: the ONNX path implements llama only")
    if getattr(cfg, "attention_bias", False) or getattr(cfg, "mlp_bias", False):
        raise ExportError("attention/MLP biases are not supported by the ONNX path")
    if getattr(cfg, "hidden_act", "silu") != "silu":
        raise ExportError(f"activation {cfg.hidden_act!r} is not supported by the ONNX path")
    _rope(cfg)


def _decoder_class() -> Any:
    import torch

    class ExportDecoder(torch.nn.Module):
        """Llama decoder on plain tensors (weights copied from a merged HF model; fp32).

        forward(ids (n, S) int64, past_k, past_v (L, b, kvh, P, hd) with b in {1, n})
        → (z (n, S, 5) label logits, present_k, present_v (L, n, kvh, P + S, hd)).
        """

        def __init__(self, model: Any, label_ids: Sequence[int]) -> None:
            super().__init__()
            cfg = model.config
            dec = model.get_decoder() if hasattr(model, "get_decoder") else model.model
            self.n_layers = cfg.num_hidden_layers
            self.n_heads = cfg.num_attention_heads
            self.n_kv = cfg.num_key_value_heads
            self.head_dim = getattr(cfg, "head_dim", None) or cfg.hidden_size // cfg.num_attention_heads
            self.eps = float(cfg.rms_norm_eps)
            theta = _rope(cfg)
            inv = 1.0 / (theta ** (torch.arange(0, self.head_dim, 2, dtype=torch.float32) / self.head_dim))
            self.register_buffer("inv_freq", inv, persistent=False)
            p = torch.nn.Parameter

            def t(w: Any) -> Any:  # (out, in) Linear weight → (in, out) MatMul initializer
                return p(w.detach().float().T.contiguous(), requires_grad=False)

            self.embed = p(dec.embed_tokens.weight.detach().float().clone(), requires_grad=False)
            self.wq = torch.nn.ParameterList([t(ly.self_attn.q_proj.weight) for ly in dec.layers])
            self.wk = torch.nn.ParameterList([t(ly.self_attn.k_proj.weight) for ly in dec.layers])
            self.wv = torch.nn.ParameterList([t(ly.self_attn.v_proj.weight) for ly in dec.layers])
            self.wo = torch.nn.ParameterList([t(ly.self_attn.o_proj.weight) for ly in dec.layers])
            self.wg = torch.nn.ParameterList([t(ly.mlp.gate_proj.weight) for ly in dec.layers])
            self.wu = torch.nn.ParameterList([t(ly.mlp.up_proj.weight) for ly in dec.layers])
            self.wd = torch.nn.ParameterList([t(ly.mlp.down_proj.weight) for ly in dec.layers])
            self.n_in = torch.nn.ParameterList([p(ly.input_layernorm.weight.detach().float().clone(),
                                                  requires_grad=False) for ly in dec.layers])
            self.n_post = torch.nn.ParameterList([p(ly.post_attention_layernorm.weight.detach().float().clone(),
                                                    requires_grad=False) for ly in dec.layers])
            self.n_final = p(dec.norm.weight.detach().float().clone(), requires_grad=False)
            head = model.get_output_embeddings().weight.detach().float()
            self.w_label = p(head[list(label_ids)].T.contiguous(), requires_grad=False)  # (hidden, 5)

        def _norm(self, x: Any, w: Any) -> Any:
            return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * w

        @staticmethod
        def _rot(x: Any) -> Any:
            h = x.shape[-1] // 2
            return torch.cat([-x[..., h:], x[..., :h]], dim=-1)

        def forward(self, ids: Any, past_k: Any, past_v: Any) -> tuple[Any, Any, Any]:
            n, s = ids.shape[0], ids.shape[1]
            p0 = past_k.shape[3]
            pos = (torch.arange(s, dtype=torch.float32) + p0).unsqueeze(1) * self.inv_freq.unsqueeze(0)  # type: ignore[operator]
            emb = torch.cat([pos, pos], dim=-1)  # (S, hd)
            cos, sin = emb.cos(), emb.sin()
            q_pos = torch.arange(s, dtype=torch.int64) + p0  # (S,) absolute positions of the new tokens
            k_pos = torch.arange(p0 + s, dtype=torch.int64)  # (P + S,)
            mask = torch.where(k_pos.unsqueeze(0) > q_pos.unsqueeze(1), torch.tensor(float("-inf")),
                               torch.tensor(0.0))  # (S, P + S) causal
            h = self.embed[ids]  # (n, S, hidden)
            rep = self.n_heads // self.n_kv
            scale = 1.0 / float(self.head_dim) ** 0.5
            pk, pv = [], []
            for i in range(self.n_layers):
                x = self._norm(h, self.n_in[i])
                q = (x @ self.wq[i]).view(n, s, self.n_heads, self.head_dim).transpose(1, 2)
                k = (x @ self.wk[i]).view(n, s, self.n_kv, self.head_dim).transpose(1, 2)
                v = (x @ self.wv[i]).view(n, s, self.n_kv, self.head_dim).transpose(1, 2)
                q = q * cos + self._rot(q) * sin
                k = k * cos + self._rot(k) * sin
                past_ki = past_k[i].expand(n, -1, -1, -1)
                past_vi = past_v[i].expand(n, -1, -1, -1)
                k = torch.cat([past_ki, k], dim=2)  # (n, kvh, P + S, hd)
                v = torch.cat([past_vi, v], dim=2)
                pk.append(k)
                pv.append(v)
                kr = k.repeat_interleave(rep, dim=1) if rep > 1 else k
                vr = v.repeat_interleave(rep, dim=1) if rep > 1 else v
                att = torch.softmax((q @ kr.transpose(2, 3)) * scale + mask, dim=-1)
                o = (att @ vr).transpose(1, 2).reshape(n, s, self.n_heads * self.head_dim)
                h = h + o @ self.wo[i]
                x = self._norm(h, self.n_post[i])
                h = h + (torch.nn.functional.silu(x @ self.wg[i]) * (x @ self.wu[i])) @ self.wd[i]
            z = self._norm(h, self.n_final) @ self.w_label
            return z, torch.stack(pk), torch.stack(pv)

    return ExportDecoder


def build_export_decoder(model: Any, label_ids: Sequence[int]) -> Any:
    """`ExportDecoder` (eval, fp32) holding a copy of the merged HF model's weights."""
    check_exportable(model)
    return _decoder_class()(model, label_ids).eval()


def empty_past(dec: Any, batch: int = 1) -> np.ndarray:
    """(L, batch, kvh, 0, hd) float32 zero-length KV cache."""
    return np.zeros((dec.n_layers, batch, dec.n_kv, 0, dec.head_dim), dtype=np.float32)


def publish_cache_dir(tmp: Path, out: Path, complete: Callable[[Path], bool]) -> bool:
    """Move the freshly written cache directory ``tmp`` to ``out``; False where ``out`` became
    ``complete`` meanwhile (another process wrote the same cache and may be reading it: ``tmp`` is
    dropped, theirs stays). A stale ``out`` is renamed aside before the new one takes its name, so a
    reader never sees a half-deleted directory under ``out``. The check and the move hold an exclusive
    lock on ``out``'s ``.lock`` file beside it, so two writers finishing together cannot both replace.
    """
    import fcntl

    with open(out.with_name(out.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if complete(out):
            shutil.rmtree(tmp, ignore_errors=True)
            return False
        if out.exists():
            old = out.with_name(out.name + f".old{os.getpid()}")
            out.rename(old)
            shutil.rmtree(old, ignore_errors=True)
        tmp.rename(out)
        return True


def export_onnx(dec: Any, out_dir: Path, int8: bool = True, verbose: bool = True,
                activations: str = DEFAULT_INT8_ACTIVATIONS) -> dict[str, Path]:
    """Write ``model.onnx`` (fp32) and, with ``int8``, ``model.int8.onnx`` into ``out_dir``, atomically.

    ``activations`` is the int8 activation mode (`INT8_ACTIVATIONS`). Returns the paths by runtime name
    (``ort``, ``ort-int8``). Raises `ExportError` on any failure.
    """
    import torch

    if activations not in INT8_ACTIVATIONS:
        raise ExportError(f"int8 activations must be one of {INT8_ACTIVATIONS}, got {activations!r}")

    try:
        import onnx  # noqa: F401  (the exporter and the quantizer need it)
    except ImportError as exc:
        raise ExportError(f"the ONNX path needs onnx and onnxruntime ({exc}); pip install 'intentgate[lm]'") from exc
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(out_dir.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    ids = torch.zeros((2, 3), dtype=torch.int64)
    past = torch.zeros((dec.n_layers, 1, dec.n_kv, 4, dec.head_dim))
    try:
        import warnings

        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(dec, (ids, past, past.clone()), str(tmp / "model.onnx"), dynamo=False,
                              input_names=["ids", "past_k", "past_v"], output_names=["z", "present_k", "present_v"],
                              dynamic_axes={"ids": {0: "n", 1: "s"}, "past_k": {1: "b", 3: "p"},
                                            "past_v": {1: "b", 3: "p"}, "z": {0: "n", 1: "s"},
                                            "present_k": {1: "n", 3: "ps"}, "present_v": {1: "n", 3: "ps"}},
                              opset_version=ONNX_OPSET, do_constant_folding=True)
        if int8 and activations == "per_token":
            quantize_per_token(tmp / "model.onnx", tmp / "model.int8.onnx")
        elif int8:
            from onnxruntime.quantization import QuantType, quantize_dynamic

            quantize_dynamic(str(tmp / "model.onnx"), str(tmp / "model.int8.onnx"), weight_type=QuantType.QInt8,
                             op_types_to_quantize=["MatMul"])
    except Exception as exc:  # exporter / quantizer failures → one clear reason, torch fallback upstream
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(f"ONNX export failed ({type(exc).__name__}: {str(exc)[:300]})") from exc
    (tmp / "export.json").write_text(json.dumps({"export_version": EXPORT_VERSION, "opset": ONNX_OPSET,
                                                 "seconds": round(time.perf_counter() - t0, 1),
                                                 "int8": int8, "int8_activations": activations,
                                                 "layers": dec.n_layers}))
    publish_cache_dir(tmp, out_dir, lambda d: (d / "export.json").is_file() and (d / "model.onnx").is_file()
                      and (not int8 or (d / "model.int8.onnx").is_file()))
    if verbose:  # stderr: commands print their JSON on stdout
        import sys

        print(f"intentgate: exported the intent model to ONNX in {time.perf_counter() - t0:.1f} s → {out_dir}",
              file=sys.stderr)
    paths = {"ort": out_dir / "model.onnx"}
    if int8:
        paths["ort-int8"] = out_dir / "model.int8.onnx"
    return paths


def quantize_per_token(src: Path, dst: Path) -> int:
    """Rewrite every MatMul of ``src`` with a constant 2-D weight as an int8 MatMul; returns how many.

    Weights: symmetric per output column, codes within ±`INT8_WEIGHT_MAX`. Activations: symmetric per
    token (the absmax of each row of the input, over its last axis), stored as u8 around 128, one
    ``QuantizeLinear`` per distinct input (q/k/v share theirs, as do gate/up). Then
    ``MatMulInteger`` (u8 × s8, zero point 128) and one rescale by the token's and the column's scale.

    Why not ``onnxruntime.quantization.quantize_dynamic``: it takes one activation scale per MatMul
    call, i.e. over every token of every record in the batch. An agent's logits then depended on the
    other agents of its cycle (fast8, 4-record batches of val: |Δz| up to 3.5 against scoring each
    record alone, 23 of 400 MAP labels flipped), and one outlier token coarsened all the others.
    Per-token scales make each record's logits independent of its batch.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper, version_converter

    model = version_converter.convert_version(onnx.load(str(src)), INT8_OPSET)
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    consts = [numpy_helper.from_array(np.array(1 / 127.0, np.float32), "q_inv127"),
              numpy_helper.from_array(np.array(1e-12, np.float32), "q_eps"),
              numpy_helper.from_array(np.array(128, np.uint8), "q_zp128"),
              numpy_helper.from_array(np.array([-1], np.int64), "q_last")]
    nodes: list[Any] = []
    new_inits: list[Any] = list(consts)
    quantized: dict[str, tuple[str, str]] = {}  # input name → (its u8 codes, its per-token scale)
    dropped: set[str] = set()
    n = 0
    for node in g.node:
        w_name = node.input[1] if node.op_type == "MatMul" and len(node.input) == 2 else ""
        if w_name not in inits or len(inits[w_name].dims) != 2:
            nodes.append(node)
            continue
        x = node.input[0]
        if x not in quantized:
            p = f"q{len(quantized)}_"
            hidden = int(inits[w_name].dims[0])
            nodes += [helper.make_node("Abs", [x], [p + "abs"]),
                      helper.make_node("ReduceMax", [p + "abs", "q_last"], [p + "amax"], keepdims=1),
                      helper.make_node("Mul", [p + "amax", "q_inv127"], [p + "s0"]),
                      helper.make_node("Add", [p + "s0", "q_eps"], [p + "s"]),
                      helper.make_node("Shape", [p + "s"], [p + "shape"]),
                      helper.make_node("Expand", ["q_zp128", p + "shape"], [p + "zp"]),
                      helper.make_node("QuantizeLinear", [x, p + "s", p + "zp"], [p + "x"], axis=-1,
                                       block_size=hidden)]
            quantized[x] = (p + "x", p + "s")
        xq, xs = quantized[x]
        w = numpy_helper.to_array(inits[w_name]).astype(np.float32)  # (in, out)
        ws = (np.maximum(np.abs(w).max(axis=0), 1e-12) / INT8_WEIGHT_MAX).astype(np.float32)
        wq = np.clip(np.rint(w / ws), -INT8_WEIGHT_MAX, INT8_WEIGHT_MAX).astype(np.int8)
        p = f"m{n}_"
        new_inits += [numpy_helper.from_array(wq, p + "w"), numpy_helper.from_array(ws, p + "ws")]
        dropped.add(w_name)
        nodes += [helper.make_node("MatMulInteger", [xq, p + "w", "q_zp128"], [p + "i"]),
                  helper.make_node("Cast", [p + "i"], [p + "f"], to=TensorProto.FLOAT),
                  helper.make_node("Mul", [p + "f", xs], [p + "r"]),
                  helper.make_node("Mul", [p + "r", p + "ws"], [node.output[0]])]
        n += 1
    if n == 0:
        raise ExportError("no MatMul with a constant 2-D weight to quantize")
    used = {name for nd in nodes for name in nd.input}  # a weight another node also reads stays
    keep = [i for i in g.initializer if i.name not in dropped or i.name in used]
    del g.node[:]
    g.node.extend(nodes)
    del g.initializer[:]
    g.initializer.extend(keep + new_inits)
    onnx.save(model, str(dst))
    return n


class OrtDecoder:
    """An exported `ExportDecoder` in an ONNX Runtime session (CPU, ``threads`` intra-op threads)."""

    def __init__(self, path: Path, threads: int, n_layers: int, n_kv: int, head_dim: int) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover
            raise ExportError("onnxruntime is not installed") from exc
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise ExportError(f"ONNX Runtime cannot load {path.name} ({type(exc).__name__}: {exc})") from exc
        self.n_layers, self.n_kv, self.head_dim = n_layers, n_kv, head_dim

    def empty(self) -> tuple[np.ndarray, np.ndarray]:
        e = np.zeros((self.n_layers, 1, self.n_kv, 0, self.head_dim), dtype=np.float32)
        return e, e.copy()

    def run(self, ids: np.ndarray, past: tuple[np.ndarray, np.ndarray],
            want_cache: bool = True) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """``(z (n, S, 5), (present_k, present_v) or None)`` for ids (n, S) on top of ``past``."""
        names = ["z", "present_k", "present_v"] if want_cache else ["z"]
        out = self.session.run(names, {"ids": np.ascontiguousarray(ids, dtype=np.int64),
                                       "past_k": past[0], "past_v": past[1]})
        return out[0], ((out[1], out[2]) if want_cache else None)
