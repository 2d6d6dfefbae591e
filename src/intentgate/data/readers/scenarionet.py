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
        import _compat_pickle  # Python 2 names of protocol 0–2 pickles (``__builtin__.set``)

        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        try:
            return SAFE_GLOBALS[(module, name)]
        except KeyError:
            raise UnsafePickleError(f"refused global {module}.{name}") from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refused persistent id")


def safe_load(data: bytes) -> Any:
    """Unpickle ``data`` through `SafeUnpickler`."""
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


def _map(features: dict[str, Any], cfg: CorpusConfig) -> tuple[tuple[Lane, ...], tuple[RoadLine, ...]]:
    lanes: list[Lane] = []
    lines: list[RoadLine] = []
    sc = cfg.scene
    for fid in sorted(features, key=str):
        f = features[fid]
        ftype = str(f.get("type", ""))
        if "polyline" not in f:
            continue
        poly = np.asarray(f["polyline"], float)
        if poly.ndim != 2 or len(poly) < 2:
            continue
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
    try:
        with open(path, "rb") as fh:
            d = safe_load(fh.read())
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
    ts = ts - ts[0]
    t_grid = grid(float(ts[-1]), cfg.scene)
    issues: list[str] = []
    ego = None
    agents = []
    sdc = str(md.get("sdc_id", ""))
    for tid in sorted(d["tracks"], key=str):
        tr = d["tracks"][tid]
        raw_type = str(tr.get("type", ""))
        if raw_type not in TYPE_MAP:
            issues.append(f"track {tid}: unknown agent type {raw_type!r}, skipped")
            continue
        st = tr["state"]
        try:
            pos = np.asarray(st["position"], float)
            valid = np.asarray(st["valid"], bool).reshape(-1)
            heading = np.asarray(st["heading"], float).reshape(-1)
            vel = np.asarray(st["velocity"], float)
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
    lanes, lines = _map(d.get("map_features", {}) or {}, cfg)
    scene_name = str(md.get("scenario_id", md.get("id", Path(path).stem)))
    return [Scene(source, f"{source}/{scene_name}", path, t_grid, ego, tuple(agents), lanes, lines,
                  tuple(issues))]


register_reader(Reader("scenarionet", discover, read))
