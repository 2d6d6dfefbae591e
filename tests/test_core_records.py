import dataclasses
import math

import pytest

from intentgate.config import config_names, content_hash, get_config
from intentgate.types import AgentDescriptor, DescriptorError, EgoState, IntentDistribution


def agent(**kw):
    base = dict(agent_id="1", x=10.0, y=3.4, closing_speed=5.0, heading_offset=180.0, lane="oncoming",
                occluded=False, phase="pre")
    base.update(kw)
    return AgentDescriptor(**base)


@pytest.mark.parametrize("field,value", [("x", math.nan), ("y", math.inf), ("closing_speed", -math.inf),
                                         ("heading_offset", math.nan), ("history_s", -1.0)])
def test_descriptor_rejects_nonfinite(field, value):
    with pytest.raises(DescriptorError):
        agent(**{field: value})


@pytest.mark.parametrize("field,value", [("lane", "sidewalk"), ("phase", "later"), ("agent_id", "")])
def test_descriptor_rejects_unknown_category(field, value):
    with pytest.raises(DescriptorError):
        agent(**{field: value})


def test_ego_rejects_nan():
    with pytest.raises(DescriptorError):
        EgoState(math.nan, 0.0, 0.0)


def test_records_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        agent().x = 3.0  # type: ignore[misc]
    cfg = get_config("v1")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.gate.theta_on = 0.1  # type: ignore[misc]


def test_presets_match_spec():
    v1, v2a, v2b = (get_config(n).gate for n in ("v1", "v2a", "v2b"))
    assert (v1.lam, v1.alpha, v1.theta_on, v1.abstention, v1.hysteresis) == (1.0, 0.7, 0.55, False, False)
    assert (v2a.theta_on, v2a.abstention, v2a.hysteresis) == (0.35, True, False)
    assert (v2b.theta_on, v2b.abstention, v2b.hysteresis) == (0.35, True, True)
    assert v2b.theta_off == pytest.approx(0.25)
    assert v1.d("crosses_lane", "pass") == 0.8
    assert all(v1.d(m, "uncertain") == 0.5 for m in ("opens_gap", "closes_gap", "crosses_lane", "passes_clear"))
    assert all(v2a.d(m, "uncertain") == 0.0 for m in ("opens_gap", "closes_gap", "crosses_lane", "passes_clear"))
    assert all(v1.d("ambiguous", lab) == 0.0 for lab in ("yield", "block", "merge", "pass", "uncertain"))


def test_hashes_stable_and_distinct():
    hashes = {n: get_config(n).content_hash() for n in config_names()}
    assert len(set(hashes.values())) == len(hashes)
    assert get_config("v2b").content_hash() == hashes["v2b"]
    changed = get_config("v2b").with_gate(score="d_only")
    assert changed.content_hash() != hashes["v2b"]
    assert content_hash(get_config("v1").gate) != content_hash(get_config("v2a").gate)


def test_unknown_config_is_a_clear_error():
    with pytest.raises(KeyError, match="known"):
        get_config("v3")


def test_invalid_gate_config_refused():
    with pytest.raises(ValueError):
        get_config("v1").with_gate(alpha=1.5)
    with pytest.raises(ValueError):
        get_config("v1").with_gate(score="magic")


def test_softmax_sums_to_one_and_temperature():
    d1 = IntentDistribution.from_logits("a", (1.0, 2.0, 0.5, -1.0, 0.0), 1.0)
    d2 = IntentDistribution.from_logits("a", (1.0, 2.0, 0.5, -1.0, 0.0), 0.5)
    assert sum(d1.probs) == pytest.approx(1.0)
    assert d1.label == d2.label == "block"
    assert d2.confidence > d1.confidence
    with pytest.raises(ValueError):
        IntentDistribution.from_logits("a", (1.0, 2.0, 0.5, -1.0, 0.0), 0.0)
    with pytest.raises(ValueError):
        IntentDistribution.from_logits("a", (1.0, math.nan, 0.5, -1.0, 0.0), 1.0)
