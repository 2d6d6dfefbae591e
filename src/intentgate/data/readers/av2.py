"""Argoverse 2: sensor logs (annotations.feather in the ego frame + city_SE3_egovehicle poses + vector
map JSON) and motion-forecasting scenarios (scenario_*.parquet + map JSON). Needs `pyarrow`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..budget import MapBudget, check_timeline, checked_file, read_text
from ..config import CorpusConfig
from ..scene import Lane, RoadLine, Scene, SceneError, grid, line_kind, resample_polyline
from . import Reader, register_reader
from ._common import build_track, check_ego, require

#: AV2 sensor-dataset cuboid categories → scene kinds. Any other category is reported and skipped.
SENSOR_TYPES: dict[str, str] = {
    **{c: "vehicle" for c in ("REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK",
                              "TRUCK_CAB", "VEHICULAR_TRAILER", "SCHOOL_BUS", "ARTICULATED_BUS",
                              "MESSAGE_BOARD_TRAILER", "RAILED_VEHICLE")},
    **{c: "pedestrian" for c in ("PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER")},
    **{c: "cyclist" for c in ("BICYCLIST", "MOTORCYCLIST", "WHEELED_RIDER")},
    **{c: "static" for c in ("BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "SIGN", "STOP_SIGN",
                             "MOBILE_PEDESTRIAN_CROSSING_SIGN", "TRAFFIC_LIGHT_TRAILER")},
    **{c: "other" for c in ("BICYCLE", "MOTORCYCLE", "WHEELED_DEVICE", "DOG", "ANIMAL")},
}
#: AV2 forecasting object types → scene kinds.
FORECAST_TYPES: dict[str, str] = {
    "vehicle": "vehicle", "bus": "vehicle", "pedestrian": "pedestrian", "cyclist": "cyclist",
    "motorcyclist": "cyclist", "riderless_bicycle": "static", "static": "static", "construction": "static",
    "background": "other", "unknown": "other",
}
#: Default box sizes (m) where the forecasting data gives none: kind → (length, width).
DEFAULT_SIZE: dict[str, tuple[float, float]] = {
    "vehicle": (4.5, 1.9), "pedestrian": (0.6, 0.6), "cyclist": (1.8, 0.7), "static": (1.0, 1.0),
    "other": (1.0, 1.0),
}
#: Columns the sensor-log tables must have.
SENSOR_ANN_COLUMNS = ("timestamp_ns", "track_uuid", "category", "qw", "qx", "qy", "qz", "tx_m", "ty_m",
                      "length_m", "width_m")
SENSOR_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m")
AV2_EGO_SIZE = (4.9, 2.0)  # m, Argoverse 2 data-collection vehicle (length, width), approximate
NS = 1e-9  # s per ns


def mark_kind(raw: str) -> str:
    """AV2 lane-mark type → road-line kind.

    >>> mark_kind("DASHED_WHITE"), mark_kind("DOUBLE_SOLID_YELLOW"), mark_kind("NONE")
    ('broken_white', 'double_yellow', 'none_unknown')
    """
    raw = raw.upper()
    colour = "yellow" if "YELLOW" in raw else "white" if "WHITE" in raw else "unknown"
    if raw == "NONE":
        style = "none"
    elif raw.startswith("DOUBLE"):
        style = "double"
    elif "DASH" in raw:
        style = "broken"
    elif "SOLID" in raw:
        style = "solid"
    else:
        style = "unknown"
    return line_kind(style, colour)


def discover(root: Path) -> list[str]:
    base = Path(root) / "av2"
    items = [str(p.parent) for p in base.glob("sensor/*/annotations.feather")]
    items += [str(p) for p in base.glob("forecasting/*/scenario_*.parquet")]
    return sorted(items)


def _base(p: Path) -> Path | None:
    """The ``av2`` folder above ``p`` (symlinks inside a log may not lead out of it), if any."""
    return next((q for q in p.parents if q.name == "av2"), None)


def _yaw(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def _read_map(path: Path, cfg: CorpusConfig) -> tuple[tuple[Lane, ...], tuple[RoadLine, ...]]:
    try:
        m = json.loads(read_text(path, within=_base(path)))
        segs: dict[str, Any] = m["lane_segments"]
    except SceneError:
        raise
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        raise SceneError(str(path), f"unreadable vector map ({type(exc).__name__}: {exc})") from None
    lanes: list[Lane] = []
    lines: list[RoadLine] = []
    room = MapBudget(str(path), cfg.scene.lane_point_spacing)  # extent, lane length, points: before resampling
    for sid in sorted(segs, key=lambda s: int(s) if str(s).isdigit() else 0):
        s = segs[sid]
        try:
            if s.get("lane_type") == "BIKE":
                continue
            left = np.array([[p["x"], p["y"]] for p in s["left_lane_boundary"]], float).reshape(-1, 2)
            right = np.array([[p["x"], p["y"]] for p in s["right_lane_boundary"]], float).reshape(-1, 2)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise SceneError(str(path), f"lane segment {sid}: malformed ({type(exc).__name__}: {exc})") from None
        lim = cfg.scene.max_abs_position  # NaN / Inf / implausible boundary points are dropped
        left, right = left[(np.abs(left) <= lim).all(1)], right[(np.abs(right) <= lim).all(1)]
        if len(left) < 2 or len(right) < 2:
            continue
        room.add(f"lane segment {sid} left boundary", left)
        room.add(f"lane segment {sid} right boundary", right)
        span = max(np.hypot(*np.diff(left, axis=0).T).sum(), np.hypot(*np.diff(right, axis=0).T).sum())
        n = max(2, int(np.ceil(span / cfg.scene.lane_point_spacing)))

        def along(p: np.ndarray, n: int = n) -> np.ndarray:
            s_ = np.r_[0.0, np.cumsum(np.hypot(*np.diff(p, axis=0).T))]
            q = np.linspace(0.0, s_[-1], n)
            return np.c_[np.interp(q, s_, p[:, 0]), np.interp(q, s_, p[:, 1])]

        lp, rp = along(left), along(right)
        centre = resample_polyline((lp + rp) / 2, cfg.scene.lane_point_spacing)
        w = np.hypot(*(lp - rp).T)
        width = np.interp(np.linspace(0, 1, len(centre)), np.linspace(0, 1, len(w)), w)
        lk = mark_kind(str(s.get("left_lane_mark_type", "")))
        rk = mark_kind(str(s.get("right_lane_mark_type", "")))
        lanes.append(Lane(str(sid), centre, width, lk, rk))
        lines.append(RoadLine(f"{sid}/left", left, lk))
        lines.append(RoadLine(f"{sid}/right", right, rk))
    return tuple(lanes), tuple(lines)


def _map_file(folder: Path, path: str) -> Path:
    cands = sorted(folder.glob("log_map_archive_*.json")) + sorted(folder.glob("map/log_map_archive_*.json"))
    if not cands:
        raise SceneError(path, "no log_map_archive_*.json vector map")
    return cands[0]


def _read_sensor(path: str, cfg: CorpusConfig) -> Scene:
    feather = require("pyarrow.feather", "pyarrow", path)
    folder = Path(path)
    for name in ("annotations.feather", "city_SE3_egovehicle.feather"):
        checked_file(folder / name, within=_base(folder))  # regular files within the byte budget
    try:
        ann = feather.read_table(folder / "annotations.feather").to_pydict()
        pose = feather.read_table(folder / "city_SE3_egovehicle.feather").to_pydict()
    except Exception as exc:  # noqa: BLE001 - any Arrow error means a damaged file
        raise SceneError(path, f"unreadable feather ({type(exc).__name__}: {exc})") from None
    for name, table, need in (("annotations.feather", ann, SENSOR_ANN_COLUMNS),
                              ("city_SE3_egovehicle.feather", pose, SENSOR_POSE_COLUMNS)):
        missing = [k for k in need if k not in table]
        if missing:
            raise SceneError(path, f"{name}: missing columns {missing}")
    ts_all = np.asarray(ann["timestamp_ns"], np.int64)
    if ts_all.size == 0:
        raise SceneError(path, "annotations.feather has no rows")
    frames = np.unique(ts_all)
    p_ts = np.asarray(pose["timestamp_ns"], np.int64)
    if p_ts.size == 0:
        raise SceneError(path, "no ego track (city_SE3_egovehicle.feather is empty)")
    order = np.argsort(p_ts)
    p_ts = p_ts[order]
    pq = {k: np.asarray(pose[k], float)[order] for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m")}
    j = np.clip(np.searchsorted(p_ts, frames), 1, len(p_ts) - 1)
    j = np.where(np.abs(p_ts[j - 1] - frames) < np.abs(p_ts[j] - frames), j - 1, j)
    ego_yaw = _yaw(pq["qw"][j], pq["qx"][j], pq["qy"][j], pq["qz"][j])
    ego_xy = np.c_[pq["tx_m"][j], pq["ty_m"][j]]
    t_src = (frames - frames[0]) * NS
    check_timeline(path, float(t_src[-1]), len(ts_all))  # before the cycle grid is made
    t_grid = grid(float(t_src[-1]), cfg.scene)
    issues: list[str] = []
    ego = build_track(issues, "ego", "vehicle", t_src, ego_xy, ego_yaw, None, np.ones(len(frames), bool),
                      *AV2_EGO_SIZE, t_grid, cfg.scene)
    ego = check_ego(path, ego, cfg.scene, issues, "ego")
    frame_idx = np.searchsorted(frames, ts_all)
    cols = {k: np.asarray(ann[k], float) for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m", "length_m",
                                                  "width_m")}
    uuid = np.asarray(ann["track_uuid"], object)
    cat = np.asarray(ann["category"], object)
    agents = []
    for tid in sorted(set(uuid.tolist())):
        rows = np.flatnonzero(uuid == tid)
        rows = rows[np.argsort(frame_idx[rows])]
        raw = str(cat[rows[0]])
        if raw not in SENSOR_TYPES:
            issues.append(f"track {tid}: unknown agent type {raw!r}, skipped")
            continue
        f = frame_idx[rows]
        c, s = np.cos(ego_yaw[f]), np.sin(ego_yaw[f])
        lx, ly = cols["tx_m"][rows], cols["ty_m"][rows]
        xy = ego_xy[f] + np.c_[c * lx - s * ly, s * lx + c * ly]
        yaw = ego_yaw[f] + _yaw(cols["qw"][rows], cols["qx"][rows], cols["qy"][rows], cols["qz"][rows])
        tr = build_track(issues, str(tid), SENSOR_TYPES[raw], t_src[f], xy, yaw, None,
                         np.ones(len(rows), bool), float(np.nanmedian(cols["length_m"][rows])),
                         float(np.nanmedian(cols["width_m"][rows])), t_grid, cfg.scene)
        if tr is not None:
            agents.append(tr)
    lanes, lines = _read_map(_map_file(folder / "map", path), cfg)
    return Scene("av2-sensor", f"av2-sensor/{folder.name}", path, t_grid, ego, tuple(agents), lanes, lines,
                 tuple(issues))


def _read_forecasting(path: str, cfg: CorpusConfig) -> Scene:
    pq = require("pyarrow.parquet", "pyarrow", path)
    checked_file(path, within=_base(Path(path)))  # a regular file within the byte budget
    try:
        d = pq.read_table(path).to_pydict()
    except Exception as exc:  # noqa: BLE001 - any Arrow error means a damaged file
        raise SceneError(path, f"unreadable parquet ({type(exc).__name__}: {exc})") from None
    need = ("track_id", "object_type", "timestep", "position_x", "position_y", "heading", "velocity_x",
            "velocity_y")
    missing = [k for k in need if k not in d]
    if missing:
        raise SceneError(path, f"missing columns {missing}")
    tid = np.asarray(d["track_id"], object)
    step = np.asarray(d["timestep"], np.int64)
    if step.size == 0:
        raise SceneError(path, "scenario has no rows")
    issues: list[str] = []
    if (step < 0).any():  # before the grid: these rows would fall off it unnamed
        issues.append(f"{int((step < 0).sum())} row(s) at a negative timestep, dropped")
        keep = step >= 0
        d = {k: np.asarray(v, object)[keep] if k in need else v for k, v in d.items()}
        tid, step = tid[keep], step[keep]
        if step.size == 0:
            raise SceneError(path, "scenario has no rows at a non-negative timestep")
    check_timeline(path, float(step.max()) * cfg.scene.dt, int(step.size))  # before the cycle grid is made
    t_src_all = step * cfg.scene.dt  # AV2 forecasting is sampled at 10 Hz
    t_grid = grid(float(step.max()) * cfg.scene.dt, cfg.scene)
    xy_all = np.c_[np.asarray(d["position_x"], float), np.asarray(d["position_y"], float)]
    v_all = np.c_[np.asarray(d["velocity_x"], float), np.asarray(d["velocity_y"], float)]
    h_all = np.asarray(d["heading"], float)
    typ = np.asarray(d["object_type"], object)
    ego = None
    agents = []
    for k in sorted(set(tid.tolist())):
        rows = np.flatnonzero(tid == k)
        rows = rows[np.argsort(step[rows], kind="stable")]
        rep = np.r_[False, np.diff(step[rows]) == 0]
        if rep.any():  # one track given twice at one timestep: the first row is kept
            issues.append(f"track {k}: {int(rep.sum())} timestep(s) given more than once, first row kept")
            rows = rows[~rep]
        raw = str(typ[rows[0]])
        if k == "AV":
            kind = "vehicle"
        elif raw in FORECAST_TYPES:
            kind = FORECAST_TYPES[raw]
        else:
            issues.append(f"track {k}: unknown agent type {raw!r}, skipped")
            continue
        size = AV2_EGO_SIZE if k == "AV" else DEFAULT_SIZE[kind]
        tr = build_track(issues, str(k), kind, t_src_all[rows], xy_all[rows], h_all[rows], v_all[rows],
                         np.ones(len(rows), bool), *size, t_grid, cfg.scene)
        if tr is None:
            continue
        if k == "AV":
            ego = tr
        else:
            agents.append(tr)
    ego = check_ego(path, ego, cfg.scene, issues, "AV")
    folder = Path(path).parent
    lanes, lines = _read_map(_map_file(folder, path), cfg)
    sid = Path(path).stem.removeprefix("scenario_")
    return Scene("av2-forecasting", f"av2-forecasting/{sid}", path, t_grid, ego, tuple(agents), lanes,
                 lines, tuple(issues))


def read(path: str, cfg: CorpusConfig) -> list[Scene]:
    """A sensor-log folder or a forecasting parquet → one scene."""
    p = Path(path)
    if p.is_dir():
        return [_read_sensor(path, cfg)]
    return [_read_forecasting(path, cfg)]


register_reader(Reader("av2", discover, read))
