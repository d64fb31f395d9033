"""MJX throughput on the 3D search scene, batched on the CPU.

For each batch size: ``jit(vmap(...))`` of a ``lax.scan`` of ``--steps``
``mjx.step`` calls (physics steps/s), and of one ``mjx.ray`` per target per scene
towards ``--rays`` points (ray casts/s), on the small scene
(``pomdpjax.envs.search3d_mjx.scene.small_scene``). Compile time is measured apart
(``lower().compile()``); run time is the best of ``--repeats`` calls. With
``--chunk C``, batches above ``C`` run as ``lax.map(..., batch_size=C)`` (see
docs/search3d_mjx.md: the MJX hang); default one ``vmap``. Prints one JSON object.

    .venv/bin/python benchmarks/mjx_speed.py [--batches 1 64 256 1024] [--steps 50]
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time

import jax
import jax.numpy as jnp

import pomdpjax as pj

pj.runtime.xla_cpu_defaults()   # the process settings the command line uses


def _timed(fn, *args, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def bench(batch: int, steps: int, rays: int, chunk: int, repeats: int) -> dict:
    with contextlib.redirect_stdout(sys.stderr):   # MJX prints "Failed to import warp"
        from mujoco import mjx

    from pomdpjax.envs.search3d_mjx import physics, scene

    mj = scene.build_model(scene.small_scene())
    m = mjx.put_model(mj)
    d0 = physics.refresh(m, mjx.make_data(m))
    lo, hi = 0.5 * 0.5, 2.0 - 0.5 * 0.5

    def roll(c):
        targets = jnp.array([lo, lo, 0.0, lo, 0.0, 0.0]) + c * jnp.array([hi - lo, hi - lo, 0.0, hi - lo, 3.0, 1.0])
        return physics.execute(m, d0, targets, steps).qpos

    def look(c):
        d = d0.replace(qpos=d0.qpos.at[:2].set(lo + c * (hi - lo)))
        d = physics.refresh(m, d)
        pts = jnp.stack([jnp.linspace(0.1, 1.9, rays), jnp.full((rays,), 1.0),
                         jnp.linspace(0.1, 1.9, rays)], axis=-1)
        return physics.visible(m, d, pts, far=3.0)

    def batched(f):
        if chunk and batch > chunk:
            return lambda cs: jax.lax.map(f, cs, batch_size=chunk)
        return jax.vmap(f)

    cs = jnp.linspace(0.0, 1.0, batch)
    c_step, t_step = _timed(batched(roll), cs, repeats=repeats)
    c_ray, t_ray = _timed(batched(look), cs, repeats=repeats)
    return {"batch": batch, "steps": steps, "rays_per_scene": rays,
            "chunk": chunk if chunk and batch > chunk else None,
            "step_compile_s": round(c_step, 2), "step_run_s": round(t_step, 4),
            "physics_steps_per_s": round(batch * steps / t_step),
            "ray_compile_s": round(c_ray, 2), "ray_run_s": round(t_ray, 4),
            "rays_per_s": round(batch * rays / t_ray)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256, 1024])
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--rays", type=int, default=64)
    p.add_argument("--chunk", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    import mujoco

    from _machine import machine_info

    rows = [bench(b, a.steps, a.rays, a.chunk, a.repeats) for b in a.batches]
    print(json.dumps({"benchmark": "mjx_speed", "mujoco": mujoco.__version__,
                      "machine": machine_info(), "results": rows}, indent=1))


if __name__ == "__main__":
    main()
