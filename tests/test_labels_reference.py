"""The independent reference labeller (tests/reference_labeller.py): its own behaviour on hand-built scenes,
and its agreement with the corpus (fast path) on the real data of every source (≥ 0.95 per label)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from intentgate.data.config import CorpusConfig, LabelConfig
from intentgate.data.scene import Scene, Track
from reference_labeller import ReferenceLabeller, agreement_table, compare_corpus
from test_data_helpers import make_scene

CFG = LabelConfig()
DT = 0.1
T = np.round(np.arange(0.0, 6.01, DT), 6)  # a 6 s scene on the 10 Hz grid
MIN_AGREEMENT = 0.95


def ref(sc: Scene, aid: str = "a", t: float = 1.0):
    return ReferenceLabeller(sc, CFG).label(aid, t)


def track(tid: str, xy: np.ndarray, heading: np.ndarray | float = 0.0, velocity: np.ndarray | None = None,
          valid: np.ndarray | None = None) -> Track:
    """A track from world positions (T, 2); the annotated velocity defaults to zeros (it must not matter)."""
    ok = np.ones(len(xy), bool) if valid is None else valid
    h = np.broadcast_to(np.asarray(heading, float), (len(xy),)).copy()
    v = np.zeros((len(xy), 2)) if velocity is None else velocity
    return Track(tid, "vehicle", np.where(ok[:, None], xy, np.nan), np.where(ok, h, np.nan),
                 np.where(ok[:, None], v, np.nan), ok, 4.5, 1.8)


def ramp(t: np.ndarray, t0: float, t1: float, a: float, b: float) -> np.ndarray:
    """a before t0, b after t1, linear in between."""
    return a + (b - a) * np.clip((t - t0) / (t1 - t0), 0.0, 1.0)


# --- the rule on hand-built scenes ------------------------------------------------------------------
def test_merge_from_the_left_lane():
    y = ramp(T, 1.0, 2.5, 3.5, 0.0)  # 2.3 m/s into the ego lane
    sc = make_scene([track("a", np.c_[15.0 + 10.0 * T, y])], T)
    r = ref(sc)
    assert r.label == "merge", r.details()
    assert r.q["lat_rate"] > 1.0 and r.q["lane"] == "map"


def test_pass_overtaking_in_the_left_lane():
    sc = make_scene([track("a", np.c_[-16.0 + 16.0 * T, np.full(len(T), 3.5)])], T)
    assert ref(sc).label == "pass"


def test_yield_decelerating_ahead_gap_not_shrinking():
    v = np.maximum(12.0 - 1.2 * T, 0.0)  # 2.4 m/s drop over 2 s, faster than the 8 m/s ego at the end
    x = 20.0 + np.cumsum(np.r_[0.0, v[:-1]]) * DT
    sc = make_scene([track("a", np.c_[x, np.zeros(len(T))])], T, ego_v=8.0)
    r = ref(sc)
    assert r.label == "yield", r.details()


def test_block_constant_speed_ahead_gap_not_growing():
    sc = make_scene([track("a", np.c_[25.0 + 8.0 * T, np.zeros(len(T))])], T, ego_v=10.0)
    assert ref(sc).label == "block"
    gone = make_scene([track("a", np.c_[25.0 + 13.0 * T, np.zeros(len(T))])], T, ego_v=10.0)
    assert ref(gone).label == "uncertain"  # gap grows


def test_uncertain_otherwise():
    sc = make_scene([track("a", np.c_[30.0 + 10.0 * T, np.full(len(T), 7.0)])], T)
    assert ref(sc).label == "uncertain"


def test_precedence_merge_over_pass_and_pass_over_yield():
    y = ramp(T, 1.0, 2.5, 3.5, 0.0)
    v = 16.0 - 1.5 * T  # merges ahead while braking (3 m/s over 2 s), still faster than the ego: yield holds too
    x = 15.0 + np.cumsum(np.r_[0.0, v[:-1]]) * DT
    r = ref(make_scene([track("a", np.c_[x, y])], T))
    assert r.label == "merge" and r.q["yield"], r.details()
    v = np.maximum(16.0 - 1.5 * T, 0.0)  # overtakes in the left lane while braking: pass wins over yield
    xv = -14.0 + np.cumsum(np.r_[0.0, v[:-1]]) * DT
    r = ref(make_scene([track("a", np.c_[xv, np.full(len(T), 3.5)])], T, ego_v=6.0))
    assert r.label == "pass" and r.q["yield"]


def test_precedence_yield_over_block():
    v = 12.0 - 0.9 * T  # 1.8 m/s drop: yield; it also holds the corridor ahead
    x = 30.0 + np.cumsum(np.r_[0.0, v[:-1]]) * DT
    r = ref(make_scene([track("a", np.c_[x, np.zeros(len(T))])], T, ego_v=10.0))
    assert r.label == "yield" and r.q["holds_corridor"]


def test_parked_car_beside_the_road_is_never_merge():
    jitter = 2.2 - 0.6 * ramp(T, 1.0, 2.0, 0.0, 1.0)  # a parked car whose box drifts 0.6 m into the lane
    sc = make_scene([track("a", np.c_[40.0 + 0.02 * T, jitter])], T)
    for t in (0.0, 0.5, 1.0, 1.5, 2.0):
        assert ref(sc, t=t).label != "merge"


def test_crossing_car_is_never_merge():
    y = 12.0 - 8.0 * T  # crosses the road ahead, heading −90°
    sc = make_scene([track("a", np.c_[np.full(len(T), 35.0), y], heading=-np.pi / 2)], T)
    for t in np.arange(0.0, 3.5, 0.5):
        assert ref(sc, t=float(t)).label != "merge"


def test_the_ego_lane_change_is_not_a_merge():
    ego_y = ramp(T, 1.0, 3.0, 0.0, 3.5)  # the ego moves into the left lane behind the agent
    ego = track("ego", np.c_[10.0 * T, ego_y], velocity=np.c_[np.full(len(T), 10.0), np.gradient(ego_y, DT)])
    agent = track("a", np.c_[20.0 + 10.0 * T, np.full(len(T), 3.5)])
    sc = Scene("test", "test/lc", "<memory>", T, ego, (agent,), make_scene([], T).lanes)
    for t in (0.5, 1.0, 1.5):
        assert ref(sc, t=t).label != "merge"


def test_lead_car_on_a_curve_without_a_map_is_not_merge():
    R, v = 60.0, 10.0  # the ego and a lead car 30 m ahead on one circular arc; no map (KITTI)
    th_e = v * T / R
    th_a = (30.0 + v * T) / R

    def arc(th):
        return np.c_[R * np.sin(th), R * (1 - np.cos(th))]

    ego = track("ego", arc(th_e), heading=th_e)
    agent = track("a", arc(th_a), heading=th_a)
    sc = Scene("test", "test/curve", "<memory>", T, ego, (agent,))
    r = ref(sc, t=1.0)
    assert r.label == "block" and r.q["lane"] == "path", r.details()


def test_truncated_future_is_not_labelled():
    ok = T <= 2.5
    sc = make_scene([track("a", np.c_[25.0 + 8.0 * T, np.zeros(len(T))], valid=ok)], T)
    r = ref(sc, t=1.0)
    assert r.label is None and r.reason == "truncated future"
    assert ref(sc, t=0.5).label == "block"  # its future ends at 2.5 s: complete


def test_annotated_zero_velocity_does_not_make_a_yield():
    vel = np.c_[np.full(len(T), 10.0), np.zeros(len(T))]
    vel[-1] = 0.0  # the ScenarioNet artefact: the last sample's velocity is 0
    sc = make_scene([track("a", np.c_[20.0 + 10.0 * T, np.zeros(len(T))], velocity=vel)], T)
    assert ref(sc, t=T[-1] - 2.0).label == "block"


# --- agreement with the corpus on the real data -------------------------------------------------------
def _check(counts, bad) -> None:
    low = {key: a / n for key, (a, n) in counts.items() if a / n < MIN_AGREEMENT}
    if low:
        shown = [d for d in bad if (d.source, d.corpus) in low][:40]
        pytest.fail("reference vs corpus agreement below 0.95:\n" + agreement_table(counts) + "\n"
                    + "\n".join(d.line() for d in shown))


def _build(data: Path, items: list[tuple[str, str]] | None, out: Path) -> Path:
    from intentgate.data.corpus import build_corpus

    build_corpus(data, out, items=items, workers=1, quiet=True)
    return out


def test_reference_agrees_with_the_corpus_on_one_source(shared_data: Path, tmp_path: Path):
    """Bounded subset (fast suite): one Waymo scenario, every window."""
    files = sorted((shared_data / "scenarionet" / "waymo").glob("*.pkl"))
    if not files:
        pytest.skip(f"no Waymo scenario under {shared_data}")
    root = tmp_path / "data"
    (root / "scenarionet" / "waymo").mkdir(parents=True)
    shutil.copy(files[0], root / "scenarionet" / "waymo" / files[0].name)
    corpus = _build(root, None, tmp_path / "corpus")
    counts, bad = compare_corpus(corpus, root, CorpusConfig())
    assert sum(n for _, n in counts.values()) >= 100
    _check(counts, bad)


@pytest.mark.slow
def test_reference_agrees_with_the_corpus_on_every_source(shared_data: Path, tmp_path: Path):
    corpus = _build(shared_data, None, tmp_path / "corpus")
    counts, bad = compare_corpus(corpus, shared_data, CorpusConfig())
    assert len({s for s, _ in counts}) >= 5  # every source of the shared data took part
    _check(counts, bad)


def test_speed_from_positions_or_from_the_annotation_unless_contradicted():
    xy = np.c_[20.0 + 10.0 * T, np.zeros(len(T))]  # 10 m/s by the positions
    near = track("a", xy, velocity=np.c_[np.full(len(T), 10.6), np.zeros(len(T))])  # within the tolerance
    far = track("b", xy, velocity=np.c_[np.full(len(T), 12.5), np.zeros(len(T))])  # contradicts the positions
    sc = make_scene([near, far], T)
    lab = ReferenceLabeller(sc, CFG, speed_source="spec")
    assert lab.speed(near, 15) == pytest.approx(10.6) and lab.speed(far, 15) == pytest.approx(10.0)
    assert ReferenceLabeller(sc, CFG).speed(near, 15) == pytest.approx(10.0)  # default: positions only
    with pytest.raises(ValueError, match="speed_source"):
        ReferenceLabeller(sc, CFG, speed_source="annotated")


@pytest.mark.parametrize("folder,pattern,n", [("scenarionet/womd-gpudrive", "*.pkl", 1),
                                              ("scenarionet/womd-noego", "*/*.pkl", 1),
                                              ("commonroad/ngsim-2018b", "*.xml", 4)])
def test_reference_agrees_with_the_corpus_on_the_new_folders(shared_data: Path, tmp_path: Path, folder: str,
                                                             pattern: str, n: int):
    """Bounded (fast suite): the first files of each folder added for issue 27, every window."""
    files = sorted((shared_data / folder).glob(pattern))[:n]
    if not files:
        pytest.skip(f"no {pattern} under {shared_data / folder}")
    root = tmp_path / "data"
    for f in files:
        dest = root / folder / f.relative_to(shared_data / folder)
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(f, dest)
    corpus = _build(root, None, tmp_path / "corpus")
    counts, bad = compare_corpus(corpus, root, CorpusConfig())
    assert sum(n for _, n in counts.values()) >= 10
    _check(counts, bad)
