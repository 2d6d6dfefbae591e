"""Frozen configurations shared by the LM intent module, its training and its export (no torch needed).

`PromptConfig` (the text around a record) and `TrainConfig` (everything that determines an adapter)
live here so that `intentgate.intent.lm` and `intentgate.training.train` both import them without
the model importing its training. `RECORD_COLUMNS` maps a corpus record column to the serializer that wrote it.

>>> column_serializer("record_v3").version
3
>>> TRAIN_V3.record_column, TRAIN_V3.prompt.cue
('record_v3', ' intent:')
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from ..config import ADDED, Hashable, SerializerConfig
from ..types import LABELS

#: Registered name of the embedded default base model.
DEFAULT_BASE = "smollm2-135m-instruct"
#: Corpus record column → serializer version that wrote it (v3 and v4 are derived from v2 at read time; v5
#: carries the past-acceleration rates, which only a corpus built with them has).
RECORD_COLUMNS: dict[str, int] = {"record_v1": 1, "record_v2": 2, "record_v3": 3, "record_v4": 4, "record_v5": 5}


def column_serializer(column: str) -> SerializerConfig:
    """The `SerializerConfig` of a corpus record column; unknown columns raise `ValueError`."""
    try:
        return SerializerConfig(version=RECORD_COLUMNS[column])
    except KeyError:
        raise ValueError(f"unknown record column {column!r}; known: {sorted(RECORD_COLUMNS)}") from None


@dataclass(frozen=True, slots=True)
class PromptConfig(Hashable):
    """The fixed prompt around one record; part of the adapter's configuration hash."""

    prefix: str = "Classify the other vehicle's intent as yield, block, merge, pass or uncertain.\n"
    cue: str = "\nIntent:"  # appended to the record; label logits are read at its last token
    label_words: tuple[str, ...] = LABELS  # words scored, in LABELS order
    label_lead: str = " "  # leading text of every label word (a space keeps them single tokens)
    max_record_tokens: int = 192  # tokens, record + cue; a longer record raises ContextLengthError

    def __post_init__(self) -> None:
        if len(self.label_words) != len(LABELS):
            raise ValueError(f"label_words must have {len(LABELS)} entries")
        if self.max_record_tokens < 8:
            raise ValueError("max_record_tokens must be >= 8")


def prompt_from_dict(d: dict[str, Any]) -> PromptConfig:
    """Inverse of ``dataclasses.asdict`` for `PromptConfig` (lists back to tuples)."""
    d = dict(d)
    d["label_words"] = tuple(d.get("label_words", LABELS))
    return PromptConfig(**d)


#: Prompt of the v3 (compact) records: a 2-token answer cue instead of 4; 64 tokens is 2x a v3 record.
PROMPT_V3 = PromptConfig(cue=" intent:", max_record_tokens=64)


#: Distillation teachers (`TrainConfig.teacher`, `training.distill.teacher_targets`).
TEACHER_KINDS: tuple[str, ...] = ("gbm", "gbm+logreg")


@dataclass(frozen=True, slots=True)
class TrainConfig(Hashable):
    """Everything that determines an adapter; its content hash names the adapter. The fields added after
    adapters were shipped (`ADDED` metadata) count in the hash only when off their default, so adapters
    written before them keep their hash."""

    base: str = DEFAULT_BASE  # base model id (DEFAULT_BASE or a local directory's name)
    record_column: str = "record_v1"  # corpus column the model reads (serializer version, RECORD_COLUMNS)
    lora_r: int = 16  # LoRA rank (paper: 16)
    lora_alpha: int = 32  # LoRA alpha (paper: 32)
    lora_dropout: float = 0.05  # dropout on the LoRA input
    target_modules: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj")  # paper: q/k/v/o
    loss: str = "label"  # "label": CE over the 5 label logits; "vocab": CE over the vocabulary
    learning_rate: float = 5e-4  # peak AdamW learning rate
    weight_decay: float = 0.0  # AdamW weight decay
    warmup_steps: int = 20  # steps of linear warm-up, then cosine decay to 10 %
    batch_size: int = 16  # records per optimizer step
    max_steps: int = 300  # optimizer steps
    max_grad_norm: float = 1.0  # gradient clipping
    class_weighting: str = "sqrt_inv"  # "none" or "sqrt_inv" (weight ∝ 1/sqrt(class frequency))
    max_train_windows: int = 0  # subsample the train split to this many windows (0: all)
    seed: int = 0  # data order, LoRA init, dropout
    checkpoint_every: int = 25  # steps between checkpoints
    autocast_bf16: bool = True  # bf16 autocast where supported (fp32 master weights)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    # fields added after adapters were shipped (`ADDED`: in the hash only when off their default)
    # LoRA on the top N decoder layers only (0: every layer); backward stops below them
    lora_layers: int = field(default=0, metadata=ADDED)
    # keep only the bottom N decoder layers of the base (0: all): N/L of the compute
    base_layers: int = field(default=0, metadata=ADDED)
    # train-time noise on the numeric fields, × serialize.JITTER_SD (0: none; v3/v4 only)
    jitter: float = field(default=0.0, metadata=ADDED)
    # probability that a sampled compact record is reflected left for right (serialize.mirror_record; the label
    # rule is symmetric), 0: never; v3/v4 only
    mirror: float = field(default=0.0, metadata=ADDED)
    # decay of an exponential moving average of the LoRA weights, which the adapter, the val evaluations and the
    # best checkpoint use (0: off, the last step's weights)
    ema: float = field(default=0.0, metadata=ADDED)
    # weight of the teacher's (`teacher`) soft targets in the loss (training.distill.teacher_targets: out-of-fold
    # over the train split's scenes, temperature-scaled), 0: hard labels only
    distill: float = field(default=0.0, metadata=ADDED)
    # the distillation teacher (TEACHER_KINDS): "gbm", or "gbm+logreg" (the geometric mean of gradient boosting's
    # and logistic regression's probabilities, equal weights)
    teacher: str = field(default="gbm", metadata=ADDED)
    # the teacher scores each augmented (jittered or mirrored) record itself, with the fold models that did not see
    # its window (Teacher.targets_for), instead of the original window's target passing to it: the student learns
    # the teacher's function around the data, not its values at the data (Bucilă et al., 2006)
    relabel: bool = field(default=False, metadata=ADDED)
    # early stopping on scenes the run never trains on (`splits.holdout_partition`): this fraction of each
    # source's train-split scenes is held out, evaluated every `holdout_every` steps (at most `holdout_windows`
    # of its windows, a seeded subsample; 0: all), and the adapter is the checkpoint with the lowest held-out
    # loss; training stops after `patience` evaluations without improvement (0: runs to max_steps). The val
    # split stays untouched for the figures of record. 0: no hold-out (the adapter is the last step's).
    holdout_scenes: float = field(default=0.0, metadata=ADDED)
    holdout_every: int = field(default=100, metadata=ADDED)
    holdout_windows: int = field(default=600, metadata=ADDED)
    patience: int = field(default=0, metadata=ADDED)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.holdout_scenes) and 0.0 <= self.holdout_scenes <= 0.5):
            raise ValueError(f"holdout_scenes must be a fraction in [0, 0.5], got {self.holdout_scenes}")
        if self.holdout_every < 1 or self.holdout_windows < 0 or self.patience < 0:
            raise ValueError(f"holdout_every must be >= 1 and holdout_windows, patience >= 0, got "
                             f"{self.holdout_every}, {self.holdout_windows}, {self.patience}")
        if self.patience and not self.holdout_scenes:
            raise ValueError("patience needs holdout_scenes > 0 (early stopping watches the held-out scenes)")
        if self.lora_layers < 0:
            raise ValueError(f"lora_layers must be >= 0, got {self.lora_layers}")
        if self.base_layers < 0:
            raise ValueError(f"base_layers must be >= 0, got {self.base_layers}")
        if self.base_layers and self.lora_layers > self.base_layers:
            raise ValueError(f"lora_layers={self.lora_layers} exceeds base_layers={self.base_layers}")
        if not (math.isfinite(self.jitter) and self.jitter >= 0):
            raise ValueError(f"jitter must be finite and >= 0, got {self.jitter}")
        if not (math.isfinite(self.mirror) and 0.0 <= self.mirror <= 1.0):
            raise ValueError(f"mirror must be a probability in [0, 1], got {self.mirror}")
        if not (math.isfinite(self.distill) and 0.0 <= self.distill <= 1.0):
            raise ValueError(f"distill must be in [0, 1], got {self.distill}")
        if self.teacher not in TEACHER_KINDS:
            raise ValueError(f"teacher must be one of {TEACHER_KINDS}, got {self.teacher!r}")
        if self.teacher != "gbm" and not self.distill:
            raise ValueError(f"teacher={self.teacher!r} has no effect without distill > 0")
        if self.relabel and not (self.distill and (self.jitter or self.mirror)):
            raise ValueError("relabel needs distill > 0 and an augmentation (jitter or mirror > 0) to relabel")
        if not (math.isfinite(self.ema) and 0.0 <= self.ema < 1.0):
            raise ValueError(f"ema must be in [0, 1), got {self.ema}")
        for name in ("jitter", "mirror"):
            if getattr(self, name) and column_serializer(self.record_column).version < 3:
                raise ValueError(f"{name} needs compact records (record_v3/v4/v5), got {self.record_column!r}")
        if self.loss not in ("label", "vocab"):
            raise ValueError(f"loss must be 'label' or 'vocab', got {self.loss!r}")
        if self.class_weighting not in ("none", "sqrt_inv"):
            raise ValueError(f"class_weighting must be 'none' or 'sqrt_inv', got {self.class_weighting!r}")
        if self.lora_r <= 0 or self.batch_size <= 0 or self.max_steps <= 0 or self.checkpoint_every <= 0:
            raise ValueError("lora_r, batch_size, max_steps and checkpoint_every must be positive")
        if not self.target_modules:
            raise ValueError("target_modules must name at least one projection")
        column_serializer(self.record_column)

    @property
    def serializer(self) -> SerializerConfig:
        """The serializer that wrote the records this adapter reads."""
        return column_serializer(self.record_column)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["target_modules"] = list(self.target_modules)
        d["prompt"]["label_words"] = list(self.prompt.label_words)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        names = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TrainConfig fields {sorted(unknown)}")
        if "target_modules" in d:
            d["target_modules"] = tuple(d["target_modules"])
        if "prompt" in d:
            d["prompt"] = prompt_from_dict(d["prompt"])
        return TrainConfig(**d)


#: The v3 training preset: compact records, compact cue, unweighted CE (the shipped adapter's recipe).
TRAIN_V3 = TrainConfig(record_column="record_v3", prompt=PROMPT_V3, class_weighting="none")
#: The v4 preset: v3's recipe on v4 records (v3 + the derived crossing time ``tx``).
TRAIN_V4 = dataclasses.replace(TRAIN_V3, record_column="record_v4")
#: The v5 preset: v4's recipe on v5 records (v4 + the past-acceleration rates).
TRAIN_V5 = dataclasses.replace(TRAIN_V3, record_column="record_v5")
#: ``intent train --preset`` name → its TrainConfig.
TRAIN_PRESETS: dict[str, TrainConfig] = {"v1": TrainConfig(), "v3": TRAIN_V3, "v4": TRAIN_V4, "v5": TRAIN_V5}
