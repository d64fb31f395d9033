"""Gradient planning through the Gaussian belief on LightDark against PO-UCT.

Simulated mean discounted return (with its standard error) and success rate (the
episode's STOP inside the goal radius, read from its rewards) over ``--episodes``
seeds of the true LightDark environment for:

* ``open_loop_fixed``: the optimised open-loop plan, executed unchanged;
* ``open_loop_receding``: the same plan, replanned from the current belief at
  every step (``--replan-steps`` Adam steps, warm-started);
* ``feedback``: the trained belief-feedback policy;
* ``pouct_random`` / ``pouct_goal``: PO-UCT (``--pouct-sims`` simulations, depth
  ``--pouct-depth``) on the discrete-action LightDark with the same noise, goal
  and reward parameters and the same Gaussian (EKF) belief, with uniform random
  rollouts and with a rollout that walks to the goal and stops there.

Compile and run times are reported apart (``evaluate``'s own, and the AOT
compile of the plan's optimisation and of the policy's training).

    .venv/bin/python benchmarks/gradient_planning.py --out benchmarks/results/gradient.json
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import emit, machine_info  # noqa: E402


def _timed_aot(fn, args, static):
    """(result, compile_s, run_s) of a jitted function whose trailing arguments
    ``static`` are static, compiled ahead of time."""
    import jax

    t0 = time.perf_counter()
    compiled = fn.lower(*args, *static).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, t1 - t0, time.perf_counter() - t1


def _run(key, env, agent, belief, planner, episodes, max_steps, success_from_rewards):
    """evaluate's summary figures plus the success rate."""
    import jax
    import numpy as np
    import pomdpjax as pj
    from pomdpjax.simulate import episode_keys

    res = pj.evaluate(key, env, agent, belief, planner, num_episodes=episodes, max_steps=max_steps)
    s = res.summary
    out = {k: float(s[k]) for k in ("mean_discounted_return", "stderr", "ci95_low", "ci95_high",
                                    "compile_s", "run_s")}
    out["mean_steps"] = float(np.mean(res.steps))
    if success_from_rewards:   # continuous moves: the STOP reward is the only positive one
        run = jax.jit(jax.vmap(lambda k: pj.run_episode(k, env, agent, belief, planner, max_steps)))
        ep = run(episode_keys(key, 0, episodes))
        success = np.any(np.asarray(ep.rewards) > 0, axis=1)
        out["max_abs_return_diff_run_episode"] = float(
            np.max(np.abs(np.asarray(ep.discounted_return) - res.discounted_returns)))
    else:                      # discrete moves cost exactly step_cost = 1 each
        moves = np.asarray(res.steps) - 1
        success = np.asarray(res.terminated) & (np.asarray(res.returns) + moves > 0)
    out["success_rate"] = float(np.mean(success))
    out["success_stderr"] = float(np.std(success) / np.sqrt(episodes))
    return out


def _goal_rollout(model):
    import jax.numpy as jnp
    from pomdpjax.envs.lightdark import EAST, NORTH, SOUTH, STOP, WEST

    def policy(key, s):
        d = model.goal - s[:2]
        a = jnp.where(jnp.abs(d[0]) >= jnp.abs(d[1]), jnp.where(d[0] > 0, EAST, WEST),
                      jnp.where(d[1] > 0, NORTH, SOUTH))
        return jnp.where(jnp.sum(d * d) <= model.goal_radius ** 2, STOP, a).astype(jnp.int32)

    return policy


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--replan-steps", type=int, default=10)
    ap.add_argument("--pouct-sims", type=int, default=1000)
    ap.add_argument("--pouct-depth", type=int, default=20)
    ap.add_argument("--pouct-max-steps", type=int, default=30)
    ap.add_argument("--skip-pouct-goal", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import dataclasses
    import jax
    import pomdpjax as pj
    from pomdpjax.envs.lightdark import gaussian_belief, make_lightdark
    from pomdpjax.solvers import gradient as gp

    model = make_lightdark(continuous=True)
    b0 = gaussian_belief(model)
    cfg = gp.GradientPlanConfig(replan_steps=args.replan_steps)
    key = jax.random.key(args.seed)
    out = {"machine": machine_info(), "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
           "episodes": args.episodes, "config": dataclasses.asdict(cfg), "results": {}}
    mean, cov = b0.mean, b0.cov
    theta0 = gp._straight_params(model, mean, cfg.horizon)
    (moves, costs), c_s, r_s = _timed_aot(gp._optimize, (model, mean, cov, theta0),
                                           (cfg, cfg.num_steps))
    ms, _ = gp.ml_belief_rollout(model, mean, cov, moves)
    out["plan"] = {"compile_s": c_s, "run_s": r_s, "cost_initial": float(costs[0]),
                   "cost_final": float(costs[-1]), "max_mean_x": float(ms[:, 0].max())}
    (params, losses), c_s, r_s = _timed_aot(gp._train, (jax.random.key(args.seed + 1), model, b0),
                                            (cfg,))
    out["policy_training"] = {"compile_s": c_s, "run_s": r_s, "loss_first": float(losses[0]),
                              "loss_last_10_mean": float(losses[-10:].mean())}
    max_steps = cfg.horizon + 2
    fixed = dataclasses.replace(cfg, replan_steps=0)
    runs = {"open_loop_fixed": gp.open_loop_planner(fixed, moves),
            "open_loop_receding": gp.open_loop_planner(cfg, moves),
            "feedback": gp.feedback_planner(params, cfg)}
    for name, planner in runs.items():
        out["results"][name] = _run(key, model, model, b0, planner, args.episodes, max_steps, True)
        print(name, out["results"][name], file=sys.stderr)
    discrete = make_lightdark()
    rollouts = {"pouct_random": None, "pouct_goal": _goal_rollout(discrete)}
    if args.skip_pouct_goal:
        rollouts.pop("pouct_goal")
    for name, rollout in rollouts.items():
        planner = pj.make_solver("pouct", discrete, {"num_sims": args.pouct_sims,
                                                     "max_depth": args.pouct_depth,
                                                     "rollout_policy": rollout})
        r = _run(key, discrete, discrete, gaussian_belief(discrete), planner, args.episodes,
                 args.pouct_max_steps, False)
        r.update(num_sims=args.pouct_sims, max_depth=args.pouct_depth,
                 max_steps=args.pouct_max_steps)
        out["results"][name] = r
        print(name, r, file=sys.stderr)
    emit(out, args.out)
    return out


if __name__ == "__main__":
    main()
