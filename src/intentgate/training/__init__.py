"""Training, cross-validation and distillation of the intent models, and the ``intentgate intent`` CLI.

Beside inference: `intentgate.intent` is the protocol, the models and their calibration, and imports nothing
from here. `train` fine-tunes the LM (LoRA) and writes adapters, `distill` scores the cheap teacher out of
fold, `cv` cross-validates the cheap models over scene (or dataset) folds and summarises held-out scores,
`lm_cv` is the LM recipe's cross-validation, and `cli` is ``intentgate intent …`` and ``intentgate bench
intent``.
"""
