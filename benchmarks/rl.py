"""Recurrent PPO and the gymnax-style API (pomdpjax.rl): speeds and training runs.

Sections (prints one JSON object; ``--out`` writes it too):

* ``train-speed``: environment steps per second of the whole jitted PPO loop on
  Tiger (compile time apart: ``lower().compile()``; run time of the compiled loop),
  and the wall time of a cold process that imports, trains once and exits.
* ``step``: raw ``jit(vmap(step))`` throughput at ``--batch`` inside one
  ``lax.scan`` of ``--steps`` random actions: the native ``model.step`` against
  ``GymEnv.step`` and ``AutoReset(GymEnv).step``, for Tiger and RockSample(7,8),
  with the ratios (best of ``--repeats`` runs, compile apart).
* ``--task tiger|rocksample``: a training run with the task's preset config, the
  learned policy evaluated with ``pomdpjax.evaluate`` over ``--episodes`` seeds
  (100 steps), and for RockSample POMCP (registry settings, ``--pomcp-sims``) over
  the same episodes. ``--save`` writes the params, ``--curve`` the learning curve
  (npz), ``--plot`` a PNG of it.

    .venv/bin/python benchmarks/rl.py [--sections train-speed,step] [--out FILE]
    .venv/bin/python benchmarks/rl.py --task tiger --episodes 1000 --save /tmp/tiger.npz
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import pomdpjax as pj

pj.runtime.xla_cpu_defaults()   # the process settings the command line uses

from _machine import emit, machine_info  # noqa: E402
from pomdpjax import rl  # noqa: E402
from pomdpjax.solvers import ppo  # noqa: E402
from pomdpjax.solvers.ppo import loop  # noqa: E402

PRESETS = {
    "tiger": ("tiger", dict(total_steps=2_000_000, num_envs=256, num_steps=32, ent_coef=0.003)),
    "rocksample": ("rocksample-7-8", dict(total_steps=1_000_000, num_envs=256, num_steps=32)),
}
SPEED_CFG = dict(total_steps=256 * 32 * 20, num_envs=256, num_steps=32)


def _compiled_train(env, cfg: ppo.PPOConfig):
    """``(compiled, args, compile_s)`` of the jitted loop for ``env`` (a GymEnv)."""
    wrapped = loop._wrapped(env, cfg.max_episode_steps)
    params = wrapped.default_params
    gamma = float(params.discount if cfg.gamma is None else cfg.gamma)
    t0 = time.perf_counter()
    compiled = loop._train.lower(jax.random.key(0), params, loop._Static(wrapped), cfg,
                                 gamma).compile()
    return compiled, params, time.perf_counter() - t0


def train_speed(repeats: int) -> dict:
    cfg = ppo.PPOConfig(**SPEED_CFG)
    compiled, params, compile_s = _compiled_train(rl.make("tiger"), cfg)
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.key(i), params))
        best = min(best, time.perf_counter() - t0)
    t0 = time.perf_counter()
    code = ("import jax, pomdpjax as pj; pj.runtime.xla_cpu_defaults(); from pomdpjax import rl; "
            "from pomdpjax.solvers import ppo; "
            f"p, m = ppo.train(jax.random.key(0), rl.make('tiger'), ppo.PPOConfig(**{SPEED_CFG!r}))")
    subprocess.run([sys.executable, "-c", code], check=True)
    cold = time.perf_counter() - t0
    steps = cfg.num_updates * cfg.num_envs * cfg.num_steps
    return {"env": "tiger", "config": SPEED_CFG, "env_steps": steps, "compile_s": compile_s,
            "run_s": best, "env_steps_per_s": steps / best, "cold_process_s": cold}


def _scan_steps(step_fn, init_fn, batch: int, steps: int, num_actions: int):
    def run(key):
        k0, k1 = jax.random.split(key)
        s = jax.vmap(init_fn)(jax.random.split(k0, batch))

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (batch,), 0, num_actions, dtype=jnp.int32)
            s, r = jax.vmap(step_fn)(jax.random.split(ks, batch), s, a)
            return s, r.sum()

        return jax.lax.scan(body, s, jax.random.split(k1, steps))[1].sum()

    return run


def _time(run, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(jax.random.key(0)).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(jax.random.key(0)))
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.key(i + 1)))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def step_throughput(batch: int, steps: int, repeats: int) -> list[dict]:
    rows = []
    for name in ("tiger", "rocksample-7-8"):
        env = rl.make(name)
        model = env.default_params
        auto = rl.AutoReset(env)
        fns = {
            "native": (lambda k, s, a: (lambda o: (o.next_state, o.reward))(model.step(k, s, a)),
                       model.init_state),
            "gymenv": (lambda k, s, a: (lambda o: (o[1], o[2]))(env.step(k, s, a, model)),
                       lambda k: env.reset(k, model)[1]),
            "autoreset": (lambda k, s, a: (lambda o: (o[1], o[2]))(auto.step(k, s, a, model)),
                          lambda k: auto.reset(k, model)[1]),
        }
        row = {"env": name, "batch": batch, "steps": steps}
        for kind, (step_fn, init_fn) in fns.items():
            c, r = _time(_scan_steps(step_fn, init_fn, batch, steps, env.num_actions), repeats)
            row[kind] = {"compile_s": c, "run_s": r, "steps_per_s": batch * steps / r}
        for kind in ("gymenv", "autoreset"):
            row[f"{kind}_over_native_time"] = row[kind]["run_s"] / row["native"]["run_s"]
        rows.append(row)
    return rows


def task_run(task: str, args) -> dict:
    name, preset = PRESETS[task]
    if args.total_steps:
        preset = {**preset, "total_steps": args.total_steps}
    cfg = ppo.PPOConfig(**preset)
    env = rl.make(name)
    model = env.default_params
    compiled, params0, compile_s = _compiled_train(env, cfg)
    t0 = time.perf_counter()
    params, metrics = jax.block_until_ready(compiled(jax.random.key(args.seed), params0))
    run_s = time.perf_counter() - t0
    metrics = {k: np.asarray(v) for k, v in metrics.items()}
    belief = pj.envs.make_belief(name, jax.random.key(0), model)
    res = pj.evaluate(jax.random.key(args.seed + 1), model, model, belief,
                      ppo.ppo_planner(params), num_episodes=args.episodes, max_steps=100)
    out = {"task": task, "env": name, "config": preset, "seed": args.seed,
           "train_compile_s": compile_s, "train_run_s": run_s,
           "train_env_steps_per_s": float(metrics["env_steps"][-1]) / run_s,
           "final_train_return": float(np.nanmean(metrics["mean_return"][-5:])),
           "ppo": _summary(res)}
    if task == "rocksample":
        planner = pj.make_solver("pomcp", model, {"num_sims": args.pomcp_sims})
        t0 = time.perf_counter()
        pres = pj.evaluate(jax.random.key(args.seed + 1), model, model, belief, planner,
                           num_episodes=args.episodes, max_steps=100)
        out["pomcp"] = {**_summary(pres), "num_sims": args.pomcp_sims,
                        "wall_s": time.perf_counter() - t0}
    if args.save:
        ppo.save_params(args.save, params, {"env": name, "config": preset})
    if args.curve:
        np.savez(args.curve, **metrics)
    if args.plot:
        _plot(metrics, f"PPO on {name}", args.plot)
    return out


def _summary(res) -> dict:
    s = res.summary
    keys = ("mean_discounted_return", "stderr", "ci95_low", "ci95_high", "episodes", "mean_steps")
    return {k: s[k] for k in keys if k in s}


def _plot(metrics: dict, title: str, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = ~np.isnan(metrics["mean_return"])
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(metrics["env_steps"][ok], metrics["mean_return"][ok])
    ax.set(xlabel="environment steps", ylabel="mean discounted return", title=title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sections", default="train-speed,step")
    p.add_argument("--task", choices=sorted(PRESETS), default=None)
    p.add_argument("--total-steps", type=int, default=None, help="override the preset's")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--pomcp-sims", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--save", default=None, help="write the trained params (.npz)")
    p.add_argument("--curve", default=None, help="write the learning curve (.npz)")
    p.add_argument("--plot", default=None, help="write the learning curve (.png)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    out = {"benchmark": "rl", "machine": machine_info()}
    if args.task:
        out["task"] = task_run(args.task, args)
    else:
        sections = args.sections.split(",")
        if "train-speed" in sections:
            out["train_speed"] = train_speed(args.repeats)
        if "step" in sections:
            out["step"] = step_throughput(args.batch, args.steps, args.repeats)
    emit(out, args.out)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()
