"""Descriptor stage on hand-built tracks: closing speed, lanes, phases, occlusion, the JSON record."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from intentgate.perception import measure as desc
from intentgate.perception.config import DescriptorConfig
from intentgate.perception.detect import COCO_CLASSES
from intentgate.perception.ground import GroundPlane
from intentgate.perception.lanes import LaneFrame, LineFit
from intentgate.perception.track import Tracks
from intentgate.types import LANES, PHASES, RATE_WINDOW_S, AgentDescriptor

H, W = 540, 960
GP = GroundPlane(fx=800.0, fy=800.0, cx=480.0, horizon_v=300.0, height_m=1.2, max_range_m=50.0)
CFG = DescriptorConfig()
FPS = 25.0


def lane_frame(shift_px: float = 0.0) -> LaneFrame:
    """Straight boundaries through the vanishing point (480, 300), ±1.8 m at every range (3.6 m lane)."""
    # at row v the ground half-width 1.8 m spans 1.8·800/x = 1.8·800·(v−300)/(800·1.2) = 1.5·(v−300) px
    left = LineFit((0.0, -1.5, 480 + 450.0 + shift_px), (-1.5, 480 + 450.0 + shift_px), (330, 524), 500)
    right = LineFit((0.0, 1.5, 480 - 450.0 + shift_px), (1.5, 480 - 450.0 + shift_px), (330, 524), 500)
    return LaneFrame(True, left, right, True, True, (480.0 + shift_px, 300.0), ())


def box_at(x_contact: float, y_lat: float, width_m: float = 1.8, height_px: float = 40.0) -> list[float]:
    u, v = GP.to_image(x_contact, y_lat)
    half = 0.5 * width_m * GP.fx / x_contact
    return [u - half, v - height_px, u + half, v]


def tracks(*items: tuple[int, list[float], str]) -> Tracks:
    if not items:
        return Tracks(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), np.zeros(0, int), COCO_CLASSES)
    return Tracks(np.array([b for _, b, _ in items], float), np.full(len(items), 0.9),
                  np.array([COCO_CLASSES.index(c) for _, _, c in items]), np.array([i for i, _, _ in items]),
                  COCO_CLASSES)


def run(frames: list[Tracks], lane: LaneFrame | None = None, cfg: DescriptorConfig = CFG) -> list[desc.FrameRecord]:
    state, out = desc.DescriptorState(), []
    for i, tr in enumerate(frames):
        inp = desc.FrameInputs(i, i / FPS, (H, W), tr, lane or lane_frame(), GP, 0.0, 3.6)
        state, rec = desc.step(state, inp, cfg)
        out.append(rec)
    return out


def test_closing_speed_from_range_differences() -> None:
    # a car ahead in the ego lane, contact range 30 m → shrinking at 5 m/s
    frames = [tracks((7, box_at(30.0 - 5.0 * i / FPS, 0.0), "car")) for i in range(20)]
    recs = run(frames)
    a = recs[-1].agents[0].descriptor
    assert a.agent_id == "7" and a.lane == "ego" and a.phase == "pre" and not a.occluded
    assert a.closing_speed == pytest.approx(5.0, abs=0.2)
    assert a.x == pytest.approx(30.0 - 5.0 * 19 / FPS + 4.5 / 2, abs=0.1)  # centre = contact + length/2
    assert a.y == pytest.approx(0.0, abs=0.05)
    assert a.history_s == pytest.approx(19 / FPS)
    assert recs[0].agents[0].descriptor.closing_speed == 0.0  # too few samples yet


def test_lane_assignment_from_fitted_lines() -> None:
    frames = [tracks((1, box_at(20.0, 3.6), "car"), (2, box_at(20.0, -3.6), "truck"),
                     (3, box_at(20.0, 0.5), "car"), (4, box_at(20.0, 14.0), "car"))]
    got = {a.descriptor.agent_id: a.descriptor.lane for a in run(frames)[0].agents}
    assert got == {"1": "left", "2": "right", "3": "ego", "4": "offroad"}


def test_lane_assignment_without_a_fit_uses_the_clip_width() -> None:
    no_lane = LaneFrame(False, None, None, False, False, None, ())
    rec = run([tracks((1, box_at(20.0, 3.6), "car"), (2, box_at(20.0, 0.2), "car"))], no_lane)[0]
    assert not rec.lane_valid and rec.ego_lane_offset is None and rec.lane_center_offset is None
    assert {a.descriptor.agent_id: a.descriptor.lane for a in rec.agents} == {"1": "left", "2": "ego"}


def test_oncoming_vehicle_gets_heading_180() -> None:
    # closing at 45 m/s with the ego at 25 m/s: the other vehicle drives toward us at 20 m/s
    frames = [tracks((5, box_at(45.0 - 45.0 * i / FPS, 3.6), "car")) for i in range(20)]
    a = run(frames)[-1].agents[0].descriptor
    assert a.heading_offset == 180.0 and a.lane == "oncoming"
    assert a.closing_speed == pytest.approx(45.0, abs=1.0)


def test_leaving_the_view_sets_occluded_post_for_the_window() -> None:
    cfg = DescriptorConfig(post_window_s=0.4)
    frames = [tracks((9, box_at(12.0 - 0.4 * i, 3.6), "car")) for i in range(6)]
    # last observation touches the left border
    b = box_at(9.6, 3.6)
    b[0] = 0.0
    frames.append(tracks((9, b, "car")))
    frames += [tracks() for _ in range(15)]
    recs = run(frames, cfg=cfg)
    assert recs[6].agents[0].descriptor.phase == "during"
    post = [r.agents[0].descriptor for r in recs[7:] if r.agents]
    assert all(a.occluded and a.phase == "post" for a in post)
    # t0 = first frame after the track left; post lasts 0.4 s = 10 frames at 25 fps (inclusive)
    assert len(post) == 11
    xs = [a.x for a in post]
    assert all(x2 < x1 for x1, x2 in zip(xs, xs[1:], strict=False))  # extrapolated at the closing speed
    assert recs[-1].agents == ()


def test_track_lost_mid_view_is_not_reported_occluded() -> None:
    frames = [tracks((3, box_at(25.0, 0.0), "car")) for _ in range(5)] + [tracks() for _ in range(3)]
    recs = run(frames)
    assert all(r.agents == () for r in recs[5:])


def test_ego_offset_and_lane_centre_sign() -> None:
    # lane drawn 40 px to the right in the image: the lane centre is right of the ego → ego is left (+)
    rec = run([tracks()], lane_frame(shift_px=40.0))[0]
    v = CFG.ref_row * H
    expected = 40.0 * GP.height_m / (v - GP.horizon_v)  # f cancels
    assert rec.ego_lane_offset == pytest.approx(expected, abs=1e-6) and rec.ego_lane_offset > 0
    assert rec.lane_center_offset == pytest.approx(-expected, abs=1e-6)  # trusted centre is 0 here
    assert rec.lane_width_m == pytest.approx(3.6, abs=1e-6)


def test_above_horizon_box_is_dropped_not_nan() -> None:
    bad = [400.0, 250.0, 440.0, 299.0]  # bottom above the horizon: no finite range
    rec = run([tracks((1, bad, "car"), (2, box_at(20.0, 0.0), "car"))])[0]
    assert [a.descriptor.agent_id for a in rec.agents] == ["2"] and rec.dropped == 1
    text = json.dumps(rec.to_json(), allow_nan=False)
    assert "NaN" not in text and "Infinity" not in text


def test_far_range_is_flagged_noise_but_kept() -> None:
    rec = run([tracks((1, box_at(70.0, 0.0), "car"))])[0]
    assert rec.agents[0].range_noise and rec.agents[0].descriptor.x > 50


def test_json_record_schema_and_agent_descriptors() -> None:
    frames = [tracks((1, box_at(30.0 - 0.2 * i, 3.6), "car"), (2, box_at(40.0, -3.6), "bus")) for i in range(8)]
    for rec in run(frames):
        obj = json.loads(json.dumps(rec.to_json(), allow_nan=False))
        assert list(obj) == ["frame", "t", "lane_valid", "lane_center_offset", "ego_lane_offset", "ego_speed",
                             "agents"]
        for a in obj["agents"]:
            assert list(a) == ["agent_id", "x", "y", "closing_speed", "heading_offset", "lane", "occluded",
                               "phase", "length", "width", "history_s", "lateral_rate", "speed_rate",
                               "closing_rate"]
            d = AgentDescriptor(**a)
            assert d.lane in LANES and d.phase in PHASES and all(
                math.isfinite(v) for v in (d.x, d.y, d.closing_speed))
    assert run(frames)[0].agents[1].descriptor.length == 12.0  # bus size from the class table


def test_slope_reference() -> None:
    assert desc.slope([0, 1, 2], [1, 3, 5]) == pytest.approx(2.0)
    assert desc.slope([1.0], [3.0]) == 0.0
    assert desc.slope([1.0, 1.0], [3.0, 4.0]) == 0.0


def car_box(x_rear: float, y_center: float, length: float = 4.5, width: float = 1.8,
            height: float = 1.5) -> list[float]:
    """Pixel box of a car cuboid (rear at range ``x_rear``, centre at lateral ``y_center``) over flat ground.

    Beside the lane centre the box holds the rear face plus the flank facing the camera, which recedes
    toward the vanishing point on the box's inner side.
    """
    us, vs = [], []
    for x in (x_rear, x_rear + length):
        for y in (y_center - width / 2, y_center + width / 2):
            u, v = GP.to_image(x, y)
            us.append(u)
            vs += [v, v - height * GP.fy / x]
    return [min(us), min(vs), max(us), max(vs)]


@pytest.mark.parametrize(("x_rear", "y_true"), [(10.0, 3.5), (10.0, -3.5), (20.0, 3.5), (20.0, -3.5), (35.0, 3.5),
                                               (35.0, -3.5), (20.0, 7.0), (35.0, -7.0)])
def test_adjacent_lane_cuboid_lateral_is_near_the_lane_offset(x_rear: float, y_true: float) -> None:
    box = car_box(x_rear, y_true)
    assert 0 < box[0] and box[2] < W - 1  # fully in view
    a = run([tracks((1, box, "car"))])[0].agents[0].descriptor
    assert a.y == pytest.approx(y_true, abs=0.25)
    assert a.x == pytest.approx(x_rear + 2.25, abs=0.05)  # range from the bottom edge, as before
    assert a.lane == ("left" if y_true > 0 else "right")
    # the v1 bottom centre and the inner corner both read the car nearer the lane centre (the flank)
    for mode in ("bottom-centre", "inner-corner"):
        old = run([tracks((1, box, "car"))], cfg=DescriptorConfig(lateral_contact=mode))[0].agents[0].descriptor
        assert abs(old.y) < abs(y_true) - 0.1


def test_border_clipped_adjacent_car_uses_the_inner_corner() -> None:
    box = car_box(6.0, 3.5)
    assert box[0] < 0
    box[0] = 0.0  # the detector's box stops at the image border
    a = run([tracks((1, box, "car"))])[0].agents[0].descriptor
    assert a.lane == "left" and a.phase == "during"
    # no outer corner in view: the inner-corner fallback still reads the flank's far end (biased inward,
    # ~1.1 m at 6 m range), unlike the clipped box's bottom centre it does not move with the clipping
    assert a.y == pytest.approx(3.5, abs=1.2)


def test_far_border_clipped_box_stays_pre_near_one_is_during() -> None:
    far = box_at(18.0, 6.0)
    far[0] = 0.0
    near = box_at(9.0, 3.6)
    near[0] = 0.0
    rec = run([tracks((1, far, "car"), (2, near, "car"))])[0]
    got = {a.descriptor.agent_id: a.descriptor.phase for a in rec.agents}
    assert got == {"1": "pre", "2": "during"}
    v1 = DescriptorConfig(during_edge_range_m=None)  # perception-v1: any border box is `during`
    assert {a.descriptor.phase for a in run([tracks((1, far, "car"))], cfg=v1)[0].agents} == {"during"}


def test_lateral_rate_is_robust_to_box_jitter() -> None:
    # an adjacent-lane car holding its lane, box edges jittering by ±3 px: the forecast's 0.4 m/s
    # "moving toward the ego lane" threshold must not fire from the noise
    rng_ = np.random.default_rng(0)
    frames = []
    for _ in range(60):
        b = np.array(box_at(20.0, 3.6)) + rng_.choice([-3.0, 0.0, 3.0], size=4) * np.array([1, 0, 1, 0])
        b[3] += rng_.choice([-1.0, 0.0, 1.0])
        frames.append(tracks((1, list(b), "car")))
    new = [abs(r.agents[0].descriptor.lateral_rate) for r in run(frames)[30:]]
    old_cfg = DescriptorConfig(lateral_rate_window_s=0.6, lateral_rate_estimator="least-squares")
    old = [abs(r.agents[0].descriptor.lateral_rate) for r in run(frames, cfg=old_cfg)[30:]]
    assert max(new) < 0.4 and float(np.median(new)) < float(np.median(old))
    # a real drift of 0.8 m/s toward the ego lane is still reported
    drift = [tracks((1, box_at(20.0, 3.6 - 0.8 * i / FPS), "car")) for i in range(40)]
    assert run(drift)[-1].agents[0].descriptor.lateral_rate == pytest.approx(-0.8, abs=0.05)


def test_theil_sen_and_config_choices() -> None:
    assert desc.theil_sen([0, 1, 2, 3], [0, 1, 100, 3]) == pytest.approx(1.0)
    assert desc.theil_sen([1.0], [2.0]) == 0.0 and desc.theil_sen([1.0, 1.0], [2.0, 3.0]) == 0.0
    with pytest.raises(ValueError):
        DescriptorConfig(lateral_contact="centre")
    with pytest.raises(ValueError):
        DescriptorConfig(lateral_rate_estimator="mean")
    with pytest.raises(ValueError):
        DescriptorConfig(during_edge_range_m=0.0)
    from intentgate.perception.config import PERCEPTION_V1, PERCEPTION_V2
    assert PERCEPTION_V1.content_hash() != PERCEPTION_V2.content_hash()
    assert PERCEPTION_V2.descriptors.lateral_contact == "outer-corner"


def decelerating_lead(n: int, decel: float = 3.0, x0: float = 40.0) -> list[Tracks]:
    """A car ahead in the ego lane, 5 m/s slower than the nominal 25 m/s ego at t = 0 and braking at ``decel``
    m/s²: contact range x0 - 5 t - decel t² / 2, closing speed 5 + decel t, own speed 20 - decel t."""
    return [tracks((4, box_at(x0 - 5.0 * (i / FPS) - 0.5 * decel * (i / FPS) ** 2, 0.0), "car")) for i in range(n)]


def test_v5_rates_of_a_braking_lead_car() -> None:
    recs = run(decelerating_lead(50))
    ds = [r.agents[0].descriptor for r in recs]
    # the closing-speed fit has its full 0.6 s window from frame 15; that history spans RATE_WINDOW_S 0.5 s
    # = 12.5 frame periods later, so frame 28 (t = 1.12 s) is the first with known rates
    first = math.ceil(CFG.rate_window_s * FPS) + math.ceil(RATE_WINDOW_S * FPS)
    assert first == 28
    assert all(d.speed_rate is None and d.closing_rate is None for d in ds[:first])
    assert all(d.speed_rate is not None and d.closing_rate is not None for d in ds[first:])
    # noise-free boxes: the closing speed (a least-squares slope of a quadratic range) grows at exactly the
    # braking rate; tolerance 0.05 m/s² (float round-off of the ground-plane inversion only)
    for d in ds[first:]:
        assert d.closing_rate == pytest.approx(3.0, abs=0.05)  # + = closing faster
        assert d.speed_rate == pytest.approx(-3.0, abs=0.05)  # the lead car slows down
        assert d.heading_offset == 0.0 and d.lane == "ego"
    assert ds[-1].closing_speed == pytest.approx(5.0 + 3.0 * (49 / FPS - 0.5 * CFG.rate_window_s), abs=0.05)
    # a constant-speed lead has zero rates
    steady = run([tracks((4, box_at(40.0 - 5.0 * i / FPS, 0.0), "car")) for i in range(30)])[-1].agents[0].descriptor
    assert steady.closing_rate == pytest.approx(0.0, abs=0.05) and steady.speed_rate == pytest.approx(0.0, abs=0.05)


def test_v5_speed_rate_sign_of_an_oncoming_car_and_json() -> None:
    # oncoming car accelerating toward us at 2 m/s²: closing 30 + 2 t, own speed |25 - closing| = 5 + 2 t
    frames = [tracks((5, box_at(55.0 - 30.0 * (i / FPS) - (i / FPS) ** 2, 3.6), "car")) for i in range(35)]
    recs = run(frames)
    a = recs[-1].agents[0].descriptor
    assert a.heading_offset == 180.0
    assert a.closing_rate == pytest.approx(2.0, abs=0.1) and a.speed_rate == pytest.approx(2.0, abs=0.1)
    obj = json.loads(json.dumps(recs[-1].to_json(), allow_nan=False))["agents"][0]
    assert obj["speed_rate"] == round(a.speed_rate, desc.DECIMALS)
    assert json.loads(json.dumps(recs[0].to_json()))["agents"][0]["closing_rate"] is None  # unknown → null


def test_v5_rates_are_held_while_the_track_is_out_of_view() -> None:
    frames = decelerating_lead(35, x0=20.0)
    b = list(frames[-1].xyxy[0])
    b[3] = H - 1.0  # last box touches the bottom border: the car leaves the view
    frames[-1] = tracks((4, b, "car"))
    frames += [tracks() for _ in range(5)]
    recs = run(frames)
    last_seen = recs[34].agents[0].descriptor
    assert last_seen.closing_rate is not None and last_seen.speed_rate is not None
    held = [r.agents[0].descriptor for r in recs[35:]]
    assert held and all(d.occluded and d.phase == "post" for d in held)
    assert all(d.closing_rate == last_seen.closing_rate and d.speed_rate == last_seen.speed_rate for d in held)


def test_past_rate_window_rules() -> None:
    line = [(i / 30.0, 2.0 * i / 30.0) for i in range(31)]
    assert desc.past_rate(line, 1.0) == pytest.approx(2.0)
    assert desc.past_rate(line[-15:], 1.0) is None  # spans 14/30 s < RATE_WINDOW_S
    assert desc.past_rate([(0.0, 0.0), (0.5, 1.0)], 0.5) is None  # fewer than 3 samples in the window
    jitter = [(t, v + (5.0 if k == 20 else 0.0)) for k, (t, v) in enumerate(line)]
    assert desc.past_rate(jitter, 1.0) == pytest.approx(2.0)  # one outlier: Theil-Sen keeps the slope
