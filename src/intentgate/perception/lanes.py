"""Colour lane-line estimation: white + yellow paint masks gated by edges, in a road ROI.

Per frame: candidate paint pixels are split at the previous lane centre (or the image centre) into
the left boundary (the centre line on a two-lane road) and the right boundary (the edge line); each
side gets a RANSAC straight fit and, where it spans enough rows, a second-order refit ``x(y)``.
Fits are smoothed over time by an EMA on the coefficients, held for a few frames when a side is
missing, and a per-frame validity flag says whether both boundaries are available. The straight
fits meet at the frame's vanishing point, from which the ground plane takes its horizon.

State is explicit: ``step(state, frame, cfg) -> (state, LaneFrame)``.

>>> ys = np.arange(300.0, 500.0); xs = 0.0 * ys ** 2 + 1.5 * ys - 100
>>> fit = fit_side(ys, xs, +1, LaneConfig(), 960, np.random.default_rng(0))
>>> round(fit.line[0], 3), round(fit.x_at(400.0), 1)
(1.5, 500.0)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .config import LaneConfig

#: Reference image width the pixel tolerances of `LaneConfig` are given at, px.
REF_WIDTH = 960.0


@dataclass(frozen=True, slots=True)
class LineFit:
    """One boundary as ``x = polyval(coeffs, y)`` in frame px (rows ``y``, columns ``x``)."""

    coeffs: tuple[float, float, float]  # (c2, c1, c0): x = c2·y² + c1·y + c0, px
    line: tuple[float, float]  # (a, b): straight fit x = a·y + b, px (vanishing point, extrapolation)
    y_range: tuple[float, float]  # px, rows spanned by the inliers (top, bottom)
    inliers: int  # inlier pixel count of the latest raw fit

    def x_at(self, y: float | np.ndarray) -> float | np.ndarray:
        """Column of the fitted curve at row(s) ``y`` px ."""
        v = np.polyval(self.coeffs, y)
        return float(v) if np.ndim(v) == 0 else v

    def line_x(self, y: float | np.ndarray) -> float | np.ndarray:
        """Column of the straight fit at row(s) ``y`` px."""
        v = self.line[0] * np.asarray(y, dtype=float) + self.line[1]
        return float(v) if np.ndim(v) == 0 else v


@dataclass(frozen=True, slots=True)
class LaneFrame:
    """Lane estimate of one frame."""

    valid: bool  # both boundaries available (fresh or held) and geometrically plausible
    left: LineFit | None  # smoothed left boundary
    right: LineFit | None  # smoothed right boundary
    fresh_left: bool  # the left side was fitted on this frame (not held)
    fresh_right: bool
    vp: tuple[float, float] | None  # (u, v) px: straight fits' intersection, only when both fresh
    roi: tuple[tuple[int, int], ...]  # ROI polygon, px (x, y)

    def center_x(self, y: float | np.ndarray) -> float | np.ndarray | None:
        """Lane-centre column at row ``y`` from the straight fits, px; None when invalid."""
        if not self.valid or self.left is None or self.right is None:
            return None
        return 0.5 * (self.left.line_x(y) + self.right.line_x(y))

    def width_px(self, y: float | np.ndarray) -> float | np.ndarray | None:
        """Lane width at row ``y`` from the straight fits, px; None when invalid."""
        if not self.valid or self.left is None or self.right is None:
            return None
        return self.right.line_x(y) - self.left.line_x(y)


@dataclass(frozen=True, slots=True)
class LaneState:
    """Memory between frames: smoothed fits and how long each side has been missing."""

    left: LineFit | None = None
    right: LineFit | None = None
    left_missed: int = 0  # consecutive frames without an accepted fresh left fit
    right_missed: int = 0
    frames: int = 0


def roi_polygon(shape: tuple[int, int], cfg: LaneConfig) -> np.ndarray:
    """ROI trapezoid as (4, 2) int32 (x, y) px for a frame of ``shape = (H, W)``."""
    h, w = shape
    top, bot = cfg.roi_top * h, cfg.roi_bottom * h
    return np.array([[cfg.roi_bottom_left * w, bot], [cfg.roi_top_left * w, top],
                     [cfg.roi_top_right * w, top], [cfg.roi_bottom_right * w, bot]]).round().astype(np.int32)


def paint_mask(frame: np.ndarray, cfg: LaneConfig) -> np.ndarray:
    """Candidate lane-paint pixels: (white | yellow) near an edge, inside the ROI.

    Args:
        frame: (H, W, 3) uint8 BGR.

    Returns:
        (H, W) bool.
    """
    import cv2

    h, w = frame.shape[:2]
    hls = cv2.cvtColor(frame, cv2.COLOR_BGR2HLS)
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    light, sat = hls[..., 1], hls[..., 2]
    white = (light >= cfg.white_min_lightness) & ((sat <= cfg.white_max_saturation)
                                                  | (light >= cfg.white_min_lightness + 25))
    lo, hi = cfg.yellow_hue
    yellow = (hsv[..., 0] >= lo) & (hsv[..., 0] <= hi) & (hsv[..., 1] >= cfg.yellow_min_saturation) \
        & (hsv[..., 2] >= cfg.yellow_min_value)
    grey = cv2.GaussianBlur(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), (5, 5), 0)
    canny = cv2.Canny(grey, cfg.canny_low, cfg.canny_high)
    k = max(1, int(round(cfg.edge_dilate_px * w / REF_WIDTH)))
    edges = np.asarray(cv2.dilate(canny, np.ones((k, k), np.uint8)) > 0)
    roi = np.zeros((h, w), np.uint8)
    cv2.fillPoly(roi, [roi_polygon((h, w), cfg)], 1)
    return (white | yellow) & edges & (roi > 0)


def fit_side(ys: np.ndarray, xs: np.ndarray, side: int, cfg: LaneConfig, width: int,
             rng: np.random.Generator, roi_rows: tuple[float, float] | None = None) -> LineFit | None:
    """RANSAC straight fit plus optional second-order refit of one boundary's pixels.

    Args:
        ys, xs: (n,) float pixel rows / columns.
        side: −1 left boundary (x decreases downward, dx/dy < 0), +1 right boundary.
        cfg: thresholds.
        width: frame width px (scales the pixel tolerances).
        rng: random generator (seeded by the caller: deterministic).
        roi_rows: (top, bottom) px of the ROI for the extent check; None → the data's own span.

    Returns:
        The fit, or None when too few inliers, too short a span, or an implausible slope.
    """
    n = len(ys)
    if n < max(cfg.min_inliers, 2):
        return None
    if n > cfg.max_points:
        idx = rng.choice(n, cfg.max_points, replace=False)
        ys, xs = ys[idx], xs[idx]
        n = cfg.max_points
    tol = cfg.ransac_tol_px * width / REF_WIDTH
    i = rng.integers(0, n, size=(cfg.ransac_iters, 2))
    y1, y2, x1, x2 = ys[i[:, 0]], ys[i[:, 1]], xs[i[:, 0]], xs[i[:, 1]]
    dy = y2 - y1
    ok = np.abs(dy) > 2.0
    a = np.where(ok, (x2 - x1) / np.where(ok, dy, 1.0), 0.0)
    lo, hi = cfg.slope_range
    ok &= (np.sign(a) == side) & (np.abs(a) >= lo) & (np.abs(a) <= hi)
    if not np.any(ok):
        return None
    a, b = a[ok], (x1 - a * y1)[ok]
    resid = np.abs(xs[None, :] - (a[:, None] * ys[None, :] + b[:, None]))
    counts = (resid < tol).sum(axis=1)
    best = int(np.argmax(counts))
    inl = resid[best] < tol
    for _ in range(2):  # least-squares refinement on the consensus set
        if inl.sum() < 2:
            return None
        la, lb = np.polyfit(ys[inl], xs[inl], 1)
        inl = np.abs(xs - (la * ys + lb)) < tol
    n_in = int(inl.sum())
    if n_in < cfg.min_inliers or np.sign(la) != side or not lo <= abs(la) <= hi:
        return None
    yi = ys[inl]
    top, bot = float(yi.min()), float(yi.max())
    span_ref = (roi_rows[1] - roi_rows[0]) if roi_rows else (bot - top)
    if span_ref <= 0 or (bot - top) < cfg.min_extent * span_ref:
        return None
    coeffs = (0.0, float(la), float(lb))
    if cfg.order == 2 and (bot - top) >= 0.5 * span_ref:
        # grow a curved consensus set from a wider band around the straight fit
        q_in = np.abs(xs - (la * ys + lb)) < 4 * tol
        q = None
        for _ in range(3):
            if q_in.sum() < 3:
                break
            q = np.polyfit(ys[q_in], xs[q_in], 2)
            q_in = np.abs(xs - np.polyval(q, ys)) < tol
        if q is not None and q_in.sum() >= n_in:
            c2, c1, c0 = (float(v) for v in np.polyfit(ys[q_in], xs[q_in], 2))
            yy = np.linspace(top, bot, 8)
            slopes = 2 * c2 * yy + c1
            if np.all(np.sign(slopes) == side):  # a curve that turns back within the ROI is an artefact
                coeffs = (c2, c1, c0)
                yq = ys[q_in]
                top, bot, n_in = float(yq.min()), float(yq.max()), int(q_in.sum())
    return LineFit(coeffs, (float(la), float(lb)), (top, bot), n_in)


def detect_boundaries(frame: np.ndarray, cfg: LaneConfig, state: LaneState,
                      rng: np.random.Generator) -> tuple[LineFit | None, LineFit | None, np.ndarray]:
    """Raw (unsmoothed) left / right fits of one frame and its paint mask (H, W) bool."""
    h, w = frame.shape[:2]
    mask = paint_mask(frame, cfg)
    ys_i, xs_i = np.nonzero(mask)
    ys = ys_i.astype(float)
    xs = xs_i.astype(float)
    if state.left is not None and state.right is not None:
        split: np.ndarray = np.asarray(0.5 * (state.left.line_x(ys) + state.right.line_x(ys)))
    else:
        split = np.full_like(xs, w / 2.0)
    rows = (cfg.roi_top * h, cfg.roi_bottom * h)
    left = fit_side(ys[xs < split], xs[xs < split], -1, cfg, w, rng, rows)
    right = fit_side(ys[xs >= split], xs[xs >= split], +1, cfg, w, rng, rows)
    return left, right, mask


def _blend(old: LineFit, new: LineFit, alpha: float) -> LineFit:
    c = tuple(alpha * n + (1 - alpha) * o for n, o in zip(new.coeffs, old.coeffs, strict=True))
    ln = tuple(alpha * n + (1 - alpha) * o for n, o in zip(new.line, old.line, strict=True))
    return LineFit(c, ln, new.y_range, new.inliers)  # type: ignore[arg-type]


def _advance(old: LineFit | None, new: LineFit | None, missed: int, y_bot: float, y_top: float,
             cfg: LaneConfig, width: int) -> tuple[LineFit | None, int, bool]:
    """Smoothed fit, missed count, accepted-fresh flag of one side."""
    jump = cfg.jump_px * width / REF_WIDTH
    if new is not None and old is not None and missed <= cfg.hold_frames:
        moved = max(abs(float(new.line_x(y_bot) - old.line_x(y_bot))),
                    abs(float(new.line_x(y_top) - old.line_x(y_top))))
        if moved > jump:
            new = None  # outlier against the track: hold the smoothed fit instead
    if new is not None:
        if old is None or missed > cfg.hold_frames:
            return new, 0, True
        return _blend(old, new, cfg.smooth_alpha), 0, True
    missed += 1
    if old is not None and missed > cfg.hold_frames:
        # a persistent disagreement resets the side on the next fresh fit; nothing is held now
        return None, missed, False
    return old, missed, False


def check_pair(left: LineFit | None, right: LineFit | None, shape: tuple[int, int], cfg: LaneConfig) -> bool:
    """Both sides present, ordered, and a plausible lane width at the ROI bottom and top."""
    if left is None or right is None:
        return False
    h, w = shape
    bot, top = cfg.roi_bottom * h, cfg.roi_top * h
    wb = float(right.line_x(bot) - left.line_x(bot))
    wt = float(right.line_x(top) - left.line_x(top))
    return cfg.min_lane_px * w <= wb <= cfg.max_lane_px * w and wt > 0


def vanishing_point(left: LineFit, right: LineFit) -> tuple[float, float] | None:
    """Intersection (u, v) px of the two straight fits; None when (near) parallel."""
    (a1, b1), (a2, b2) = left.line, right.line
    if abs(a1 - a2) < 1e-6:
        return None
    v = (b2 - b1) / (a1 - a2)
    return float(a1 * v + b1), float(v)


def step(state: LaneState, frame: np.ndarray, cfg: LaneConfig) -> tuple[LaneState, LaneFrame]:
    """Advance the lane estimator by one frame (BGR ``(H, W, 3) uint8``)."""
    h, w = frame.shape[:2]
    rng = np.random.default_rng((cfg.seed, state.frames))
    raw_l, raw_r, _ = detect_boundaries(frame, cfg, state, rng)
    if raw_l is not None and raw_r is not None and not check_pair(raw_l, raw_r, (h, w), cfg):
        raw_l = raw_r = None  # an implausible pair says nothing reliable about either side
    y_bot, y_top = cfg.roi_bottom * h, cfg.roi_top * h
    left, lm, fl = _advance(state.left, raw_l, state.left_missed, y_bot, y_top, cfg, w)
    right, rm, fr = _advance(state.right, raw_r, state.right_missed, y_bot, y_top, cfg, w)
    valid = check_pair(left, right, (h, w), cfg)
    vp = vanishing_point(left, right) if (valid and fl and fr and left and right) else None
    new_state = dataclasses.replace(state, left=left, right=right, left_missed=lm, right_missed=rm,
                                    frames=state.frames + 1)
    roi = tuple((int(x), int(y)) for x, y in roi_polygon((h, w), cfg))
    return new_state, LaneFrame(valid, left if valid else None, right if valid else None, fl, fr, vp, roi)


def fit_image(frame: np.ndarray, cfg: LaneConfig) -> LaneFrame:
    """Lane estimate of a single still image (no temporal memory)."""
    return step(LaneState(), frame, cfg)[1]
