"""Helpers shared by the readers."""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from types import ModuleType

import numpy as np

from ..config import CorpusConfig, SceneConfig
from ..scene import Lane, Scene, SceneError, Track, resample_track


def find_files(base: Path, suffix: str) -> list[str]:
    """Regular files under ``base`` whose name ends in ``suffix``, sorted; folders linked into the data root are
    followed (a user's data is often a tree of symlinks; `Path.rglob` does not follow them before Python 3.13),
    each real folder once, so a link loop ends; special files (pipes, devices) are not listed."""
    if not base.is_dir():
        return []
    out: list[str] = []
    seen: set[str] = set()
    for here, dirs, files in os.walk(base, followlinks=True):
        real = os.path.realpath(here)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        dirs.sort()
        out.extend(os.path.join(here, f) for f in files if f.endswith(suffix) and os.path.isfile(os.path.join(here, f)))
    return sorted(out)


def require(module: str, package: str, path: str) -> ModuleType:
    """Import an optional dependency or raise `SceneError` naming the file and the missing package."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise SceneError(path, f"optional dependency {package!r} is not installed "
                               f"(install the `data` extra): {exc}") from None


def build_track(issues: list[str], track_id: str, kind: str, t_src: np.ndarray, xy: np.ndarray,
                heading: np.ndarray, velocity: np.ndarray | None, valid: np.ndarray, length: float,
                width: float, t_grid: np.ndarray, cfg: SceneConfig) -> Track | None:
    """Resample one track; None = dropped.

    Non-finite samples and positions beyond ``cfg.max_abs_position`` are marked invalid and recorded in
    ``issues``, and so is a track that those samples leave too short (dropped). A track that is short in
    the source is normal data and dropped without an issue.
    """
    xy = np.asarray(xy, float)
    valid = np.asarray(valid, bool)
    bad = valid & ~(np.isfinite(xy[:, :2]).all(1) & np.isfinite(np.asarray(heading, float)))
    if velocity is not None:
        bad |= valid & ~np.isfinite(np.asarray(velocity, float)[:, :2]).all(1)
    if bad.any():
        issues.append(f"track {track_id}: {int(bad.sum())} non-finite sample(s) marked invalid")
    with np.errstate(invalid="ignore"):
        far = valid & ~bad & (np.abs(xy[:, :2]) > cfg.max_abs_position).any(1)
    if far.any():
        issues.append(f"track {track_id}: {int(far.sum())} implausible position(s) (|x| or |y| > "
                      f"{cfg.max_abs_position:g} m) marked invalid")
        bad |= far
    if not np.isfinite(length) or length <= 0 or not np.isfinite(width) or width <= 0:
        issues.append(f"track {track_id}: invalid size ({length!r} x {width!r}), default used")
        length, width = 4.5, 1.8
    tr = resample_track(track_id, kind, t_src, xy, heading, velocity, valid & ~bad, length, width,
                        t_grid, cfg)
    if tr.valid.sum() < cfg.min_track_steps:
        if bad.any():
            issues.append(f"track {track_id}: {int(tr.valid.sum())} valid step(s) left after marking "
                          f"invalid samples (< {cfg.min_track_steps}), dropped")
        return None
    return tr


def check_ego(path: str, ego: Track | None, cfg: SceneConfig, issues: list[str] | tuple[str, ...] = (),
              ego_id: str | None = None) -> Track:
    """The ego must exist and be valid at most steps; raises `SceneError` otherwise (naming the ego's
    recorded problems from ``issues`` when ``ego_id`` is given)."""
    if ego is None:
        why = [i.split(": ", 1)[1] for i in issues if ego_id is not None and i.startswith(f"track {ego_id}: ")]
        raise SceneError(path, "no ego track" + (f" ({'; '.join(why)})" if why else ""))
    if ego.valid.mean() < 0.9:
        raise SceneError(path, f"ego track valid at only {ego.valid.mean():.0%} of cycles")
    return ego


def track_travel(tr: Track) -> float:
    """m, path length of a track over its observed steps."""
    p = tr.xy[tr.valid]
    return float(np.hypot(*np.diff(p, axis=0).T).sum()) if len(p) > 1 else 0.0


def pseudo_ego_candidates(tracks: list[Track], lanes: tuple[Lane, ...], cfg: CorpusConfig) -> list[tuple[Track, str]]:
    """Every vehicle of a scene without an ego with why it does or does not qualify as a pseudo-ego
    (`PseudoEgoConfig`: observed long enough, moving, on a map lane), the qualifying ones first in the
    order they are chosen (observed longest, then the longest travel, then the lowest id).

    Returns:
        (track, reason) pairs; ``reason`` is ``"qualifies"`` or what it lacks.
    """
    from ..features import LaneIndex

    pc, dc, dt = cfg.pseudo_ego, cfg.descriptors, cfg.scene.dt
    index = LaneIndex.build(Scene("", "", "", np.zeros(0), tracks[0], (), lanes)) if lanes and tracks else None
    out: list[tuple[tuple[int, int, float, str], Track, str]] = []
    for tr in tracks:
        n = int(tr.valid.sum())
        travel = track_travel(tr)
        if tr.kind != "vehicle":
            why = f"not a vehicle ({tr.kind})"
        elif (n - 1) * dt < pc.min_duration_s - 1e-9:
            why = f"observed {(n - 1) * dt:.1f} s < {pc.min_duration_s:g} s"
        elif travel < pc.min_travel:
            why = f"travels {travel:.1f} m < {pc.min_travel:g} m (not moving)"
        else:
            on = 0.0
            if index is not None:
                ok = tr.valid & np.isfinite(tr.heading)
                idx, dist = index.match(tr.xy[ok], tr.heading[ok], dc)
                on = float((dist <= index.widths[idx] / 2 + dc.offroad_margin).mean()) if ok.any() else 0.0
            why = "qualifies" if on >= pc.min_on_lane else f"on a lane at {on:.0%} of its steps < {pc.min_on_lane:.0%}"
        out.append(((0 if why == "qualifies" else 1, -n, -round(travel, 3), tr.track_id), tr, why))
    out.sort(key=lambda e: (e[0][0], e[0][1], e[0][2], len(e[0][3]), e[0][3]))  # "9" before "10"
    return [(tr, why) for _, tr, why in out]


def crop_track(tr: Track, sl: slice) -> Track:
    """The track on the cycles ``sl`` of its grid."""
    return Track(tr.track_id, tr.kind, tr.xy[sl], tr.heading[sl], tr.velocity[sl], tr.valid[sl], tr.length,
                 tr.width, tr.velocity_repaired)
