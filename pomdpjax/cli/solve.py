"""``python -m pomdpjax solve MODEL --solver vi|qmdp|fib|pbvi [settings] [--json]``.

Solves a model offline and prints the value at the initial belief: the lower and
upper bound where the method gives them (``null`` in JSON where it does not), the
wall time and the compile time inside it, and (PBVI) the number of XLA programs
the solve built, compiled or loaded from the persistent compilation cache. ``--out PATH`` saves the policy
(``.npz``, or SARSOP ``.policy``); ``--json --history`` adds the bounds over
time (``[seconds, lower, upper]``, seconds from the solver's start).

``MODEL`` is a ``.pomdp`` / ``.pomdpx`` file, a registered environment name (which
must be enumerable: ``as_tabular()``) or a ``module:function`` returning a model.
The settings flags are the offline solvers' registry settings (``eval --list``
prints them with their defaults); a flag the chosen solver does not take is an
error. Bad input prints one line on stderr and exits with status 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from pomdpjax.cli.common import (UsageError, add_setting_flags, given_settings, int_arg,
                                 load_model, solver_config, use_compilation_cache)

__all__ = ["add_parser", "run", "solve", "offline_solvers"]


def offline_solvers() -> list[str]:
    """The registered offline solvers' names."""
    from pomdpjax import solvers

    return [n for n in solvers.list_solvers() if solvers.solver_spec(n).kind == "offline"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``solve`` to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    from pomdpjax import solvers

    names = offline_solvers()
    p = subparsers.add_parser("solve", help=f"solve a model offline ({', '.join(names)})",
                              description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("file", metavar="MODEL",
                   help=".pomdp / .pomdpx file, registered environment name or module:function")
    p.add_argument("--solver", default="pbvi", help=f"one of {', '.join(names)} (default pbvi)")
    s = p.add_argument_group("solver settings (see eval --list)")
    p.set_defaults(setting_names=add_setting_flags(s, [solvers.solver_spec(n) for n in names]))
    p.add_argument("--renormalize", action="store_true",
                   help="rescale rows of the file that do not sum to 1")
    p.add_argument("--out", default=None, help="save the policy (.npz or .policy)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--history", action="store_true",
                   help="with --json: add the bounds over time, [[seconds, lower, upper], ...]")
    p.add_argument("--cores", type=int_arg("--cores"), default=None,
                   help="run on this many of the machine's cores (default: all)")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache")
    p.add_argument("--cache-dir", default=None,
                   help="compilation cache directory (default $POMDPJAX_CACHE_DIR or "
                        "~/.cache/pomdpjax/jax)")
    p.set_defaults(func=run)
    return p


def solve(model: Any, solver: str, **settings: Any) -> Any:
    """Run offline solver ``solver`` on ``model`` with its registry ``settings``;
    returns its :class:`~pomdpjax.solvers.alpha.OfflineResult`.

    Raises:
      ValueError: unknown solver, an online solver, or an unknown / invalid setting.
    """
    from pomdpjax import solvers

    spec = solvers.solver_spec(solver)
    if spec.kind != "offline":
        raise ValueError(f"unknown offline solver {solver!r}; valid names: "
                         f"{', '.join(offline_solvers())}")
    return spec.solve(model, spec.config(settings))


def _settings(args: argparse.Namespace, solver: str) -> Any:
    names = getattr(args, "setting_names", None)
    if names is None:                         # a Namespace built by hand
        names = [k for k in vars(args) if k not in ("file", "solver", "renormalize", "out",
                                                   "json", "cores", "no_cache", "cache_dir",
                                                   "history")]
        given = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
    else:
        given = given_settings(args, names)
    return solver_config(solver, given, lambda n: f"--{n.replace('_', '-')}")


def _solve_args(args: argparse.Namespace) -> tuple[str, Any, Any, float]:
    """Check, load and solve; ``(solver, result, config, wall_s)``."""
    solver = str(args.solver).lower()
    if solver not in offline_solvers():
        raise UsageError(f"--solver: unknown offline solver {args.solver!r}; valid names: "
                         f"{', '.join(offline_solvers())}")
    cfg = _settings(args, solver)
    if getattr(args, "cores", None) is not None:
        from pomdpjax import runtime

        runtime.use_cores(args.cores)    # before JAX creates its backend
    if not getattr(args, "no_cache", True):
        # a second solve of the same file loads the compiled programs
        use_compilation_cache(getattr(args, "cache_dir", None))
    try:
        model, _ = load_model(args.file, bool(getattr(args, "renormalize", False)))
    except UsageError as e:
        raise UsageError(str(e).replace("--env: ", "").replace(
            "unknown environment", f"{args.file!r} is neither a .pomdp/.pomdpx file nor an "
                                   f"environment: unknown environment"))
    from pomdpjax import solvers

    t0 = time.perf_counter()
    try:
        res = solvers.solver_spec(solver).solve(model, cfg)
    except (ValueError, TypeError, NotImplementedError) as e:
        raise UsageError(str(e) or type(e).__name__)
    return solver, res, cfg, time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    """Execute ``solve``; returns the exit status (2 with one line on stderr for bad input)."""
    try:
        solver, res, cfg, wall = _solve_args(args)
        if getattr(args, "out", None):
            try:
                res.policy.save(args.out)
            except (OSError, RuntimeError) as e:
                raise UsageError(f"--out: {e}")
    except UsageError as e:
        print(f"pomdpjax: error: {e}", file=sys.stderr)
        return 2
    out = {"file": args.file, "solver": solver, "time_limit": getattr(cfg, "time_limit", None),
           "lower": res.lower, "upper": res.upper, "value": res.value, "wall_s": wall,
           "iterations": res.iterations, "num_vectors": int(res.policy.num_vectors),
           **{k: v for k, v in res.info.items() if k != "solver"}}
    if getattr(args, "out", None):
        out["policy_file"] = args.out
    if getattr(args, "history", False):
        out["history"] = [[float(x) if x is not None else None for x in h] for h in res.history]
    print(json.dumps(out) if args.json else _table(args.file, solver, res, wall))
    return 0


def _fmt(v: Any) -> str:
    return "unknown" if v is None else f"{v:.4f}"


def _table(file: str, solver: str, res: Any, wall: float) -> str:
    rows = [("file", file), ("solver", solver), ("lower bound at b0", _fmt(res.lower)),
            ("upper bound at b0", _fmt(res.upper)
             + (f" ({res.info['upper_kind']})" if "upper_kind" in res.info else "")),
            ("policy value at b0", _fmt(res.value)),
            ("alpha vectors", res.policy.num_vectors), ("iterations", res.iterations),
            ("wall s", f"{wall:.2f}")]
    if "compile_s" in res.info:
        rows.append(("compile s (in wall s)", f"{res.info['compile_s']:.2f}"))
    if "programs" in res.info:
        rows.append(("programs built (from cache)",
                     f"{res.info['programs']} ({res.info.get('programs_cached', 0)})"))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)
