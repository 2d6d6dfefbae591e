"""Reader budgets: how much one data file may make a reader read, allocate and resample.

Every limit is a field of `ReaderBudget` (values in docs/trust.md) and is checked here, before the
allocation it bounds: `checked_file` (a regular file within the byte budget, stat first, never opened
otherwise), `scan_pickle` (nesting depth, elements and array sizes of a pickle, from its opcodes, before
any object is built), `check_timeline` (duration, sample count and step of a scene's time base, before
the cycle grid is made) and `check_polyline` (the extent and length of a map line, before resampling).
A file over budget raises `BudgetError` (a `SceneError`): the build skips it with the reason and
counts it, and a ``--strict`` build fails. None of these limits changes what a file within them gives,
so they are not part of `CorpusConfig` or its hash.

>>> check_timeline("a.pkl", 20.0, 201, 0.1)
>>> check_timeline("a.pkl", 1e6, 201, 0.1)
Traceback (most recent call last):
...
intentgate.data.budget.BudgetError: a.pkl: over budget: scene lasts 1e+06 s (at most 3600 s)
"""

from __future__ import annotations

import math
import os
import pickletools
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from .scene import SceneError


@dataclass(frozen=True, slots=True)
class ReaderBudget:
    """Limits of one corpus work item (a file or a log folder); docs/trust.md lists them."""

    max_file_bytes: int = 64 * 2**20  # bytes, largest data file read (real files here: ≤ 4.2 MB)
    max_pickle_depth: int = 64  # containers nested in a pickle (a ScenarioNet scenario has 5)
    #: objects a pickle may create plus the elements of its arrays and of the sequences its constructors
    #: are asked for (a nuScenes-mini scenario has about 0.6 million)
    max_pickle_elements: int = 20_000_000
    max_array_bytes: int = 512 * 2**20  # bytes, largest single array / bytes object a pickle may ask for
    max_duration_s: float = 3600.0  # s, longest scene (real scenes: 1–91 s)
    max_samples: int = 5_000_000  # rows / source time steps of one file
    source_dt_range: tuple[float, float] = (1e-3, 10.0)  # s, plausible declared source time step
    max_extent_m: float = 100_000.0  # m, side of the box holding a scene's map lines
    max_lane_length_m: float = 200_000.0  # m, longest single lane or line before resampling (nuScenes-mini
    # drivable-area boundaries reach 27 km: a city-wide outline, not a fault)
    max_map_points: int = 5_000_000  # resampled map points of one scene

    def __post_init__(self) -> None:
        lo, hi = self.source_dt_range
        if not 0 < lo < hi or min(self.max_file_bytes, self.max_pickle_depth, self.max_pickle_elements) <= 0:
            raise ValueError("budgets must be positive and source_dt_range increasing")


DEFAULT_BUDGET = ReaderBudget()


#: every `BudgetError` reason starts with this (the manifest counts such skips: ``counts.skipped_over_budget``)
OVER_BUDGET = "over budget: "


class BudgetError(SceneError):
    """A data file exceeds a `ReaderBudget` limit or is not a regular file inside the data folder (skipped
    with the reason, counted in the manifest; fails a ``--strict`` build)."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(str(path), OVER_BUDGET + reason)


def file_problem(path: str | os.PathLike[str], budget: ReaderBudget = DEFAULT_BUDGET,
                 within: str | os.PathLike[str] | None = None) -> str | None:
    """Why ``path`` may not be read (None: a regular file within the byte budget), from `os.stat` only.

    Refused: a path that is not a regular file (a named pipe, a device, a socket, a folder), a path that
    resolves outside ``within`` (when given: a symlink, or a file in a folder linked into the data folder from
    outside it), a file larger than ``budget.max_file_bytes``.
    """
    p = Path(path)
    try:
        if within is not None and p.is_symlink() and not _inside(p, within):
            return f"symlink to {p.resolve()}, outside the data folder {Path(within).resolve()}"
        if within is not None and not _inside(p, within):
            return (f"resolves to {p.resolve()}, outside the data folder {Path(within).resolve()} (a folder "
                    "linked in from outside it; copy the data in, or give the linked folder as the data root)")
        st = os.stat(p)
    except OSError as exc:
        return f"cannot stat ({exc.strerror or exc})"
    if not stat.S_ISREG(st.st_mode):
        kind = ("named pipe" if stat.S_ISFIFO(st.st_mode) else "device" if stat.S_ISCHR(st.st_mode)
                or stat.S_ISBLK(st.st_mode) else "socket" if stat.S_ISSOCK(st.st_mode)
                else "folder" if stat.S_ISDIR(st.st_mode) else "special file")
        return f"not a regular file ({kind}); only regular files are read"
    if st.st_size > budget.max_file_bytes:
        return f"{st.st_size} bytes (at most {budget.max_file_bytes} per file)"
    return None


def checked_file(path: str | os.PathLike[str], budget: ReaderBudget = DEFAULT_BUDGET,
                 within: str | os.PathLike[str] | None = None) -> int:
    """The size in bytes of ``path`` after `file_problem` found none; raises `BudgetError` otherwise."""
    why = file_problem(path, budget, within)
    if why is not None:
        raise BudgetError(str(path), why)  # its own path: a sibling file is named in the skip reason
    return os.stat(path).st_size


def _inside(p: Path, root: str | os.PathLike[str]) -> bool:
    target, base = p.resolve(), Path(root).resolve()
    return target == base or base in target.parents


def item_problem(item: str, root: str | os.PathLike[str], budget: ReaderBudget = DEFAULT_BUDGET) -> str | None:
    """`file_problem` of a work item against the data ``root`` (a log folder: only that it is a folder
    inside the root; its reader checks each file it opens with `checked_file`)."""
    p = Path(item)
    if p.is_dir():
        if not _inside(p, root):
            return f"symlink to {p.resolve()}, outside the data folder {Path(root).resolve()}"
        return None
    return file_problem(p, budget, root)


def read_bytes(path: str | os.PathLike[str], budget: ReaderBudget = DEFAULT_BUDGET,
               within: str | os.PathLike[str] | None = None) -> bytes:
    """The bytes of a regular file within the byte budget (`checked_file`; never more is read)."""
    checked_file(path, budget, within)
    with open(path, "rb") as fh:
        data = fh.read(budget.max_file_bytes + 1)
    if len(data) > budget.max_file_bytes:  # grew between the stat and the read
        raise BudgetError(str(path), f"more than {budget.max_file_bytes} bytes")
    return data


def read_text(path: str | os.PathLike[str], budget: ReaderBudget = DEFAULT_BUDGET,
              within: str | os.PathLike[str] | None = None) -> str:
    """`read_bytes` decoded as UTF-8 (undecodable bytes replaced)."""
    return read_bytes(path, budget, within).decode("utf-8", errors="replace")


def check_timeline(path: str, duration_s: float, samples: int, dt_s: float | None = None,
                   budget: ReaderBudget = DEFAULT_BUDGET) -> None:
    """A scene's time base: ``duration_s`` (s, first to last sample), ``samples`` (source rows or time
    steps) and, when the source declares one, its time step ``dt_s`` (s); raises `BudgetError`."""
    if not math.isfinite(duration_s) or duration_s < 0:
        raise BudgetError(path, f"scene duration {duration_s!r} s is not a finite non-negative number")
    if duration_s > budget.max_duration_s:
        raise BudgetError(path, f"scene lasts {duration_s:g} s (at most {budget.max_duration_s:g} s)")
    if samples > budget.max_samples:
        raise BudgetError(path, f"{samples} time samples (at most {budget.max_samples})")
    lo, hi = budget.source_dt_range
    if dt_s is not None and not (math.isfinite(dt_s) and lo <= dt_s <= hi):
        raise BudgetError(path, f"time step {dt_s:g} s outside [{lo:g}, {hi:g}] s")


def check_polyline(path: str, what: str, points: np.ndarray, budget: ReaderBudget = DEFAULT_BUDGET) -> float:
    """Length (m) of a map polyline (N, ≥2) before it is resampled; raises `BudgetError` when it is longer
    than ``budget.max_lane_length_m`` or its finite points span more than ``budget.max_extent_m``."""
    p = np.asarray(points, float)
    if p.ndim != 2 or p.shape[1] < 2 or len(p) < 2:
        return 0.0
    p = p[np.isfinite(p[:, :2]).all(1), :2]
    if len(p) < 2:
        return 0.0
    length = float(np.hypot(*np.diff(p, axis=0).T).sum())
    if length > budget.max_lane_length_m:
        raise BudgetError(path, f"{what} is {length:.4g} m long (at most {budget.max_lane_length_m:g} m)")
    span = float((p.max(0) - p.min(0)).max())
    if span > budget.max_extent_m:
        raise BudgetError(path, f"{what} spans {span:.4g} m (at most {budget.max_extent_m:g} m)")
    return length


class MapBudget:
    """Running check of one scene's map: each line's length and the extent and point count of them all."""

    def __init__(self, path: str, spacing_m: float, budget: ReaderBudget = DEFAULT_BUDGET) -> None:
        self.path, self.spacing, self.budget = path, spacing_m, budget
        self.points = 0
        self.lo = np.full(2, np.inf)
        self.hi = np.full(2, -np.inf)

    def add(self, what: str, points: np.ndarray) -> None:
        """Admit one polyline (N, ≥2) m; raises `BudgetError`."""
        length = check_polyline(self.path, what, points, self.budget)
        self.points += int(length / self.spacing) + 2
        if self.points > self.budget.max_map_points:
            raise BudgetError(self.path, f"map has more than {self.budget.max_map_points} points at "
                                         f"{self.spacing:g} m spacing")
        p = np.asarray(points, float)[:, :2]
        p = p[np.isfinite(p).all(1)]
        if len(p):
            self.lo, self.hi = np.minimum(self.lo, p.min(0)), np.maximum(self.hi, p.max(0))
            span = float((self.hi - self.lo).max())
            if span > self.budget.max_extent_m:
                raise BudgetError(self.path, f"map spans {span:.4g} m (at most {self.budget.max_extent_m:g} m)")


# --------------------------------------------------------------------------------------------- pickles

class _Node:
    """What the scan knows of one pickle stack value: nesting depth, a literal value, a kind."""

    __slots__ = ("depth", "kind", "size", "value")

    def __init__(self, depth: int = 0, value: Any = None, kind: str = "", size: int = 0) -> None:
        self.depth, self.value, self.kind, self.size = depth, value, kind, size


_MARK = _Node(kind="mark")
_UNKNOWN = object()
#: opcodes whose argument is a literal value pushed on the stack
_LITERAL = {"INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "STRING", "BINSTRING",
            "SHORT_BINSTRING", "BINBYTES", "SHORT_BINBYTES", "BINBYTES8", "UNICODE", "SHORT_BINUNICODE",
            "BINUNICODE", "BINUNICODE8", "FLOAT", "BINFLOAT", "BYTEARRAY8"}
_CONST = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False}
_EMPTY = {"EMPTY_LIST", "EMPTY_DICT", "EMPTY_SET", "EMPTY_TUPLE"}
_REFUSED = {"PERSID", "BINPERSID", "EXT1", "EXT2", "EXT4", "NEXT_BUFFER", "READONLY_BUFFER"}
#: admitted callables that materialise a sequence from their argument
_MATERIALISE = {"list", "tuple", "set", "frozenset", "bytes", "bytearray", "dict", "OrderedDict"}


class _PickleScan:
    def __init__(self, path: str, budget: ReaderBudget, resolve: Any) -> None:
        self.path, self.budget, self.resolve = path, budget, resolve
        self.stack: list[_Node] = []
        self.memo: dict[int, _Node] = {}
        self.elements = 0

    def refuse(self, why: str) -> NoReturn:
        raise BudgetError(self.path, why)

    def count(self, n: int) -> None:
        self.elements += n
        if self.elements > self.budget.max_pickle_elements:
            self.refuse(f"pickle holds more than {self.budget.max_pickle_elements} elements")

    def push(self, node: _Node) -> None:
        if node.depth > self.budget.max_pickle_depth:
            self.refuse(f"pickle nests containers more than {self.budget.max_pickle_depth} deep")
        self.count(1)
        self.stack.append(node)

    def pop(self) -> _Node:
        if not self.stack or self.stack[-1] is _MARK:
            self.refuse("malformed pickle (stack underflow)")
        return self.stack.pop()

    def pop_mark(self) -> list[_Node]:
        for i in range(len(self.stack) - 1, -1, -1):
            if self.stack[i] is _MARK:
                items = self.stack[i + 1:]
                del self.stack[i:]
                return items
        self.refuse("malformed pickle (no mark)")
        return []

    def grow(self, top: _Node, items: list[_Node]) -> None:
        if items:
            top.depth = max(top.depth, 1 + max(n.depth for n in items))
            if top.depth > self.budget.max_pickle_depth:
                self.refuse(f"pickle nests containers more than {self.budget.max_pickle_depth} deep")

    def array_bytes(self, n: int, what: str) -> None:
        if n > self.budget.max_array_bytes:
            self.refuse(f"pickle asks for a {what} of {n} bytes (at most {self.budget.max_array_bytes})")

    def shape_elements(self, shape: Any, itemsize: int, what: str) -> None:
        dims = (shape,) if isinstance(shape, int) else shape
        if not isinstance(dims, tuple) or not all(isinstance(d, int) and d >= 0 for d in dims):
            self.refuse(f"pickle gives {what} a shape that is not literal non-negative integers")
        n = math.prod(dims)
        if n > self.budget.max_pickle_elements:
            self.refuse(f"pickle asks for {what} of {n} elements (at most {self.budget.max_pickle_elements})")
        self.count(n)
        self.array_bytes(n * max(itemsize, 1), what)

    def call(self, fn: _Node, args: _Node) -> _Node:
        if fn.kind != "global":
            self.refuse("pickle calls something that is not an admitted global")
        name = fn.value[1]
        a = args.value if isinstance(args.value, tuple) else None
        depth = max(1, args.depth)
        if name == "range":
            if a is None or not all(isinstance(x, int) for x in a):
                self.refuse("pickle asks for a range with non-literal bounds")
            n = len(range(*a))
            if n > self.budget.max_pickle_elements:
                self.refuse(f"pickle asks for a range of {n} elements (at most {self.budget.max_pickle_elements})")
            return _Node(depth, _UNKNOWN, "range", n)
        if name in _MATERIALISE and a:
            if isinstance(a[0], int) and name in ("bytes", "bytearray"):
                self.array_bytes(a[0], name)
                self.count(a[0] // 8)
            elif a[0] is _RANGE_ARG:  # list(range(n)) and the like: n elements
                self.count(args.size)
                self.array_bytes(args.size * 8, name)
        if name == "ndarray":
            if a is None or not a:
                self.refuse("pickle builds an ndarray without a literal shape")
            self.shape_elements(a[0], 8 if len(a) < 2 else _itemsize(a[1]), "an ndarray")
            return _Node(depth, _UNKNOWN, "ndarray")
        if name == "_reconstruct":
            if a is None or len(a) < 2:
                self.refuse("pickle reconstructs an ndarray without a literal shape")
            self.shape_elements(a[1], 1, "an ndarray")
            return _Node(depth, _UNKNOWN, "ndarray")
        if name == "dtype":
            if a is None or not a or not isinstance(a[0], str):
                self.refuse("pickle builds a dtype from a non-literal type")
            try:
                size = np.dtype(a[0]).itemsize
            except (TypeError, ValueError):
                self.refuse(f"pickle names an invalid dtype {a[0][:40]!r}")
            self.array_bytes(size, "dtype item")
            return _Node(depth, size, "dtype")
        if name == "encode" and (a is None or len(a) != 2 or a[1] not in ("latin1", "latin-1")):
            self.refuse("pickle calls _codecs.encode with another codec than latin1")
        return _Node(depth, _UNKNOWN)

    def build(self, top: _Node, state: _Node) -> None:
        self.grow(top, [state])
        s = state.value if isinstance(state.value, tuple) else None
        if top.kind == "ndarray":
            if s is None or len(s) < 3:
                self.refuse("pickle sets an ndarray state that is not literal")
            self.shape_elements(s[1], _itemsize(s[2]), "an ndarray")
        elif top.kind == "dtype" and s is not None and len(s) >= 6:
            if s[2] is not None:
                self.refuse("pickle builds a sub-array dtype (no ScenarioNet file has one)")
            if isinstance(s[5], int):
                self.array_bytes(s[5], "dtype item")
                top.value = max(int(top.value or 0), s[5])

    def run(self, data: bytes) -> None:  # noqa: C901 - one branch per opcode family
        stack, limit = self.stack, self.budget.max_pickle_elements
        for op, raw, _pos in pickletools.genops(data):
            arg: Any = raw
            name = op.name
            if name in _LITERAL:  # the commonest opcodes first, inlined
                self.elements += 1 + (len(arg) >> 6 if isinstance(arg, (bytes, bytearray, str)) else 0)
                if self.elements > limit:
                    self.count(0)
                stack.append(_Node(0, arg))
            elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
                self.memo[int(arg)] = self.stack[-1] if self.stack else self.pop()
            elif name == "MEMOIZE":
                self.memo[len(self.memo)] = self.stack[-1] if self.stack else self.pop()
            elif name in ("GET", "BINGET", "LONG_BINGET"):
                if int(arg) not in self.memo:
                    self.refuse("malformed pickle (unknown memo key)")
                self.stack.append(self.memo[int(arg)])
                self.count(1)
            elif name in _CONST:
                self.push(_Node(0, _CONST[name]))
            elif name in _EMPTY:
                self.push(_Node(1, () if name == "EMPTY_TUPLE" else _UNKNOWN))
            elif name == "MARK":
                self.stack.append(_MARK)
            elif name in ("TUPLE", "TUPLE1", "TUPLE2", "TUPLE3"):
                items = self.pop_mark() if name == "TUPLE" else [self.pop() for _ in range(int(name[-1]))][::-1]
                self.push(_tuple(items))
            elif name in ("LIST", "DICT", "FROZENSET"):
                items = self.pop_mark()
                self.push(_Node(1 + max((n.depth for n in items), default=0), _UNKNOWN))
            elif name in ("APPEND", "SETITEM"):
                items = [self.pop() for _ in range(1 if name == "APPEND" else 2)]
                self.grow(self.stack[-1] if self.stack else self.pop(), items)
            elif name in ("APPENDS", "SETITEMS", "ADDITEMS"):
                items = self.pop_mark()
                self.count(len(items))
                self.grow(self.stack[-1] if self.stack else self.pop(), items)
            elif name == "POP":
                self.stack.pop() if self.stack else self.refuse("malformed pickle (stack underflow)")
            elif name == "POP_MARK":
                self.pop_mark()
            elif name == "DUP":
                self.push(self.stack[-1] if self.stack else self.pop())
            elif name in ("GLOBAL", "STACK_GLOBAL", "INST"):
                if name == "STACK_GLOBAL":
                    nm, mod = self.pop().value, self.pop().value
                else:
                    mod, _, nm = str(arg).partition(" ")
                if not isinstance(mod, str) or not isinstance(nm, str):
                    self.refuse("malformed pickle (global name not a string)")
                g = _Node(0, self.resolve(mod, nm), "global")
                if name == "INST":
                    self.push(self.call(g, _tuple(self.pop_mark())))
                else:
                    self.push(g)
            elif name == "REDUCE":
                args = self.pop()
                self.push(self.call(self.pop(), args))
            elif name in ("NEWOBJ", "NEWOBJ_EX"):
                if name == "NEWOBJ_EX":
                    self.pop()
                args = self.pop()
                self.push(self.call(self.pop(), args))
            elif name == "OBJ":
                items = self.pop_mark()
                if not items:
                    self.refuse("malformed pickle (OBJ without a class)")
                self.push(self.call(items[0], _tuple(items[1:])))
            elif name == "BUILD":
                state = self.pop()
                self.build(self.stack[-1] if self.stack else self.pop(), state)
            elif name in _REFUSED:
                self.refuse(f"pickle uses {name} (no ScenarioNet file does)")
            elif name == "STOP":
                return
            # PROTO, FRAME: no stack effect


_RANGE_ARG = object()


def _tuple(items: list[_Node]) -> _Node:
    vals: list[Any] = []
    for n in items:
        if n.kind == "range":
            vals.append(_RANGE_ARG)
        elif n.kind == "dtype":
            vals.append(("dtype", n.value))
        elif n.value is _UNKNOWN or n.kind:
            vals.append(_UNKNOWN)
        else:
            vals.append(n.value)
    node = _Node(1 + max((n.depth for n in items), default=0), tuple(vals))
    node.size = max((n.size for n in items if n.kind == "range"), default=0)
    return node


def _itemsize(v: Any) -> int:
    """Item size (bytes) of a dtype the scan knows, else 8."""
    if isinstance(v, tuple) and len(v) == 2 and v[0] == "dtype" and isinstance(v[1], int):
        return v[1]
    return 8


def scan_pickle(data: bytes, path: str, resolve: Any, budget: ReaderBudget = DEFAULT_BUDGET) -> None:
    """Check a pickle against the budget from its opcodes alone, before anything is built.

    ``resolve(module, name)`` → the name of an admitted global (raising for any other). Refused with
    `BudgetError`: containers nested deeper than ``max_pickle_depth``, more than ``max_pickle_elements``
    objects and requested elements (``range`` lengths, array shapes, ``bytes(n)`` / ``bytearray(n)``), an
    array or bytes object above ``max_array_bytes``, sizes that are not literals.
    """
    try:
        _PickleScan(path, budget, resolve).run(data)
    except BudgetError:
        raise
    except (ValueError, TypeError, IndexError, KeyError, OverflowError, MemoryError) as exc:
        raise SceneError(path, f"cannot unpickle ({type(exc).__name__}: {exc})") from None


__all__ = ["DEFAULT_BUDGET", "OVER_BUDGET", "BudgetError", "MapBudget", "ReaderBudget", "check_polyline",
           "check_timeline", "checked_file", "file_problem", "item_problem", "read_bytes", "read_text", "scan_pickle"]
