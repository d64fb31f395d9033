"""Command line: ``python -m pomdpjax eval ...`` (the main job) and ``solve``.

``eval`` evaluates a solver over many seeds on a registered environment (or a
``.pomdp`` / ``.pomdpx`` file): chunks of episodes sharded over every local device
(one per CPU core), optionally split over ``jax.distributed`` processes, written to
``--out`` as they finish and resumable with ``--resume``. It shows a progress bar on
stderr and a summary table at the end, or with ``--json`` one JSON object with at
least ``env``, ``solver``, ``episodes``, ``mean_discounted_return``, ``stderr``,
``mean_steps``, ``env_steps_per_s``, ``compile_s`` and ``wall_s``. This contract is
stable; solvers add fields (``sims_per_s``, ``plan_s_per_step``, ``tree_full_steps``).

Bad input (unknown names, non-positive counts, missing files, an unreachable
coordinator) prints one line to stderr and exits with status 2.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import time
from typing import Any, Sequence

__all__ = ["main", "UsageError", "load_env", "build_parser", "load_config", "use_compilation_cache"]

_OFFLINE_CLI = "pomdpjax.solvers.offline_cli"
_SETTING_KEYS = ("sims", "max_depth", "exploration_const", "num_visits_init", "particles",
                 "time_limit", "rollout", "reuse_tree", "max_obs")
_ROLLOUTS = ("random", "knowledge")
# Solvers whose planner rolls out (and so reads --rollout).
_ROLLOUT_SOLVERS = ("pouct", "pomcp", "porollout")
_BELIEFS = ("default", "exact")
# Solvers that need the environment's default (particle) belief.
_PARTICLE_SOLVERS = ("pomcp",)
_DEFAULTS = {"env": "tiger", "solver": "random", "episodes": 1000, "max_steps": 100, "seed": 0,
             "belief": "default"}
_CONFIG_KEYS = {"env", "solver", "episodes", "max_steps", "seed", "chunk_size", "devices",
                "cores", "settings", "out", "belief"}


class UsageError(Exception):
    """A user error: reported in one line, exit status 2."""


def int_arg(name: str, minimum: int = 1):
    """An argparse type: an integer >= ``minimum``, with a message naming ``name``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}")
        if v < minimum:
            want = "a positive integer" if minimum == 1 else f">= {minimum}"
            raise argparse.ArgumentTypeError(f"{name} must be {want}, got {v}")
        return v

    return parse


def _positive_int(name: str):
    return int_arg(name, 1)


def _nonneg_int(name: str):
    return int_arg(name, 0)


def _is_file_env(name: str) -> bool:
    return name.endswith((".pomdp", ".pomdpx")) or os.path.sep in name


def _check_env_name(name: str) -> None:
    """Fail fast (before devices or processes are set up) on a bad ``--env``."""
    if _is_file_env(name):
        if not os.path.isfile(name):
            raise UsageError(f"--env: file not found: {name}")
        return
    from pomdpjax.envs import registry

    try:
        registry._lookup(name)
    except ValueError as e:
        raise UsageError(f"--env: {e}")


def _check_solver_name(name: str) -> None:
    from pomdpjax import solvers

    if str(name).lower() not in solvers.list_solvers():
        raise UsageError(f"--solver: unknown solver {name!r}; valid names: "
                         f"{', '.join(solvers.list_solvers())}")


def load_env(name: str) -> tuple[Any, Any]:
    """``(model, belief_factory)`` for a registry name or a model file path.

    ``belief_factory(key, model) -> belief``. Models read from a file get an exact
    :class:`pomdpjax.beliefs.Histogram` over their initial distribution.
    """
    from pomdpjax import envs

    if _is_file_env(name):
        if not os.path.isfile(name):
            raise UsageError(f"--env: file not found: {name}")
        try:
            from pomdpjax.models import io as model_io
        except ImportError as e:  # pragma: no cover - io lands with the offline solvers
            raise UsageError(f"--env: reading model files needs pomdpjax.models.io ({e})")
        try:
            model = model_io.load_model(name)
        except (ValueError, OSError) as e:
            raise UsageError(f"--env: cannot read {name}: {e}")

        def hist(key, m):
            from pomdpjax.beliefs import Histogram

            return Histogram.from_model(m)

        return model, hist
    try:
        model = envs.make(name)
    except ValueError as e:
        raise UsageError(f"--env: {e}")
    return model, lambda key, m: envs.make_belief(name, key, m)


def load_config(path: str) -> dict:
    """Read an ``eval`` configuration file (TOML).

    Keys (all optional): ``env``, ``belief``, ``episodes``, ``max_steps``, ``seed``,
    ``chunk_size``, ``devices``, ``cores``, ``out``; ``solver`` either a name or a table with
    ``name`` and the solver's settings; ``settings`` a table of solver settings::

        env = "rocksample-7-8"
        episodes = 300
        [solver]
        name = "pomcp"
        sims = 100
        max_depth = 20

    Returns:
      A flat dict: the top-level keys plus ``settings`` (dict).
    """
    import tomllib

    if not os.path.isfile(path):
        raise UsageError(f"--config: file not found: {path}")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise UsageError(f"--config: {path} is not valid TOML: {e}")
    unknown = sorted(set(data) - _CONFIG_KEYS)
    if unknown:
        raise UsageError(f"--config: unknown key(s) {', '.join(unknown)} in {path}; valid keys: "
                         f"{', '.join(sorted(_CONFIG_KEYS))}")
    cfg = dict(data)
    settings = dict(cfg.pop("settings", {}) or {})
    solver = cfg.get("solver")
    if isinstance(solver, dict):
        solver = dict(solver)
        if "name" not in solver:
            raise UsageError(f"--config: the [solver] table in {path} needs a name")
        cfg["solver"] = solver.pop("name")
        settings.update(solver)
    for k in ("episodes", "max_steps", "chunk_size", "devices", "cores"):
        if k in cfg and (not isinstance(cfg[k], int) or isinstance(cfg[k], bool) or cfg[k] <= 0):
            raise UsageError(f"--config: {k} must be a positive integer, got {cfg[k]!r} in {path}")
    if "seed" in cfg and (not isinstance(cfg["seed"], int) or isinstance(cfg["seed"], bool)):
        raise UsageError(f"--config: seed must be an integer, got {cfg['seed']!r} in {path}")
    for k in ("env", "solver", "out", "belief"):
        if k in cfg and not isinstance(cfg[k], str):
            raise UsageError(f"--config: {k} must be a string, got {cfg[k]!r} in {path}")
    cfg["settings"] = settings
    return cfg


def _add_eval(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a solver over many seeds (the main job)",
                       description="Evaluate a solver over many seeds: sharded over the local "
                                   "devices, optionally over processes, resumable.")
    g = p.add_argument_group("problem")
    g.add_argument("--env", default=None, help="registry name or .pomdp/.pomdpx file "
                                               "(default tiger)")
    g.add_argument("--solver", default=None, help="solver name (see --list; default random)")
    g.add_argument("--config", default=None, help="TOML file with env, solver and settings "
                                                  "(command-line flags override it)")
    g.add_argument("--belief", default=None, choices=_BELIEFS,
                   help="the agent's initial belief: the environment's default (particles "
                        "for RockSample and Tag) or its exact belief (exact: Bayes' rule in "
                        "closed form; RockSample's per-rock probabilities, a histogram "
                        "elsewhere), for solvers that plan from any belief")
    g.add_argument("--episodes", type=_positive_int("--episodes"), default=None,
                   help="number of episodes (default 1000)")
    g.add_argument("--max-steps", type=_positive_int("--max-steps"), default=None,
                   help="steps per episode at most (default 100)")
    g.add_argument("--seed", type=int, default=None, help="base seed (default 0)")
    s = p.add_argument_group("solver settings")
    s.add_argument("--sims", type=_positive_int("--sims"), default=None, help="simulations per step")
    s.add_argument("--max-depth", type=_positive_int("--max-depth"), default=None)
    s.add_argument("--exploration-const", type=float, default=None)
    s.add_argument("--num-visits-init", type=_nonneg_int("--num-visits-init"), default=None,
                   help="tree search: visit count of a new (node, action) (default 0)")
    s.add_argument("--rollout", default=None, choices=_ROLLOUTS,
                   help="tree search rollouts: uniform over legal actions (random, the "
                        "default) or the environment's domain knowledge (knowledge: "
                        "RockSample's preferred actions, Tag's chase)")
    s.add_argument("--reuse-tree", action="store_true", default=None,
                   help="pouct / pomcp: keep the subtree under the real action and "
                        "observation for the next step (default: a fresh tree per step)")
    s.add_argument("--max-obs", type=_positive_int("--max-obs"), default=None,
                   help="pouct / pomcp: observations kept per (node, action), the width of "
                        "the tree's observation tables (default: the model's number of "
                        "observations when at most 64, else 16); a smaller width saves "
                        "memory where few observations follow an action; an observation "
                        "that finds its table full gets no node, and the step is flagged "
                        "(a full tree)")
    s.add_argument("--particles", type=_positive_int("--particles"), default=None)
    s.add_argument("--time-limit", type=float, default=None, help="seconds (offline solvers)")
    r = p.add_argument_group("execution")
    r.add_argument("--chunk-size", type=_positive_int("--chunk-size"), default=None,
                   help="episodes per chunk: the unit compiled, written and resumed")
    r.add_argument("--devices", type=_positive_int("--devices"), default=None,
                   help="local devices to shard over (default: one per CPU core)")
    r.add_argument("--cores", type=_positive_int("--cores"), default=None,
                   help="run on this many of the machine's cores (default: all); with "
                        "one device per core, the default --devices follows")
    r.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache")
    r.add_argument("--cache-dir", default=None,
                   help="compilation cache directory (default $POMDPJAX_CACHE_DIR or "
                        "~/.cache/pomdpjax/jax)")
    r.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="jax.distributed coordinator (process 0 serves it)")
    r.add_argument("--num-processes", type=_positive_int("--num-processes"), default=None)
    r.add_argument("--process-id", type=_nonneg_int("--process-id"), default=None)
    r.add_argument("--coordinator-timeout", type=float, default=60.0,
                   help="seconds to wait for the coordinator and the other processes")
    o = p.add_argument_group("output")
    o.add_argument("--out", default=None, metavar="DIR",
                   help="write chunks, episodes.jsonl and summary.json here")
    o.add_argument("--resume", action="store_true", help="continue the run in --out")
    o.add_argument("--plot", nargs="?", const="", default=None, metavar="FILE",
                   help="save a figure of the returns (default DIR/returns.png or returns.png)")
    o.add_argument("--json", action="store_true", help="print one JSON object")
    o.add_argument("--quiet", action="store_true", help="no progress bar")
    o.add_argument("--list", action="store_true", help="list environments and solvers")


def _merge(args: argparse.Namespace) -> dict:
    """Command-line flags over ``--config`` over the defaults."""
    cfg = load_config(args.config) if args.config else {"settings": {}}
    job = dict(_DEFAULTS)
    job.update({k: v for k, v in cfg.items() if k != "settings"})
    for k in ("env", "solver", "episodes", "max_steps", "seed", "chunk_size", "devices", "cores",
              "out", "belief"):
        v = getattr(args, k)
        if v is not None:
            job[k] = v
    settings = {k: None for k in _SETTING_KEYS}
    settings.update(cfg["settings"])
    for k in _SETTING_KEYS:
        v = getattr(args, k)
        if v is not None:
            settings[k] = v
    job["settings"] = settings
    job.setdefault("chunk_size", None)
    job.setdefault("devices", None)
    job.setdefault("cores", None)
    job.setdefault("out", None)
    return job


def _distributed(args: argparse.Namespace) -> tuple[str, int, int] | None:
    given = [args.coordinator is not None, args.num_processes is not None,
             args.process_id is not None]
    if not any(given):
        return None
    if not all(given):
        raise UsageError("--coordinator, --num-processes and --process-id go together")
    if args.process_id >= args.num_processes:
        raise UsageError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
    from pomdpjax.batch import _split_address

    try:
        _split_address(args.coordinator)
    except ValueError as e:
        raise UsageError(f"--{e}")
    return args.coordinator, args.num_processes, args.process_id


def cmd_eval(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    from pomdpjax import batch

    if args.list:
        from pomdpjax import envs, solvers

        print("environments:", ", ".join(envs.list_envs()))
        print("solvers:", ", ".join(solvers.list_solvers()))
        return 0
    job = _merge(args)
    _check_env_name(job["env"])
    _check_solver_name(job["solver"])
    _check_search_settings(job)
    _check_belief(job)
    dist = _distributed(args)
    if args.resume and not job["out"]:
        raise UsageError("--resume needs --out DIR (the run to continue)")
    if args.coordinator_timeout <= 0:
        raise UsageError(f"--coordinator-timeout must be positive, got {args.coordinator_timeout}")

    # Cores, devices and processes must be set up before JAX creates its backend.
    if job["cores"] is not None:
        batch.use_cores(job["cores"])
    batch.configure_host_devices(job["devices"])
    saved_stdout = None
    if dist is not None:
        # The collectives library (Gloo) logs on the stdout file descriptor: send
        # fd 1 to stderr for the run, so that stdout holds only the result.
        sys.stdout.flush()
        saved_stdout = os.dup(1)
        os.dup2(2, 1)
        try:
            batch.init_distributed(*dist, timeout_s=args.coordinator_timeout)
        except (ConnectionError, ValueError) as e:
            _restore_stdout(saved_stdout)
            raise UsageError(f"--coordinator: {e}")
    try:
        text = _eval_job(args, job, t_start)
    finally:
        _restore_stdout(saved_stdout)
    if text is not None:
        print(text)
    return 0


def _restore_stdout(saved: int | None) -> None:
    if saved is not None:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def use_compilation_cache(cache_dir: str | None) -> None:
    """Switch on the persistent compilation cache for a command (``eval``,
    ``solve``); a directory that cannot be used is a :class:`UsageError` naming
    ``--cache-dir``."""
    from pomdpjax import batch

    try:
        batch.enable_compilation_cache(cache_dir)
    except OSError as e:
        raise UsageError(f"--cache-dir: cannot use {cache_dir or batch.default_cache_dir()}: {e}")


def _eval_job(args: argparse.Namespace, job: dict, t_start: float) -> str | None:
    """Run the job; returns the text for stdout (``None`` on processes other than 0)."""
    from pomdpjax import batch

    if not args.no_cache:
        use_compilation_cache(args.cache_dir)

    import jax

    from pomdpjax import solvers

    model, belief_factory = load_env(job["env"])
    if job["belief"] == "exact" and not _is_file_env(job["env"]):
        from pomdpjax import envs

        belief_factory = lambda key, m: envs.make_exact_belief(job["env"], m)   # noqa: E731
    agent, solver_settings = _agent_model(job, model)
    try:
        planner = solvers.make_solver(job["solver"], agent, solver_settings)
    except ValueError as e:
        raise UsageError(f"--solver: {e}")

    def belief0(k):
        return belief_factory(k, agent)

    settings = {k: v for k, v in job["settings"].items() if v is not None}
    meta = {"env": job["env"], "solver": job["solver"], "settings": settings}
    if job["belief"] != "default":
        meta["belief"] = job["belief"]
    pid = jax.process_index()
    try:
        res = batch.run_batch(jax.random.key(job["seed"]), model, agent, belief0, planner,
                              job["episodes"], job["max_steps"], chunk_size=job["chunk_size"],
                              devices=job["devices"], out_dir=job["out"], resume=args.resume,
                              meta=meta, progress=not args.quiet)
    except batch.RunDirError as e:
        raise UsageError(f"--out: {e}")
    except TypeError as e:  # raised while tracing: the solver cannot use this model/belief
        raise UsageError(f"--solver {job['solver']} cannot run on --env {job['env']}: "
                         f"{str(e).splitlines()[0]}")
    except ValueError as e:
        if "devices must be" in str(e):
            raise UsageError(f"--devices: {e} (set XLA_FLAGS={batch._DEVICE_FLAG}=N for more)")
        raise
    wall_s = time.perf_counter() - t_start
    out = {"env": job["env"], "solver": job["solver"], "belief": job["belief"], "seed": job["seed"],
           "max_steps": job["max_steps"], "settings": settings, **res.summary, "wall_s": wall_s}
    if out.get("tree_full_steps", 0) > 0:
        print(f"pomdpjax: warning: the search tree was full on {out['tree_full_steps']} of "
              f"{out['total_steps']} steps; some simulations' new nodes were not stored (raise the "
              f"tree capacity or --max-obs, or lower --sims)", file=sys.stderr)
    if pid != 0:
        print(f"process {pid}: done; results gathered by process 0", file=sys.stderr)
        return None
    if job["out"]:
        batch.write_summary(job["out"], out)
    if args.plot is not None:
        path = args.plot or (os.path.join(job["out"], "returns.png") if job["out"] else "returns.png")
        try:
            batch.plot_returns(path, res.discounted_returns,
                               title=f"{job['env']} / {job['solver']}: {res.summary['episodes']} episodes")
        except ImportError:
            raise UsageError("--plot needs matplotlib (pip install 'pomdpjax[plot]')")
        out["plot"] = str(path)
    return json.dumps(out) if args.json else _table(out)


def _agent_model(job: dict, model: Any) -> tuple[Any, dict]:
    """The agent's model and the solver settings: the environment's own model, or
    with ``rollout = "knowledge"`` the agent model and rollout policy of the
    environment's domain-knowledge hook (:func:`pomdpjax.envs.make_knowledge`).
    The setting was validated by :func:`_check_search_settings` before any device was set up."""
    settings = dict(job["settings"])
    if settings.get("rollout") != "knowledge":
        return model, settings
    from pomdpjax import envs

    agent, settings["rollout_policy"] = envs.make_knowledge(job["env"], model)
    return agent, settings


def _check_search_settings(job: dict) -> bool:
    """Validate the ``rollout``, ``reuse_tree`` and ``max_obs`` settings (before any
    device is set up); ``True`` when the job uses the environment's domain knowledge."""
    for key, flag in (("reuse_tree", "--reuse-tree"), ("max_obs", "--max-obs")):
        if job["settings"].get(key) and str(job["solver"]).lower() not in ("pouct", "pomcp"):
            raise UsageError(f"{flag} applies to pouct and pomcp, not {job['solver']!r}")
    rollout = job["settings"].get("rollout")
    if rollout is None or rollout == "random":
        return False
    if rollout not in _ROLLOUTS:
        raise UsageError(f"--rollout must be one of {', '.join(_ROLLOUTS)}, got {rollout!r}")
    if str(job["solver"]).lower() not in _ROLLOUT_SOLVERS:
        raise UsageError(f"--rollout applies to the tree-search solvers "
                         f"({', '.join(_ROLLOUT_SOLVERS)}), not {job['solver']!r}")
    from pomdpjax.envs import registry

    with_hook = ", ".join(registry.list_knowledge_envs())
    if _is_file_env(job["env"]):
        raise UsageError(f"--rollout knowledge needs a registered environment with domain "
                         f"knowledge ({with_hook}), not a model file")
    try:
        registry._hook(job["env"], "knowledge", "domain-knowledge rollout")
    except ValueError as e:
        raise UsageError(f"--rollout: {e}")
    return True


def _check_belief(job: dict) -> None:
    """Validate ``belief`` (before any device is set up): ``exact`` needs an
    environment with an exact belief (model files always have one: their histogram)
    and a solver that plans from any belief."""
    belief = job.get("belief", "default")
    if belief not in _BELIEFS:
        raise UsageError(f"--belief must be one of {', '.join(_BELIEFS)}, got {belief!r}")
    if belief == "default":
        return
    if str(job["solver"]).lower() in _PARTICLE_SOLVERS:
        raise UsageError(f"--belief exact: {job['solver']} needs the particle belief (its next "
                         f"belief is a tree node's particles); use pouct, which plans from any "
                         f"belief")
    if _is_file_env(job["env"]):
        return
    from pomdpjax.envs import registry

    try:
        registry._hook(job["env"], "exact_belief", "exact belief")
    except ValueError as e:
        raise UsageError(f"--belief exact: {e}")


def _table(out: dict) -> str:
    settings = ", ".join(f"{k}={v}" for k, v in out.get("settings", {}).items())
    env = out["env"]
    if out.get("belief", "default") != "default":
        env += f" ({out['belief']} belief)"
    rows = [
        ("environment", env),
        ("solver", out["solver"] + (f" ({settings})" if settings else "")),
        ("episodes", f"{out['episodes']} on {out['devices']} device(s), "
                     f"{out['processes']} process(es)"),
        ("discounted return", f"{out['mean_discounted_return']:.4f} ± {out['stderr']:.4f} (s.e.)"),
        ("95% interval", f"[{out['ci95_low']:.4f}, {out['ci95_high']:.4f}]"),
        ("undiscounted return", f"{out['mean_return']:.4f}"),
        ("mean steps", f"{out['mean_steps']:.2f}"),
        ("planning time / step", _fmt_s(out["plan_s_per_step"]) + " (amortised over devices)"),
    ]
    if "sims_per_s" in out:
        rows.append(("simulations / s", f"{out['sims_per_s']:,.0f}"))
    if "tree_full_steps" in out:
        rows.append(("steps with full tree", f"{out['tree_full_steps']} of {out['total_steps']}"))
    rows += [
        ("env steps / s", f"{out['env_steps_per_s']:,.0f}"),
        ("compile s", f"{out['compile_s']:.2f}"), ("run s", f"{out['run_s']:.2f}"),
        ("wall s", f"{out['wall_s']:.2f}"),
    ]
    if out.get("resumed_episodes"):
        rows.append(("resumed episodes", f"{out['resumed_episodes']} (loaded from --out)"))
    if out.get("plot"):
        rows.append(("plot", out["plot"]))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _fmt_s(s: float) -> str:
    if s != s:
        return "n/a"
    if s >= 1:
        return f"{s:.2f} s"
    if s >= 1e-3:
        return f"{s * 1e3:.2f} ms"
    return f"{s * 1e6:.2f} µs"


def _offline_cli():
    """The ``solve`` subcommand's module, or ``None`` before it exists."""
    try:
        if importlib.util.find_spec(_OFFLINE_CLI) is None:
            return None
    except ModuleNotFoundError:
        return None
    return importlib.import_module(_OFFLINE_CLI)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pomdpjax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_eval(sub)
    offline = _offline_cli()
    if offline is not None:
        offline.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from pomdpjax.runtime import tune_allocator

    tune_allocator()        # a program's setting, not the library's (see pomdpjax.runtime)
    try:
        if args.command == "eval":
            return cmd_eval(args)
        if args.command == "solve":
            return int(_offline_cli().run(args) or 0)
        parser.error(f"unknown command {args.command}")
    except UsageError as e:
        print(f"pomdpjax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pomdpjax: interrupted; finished chunks are kept in --out (continue with --resume)",
              file=sys.stderr)
        return 130
    return 0
