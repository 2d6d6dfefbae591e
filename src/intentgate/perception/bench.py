"""Per-stage frames-per-second benchmark of the perception stack (2-core budget).

Each repeat decodes the first ``frames`` frames, then times lanes, detect, track and descriptors per
frame; the result gives per-stage median milliseconds and frames per second, and the end-to-end
frames per second (decode + all stages) as the median over repeats.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import lanes as lanes_mod
from . import measure as desc
from .config import PerceptionConfig
from .detect import make_detector
from .ground import estimate_horizon, make_ground_plane
from .pipeline import FrameSource
from .track import ByteTracker

STAGES = ("decode", "lanes", "detect", "track", "descriptors")


def run_bench(video: str | Path, weights: str | Path, cfg: PerceptionConfig, frames: int = 100,
              repeats: int = 3, compare_ultralytics: bool = True,
              ultralytics_weights: str | Path | None = None) -> dict[str, Any]:
    """Time the stages on ``frames`` frames, ``repeats`` times; medians in the returned dict.

    The baseline measured in the same run is the detector alone (decode + detect); with
    ``compare_ultralytics`` YOLOv8n ``track()`` runs on the same frames when the extra is installed.
    """
    source = FrameSource.open(video)
    det = make_detector(weights, cfg.detector)
    per: dict[str, list[float]] = {s: [] for s in STAGES}
    e2e: list[float] = []
    n_used = 0
    for _ in range(max(1, repeats)):
        t_all = time.perf_counter()
        imgs: list[np.ndarray] = []
        t = time.perf_counter()
        for im in source:
            if im is None:
                continue
            imgs.append(im)
            t1 = time.perf_counter()
            per["decode"].append(t1 - t)
            t = t1
            if len(imgs) >= frames:
                break
        lstate = lanes_mod.LaneState()
        lfs = []
        for im in imgs:
            t = time.perf_counter()
            lstate, lf = lanes_mod.step(lstate, im, cfg.lanes)
            per["lanes"].append(time.perf_counter() - t)
            lfs.append(lf)
        hv, _ = estimate_horizon([lf.vp for lf in lfs], source.shape[0], cfg.camera)
        gp = make_ground_plane(source.shape, hv, cfg.camera)
        tracker = ByteTracker(cfg.tracker, source.fps)
        dstate = desc.DescriptorState()
        ids: set[int] = set()
        for i, (im, lf) in enumerate(zip(imgs, lfs, strict=True)):
            t0 = time.perf_counter()
            d = det(im)
            t1 = time.perf_counter()
            tr = tracker.update(d)
            t2 = time.perf_counter()
            ids.update(int(v) for v in tr.track_id)
            dstate, _ = desc.step(dstate, desc.FrameInputs(i, i / source.fps, source.shape, tr, lf, gp, 0.0, 3.6),
                                  cfg.descriptors)
            t3 = time.perf_counter()
            per["detect"].append(t1 - t0)
            per["track"].append(t2 - t1)
            per["descriptors"].append(t3 - t2)
        n_used = len(imgs)
        e2e.append(n_used / (time.perf_counter() - t_all))
    med = {s: round(1000 * float(np.median(v)), 3) for s, v in per.items() if v}
    # baseline measured in the same run: decode + detector alone, the floor any tracker stack pays
    det_only_ms = med.get("decode", 0.0) + med.get("detect", 0.0)
    det_only_fps = round(1000.0 / det_only_ms, 2) if det_only_ms > 0 else None
    e2e_fps = round(float(np.median(e2e)), 2)
    out: dict[str, Any] = {
        "video": str(video),
        "frames": n_used,
        "repeats": repeats,
        "threads": cfg.detector.threads,
        "cpu_count": os.cpu_count(),
        "median_ms": med,
        "stage_fps": {s: round(1000.0 / m, 1) if m > 0 else None for s, m in med.items()},
        "end_to_end_fps": e2e_fps,
        "detector_only_fps": det_only_fps,
        "ratio_end_to_end_vs_detector_only": round(e2e_fps / det_only_fps, 3) if det_only_fps else None,
        "track_ids": len(ids),
        "detector": det.name,
    }
    if compare_ultralytics:
        out["ultralytics"] = ultralytics_track(imgs, ultralytics_weights, cfg, e2e_fps)
    return out


def ultralytics_track(imgs: list[np.ndarray], weights: str | Path | None, cfg: PerceptionConfig,
                      ours_fps: float) -> dict[str, Any]:
    """YOLOv8n ``track()`` (its ByteTrack) on the same frames: fps, track ids, ratio ours / theirs.

    Returns ``{"skipped": reason}`` when the optional ``ultralytics`` extra or its weights are missing.
    """
    try:
        from ultralytics import YOLO  # type: ignore[import-not-found]
    except ImportError:
        return {"skipped": "ultralytics is not installed (optional AGPL-3.0 extra: pip install -e '.[ultralytics]')"}
    if weights is None or not Path(weights).is_file():
        return {"skipped": f"ultralytics weights not found: {weights} (pass --ultralytics-weights)"}
    from .detect import class_ids

    model = YOLO(str(weights), task="detect")
    names = model.names
    table = tuple(names[i] for i in sorted(names)) if isinstance(names, dict) else tuple(names)
    keep = class_ids(cfg.detector.classes, table).tolist()
    ids: set[int] = set()
    t = time.perf_counter()
    for im in imgs:
        res = model.track(im, persist=True, tracker="bytetrack.yaml", conf=cfg.detector.score_threshold,
                          iou=cfg.detector.nms_iou, classes=keep, verbose=False)[0]
        if res.boxes is not None and res.boxes.id is not None:
            ids.update(int(v) for v in np.asarray(res.boxes.id.cpu().numpy() if hasattr(res.boxes.id, "cpu")
                                                  else res.boxes.id).ravel())
    fps = len(imgs) / (time.perf_counter() - t) if imgs else 0.0
    return {"weights": str(weights), "fps": round(fps, 2), "track_ids": len(ids),
            "ratio_ours_vs_ultralytics": round(ours_fps / fps, 3) if fps > 0 else None}


def format_bench(r: dict[str, Any]) -> str:
    """Human summary of `run_bench`: per-stage medians, end-to-end fps and the ratios."""
    lines = [f"bench perception: {Path(r['video']).name}, {r['frames']} frames x {r['repeats']} repeats, "
             f"{r['detector']} ({r['threads']} threads, {r['cpu_count']} CPUs)"]
    for s in STAGES:
        if s in r["median_ms"]:
            lines.append(f"  {s:<12} median {r['median_ms'][s]:8.2f} ms  {r['stage_fps'][s] or 0:8.1f} fps")
    lines.append(f"  end to end   {r['end_to_end_fps']:.1f} fps (decode + lanes + detect + track + descriptors), "
                 f"{r['track_ids']} track ids")
    if r.get("detector_only_fps"):
        lines.append(f"  detector alone (decode + detect) {r['detector_only_fps']:.1f} fps; ratio end to end / "
                     f"detector alone: {r['ratio_end_to_end_vs_detector_only']:.2f}")
    u = r.get("ultralytics")
    if u is not None:
        if "skipped" in u:
            lines.append(f"  ultralytics YOLOv8n track(): skipped, {u['skipped']}")
        else:
            lines.append(f"  ultralytics YOLOv8n track() (ByteTrack): {u['fps']:.1f} fps, {u['track_ids']} track ids; "
                         f"ratio ours / ultralytics: {u['ratio_ours_vs_ultralytics']:.2f}")
    return "\n".join(lines)
