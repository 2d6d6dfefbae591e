"""ScenarioNet scenario pickles (nuScenes-mini, Waymo Open Motion): tracks, ego (`sdc_id`), map.

A pickle can run code while it loads, so these files go through `SafeUnpickler`: it admits only the
globals a ScenarioNet scenario contains (builtin containers and scalars, numpy arrays, dtypes and
scalars, ``collections.defaultdict`` / ``OrderedDict``, ``_codecs.encode`` for bytes in old protocols);
any other global refuses the file as damaged, naming the global, before anything it names is imported
or called.
"""

from __future__ import annotations

import codecs
import collections
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from ..budget import DEFAULT_BUDGET, MapBudget, ReaderBudget, check_timeline, read_bytes, scan_pickle
from ..config import CorpusConfig
from ..scene import Lane, RoadLine, Scene, SceneError, Track, bound_lane_width, grid, line_kind, resample_polyline
from . import Reader, register_reader
from ._common import build_track, check_ego, crop_track, find_files, pseudo_ego_candidates

#: ScenarioNet object types → scene kinds. Any other type is reported and the track skipped.
TYPE_MAP: dict[str, str] = {
    "VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "cyclist",
    "TRAFFIC_CONE": "static", "TRAFFIC_BARRIER": "static", "TRAFFIC_OBJECT": "static",
    "OTHER": "other",
}
#: Dataset names in ScenarioNet metadata → corpus source names.
SOURCES: dict[str, str] = {"nuscenes": "scenarionet-nuscenes", "waymo": "scenarionet-waymo"}


def _numpy_globals() -> dict[tuple[str, str], Any]:
    from numpy._core import multiarray, numeric

    out: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for mod in ("numpy.core", "numpy._core"):  # numpy 1.x and 2.x spell the pickled module differently
        out[(f"{mod}.multiarray", "_reconstruct")] = multiarray._reconstruct
        out[(f"{mod}.multiarray", "scalar")] = multiarray.scalar
        out[(f"{mod}.numeric", "_frombuffer")] = numeric._frombuffer  # type: ignore[attr-defined]  # private
    return out


#: (module, name) → object: the only globals a ScenarioNet pickle may reference.
SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    **{("builtins", t.__name__): t for t in (dict, list, tuple, set, frozenset, str, bytes, bytearray, int,
                                               float, complex, bool, slice, range)},
    ("collections", "defaultdict"): collections.defaultdict,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("_codecs", "encode"): codecs.encode,  # protocol 0–2 pickles carry numpy bytes as latin-1 text
    **_numpy_globals(),
}


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle references a global outside `SAFE_GLOBALS` (never imported, never called)."""


def admitted(module: str, name: str) -> tuple[str, str]:
    """The `SAFE_GLOBALS` key of a pickled global (Python 2 names mapped); raises `UnsafePickleError`."""
    import _compat_pickle  # Python 2 names of protocol 0–2 pickles (``__builtin__.set``)

    if (module, name) in _compat_pickle.NAME_MAPPING:
        module, name = _compat_pickle.NAME_MAPPING[(module, name)]
    module = _compat_pickle.IMPORT_MAPPING.get(module, module)
    if (module, name) not in SAFE_GLOBALS:
        raise UnsafePickleError(f"refused global {module}.{name}")
    return module, name


class SafeUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` that resolves only `SAFE_GLOBALS` and has no persistent ids.

    >>> safe_load(pickle.dumps({"a": np.zeros(2)}))["a"].shape
    (2,)
    >>> safe_load(pickle.dumps(print))
    Traceback (most recent call last):
    ...
    intentgate.data.readers.scenarionet.UnsafePickleError: refused global builtins.print
    """

    def find_class(self, module: str, name: str) -> Any:
        return SAFE_GLOBALS[admitted(module, name)]

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refused persistent id")


def safe_load(data: bytes, path: str = "<bytes>", budget: ReaderBudget = DEFAULT_BUDGET) -> Any:
    """Unpickle ``data`` through `SafeUnpickler` after `budget.scan_pickle` admitted its nesting, element
    count and array sizes (raises `BudgetError` before anything is built)."""
    scan_pickle(data, path, admitted, budget)
    return SafeUnpickler(io.BytesIO(data)).load()


def parse_line_type(raw: str) -> str:
    """``ROAD_LINE_BROKEN_SINGLE_WHITE`` → ``broken_white``; ``ROAD_EDGE_*`` → ``edge_unknown``.

    >>> parse_line_type("ROAD_LINE_SOLID_DOUBLE_YELLOW"), parse_line_type("ROAD_EDGE_BOUNDARY")
    ('double_yellow', 'edge_unknown')
    """
    raw = raw.upper()
    if raw.startswith("ROAD_EDGE"):
        return line_kind("edge", "unknown")
    colour = "yellow" if "YELLOW" in raw else "white" if "WHITE" in raw else "unknown"
    if "DOUBLE" in raw:
        style = "double"
    elif "BROKEN" in raw:
        style = "broken"
    elif "SOLID" in raw:
        style = "solid"
    else:
        style = "unknown"
    return line_kind(style, colour)


def discover(root: Path) -> list[str]:
    base = Path(root) / "scenarionet"
    return find_files(base, ".pkl")


def _size(state: dict[str, Any], key: str, valid: np.ndarray, default: float) -> float:
    v = np.asarray(state.get(key, default), float).reshape(-1)
    if v.size > 1 and len(v) == len(valid) and valid.any():
        v = v[valid]
    v = v[np.isfinite(v) & (v > 0)]
    return float(np.median(v)) if v.size else default


def _field(state: dict[str, Any], key: str, dtype: type, cols: tuple[int, ...]) -> np.ndarray:
    """``state[key]`` as (T,) (``cols`` empty; (T, 1) accepted) or (T, c) with c in ``cols``; raises
    ValueError naming the field and its shape otherwise (e.g. a heading stored as (T, 2))."""
    a = np.asarray(state[key], dtype)
    if not cols and (a.ndim == 1 or (a.ndim == 2 and a.shape[1] == 1)):
        return a.reshape(-1)
    if cols and a.ndim == 2 and a.shape[1] in cols:
        return a
    want = "(T,)" if not cols else " or ".join(f"(T, {c})" for c in cols)
    raise ValueError(f"{key} has shape {a.shape}, expected {want}")


def _check_shapes(path: str, tracks: dict[Any, Any]) -> None:
    """Refuse a file with a track state array of the wrong shape (`_field`), naming the track and field:
    flattened, a heading stored as (T, 2) would give twice the samples (`SceneError`)."""
    for tid in sorted(tracks, key=str):
        st = tracks[tid].get("state") if isinstance(tracks[tid], dict) else None
        if not isinstance(st, dict):
            continue
        for key, dtype, cols in _FIELDS:
            if key in st:
                try:
                    _field(st, key, dtype, cols)
                except (TypeError, ValueError) as exc:
                    raise SceneError(path, f"track {tid}: {exc}") from None


#: state field → (dtype, allowed column counts; empty: (T,) or (T, 1))
_FIELDS: tuple[tuple[str, type, tuple[int, ...]], ...] = (
    ("position", float, (2, 3)), ("valid", bool, ()), ("heading", float, ()), ("velocity", float, (2,)))


def _map(features: dict[str, Any], cfg: CorpusConfig, path: str = "<map>") -> tuple[tuple[Lane, ...],
                                                                                  tuple[RoadLine, ...], int]:
    """Lanes (every ``LANE_*`` type, coarse ``LANE_UNKNOWN`` included: a lane is a lane), road lines and
    edges (``ROAD_EDGE_*``, coarse ones included) and how many lanes fell back to the default width
    (`scene.bound_lane_width`). A map with lane features of which none has a usable polyline is refused
    (`SceneError`): its scene would silently be labelled against the ego's path."""
    lanes: list[Lane] = []
    lines: list[RoadLine] = []
    sc = cfg.scene
    room = MapBudget(path, sc.lane_point_spacing)  # extent, line length, points: before resampling
    n_lane_features = 0
    width_fallbacks = 0
    for fid in sorted(features, key=str):
        f = features[fid]
        if not isinstance(f, dict):
            continue
        ftype = str(f.get("type", ""))
        n_lane_features += ftype.startswith("LANE")
        if "polyline" not in f:
            continue
        try:
            poly = np.asarray(f["polyline"], float)
        except (TypeError, ValueError):
            continue
        if poly.ndim != 2 or len(poly) < 2 or poly.shape[1] < 2:
            continue
        room.add(f"map feature {fid}", poly)
        if ftype.startswith("LANE"):
            centre = resample_polyline(poly, sc.lane_point_spacing)
            if len(centre) < 2:
                continue
            w = np.full(len(centre), sc.default_lane_width)
            raw_w = f.get("width")
            if raw_w is not None:
                raw_w = np.asarray(raw_w, float)
                if raw_w.ndim == 2 and raw_w.shape[1] == 2 and len(raw_w) == len(poly):
                    tot = raw_w.sum(1)
                    if np.isfinite(tot).all() and (tot > 0).all():
                        s_src = np.linspace(0, 1, len(tot))
                        w = np.interp(np.linspace(0, 1, len(centre)), s_src, tot)
            w, fell_back = bound_lane_width(w, sc)
            width_fallbacks += fell_back
            left = f.get("left_boundaries") or []
            right = f.get("right_boundaries") or []
            lk = parse_line_type(left[0]["boundary_type"]) if left else "unknown_unknown"
            rk = parse_line_type(right[0]["boundary_type"]) if right else "unknown_unknown"
            lanes.append(Lane(str(fid), centre, w, lk, rk))
        elif ftype.startswith("ROAD_LINE") or ftype.startswith("ROAD_EDGE"):
            lines.append(RoadLine(str(fid), poly[:, :2].copy(), parse_line_type(ftype)))
    if n_lane_features and not lanes:
        raise SceneError(path, f"map has {n_lane_features} lane feature(s) but no usable lane polyline "
                               "(empty or malformed)")
    return tuple(lanes), tuple(lines), width_fallbacks


def read(path: str, cfg: CorpusConfig) -> list[Scene]:
    """One pickle → one scene; raises `SceneError` on a corrupt file or a missing ego."""
    data = read_bytes(path)  # a regular file within the byte budget (BudgetError otherwise)
    try:
        d = safe_load(data, path)
    except SceneError:
        raise
    except UnsafePickleError as exc:
        raise SceneError(path, f"damaged file: {exc} (a ScenarioNet pickle holds only builtin containers "
                               "and numpy arrays; nothing was run)") from None
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means a corrupt file
        raise SceneError(path, f"cannot unpickle ({type(exc).__name__}: {exc})") from None
    if not isinstance(d, dict) or not {"tracks", "metadata"} <= set(d):
        raise SceneError(path, "not a ScenarioNet scenario dict (no 'tracks'/'metadata')")
    md = d["metadata"]
    dataset = str(md.get("dataset", "")).lower()
    if dataset not in SOURCES:
        raise SceneError(path, f"unknown ScenarioNet dataset {dataset!r}")
    source = SOURCES[dataset]
    ts = np.asarray(md.get("ts", []), float).reshape(-1)
    if ts.size < 2 or not np.isfinite(ts).all():
        raise SceneError(path, "metadata 'ts' missing or non-finite")
    if (np.diff(ts) < 0).any():
        raise SceneError(path, f"metadata 'ts' goes back in time at {int((np.diff(ts) < 0).sum())} step(s)")
    ts = ts - ts[0]
    check_timeline(path, float(ts[-1]), ts.size)  # before the cycle grid is made
    t_grid = grid(float(ts[-1]), cfg.scene)
    issues: list[str] = []
    has_ego = "sdc_id" in md  # no ego marked: pseudo-egos (`PseudoEgoConfig`)
    sdc = str(md.get("sdc_id", ""))
    tracks = d["tracks"] if isinstance(d["tracks"], dict) else {}
    _check_shapes(path, tracks)
    _check_states(path, tracks, len(ts))
    built: list[Track] = []
    for tid in sorted(tracks, key=str):
        tr = tracks[tid]
        raw_type = str(tr.get("type", ""))
        if raw_type not in TYPE_MAP:
            issues.append(f"track {tid}: unknown agent type {raw_type!r}, skipped")
            continue
        st = tr["state"]
        try:
            pos = _field(st, "position", float, (2, 3))
            valid = _field(st, "valid", bool, ())
            heading = _field(st, "heading", float, ())
            vel = _field(st, "velocity", float, (2,))
        except (KeyError, ValueError, TypeError) as exc:
            issues.append(f"track {tid}: malformed state ({exc}), skipped")
            continue
        n = min(len(pos), len(valid), len(heading), len(vel), len(ts))
        if n < len(ts) and str(tid) == sdc:
            raise SceneError(path, f"ego track has {n} samples for {len(ts)} timestamps (truncated)")
        length = _size(st, "length", valid[:n], 4.5)
        width = _size(st, "width", valid[:n], 1.8)
        track = build_track(issues, str(tid), TYPE_MAP[raw_type], ts[:n], pos[:n], heading[:n], vel[:n],
                            valid[:n], length, width, t_grid, cfg.scene)
        if track is not None:
            built.append(track)
    lanes, lines, width_fallbacks = _map(d.get("map_features", {}) or {}, cfg, path)
    scene_name = str(md.get("scenario_id", md.get("id", Path(path).stem)))
    if has_ego:
        ego = next((t for t in built if t.track_id == sdc), None)
        ego = check_ego(path, ego, cfg.scene, issues, sdc)
        return [Scene(source, f"{source}/{scene_name}", path, t_grid, ego,
                      tuple(t for t in built if t.track_id != sdc), lanes, lines, tuple(issues),
                      lane_width_fallbacks=width_fallbacks)]
    chosen = [tr for tr, why in pseudo_ego_candidates(built, lanes, cfg) if why == "qualifies"]
    if not chosen:
        raise SceneError(path, "no ego marked and no vehicle qualifies as pseudo-ego (observed "
                               f"{cfg.pseudo_ego.min_duration_s:g} s, moving {cfg.pseudo_ego.min_travel:g} m, "
                               f"on a lane {cfg.pseudo_ego.min_on_lane:.0%})", damaged=False)
    scenes = []
    for n_ego, ego in enumerate(chosen[: cfg.pseudo_ego.per_scene]):
        seen = np.flatnonzero(ego.valid)
        sl = slice(int(seen[0]), int(seen[-1]) + 1)  # cropped to the pseudo-ego's observed span
        ego_c = check_ego(path, crop_track(ego, sl), cfg.scene, issues, ego.track_id)
        agents = tuple(c for c in (crop_track(t, sl) for t in built if t.track_id != ego.track_id)
                       if c.valid.sum() >= cfg.scene.min_track_steps)
        sid = f"{source}/{scene_name}" + ("" if n_ego == 0 else f"#ego{ego.track_id}")
        scenes.append(Scene(source, sid, path, np.round(t_grid[sl] - t_grid[sl][0], 6), ego_c, agents, lanes,
                            lines, tuple(issues), pseudo_ego=True, lane_width_fallbacks=width_fallbacks))
    return scenes


#: rad, a heading beyond this (2π and a rounding margin) in any track means degrees, not radians
MAX_ABS_HEADING = 2 * np.pi + 1e-3


def _check_states(path: str, tracks: dict[Any, Any], n_ts: int) -> None:
    """Refuse a file whose track arrays disagree in length with each other or with the timestamps, or
    whose headings are not radians (|heading| > 2π: degrees), naming the track (`SceneError`): both would
    be silently mislabelled otherwise."""
    for tid in sorted(tracks, key=str):
        st = tracks[tid].get("state") if isinstance(tracks[tid], dict) else None
        if not isinstance(st, dict):
            continue
        lens = {}
        for key in ("position", "heading", "velocity", "valid"):
            try:
                lens[key] = len(st[key])
            except (KeyError, TypeError):
                continue
        if len(set(lens.values())) > 1 or any(v != n_ts for v in lens.values()):
            shown = ", ".join(f"{k} {v}" for k, v in lens.items())
            raise SceneError(path, f"track {tid}: state arrays disagree in length ({shown}; {n_ts} timestamps)")
        try:
            h = np.asarray(st["heading"], float).reshape(-1)
            ok = np.asarray(st["valid"], bool).reshape(-1)
        except (KeyError, TypeError, ValueError):
            continue
        with np.errstate(invalid="ignore"):
            big = ok & np.isfinite(h) & (np.abs(h) > MAX_ABS_HEADING)
        if big.any():
            raise SceneError(path, f"track {tid}: heading {float(h[big][0]):.1f} beyond ±2π at "
                                   f"{int(big.sum())} step(s): degrees, not radians")


register_reader(Reader("scenarionet", discover, read))
