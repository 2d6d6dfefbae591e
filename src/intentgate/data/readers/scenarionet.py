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
from ..scene import Lane, RoadLine, Scene, SceneError, grid, line_kind, resample_polyline
from . import Reader, register_reader
from ._common import build_track, check_ego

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
    return sorted(str(p) for p in base.glob("*/*.pkl")) if base.is_dir() else []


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


def _map(features: dict[str, Any], cfg: CorpusConfig,
         path: str = "<map>") -> tuple[tuple[Lane, ...], tuple[RoadLine, ...]]:
    lanes: list[Lane] = []
    lines: list[RoadLine] = []
    sc = cfg.scene
    room = MapBudget(path, sc.lane_point_spacing)  # extent, line length, points: before resampling
    for fid in sorted(features, key=str):
        f = features[fid]
        ftype = str(f.get("type", ""))
        if "polyline" not in f:
            continue
        poly = np.asarray(f["polyline"], float)
        if poly.ndim != 2 or len(poly) < 2:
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
            left = f.get("left_boundaries") or []
            right = f.get("right_boundaries") or []
            lk = parse_line_type(left[0]["boundary_type"]) if left else "unknown_unknown"
            rk = parse_line_type(right[0]["boundary_type"]) if right else "unknown_unknown"
            lanes.append(Lane(str(fid), centre, w, lk, rk))
        elif ftype.startswith("ROAD_LINE") or ftype.startswith("ROAD_EDGE"):
            lines.append(RoadLine(str(fid), poly[:, :2].copy(), parse_line_type(ftype)))
    return tuple(lanes), tuple(lines)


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
    ego = None
    agents = []
    sdc = str(md.get("sdc_id", ""))
    _check_shapes(path, d["tracks"] if isinstance(d["tracks"], dict) else {})
    for tid in sorted(d["tracks"], key=str):
        tr = d["tracks"][tid]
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
        if track is None:
            continue
        if str(tid) == sdc:
            ego = track
        else:
            agents.append(track)
    ego = check_ego(path, ego, cfg.scene, issues, sdc)
    lanes, lines = _map(d.get("map_features", {}) or {}, cfg, path)
    scene_name = str(md.get("scenario_id", md.get("id", Path(path).stem)))
    return [Scene(source, f"{source}/{scene_name}", path, t_grid, ego, tuple(agents), lanes, lines,
                  tuple(issues))]


register_reader(Reader("scenarionet", discover, read))
