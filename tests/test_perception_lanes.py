"""Lane fits and vanishing points: synthetic frames (exact) and the shared stills (hand-measured).

Reference pixel positions on the stills were read by hand from 3-6x zoomed crops with a 10 px grid
(centre of the painted line at the given row); the vanishing points are the intersections of those
hand-measured lines. Tolerances: ±12 px on positions, ±15 px on the vanishing-point row.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from intentgate.perception import lanes
from intentgate.perception.config import LaneConfig

cv2 = pytest.importorskip("cv2")

DATA = Path(os.environ.get("INTENTGATE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
IMAGES = DATA / "video" / "images"

#: image → ({row: left x}, {row: right x}, (vp_u, vp_v)) measured by hand.
HAND = {
    "solidWhiteRight.jpg": ({400: 348, 420: 318}, {450: 705, 500: 792}, (473, 317)),
    "solidYellowLeft.jpg": ({400: 345, 450: 280, 500: 207}, {430: 675, 450: 705, 470: 737}, (480, 305)),
}


def _still(name: str) -> np.ndarray:
    p = IMAGES / name
    if not p.is_file():
        pytest.skip(f"shared still image absent: {p} (set INTENTGATE_DATA)")
    im = cv2.imread(str(p))
    assert im is not None
    return im


def synthetic_road(h: int = 540, w: int = 960, vp: tuple[float, float] = (480.0, 300.0),
                   left_bottom: float = 150.0, right_bottom: float = 840.0, yellow: bool = True,
                   dashed: bool = False) -> np.ndarray:
    """Dark road with two painted boundaries converging on ``vp``."""
    img = np.full((h, w, 3), 70, np.uint8)
    img[: int(vp[1])] = (200, 170, 120)  # sky
    col_l = (0, 210, 230) if yellow else (240, 240, 240)
    for xb, col in ((left_bottom, col_l), (right_bottom, (245, 245, 245))):
        ys = np.arange(int(vp[1]) + 15, h)
        xs = vp[0] + (xb - vp[0]) * (ys - vp[1]) / (h - vp[1])
        for y, x in zip(ys, xs, strict=True):
            if dashed and col == col_l and (y // 30) % 2:
                continue
            half = max(1, int(round(1 + 8 * (y - vp[1]) / (h - vp[1]))))
            img[y, int(round(x)) - half: int(round(x)) + half + 1] = col
    return img


def test_synthetic_road_fits_exact_lines_and_vp() -> None:
    img = synthetic_road()
    lf = lanes.fit_image(img, LaneConfig())
    assert lf.valid and lf.fresh_left and lf.fresh_right
    assert lf.vp is not None
    assert lf.vp[0] == pytest.approx(480.0, abs=3) and lf.vp[1] == pytest.approx(300.0, abs=3)
    assert float(lf.left.line_x(539)) == pytest.approx(150.0, abs=3)
    assert float(lf.right.line_x(539)) == pytest.approx(840.0, abs=3)
    assert float(lf.width_px(539)) == pytest.approx(690.0, abs=5)


def test_dashed_white_left_line_is_fitted() -> None:
    lf = lanes.fit_image(synthetic_road(yellow=False, dashed=True), LaneConfig())
    assert lf.valid
    assert float(lf.left.line_x(500)) == pytest.approx(480 + (150 - 480) * 200 / 240, abs=4)


@pytest.mark.parametrize("frame", [np.zeros((540, 960, 3), np.uint8), np.full((540, 960, 3), 255, np.uint8)])
def test_frames_without_lanes_are_invalid(frame: np.ndarray) -> None:
    lf = lanes.fit_image(frame, LaneConfig())
    assert not lf.valid and lf.left is None and lf.right is None and lf.vp is None
    assert lf.center_x(500) is None and lf.width_px(500) is None


def test_hold_then_drop_when_lanes_vanish() -> None:
    cfg = LaneConfig(hold_frames=3)
    road, dark = synthetic_road(), np.zeros((540, 960, 3), np.uint8)
    state = lanes.LaneState()
    state, lf = lanes.step(state, road, cfg)
    assert lf.valid
    seen = []
    for _ in range(5):
        state, lf = lanes.step(state, dark, cfg)
        seen.append((lf.valid, lf.vp is None))
    # held (valid, but no fresh vanishing point) for hold_frames, then invalid
    assert seen == [(True, True)] * 3 + [(False, True)] * 2
    state, lf = lanes.step(state, road, cfg)
    assert lf.valid and lf.vp is not None


def test_smoothing_damps_a_one_frame_jump() -> None:
    cfg = LaneConfig()
    state = lanes.LaneState()
    for _ in range(3):
        state, _ = lanes.step(state, synthetic_road(), cfg)
    # the right line jumps 120 px at the bottom for one frame: rejected as an outlier, held instead
    state, lf = lanes.step(state, synthetic_road(right_bottom=960.0), cfg)
    assert float(lf.right.line_x(539)) == pytest.approx(840.0, abs=4)


def test_second_order_fit_follows_a_curve() -> None:
    img = np.full((540, 960, 3), 70, np.uint8)
    ys = np.arange(330, 530)
    for y in ys:
        xl = 470 - 1.4 * (y - 300) + 0.004 * (y - 300) ** 2
        xr = 500 + 1.4 * (y - 300) + 0.004 * (y - 300) ** 2
        for x in (xl, xr):
            img[y, int(x) - 4: int(x) + 5] = 245
    lf = lanes.fit_image(img, LaneConfig(order=2))
    assert lf.valid
    y = 500.0
    assert float(lf.right.x_at(y)) == pytest.approx(500 + 1.4 * 200 + 0.004 * 200**2, abs=4)
    assert lf.right.coeffs[0] == pytest.approx(0.004, abs=0.0015)
    lf1 = lanes.fit_image(img, LaneConfig(order=1))
    assert lf1.right.coeffs[0] == 0.0


@pytest.mark.parametrize("name", sorted(HAND))
def test_stills_against_hand_measured_lines(name: str) -> None:
    im = _still(name)
    left_ref, right_ref, (vu, vv) = HAND[name]
    lf = lanes.fit_image(im, LaneConfig())
    assert lf.valid, f"{name}: no lane fit"
    for y, x in left_ref.items():
        assert float(lf.left.x_at(y)) == pytest.approx(x, abs=12), f"{name} left at row {y}"
    for y, x in right_ref.items():
        assert float(lf.right.x_at(y)) == pytest.approx(x, abs=12), f"{name} right at row {y}"
    assert lf.vp is not None
    assert lf.vp[1] == pytest.approx(vv, abs=15) and lf.vp[0] == pytest.approx(vu, abs=25)


def test_all_960_stills_have_a_plausible_vanishing_point() -> None:
    names = ["solidWhiteCurve.jpg", "solidWhiteRight.jpg", "solidYellowCurve.jpg", "solidYellowCurve2.jpg",
             "solidYellowLeft.jpg", "whiteCarLaneSwitch.jpg"]
    rows = []
    for n in names:
        lf = lanes.fit_image(_still(n), LaneConfig())
        assert lf.valid and lf.vp is not None, n
        rows.append(lf.vp[1])
    # the same camera rig: the horizon sits near row 300-320 on every still (visual horizon ≈ 305)
    assert max(rows) - min(rows) < 20 and 290 < float(np.median(rows)) < 325
