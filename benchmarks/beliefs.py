"""Belief-update throughput: particles per second at N = 1e3, 1e4, 1e5 on
RockSample(7,8), for ``Particles`` (rejection through ``model.step``) and
``WeightedParticles`` (bootstrap filter with ``obs_log_prob``). The action and
observation are arguments of the compiled update (as in an episode), not constants.

Prints one JSON object per (belief, scenario, N) and a final summary line. Each
update is one jitted call ``(key, belief) -> belief``; it is compiled once
(``compile_s``) and then called ``--repeats`` times on fresh keys
(``run_s_best`` / ``run_s_median`` per update, ``particles_per_s = N / best``).

Scenarios, from the initial belief (rover at the start cell, rocks uniform):

* ``check``: ``CHECK_0`` observed ``GOOD``; about half of the proposals match, so
  rejection needs about two rounds of ``N`` proposals, and the weighted filter
  resamples (its effective sample size falls to about ``N / 2``).
* ``move``: ``NORTH`` observed ``NONE``; every proposal matches (one round).

Usage::

    python benchmarks/beliefs.py [--sizes 1000,10000,100000] [--repeats 5]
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
    p.add_argument("--env", default="rocksample-7-8")
    p.add_argument("--sizes", default="1000,10000,100000")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import pomdpjax as pj
    pj.runtime.xla_cpu_defaults()   # the process settings the command line uses
    from pomdpjax.envs import rocksample as rs

    model = pj.make(args.env)
    scenarios = {"check": (rs.CHECK_0, rs.OBS_GOOD), "move": (rs.NORTH, rs.OBS_NONE)}
    kinds = {
        "Particles": lambda k, n: pj.Particles.from_model(k, model, n),
        "WeightedParticles": lambda k, n: pj.WeightedParticles.from_model(k, model, n),
    }
    base = jax.random.key(args.seed)
    for kind, build in kinds.items():
        for scen, (a, o) in scenarios.items():
            action, obs = jnp.int32(a), jnp.int32(o)
            for n in [int(s) for s in args.sizes.split(",") if s]:
                belief = build(jax.random.fold_in(base, n), n)
                upd = jax.jit(lambda k, b, a_, o_: b.update(k, model, a_, o_))
                k0 = jax.random.fold_in(base, 10**7 + n)
                t0 = time.perf_counter()
                compiled = upd.lower(k0, belief, action, obs).compile()
                compile_s = time.perf_counter() - t0
                jax.block_until_ready(compiled(k0, belief, action, obs))  # warm-up
                times = []
                for r in range(args.repeats):
                    k = jax.random.fold_in(k0, r + 1)
                    t0 = time.perf_counter()
                    out = jax.block_until_ready(compiled(k, belief, action, obs))
                    times.append(time.perf_counter() - t0)
                best, med = min(times), float(np.median(times))
                row = {"bench": "belief_update", "env": args.env, "belief": kind,
                       "scenario": scen, "action": int(a), "observation": int(o),
                       "particles": n, "compile_s": round(compile_s, 3),
                       "run_s_best": best, "run_s_median": med,
                       "particles_per_s": n / best, "median_particles_per_s": n / med}
                if kind == "Particles":
                    row["num_invented"] = int(out.num_invented)
                else:
                    row["ess"] = float(out.ess)
                print(json.dumps(row), flush=True)
    print(json.dumps({"bench": "belief_summary", **machine_info()}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
