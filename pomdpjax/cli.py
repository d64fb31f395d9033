"""Command line: ``python -m pomdpjax eval ...``.

``eval`` evaluates a solver over many seeds on a registered environment (or a
``.pomdp`` / ``.pomdpx`` file) and prints a summary, or with ``--json`` one JSON
object with at least ``env``, ``solver``, ``episodes``, ``mean_discounted_return``,
``stderr``, ``mean_steps``, ``env_steps_per_s``, ``compile_s`` and ``wall_s``. This
contract is stable; solvers add fields (``sims_per_s``, ``plan_s_per_step``).

Bad input (unknown names, non-positive counts, missing files) prints one line to
stderr and exits with status 2.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Sequence

__all__ = ["main", "UsageError", "load_env"]


class UsageError(Exception):
    """A user error: reported in one line, exit status 2."""


def _positive_int(name: str):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}")
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a positive integer, got {v}")
        return v

    return parse


def load_env(name: str) -> tuple[Any, Any]:
    """``(model, belief_factory)`` for a registry name or a model file path.

    ``belief_factory(key, model) -> belief``.
    """
    from pomdpjax import envs

    if name.endswith((".pomdp", ".pomdpx")) or os.path.sep in name:
        if not os.path.exists(name):
            raise UsageError(f"--env: file not found: {name}")
        try:
            from pomdpjax.models import io as model_io
        except ImportError as e:  # pragma: no cover - io lands with the offline solvers
            raise UsageError(f"--env: reading model files needs pomdpjax.models.io ({e})")
        model = model_io.load_model(name)

        def hist(key, m):
            from pomdpjax.beliefs import Histogram

            return Histogram.from_model(m)

        return model, hist
    try:
        model = envs.make(name)
    except ValueError as e:
        raise UsageError(f"--env: {e}")
    return model, lambda key, m: envs.make_belief(name, key, m)


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a solver over many seeds")
    p.add_argument("--env", default="tiger", help="registry name or .pomdp/.pomdpx file")
    p.add_argument("--solver", default="random", help="solver name (see --list)")
    p.add_argument("--episodes", type=_positive_int("--episodes"), default=1000)
    p.add_argument("--max-steps", type=_positive_int("--max-steps"), default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk-size", type=_positive_int("--chunk-size"), default=None,
                   help="episodes per compiled batch")
    p.add_argument("--sims", type=_positive_int("--sims"), default=None, help="simulations per step")
    p.add_argument("--max-depth", type=_positive_int("--max-depth"), default=None)
    p.add_argument("--exploration-const", type=float, default=None)
    p.add_argument("--particles", type=_positive_int("--particles"), default=None)
    p.add_argument("--time-limit", type=float, default=None, help="seconds (offline solvers)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--list", action="store_true", help="list environments and solvers")


def _solver_settings(args: argparse.Namespace) -> dict:
    keys = ("sims", "max_depth", "exploration_const", "particles", "time_limit")
    return {k: getattr(args, k) for k in keys}


def cmd_eval(args: argparse.Namespace) -> int:
    import jax

    from pomdpjax import envs, solvers
    from pomdpjax.simulate import evaluate

    if args.list:
        print("environments:", ", ".join(envs.list_envs()))
        print("solvers:", ", ".join(solvers.list_solvers()))
        return 0
    model, belief_factory = load_env(args.env)
    try:
        planner = solvers.make_solver(args.solver, model, _solver_settings(args))
    except ValueError as e:
        raise UsageError(f"--solver: {e}")
    key = jax.random.key(args.seed)

    def belief0(k):
        return belief_factory(k, model)

    t0 = time.perf_counter()
    res = evaluate(key, model, model, belief0, planner, args.episodes, args.max_steps,
                   chunk_size=args.chunk_size)
    wall_s = time.perf_counter() - t0
    out = {"env": args.env, "solver": args.solver, "seed": args.seed,
           "max_steps": args.max_steps, **res.summary, "wall_s": wall_s}
    for k, v in res.info.items():
        out[f"mean_{k}"] = float(v.mean()) if v.size else float("nan")
    if args.json:
        print(json.dumps(out))
    else:
        print(_table(out))
    return 0


def _table(out: dict) -> str:
    rows = [
        ("environment", out["env"]), ("solver", out["solver"]), ("episodes", out["episodes"]),
        ("discounted return", f"{out['mean_discounted_return']:.4f} ± {out['stderr']:.4f} (s.e.)"),
        ("95% interval", f"[{out['ci95_low']:.4f}, {out['ci95_high']:.4f}]"),
        ("undiscounted return", f"{out['mean_return']:.4f}"),
        ("mean steps", f"{out['mean_steps']:.2f}"),
        ("env steps / s", f"{out['env_steps_per_s']:,.0f}"),
        ("compile s", f"{out['compile_s']:.2f}"), ("run s", f"{out['run_s']:.2f}"),
        ("wall s", f"{out['wall_s']:.2f}"),
    ]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pomdpjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_eval(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "eval":
            return cmd_eval(args)
        parser.error(f"unknown command {args.command}")
    except UsageError as e:
        print(f"pomdpjax: error: {e}", file=sys.stderr)
        return 2
    return 0
