"""Serializer v4 (v3 + the derived crossing time tx): exact text, the tx rule, re-encoding, parsing, tokens."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from intentgate.config import SerializerConfig
from intentgate.intent.lmconfig import TRAIN_PRESETS, TRAIN_V3, TRAIN_V4, column_serializer
from intentgate.serialize import NOISE, TX_CAP, crossing_tx, parse_record, record_layout, reencode, serialize
from intentgate.types import AgentDescriptor, EgoState
from test_serialize_v3 import _random_cases, tokenizer  # noqa: F401  (the fixture)

V1, V2, V3, V4 = (SerializerConfig(version=v) for v in (1, 2, 3, 4))


def test_v4_exact_text() -> None:
    e = EgoState(15.0, 0.33, -1.25)
    approaching = AgentDescriptor("1", 21.0, -3.44, 14.0, -4.0, "right", False, "pre")  # 21 m at 14 m/s: 1.5 s
    assert serialize(approaching, e, "passes_clear", V4) == "150 33 -125 | 210 -34 140 15 -4 right 0 pre passes"
    receding = AgentDescriptor("2", -8.2, 3.4, -7.0, 180.0, "oncoming", True, "post")
    assert serialize(receding, e, "passes_clear", V4).split()[7] == str(TX_CAP)
    implausible = AgentDescriptor("3", 95.0, -3.44, 299.7, -4.0, "right", True, "during")  # noise in v2+
    assert serialize(implausible, e, "crosses_lane", V4) == f"150 33 -125 | {NOISE} -34 {NOISE} {NOISE} -4 right 1 " \
                                                             "during crosses"


def test_tx_is_the_rounded_crossing_time_of_the_printed_values() -> None:
    rng = np.random.default_rng(5)
    for _ in range(2000):
        lon, closing = int(rng.integers(-1200, 1200)), int(rng.integers(-600, 600))
        tx = crossing_tx(str(lon), str(closing))
        if closing <= 0:
            assert tx == str(TX_CAP)
            continue
        exact = 10 * abs(lon) / closing  # 0.1 s
        assert int(tx) == min(TX_CAP, math.floor(exact + 0.5)), (lon, closing)
    assert crossing_tx(NOISE, "10") == crossing_tx("10", NOISE) == NOISE
    assert crossing_tx("0", "5") == "0"


def test_v4_is_v2_and_v3_reencoded_digit_for_digit() -> None:
    for a, e, pi in _random_cases(400, seed=7):
        v2, v3, v4 = (serialize(a, e, pi, c) for c in (V2, V3, V4))
        assert reencode(v2, 4) == v4 and reencode(v3, 4) == v4
        assert reencode(v4, 3) == v3 and parse_record(reencode(v4, 1)) == parse_record(v2)
        assert record_layout(v4) == 4 and record_layout(v3) == 3
        r3, r4 = parse_record(v3), parse_record(v4)
        assert r4.layout == 4 and r4 == dataclasses.replace(r3, layout=4)


def test_v4_with_an_inconsistent_tx_is_refused() -> None:
    good = "150 33 -125 | 210 -34 140 15 -4 right 0 pre passes"
    assert parse_record(good).lon == pytest.approx(21.0)
    with pytest.raises(ValueError, match="does not follow"):
        parse_record(good.replace(" 15 ", " 16 "))
    with pytest.raises(ValueError):
        parse_record("150 33 -125 | 210 -34 140 x -4 right 0 pre passes")
    with pytest.raises(ValueError, match="layout"):
        reencode(good, 2)


def test_v4_training_preset_reads_record_v4() -> None:
    assert column_serializer("record_v4").version == 4
    assert TRAIN_PRESETS["v4"] is TRAIN_V4 and TRAIN_PRESETS["v3"] is TRAIN_V3
    assert TRAIN_V4.record_column == "record_v4" and TRAIN_V4.prompt == TRAIN_V3.prompt
    assert TRAIN_V4.content_hash() != TRAIN_V3.content_hash()


def test_token_counts_v4_vs_v3(tokenizer) -> None:  # noqa: F811  (the fixture)
    """tx costs at most three SmolLM2 tokens per record (two digits and a space, or one for the cap's)."""
    extra = []
    for a, e, pi in _random_cases(200, seed=8):
        n3 = len(tokenizer.encode(serialize(a, e, pi, V3), add_special_tokens=False))
        n4 = len(tokenizer.encode(serialize(a, e, pi, V4), add_special_tokens=False))
        extra.append(n4 - n3)
    assert 1 <= min(extra) and max(extra) <= 3


def test_jitter_moves_only_the_numbers_by_the_stated_noise() -> None:
    from intentgate.serialize import JITTER_SD, jitter_record

    rec = "150 33 -125 | 210 -34 140 15 -4 right 0 pre passes"
    assert jitter_record(rec, 0.0, np.random.default_rng(0)) == rec
    fields = ("speed", "offset", "lat_rate", "lon", "lat", "closing", "tx", "heading")

    def nums(r: str) -> dict[str, int]:
        ego, agent = r.split(" | ")
        return dict(zip(fields, map(int, ego.split() + agent.split()[:5]), strict=True))

    base = nums(rec)
    rng = np.random.default_rng(1)
    moved = [jitter_record(rec, 2.0, rng) for _ in range(4000)]
    for r in moved[:200]:
        p = parse_record(r)  # tx is recomputed: a v4 record that parses
        assert p.layout == 4 and (p.lane, p.occluded, p.phase, p.pi_pred) == ("right", False, "pre", "passes_clear")
    vals = {k: np.array([nums(r)[k] for r in moved]) for k in fields}
    for k, sd in JITTER_SD.items():
        if k not in vals:  # a v5 rate: tests/test_serialize_v5.py
            continue
        d = vals[k] - base[k]
        assert abs(d.mean()) < 0.15 * sd and d.std() == pytest.approx(2.0 * sd, rel=0.1), k
    assert vals["tx"].min() < base["tx"] < vals["tx"].max()
    noisy = jitter_record("150 33 -125 | noise -34 140 noise -4 right 0 pre passes", 1.0, rng).split()
    assert noisy[4] == noisy[7] == NOISE
    v3 = jitter_record("150 33 -125 | 210 -34 140 -4 right 0 pre passes", 1.0, rng)
    assert parse_record(v3).layout == 3


def test_jitter_refuses_the_keyed_layout_and_bad_scales() -> None:
    from intentgate.serialize import jitter_record

    e = EgoState(15.0, 0.33, -1.25)
    a = AgentDescriptor("1", 21.0, -3.44, 14.0, -4.0, "right", False, "pre")
    with pytest.raises(ValueError, match="compact"):
        jitter_record(serialize(a, e, "passes_clear", V1), 1.0, np.random.default_rng(0))
    for bad in (-1.0, math.nan):
        with pytest.raises(ValueError, match="jitter"):
            jitter_record(serialize(a, e, "passes_clear", V4), bad, np.random.default_rng(0))
    with pytest.raises(ValueError, match="compact"):
        dataclasses.replace(TRAIN_V4, record_column="record_v1", jitter=1.0)
    assert dataclasses.replace(TRAIN_V4, jitter=0.0).content_hash() == TRAIN_V4.content_hash()
    assert dataclasses.replace(TRAIN_V4, jitter=1.0).content_hash() != TRAIN_V4.content_hash()


def test_mirror_negates_the_lateral_fields_swaps_the_sides_and_is_its_own_inverse() -> None:
    from intentgate.serialize import mirror_record, reencode

    e = EgoState(15.0, 0.33, -1.25)
    for lane, lat, heading in (("right", -3.44, -4.0), ("left", 3.5, 12.0), ("oncoming", 3.6, 180.0),
                               ("ego", 0.2, -1.0)):
        a = AgentDescriptor("1", 21.0, lat, 14.0, heading, lane, True, "during")
        for cfg in (V4, dataclasses.replace(V4, version=3)):
            rec = serialize(a, e, "closes_gap", cfg)
            m = mirror_record(rec)
            assert mirror_record(m) == rec
            p, q = parse_record(rec), parse_record(m)
            assert q.layout == p.layout
            assert (q.ego_offset, q.ego_lat_rate, q.lat, q.heading) == (-p.ego_offset, -p.ego_lat_rate, -p.lat,
                                                                        -p.heading)
            assert (q.ego_speed, q.lon, q.closing, q.occluded, q.phase, q.pi_pred) == \
                (p.ego_speed, p.lon, p.closing, p.occluded, p.phase, p.pi_pred)
            assert q.lane == {"left": "right", "right": "left"}.get(p.lane, p.lane)
            if p.layout == 4:
                assert m.split()[7] == rec.split()[7]  # tx: lon and closing are unchanged
    noisy = "150 33 -125 | noise noise 140 noise 7 right 0 pre passes"
    assert mirror_record(noisy) == "150 -33 125 | noise noise 140 noise -7 left 0 pre passes"
    assert mirror_record("0 0 0 | 5 0 0 99 0 ego 0 pre ambiguous") == "0 0 0 | 5 0 0 99 0 ego 0 pre ambiguous"
    with pytest.raises(ValueError, match="compact"):
        mirror_record(reencode(noisy, 1))


def test_mirror_probability_is_validated_and_hash_neutral_at_zero() -> None:
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match="mirror"):
            dataclasses.replace(TRAIN_V4, mirror=bad)
    with pytest.raises(ValueError, match="compact"):
        dataclasses.replace(TRAIN_V4, record_column="record_v1", mirror=0.5)
    assert dataclasses.replace(TRAIN_V4, mirror=0.0).content_hash() == TRAIN_V4.content_hash()
    assert dataclasses.replace(TRAIN_V4, mirror=0.5).content_hash() != TRAIN_V4.content_hash()
