"""Real driving data in: one scene model, dataset readers, descriptors, the rule-labelled corpus.

Pipeline: ``readers`` (files → `scene.Scene` on the 10 Hz grid) → ``features`` (per-agent ego-frame
descriptors, lane, phase, π_pred) → ``labels`` (docs/spec.md §3 rule, windows, cap, split) and ``mining``
(interactions, nominal scenes) → ``corpus`` (Parquet + manifest, local or Ray engine).
"""
