"""Synthetic corpus of the real schema, for the intent tests (records from the core serializer)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from intentgate.config import SerializerConfig
from intentgate.data.store import write_manifest
from intentgate.serialize import serialize
from intentgate.types import AgentDescriptor, EgoState

COLUMNS = ("source", "scene_id", "agent_id", "t", "split", "label", "record_v1", "record_v2", "x", "y",
           "closing_speed", "heading_offset", "lateral_rate", "history_s", "lane", "phase", "pi_pred",
           "occluded", "ego_speed", "ego_lane_offset", "ego_lat_rate")


def _label(lane: str, x: float, closing: float, heading: float, y: float) -> str:
    if lane in ("left", "right") and (heading * -np.sign(y)) > 6:
        return "merge"
    if lane in ("left", "oncoming") and closing > 3:
        return "pass"
    if lane == "ego" and x > 0 and closing < -2:
        return "yield"
    if lane == "ego" and x > 0 and abs(closing) < 0.8:
        return "block"
    return "uncertain"


def make_corpus(root: Path, n_scenes: int = 24, agents: int = 4, steps: int = 4, seed: int = 0,
                rates: bool = False) -> Path:
    """Write ``root/windows.parquet`` + ``manifest.json``; labels follow a simple causal rule.

    With ``rates`` the descriptors also carry the v5 past-acceleration rates and a ``record_v5`` column, and an
    agent ahead that is braking (speed_rate < -1 m/s²) is ``yield`` whatever the rest says:
    information only the v5 records hold."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {c: [] for c in COLUMNS}
    lanes = ("ego", "left", "right", "oncoming")
    for s in range(n_scenes):
        split = "val" if s % 5 == 0 else "train"
        for k in range(steps):
            ego = EgoState(float(rng.uniform(5, 20)), float(rng.normal(0, 0.2)), 0.0)
            for a in range(agents):
                lane = lanes[int(rng.integers(len(lanes)))]
                x = float(rng.uniform(-20, 50))
                y = {"ego": 0.0, "left": 3.5, "right": -3.5, "oncoming": 3.5}[lane] + float(rng.normal(0, 0.3))
                closing = float(rng.normal(0, 4))
                heading = float(rng.normal(0, 8)) + (180.0 if lane == "oncoming" else 0.0)
                heading = (heading + 180) % 360 - 180
                ag = AgentDescriptor(str(a), x, y, closing, heading, lane, False, "pre")
                label = _label(lane, x, closing, heading, y)
                if rates:
                    sr = float(rng.normal(0, 1.5))
                    ag = dataclasses.replace(ag, speed_rate=sr, closing_rate=float(rng.normal(0, 1.0)))
                    ego = dataclasses.replace(ego, accel=float(rng.normal(0, 0.5)))
                    if x > 0 and sr < -1.0:
                        label = "yield"
                    rows.setdefault("record_v5", []).append(
                        serialize(ag, ego, "ambiguous", SerializerConfig(version=5)))
                rows["source"].append("nuscenes" if s % 2 else "commonroad")
                rows["scene_id"].append(f"scene-{s:03d}")
                rows["agent_id"].append(str(a))
                rows["t"].append(0.5 * k)
                rows["split"].append(split)
                rows["label"].append(label)
                rows["record_v1"].append(serialize(ag, ego, "ambiguous", SerializerConfig(version=1)))
                rows["record_v2"].append(serialize(ag, ego, "ambiguous", SerializerConfig(version=2)))
                for c, v in (("x", x), ("y", y), ("closing_speed", closing), ("heading_offset", heading),
                             ("lateral_rate", 0.0), ("history_s", 10.0), ("lane", lane), ("phase", "pre"),
                             ("pi_pred", "ambiguous"), ("occluded", False), ("ego_speed", ego.speed),
                             ("ego_lane_offset", ego.lane_offset), ("ego_lat_rate", 0.0)):
                    rows[c].append(v)
    table = pa.table(rows).replace_schema_metadata({"schema_version": "1", "config_hash": "synthetic"})
    root.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, root / "windows.parquet")
    write_manifest(root, {"synthetic": True, "windows": len(rows["label"])})  # with the content hashes
    return root


def rebuilt_corpus(src: Path, root: Path, relabel: int | None = None) -> Path:
    """A copy of corpus ``src`` with one more column (other parquet bytes, the same windows), as a rebuild
    under a newer schema gives; ``relabel``: also flip that window's label (other data)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(src / "windows.parquet")
    t = t.append_column("appended", pa.array(np.zeros(t.num_rows)))
    if relabel is not None:
        labels = t.column("label").to_pylist()
        labels[relabel] = "block" if labels[relabel] != "block" else "pass"
        t = t.set_column(t.schema.get_field_index("label"), "label", pa.array(labels))
    root.mkdir(parents=True, exist_ok=True)
    pq.write_table(t, root / "windows.parquet")
    write_manifest(root, {"synthetic": True, "windows": t.num_rows})
    return root


def test_data_hash_names_the_windows_a_run_reads_not_the_corpus_bytes(tmp_path: Path) -> None:
    from intentgate.intent.splits import corpus_hash, data_hash

    a = make_corpus(tmp_path / "a")
    b = rebuilt_corpus(a, tmp_path / "b")
    c = rebuilt_corpus(a, tmp_path / "c", relabel=5)
    assert corpus_hash(a) != corpus_hash(b)
    assert data_hash(a, "record_v3") == data_hash(b, "record_v3") != data_hash(c, "record_v3")
    assert data_hash(a, "record_v1") != data_hash(a, "record_v3")  # the record column is part of it
    assert len(data_hash(a, "record_v4")) == 12


def test_synthetic_corpus_has_all_labels(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    make_corpus(tmp_path)
    t = pq.read_table(tmp_path / "windows.parquet")
    assert set(t.column_names) == set(COLUMNS)
    assert set(t.column("split").to_pylist()) == {"train", "val"}
    assert len(set(t.column("label").to_pylist())) >= 4
