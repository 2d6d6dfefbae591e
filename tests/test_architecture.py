"""Dependencies point one way (../shared/STYLE.md §14, issue 28): read from every import statement,
deferred ones inside functions included, the inference side never reaches training code and no module
imports itself back through others.

The graph is one node per module (``intentgate.intent.classical``, ``intentgate.intent`` for its
``__init__.py``); ``from X import Y`` is an edge to ``X.Y`` where that is a module, else to ``X``. The
parent package a submodule's import runs first is not an edge: ``intentgate.intent`` is the registry that
imports the models, and importing ``intentgate.intent.protocol`` depends on the protocol alone.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "intentgate"
#: Training, cross-validation and distillation: inference code never imports them.
TRAINING = "intentgate.training"
#: The inference side: the intent protocol, models and calibration, and the decision cycle.
INFERENCE = ("intentgate.intent", "intentgate.cycle")


def module_files(src: Path = SRC, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted module name → file, for every ``.py`` file of ``package`` under ``src``."""
    out = {}
    for f in sorted((src / package).rglob("*.py")):
        parts = list(f.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = f
    return out


def _is_package(name: str, files: dict[str, Path]) -> bool:
    return files[name].name == "__init__.py"


def imports_of(name: str, files: dict[str, Path]) -> set[str]:
    """The package's modules that module ``name`` imports, anywhere in its file (functions included)."""
    tree = ast.parse(files[name].read_text(encoding="utf-8"), filename=str(files[name]))
    here = name if _is_package(name, files) else name.rpartition(".")[0]  # what `from .` means
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets: Iterable[str] = (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in files else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in files:  # `import a.b.c` where c is an attribute: the longest module prefix
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def import_graph(src: Path = SRC, package: str = PACKAGE) -> dict[str, set[str]]:
    """Module → the package's modules it imports."""
    files = module_files(src, package)
    return {name: imports_of(name, files) for name in files}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # recursion depth is bounded by the package's module count
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module ``start`` imports, directly or through others."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        for w in graph.get(todo.pop(), ()):
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return seen


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


GRAPH = import_graph()


def test_graph_reads_deferred_and_relative_imports() -> None:
    """The reader sees what the checks rely on: a function-level relative import, a package's own names."""
    assert "intentgate.intent.calibration" in GRAPH["intentgate.intent.classical"]
    assert "intentgate.intent.protocol" in GRAPH["intentgate.intent.classical"]
    assert "intentgate.intent.heuristic" in GRAPH["intentgate.intent"]  # imported inside _register_builtin
    assert "intentgate.intent.splits" in GRAPH["intentgate.evaluate.run"]  # deferred, inside a function


def test_no_import_cycle() -> None:
    found = cycles(GRAPH)
    assert not found, "import cycles among the package's modules: " + "; ".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("side", INFERENCE)
def test_inference_never_imports_training(side: str) -> None:
    direct = {f"{m} -> {t}" for m, ts in GRAPH.items() if _under(m, side) for t in ts if _under(t, TRAINING)}
    assert not direct, sorted(direct)
    reached = {f"{m} reaches {t}" for m in GRAPH if _under(m, side) for t in reachable(GRAPH, m)
               if _under(t, TRAINING)}
    assert not reached, sorted(reached)[:5]


def test_model_cli_imports_no_benchmark_helper() -> None:
    """``intentgate intent`` / ``bench intent`` time a cycle through the replay harness, not `intentgate.bench`."""
    assert "intentgate.bench" not in reachable(GRAPH, "intentgate.training.cli")
    assert "intentgate.replay.harness" in GRAPH["intentgate.training.cli"]


def test_cycle_knows_only_the_intent_protocol() -> None:
    """The decision cycle imports the intent protocol, not the registry that loads every model."""
    used = {t for m, ts in GRAPH.items() if _under(m, "intentgate.cycle") for t in ts if _under(t, "intentgate.intent")}
    assert used <= {"intentgate.intent.protocol"}, sorted(used)


def test_cycle_finder_on_a_small_graph() -> None:
    """Tarjan finds every circle, long or short, and nothing in an acyclic graph."""
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    two = cycles({"a": {"b"}, "b": {"a", "c"}, "c": {"d"}, "d": {"e"}, "e": {"c"}, "f": set()})
    assert sorted(two) == [["a", "b"], ["c", "d", "e"]]
    assert reachable({"a": {"b"}, "b": {"c"}, "c": set()}, "a") == {"b", "c"}


def test_checks_fail_on_a_cycle_and_on_inference_importing_training(tmp_path: Path) -> None:
    """The checks can fail: a toy package with the old layout's shape (models importing cross-validation,
    which imports the CLI, which imports the models) is caught."""
    pkg = tmp_path / "toy"
    (pkg / "intent").mkdir(parents=True)
    (pkg / "training").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "intent" / "__init__.py").write_text("def f():\n    from . import models\n")
    (pkg / "intent" / "models.py").write_text("def g():\n    from ..training.cv import rows\n")
    (pkg / "training" / "__init__.py").write_text("")
    (pkg / "training" / "cv.py").write_text("import toy.intent.models as m\nfrom toy.intent import f\n")
    graph = import_graph(tmp_path, "toy")
    assert graph["toy.intent.models"] == {"toy.training.cv"}
    assert cycles(graph) == [["toy.intent", "toy.intent.models", "toy.training.cv"]]
    assert "toy.training.cv" in reachable(graph, "toy.intent")


def test_one_base_class_for_hashed_configs() -> None:
    """`intentgate.config.Hashable` is the only ``content_hash`` method; every hashed config inherits it."""
    files = module_files()
    own = []
    for name, f in files.items():
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef) and any(
                    isinstance(b, ast.FunctionDef) and b.name == "content_hash" for b in node.body):
                own.append(f"{name}.{node.name}")
    assert own == ["intentgate.config.Hashable"], own
