"""Pinhole ground plane anchored on the lane vanishing point.

A camera at height ``h`` over flat ground, optical axis level with the road except for a pitch that
moves the horizon to row ``v_h`` (small-angle model: the horizon row is taken from the clip's lane
vanishing points, not from ``cy``). A ground point seen at pixel ``(u, v)`` below the horizon lies at

    range   x = f_y · h / (v − v_h)            (m, + ahead)
    lateral y = −(u − c_x) · x / f_x           (m, + left)

so a lane of ``w`` px at row ``v`` is ``w · h · f_y / (f_x (v − v_h))`` m wide: independent of the
focal length when pixels are square. Ranges beyond ``max_range_m`` are flagged as noise.

>>> gp = GroundPlane(fx=800.0, fy=800.0, cx=480.0, horizon_v=300.0, height_m=1.2, max_range_m=50.0)
>>> gp.to_ground(480.0, 340.0)
(24.0, -0.0, False)
>>> round(gp.width_m(600.0, 500.0), 3)
3.6
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .config import CameraConfig


@dataclass(frozen=True, slots=True)
class GroundPlane:
    """Calibrated ground plane of one clip."""

    fx: float  # px, horizontal focal length
    fy: float  # px, vertical focal length
    cx: float  # px, principal-point column (camera on the ego centre line)
    horizon_v: float  # px, horizon row
    height_m: float  # m, camera height above the road
    max_range_m: float = 50.0  # m, beyond → noise flag
    min_rows_below_horizon: float = 2.0  # px, closer to the horizon → no range

    def to_ground(self, u: float, v: float) -> tuple[float, float, bool]:
        """(range m, lateral m + left, noise flag) of the ground point under pixel (u, v).

        Returns ``(inf, nan, True)`` for points at or above the horizon band (no finite range).
        """
        dv = v - self.horizon_v
        if not (math.isfinite(u) and math.isfinite(v)) or dv < self.min_rows_below_horizon:
            return math.inf, math.nan, True
        x = self.fy * self.height_m / dv
        y = -(u - self.cx) * x / self.fx
        return x, y, x > self.max_range_m

    def row_at_range(self, x: float) -> float:
        """Image row (px) of the ground at range ``x`` m (inverse of `to_ground`)."""
        return self.horizon_v + self.fy * self.height_m / x

    def to_image(self, x: float, y: float) -> tuple[float, float]:
        """Pixel (u, v) of the ground point at range ``x`` m, lateral ``y`` m (+ left)."""
        return self.cx - y * self.fx / x, self.row_at_range(x)

    def width_m(self, width_px: float, v: float) -> float:
        """Metric width of a horizontal ground segment ``width_px`` px long at row ``v`` px."""
        dv = v - self.horizon_v
        if dv < self.min_rows_below_horizon:
            return math.nan
        return width_px * self.height_m * self.fy / (self.fx * dv)

    def lateral_m(self, u: float, v: float) -> float:
        """Lateral offset (m, + left) of the ground point under pixel (u, v)."""
        return self.to_ground(u, v)[1]


def focal_from_fov(width_px: int, hfov_deg: float) -> float:
    """Focal length px of a pinhole with horizontal field of view ``hfov_deg`` over ``width_px``.

    >>> round(focal_from_fov(960, 60.0), 1)
    831.4
    """
    return (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def estimate_horizon(vps: Iterable[tuple[float, float] | None], height_px: int, cfg: CameraConfig) -> \
        tuple[float, int]:
    """Clip horizon row: robust median of per-frame vanishing-point rows.

    Rows outside ``cfg.horizon_band`` are rejected, then points beyond 3 MAD of the median. With fewer
    than ``cfg.min_vp_frames`` survivors the configured default row is used.

    Returns:
        (horizon row px, number of vanishing points used; 0 means the default).

    >>> estimate_horizon([(480, 300.0), (481, 302.0), None, (479, 301.0), (470, 80.0)] * 2, 540,
    ...                  CameraConfig())
    (301.0, 6)
    """
    lo, hi = cfg.horizon_band[0] * height_px, cfg.horizon_band[1] * height_px
    rows = np.array([v for p in vps if p is not None for v in (p[1],) if math.isfinite(v) and lo <= v <= hi])
    if rows.size:
        med = float(np.median(rows))
        mad = float(np.median(np.abs(rows - med))) * 1.4826
        rows = rows[np.abs(rows - med) <= max(3.0 * mad, 1.0)]
    if rows.size < cfg.min_vp_frames:
        return cfg.default_horizon * height_px, 0
    return float(np.median(rows)), int(rows.size)


def make_ground_plane(shape: tuple[int, int], horizon_v: float, cfg: CameraConfig) -> GroundPlane:
    """Ground plane for frames of ``shape = (H, W)`` px with the given horizon row."""
    h, w = shape
    fx = cfg.fx if cfg.fx is not None else focal_from_fov(w, cfg.hfov_deg)
    fy = cfg.fy if cfg.fy is not None else fx
    cx = cfg.cx if cfg.cx is not None else w / 2.0
    return GroundPlane(fx=float(fx), fy=float(fy), cx=float(cx), horizon_v=float(horizon_v),
                       height_m=cfg.height_m, max_range_m=cfg.max_range_m,
                       min_rows_below_horizon=cfg.min_rows_below_horizon)
