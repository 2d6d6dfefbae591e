import pytest

from intentgate.config import ForecastConfig, SerializerConfig
from intentgate.forecast import ego_forecast, forecast
from intentgate.serialize import NOISE, parse_record, serialize
from intentgate.types import AgentDescriptor, EgoState

EGO = EgoState(20.0, -0.1, 0.0)


def agent(**kw):
    base = dict(agent_id="1", x=10.0, y=3.4, closing_speed=5.0, heading_offset=180.0, lane="oncoming",
                occluded=False, phase="pre")
    base.update(kw)
    return AgentDescriptor(**base)


def test_fixed_schema_exact_text():
    txt = serialize(agent(x=12.04, closing_speed=39.76), EGO, "passes_clear", SerializerConfig(version=1))
    assert txt == ("ego speed=+20.0m/s offset=-0.10m lat_rate=+0.00m/s | agent lon=+12.0m lat=+3.4m "
                   "closing=+39.8m/s heading=+180deg lane=oncoming occluded=0 phase=pre | pi_pred=passes_clear")


def test_v1_prints_implausible_v2_marks_noise():
    a = agent(x=95.0, closing_speed=299.7)
    v1 = serialize(a, EGO, "passes_clear", SerializerConfig(version=1))
    v2 = serialize(a, EGO, "passes_clear", SerializerConfig(version=2))
    assert "closing=+299.7m/s" in v1 and "lon=+95.0m" in v1
    assert f"closing={NOISE}" in v2 and f"lon={NOISE}" in v2
    r = parse_record(v2)
    assert r.closing is None and r.lon is None and r.lat == pytest.approx(3.4)


def test_roundtrip_parse():
    a = agent(x=-3.5, y=-0.9, closing_speed=-2.25, heading_offset=-4.0, lane="ego", occluded=True, phase="post")
    r = parse_record(serialize(a, EgoState(15.0, 0.33, -1.25), "closes_gap", SerializerConfig()))
    assert (r.lon, r.lat, r.heading, r.lane, r.occluded, r.phase, r.pi_pred) == \
        (-3.5, -0.9, -4.0, "ego", True, "post", "closes_gap")
    assert r.ego_offset == pytest.approx(0.33) and r.ego_lat_rate == pytest.approx(-1.25)


def test_parse_rejects_malformed():
    with pytest.raises(ValueError):
        parse_record("ego speed=fast")
    with pytest.raises(ValueError):
        serialize(agent(), EGO, "wobbles", SerializerConfig())


CFG = ForecastConfig()


@pytest.mark.parametrize("kw,ego_rate,expected", [
    (dict(history_s=0.1), 0.0, "ambiguous"),
    (dict(lane="unknown"), 0.0, "ambiguous"),
    (dict(), 0.9, "crosses_lane"),
    (dict(), -0.9, "crosses_lane"),
    (dict(lane="right", y=-3.5, heading_offset=2.0, lateral_rate=0.8), 0.0, "crosses_lane"),
    (dict(lane="right", y=-3.5, heading_offset=0.0, lateral_rate=-0.8), 0.0, "passes_clear"),
    (dict(lane="ego", y=0.0, heading_offset=0.0, closing_speed=0.0), 0.0, "closes_gap"),
    (dict(lane="ego", y=0.0, heading_offset=0.0, closing_speed=-3.0), 0.0, "opens_gap"),
    (dict(), 0.0, "passes_clear"),
])
def test_forecast_rules(kw, ego_rate, expected):
    assert forecast(agent(**kw), EgoState(20.0, 0.0, ego_rate), CFG) == expected


def test_threshold_is_strict():
    assert forecast(agent(), EgoState(20.0, 0.0, 0.6), CFG) == "passes_clear"
    assert ego_forecast(EgoState(20.0, 0.0, 0.61), CFG) == "crosses_lane"
    assert ego_forecast(EgoState(20.0, 0.0, 0.0), CFG) == "ambiguous"


def test_far_agent_with_lateral_rate_does_not_cross():
    far = agent(lane="left", y=9.0, heading_offset=0.0, lateral_rate=-0.8, width=1.8)
    near = agent(lane="left", y=3.5, heading_offset=0.0, lateral_rate=-0.8, width=1.8)
    assert forecast(far, EgoState(20.0, 0.0, 0.0), CFG) == "passes_clear"
    assert forecast(near, EgoState(20.0, 0.0, 0.0), CFG) == "crosses_lane"
    v1 = ForecastConfig(version=1)
    assert forecast(far, EgoState(20.0, 0.0, 0.0), v1) == "crosses_lane"
