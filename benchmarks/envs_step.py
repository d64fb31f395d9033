"""Raw generative-step throughput of the classic domains.

For each environment: ``batch`` states from ``init_state``, then ``steps`` steps of
``jit(vmap(model.step))`` with uniformly random actions inside one ``lax.scan``
(no planner, no belief: this is the cost of the model itself). Compile time is
measured apart (``lower().compile()``), run time is the best of ``repeats`` calls.
Prints one JSON object.

    .venv/bin/python benchmarks/envs_step.py [--batch 10000] [--steps 100] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp

import pomdpjax as pj
pj.runtime.xla_cpu_defaults()   # the process settings the command line uses

ENVS = ["tiger", "rocksample-7-8", "rocksample-11-11", "tag", "lightdark", "loadunload"]


def bench(name: str, batch: int, steps: int, repeats: int) -> dict:
    model = pj.make(name)
    A = model.num_actions

    def run(key):
        k0, k1 = jax.random.split(key)
        states = jax.vmap(model.init_state)(jax.random.split(k0, batch))

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (batch,), 0, A, dtype=jnp.int32)
            out = jax.vmap(model.step)(jax.random.split(ks, batch), s, a)
            return out.next_state, out.reward.sum()

        _, r = jax.lax.scan(body, states, jax.random.split(k1, steps))
        return r.sum()

    key = jax.random.key(0)
    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(key).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(key))
    best = float("inf")
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.key(i + 1)))
        best = min(best, time.perf_counter() - t0)
    return {"env": name, "batch": batch, "steps": steps, "compile_s": round(compile_s, 3),
            "run_s": round(best, 4), "env_steps_per_s": round(batch * steps / best)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=10000)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--envs", nargs="*", default=ENVS)
    args = p.parse_args()
    results = [bench(n, args.batch, args.steps, args.repeats) for n in args.envs]
    print(json.dumps({"benchmark": "envs_step", "backend": jax.default_backend(),
                      "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
                      "machine": platform.machine(), "results": results}, indent=1))


if __name__ == "__main__":
    main()
