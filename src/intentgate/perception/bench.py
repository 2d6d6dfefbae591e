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

from . import descriptors as desc
from . import lanes as lanes_mod
from .config import PerceptionConfig
from .detect import make_detector
from .ground import estimate_horizon, make_ground_plane
from .pipeline import FrameSource
from .track import ByteTracker

STAGES = ("decode", "lanes", "detect", "track", "descriptors")


def run_bench(video: str | Path, weights: str | Path, cfg: PerceptionConfig, frames: int = 100,
              repeats: int = 3) -> dict[str, Any]:
    """Time the stages on ``frames`` frames, ``repeats`` times; medians in the returned dict."""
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
        for i, (im, lf) in enumerate(zip(imgs, lfs, strict=True)):
            t0 = time.perf_counter()
            d = det(im)
            t1 = time.perf_counter()
            tr = tracker.update(d)
            t2 = time.perf_counter()
            dstate, _ = desc.step(dstate, desc.FrameInputs(i, i / source.fps, source.shape, tr, lf, gp, 0.0, 3.6),
                                  cfg.descriptors)
            t3 = time.perf_counter()
            per["detect"].append(t1 - t0)
            per["track"].append(t2 - t1)
            per["descriptors"].append(t3 - t2)
        n_used = len(imgs)
        e2e.append(n_used / (time.perf_counter() - t_all))
    med = {s: round(1000 * float(np.median(v)), 3) for s, v in per.items() if v}
    return {
        "video": str(video),
        "frames": n_used,
        "repeats": repeats,
        "threads": cfg.detector.threads,
        "cpu_count": os.cpu_count(),
        "median_ms": med,
        "stage_fps": {s: round(1000.0 / m, 1) if m > 0 else None for s, m in med.items()},
        "end_to_end_fps": round(float(np.median(e2e)), 2),
        "detector": det.name,
    }
