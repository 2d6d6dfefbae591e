"""Serializer v3 (compact layout of v2's content): round trip, every field, re-encoding, token counts."""

from __future__ import annotations

import numpy as np
import pytest

from intentgate.config import SerializerConfig, get_config
from intentgate.serialize import NOISE, parse_record, record_layout, reencode, serialize
from intentgate.types import LANES, MODES, PHASES, AgentDescriptor, EgoState

V1, V2, V3 = (SerializerConfig(version=v) for v in (1, 2, 3))


def _random_cases(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        a = AgentDescriptor("a", float(rng.uniform(-120, 120)), float(rng.uniform(-40, 40)),
                            float(rng.choice([rng.normal(0, 8), rng.uniform(-400, 400)])),
                            float(rng.uniform(-179.9, 180)), str(rng.choice(LANES)), bool(rng.integers(2)),
                            str(rng.choice(PHASES)))
        e = EgoState(float(rng.uniform(0, 40)), float(rng.normal(0, 0.6)), float(rng.normal(0, 0.5)))
        yield a, e, str(rng.choice(MODES))


def test_v3_exact_text_and_noise() -> None:
    a = AgentDescriptor("1", 95.0, -3.44, 299.7, -4.0, "right", True, "during")
    e = EgoState(15.0, 0.33, -1.25)
    assert serialize(a, e, "crosses_lane", V3) == f"150 33 -125 | {NOISE} -34 {NOISE} -4 right 1 during crosses"


def test_v3_parse_round_trip_every_field() -> None:
    for a, e, pi in _random_cases(400):
        r2 = parse_record(serialize(a, e, pi, V2))
        r3 = parse_record(serialize(a, e, pi, V3))
        assert r3.layout == 3 and r2.layout == 1
        for f in ("ego_speed", "ego_offset", "ego_lat_rate", "lon", "lat", "closing", "heading"):
            v2, v3 = getattr(r2, f), getattr(r3, f)
            assert (v2 is None) == (v3 is None), f
            if v2 is not None:
                assert v3 == pytest.approx(v2, abs=1e-9), f
        assert (r3.lane, r3.occluded, r3.phase, r3.pi_pred) == (a.lane, a.occluded, a.phase, pi)
        assert (r3.lane, r3.occluded, r3.phase, r3.pi_pred) == (r2.lane, r2.occluded, r2.phase, r2.pi_pred)


def test_v3_is_v2_reencoded_digit_for_digit() -> None:
    for a, e, pi in _random_cases(400, seed=1):
        v2, v3 = serialize(a, e, pi, V2), serialize(a, e, pi, V3)
        assert reencode(v2, 3) == v3
        assert parse_record(reencode(v3, 1)) == parse_record(v2)  # equal up to the sign of a zero
        v1 = serialize(a, e, pi, V1)  # a v1 record keeps its implausible numbers in v3 layout
        assert NOISE not in reencode(v1, 3)
        assert record_layout(v1) == 1 and record_layout(v3) == 3


def test_bad_v3_text_is_rejected() -> None:
    for bad in ("150 33 | 1 2 3 4 ego 0 pre opens", "150 33 -125 | 1 2 3 4 ego 0 pre gaps",
                "150 33 -125 | 1 2 3 4 lane 0 pre opens", "hello"):
        with pytest.raises(ValueError):
            parse_record(bad)
    with pytest.raises(ValueError):
        SerializerConfig(version=6)


def test_v2d_preset_selects_v3_with_a_new_hash() -> None:
    d, c = get_config("v2d"), get_config("v2c")
    assert d.serializer.version == 3 and c.serializer.version == 2
    assert d.content_hash() != c.content_hash()
    assert d.serializer.content_hash() != c.serializer.content_hash()


@pytest.fixture(scope="module")
def tokenizer():
    transformers = pytest.importorskip("transformers")
    from intentgate.intent.lm import DEFAULT_BASE, cache_dir, smollm2_gguf_path

    cached = cache_dir() / f"{DEFAULT_BASE}-q4_1-dequant"
    if (cached / "tokenizer.json").is_file():
        return transformers.AutoTokenizer.from_pretrained(cached)
    try:
        g = smollm2_gguf_path()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    return transformers.AutoTokenizer.from_pretrained(g.parent, gguf_file=g.name)


def test_token_counts_v1_vs_v3(tokenizer) -> None:
    """v3 needs under half of v1's SmolLM2 tokens; the ego block is a shared token prefix of a cycle."""
    n1, n3 = [], []
    for a, e, pi in _random_cases(200, seed=2):
        n1.append(len(tokenizer.encode(serialize(a, e, pi, V1), add_special_tokens=False)))
        n3.append(len(tokenizer.encode(serialize(a, e, pi, V3), add_special_tokens=False)))
    assert np.median(n1) >= 80 and np.median(n3) <= 40
    assert max(n3) <= 48 and np.median(n3) < 0.5 * np.median(n1)
    a2 = AgentDescriptor("b", -7.5, 3.4, 1.0, 2.0, "left", False, "post")
    a, e, pi = next(_random_cases(1, seed=3))
    t1 = tokenizer.encode(serialize(a, e, pi, V3), add_special_tokens=False)
    t2 = tokenizer.encode(serialize(a2, e, "opens_gap", V3), add_special_tokens=False)
    ego = tokenizer.encode(serialize(a, e, pi, V3).split(" |")[0], add_special_tokens=False)
    assert t1[: len(ego)] == t2[: len(ego)] == ego
