"""Throughput of ``pomdpjax.evaluate`` for the random policy, in environment steps
per second, at 1, 1 000 and 10 000 seeds on Tiger and RockSample(7,8).

Prints one JSON object per line (one per environment and seed count) and a final
summary line. Compile time is reported apart from run time: the batch runner that
:func:`pomdpjax.evaluate` uses is compiled once per (environment, seed count), then
the whole evaluation (every chunk, results copied back to the host) is timed
``--repeats`` times; ``env_steps_per_s`` is steps taken / run seconds of the best
repeat (``median_env_steps_per_s`` is reported too; ``env_steps_per_cpu_s`` divides
by the process's CPU time instead, the steadier figure on a shared machine). A separate
``pomdpjax.evaluate`` call at the largest seed count cross-checks the figure
through the public function (``evaluate_env_steps_per_s``).

Usage::

    python benchmarks/evaluate.py                       # one XLA CPU device
    python benchmarks/evaluate.py --devices 2           # one device per core
    python benchmarks/evaluate.py --impl unsafe_rbg     # another PRNG (opt-in)

``--devices`` sets ``XLA_FLAGS=--xla_force_host_platform_device_count`` before JAX
starts (it has no effect on a GPU); the batch is then split over the devices, as
``evaluate`` does: no more than one device per ``MIN_EPISODES_PER_DEVICE`` (256) seeds.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from _machine import machine_info


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", default="tiger,rocksample-7-8", help="comma-separated registry names")
    p.add_argument("--seeds", default="1,1000,10000", help="comma-separated seed counts")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--chunk-size", type=int, default=None, help="default: evaluate's default")
    p.add_argument("--devices", type=int, default=None,
                   help="XLA host devices (CPU); default: leave XLA_FLAGS alone")
    p.add_argument("--impl", default=None, help="PRNG implementation: threefry2x32, rbg, unsafe_rbg")
    p.add_argument("--particles", type=int, default=100,
                   help="size of the (fixed, never updated) particle belief for non-enumerable "
                        "envs; the random policy does not read it")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.devices:
        flag = f"--xla_force_host_platform_device_count={args.devices}"
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()

    import jax
    import numpy as np

    import pomdpjax as pj
    from pomdpjax import _engine, _episode, simulate

    pj.runtime.xla_cpu_defaults()   # the command line's XLA:CPU settings, before any computation

    key = jax.random.key(args.seed, impl=args.impl) if args.impl else jax.random.key(args.seed)
    planner = pj.random_policy()
    rows = []
    for env in [e for e in args.envs.split(",") if e]:
        model = pj.make(env)
        if env == "tiger":
            belief0 = pj.Histogram.from_model(model)
            belief_name = "Histogram"
        else:
            belief0 = pj.Particles.from_model(jax.random.key(1), model, args.particles)
            belief_name = f"Particles({args.particles}), fixed"
        for n in [int(s) for s in args.seeds.split(",") if s]:
            # evaluate's rule: at least MIN_EPISODES_PER_DEVICE episodes per device
            devices = jax.local_devices()
            devices = devices[:max(1, min(len(devices), n // simulate.MIN_EPISODES_PER_DEVICE))]
            if args.chunk_size:
                chunk = _engine.eval_chunk_size(n, args.chunk_size, len(devices))
            else:
                per_ep = max(_episode.episode_bytes(model, model, belief0, planner), 1)
                cap = max(1, min(simulate.DEFAULT_MAX_CHUNK, simulate.CHUNK_BYTES // per_ep))
                chunk = _engine.eval_chunk_size(n, None, len(devices), cap)
            runner = simulate.make_batch_runner(model, model, belief0, planner, args.max_steps,
                                                devices)
            t0 = time.perf_counter()
            compiled = runner.lower(simulate.episode_keys(key, 0, chunk)).compile()
            compile_s = time.perf_counter() - t0

            def run_all():
                steps = 0
                disc = []
                for start in range(0, n, chunk):
                    count = min(chunk, n - start)
                    ep = compiled(simulate.episode_keys(key, start, chunk))
                    s = np.asarray(ep.steps)[:count]
                    disc.append(np.asarray(ep.discounted_return)[:count])
                    steps += int(s.sum())
                return steps, np.concatenate(disc)

            run_all()  # warm-up (first-call allocations)
            times, cpu = [], []
            for _ in range(args.repeats):
                c0, t0 = time.process_time(), time.perf_counter()
                steps, disc = run_all()
                times.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
            best, med = min(times), float(np.median(times))
            row = {"bench": "evaluate", "env": env, "belief": belief_name, "solver": "random",
                   "seeds": n, "max_steps": args.max_steps, "chunk_size": chunk,
                   "total_steps": steps, "compile_s": round(compile_s, 3),
                   "run_s_best": best, "run_s_median": med,
                   "env_steps_per_s": steps / best, "median_env_steps_per_s": steps / med,
                   "env_steps_per_cpu_s": steps / min(cpu),
                   "mean_discounted_return": float(disc.mean()),
                   "devices": len(devices), "impl": args.impl or "threefry2x32"}
            rows.append(row)
            print(json.dumps(row), flush=True)
        # Cross-check through the public function at the largest seed count.
        n = max(int(s) for s in args.seeds.split(",") if s)
        res = pj.evaluate(key, model, model, belief0, planner, n, args.max_steps,
                          chunk_size=args.chunk_size)
        print(json.dumps({"bench": "evaluate_public", "env": env, "seeds": n,
                          "evaluate_env_steps_per_s": res.summary["env_steps_per_s"],
                          "compile_s": round(res.summary["compile_s"], 3),
                          "run_s": res.summary["run_s"], "chunk_size": res.summary["chunk_size"],
                          "mean_discounted_return": res.summary["mean_discounted_return"]}),
              flush=True)
    print(json.dumps({"bench": "evaluate_summary", **machine_info()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
