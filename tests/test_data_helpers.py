"""Shared fixtures of the data tests: the real-data folder and hand-built scenes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from intentgate.data.scene import Lane, Scene, Track

DATA = Path(os.environ.get("INTENTGATE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def need_data(*parts: str) -> Path:
    """The real-data path ``DATA/parts`` or a skip with the reason."""
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not found at {p} (set INTENTGATE_DATA or provide ../shared/data)")
    return p


def straight_track(tid: str, x0: float, y0: float, vx: float, t: np.ndarray, vy: float = 0.0,
                   heading: float = 0.0, valid: np.ndarray | None = None, length: float = 4.5) -> Track:
    """A constant-velocity track on the grid ``t`` (world frame)."""
    xy = np.c_[x0 + vx * t, y0 + vy * t]
    ok = np.ones(len(t), bool) if valid is None else valid
    return Track(tid, "vehicle", np.where(ok[:, None], xy, np.nan), np.where(ok, heading, np.nan),
                 np.where(ok[:, None], np.c_[np.full(len(t), vx), np.full(len(t), vy)], np.nan), ok,
                 length, 1.8)


def straight_road(n_lanes: int = 3, width: float = 3.5, length: float = 400.0) -> tuple[Lane, ...]:
    """Parallel straight lanes along +x centred at y = 0, ±width, … (lane 0 is the ego lane)."""
    xs = np.arange(-100.0, length, 1.0)
    lanes = []
    for j in range(n_lanes):
        y = (j - n_lanes // 2) * width
        lanes.append(Lane(f"L{j}", np.c_[xs, np.full(len(xs), y)], np.full(len(xs), width),
                          "broken_white", "broken_white"))
    return tuple(lanes)


def make_scene(agents: list[Track], t: np.ndarray, ego_v: float = 10.0, lanes: tuple[Lane, ...] | None = None,
               sid: str = "test/s0") -> Scene:
    ego = straight_track("ego", 0.0, 0.0, ego_v, t, length=4.7)
    return Scene("test", sid, "<memory>", t, ego, tuple(agents), straight_road() if lanes is None else lanes)


def load_pickle(p: Path) -> dict:
    """A scenario pickle of the shared data (trusted: tests craft damaged copies of it)."""
    import pickle

    with open(p, "rb") as fh:
        return pickle.load(fh)


def dump_pickle(d: dict, p: Path) -> Path:
    """Write ``d`` as a pickle at ``p`` (parents created)."""
    import pickle

    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as fh:
        pickle.dump(d, fh)
    return p
