"""``intentgate corpus gallery``: bird's-eye panels of random corpus windows, one grid per source × label.

Each panel shows one window in the ego frame at t (x forward, y left, metre axes at equal scale): the
lane lines and the ego-lane band the rule measured against, at the width its in-lane test used, the ego
and the agent over t … t + 2 s (boxes at t, a dot every 0.1 s cycle, larger every 0.5 s, so the 0.3 s
merge dwell can be counted), and the label with the quantities that decided it (`label_window_explain`;
speeds from positions, docs/spec.md §3). The scenes are read again through the readers from the files the
corpus manifest lists, so a person can audit the labels by eye. The windows are drawn with a seeded
generator per cell: the same corpus and seed give the same pictures; `build_window_gallery` draws chosen
windows (``corpus gallery --window SOURCE/SCENE/AGENT@T``).

>>> GalleryConfig().per_cell, GalleryConfig().seed
(6, 0)
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from intentgate.types import LABELS

from .config import CorpusConfig
from .scene import Scene, SceneError

#: Panel colour per label.
LABEL_COLOURS: dict[str, str] = {"merge": "#c62828", "pass": "#1565c0", "yield": "#ef6c00",
                                 "block": "#6a1b9a", "uncertain": "#546e7a"}


class GalleryError(ValueError):
    """The corpus or data cannot give a gallery (no manifest, unreadable windows, …)."""


@dataclass(frozen=True, slots=True)
class GalleryConfig:
    """What a gallery shows and how it is drawn."""

    per_cell: int = 6  # windows per source × label grid
    seed: int = 0  # seed of the per-cell window draw
    columns: int = 3  # panels per row
    panel_w: float = 3.4  # in, panel width
    panel_h: float = 3.2  # in, panel height (the quantities are printed below each panel)
    dpi: int = 90  # PNG resolution (dots per inch)
    min_view: float = 30.0  # m, smallest extent of a panel's view (both axes)
    margin: float = 6.0  # m, view margin around the drawn trajectories
    sources: tuple[str, ...] = ()  # only these sources (empty: all)
    labels: tuple[str, ...] = ()  # only these labels (empty: all)

    def __post_init__(self) -> None:
        if self.per_cell < 1 or self.columns < 1 or self.dpi < 10:
            raise ValueError("per_cell and columns must be >= 1 and dpi >= 10")


@dataclass(frozen=True, slots=True)
class WindowRef:
    """One corpus window (the row fields the gallery needs)."""

    source: str
    scene_id: str
    agent_id: str
    t: float  # s
    label: str


def read_corpus_windows(corpus: Path) -> tuple[dict[str, Any], list[WindowRef]]:
    """The manifest and the windows of a built corpus; `GalleryError` where either is missing."""
    from .store import CorpusIntegrityError, verified_file

    corpus = Path(corpus)
    mpath = corpus / "manifest.json"
    if not mpath.is_file():
        raise GalleryError(f"{corpus}: no manifest.json (not a corpus written by `intentgate corpus build`)")
    try:
        wpath = verified_file(corpus, "windows.parquet")
        manifest = json.loads(mpath.read_text())
        import pyarrow.parquet as pq

        t = pq.read_table(wpath, columns=["source", "scene_id", "agent_id", "t", "label"])
    except (CorpusIntegrityError, OSError, ValueError) as exc:
        raise GalleryError(f"{corpus}: unreadable corpus ({exc})") from None
    if "files" not in manifest:
        raise GalleryError(f"{mpath}: the manifest lists no data files")
    rows = [WindowRef(r["source"], r["scene_id"], r["agent_id"], float(r["t"]), r["label"]) for r in t.to_pylist()]
    return manifest, rows


def sample_windows(rows: Iterable[WindowRef], per_cell: int, seed: int) -> dict[tuple[str, str], list[WindowRef]]:
    """Up to ``per_cell`` windows per (source, label), drawn with a generator seeded by seed, source, label.

    >>> rows = [WindowRef("s", "s/a", str(i), 0.0, "pass") for i in range(10)]
    >>> [w.agent_id for w in sample_windows(rows, 3, 0)[("s", "pass")]] == \\
    ...     [w.agent_id for w in sample_windows(list(reversed(rows)), 3, 0)[("s", "pass")]]
    True
    """
    cells: dict[tuple[str, str], list[WindowRef]] = {}
    for r in rows:
        cells.setdefault((r.source, r.label), []).append(r)
    out: dict[tuple[str, str], list[WindowRef]] = {}
    for key in sorted(cells, key=lambda k: (k[0], LABELS.index(k[1]) if k[1] in LABELS else 99, k[1])):
        pool = sorted(cells[key], key=lambda w: (w.scene_id, w.agent_id, w.t))
        rng = random.Random(f"{seed}/{key[0]}/{key[1]}")
        pick = rng.sample(pool, min(per_cell, len(pool)))
        out[key] = sorted(pick, key=lambda w: (w.scene_id, w.agent_id, w.t))
    return out


class SceneStore:
    """Scenes re-read through the readers from the manifest's data files, on demand (cached per file)."""

    def __init__(self, data_root: Path, files: list[str], cfg: CorpusConfig) -> None:
        from .readers import discover_all

        self.root, self.cfg = Path(data_root), cfg
        if not self.root.is_dir():
            raise GalleryError(f"data folder {self.root} does not exist (pass --data)")
        listed = {str((self.root / f).resolve()) for f in files}
        self.items = [(r, it) for r, it in discover_all(self.root) if str(Path(it).resolve()) in listed]
        if not self.items:
            raise GalleryError(f"none of the corpus's {len(files)} data files is under {self.root} (pass --data)")
        self._scenes: dict[str, Scene] = {}
        self._read: set[str] = set()

    def _load(self, reader: str, item: str) -> None:
        from .readers import get_reader

        self._read.add(item)
        try:
            for sc in get_reader(reader).read(item, self.cfg):
                self._scenes[sc.scene_id] = sc
        except SceneError:
            pass  # the build skipped this file too; its scenes have no windows

    def get(self, scene_id: str) -> Scene | None:
        """The scene ``scene_id``; files whose name appears in the id are read first."""
        if scene_id in self._scenes:
            return self._scenes[scene_id]
        name = scene_id.split("/", 1)[-1].split("#", 1)[0]
        ordered = sorted(self.items, key=lambda ri: (Path(ri[1]).stem not in name and name not in ri[1], ri[1]))
        for reader, item in ordered:
            if item in self._read:
                continue
            self._load(reader, item)
            if scene_id in self._scenes:
                return self._scenes[scene_id]
        return None


class WindowExplainer:
    """The fast path's explanation of the windows of one scene (features and lane paths computed once)."""

    def __init__(self, scene: Scene, cfg: CorpusConfig) -> None:
        from .features import scene_features
        from .lanepath import EgoLanePaths

        self.scene, self.cfg = scene, cfg
        self.f = scene_features(scene, cfg)
        self.paths = EgoLanePaths(scene, cfg)

    def explain(self, agent_id: str, t: float) -> tuple[dict[str, Any], Any] | None:
        """(``label_window_explain`` of the window, the ego-lane path at t) or None where it has no window."""
        from .corpus import window_kinematics
        from .labels import label_window_explain

        scene, cfg, f = self.scene, self.cfg, self.f
        if agent_id not in f.agent_ids:
            return None
        i = f.agent_ids.index(agent_id)
        dt = cfg.scene.dt
        k = int(round(t / dt))
        H = int(round(cfg.label.horizon_s / dt))
        if k + H >= len(scene.t) or not f.present[i, k]:
            return None
        fk = window_kinematics(scene, f, self.paths, i, k, cfg)
        return label_window_explain(fk, cfg.label), self.paths.path(k)


def _to_ego(scene: Scene, k: int, xy: np.ndarray) -> np.ndarray:
    c, s = math.cos(scene.ego.heading[k]), math.sin(scene.ego.heading[k])
    d = np.asarray(xy, float) - scene.ego.xy[k]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _box(centre: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    """(5, 2) closed outline of a box."""
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
    return centre + pts @ np.array([[c, s], [-s, c]])


def _fmt(v: Any, spec: str = ".1f") -> str:
    return "—" if v is None else format(v, spec)


def explain_text(e: dict[str, Any]) -> str:
    """The deciding quantities of an explanation, three short lines.

    >>> print(explain_text({"lat0": 3.2, "lat_end": 0.4, "x0": 10, "x_end": 8, "speed0": 9, "speed_end": 9.2,
    ...                     "dv_max": 0.3, "dgap": -2.0, "in_lane_steps": 12, "entry_step": 6, "half_width0": 1.8,
    ...                     "lateral_rate": 1.1, "heading_off_entry": 8.0, "speed_entry": 9.1}))
    lat +3.2→+0.4 m  x 10→8 m  in-lane 12 steps (±1.8)
    v 9.0→9.2 m/s  |Δv|max 0.3  Δgap -2.0 m
    entry +0.6 s  lat rate 1.1 m/s  head 8°  v 9.1
    """
    lines = [f"lat {_fmt(e.get('lat0'), '+.1f')}→{_fmt(e.get('lat_end'), '+.1f')} m  "
             f"x {_fmt(e.get('x0'), '.0f')}→{_fmt(e.get('x_end'), '.0f')} m  in-lane {e.get('in_lane_steps')} steps"
             + (f" (±{e['half_width0']:.1f})" if e.get("half_width0") is not None else ""),
             f"v {_fmt(e.get('speed0'))}→{_fmt(e.get('speed_end'))} m/s  |Δv|max {_fmt(e.get('dv_max'))}  "
             f"Δgap {_fmt(e.get('dgap'), '+.1f')} m"]
    if e.get("entry_step") is not None and not e.get("in_lane0"):  # it entered the ego lane after t
        lines.append(f"entry +{e['entry_step'] / 10:.1f} s  lat rate {_fmt(e.get('lateral_rate'))} m/s  "
                     f"head {_fmt(e.get('heading_off_entry'), '.0f')}°  v {_fmt(e.get('speed_entry'))}")
    if e.get("geometry_fault"):
        lines.append("entry too fast: lane-geometry fault, no merge")
    if e.get("lane_known") is False:
        lines.append("ego lane unknown")
    return "\n".join(lines)


def draw_panel(ax: Any, ex: WindowExplainer, w: WindowRef, gcfg: GalleryConfig) -> str | None:
    """Draw one window on ``ax``; returns the fast-path label (None: the window could not be rebuilt)."""
    scene, cfg = ex.scene, ex.cfg
    dt = cfg.scene.dt
    k = int(round(w.t / dt))
    H = int(round(cfg.label.horizon_s / dt))
    agent = next((a for a in scene.agents if a.track_id == w.agent_id), None)
    got = ex.explain(w.agent_id, w.t) if agent is not None else None
    if got is None or agent is None:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.text(0.5, 0.5, f"{w.scene_id}\nagent {w.agent_id} t={w.t:.1f}\nwindow not reproducible",
                ha="center", va="center", transform=ax.transAxes, fontsize=7, color="#c62828")
        return None
    e, path = got
    sl = slice(k, k + H + 1)
    ego_xy = _to_ego(scene, k, scene.ego.xy[sl])
    ag_xy = _to_ego(scene, k, agent.xy[sl])
    pts = np.vstack([ego_xy, ag_xy[np.isfinite(ag_xy).all(1)]])
    lo, hi = pts.min(0) - gcfg.margin, pts.max(0) + gcfg.margin
    span = max(float((hi - lo).max()), gcfg.min_view)
    mid = (lo + hi) / 2
    aspect = gcfg.panel_h / gcfg.panel_w
    xlim = (mid[0] - span / 2, mid[0] + span / 2)
    ylim = (mid[1] - span * aspect / 2, mid[1] + span * aspect / 2) if span * aspect >= hi[1] - lo[1] \
        else (lo[1], hi[1])
    for line in scene.lines:
        p = _to_ego(scene, k, line.polyline)
        style = "--" if line.kind.startswith("broken") else "-"
        colour = "#b8a000" if line.kind.endswith("yellow") else "#9e9e9e"
        ax.plot(p[:, 0], p[:, 1], style, color=colour, lw=0.6, zorder=1)
    if not scene.lines:
        for lane in scene.lanes:
            p = _to_ego(scene, k, lane.centre)
            ax.plot(p[:, 0], p[:, 1], ":", color="#bdbdbd", lw=0.5, zorder=1)
    if path is not None:
        p = _to_ego(scene, k, path.points)
        d = np.gradient(p, axis=0)
        n = np.c_[-d[:, 1], d[:, 0]] / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
        half = path.widths[:, None] / 2
        for sgn in (-1, 1):
            q = p + sgn * half * n
            ax.plot(q[:, 0], q[:, 1], "-", color="#64b5f6", lw=1.0, alpha=0.8, zorder=2)
    colour = LABEL_COLOURS.get(w.label, "k")
    every = max(1, int(round(0.5 / dt)))
    ax.plot(ego_xy[:, 0], ego_xy[:, 1], ".-", color="#1e88e5", lw=1.0, ms=1.6, zorder=3)  # a dot per cycle
    ax.plot(ego_xy[::every, 0], ego_xy[::every, 1], "o", color="#1e88e5", ms=2.8, zorder=3)
    ax.plot(ag_xy[:, 0], ag_xy[:, 1], ".-", color=colour, lw=1.0, ms=1.6, zorder=4)
    ax.plot(ag_xy[::every, 0], ag_xy[::every, 1], "o", color=colour, ms=2.8, zorder=4)
    j = e.get("entry_step")
    if j is not None and not e.get("in_lane0") and np.isfinite(ag_xy[j]).all():  # where it entered the ego lane
        ax.plot(ag_xy[j, 0], ag_xy[j, 1], "x", color="k", ms=4, zorder=6)
    ego_box = _box(np.zeros(2), 0.0, scene.ego.length, scene.ego.width)
    ax.fill(ego_box[:, 0], ego_box[:, 1], color="#1e88e5", alpha=0.5, zorder=5)
    yaw = float(agent.heading[k] - scene.ego.heading[k])
    ag_box = _box(ag_xy[0], yaw, agent.length, agent.width)
    ax.fill(ag_box[:, 0], ag_box[:, 1], color=colour, alpha=0.5, zorder=5)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal", adjustable="box")
    ax.tick_params(labelsize=5, length=2, pad=1)
    ax.set_ylabel("y left (m)", fontsize=5, labelpad=1)
    ax.text(0.99, 0.01, "x forward (m)", transform=ax.transAxes, ha="right", va="bottom", fontsize=5, color="#616161")
    ax.grid(True, lw=0.3, alpha=0.4)
    name = w.scene_id.split("/", 1)[-1]
    ax.set_title(f"{name[:26]} | {w.agent_id[:8]} | t={w.t:.1f} s", fontsize=7)
    mark = "" if e["label"] == w.label else f" (now {e['label']})"
    ax.text(0.02, 0.98, f"{w.label}{mark}", transform=ax.transAxes, va="top", fontsize=8, color=colour,
            weight="bold")
    ax.set_xlabel(explain_text(e), fontsize=6.3, family="monospace", loc="left")
    return str(e["label"])


#: What the marks of a panel mean (printed above every grid).
LEGEND = ("ego blue, ego-lane band light blue at the in-lane test's width, a dot per 0.1 s (large every 0.5 s), "
          "x: entry; speeds from positions")


def parse_window(spec: str) -> tuple[str, str, float]:
    """``SOURCE/SCENE/AGENT@T`` → (scene_id ``SOURCE/SCENE``, agent id, t in s); `GalleryError` if malformed.

    >>> parse_window("scenarionet-nuscenes/scene-0061/22907d34@11.0")
    ('scenarionet-nuscenes/scene-0061', '22907d34', 11.0)
    """
    head, at, t = spec.rpartition("@")
    scene_id, slash, agent = head.rpartition("/")
    try:
        tt = float(t)
    except ValueError:
        tt = math.nan
    if not at or not slash or "/" not in scene_id or not agent or not math.isfinite(tt):
        raise GalleryError(f"--window {spec!r}: expected SOURCE/SCENE/AGENT@T (e.g. "
                           "scenarionet-nuscenes/scene-0061/22907d34@11.0)")
    return scene_id, agent, tt


def build_window_gallery(corpus: Path, out: Path, data: Path, windows: Iterable[str],
                         gcfg: GalleryConfig | None = None, cfg: CorpusConfig | None = None,
                         log: Callable[[str], None] | None = None) -> list[Path]:
    """Draw chosen windows, one PNG each (``window__<scene>__<agent>@<t>.png``); returns the written paths.

    An agent id may be a prefix of the full id (unique in its scene); a window the corpus does not hold (the
    majority cap dropped it, or no window starts at t) is drawn with the label the rule gives it now.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gcfg, cfg = gcfg or GalleryConfig(), cfg or CorpusConfig()
    manifest, rows = read_corpus_windows(Path(corpus))
    held = {(r.scene_id, r.agent_id, round(r.t, 3)): r for r in rows}
    store = SceneStore(Path(data), list(manifest["files"]), cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for spec in windows:
        scene_id, agent, t = parse_window(spec)
        scene = store.get(scene_id)
        if scene is None:
            raise GalleryError(f"--window {spec}: scene {scene_id} is not in the corpus's data files")
        ids = [a.track_id for a in scene.agents if a.track_id == agent] or \
              [a.track_id for a in scene.agents if a.track_id.startswith(agent)]
        if len(ids) != 1:
            raise GalleryError(f"--window {spec}: agent {agent!r} matches {len(ids)} tracks of {scene_id}")
        ex = WindowExplainer(scene, cfg)
        got = ex.explain(ids[0], t)
        ref = held.get((scene_id, ids[0], round(t, 3)))
        label = ref.label if ref is not None else (str(got[0]["label"]) if got is not None else "uncertain")
        w = WindowRef(scene.source, scene_id, ids[0], t, label)
        fig, ax = plt.subplots(figsize=(gcfg.panel_w * 1.6, gcfg.panel_h * 1.6 + 0.3))
        drawn = draw_panel(ax, ex, w, gcfg)
        fig.suptitle(f"{scene_id} agent {ids[0]} t={t:.1f} s — "
                     + ("in the corpus" if ref is not None else "not a corpus window (drawn as the rule labels it)")
                     + f"\n{LEGEND}", fontsize=6.5)
        fig.tight_layout()
        safe = "".join(ch if ch.isalnum() or ch in "-_.@" else "_" for ch in f"{scene_id}__{ids[0][:12]}@{t:.1f}")
        dest = out / f"window__{safe}.png"
        fig.savefig(dest, dpi=max(gcfg.dpi, 120), metadata={"Software": None})
        plt.close(fig)
        written.append(dest)
        if log is not None:
            log(f"wrote {dest} ({'label ' + str(drawn) if drawn is not None else 'window not reproducible'})")
    return written


def build_gallery(corpus: Path, out: Path, data: Path, gcfg: GalleryConfig | None = None,
                  cfg: CorpusConfig | None = None, log: Callable[[str], None] | None = None) -> list[Path]:
    """Write one PNG grid per source × label of ``corpus`` into ``out``; returns the written paths.

    Args:
        corpus: a built corpus folder (``manifest.json`` + ``windows.parquet``).
        out: folder for the PNGs (``<source>__<label>.png``).
        data: the data folder the corpus was built from (the manifest's files are relative to it).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gcfg, cfg = gcfg or GalleryConfig(), cfg or CorpusConfig()
    manifest, rows = read_corpus_windows(Path(corpus))
    if not rows:
        raise GalleryError(f"{corpus}: the corpus has no windows")
    store = SceneStore(Path(data), list(manifest["files"]), cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    explainers: dict[str, WindowExplainer] = {}
    rows = [r for r in rows if (not gcfg.sources or r.source in gcfg.sources)
            and (not gcfg.labels or r.label in gcfg.labels)]
    if not rows:
        raise GalleryError(f"{corpus}: no windows of sources {list(gcfg.sources) or 'any'} with labels "
                           f"{list(gcfg.labels) or 'any'}")
    for (source, label), windows in sample_windows(rows, gcfg.per_cell, gcfg.seed).items():
        ncol = min(gcfg.columns, len(windows))
        nrow = math.ceil(len(windows) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(gcfg.panel_w * ncol, gcfg.panel_h * nrow + 0.35),
                                 squeeze=False)
        missing = 0
        for ax, w in zip(axes.ravel(), windows, strict=False):
            scene = store.get(w.scene_id)
            if scene is not None and w.scene_id not in explainers:
                explainers[w.scene_id] = WindowExplainer(scene, cfg)
            if scene is None or draw_panel(ax, explainers[w.scene_id], w, gcfg) is None:
                missing += 1
                if scene is None:
                    ax.set_xticks([])
                    ax.set_yticks([])
                    ax.text(0.5, 0.5, f"{w.scene_id}\nscene not found in the data", ha="center", va="center",
                            transform=ax.transAxes, fontsize=7, color="#c62828")
        for ax in axes.ravel()[len(windows):]:
            ax.axis("off")
        fig.suptitle(f"{source}: {label} — {len(windows)} random windows (seed {gcfg.seed}); {LEGEND} over t … "
                     f"t + {cfg.label.horizon_s:g} s", fontsize=8)
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (gcfg.panel_h * nrow + 0.35)))
        dest = out / f"{source}__{label}.png"
        fig.savefig(dest, dpi=gcfg.dpi, metadata={"Software": None})
        plt.close(fig)
        written.append(dest)
        if log is not None:
            log(f"wrote {dest} ({len(windows)} windows" + (f", {missing} not reproducible)" if missing else ")"))
    return written


__all__ = ["GalleryConfig", "GalleryError", "WindowRef", "build_gallery", "build_window_gallery", "explain_text",
           "parse_window", "read_corpus_windows", "sample_windows", "WindowExplainer"]
