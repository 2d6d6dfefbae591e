"""The paper's published numbers (000_6c6528d3f8cedce1.txt, Tables I, III–V) set beside ours."""

from __future__ import annotations

#: Table I, main case: (config, arm) → (exits of 10, repaired, latency after t0 ms).
OUTCOME: dict[tuple[str, str], tuple[int, bool, float | None]] = {
    ("v1", "baseline"): (10, False, None), ("v1", "envelope_only"): (10, False, 100.0),
    ("v1", "intent_only"): (0, True, 238.1), ("v1", "full"): (0, True, 239.6),
    ("v2a", "intent_only"): (0, True, 233.3), ("v2a", "full"): (0, True, 233.3),
    ("v2b", "intent_only"): (0, True, 234.4), ("v2b", "full"): (0, True, 234.4),
}
#: Gate relative to the anchors, main case: config → (ms after drift onset, ms before corridor exit).
ANCHORS: dict[str, tuple[float, float]] = {"v1": (72.2, 161.1), "v2b": (67.7, 165.6)}
#: Table III, nominal set (703 cycles, 5.86 min): config → (triggers, per minute, Yellow %, Red %).
FALSE_TRIGGERS: dict[str, tuple[int, float, float, float]] = {
    "v1": (9, 1.537, 30.9, 5.8), "v2a": (2, 0.341, 5.3, 0.3), "v2b": (2, 0.341, 4.1, 1.4)}
#: Section V-B, nominal set ablation: (variant, eligibility) → triggers (0.68/min = 4 triggers).
FALSE_TRIGGER_ABLATION: dict[tuple[str, str], int] = {
    ("full", "deployed"): 2, ("d_only", "deployed"): 0, ("geometry_only", "pure"): 4}
NOMINAL_MINUTES = 5.86
#: Table IV (394 positive, 1,863 negative tracks): (variant, matched) → (θ, det, FP, anticipated, lead s).
ANTICIPATION: dict[tuple[str, bool], tuple[float, float, float, int, float]] = {
    ("full", False): (0.35, 0.632, 0.345, 67, 3.0), ("d_only", False): (0.18, 0.535, 0.257, 55, 3.0),
    ("conf_only", False): (0.20, 0.726, 0.514, 71, 3.5), ("geometry_only", False): (0.10, 0.896, 0.213, 45, 2.0),
    ("full", True): (0.78, 0.234, 0.093, 21, 1.5), ("geometry_only", True): (0.45, 0.800, 0.093, 19, 2.5)}
#: The paper's eligibility for each anticipation row (geometry-only rows are model-free).
ANTICIPATION_ELIGIBILITY: dict[str, str] = {"full": "deployed", "d_only": "deployed", "conf_only": "deployed",
                                            "geometry_only": "pure"}
#: Table II, preregistered verdicts for v2b.
PREREG: dict[str, str] = {"A1": "pass: 0.341/min", "A2": "fail: 3/5", "A3": "pass",
                          "A4": "Red 6/10 -> 4/10 (Yellow 6/10 both rounds)"}
