"""Clip pipeline: frames → lanes → horizon & ground plane → detect → track → descriptors.jsonl.

Two passes over the frames. Pass 1 runs the lane estimator on every frame (cheap) and fixes the
clip-level quantities the header needs: the horizon (robust median of the lane vanishing points),
the median lane width and the trusted lane centre. Pass 2 runs detection, tracking and the
descriptor stage and appends one JSON line per frame, flushed each frame, so an interrupted run
leaves a readable prefix. Pictures (overlay figures, annotated MP4) are rendered in pass 2.

Output file ``descriptors.jsonl``: first line ``{"header": {...}}``, then one object per frame
(see `measure.FrameRecord.to_json`).
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import lanes as lanes_mod
from . import measure as desc
from .config import PerceptionConfig
from .detect import Detector
from .ground import GroundPlane, estimate_horizon, make_ground_plane
from .track import ByteTracker

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


class VideoError(ValueError):
    """The input cannot be read as a video or an image sequence."""


@dataclass(frozen=True, slots=True)
class FrameBudget:
    """Limits of a perception input (docs/trust.md), checked by `FrameSource` before a frame is decoded."""

    max_frame_pixels: int = 40_000_000  # px per image or video frame (8K UHD is 33 MP)
    min_side_px: int = 64  # px, a smaller frame has no road to see (and breaks the lane / detector stages)
    max_clip_pixels: int = 60_000_000_000  # frames × px of one clip (about 30 000 frames of 1920 × 1080)


FRAME_BUDGET = FrameBudget()


def check_frame_size(path: Path, width: int, height: int, budget: FrameBudget = FRAME_BUDGET) -> None:
    """Refuse (`VideoError`) a frame of ``width`` × ``height`` px outside the budget."""
    if width * height > budget.max_frame_pixels:
        raise VideoError(f"{path}: {width} x {height} px is more than {budget.max_frame_pixels} px per frame "
                         "(decompression bomb?); scale it down")
    if min(width, height) < budget.min_side_px:
        raise VideoError(f"{path}: {width} x {height} px is too small (each side at least {budget.min_side_px} "
                         "px); give the camera's own frames")


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) px from an image file's header (Pillow, nothing decoded); None when unreadable."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    try:
        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError as exc:  # far above our budget too: Pillow's own guard said so
        raise VideoError(f"{path}: more than {FRAME_BUDGET.max_frame_pixels} px per frame ({exc}); "
                         "scale it down") from None
    except Exception:  # noqa: BLE001 - not an image Pillow reads: cv2 decides (and counts it unreadable)
        return None


def _imread(path: Path, budget: FrameBudget = FRAME_BUDGET) -> np.ndarray | None:
    """`cv2.imread` after the header's size passed `check_frame_size` (raises `VideoError`)."""
    import cv2

    size = image_size(path)
    if size is not None:
        check_frame_size(path, *size, budget=budget)
    im = cv2.imread(str(path))
    if im is not None:
        check_frame_size(path, im.shape[1], im.shape[0], budget)
    return im


#: frames/s, the highest frame rate accepted as an override (``--fps``).
MAX_FPS = 1000.0


@dataclass
class FrameSource:
    """A re-iterable sequence of BGR frames from a video file or a folder of images.

    Frames whose size differs from the first frame's are resized to it (and counted in ``resized``);
    a video that stops decoding mid-way ends the sequence there (``truncated`` is set).
    """

    path: Path
    fps: float  # frames/s
    shape: tuple[int, int]  # (H, W) px of the first frame: the clip's reference size
    frame_count_hint: int  # container's frame count (may be wrong for damaged files)
    images: tuple[Path, ...] = ()  # for a folder source
    resized: int = 0  # frames resized to ``shape`` in the last full pass
    unreadable: int = 0  # folder images that could not be decoded in the last full pass
    truncated: bool = False  # the last pass ended on a decode failure before the container's count

    @staticmethod
    def open(path: str | Path, fps: float | None = None) -> FrameSource:
        """Open a video file or an image folder; raises FileNotFoundError / `VideoError`."""
        import cv2

        p = Path(path)
        if fps is not None and not (math.isfinite(fps) and 0.0 < fps <= MAX_FPS):
            raise ValueError(f"frame rate must be a finite number in (0, {MAX_FPS:g}] frames/s, got {fps!r}")
        if not p.exists():
            raise FileNotFoundError(f"video not found: {p}")
        if p.is_dir():
            imgs = tuple(sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES))
            for q in imgs:  # every header first: a bomb anywhere in the folder is refused before a decode
                size = image_size(q)
                if size is not None:
                    check_frame_size(q, *size)
            first = next((im for im in (_imread(q) for q in imgs) if im is not None), None)
            if first is None:
                raise VideoError(f"{p}: folder holds no readable images ({', '.join(IMAGE_SUFFIXES)})")
            return FrameSource(p, float(fps or 25.0), first.shape[:2], len(imgs), imgs)
        if not p.is_file():
            raise VideoError(f"{p} is not a file")
        cap = cv2.VideoCapture(str(p))
        try:
            if not cap.isOpened():
                raise VideoError(f"{p}: cannot open as a video (unknown container, damaged or truncated file)")
            ok, first = cap.read()
            if not ok or first is None:
                raise VideoError(f"{p}: the video holds no decodable frame (damaged or truncated file?)")
            vfps = cap.get(cv2.CAP_PROP_FPS)
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        finally:
            cap.release()
        check_frame_size(p, first.shape[1], first.shape[0])
        if n * first.shape[0] * first.shape[1] > FRAME_BUDGET.max_clip_pixels:
            raise VideoError(f"{p}: {n} frames of {first.shape[1]} x {first.shape[0]} px are more than "
                             f"{FRAME_BUDGET.max_clip_pixels} px in all; cut the clip (or pass --max-frames)")
        use_fps = fps or (vfps if vfps and math.isfinite(vfps) and 1.0 <= vfps <= 240.0 else 25.0)
        return FrameSource(p, float(use_fps), first.shape[:2], max(n, 0))

    def __iter__(self) -> Iterator[np.ndarray | None]:
        """Frames in order; ``None`` for a folder image that cannot be decoded."""
        import cv2

        self.resized = self.unreadable = 0
        self.truncated = False
        h, w = self.shape

        def fit(im: np.ndarray) -> np.ndarray:
            if im.ndim == 2:
                im = cv2.cvtColor(im, cv2.COLOR_GRAY2BGR)
            if im.shape[:2] != (h, w):
                self.resized += 1
                im = cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA)
            return im

        if self.images:
            for q in self.images:
                im = _imread(q)
                if im is None:
                    self.unreadable += 1
                    yield None
                else:
                    yield fit(im)
            return
        cap = cv2.VideoCapture(str(self.path))
        n = 0
        try:
            while True:
                try:
                    ok, im = cap.read()
                except cv2.error:
                    ok, im = False, None
                if not ok or im is None:
                    break
                n += 1
                if n * h * w > FRAME_BUDGET.max_clip_pixels:  # the container's count lied: stop at the budget
                    break
                yield fit(im)
        finally:
            cap.release()
        self.truncated = 0 < self.frame_count_hint and n < self.frame_count_hint


@dataclass
class StageTimer:
    """Accumulated wall-clock seconds and per-frame samples per stage."""

    samples: dict[str, list[float]] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.samples.setdefault(stage, []).append(seconds)

    def total(self, stage: str) -> float:
        return float(sum(self.samples.get(stage, [])))

    def fps(self, stage: str, frames: int) -> float:
        t = self.total(stage)
        return round(frames / t, 2) if t > 0 else 0.0

    def median_ms(self, stage: str) -> float:
        s = self.samples.get(stage, [])
        return round(1000.0 * float(np.median(s)), 3) if s else 0.0


@dataclass(frozen=True, slots=True)
class ClipGeometry:
    """Clip-level lane and ground quantities fixed by pass 1."""

    lanes: tuple[lanes_mod.LaneFrame | None, ...]  # per frame; None for an unreadable frame
    ground: GroundPlane
    horizon_vps: int  # vanishing points behind the horizon (0: default horizon)
    lane_width_m: float | None  # m, clip median lane width
    trusted_center_m: float | None  # m, clip median lane-centre lateral position (+ left)
    lane_fit_rate: float  # fraction of frames with a valid lane fit


def clip_geometry(source: FrameSource, cfg: PerceptionConfig, timer: StageTimer, progress: bool = False,
                  max_frames: int | None = None) -> ClipGeometry:
    """Pass 1: lane fits on every frame, then the clip horizon, ground plane, width and centre."""
    state = lanes_mod.LaneState()
    frames: list[lanes_mod.LaneFrame | None] = []
    for im in _progress(source, progress, "lanes", source.frame_count_hint, max_frames):
        if im is None:
            frames.append(None)
            continue
        t = time.perf_counter()
        state, lf = lanes_mod.step(state, im, cfg.lanes)
        timer.add("lanes", time.perf_counter() - t)
        frames.append(lf)
    if not frames:
        raise VideoError(f"{source.path}: no frames could be decoded")
    horizon, n_vp = estimate_horizon([lf.vp if lf else None for lf in frames], source.shape[0], cfg.camera)
    gp = make_ground_plane(source.shape, horizon, cfg.camera)
    centers, widths = [], []
    for fr in frames:
        if fr is None or not fr.valid:
            continue
        yc, wm = desc.ego_lane_geometry(fr, gp, source.shape, cfg.descriptors)
        if yc is not None and wm is not None:
            centers.append(yc)
            widths.append(wm)
    valid = sum(1 for lf in frames if lf is not None and lf.valid)
    return ClipGeometry(tuple(frames), gp, n_vp, float(np.median(widths)) if widths else None,
                        float(np.median(centers)) if centers else None, valid / len(frames))


def _progress(it: Any, enabled: bool, desc_: str, total: int, max_frames: int | None) -> Iterator[Any]:
    n = 0
    bar = None
    if enabled:
        from tqdm import tqdm

        bar = tqdm(total=min(total, max_frames) if (max_frames and total) else (total or None), desc=desc_,
                   unit="frame", file=sys.stderr, leave=False)
    try:
        for x in it:
            if max_frames is not None and n >= max_frames:
                break
            n += 1
            yield x
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()


def header_json(source: FrameSource, geom: ClipGeometry, cfg: PerceptionConfig, detector: str) -> dict[str, Any]:
    """The header object of ``descriptors.jsonl``."""
    return {"header": {
        "video": str(source.path),
        "fps": round(source.fps, 6),
        "frames": len(geom.lanes),
        "detector": detector,
        "config_hash": cfg.content_hash(),
        "lane_width_m": _finite_or_none(geom.lane_width_m),
        "horizon_px": round(geom.ground.horizon_v, 3),
        "ego_speed_mps": cfg.descriptors.ego_speed_mps,
    }}


def _finite_or_none(v: float | None, nd: int = 4) -> float | None:
    return round(v, nd) if v is not None and math.isfinite(v) else None


@dataclass
class RunStats:
    """Counters accumulated over pass 2."""

    frames_written: int = 0
    detections: int = 0
    track_ids: set[int] = field(default_factory=set)
    range_noise: int = 0
    dropped: int = 0
    agents: int = 0
    occluded: int = 0
    frames_per_track: dict[int, int] = field(default_factory=dict)

    def add(self, rec: desc.FrameRecord) -> None:
        """Count one written frame record."""
        self.frames_written += 1
        self.dropped += rec.dropped
        for a in rec.agents:
            self.agents += 1
            self.occluded += int(a.descriptor.occluded)
            self.range_noise += int(a.range_noise)
            if not a.descriptor.occluded:
                tid = int(a.descriptor.agent_id)
                self.track_ids.add(tid)
                self.frames_per_track[tid] = self.frames_per_track.get(tid, 0) + 1


@dataclass(frozen=True, slots=True)
class StageFps:
    """Frames per second of each stage over the clip (0 when a stage never ran)."""

    detect: float
    track: float
    lanes: float
    total: float  # end to end, rendering excluded


@dataclass(frozen=True, slots=True)
class PerceptionResult:
    """What `perceive` returns: the ``perceive`` command contract (`to_json`)."""

    video: str
    frames: int  # frames written to descriptors.jsonl
    fps_video: float  # frames/s of the clip
    lane_fit_rate: float  # fraction of frames with a valid lane fit
    horizon_px: float  # px, clip horizon row
    lane_width_m: float | None  # m, clip median lane width (None: no lane fit)
    tracks: int  # distinct tracks seen unoccluded
    detections: int
    descriptors_path: str
    stage_fps: StageFps
    detector: str
    truncated: bool  # decoding stopped before the container's frame count
    frames_expected: int  # the container's frame count (0: unknown)
    unreadable_frames: int  # folder images that could not be decoded

    def to_json(self) -> dict[str, Any]:
        """The contract's JSON object (key order as written by the CLI)."""
        return asdict(self)


def perceive(source: FrameSource, detector: Detector, cfg: PerceptionConfig, out_dir: str | Path, *,
             figures: bool = True, video: bool = True, figure_frames: tuple[int, ...] | None = None,
             progress: bool = False, max_frames: int | None = None) -> PerceptionResult:
    """Run the whole stack over a clip and write ``out_dir/descriptors.jsonl`` (+ pictures).

    Args:
        source: the frames.
        detector: a registered detector backend.
        cfg: frozen perception config (its hash goes into the header).
        out_dir: output folder (created).
        figures: write Fig.-2-style overlay PNGs.
        video: write ``annotated.mp4`` (overlay + bird's-eye inset).
        figure_frames: frame indices for the overlay figure; None → one busy frame per third of the clip.
        progress: show tqdm progress bars.
        max_frames: stop after this many frames.

    Returns:
        The `PerceptionResult` of the ``perceive`` command contract; the same plus diagnostics is
        written to ``out_dir/summary.json``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timer = StageTimer()
    t_start = time.perf_counter()
    geom = clip_geometry(source, cfg, timer, progress, max_frames)
    render = None
    if figures or video:
        from .viz import Renderer

        render = Renderer(out, source, geom, cfg, video=video, figures=figures, figure_frames=figure_frames,
                          n_frames=len(geom.lanes))
    path = out / "descriptors.jsonl"
    stats, render_s = _describe_clip(source, detector, cfg, geom, path, timer, render, progress)
    total_s = time.perf_counter() - t_start - render_s
    pictures: dict[str, Any] = {}
    if render is not None:
        tr = time.perf_counter()
        pictures = render.close()
        render_s += time.perf_counter() - tr
    n = stats.frames_written
    result = PerceptionResult(
        video=str(source.path), frames=n, fps_video=round(source.fps, 4),
        lane_fit_rate=round(geom.lane_fit_rate, 4), horizon_px=round(geom.ground.horizon_v, 2),
        lane_width_m=_finite_or_none(geom.lane_width_m, 3), tracks=len(stats.track_ids),
        detections=stats.detections, descriptors_path=str(path),
        stage_fps=StageFps(timer.fps("detect", n), timer.fps("track", n), timer.fps("lanes", n),
                           round(n / total_s, 2) if total_s > 0 else 0.0),
        detector=detector.name, truncated=source.truncated, frames_expected=source.frame_count_hint,
        unreadable_frames=source.unreadable)
    summary = _summary_json(result, source, geom, cfg, stats, timer, render_s, pictures)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return result


def _describe_clip(source: FrameSource, detector: Detector, cfg: PerceptionConfig, geom: ClipGeometry,
                   path: Path, timer: StageTimer, render: Any, progress: bool) -> tuple[RunStats, float]:
    """Pass 2: detect → track → descriptors per frame, one flushed JSON line each; returns (stats, render s)."""
    from .detect import Detections

    n_frames = len(geom.lanes)
    tracker = ByteTracker(cfg.tracker, source.fps)
    stats = RunStats()
    dstate = desc.DescriptorState()
    render_s = 0.0
    with path.open("w", encoding="utf-8") as fh:
        fh.write(json.dumps(header_json(source, geom, cfg, detector.name), allow_nan=False) + "\n")
        fh.flush()
        for i, im in enumerate(_progress(source, progress, "perceive", n_frames, n_frames)):
            t0 = time.perf_counter()
            det = detector(im) if im is not None else Detections.empty()
            t1 = time.perf_counter()
            trk = tracker.update(det)
            t2 = time.perf_counter()
            if im is not None:
                timer.add("detect", t1 - t0)
                timer.add("track", t2 - t1)
                stats.detections += len(det)
            lf = geom.lanes[i] if i < n_frames else None
            if lf is None:
                lf = lanes_mod.LaneFrame(False, None, None, False, False, None, ())
            dstate, rec = desc.step(dstate, desc.FrameInputs(i, i / source.fps, source.shape, trk, lf, geom.ground,
                                                            geom.trusted_center_m, geom.lane_width_m),
                                    cfg.descriptors)
            fh.write(json.dumps(rec.to_json(), allow_nan=False) + "\n")
            fh.flush()
            timer.add("descriptors", time.perf_counter() - t2)
            stats.add(rec)
            if render is not None and im is not None:
                tr = time.perf_counter()
                render.frame(i, im, lf, rec)
                render_s += time.perf_counter() - tr
    return stats, render_s


def _summary_json(result: PerceptionResult, source: FrameSource, geom: ClipGeometry, cfg: PerceptionConfig,
                  stats: RunStats, timer: StageTimer, render_s: float, pictures: dict[str, Any]) -> dict[str, Any]:
    """``summary.json``: the contract plus diagnostics."""
    summary = result.to_json()
    summary.update({
        "config_hash": cfg.content_hash(),
        "config_version": cfg.version,
        "horizon_vanishing_points": geom.horizon_vps,
        "trusted_center_m": _finite_or_none(geom.trusted_center_m),
        "camera": {"fx": geom.ground.fx, "fy": geom.ground.fy, "cx": geom.ground.cx,
                   "height_m": geom.ground.height_m, "max_range_m": geom.ground.max_range_m},
        "agents": stats.agents, "occluded_agents": stats.occluded, "range_noise_agents": stats.range_noise,
        "dropped_nonfinite_agents": stats.dropped,
        "longest_track_frames": max(stats.frames_per_track.values(), default=0),
        "resized_frames": source.resized, "unreadable_frames": source.unreadable,
        "truncated": source.truncated,
        "stage_median_ms": {k: timer.median_ms(k) for k in ("lanes", "detect", "track", "descriptors")},
        "render_s": round(render_s, 3),
        "pictures": pictures,
    })
    return summary
