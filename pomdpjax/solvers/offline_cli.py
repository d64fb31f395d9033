"""``python -m pomdpjax solve FILE --solver vi|qmdp|fib|pbvi --time-limit S [--json]``.

Solves a model offline and prints the value at the initial belief: the lower and
upper bound where the method gives them (``null`` in JSON where it does not) and
the wall time. ``--out PATH`` saves the policy (``.npz``, or SARSOP ``.policy``).

``FILE`` is a ``.pomdp`` / ``.pomdpx`` file or a registered environment name (which
must be enumerable: ``as_tabular()``).

Wiring: ``add_parser(subparsers)`` adds the subcommand to an ``argparse``
sub-parser set; ``run(args) -> int`` executes it (bad input: one line on stderr,
exit status 2).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

__all__ = ["add_parser", "run", "SOLVERS", "solve"]

SOLVERS = ("vi", "qmdp", "fib", "pbvi")


def _positive_float(name: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number of seconds, got {text!r}")
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive number of seconds, got {text}")
        return v

    return parse


def _positive_int(name: str):
    from pomdpjax.cli import int_arg

    return int_arg(name, 1)


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``solve`` to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p = subparsers.add_parser("solve", help="solve a model offline (vi, qmdp, fib, pbvi)",
                              description=__doc__.splitlines()[0])
    p.add_argument("file", help=".pomdp / .pomdpx file or registered environment name")
    p.add_argument("--solver", default="pbvi",
                   help=f"one of {', '.join(SOLVERS)} (default pbvi)")
    p.add_argument("--time-limit", type=_positive_float("--time-limit"), default=None,
                   help="seconds (default: 10 for pbvi, 60 for vi)")
    p.add_argument("--horizon", type=_positive_int("--horizon"), default=None,
                   help="vi: finite horizon instead of running to convergence")
    p.add_argument("--max-beliefs", type=_positive_int("--max-beliefs"), default=None,
                   help="pbvi: cap on the belief set")
    p.add_argument("--seed", type=int, default=0, help="pbvi: belief-expansion seed")
    p.add_argument("--upper-bound", choices=("auto", "sawtooth", "fib"), default="auto",
                   help="pbvi: sawtooth upper bound that tightens as it runs, the fast "
                        "informed bound alone, or auto (default: sawtooth where beliefs "
                        "are concentrated or there are at most 256 states)")
    p.add_argument("--policy-vectors", choices=("all", "final"), default="all",
                   help="pbvi: the policy keeps every vector built (default: its greedy "
                        "policy earns at least the lower bound) or the last sweep's set")
    p.add_argument("--renormalize", action="store_true",
                   help="rescale rows of the file that do not sum to 1")
    p.add_argument("--out", default=None, help="save the policy (.npz or .policy)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--cores", type=_positive_int("--cores"), default=None,
                   help="run on this many of the machine's cores (default: all; see "
                        "docs/offline.md for what one core against two measured)")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache")
    p.add_argument("--cache-dir", default=None,
                   help="compilation cache directory (default $POMDPJAX_CACHE_DIR or "
                        "~/.cache/pomdpjax/jax)")
    p.set_defaults(func=run)
    return p


def solve(model: Any, solver: str, time_limit: float | None = None, horizon: int | None = None,
          max_beliefs: int | None = None, seed: int = 0, upper_bound: str = "auto",
          policy_vectors: str = "all"):
    """Run offline solver ``solver`` on ``model``; returns its ``OfflineResult``.

    Raises:
      ValueError: unknown solver name or bad settings.
    """
    from pomdpjax.solvers import pbvi as pbvi_mod
    from pomdpjax.solvers import qmdp as qmdp_mod
    from pomdpjax.solvers import vi as vi_mod

    name = str(solver).lower()
    if name not in SOLVERS:
        raise ValueError(f"unknown offline solver {solver!r}; valid names: {', '.join(SOLVERS)}")
    if name == "qmdp":
        return qmdp_mod.qmdp(model, time_limit=time_limit)
    if name == "fib":
        return qmdp_mod.fast_informed_bound(model, time_limit=time_limit)
    if name == "vi":
        if horizon is not None:
            return vi_mod.pruned_value_iteration(model, horizon=horizon, time_limit=time_limit)
        return vi_mod.pruned_value_iteration(
            model, time_limit=vi_mod.DEFAULT_TIME_LIMIT if time_limit is None else time_limit)
    return pbvi_mod.pbvi(model, pbvi_mod.DEFAULT_TIME_LIMIT if time_limit is None else time_limit,
                         max_beliefs=max_beliefs, seed=seed, upper_bound=upper_bound,
                         policy_vectors=policy_vectors)


def _load(name: str, renormalize: bool):
    from pomdpjax.cli import UsageError

    if name.endswith((".pomdp", ".pomdpx")) or os.path.sep in name:
        if not os.path.exists(name):
            raise UsageError(f"file not found: {name}")
        from pomdpjax.models import io as model_io

        try:
            return model_io.load_model(name, renormalize=renormalize)
        except ValueError as e:
            raise UsageError(str(e))
    from pomdpjax import envs

    try:
        return envs.make(name)
    except ValueError as e:
        raise UsageError(f"{name!r} is neither a .pomdp/.pomdpx file nor an environment: {e}")


def _fmt(v: Any) -> str:
    return "unknown" if v is None else f"{v:.4f}"


def run(args: argparse.Namespace) -> int:
    """Execute ``solve``; returns the exit status (2 with one line on stderr for bad input)."""
    from pomdpjax.cli import UsageError, use_compilation_cache

    try:
        solver = str(args.solver).lower()
        if solver not in SOLVERS:
            raise UsageError(f"--solver: unknown offline solver {args.solver!r}; valid names: "
                             f"{', '.join(SOLVERS)}")
        if args.time_limit is not None and not (math.isfinite(args.time_limit) and args.time_limit > 0):
            raise UsageError(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
        if getattr(args, "cores", None) is not None:
            from pomdpjax import batch

            batch.use_cores(args.cores)      # before JAX creates its backend
        if not getattr(args, "no_cache", True):
            # the time limit includes compilation: a second solve of the same
            # file loads the compiled programs and spends the time on backups
            use_compilation_cache(getattr(args, "cache_dir", None))
        model = _load(args.file, bool(getattr(args, "renormalize", False)))
        t0 = time.perf_counter()
        try:
            res = solve(model, solver, args.time_limit, getattr(args, "horizon", None),
                        getattr(args, "max_beliefs", None), getattr(args, "seed", 0),
                        getattr(args, "upper_bound", "auto"),
                        getattr(args, "policy_vectors", "all"))
        except (ValueError, TypeError) as e:
            raise UsageError(str(e))
        wall = time.perf_counter() - t0
        if getattr(args, "out", None):
            try:
                res.policy.save(args.out)
            except (OSError, RuntimeError) as e:
                raise UsageError(f"--out: {e}")
    except UsageError as e:
        print(f"pomdpjax: error: {e}", file=sys.stderr)
        return 2
    out = {"file": args.file, "solver": solver, "time_limit": args.time_limit,
           "lower": res.lower, "upper": res.upper, "value": res.value, "wall_s": wall,
           "iterations": res.iterations, "num_vectors": int(res.policy.num_vectors),
           **{k: v for k, v in res.info.items() if k != "solver"}}
    if getattr(args, "out", None):
        out["policy_file"] = args.out
    if args.json:
        print(json.dumps(out))
    else:
        rows = [("file", args.file), ("solver", solver), ("lower bound at b0", _fmt(res.lower)),
                ("upper bound at b0", _fmt(res.upper)
                 + (f" ({res.info['upper_kind']})" if "upper_kind" in res.info else "")),
                ("policy value at b0", _fmt(res.value)),
                ("alpha vectors", res.policy.num_vectors), ("iterations", res.iterations),
                ("wall s", f"{wall:.2f}")]
        w = max(len(r[0]) for r in rows)
        print("\n".join(f"{k:<{w}}  {v}" for k, v in rows))
    return 0


def main(argv=None) -> int:
    """Stand-alone entry point (``python -m pomdpjax.solvers.offline_cli FILE ...``)."""
    parser = argparse.ArgumentParser(prog="pomdpjax")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(argv)
    return run(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
