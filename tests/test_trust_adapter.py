"""Bad-input suite of ``replay --model lm --adapter DIR`` (issue 9, item 6) on a tiny trained adapter.

Each case names its expected outcome: ``error`` (the command fails with one line at load time; no
silent fallback to the heuristic or to per-cycle geometry) or ``ok`` (runs, zero model fallbacks).
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("peft")

from intentgate.cli import main  # noqa: E402
from intentgate.intent.lm import ADAPTER_META, AdapterError, LMIntentModel  # noqa: E402
from test_intent_lm import FP32, adapter, corpus, tiny_dir, tokenizer  # noqa: E402, F401


def _edit_json(name: str, edit: Callable[[dict], None]) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        p = d / name
        obj = json.loads(p.read_text())
        edit(obj)
        p.write_text(json.dumps(obj))

    return make


def _nan_weights(d: Path) -> None:
    from safetensors.torch import load_file, save_file

    p = d / "adapter_model.safetensors"
    save_file({k: torch.full_like(v, float("nan")) for k, v in load_file(p).items()}, p)


def _edit_weights(edit: Callable[[dict], dict]) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        from safetensors.torch import load_file, save_file

        p = d / "adapter_model.safetensors"
        save_file({k: v.contiguous() for k, v in edit(load_file(p)).items()}, p)

    return make


def _truncate(name: str) -> Callable[[Path], None]:
    def make(d: Path) -> None:
        raw = (d / name).read_bytes()
        (d / name).write_bytes(raw[: len(raw) // 3])

    return make


CASES: dict[str, tuple[Callable[[Path], None] | None, str, str]] = {
    "intact": (None, "ok", ""),
    "missing-folder": (lambda d: shutil.rmtree(d), "error", r"does not exist or is not a directory"),
    "meta-truncated": (_truncate(ADAPTER_META), "error", r"adapter metadata .* is corrupt"),
    "weights-truncated": (_truncate("adapter_model.safetensors"), "error", r"unreadable adapter_model\.safetensors"),
    "lora-renamed": (_edit_weights(lambda t: {k.replace("lora_A", "lora_X"): v for k, v in t.items()}), "error",
                     r"does not carry the weights its config names: \S+lora_A\.weight missing"),
    "lora-absent": (_edit_weights(lambda t: {k: v for k, v in t.items() if "lora_B" not in k}), "error",
                    r"\S+lora_B\.weight missing"),
    "lora-int8": (_edit_weights(lambda t: {k: v.to(torch.int8) for k, v in t.items()}), "error",
                  r"\S+lora_[AB]\.weight is I8, not one of F32/F16/BF16"),
    "lora-wrong-shape": (_edit_weights(lambda t: {k: v[:1] for k, v in t.items()}), "error",
                         r"lora_[AB]\.weight has shape \[1, \d+\], expected \[\d+, \d+\]"),
    "weights-nan": (_nan_weights, "error", r"failed its load check: logits of shape \(\d+, 5\) with non-finite"),
    "base-id-names-another-model": (_edit_json(ADAPTER_META, lambda m: m.__setitem__("base_id", "gpt2")), "error",
                                    r"was trained on base 'gpt2' \(its base_id\), but the base loaded is 'tiny-llama'"),
    "peft-base-names-another-model": (
        _edit_json("adapter_config.json", lambda m: m.__setitem__("base_model_name_or_path", "meta-llama/Llama-2-7b")),
        "error", r"trained on base 'Llama-2-7b' \(its base_model_name_or_path\), but the base loaded is 'tiny-llama'"),
    "peft-config-not-json": (lambda d: (d / "adapter_config.json").write_text("{"), "error",
                             r"unreadable adapter_config\.json"),
    "tau-negative": (_edit_json(ADAPTER_META, lambda m: m.__setitem__("tau", -1.0)), "error",
                     r"temperature tau -1\.0 outside the plausible range \[0\.05, 20\]"),
    "tau-1e-300": (_edit_json(ADAPTER_META, lambda m: m.update(tau=1e-300, tau_by_runtime={})), "error",
                   r"temperature tau 1e-300 outside the plausible range"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_adapter_bad_input(case: str, adapter: Path, tmp_path: Path, capsys) -> None:  # noqa: F811
    make, outcome, msg = CASES[case]
    d = tmp_path / "tiny"
    shutil.copytree(adapter, d)
    if make is not None:
        make(d)
    out = tmp_path / "r.json"
    rc = main(["replay", "main-case", "--config", "v2b", "--arm", "intent_only", "--replays", "1", "--model", "lm",
               "--adapter", str(d), "--json", str(out)])
    err = capsys.readouterr().err
    if outcome == "error":
        assert rc == 2 and not out.exists(), err
        line = err.strip().splitlines()[-1]
        assert line.startswith("intentgate: error: intent model") and re.search(msg, line), err
        assert "heuristic" not in err
        return
    assert rc == 0, err
    row = json.loads(out.read_text())["rows"][-1]
    assert row["model_calls"] > 0 and row["model_fallbacks"] == 0


def test_base_mismatch_is_refused_by_the_model_itself(adapter: Path, tiny_dir: Path, tmp_path: Path) -> None:  # noqa: F811
    d = tmp_path / "tiny"
    shutil.copytree(adapter, d)
    _edit_json(ADAPTER_META, lambda m: m.__setitem__("base_id", "smollm2-135m-instruct"))(d)
    with pytest.raises(AdapterError, match="trained on base 'smollm2-135m-instruct' \\(its base_id\\)"):
        LMIntentModel(adapter=d, base=tiny_dir, options=FP32)
