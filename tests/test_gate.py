import itertools
import zlib

import numpy as np
import pytest

from intentgate import variants
from intentgate.bench import gate_loop, synthetic_log
from intentgate.config import get_config
from intentgate.gate import GateInput, gate_batch, gate_step, score
from intentgate.types import LABELS, GateState, RiskState
from intentgate.types import MODES as MODES_
from intentgate.variants import (
    ScoreVariant,
    eligibility_names,
    get_score,
    register_score,
    score_names,
)

V1, V2A, V2B = (get_config(n).gate for n in ("v1", "v2a", "v2b"))


def run(cfg, inputs):
    st, out = GateState(), []
    for inp in inputs:
        st, d = gate_step(st, inp, cfg)
        out.append(d)
    return out


def test_reference_values_v1():
    # paper anatomy: low-confidence pass against crosses_lane scores d = 0.8
    d = run(V1, [GateInput(0.51, "pass", "crosses_lane")])[0]
    assert d.d == 0.8 and d.s == pytest.approx(1.29) and d.s_bar == pytest.approx(0.387)
    # two such cycles cross θ = 0.55
    ds = run(V1, [GateInput(0.51, "pass", "crosses_lane")] * 2)
    assert ds[1].s_bar == pytest.approx(0.7 * 0.387 + 0.387)
    assert ds[1].risk is RiskState.RED and ds[0].risk is RiskState.GREEN


def test_v1_scores_uncertain_as_half_conflict_v2_does_not():
    inp = [GateInput(0.9, "uncertain", "passes_clear")] * 30
    assert run(V1, inp)[-1].s_bar == pytest.approx(0.6, abs=1e-3)
    assert run(V1, inp)[-1].risk is RiskState.RED
    assert run(V2A, inp)[-1].s_bar == pytest.approx(0.1, abs=1e-3)


def test_abstention_never_raises_red_under_v2():
    rng = np.random.default_rng(1)
    for cfg in (V2A, V2B):
        inputs = [GateInput(float(rng.uniform(0, 1)), "uncertain", "crosses_lane") for _ in range(300)]
        assert all(d.risk is not RiskState.RED for d in run(cfg, inputs))
        # and an uncertain stretch that would exceed θ_on is Yellow (never silent Green)
        hi = run(cfg, [GateInput(0.2, "uncertain", "passes_clear")] * 20)
        assert hi[-1].s_bar >= cfg.theta_on and hi[-1].risk is RiskState.YELLOW and not hi[-1].eligible


def test_memory_of_uncertain_stretch_carries_into_semantic_cycle():
    inputs = [GateInput(0.3, "uncertain", "passes_clear")] * 10 + [GateInput(0.6, "pass", "passes_clear")]
    ds = run(V2B, inputs)
    assert ds[-2].risk is RiskState.YELLOW and ds[-1].risk is RiskState.RED


def test_hysteresis_never_clears_above_theta_off():
    rng = np.random.default_rng(2)
    labels = list(LABELS)
    inputs = [GateInput(float(rng.uniform(0.2, 1.0)), labels[rng.integers(5)],
                        ("opens_gap", "closes_gap", "crosses_lane", "passes_clear")[rng.integers(4)])
              for _ in range(3000)]
    ds = run(V2B, inputs)
    for prev, cur in itertools.pairwise(ds):
        if prev.raised and not cur.raised:
            assert cur.s_bar < V2B.theta_off
        if cur.raised and not prev.raised:
            assert cur.s_bar >= V2B.theta_on and cur.eligible
    assert any(d.raised for d in ds) and any(not d.raised for d in ds)


def test_v2a_clears_below_theta_on_v2b_holds_until_theta_off():
    inputs = [GateInput(0.1, "pass", "crosses_lane")] * 5 + [GateInput(1.0, "pass", "passes_clear")] * 12
    a, b = run(V2A, inputs), run(V2B, inputs)
    for da, db in zip(a, b, strict=True):
        assert da.s_bar == db.s_bar
        assert da.raised == (da.s_bar >= V2A.theta_on)
        if V2B.theta_off <= db.s_bar < V2B.theta_on:
            assert db.raised and not da.raised  # the hysteresis band
    assert not b[-1].raised and b[-1].s_bar < V2B.theta_off


def test_score_variants():
    inp = GateInput(0.7, "pass", "crosses_lane")
    assert score(inp, V2B)[0] == pytest.approx(0.3 + 0.8)
    assert score(inp, V2B.__class__(**{**_fields(V2B), "score": "d_only"}))[0] == pytest.approx(0.8)
    assert score(inp, V2B.__class__(**{**_fields(V2B), "score": "conf_only"}))[0] == pytest.approx(0.3)
    geo = V2B.__class__(**{**_fields(V2B), "score": "geometry_only"})
    assert score(inp, geo)[0] == 1.0 and score(GateInput(0.7, "pass", "passes_clear"), geo)[0] == 0.0
    assert score(inp, geo)[1] == 0.0  # a model-free variant reports no consistency term
    # no model output → geometry cue whatever the variant, d = 0 and c_t = 0 in the decision
    assert score(GateInput(0.0, None, "crosses_lane"), V2B) == (1.0, 0.0)
    _, dec = gate_step(GateState(), GateInput(0.8, None, "crosses_lane"), V2B)
    assert dec.confidence == 0.0 and dec.d == 0.0 and dec.label is None


def test_state_counts_cycles():
    st = GateState()
    for k in range(3):
        st, _ = gate_step(st, GateInput(0.9, "pass", "passes_clear"), V2B)
        assert st.cycles == k + 1


def test_pure_eligibility_lifts_the_veto():
    pure = V2B.__class__(**{**_fields(V2B), "eligibility": "pure", "score": "geometry_only"})
    ds = run(pure, [GateInput(0.9, "uncertain", "crosses_lane")] * 3)
    assert ds[-1].risk is RiskState.RED
    deployed = V2B.__class__(**{**_fields(V2B), "score": "geometry_only"})
    assert run(deployed, [GateInput(0.9, "uncertain", "crosses_lane")] * 3)[-1].risk is RiskState.YELLOW


def _fields(cfg):
    return {f: getattr(cfg, f) for f in cfg.__slots__}


def test_fused_reference_values():
    """fused = (1 − c) + λ d + w · geo, by hand: c = 0.6, pass vs crosses_lane (d = 0.8), w = 0.5."""
    fused = V2B.__class__(**{**_fields(V2B), "score": "fused"})
    s, d = score(GateInput(0.6, "pass", "crosses_lane"), fused)
    assert d == 0.8 and s == pytest.approx(0.4 + 0.8 + 0.5)
    s, d = score(GateInput(0.6, "pass", "passes_clear"), fused)  # geo = 0, d = 0
    assert d == 0.0 and s == pytest.approx(0.4)
    heavy = V2B.__class__(**{**_fields(V2B), "score": "fused", "fused_weight": 2.0, "lam": 0.5})
    assert score(GateInput(0.9, "merge", "crosses_lane"), heavy)[0] == pytest.approx(0.1 + 0.0 + 2.0)
    assert score(GateInput(0.9, "block", "crosses_lane"), heavy)[0] == pytest.approx(0.1 + 0.25 + 2.0)


def test_unknown_variant_is_a_clear_error():
    with pytest.raises(ValueError, match="score must be one of"):
        V2B.__class__(**{**_fields(V2B), "score": "vibes"})
    with pytest.raises(ValueError, match="known"):
        get_score("vibes")
    with pytest.raises(ValueError, match="already registered"):
        register_score(get_score("full"))


def _seed(*parts: str) -> int:
    """A seed stable across processes (``hash`` of a str is salted per process)."""
    return zlib.crc32("/".join(parts).encode()) % 1000


@pytest.mark.parametrize("name", ["v1", "v2a", "v2b"])
@pytest.mark.parametrize("variant", score_names())
@pytest.mark.parametrize("elig", eligibility_names())
def test_batch_identical_to_loop(name, variant, elig):
    """Every registered (scalar, vectorized) pair: iterating `gate_step` equals `gate_batch` bit for bit."""
    cfg = get_config(name).with_gate(score=variant, eligibility=elig).gate
    conf, labels, modes = synthetic_log(4000, seed=_seed(name, variant, elig))
    s_bar, raised, risk = gate_loop(conf, labels, modes, cfg)
    b = gate_batch(conf, labels, modes, cfg)
    assert np.array_equal(s_bar, b.s_bar)
    assert np.array_equal(raised, b.raised)
    assert np.array_equal(risk, b.risk)


def test_batch_empty_and_bad_mode():
    b = gate_batch(np.zeros(0), np.zeros(0, int), np.zeros(0, int), V2B)
    assert b.s_bar.shape == (0,)
    with pytest.raises(ValueError):
        gate_step(GateState(), GateInput(0.5, "pass", "sideways"), V2B)


def test_a_registered_variant_reaches_both_paths(monkeypatch):
    """Registering a variant once makes it usable by the scalar and the vectorized gate alike."""
    name = "test_squared_conf"
    monkeypatch.setattr(variants, "_SCORES", dict(variants._SCORES))  # the registration is undone afterwards
    register_score(ScoreVariant(name, lambda c, d, g, lam, w: c * c, lambda c, d, g, lam, w: c * c))
    cfg = get_config("v2b").with_gate(score=name).gate
    assert score(GateInput(0.4, "pass", "passes_clear"), cfg)[0] == pytest.approx(0.36)
    conf, labels, modes = synthetic_log(500, seed=_seed(name))
    s_bar, raised, risk = gate_loop(conf, labels, modes, cfg)
    b = gate_batch(conf, labels, modes, cfg)
    assert np.array_equal(s_bar, b.s_bar) and np.array_equal(risk, b.risk)


@pytest.mark.parametrize("name", ["v1", "v2a", "v2b"])
def test_batch_continues_from_a_raised_state(name):
    """`gate_batch(s_bar0, raised0)` over the second half equals iterating `gate_step` from that state."""
    cfg = get_config(name).gate
    conf, labels, modes = synthetic_log(3000, seed=_seed("continue", name))
    checked_raised = 0
    for cut in range(50, 3000, 97):
        st = GateState()
        for i in range(cut):
            li = int(labels[i])
            st, _ = gate_step(st, GateInput(float(conf[i]), LABELS[li] if li >= 0 else None, MODES_[modes[i]]), cfg)
        checked_raised += st.raised
        s_bar, raised, risk = gate_loop(conf[cut:], labels[cut:], modes[cut:], cfg, state=st)
        b = gate_batch(conf[cut:], labels[cut:], modes[cut:], cfg, s_bar0=st.s_bar, raised0=st.raised)
        assert np.array_equal(s_bar, b.s_bar) and np.array_equal(raised, b.raised) and np.array_equal(risk, b.risk)
    if cfg.hysteresis:
        assert checked_raised > 0  # some cut points start raised
