"""Pictures of the perception stack: a Fig.-2-style overlay figure and an annotated MP4.

The overlay shows boxes with track ids and contact ranges (``noise`` beyond the ground plane's
bound), the lane fits, the ROI and the clip horizon; the figure adds a side panel with the serialized
records the intent model would read and the clip-level geometry, plus the bird's-eye twin. The MP4 is
the overlay with the twin as an inset, for every frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from intentgate.config import ForecastConfig, SerializerConfig
from intentgate.forecast import forecast
from intentgate.serialize import serialize
from intentgate.types import EgoState

from .config import PerceptionConfig
from .lanes import LaneFrame
from .measure import FrameRecord
from .twin import LANE_COLOURS, TwinView, render_twin


def draw_overlay(frame: np.ndarray, lane: LaneFrame, rec: FrameRecord, horizon_v: float,
                 roi_rows: tuple[float, float]) -> np.ndarray:
    """Annotated copy of a BGR frame ``(H, W, 3) uint8``."""
    import cv2

    img = frame.copy()
    h, w = img.shape[:2]
    hv = int(round(horizon_v))
    cv2.line(img, (0, hv), (w, hv), (0, 200, 255), 1, cv2.LINE_AA)
    cv2.putText(img, f"horizon {horizon_v:.0f}px", (6, hv - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 200, 255),
                1, cv2.LINE_AA)
    if lane.roi:
        cv2.polylines(img, [np.array(lane.roi, np.int32)], True, (200, 200, 200), 1, cv2.LINE_AA)
    if lane.valid and lane.left is not None and lane.right is not None:
        ys = np.linspace(roi_rows[0], roi_rows[1], 40)
        for fit, col in ((lane.left, (0, 220, 255)), (lane.right, (255, 255, 255))):
            pts = np.stack([fit.x_at(ys), ys], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, col, 3, cv2.LINE_AA)
        # straight extension from the ROI top to the horizon
        ye = np.linspace(horizon_v + 2, roi_rows[0], 10)
        for fit in (lane.left, lane.right):
            pts = np.stack([fit.line_x(ye), ye], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, (180, 180, 180), 1, cv2.LINE_AA)
        c = np.stack([0.5 * (lane.left.x_at(ys) + lane.right.x_at(ys)), ys], 1).round().astype(np.int32)
        cv2.polylines(img, [c], False, (0, 255, 0), 2, cv2.LINE_AA)
    else:
        cv2.putText(img, "no lane fit", (6, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 255), 2, cv2.LINE_AA)
    for a in rec.agents:
        if a.box is None:
            continue
        d = a.descriptor
        x1, y1, x2, y2 = (int(round(v)) for v in a.box)
        col = LANE_COLOURS.get(d.lane, (160, 160, 160))
        cv2.rectangle(img, (x1, y1), (x2, y2), col, 2)
        rng = "noise" if a.range_noise else f"{d.x - d.length / 2:.1f}m"
        label = f"#{d.agent_id} {a.cls} {rng}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(img, (x1, max(0, y1 - th - 6)), (x1 + tw + 4, y1), col, -1)
        cv2.putText(img, label, (x1 + 2, max(th, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
    occ = [a.descriptor.agent_id for a in rec.agents if a.descriptor.occluded]
    txt = f"frame {rec.frame}  t={rec.t:.2f}s"
    if rec.ego_lane_offset is not None:
        txt += f"  ego offset {rec.ego_lane_offset:+.2f}m"
    if occ:
        txt += "  left view: " + ",".join(occ)
    cv2.putText(img, txt, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
    return img


def records_text(rec: FrameRecord, max_agents: int = 6) -> list[str]:
    """Serialized records (serializer v1, the paper's) of a frame's agents, nearest first."""
    ego = EgoState(rec.ego_speed, rec.ego_lane_offset or 0.0, 0.0)
    fcfg, scfg = ForecastConfig(), SerializerConfig(version=1)
    agents = sorted(rec.agents, key=lambda a: abs(a.descriptor.x))[:max_agents]
    out = []
    for a in agents:
        s = serialize(a.descriptor, ego, forecast(a.descriptor, ego, fcfg), scfg)
        out.append(f"agent {a.descriptor.agent_id}" + (" [range noise]" if a.range_noise else "")
                   + (f" [no box: {no_box_reason(a)}]" if a.box is None else "") + ":")
        for part in s.split("|"):
            out.extend("  " + chunk for chunk in _wrap(part.strip(), 64))
    return out


def no_box_reason(a: Any) -> str:
    """Why an agent listed in a frame's records has no box in the image."""
    if a.descriptor.occluded:
        return "left the view, carried (occluded) at constant rates"
    return "not detected this frame, held estimate"


def _wrap(text: str, width: int) -> list[str]:
    lines, cur = [], ""
    for word in text.split():
        if cur and len(cur) + 1 + len(word) > width:
            lines.append(cur)
            cur = word
        else:
            cur = f"{cur} {word}" if cur else word
    return lines + ([cur] if cur else [])


def save_figure(path: Path, frame: np.ndarray, lane: LaneFrame, rec: FrameRecord, horizon_v: float,
                roi_rows: tuple[float, float], side: dict[str, str], lane_width_m: float | None) -> Path:
    """Fig.-2-style PNG: overlay left, bird's-eye twin in the middle, serialized records + geometry right.

    Every panel is sized to its content (the text column to its longest line), so there is no empty
    gap; an agent in the records without a box in the image says why.
    """
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    over = draw_overlay(frame, lane, rec, horizon_v, roi_rows)
    twin = render_twin(rec, lane_width_m, TwinView(width_px=280, height_px=560), caption=False)
    h, w = frame.shape[:2]
    lines = [f"{k}: {v}" for k, v in side.items()]
    fw = f"{rec.lane_width_m:.2f} m" if rec.lane_width_m is not None else "no fit"
    lines += [f"lane width (this frame): {fw}", f"lane valid: {rec.lane_valid}", "", "serialized records:"]
    lines += records_text(rec) or ["  (no agents)"]
    lines = lines[:60]
    font_pt = 7.0
    fig_h = 5.6
    img_w = (fig_h - 0.5) * w / h
    twin_w = (fig_h - 0.7) * twin.shape[1] / twin.shape[0]
    text_w = 0.62 * font_pt / 72 * max(len(s) for s in lines) + 0.2  # monospace advance ≈ 0.6 em
    total = img_w + twin_w + text_w + 0.5
    fig = plt.figure(figsize=(total, fig_h), dpi=120)
    gs = fig.add_gridspec(1, 3, width_ratios=[img_w, twin_w, text_w], wspace=0.04, left=0.005, right=0.995,
                          top=0.92, bottom=0.03)
    ax = fig.add_subplot(gs[0, 0])
    ax.imshow(cv2.cvtColor(over, cv2.COLOR_BGR2RGB))
    ax.set_axis_off()
    ax.set_title(f"frame {rec.frame}: detection + ByteTrack ids, lane fits, horizon, ground-plane range",
                 fontsize=9)
    bx = fig.add_subplot(gs[0, 1])
    bx.imshow(cv2.cvtColor(twin, cv2.COLOR_BGR2RGB))
    bx.set_xticks([])
    bx.set_yticks([])
    bx.set_title("bird's-eye corridor\n(ego at the bottom)", fontsize=8)
    tx = fig.add_subplot(gs[0, 2])
    tx.set_axis_off()
    tx.text(0.0, 1.0, "\n".join(lines), va="top", ha="left", family="monospace", fontsize=font_pt,
            transform=tx.transAxes)
    fig.savefig(path)
    plt.close(fig)
    return path


@dataclass
class _Candidate:
    score: float
    frame: int
    image: np.ndarray
    lane: LaneFrame
    rec: FrameRecord


class Renderer:
    """Renders pass-2 frames: the annotated MP4 as it goes, figure frames at the end."""

    def __init__(self, out: Path, source: Any, geom: Any, cfg: PerceptionConfig, *, video: bool, figures: bool,
                 figure_frames: tuple[int, ...] | None, n_frames: int) -> None:
        self.out, self.geom, self.cfg = out, geom, cfg
        self.h, self.w = source.shape
        self.roi_rows = (cfg.lanes.roi_top * self.h, cfg.lanes.roi_bottom * self.h)
        self.figures, self.figure_frames = figures, figure_frames
        self.n_frames = max(n_frames, 1)
        self.cands: dict[int, _Candidate] = {}
        self.writer: Any = None
        self.video_path = out / "annotated.mp4"
        self.twin_view = TwinView(height_px=int(self.h * 0.7), width_px=int(self.h * 0.35))
        if video:
            from .video import VideoWriter

            self.writer = VideoWriter(self.video_path, source.fps, (self.w, self.h))
        g = geom.ground
        self.side = {
            "video": Path(str(source.path)).name,
            "detector": cfg.detector.backend,
            "config": f"{cfg.version} [{cfg.content_hash()}]",
            "horizon (clip median VP)": f"{g.horizon_v:.1f} px ({geom.horizon_vps} frames)",
            "lane width (clip median)": (f"{geom.lane_width_m:.2f} m" if geom.lane_width_m else "n/a"),
            "camera": f"h={g.height_m:.2f} m fx={g.fx:.0f} px",
            "range noise beyond": f"{g.max_range_m:.0f} m",
        }

    def frame(self, i: int, im: np.ndarray, lane: LaneFrame, rec: FrameRecord) -> None:
        if self.writer is not None:
            over = draw_overlay(im, lane, rec, self.geom.ground.horizon_v, self.roi_rows)
            twin = render_twin(rec, self.geom.lane_width_m, self.twin_view)
            th, tw = twin.shape[:2]
            y0, x0 = 30, self.w - tw - 8
            over[y0:y0 + th, x0:x0 + tw] = (0.15 * over[y0:y0 + th, x0:x0 + tw] + 0.85 * twin).astype(np.uint8)
            self.writer.write(over)
        if not self.figures:
            return
        if self.figure_frames is not None:
            if i in self.figure_frames:
                self.cands[i] = _Candidate(0.0, i, im.copy(), lane, rec)
            return
        third = min(2, 3 * i // self.n_frames)
        observed = [a for a in rec.agents if a.box is not None]
        score = sum(1.0 if not a.range_noise else 0.3 for a in observed) + (0.5 if rec.lane_valid else 0.0)
        best = self.cands.get(third)
        if best is None or score > best.score:
            self.cands[third] = _Candidate(score, i, im.copy(), lane, rec)

    def close(self) -> dict[str, Any]:
        pics: dict[str, Any] = {}
        if self.writer is not None:
            self.writer.close()
            pics["video"] = str(self.video_path)
            pics["video_codec"] = self.writer.codec
        figs = []
        for c in sorted(self.cands.values(), key=lambda c: c.frame):
            p = self.out / f"figure_frame_{c.frame:05d}.png"
            save_figure(p, c.image, c.lane, c.rec, self.geom.ground.horizon_v, self.roi_rows, self.side,
                        self.geom.lane_width_m)
            figs.append(str(p))
        pics["figures"] = figs
        return pics
