"""Dataset readers, registered by name; each imports its optional dependency lazily.

A reader lists the work items under a data root (`discover`) and turns one item (a file or a log
folder) into `Scene` objects (`read`). Problems with a whole item raise `SceneError` naming the file
and the reason; problems with single tracks are recorded in `Scene.issues`.

>>> sorted(reader_names())
['av2', 'commonroad', 'kitti', 'scenarionet']
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..config import CorpusConfig
from ..scene import Scene


@dataclass(frozen=True, slots=True)
class Reader:
    """A registered dataset reader."""

    name: str
    discover: Callable[[Path], list[str]]  # data root → sorted work items (paths)
    read: Callable[[str, CorpusConfig], list[Scene]]  # item → scenes; raises SceneError


_READERS: dict[str, Reader] = {}
#: Reader name → module that registers it (imported on first use, so optional deps stay lazy).
_MODULES: dict[str, str] = {
    "scenarionet": "intentgate.data.readers.scenarionet",
    "av2": "intentgate.data.readers.av2",
    "commonroad": "intentgate.data.readers.commonroad",
    "kitti": "intentgate.data.readers.kitti",
}


def register_reader(reader: Reader) -> None:
    """Register a reader; a duplicate name is refused."""
    if reader.name in _READERS:
        raise ValueError(f"reader {reader.name!r} already registered")
    home = _MODULES.get(reader.name)
    if home is not None and getattr(reader.read, "__module__", None) != home:
        raise ValueError(f"reader name {reader.name!r} is reserved for {home}")
    _READERS[reader.name] = reader


def reader_names() -> tuple[str, ...]:
    return tuple(sorted(set(_READERS) | set(_MODULES)))


def get_reader(name: str) -> Reader:
    """Look up a reader by name (importing its module); unknown names raise `KeyError`."""
    if name not in _READERS:
        if name not in _MODULES:
            raise KeyError(f"unknown reader {name!r}; known: {list(reader_names())}")
        importlib.import_module(_MODULES[name])
    return _READERS[name]


def discover_all(root: Path, names: tuple[str, ...] | None = None) -> list[tuple[str, str]]:
    """(reader name, item) for every item every reader finds under ``root``, in a fixed order."""
    out: list[tuple[str, str]] = []
    for name in names or reader_names():
        out.extend((name, item) for item in get_reader(name).discover(Path(root)))
    return out
