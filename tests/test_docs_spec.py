"""docs/spec.md states the constants the code runs with: every `| name | `code` | value |` row is checked."""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest

SPEC = Path(__file__).resolve().parents[1] / "docs" / "spec.md"
ROW = re.compile(r"^\|[^|]+\|\s*`(intentgate\.[^`]+)`\s*\|\s*(.+?)\s*\|\s*$")
SECTION = re.compile(r"^## (\d+)\. ")


def _rows() -> list[tuple[str, str]]:
    return [(m.group(1), m.group(2)) for line in SPEC.read_text(encoding="utf-8").splitlines()
            if (m := ROW.match(line))]


def _resolve(path: str) -> object:
    """Evaluate ``pkg.mod.Obj.attr[2][3]`` or ``pkg.mod.fn('x').attr`` by importing the longest module prefix."""
    head = re.split(r"[(\[]", path, maxsplit=1)[0]
    parts = head.split(".")
    for i in range(len(parts), 0, -1):
        try:
            mod = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        expr = path[len(".".join(parts[:i])) + 1:]
        return eval("__m." + expr, {"__m": mod})  # noqa: S307 - trusted text of this repository's docs
    raise ImportError(path)


def _class_default(path: str) -> object:
    """A dataclass field named on the class (``Config.field``): its default value."""
    obj = _resolve(path)
    owner, _, name = path.rpartition(".")
    try:
        cls = _resolve(owner)
    except Exception:  # noqa: BLE001
        return obj
    fields = getattr(cls, "__dataclass_fields__", None)
    if isinstance(cls, type) and fields and name in fields:
        f = fields[name]
        return f.default if f.default_factory is __import__("dataclasses").MISSING else f.default_factory()
    return obj


def test_spec_has_rows_and_stable_sections() -> None:
    rows = _rows()
    assert len(rows) >= 50, "the constants tables were lost"
    nums = [int(m.group(1)) for line in SPEC.read_text(encoding="utf-8").splitlines() if (m := SECTION.match(line))]
    assert nums == list(range(1, 11)), nums


@pytest.mark.parametrize(("code", "text"), _rows(), ids=[r[0] for r in _rows()])
def test_spec_value_matches_code(code: str, text: str) -> None:
    pytest.importorskip("pyarrow")
    if code.startswith("intentgate.training"):
        pytest.importorskip("torch")
    value = _class_default(code)
    expected = ast.literal_eval(text)
    if isinstance(value, float) or isinstance(expected, float):
        assert float(value) == pytest.approx(float(expected)), (code, value, expected)
    else:
        assert value == expected, (code, value, expected)


def test_no_bare_spec_citations_in_help() -> None:
    """CLI help cites this page (docs/spec.md §N), never a document the project does not ship."""
    from intentgate.cli import build_parser

    texts: list[str] = []

    def walk(p) -> None:  # noqa: ANN001
        texts.append(p.format_help())
        for a in p._actions:
            if a.__class__.__name__ == "_SubParsersAction":
                for sp in a.choices.values():
                    walk(sp)

    walk(build_parser())
    bare = "SPEC" + " §"  # a citation of a document the project does not ship
    bad = [t for t in texts if bare in t]
    assert not bad, bad[0][:300]
