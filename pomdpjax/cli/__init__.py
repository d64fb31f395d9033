"""The command line: ``python -m pomdpjax eval ...`` (the main job) and ``solve``.

A program, not part of the library: nothing in ``pomdpjax`` imports this package.
:func:`main` applies the process settings a program may choose (the allocator, XLA's
CPU options; see :mod:`pomdpjax.runtime`) before JAX's first computation.
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from pomdpjax.cli.common import UsageError

__all__ = ["main", "build_parser", "UsageError"]


def build_parser() -> argparse.ArgumentParser:
    """The ``pomdpjax`` parser with its ``eval`` and ``solve`` subcommands."""
    from pomdpjax.cli import eval as eval_cmd, solve as solve_cmd

    parser = argparse.ArgumentParser(prog="pomdpjax", allow_abbrev=False,
                                     description="JAX-vectorised POMDPs: evaluate and solve.")
    sub = parser.add_subparsers(dest="command", required=True)
    eval_cmd.add_parser(sub)
    solve_cmd.add_parser(sub)
    return parser


def _process_settings() -> None:
    from pomdpjax import runtime

    runtime.tune_allocator()
    runtime.xla_cpu_defaults()


def _unknown_arguments(parser: argparse.ArgumentParser, command: str, unknown: list) -> None:
    """Exit 2 naming the unknown arguments, with the nearest flag of ``command``."""
    import difflib

    from pomdpjax.solvers.settings import SYNONYMS

    sub = parser._subparsers._group_actions[0].choices[command]
    flags = [f for f in sub._option_string_actions if f.startswith("--")]
    first = next((u.split("=")[0] for u in unknown if u.startswith("--")), None)
    hint = ""
    if first is not None:
        syn = SYNONYMS.get(first[2:].replace("-", "_"))
        near = ([f"--{syn.replace('_', '-')}"] if syn and f"--{syn.replace('_', '-')}" in flags
                else difflib.get_close_matches(first, flags, n=1, cutoff=0.6))
        hint = f" (did you mean {near[0]}?)" if near else ""
    sub.error(f"unrecognized arguments: {' '.join(unknown)}{hint}")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); the exit status."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        _unknown_arguments(parser, args.command, unknown)
    _process_settings()
    try:
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"pomdpjax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pomdpjax: interrupted; finished chunks are kept in --out (continue with --resume)",
              file=sys.stderr)
        return 130
