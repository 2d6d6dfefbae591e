"""CommonRoad XML scenarios (NGSIM US-101, Lankershim, Peachtree) through `commonroad-io`.

NGSIM has no instrumented ego vehicle: the logged car observed longest (ties: lowest id) becomes the
pseudo-ego (``CorpusConfig.commonroad_egos`` of them per scenario), and the scene is cropped to its
lifetime."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..budget import MapBudget, check_timeline, checked_file
from ..config import CorpusConfig
from ..scene import Lane, RoadLine, Scene, SceneError, grid, line_kind, resample_polyline
from . import Reader, register_reader
from ._common import build_track, check_ego, find_files, require

#: CommonRoad ObstacleType values → scene kinds. Any other type is reported and the obstacle skipped.
TYPE_MAP: dict[str, str] = {
    **{c: "vehicle" for c in ("car", "truck", "bus", "taxi", "priorityVehicle", "motorcycle")},
    "bicycle": "cyclist", "pedestrian": "pedestrian", "train": "other", "unknown": "other",
    **{c: "static" for c in ("parkedVehicle", "constructionZone", "roadBoundary", "building", "pillar",
                             "medianStrip")},
}
#: CommonRoad LineMarking values → road-line styles (CommonRoad gives no colour).
MARKING: dict[str, str] = {"dashed": "broken", "broad_dashed": "broken", "solid": "solid",
                           "broad_solid": "solid", "no_marking": "none", "unknown": "unknown"}
SOURCE = "commonroad-ngsim"
#: Loggers of commonroad-io whose known notices are silenced at the reader and counted instead.
QUIET_LOGGERS: tuple[str, ...] = ("commonroad.common.reader.file_reader_xml",)
#: A silenced notice contains one of these (2020a-format intersections mapped to the new format).
KNOWN_NOTICES: tuple[str, ...] = ("is of deprecated format",)


class _CountNotices(logging.Filter):
    """Swallow and count the known commonroad-io notices; let every other record through."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def filter(self, record: logging.LogRecord) -> bool:
        if any(k in record.getMessage() for k in KNOWN_NOTICES):
            self.count += 1
            return False
        return True


@contextlib.contextmanager
def count_known_notices() -> Iterator[_CountNotices]:
    """Silence `KNOWN_NOTICES` of `QUIET_LOGGERS` inside the block; ``.count`` says how many there were."""
    f = _CountNotices()
    loggers = [logging.getLogger(n) for n in QUIET_LOGGERS]
    for lg in loggers:
        lg.addFilter(f)
    try:
        yield f
    finally:
        for lg in loggers:
            lg.removeFilter(f)


def discover(root: Path) -> list[str]:
    base = Path(root) / "commonroad"
    return find_files(base, ".xml")


def _states(ob: Any) -> list[Any]:
    states = [ob.initial_state]
    pred = getattr(ob, "prediction", None)
    if pred is not None and hasattr(pred, "trajectory"):
        states += list(pred.trajectory.state_list)
    return states


def _marking(m: Any) -> str:
    v = getattr(m, "value", str(m)) if m is not None else "unknown"
    return line_kind(MARKING.get(str(v), "unknown"), "unknown")


def read(path: str, cfg: CorpusConfig) -> list[Scene]:
    """One XML file → ``cfg.commonroad_egos`` scenes (one per pseudo-ego)."""
    reader_mod = require("commonroad.common.file_reader", "commonroad-io", path)
    checked_file(path)  # a regular file within the byte budget, before the XML parser opens it
    try:
        with count_known_notices() as notices:
            scenario, _ = reader_mod.CommonRoadFileReader(path).open()
    except Exception as exc:  # noqa: BLE001 - XML/parse errors of every kind mean a damaged file
        raise SceneError(path, f"cannot parse CommonRoad XML ({type(exc).__name__}: {exc})") from None
    dt = float(scenario.dt)
    check_timeline(path, 0.0, 0, dt)  # the declared step, before any time step is scaled by it
    raw: list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float]] = []
    issues: list[str] = []
    for ob in sorted(scenario.dynamic_obstacles, key=lambda o: o.obstacle_id):
        tname = str(getattr(ob.obstacle_type, "value", ob.obstacle_type))
        if tname not in TYPE_MAP:
            issues.append(f"obstacle {ob.obstacle_id}: unknown agent type {tname!r}, skipped")
            continue
        st = _states(ob)
        steps = np.array([s.time_step for s in st], float)
        if len(steps) and np.isfinite(steps).all():
            check_timeline(path, float(steps.max() - min(steps.min(), 0.0)) * dt, len(steps))
        xy = np.array([np.asarray(s.position, float)[:2] for s in st])
        yaw = np.array([float(getattr(s, "orientation", np.nan)) for s in st])
        spd = np.array([float(getattr(s, "velocity", np.nan)) for s in st])
        vel = np.c_[spd * np.cos(yaw), spd * np.sin(yaw)]
        shape = ob.obstacle_shape
        length, width = float(getattr(shape, "length", 4.5)), float(getattr(shape, "width", 1.8))
        raw.append((str(ob.obstacle_id), TYPE_MAP[tname], steps, xy, yaw, vel, length, width))
    cars = sorted((r for r in raw if r[1] == "vehicle" and len(r[2]) >= cfg.scene.min_track_steps),
                  key=lambda r: (-len(r[2]), int(r[0])))
    if not cars and scenario.dynamic_obstacles and not any(
            hasattr(getattr(o, "prediction", None), "trajectory") for o in scenario.dynamic_obstacles):
        raise SceneError(path, "no trajectories (set-based predictions only): nothing to read", damaged=False)
    if not cars:
        raise SceneError(path, "no ego track (no vehicle to act as pseudo-ego)")
    lanes, lines = [], []
    room = MapBudget(path, cfg.scene.lane_point_spacing)  # extent, lane length, points: before resampling
    for ll in sorted(scenario.lanelet_network.lanelets, key=lambda x: x.lanelet_id):
        for side in ("center", "left", "right"):
            room.add(f"lanelet {ll.lanelet_id} {side} line", np.asarray(getattr(ll, f"{side}_vertices"), float))
        centre = resample_polyline(ll.center_vertices, cfg.scene.lane_point_spacing)
        if len(centre) < 2:
            continue
        w = np.hypot(*(np.asarray(ll.left_vertices) - np.asarray(ll.right_vertices)).T)
        width = np.interp(np.linspace(0, 1, len(centre)), np.linspace(0, 1, len(w)), w)
        lk, rk = _marking(ll.line_marking_left_vertices), _marking(ll.line_marking_right_vertices)
        lanes.append(Lane(str(ll.lanelet_id), centre, width, lk, rk))
        lines.append(RoadLine(f"{ll.lanelet_id}/left", np.asarray(ll.left_vertices, float), lk))
        lines.append(RoadLine(f"{ll.lanelet_id}/right", np.asarray(ll.right_vertices, float), rk))
    scenes = []
    stem = Path(path).stem
    for n, ego_raw in enumerate(cars[: cfg.commonroad_egos]):
        t_start, t_end = ego_raw[2].min(), ego_raw[2].max()
        t_grid = grid((t_end - t_start) * dt, cfg.scene)
        sc_issues = list(issues)
        ego = None
        agents = []
        for tid, kind, steps, xy, yaw, vel, length, width in raw:
            tr = build_track(sc_issues, tid, kind, (steps - t_start) * dt, xy, yaw, vel,
                             np.ones(len(steps), bool), length, width, t_grid, cfg.scene)
            if tr is None:
                continue
            if tid == ego_raw[0]:
                ego = tr
            else:
                agents.append(tr)
        ego = check_ego(path, ego, cfg.scene, sc_issues, ego_raw[0])
        sid = f"{SOURCE}/{stem}" if n == 0 else f"{SOURCE}/{stem}#ego{ego_raw[0]}"
        scenes.append(Scene(SOURCE, sid, path, t_grid, ego, tuple(agents), tuple(lanes), tuple(lines),
                            tuple(sc_issues), library_warnings=notices.count))
    return scenes


register_reader(Reader("commonroad", discover, read))
