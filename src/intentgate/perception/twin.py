"""Digital twin: a bird's-eye view of the road corridor with the tracked agents, per frame.

The corridor is centred on the perceived ego lane with a fixed half-width (half the clip lane width,
paper §III-A); neighbouring lanes are drawn at whole lane widths. The ego sits at the bottom, offset
from the corridor centre by its lane offset. Agents are rectangles of their class size at their
descriptor position; occluded agents are outlined only, noise-range agents are grey.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .measure import FrameRecord

#: BGR colours per lane label.
LANE_COLOURS: dict[str, tuple[int, int, int]] = {
    "ego": (40, 40, 230),
    "left": (230, 160, 40),
    "right": (60, 200, 60),
    "oncoming": (200, 60, 200),
    "offroad": (120, 120, 120),
    "unknown": (160, 160, 160),
}


@dataclass(frozen=True, slots=True)
class TwinView:
    """Extent and size of the bird's-eye image."""

    ahead_m: float = 60.0  # m shown ahead of the ego
    behind_m: float = 10.0  # m shown behind the ego
    half_lateral_m: float = 10.0  # m shown either side of the corridor centre
    width_px: int = 220
    height_px: int = 440

    def to_px(self, x: float, y_rel: float) -> tuple[int, int]:
        """Pixel (col, row) of a point x m ahead, y_rel m left of the corridor centre."""
        sx = self.width_px / (2 * self.half_lateral_m)
        sy = self.height_px / (self.ahead_m + self.behind_m)
        return int(round(self.width_px / 2 - y_rel * sx)), int(round(self.height_px - (x + self.behind_m) * sy))


def render_twin(rec: FrameRecord, lane_width_m: float | None, view: TwinView = TwinView(),
                caption: bool = True) -> np.ndarray:
    """Bird's-eye corridor image of one frame (``caption``: write "bird's-eye corridor" in a bottom strip).

    Returns:
        (view.height_px, view.width_px, 3) uint8 BGR.
    """
    import cv2

    img = np.full((view.height_px, view.width_px, 3), 235, np.uint8)
    w = lane_width_m if lane_width_m and lane_width_m > 0 else 3.6
    half = w / 2.0
    # road surface: two lanes either side of the ego lane (the layout is not perceived beyond the ego lane)
    (x0, _), (x1, _) = view.to_px(0, 2.5 * w), view.to_px(0, -2.5 * w)
    cv2.rectangle(img, (x0, 0), (x1, view.height_px), (90, 90, 90), -1)
    (c0, _), (c1, _) = view.to_px(0, half), view.to_px(0, -half)
    cv2.rectangle(img, (c0, 0), (c1, view.height_px), (110, 110, 110), -1)  # the trusted corridor
    for k, style in ((-2.5, "solid"), (-1.5, "dash"), (-0.5, "dash"), (0.5, "dash"), (1.5, "dash"),
                     (2.5, "solid")):
        col, _ = view.to_px(0, k * w)
        if style == "solid":
            cv2.line(img, (col, 0), (col, view.height_px), (255, 255, 255), 2)
        else:
            for r in range(0, view.height_px, 24):
                cv2.line(img, (col, r), (col, r + 12), (255, 255, 255), 2)
    for xm in range(10, int(view.ahead_m) + 1, 10):
        _, row = view.to_px(xm, 0)
        if row >= 10:  # a label cut by the top edge is left out
            cv2.putText(img, f"{xm}m", (2, row + 4), cv2.FONT_HERSHEY_PLAIN, 0.8, (30, 30, 30), 1)
    lane_c = -(rec.ego_lane_offset or 0.0)  # lane-centre lateral position relative to the ego, m
    ego_len, ego_w = 4.6, 1.85
    e0 = view.to_px(0.0, ego_w / 2 - lane_c)
    e1 = view.to_px(-ego_len, -ego_w / 2 - lane_c)
    cv2.rectangle(img, e0, e1, (0, 200, 255), -1)
    for a in rec.agents:
        d = a.descriptor
        y_rel = d.y - lane_c
        p0 = view.to_px(d.x + d.length / 2, y_rel + d.width / 2)
        p1 = view.to_px(d.x - d.length / 2, y_rel - d.width / 2)
        colour = (150, 150, 150) if a.range_noise else LANE_COLOURS.get(d.lane, (160, 160, 160))
        cv2.rectangle(img, p0, p1, colour, 1 if d.occluded else -1)
        cv2.putText(img, d.agent_id, (p1[0] + 2, p0[1] - 2), cv2.FONT_HERSHEY_PLAIN, 0.9, (255, 255, 255), 1)
    if caption:
        cv2.rectangle(img, (0, view.height_px - 16), (view.width_px, view.height_px), (235, 235, 235), -1)
        cv2.putText(img, "bird's-eye corridor", (4, view.height_px - 4), cv2.FONT_HERSHEY_PLAIN, 0.9,
                    (20, 20, 20), 1)
    return img
