"""``python -m pomdpjax eval ...``: the main job.

Evaluates a solver over many seeds on a registered environment, a ``.pomdp`` /
``.pomdpx`` file or a user's ``module:factory``: chunks of episodes sharded over
every local device (one per CPU core), optionally split over ``jax.distributed``
processes, written to ``--out`` as they finish and resumable with ``--resume``. It
shows a progress bar on stderr and a summary table at the end, or with ``--json``
one JSON object with at least ``env``, ``solver``, ``episodes``,
``mean_discounted_return``, ``stderr``, ``mean_steps``, ``env_steps_per_s``,
``compile_s`` and ``wall_s``. This contract is stable; solvers add fields
(``sims_per_s``, ``plan_s_per_step``, ``tree_full_steps``).

Solver settings are flags generated from the solver registry (``--list`` prints
every solver's settings with their defaults); a setting the chosen solver does not
take is an error. Bad input (unknown names, non-positive counts, missing files, an
unreachable coordinator) prints one line to stderr and exits with status 2.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Any

from pomdpjax.cli.common import (UsageError, add_setting_flags, check_env_name, given_settings,
                                 int_arg, is_file_env, is_import_path, load_model,
                                 positive_float, solver_config, use_compilation_cache)

__all__ = ["add_parser", "run", "load_config", "load_env"]

_ROLLOUTS = ("random", "knowledge")
_BELIEFS = ("default", "exact")
_DEFAULTS = {"env": "tiger", "solver": "random", "episodes": 1000, "max_steps": 100, "seed": 0,
             "belief": "default", "rollout": "random"}
_CONFIG_KEYS = {"env", "solver", "episodes", "max_steps", "seed", "chunk_size", "devices",
                "cores", "settings", "out", "belief", "rollout", "time_per_step"}
#: With --time-per-step and no --num-sims, the cap on one step's simulations (it also
#: sizes the tree: 200,001 nodes).
_TIMED_MAX_SIMS = 200_000
_JOB_FLAGS = ("env", "solver", "episodes", "max_steps", "seed", "chunk_size", "devices", "cores",
              "out", "belief", "rollout", "time_per_step")


def load_env(name: str) -> tuple[Any, Any]:
    """``(model, belief_factory)`` for a registry name, a model file path or a
    ``module:factory`` import path.

    ``belief_factory(key, model) -> belief``: the registry's default belief, an exact
    :class:`pomdpjax.beliefs.Histogram` for model files, and for a user's factory
    the belief it returned (a belief, or a function of ``(key, model)``) or else a
    histogram when the model is enumerable and 1,000 particles otherwise.
    """
    model, belief = load_model(name)
    if belief is not None:
        return model, (belief if callable(belief) and not hasattr(belief, "update")
                       else lambda key, m: belief)
    if is_file_env(name) or is_import_path(name):
        return model, _generic_belief
    from pomdpjax import envs

    return model, lambda key, m: envs.make_belief(name, key, m)


def _generic_belief(key, model):
    """A histogram over an enumerable model's states, else 1,000 particles."""
    from pomdpjax.beliefs import Histogram, Particles

    try:
        return Histogram.from_model(model)
    except NotImplementedError:
        return Particles.from_model(key, model, 1000)


def load_config(path: str) -> dict:
    """Read an ``eval`` configuration file (TOML).

    Keys (all optional): ``env``, ``belief``, ``rollout``, ``episodes``,
    ``max_steps``, ``seed``, ``chunk_size``, ``devices``, ``cores``, ``out``,
    ``time_per_step``; ``solver`` either a name or a table with ``name`` and the
    solver's settings; ``settings`` a table of solver settings::

        env = "rocksample-7-8"
        episodes = 300
        [solver]
        name = "pomcp"
        num_sims = 100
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
    _check_config_types(cfg, path)
    cfg["settings"] = settings
    return cfg


def _check_config_types(cfg: dict, path: str) -> None:
    for k in ("episodes", "max_steps", "chunk_size", "devices", "cores"):
        if k in cfg and (not isinstance(cfg[k], int) or isinstance(cfg[k], bool) or cfg[k] <= 0):
            raise UsageError(f"--config: {k} must be a positive integer, got {cfg[k]!r} in {path}")
    if "seed" in cfg and (not isinstance(cfg["seed"], int) or isinstance(cfg["seed"], bool)):
        raise UsageError(f"--config: seed must be an integer, got {cfg['seed']!r} in {path}")
    if "time_per_step" in cfg and not (isinstance(cfg["time_per_step"], (int, float))
                                       and cfg["time_per_step"] > 0):
        raise UsageError(f"--config: time_per_step must be a positive number of seconds, got "
                         f"{cfg['time_per_step']!r} in {path}")
    for k in ("env", "solver", "out", "belief", "rollout"):
        if k in cfg and not isinstance(cfg[k], str):
            raise UsageError(f"--config: {k} must be a string, got {cfg[k]!r} in {path}")


def _online_specs() -> list:
    from pomdpjax import solvers

    return [solvers.solver_spec(n) for n in solvers.list_solvers()]


def add_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``eval`` to ``sub`` (from ``ArgumentParser.add_subparsers``)."""
    p = sub.add_parser("eval", help="evaluate a solver over many seeds (the main job)",
                       description="Evaluate a solver over many seeds: sharded over the local "
                                   "devices, optionally over processes, resumable.",
                       allow_abbrev=False)
    _add_problem_flags(p.add_argument_group("problem"))
    s = p.add_argument_group("solver settings (see --list for each solver's own)")
    p.set_defaults(setting_names=add_setting_flags(s, _online_specs(), skip=("seed",)))
    s.add_argument("--rollout", default=None, choices=_ROLLOUTS,
                   help="tree search and PO-rollout: uniform over legal actions (random, the "
                        "default) or the environment's domain knowledge (knowledge: "
                        "RockSample's preferred actions, Tag's chase)")
    s.add_argument("--time-per-step", type=positive_float("--time-per-step"), default=None,
                   metavar="S", help="pouct / pomcp: plan each step for S seconds of wall "
                                     "time, one episode at a time, with a fresh tree per "
                                     "step; --num-sims then caps a step's simulations "
                                     "(default 200000)")
    _add_execution_flags(p.add_argument_group("execution"))
    _add_output_flags(p.add_argument_group("output"))
    p.set_defaults(func=run)
    return p


def _add_problem_flags(g: Any) -> None:
    g.add_argument("--env", default=None,
                   help="registry name, .pomdp/.pomdpx file, or module:function returning a "
                        "model or a (model, belief) pair (default tiger)")
    g.add_argument("--solver", default=None, help="solver name (see --list; default random)")
    g.add_argument("--config", default=None, help="TOML file with env, solver and settings "
                                                  "(command-line flags override it)")
    g.add_argument("--belief", default=None, choices=_BELIEFS,
                   help="the agent's initial belief: the environment's default (particles "
                        "for RockSample and Tag) or its exact belief (exact: Bayes' rule in "
                        "closed form), for solvers that plan from any belief (default: default)")
    g.add_argument("--episodes", type=int_arg("--episodes"), default=None,
                   help="number of episodes (default 1000)")
    g.add_argument("--max-steps", type=int_arg("--max-steps"), default=None,
                   help="steps per episode at most (default 100)")
    g.add_argument("--seed", type=int, default=None, help="base seed (default 0)")


def _add_execution_flags(r: Any) -> None:
    r.add_argument("--chunk-size", type=int_arg("--chunk-size"), default=None,
                   help="episodes per chunk: the unit compiled, written and resumed (default: "
                        "from the number of episodes and devices)")
    r.add_argument("--devices", type=int_arg("--devices"), default=None,
                   help="local devices to shard over (default: one per CPU core)")
    r.add_argument("--cores", type=int_arg("--cores"), default=None,
                   help="run on this many of the machine's cores (default: all); with "
                        "one device per core, the default --devices follows")
    r.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache")
    r.add_argument("--cache-dir", default=None,
                   help="compilation cache directory (default $POMDPJAX_CACHE_DIR or "
                        "~/.cache/pomdpjax/jax)")
    r.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="jax.distributed coordinator (process 0 serves it)")
    r.add_argument("--num-processes", type=int_arg("--num-processes"), default=None)
    r.add_argument("--process-id", type=int_arg("--process-id", 0), default=None)
    r.add_argument("--coordinator-timeout", type=float, default=60.0,
                   help="seconds to wait for the coordinator and the other processes "
                        "(default 60)")


def _add_output_flags(o: Any) -> None:
    o.add_argument("--out", default=None, metavar="DIR",
                   help="write chunks, episodes.jsonl and summary.json here")
    o.add_argument("--resume", action="store_true", help="continue the run in --out")
    o.add_argument("--plot", nargs="?", const="", default=None, metavar="FILE",
                   help="save a figure of the returns (default DIR/returns.png or returns.png)")
    o.add_argument("--json", action="store_true", help="print one JSON object")
    o.add_argument("--quiet", action="store_true", help="no progress bar")
    o.add_argument("--list", action="store_true",
                   help="list environments, and solvers with their settings and defaults")


def merge(args: argparse.Namespace) -> dict:
    """The job: command-line flags over ``--config`` over the defaults; the solver
    settings checked against the solver's declaration (``job["config"]``)."""
    cfg = load_config(args.config) if args.config else {"settings": {}}
    job = dict(_DEFAULTS)
    job.update({k: v for k, v in cfg.items() if k != "settings"})
    for k in _JOB_FLAGS:
        v = getattr(args, k, None)
        if v is not None:
            job[k] = v
    for k in ("chunk_size", "devices", "cores", "out", "time_per_step"):
        job.setdefault(k, None)
    from_flags = given_settings(args, args.setting_names)
    settings = {**cfg["settings"], **from_flags}
    _check_solver_name(job["solver"])
    source = (lambda n: f"--{n.replace('_', '-')}" if n in from_flags  # noqa: E731
              else f"--config: setting {n!r}")
    job["config"] = solver_config(job["solver"], settings, source)
    job["settings"] = settings
    return job


def _check_solver_name(name: str) -> None:
    from pomdpjax import solvers

    try:
        solvers.solver_spec(name)
    except ValueError as e:
        raise UsageError(f"--solver: {e}")


def _process_group(args: argparse.Namespace) -> tuple[str, int, int] | None:
    given = [args.coordinator is not None, args.num_processes is not None,
             args.process_id is not None]
    if not any(given):
        return None
    if not all(given):
        raise UsageError("--coordinator, --num-processes and --process-id go together")
    if args.process_id >= args.num_processes:
        raise UsageError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
    from pomdpjax._distributed import split_address

    try:
        split_address(args.coordinator)
    except ValueError as e:
        raise UsageError(f"--{e}")
    return args.coordinator, args.num_processes, args.process_id


def print_list() -> None:
    """``eval --list``: the environments and every solver's settings table."""
    from pomdpjax import envs, solvers

    print("environments:", ", ".join(envs.list_envs()))
    print("  (or a .pomdp / .pomdpx file, or module:function returning a model)")
    print("\nsolvers and their settings (name, default, valid values):\n")
    print(solvers.describe_solvers())


def run(args: argparse.Namespace) -> int:
    """Execute ``eval``; returns the exit status."""
    t_start = time.perf_counter()
    from pomdpjax import _distributed, runtime

    if args.list:
        print_list()
        return 0
    job = merge(args)
    check_env_name(job["env"])
    check_job(job)
    dist = _process_group(args)
    if args.resume and not job["out"]:
        raise UsageError("--resume needs --out DIR (the run to continue)")
    if args.coordinator_timeout <= 0:
        raise UsageError(f"--coordinator-timeout must be positive, got {args.coordinator_timeout}")

    # Cores, devices and processes must be set up before JAX creates its backend.
    if job["cores"] is not None:
        runtime.use_cores(job["cores"])
    runtime.configure_host_devices(job["devices"])
    saved_stdout = None
    if dist is not None:
        # The collectives library (Gloo) logs on the stdout file descriptor: send
        # fd 1 to stderr for the run, so that stdout holds only the result.
        sys.stdout.flush()
        saved_stdout = os.dup(1)
        os.dup2(2, 1)
        try:
            _distributed.init_distributed(*dist, timeout_s=args.coordinator_timeout)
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


def check_job(job: dict) -> None:
    """What the solver's registry entry says it needs, checked before any device is
    set up: ``rollout``, ``belief`` and ``time_per_step``."""
    from pomdpjax import solvers

    spec = solvers.solver_spec(job["solver"])
    if job["rollout"] not in _ROLLOUTS:
        raise UsageError(f"--rollout must be one of {', '.join(_ROLLOUTS)}, got {job['rollout']!r}")
    if job["rollout"] == "knowledge":
        _check_knowledge(job, spec)
    if job["time_per_step"] is not None:
        _check_timed(job, spec)
    _check_belief(job, spec)


def _check_timed(job: dict, spec: Any) -> None:
    if spec.timed is None:
        raise UsageError(f"--time-per-step applies to the tree-search solvers "
                         f"({', '.join(_names(lambda s: s.timed is not None))}), not "
                         f"{job['solver']!r}")
    if job["settings"].get("reuse_tree"):
        raise UsageError("--time-per-step searches a fresh tree per step: drop --reuse-tree")
    if job["out"] is not None:
        raise UsageError("--time-per-step runs one episode at a time without --out files: "
                         "drop --out")


def _names(pred) -> list[str]:
    """Registered solvers for which ``pred(spec)`` holds, in registration order."""
    from pomdpjax.solvers import registry

    return [s.name for s in registry._SOLVERS.values() if pred(s)]


def _check_knowledge(job: dict, spec: Any) -> None:
    if not spec.rollout:
        raise UsageError(f"--rollout applies to the tree-search solvers "
                         f"({', '.join(_names(lambda s: s.rollout))}), not {job['solver']!r}")
    from pomdpjax.envs import registry

    with_hook = ", ".join(registry.list_knowledge_envs())
    if is_file_env(job["env"]) or is_import_path(job["env"]):
        raise UsageError(f"--rollout knowledge needs a registered environment with domain "
                         f"knowledge ({with_hook}), not {job['env']!r}")
    try:
        registry._hook(job["env"], "knowledge", "domain-knowledge rollout")
    except ValueError as e:
        raise UsageError(f"--rollout: {e}")


def _check_belief(job: dict, spec: Any) -> None:
    """``exact`` needs an environment with an exact belief (model files always have
    one: their histogram) and a solver that plans from any belief."""
    belief = job.get("belief", "default")
    if belief not in _BELIEFS:
        raise UsageError(f"--belief must be one of {', '.join(_BELIEFS)}, got {belief!r}")
    if belief == "default":
        return
    if spec.particle_belief:
        raise UsageError(f"--belief exact: {job['solver']} needs the particle belief (its next "
                         f"belief is a tree node's particles); use pouct, which plans from any "
                         f"belief")
    if is_file_env(job["env"]) or is_import_path(job["env"]):
        return
    from pomdpjax.envs import registry

    try:
        registry._hook(job["env"], "exact_belief", "exact belief")
    except ValueError as e:
        raise UsageError(f"--belief exact: {e}")


def agent_and_config(job: dict, model: Any) -> tuple[Any, Any]:
    """The agent's model and the solver config: the environment's own model (or,
    for a registry name with an agent hook, :func:`pomdpjax.envs.make_agent`'s), or
    with ``rollout = "knowledge"`` the agent model and rollout policy of the
    environment's domain-knowledge hook (:func:`pomdpjax.envs.make_knowledge`)."""
    from pomdpjax import envs

    if job["rollout"] != "knowledge":
        if is_file_env(job["env"]) or is_import_path(job["env"]):
            return model, job["config"]
        return envs.make_agent(job["env"], model), job["config"]

    agent, policy = envs.make_knowledge(job["env"], model)
    return agent, dataclasses.replace(job["config"], rollout_policy=policy)


def _build(job: dict) -> tuple[Any, Any, Any, Any]:
    """``(env_model, agent_model, belief0, planner)`` of the job; a solver that cannot
    run on the model is a :class:`UsageError`."""
    from pomdpjax import solvers

    model, belief_factory = load_env(job["env"])
    if job["belief"] == "exact" and not (is_file_env(job["env"]) or is_import_path(job["env"])):
        from pomdpjax import envs

        belief_factory = lambda key, m: envs.make_exact_belief(job["env"], m)   # noqa: E731
    elif job["belief"] == "exact":
        belief_factory = _generic_belief
    agent, cfg = agent_and_config(job, model)
    spec = solvers.solver_spec(job["solver"])
    try:
        planner = spec.factory(agent, cfg)
    except (NotImplementedError, TypeError, ValueError) as e:
        raise UsageError(f"--solver {job['solver']} cannot run on --env {job['env']}: "
                         f"{str(e).splitlines()[0] if str(e) else type(e).__name__}")
    if job["time_per_step"] is not None:
        if "num_sims" not in job["settings"]:           # the clock, not a count, ends a step
            cfg = dataclasses.replace(cfg, num_sims=_TIMED_MAX_SIMS)
        planner = spec.timed(agent, cfg, job["time_per_step"])
    return model, agent, (lambda k: belief_factory(k, agent)), planner


def _eval_job(args: argparse.Namespace, job: dict, t_start: float) -> str | None:
    """Run the job; returns the text for stdout (``None`` on processes other than 0)."""
    from pomdpjax import batch
    from pomdpjax._store import RunDirError
    from pomdpjax.runtime import DEVICE_FLAG

    if not args.no_cache:
        use_compilation_cache(args.cache_dir)
    import jax

    model, agent, belief0, planner = _build(job)
    settings = dict(job["settings"])
    if job["rollout"] != "random":
        settings["rollout"] = job["rollout"]
    if job["time_per_step"] is not None:
        settings["time_per_step"] = job["time_per_step"]
    meta = {"env": job["env"], "solver": job["solver"], "settings": settings}
    if job["belief"] != "default":
        meta["belief"] = job["belief"]
    try:
        if job["time_per_step"] is not None:
            from pomdpjax.realtime import evaluate_by_time

            res = evaluate_by_time(jax.random.key(job["seed"]), model, agent, belief0, planner,
                                   job["episodes"], job["max_steps"], warn=False)
        else:
            res = batch.run_batch(jax.random.key(job["seed"]), model, agent, belief0, planner,
                                  job["episodes"], job["max_steps"],
                                  chunk_size=job["chunk_size"], devices=job["devices"],
                                  out_dir=job["out"], resume=args.resume, meta=meta,
                                  progress=not args.quiet, warn=False)
    except RunDirError as e:
        raise UsageError(f"--out: {e}")
    except TypeError as e:  # raised while tracing: the solver cannot use this model/belief
        raise UsageError(f"--solver {job['solver']} cannot run on --env {job['env']}: "
                         f"{str(e).splitlines()[0]}")
    except ValueError as e:
        if "devices must be" in str(e):
            raise UsageError(f"--devices: {e} (set XLA_FLAGS={DEVICE_FLAG}=N for more)")
        raise
    out = {"env": job["env"], "solver": job["solver"], "belief": job["belief"], "seed": job["seed"],
           "max_steps": job["max_steps"], "settings": settings, **res.summary,
           "wall_s": time.perf_counter() - t_start}
    return _report(args, job, out, res)


def _report(args: argparse.Namespace, job: dict, out: dict, res: Any) -> str | None:
    """Warnings on stderr, the summary file and plot; the text for stdout."""
    import jax

    from pomdpjax._report import plot_returns
    from pomdpjax._store import write_summary

    if out.get("tree_full_steps", 0) > 0:
        print(f"pomdpjax: warning: the search tree was full on {out['tree_full_steps']} of "
              f"{out['total_steps']} steps; some simulations' new nodes were not stored (raise "
              f"--max-nodes or --max-obs, or lower --num-sims)", file=sys.stderr)
    if out.get("belief_depleted_steps", 0) > 0:
        print(f"pomdpjax: warning: the particle belief was depleted on "
              f"{out['belief_depleted_steps']} of {out['total_steps']} steps (no particle matched "
              f"the observation)", file=sys.stderr)
    if out.get("invalid_action_steps", 0) > 0:
        print(f"pomdpjax: warning: the planner chose an action outside the action space on "
              f"{out['invalid_action_steps']} of {out['total_steps']} steps (clipped into it)",
              file=sys.stderr)
    pid = jax.process_index()
    if pid != 0:
        print(f"process {pid}: done; results gathered by process 0", file=sys.stderr)
        return None
    if job["out"]:
        write_summary(job["out"], out)
    if args.plot is not None:
        path = args.plot or (os.path.join(job["out"], "returns.png") if job["out"] else "returns.png")
        try:
            plot_returns(path, res.discounted_returns,
                               title=f"{job['env']} / {job['solver']}: {res.summary['episodes']} episodes")
        except ImportError:
            raise UsageError("--plot needs matplotlib (pip install 'pomdpjax[plot]')")
        out["plot"] = str(path)
    return json.dumps(out) if args.json else _table(out)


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
    for key, label in (("tree_full_steps", "steps with full tree"),
                       ("belief_depleted_steps", "steps with depleted belief"),
                       ("invalid_action_steps", "steps with invalid action")):
        if key in out and (key == "tree_full_steps" or out[key] > 0):
            rows.append((label, f"{out[key]} of {out['total_steps']}"))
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


