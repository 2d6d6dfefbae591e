"""KITTI tracking: labels (3D boxes in the rectified camera frame) + OXTS ego motion + calibration.

Boxes go camera (rect) → camera 0 → Velodyne → IMU (= ego frame, x forward, y left) with the
sequence's calibration, then into a world frame from the OXTS pose (Mercator projection, as in the
KITTI devkit). KITTI has no map: lane assignment falls back to lateral bands around the ego."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..budget import check_timeline, checked_file, read_text
from ..config import CorpusConfig
from ..scene import Scene, SceneError, grid
from . import Reader, register_reader
from ._common import build_track, check_ego

#: KITTI object types → scene kinds (``DontCare`` rows are ignored). Others are reported and skipped.
TYPE_MAP: dict[str, str] = {"Car": "vehicle", "Van": "vehicle", "Truck": "vehicle", "Tram": "vehicle",
                            "Pedestrian": "pedestrian", "Person_sitting": "pedestrian",
                            "Person": "pedestrian", "Cyclist": "cyclist", "Misc": "other"}
SOURCE = "kitti"
FRAME_DT = 0.1  # s, KITTI tracking frame period (10 Hz)
EARTH_RADIUS = 6378137.0  # m, WGS84 equatorial radius used by the devkit's Mercator projection
KITTI_EGO_SIZE = (4.6, 1.8)  # m, VW Passat recording vehicle (length, width), approximate
LABEL_COLUMNS = 17  # frame, track, type, truncated, occluded, alpha, bbox(4), h, w, l, x, y, z, ry
OXTS_COLUMNS = 30


def discover(root: Path) -> list[str]:
    base = Path(root) / "kitti-tracking" / "label"
    return sorted(str(p) for p in base.glob("*.txt")) if base.is_dir() else []


def _homog(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def read_calib(path: Path) -> np.ndarray:
    """4×4 transform rectified camera → IMU (ego) frame from a tracking calib file."""
    vals: dict[str, np.ndarray] = {}
    try:
        for line in read_text(path).splitlines():
            parts = line.replace(":", " ").split()
            if len(parts) > 1:
                vals[parts[0]] = np.array([float(v) for v in parts[1:]])
        r_rect = _homog(vals["R_rect"].reshape(3, 3))
        velo_cam = _homog(vals["Tr_velo_cam"].reshape(3, 4))
        imu_velo = _homog(vals["Tr_imu_velo"].reshape(3, 4))
    except (OSError, KeyError, ValueError) as exc:
        raise SceneError(str(path), f"unreadable calibration ({type(exc).__name__}: {exc})") from None
    # cam_rect = R_rect · velo_cam · imu_velo · imu  ⇒  imu = inv(...) · cam_rect
    return np.linalg.inv(r_rect @ velo_cam @ imu_velo)


#: m, two boxes of one track at one frame whose camera positions differ by more than this contradict
DUPLICATE_TOL_M = 0.01


def _unique_frames(a: np.ndarray) -> tuple[np.ndarray, str]:
    """Rows (frame, h, w, l, x, y, z, ry) of one track with one box per frame, and what was dropped: a
    frame given twice with the same box keeps one copy; one with contradicting positions keeps none."""
    frames, inv, counts = np.unique(a[:, 0], return_inverse=True, return_counts=True)
    if (counts == 1).all():
        return a, ""
    keep = np.ones(len(a), bool)
    clash = 0
    for j in np.flatnonzero(counts > 1):
        rows = np.flatnonzero(inv == j)
        pos = a[rows][:, 4:7]
        if np.nanmax(np.abs(pos - pos[0])) > DUPLICATE_TOL_M:
            keep[rows] = False
            clash += 1
        else:
            keep[rows[1:]] = False
    dup = int((counts > 1).sum())
    return a[keep], (f"{dup} frame(s) with more than one box ({clash} at contradicting positions, dropped; "
                     f"{dup - clash} repeated, one kept)")


def read(path: str, cfg: CorpusConfig) -> list[Scene]:
    """One sequence label file (with its oxts/ and calib/ siblings) → one scene."""
    lab = Path(path)
    seq = lab.stem
    base = lab.parent.parent
    oxts_p, calib_p = base / "oxts" / f"{seq}.txt", base / "calib" / f"{seq}.txt"
    if not oxts_p.is_file():
        raise SceneError(path, f"no ego track (missing {oxts_p.name} in oxts/)")
    label_bytes = checked_file(path, within=base)  # regular files within the byte budget, inside the data
    checked_file(oxts_p, within=base)
    checked_file(calib_p, within=base)
    cam_to_imu = read_calib(calib_p)
    try:
        oxts = np.loadtxt(oxts_p, ndmin=2)
    except ValueError as exc:
        raise SceneError(str(oxts_p), f"unreadable OXTS ({exc})") from None
    if oxts.shape[1] != OXTS_COLUMNS or len(oxts) < 2:
        raise SceneError(str(oxts_p), f"OXTS must be (frames, {OXTS_COLUMNS}), got {oxts.shape}")
    lat, lon, yaw = oxts[:, 0], oxts[:, 1], oxts[:, 5]
    scale = np.cos(lat[0] * np.pi / 180.0)
    ex = scale * EARTH_RADIUS * np.pi * lon / 180.0
    ey = scale * EARTH_RADIUS * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    ego_xy = np.c_[ex - ex[0], ey - ey[0]]
    vf, vl = oxts[:, 8], oxts[:, 9]
    ego_v = np.c_[vf * np.cos(yaw) - vl * np.sin(yaw), vf * np.sin(yaw) + vl * np.cos(yaw)]
    n_frames = len(oxts)
    check_timeline(path, (n_frames - 1) * FRAME_DT, n_frames)
    t_src = np.arange(n_frames) * FRAME_DT
    t_grid = grid(float(t_src[-1]), cfg.scene)
    issues: list[str] = []
    ego = build_track(issues, "ego", "vehicle", t_src, ego_xy, yaw, ego_v, np.ones(n_frames, bool),
                      *KITTI_EGO_SIZE, t_grid, cfg.scene)
    ego = check_ego(path, ego, cfg.scene, issues, "ego")
    rows: dict[str, list[list[float]]] = {}
    kinds: dict[str, str] = {}
    try:
        text = read_text(lab)
    except OSError as exc:
        raise SceneError(path, f"unreadable label file ({exc})") from None
    if label_bytes == 0:
        issues.append("label file is empty (0 bytes): read as a sequence without objects")
    for ln, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < LABEL_COLUMNS:
            raise SceneError(path, f"line {ln}: {len(parts)} columns, expected {LABEL_COLUMNS} (truncated?)")
        if parts[2] == "DontCare":
            continue
        tid = parts[1]
        if not tid.lstrip("-").isdigit():
            raise SceneError(path, f"line {ln}: track id {tid!r} is not an integer")
        if parts[2] not in TYPE_MAP:
            if tid not in kinds:
                issues.append(f"track {tid}: unknown agent type {parts[2]!r}, skipped")
                kinds[tid] = ""
            continue
        try:
            vals = [float(v) for v in (parts[0], *parts[10:17])]
        except ValueError as exc:
            raise SceneError(path, f"line {ln}: {exc}") from None
        kinds.setdefault(tid, TYPE_MAP[parts[2]])
        rows.setdefault(tid, []).append(vals)
    agents = []
    for tid in sorted(rows, key=int):
        if not kinds.get(tid):
            continue
        a = np.array(rows[tid])
        if not (np.isfinite(a[:, 0]).all() and (a[:, 0] >= 0).all() and (a[:, 0] < n_frames).all()):
            issues.append(f"track {tid}: frames outside the OXTS range, skipped")
            continue
        a, why = _unique_frames(a)
        if why:
            issues.append(f"track {tid}: {why}")
        if not len(a):
            continue
        f = a[:, 0].astype(int)
        h, w, length, ry = a[:, 1], a[:, 2], a[:, 3], a[:, 7]
        p_cam = np.c_[a[:, 4], a[:, 5] - h / 2, a[:, 6], np.ones(len(a))]  # box centre (y is down)
        p_imu = (cam_to_imu @ p_cam.T).T[:, :2]
        d_cam = np.c_[np.cos(ry), np.zeros(len(a)), -np.sin(ry)]
        d_imu = (cam_to_imu[:3, :3] @ d_cam.T).T
        yaw_e = np.arctan2(d_imu[:, 1], d_imu[:, 0])
        c, s = np.cos(yaw[f]), np.sin(yaw[f])
        xy = ego_xy[f] + np.c_[c * p_imu[:, 0] - s * p_imu[:, 1], s * p_imu[:, 0] + c * p_imu[:, 1]]
        tr = build_track(issues, tid, kinds[tid], t_src[f], xy, yaw[f] + yaw_e, None, np.ones(len(a), bool),
                         float(np.nanmedian(length)), float(np.nanmedian(w)), t_grid, cfg.scene)
        if tr is not None:
            agents.append(tr)
    return [Scene(SOURCE, f"{SOURCE}/{seq}", path, t_grid, ego, tuple(agents), (), (), tuple(issues))]


register_reader(Reader("kitti", discover, read))
