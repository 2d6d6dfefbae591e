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
    "intentgate.training.cli",
    "intentgate.perception.cli",
    "intentgate.evaluate.cli",
)


#: Actions that take no value: their help needs no default.
_FLAG_ACTIONS: tuple[type[argparse.Action], ...] = (
    argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction,
    argparse._AppendConstAction, argparse._CountAction, argparse._HelpAction, argparse._VersionAction,
)


def is_flag(action: argparse.Action) -> bool:
    """True for an option that takes no value (``--quiet``)."""
    return isinstance(action, _FLAG_ACTIONS) or action.nargs == 0


def finish_help(parser: argparse.ArgumentParser) -> None:
    """Give every subcommand a description and every valued option a default in its help.

    Walks ``parser`` and its subparsers: a subcommand without a description gets its one-line help;
    an option whose help does not mention its default gets ``(default: VALUE)`` appended (``required``
    for a required option). Options added by any module get the same treatment.
    """
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                if not sub.description and helps.get(name):
                    sub.description = str(helps[name])[:1].upper() + str(helps[name])[1:] + "."
                finish_help(sub)
            continue
        if not action.option_strings or is_flag(action) or action.help in (None, argparse.SUPPRESS):
            continue
        text = str(action.help)
        if "default" in text or "required" in text:
            continue
        if action.required:
            action.help = text + " (required)"
        elif action.default is None:
            action.help = text + " (default: not set)"
        else:
            action.help = text + " (default: %(default)s)"


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="intentgate",
        description="Intent-gating decision layer: replay, corpus, intent model, perception, evaluation. "
                    "Constants and fixed choices: docs/spec.md.",
    )
    parser.add_argument("--version", action="version", version=f"intentgate {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    bench = sub.add_parser("bench", help="benchmarks (print medians and ratios)",
                           description="Benchmarks: each prints medians and a ratio against a baseline "
                                       "measured in the same run.")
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
    finish_help(parser)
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
