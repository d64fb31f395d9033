"""The POMCPOW paper's problems: our solvers' mean discounted return beside the
published figures (JSON on stdout).

For each problem and solver (registry names; ``despot`` once registered), the
mean discounted return +- standard error over ``--episodes`` episodes of up to
``--max-steps`` steps, with either a per-step budget of ``--num-sims``
simulations (all episodes batched: ``pomdpjax.evaluate`` plans every episode of a
chunk in one call) or ``--time-per-step`` seconds of planning (the timed planner,
one episode at a time, as ``eval --time-per-step``). Each solver runs with the
settings the paper tuned for the problem
(:data:`pomdpjax.solvers.builtin.WIDENING_PAPER_SETTINGS`), over ``--set``
overrides. The agent's belief is a weighted particle filter of
``--belief-particles`` particles (every problem defines ``obs_log_prob``). With
``--leaf paper`` (the default) new leaves are valued as the paper's experiment
scripts do (:data:`LEAF_VALUES`: POMCPOW by the fully observable MDP's value on
Laser Tag, Sub Hunt and SimpleLightDark, PFT-DPW by rollouts of the MDP-greedy
policy, both by ToNextML rollouts on VDP Tag); ``--leaf rollout`` uses random
rollouts. The search depth defaults to the paper's per problem (:data:`PAPER_DEPTH`).
Each row records its ``leaf`` and ``settings``.

Published figures: the issue's, recomputed from the paper's result files
(Sunberg & Kochenderfer, ICAPS 2018, Table 1); ``ratio`` is ours over theirs and
``within_one_se`` whether ours is at least theirs minus one of their standard
errors.

Usage::

    python benchmarks/continuous.py --episodes 50 --num-sims 1000
    python benchmarks/continuous.py --problems simple-lightdark --solvers pomcpow,pft \\
        --time-per-step 1 --episodes 1000
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time

import jax

import pomdpjax as pj
from pomdpjax.beliefs.weighted import WeightedParticles

PROBLEMS = ("lasertag", "simple-lightdark", "subhunt", "vdptag")

#: (mean, standard error) of the paper's Table 1, per problem and solver name.
PUBLISHED = {
    "lasertag": {"pomcpow": (-10.32, 0.17), "despot": (-8.90, 0.19)},
    "simple-lightdark": {"pomcpow": (56.11, 0.56), "pft": (57.16, 0.47),
                         "pomcp": (61.06, 0.40)},
    "subhunt": {"pomcpow": (69.22, 1.26), "pft": (77.36, 1.11)},
    "vdptag": {"pomcpow": (29.34, 0.82), "pft": (27.24, 0.84)},
}


def paper_settings(solver: str, problem: str) -> dict:
    """The paper's tuned settings of ``solver`` on ``problem`` ({} when none)."""
    from pomdpjax.solvers.builtin import WIDENING_PAPER_SETTINGS

    return dict(WIDENING_PAPER_SETTINGS.get(solver, {}).get(problem, {}))


def simple_lightdark_value(model, iters: int = 300):
    """The fully observable MDP's value of every SimpleLightDark state by value
    iteration (its moves are deterministic), as a leaf value ``(state,
    steps_left) -> V[state]``: the paper's ``FOValue(ValueIterationSolver())``."""
    import jax.numpy as jnp

    r = int(model.radius)
    states = jnp.arange(-r, r + 2, dtype=jnp.int32)                 # r + 1: terminal
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    step = jax.vmap(jax.vmap(lambda s, a: model.step(jax.random.key(0), s, a), (None, 0)),
                    (0, None))(states, acts)
    nxt = jnp.clip(step.next_state + r, 0, 2 * r + 1)
    live = ~jnp.asarray(step.done, bool)
    term = jax.vmap(model.is_terminal)(states)
    v = jnp.zeros(states.shape, jnp.float32)
    for _ in range(iters):
        q = step.reward + model.discount * jnp.where(live, v[nxt], 0.0)
        v = jnp.where(term, 0.0, q.max(-1))
    return lambda s, steps_left: v[jnp.clip(jnp.asarray(s, jnp.int32) + r, 0, 2 * r + 1)]


def _lasertag_leaf(solver: str):
    def build(model) -> dict:
        from pomdpjax.envs import lasertag

        q = lasertag.mdp_q_values(model)
        if solver == "pomcpow":
            return {"leaf_value": lasertag.mdp_leaf(model, q)}
        return {"rollout_policy": lasertag.mdp_policy(model, q)}
    return build


def _subhunt_leaf(solver: str):
    def build(model) -> dict:
        from pomdpjax.envs import subhunt

        q = subhunt.mdp_q_values(model)
        if solver == "pomcpow":
            return {"leaf_value": subhunt.mdp_leaf(model, q)}
        return {"rollout_policy": subhunt.mdp_policy(model, q)}
    return build


def _vdptag_leaf(model) -> dict:
    from pomdpjax.envs.vdptag import to_next_ml

    return {"rollout_policy": to_next_ml(model)}


#: The leaf estimators of the paper's experiment scripts, by problem and solver:
#: ``(label, model -> settings)``. POMCPOW's ``estimate_value=FOValue(...)`` is the
#: MDP value (``leaf_value``); PFT-DPW's ``RolloutEstimator(QMDP)`` is a rollout of
#: the MDP-greedy policy; VDP Tag's ``FORollout(ToNextML)`` a ToNextML rollout.
LEAF_VALUES = {
    "simple-lightdark": {s: ("mdp-value", lambda m: {"leaf_value": simple_lightdark_value(m)})
                         for s in ("pomcpow", "pft")},
    "lasertag": {"pomcpow": ("mdp-value", _lasertag_leaf("pomcpow")),
                 "pft": ("mdp-greedy-rollout", _lasertag_leaf("pft"))},
    "subhunt": {"pomcpow": ("mdp-value", _subhunt_leaf("pomcpow")),
                "pft": ("mdp-greedy-rollout", _subhunt_leaf("pft"))},
    "vdptag": {s: ("to-next-ml-rollout", _vdptag_leaf) for s in ("pomcpow", "pft")},
}

#: The paper's search depth per problem (its scripts' ``max_depth``); 20 elsewhere.
PAPER_DEPTH = {"lasertag": 90, "simple-lightdark": 20, "subhunt": 20, "vdptag": 10}


def _belief_factory(model, n: int):
    return lambda key: WeightedParticles.from_model(key, model, n)


def run_one(problem: str, solver: str, args: argparse.Namespace, extra: dict) -> dict:
    """One (problem, solver) row."""
    model = pj.make(problem)
    depth = args.max_depth if args.max_depth is not None else PAPER_DEPTH.get(problem, 20)
    settings = {**paper_settings(solver, problem), "max_depth": depth, **extra}
    leaf = "random-rollout"
    if args.leaf == "paper" and solver in LEAF_VALUES.get(problem, {}):
        leaf, build = LEAF_VALUES[problem][solver]
        settings.update(build(model))
    elif args.leaf == "rollout" and solver in ("pomcpow", "pft"):
        settings["leaf"] = "rollout"          # not the registry's default paper leaf
    key = jax.random.key(args.seed)
    belief0 = _belief_factory(model, args.belief_particles)
    t0 = time.perf_counter()
    if args.time_per_step is not None:
        from pomdpjax.realtime import evaluate_by_time
        from pomdpjax.solvers import registry

        spec = registry.solver_spec(solver)
        settings.setdefault("num_sims", 50_000)
        planner = spec.timed(model, spec.config(settings), args.time_per_step)
        res = evaluate_by_time(key, model, model, belief0, planner, args.episodes,
                               args.max_steps, warn=False)
    else:
        settings["num_sims"] = args.num_sims
        planner = pj.make_solver(solver, model, settings)
        res = pj.evaluate(key, model, model, belief0, planner, args.episodes, args.max_steps,
                          chunk_size=args.chunk_size)
    s = res.summary
    mean, se = float(s["mean_discounted_return"]), float(s["stderr"])
    row = {"problem": problem, "solver": solver, "episodes": args.episodes,
           "max_steps": args.max_steps, "mean": mean, "stderr": se,
           "budget": ({"time_per_step_s": args.time_per_step} if args.time_per_step is not None
                      else {"num_sims": args.num_sims}),
           "settings": {k: v for k, v in settings.items() if not callable(v)}, "leaf": leaf,
           "mean_sims_per_step": float(s.get("mean_num_sims", float("nan"))),
           "tree_full_steps": int(s.get("tree_full_steps", 0)),
           "wall_s": time.perf_counter() - t0}
    pub = PUBLISHED.get(problem, {}).get(solver)
    if pub is not None:
        row.update(published_mean=pub[0], published_stderr=pub[1],
                   ratio=mean / pub[0] if pub[0] else math.nan,
                   within_one_se=bool(mean >= pub[0] - pub[1]))
    return row


def _overrides(items: list[str]) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise SystemExit(f"--set takes NAME=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k] = v
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problems", default=",".join(PROBLEMS))
    p.add_argument("--solvers", default="pomcpow,pft")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--max-depth", type=int, default=None,
                   help="search depth (tree + rollout); default the paper's per problem "
                        "(PAPER_DEPTH: Laser Tag 90, Sub Hunt 20, VDP Tag 10, else 20)")
    p.add_argument("--leaf", choices=("paper", "rollout"), default="paper",
                   help="leaf estimators: the paper's per problem and solver (LEAF_VALUES: "
                        "MDP values, MDP-greedy or ToNextML rollouts), or random rollouts")
    p.add_argument("--num-sims", type=int, default=1000, help="simulations per step")
    p.add_argument("--time-per-step", type=float, default=None,
                   help="plan each step for this many seconds instead (one episode at a time)")
    p.add_argument("--belief-particles", type=int, default=1000)
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a solver setting over the paper's (repeatable)")
    args = p.parse_args(argv)
    for name in ("episodes", "max_steps", "max_depth", "num_sims", "belief_particles"):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be positive")
    if args.time_per_step is not None and not args.time_per_step > 0:
        p.error("--time-per-step must be positive")
    extra = _overrides(args.set)
    rows = []
    for problem in args.problems.split(","):
        for solver in args.solvers.split(","):
            rows.append(run_one(problem.strip(), solver.strip(), args, extra))
            print(json.dumps(rows[-1]), file=sys.stderr)
    best = {}
    for r in rows:
        if r["problem"] not in best or r["mean"] > best[r["problem"]]["mean"]:
            best[r["problem"]] = r
    summary = {pr: {"best_solver": r["solver"], "best_mean": r["mean"],
                    "best_published": max(m for m, _ in PUBLISHED.get(pr, {"": (math.nan, 0)})
                                          .values()),
                    } for pr, r in best.items()}
    for pr, v in summary.items():
        v["at_or_above_best_published"] = bool(v["best_mean"] >= v["best_published"])
    json.dump({"benchmark": "continuous", "device": jax.devices()[0].platform, "rows": rows,
               "summary": summary}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
