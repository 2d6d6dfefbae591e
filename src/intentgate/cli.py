"""Command-line entry point: a thin layer over the library.

Each stage's module contributes its own subcommands through ``register(subparsers)`` and, for
benchmarks, ``register_bench(bench_subparsers)``; this file only wires them.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence

#: Modules that contribute subcommands, in help order. A module that is not installed is skipped.
COMMAND_MODULES: tuple[str, ...] = (
    "intentgate.replay.cli",
    "intentgate.data.cli",
    "intentgate.intent.cli",
    "intentgate.perception.cli",
    "intentgate.evaluate.cli",
)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="intentgate",
        description="Intent-gating decision layer: replay, corpus, intent model, perception, evaluation.",
    )
    parser.add_argument("--version", action="version", version=f"intentgate {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    bench = sub.add_parser("bench", help="benchmarks (print medians and ratios)")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    for name in COMMAND_MODULES:
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:
            spec = None
        if spec is None:
            continue
        mod = importlib.import_module(name)
        if hasattr(mod, "register"):
            mod.register(sub)
        if hasattr(mod, "register_bench"):
            mod.register_bench(bench_sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except (KeyError, ValueError, OSError) as exc:  # clear message, no traceback (OSError: a bad path)
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"intentgate: error: {msg}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
