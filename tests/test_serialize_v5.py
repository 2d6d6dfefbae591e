"""Serializer v5 (v4 + the past-acceleration rates): exact text, noise, parsing, layouts, re-encoding, mirror,
jitter, tokens."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from intentgate.config import SerializerConfig
from intentgate.serialize import (
    JITTER_SD,
    MAX_ABS_RATE,
    NOISE,
    jitter_record,
    mirror_record,
    parse_record,
    rate_digits,
    record_layout,
    reencode,
    serialize,
)
from intentgate.types import AgentDescriptor, DescriptorError, EgoState
from test_serialize_v3 import _random_cases, tokenizer  # noqa: F401  (the fixture)

V2, V4, V5 = (SerializerConfig(version=v) for v in (2, 4, 5))


def _with_rates(rng: np.random.Generator, a: AgentDescriptor, e: EgoState) -> tuple[AgentDescriptor, EgoState]:
    def r() -> float | None:
        return None if rng.random() < 0.1 else float(rng.choice([rng.normal(0, 2), rng.uniform(-30, 30)]))

    return dataclasses.replace(a, speed_rate=r(), closing_rate=r()), dataclasses.replace(e, accel=r())


def test_v5_exact_text_and_noise() -> None:
    e = EgoState(15.0, 0.33, -1.25, accel=-3.06)
    a = AgentDescriptor("1", 21.0, -3.44, 14.0, -4.0, "right", False, "pre", speed_rate=1.26, closing_rate=-0.04)
    assert serialize(a, e, "passes_clear", V5) == "150 -31 33 -125 | 210 -34 140 15 13 0 -4 right 0 pre passes"
    unknown = dataclasses.replace(a, speed_rate=None, closing_rate=MAX_ABS_RATE + 0.1)  # young track, a jump
    assert serialize(unknown, dataclasses.replace(e, accel=None), "passes_clear", V5) == \
        f"150 {NOISE} 33 -125 | 210 -34 140 15 {NOISE} {NOISE} -4 right 0 pre passes"
    assert rate_digits(-MAX_ABS_RATE) == "-150"
    with pytest.raises(DescriptorError, match="speed_rate"):
        dataclasses.replace(a, speed_rate=float("nan"))
    with pytest.raises(DescriptorError, match="accel"):
        dataclasses.replace(e, accel=float("inf"))


def test_v5_parses_back_and_drops_to_v4_and_v2() -> None:
    rng = np.random.default_rng(3)
    for a, e, pi in _random_cases(400, seed=9):
        a, e = _with_rates(rng, a, e)
        v2, v4, v5 = (serialize(a, e, pi, c) for c in (V2, V4, V5))
        assert record_layout(v5) == 5 and record_layout(v4) == 4
        p5 = parse_record(v5)
        assert p5.layout == 5
        for got, want in ((p5.ego_accel, e.accel), (p5.speed_rate, a.speed_rate), (p5.closing_rate, a.closing_rate)):
            if want is None or abs(want) > MAX_ABS_RATE:
                assert got is None
            else:
                assert got == pytest.approx(want, abs=0.05 + 1e-9)
        assert reencode(v5, 4) == v4 and reencode(v5, 1) == reencode(v4, 1)
        assert dataclasses.replace(p5, layout=4, ego_accel=None, speed_rate=None, closing_rate=None) == \
            parse_record(v4)
        assert reencode(v5, 5) == v5
    assert parse_record(serialize(a, e, pi, V4)).speed_rate is None  # no rates before v5


def test_nothing_older_becomes_v5_and_bad_v5_is_refused() -> None:
    v4 = "150 33 -125 | 210 -34 140 15 -4 right 0 pre passes"
    with pytest.raises(ValueError, match="no past-acceleration rates"):
        reencode(v4, 5)
    good = "150 -31 33 -125 | 210 -34 140 15 13 0 -4 right 0 pre passes"
    assert parse_record(good).closing_rate == 0.0
    with pytest.raises(ValueError, match="does not follow"):
        parse_record(good.replace(" 15 ", " 16 "))
    assert record_layout(good.replace(" 15 ", " 16 ")) != 5
    for bad in ("150 -31 33 -125 | 210 -34 140 15 13 -4 right 0 pre passes",  # one rate missing
                "150 x 33 -125 | 210 -34 140 15 13 0 -4 right 0 pre passes",
                "150 -31 33 -125 | 210 -34 140 15 1.3 0 -4 right 0 pre passes"):
        with pytest.raises(ValueError):
            parse_record(bad)


def test_mirror_keeps_the_rates_and_is_its_own_inverse() -> None:
    rec = "150 -31 33 -125 | 210 -34 140 15 13 noise -4 right 0 pre passes"
    m = mirror_record(rec)
    assert m == "150 -31 -33 125 | 210 34 140 15 13 noise 4 left 0 pre passes"
    assert mirror_record(m) == rec and parse_record(m).layout == 5


def test_jitter_moves_the_rates_by_their_stated_noise() -> None:
    rec = "150 -31 33 -125 | 210 -34 140 15 13 0 -4 right 0 pre passes"
    assert jitter_record(rec, 0.0, np.random.default_rng(0)) == rec
    rng = np.random.default_rng(2)
    moved = [parse_record(jitter_record(rec, 2.0, rng)) for _ in range(4000)]
    base = parse_record(rec)
    for field, attr in (("accel", "ego_accel"), ("speed_rate", "speed_rate"), ("closing_rate", "closing_rate")):
        d = np.array([getattr(p, attr) - getattr(base, attr) for p in moved]) * 10  # printed 0.1 m/s² steps
        assert abs(d.mean()) < 0.15 * JITTER_SD[field] and d.std() == pytest.approx(2.0 * JITTER_SD[field], rel=0.1)
    noisy = jitter_record(rec.replace(" 13 0 ", f" {NOISE} 0 "), 1.0, rng)
    assert parse_record(noisy).speed_rate is None and parse_record(noisy).layout == 5


def test_token_counts_v5_vs_v4(tokenizer) -> None:  # noqa: F811  (the fixture)
    """The three rates cost 3-12 SmolLM2 tokens per record (sign, one or two digits and a space each); the ego
    accel sits in the block a cycle's agents share, so only the agent's two rates add to its suffix."""
    rng = np.random.default_rng(4)
    extra = []
    for a, e, pi in _random_cases(200, seed=10):
        a, e = _with_rates(rng, a, e)
        n4 = len(tokenizer.encode(serialize(a, e, pi, V4), add_special_tokens=False))
        n5 = len(tokenizer.encode(serialize(a, e, pi, V5), add_special_tokens=False))
        extra.append(n5 - n4)
    assert 3 <= min(extra) and max(extra) <= 12, (min(extra), max(extra))
