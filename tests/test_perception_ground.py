"""Ground-plane maths against hand-computed reference values (no data needed)."""

from __future__ import annotations

import math

import pytest

from intentgate.perception.config import CameraConfig
from intentgate.perception.ground import GroundPlane, estimate_horizon, focal_from_fov, make_ground_plane


def _gp(**kw: float) -> GroundPlane:
    base = dict(fx=800.0, fy=800.0, cx=480.0, horizon_v=300.0, height_m=1.2, max_range_m=50.0)
    base.update(kw)
    return GroundPlane(**base)  # type: ignore[arg-type]


def test_range_reference_values() -> None:
    gp = _gp()
    # x = fy·h / (v − v_h): 800·1.2/40 = 24 m; 800·1.2/240 = 4 m; 800·1.2/16 = 60 m
    assert gp.to_ground(480.0, 340.0)[0] == pytest.approx(24.0)
    assert gp.to_ground(480.0, 540.0)[0] == pytest.approx(4.0)
    x, _, noise = gp.to_ground(480.0, 316.0)
    assert x == pytest.approx(60.0) and noise  # beyond the 50 m bound → flagged


def test_lateral_sign_and_value() -> None:
    gp = _gp()
    # 100 px right of the principal point at 24 m: y = −100·24/800 = −3.0 m (right is negative)
    x, y, noise = gp.to_ground(580.0, 340.0)
    assert (x, y, noise) == (pytest.approx(24.0), pytest.approx(-3.0), False)
    assert gp.to_ground(380.0, 340.0)[1] == pytest.approx(3.0)


def test_roundtrip_image_ground() -> None:
    gp = _gp(fx=831.4, fy=831.4, horizon_v=304.7)
    for x, y in [(5.0, 1.75), (12.5, -3.6), (40.0, 0.0)]:
        u, v = gp.to_image(x, y)
        xr, yr, _ = gp.to_ground(u, v)
        assert (xr, yr) == (pytest.approx(x), pytest.approx(y))


def test_lane_width_is_focal_independent() -> None:
    # 594 px at row 500 with the horizon at 305: 594·1.2/195 = 3.6554 m whatever the focal length
    for f in (600.0, 831.4, 1200.0):
        assert _gp(fx=f, fy=f, horizon_v=305.0).width_m(594.0, 500.0) == pytest.approx(3.65538, abs=1e-4)


def test_above_horizon_has_no_range() -> None:
    x, y, noise = _gp().to_ground(480.0, 299.0)
    assert math.isinf(x) and math.isnan(y) and noise


def test_focal_from_fov_reference() -> None:
    # 90° over 960 px: f = 480 / tan 45° = 480
    assert focal_from_fov(960, 90.0) == pytest.approx(480.0)
    assert focal_from_fov(960, 60.0) == pytest.approx(831.384, abs=1e-3)


def test_horizon_median_rejects_outliers_and_falls_back() -> None:
    cfg = CameraConfig()
    vps = [(480.0, 300.0 + d) for d in (-2, -1, 0, 1, 2, 0, 1)] + [(480.0, 420.0), None, (0.0, 10.0)]
    v, n = estimate_horizon(vps, 540, cfg)
    assert v == pytest.approx(300.0) and n == 7  # 420 is > 3 MAD off, 10 is outside the band
    v, n = estimate_horizon([None, (480.0, 300.0)], 540, cfg)
    assert n == 0 and v == pytest.approx(cfg.default_horizon * 540)


def test_make_ground_plane_uses_intrinsics_when_given() -> None:
    gp = make_ground_plane((540, 960), 305.0, CameraConfig(fx=1000.0, cx=470.0, height_m=1.5))
    assert (gp.fx, gp.fy, gp.cx, gp.height_m) == (1000.0, 1000.0, 470.0, 1.5)
    gp = make_ground_plane((540, 960), 305.0, CameraConfig())
    assert gp.fx == pytest.approx(831.384, abs=1e-3) and gp.cx == 480.0


def test_camera_config_validates() -> None:
    with pytest.raises(ValueError):
        CameraConfig(height_m=0.0)
    with pytest.raises(ValueError):
        CameraConfig(hfov_deg=200.0)
