"""Ablation of the episode runner's speed-ups: Tiger, random policy, 10 000 seeds.

Each variant is compiled once and timed ``--repeats`` times, interleaved with the
others (so that load from other processes hits them alike); it prints one JSON
line per variant with wall-clock and CPU-time throughput (environment steps per
second). CPU time is the steadier figure on a shared machine for a one-device
run. Variants (all in this process, one XLA device):

* ``baseline``: the runner and random policy of revision ``--baseline-rev``
  (loaded from git), with that revision's chunking (chunks of 8 192, the last one
  padded: 16 384 episodes computed for 10 000).
* ``baseline_one_chunk``: the same, one chunk of 10 000 (balanced chunking alone).
* ``baseline_runner_new_policy``: the old runner with the new random policy
  (no belief draw when the legal mask does not depend on the state; one uniform
  per action draw).
* ``scan_cond``: the new key layout (``fold_in`` per stream and step), ``vmap`` of
  ``run_episode`` (a ``scan`` whose step is a ``lax.cond``).
* ``scan_where``: the same with ``where`` selects instead of ``lax.cond``.
* ``while_per_step``: the batch runner with ``per_step=True`` (writes actions,
  rewards and active flags to ``[T, B]`` buffers every step).
* ``while``: the batch runner ``evaluate`` uses (early exit, running sums).

Process-level options are measured with ``benchmarks/evaluate.py`` instead
(``--devices 2``, ``--impl rbg|unsafe_rbg``, ``XLA_FLAGS``).

Usage::

    python benchmarks/runner_ablation.py [--seeds 10000] [--repeats 7]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_revision(rev: str):
    """``(simulate, policies)`` modules of ``rev`` (git show), as private modules."""
    mods = []
    tmp = Path(tempfile.mkdtemp(prefix="pomdpjax-ablation-"))
    for name in ("policies", "simulate"):
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:pomdpjax/{name}.py"],
                             check=True, capture_output=True, text=True).stdout
        path = tmp / f"baseline_{name}.py"
        path.write_text(src)
        spec = importlib.util.spec_from_file_location(f"baseline_{name}", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        mods.append(mod)
    return mods[1], mods[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10_000)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--baseline-rev", default="d90ed7e",
                   help="git revision of the baseline runner (default: before the speed-ups)")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import pomdpjax as pj
    from pomdpjax import _episode, simulate

    pj.runtime.xla_cpu_defaults()   # the command line's XLA:CPU settings, before any computation

    old_sim, old_pol = load_revision(args.baseline_rev)
    model = pj.make("tiger")
    b0 = pj.Histogram.from_model(model)
    n, T = args.seeds, args.max_steps
    key = jax.random.key(0)
    new_pol, old_policy = pj.random_policy(), old_pol.random_policy()

    def old_runner(policy):
        return jax.jit(jax.vmap(lambda k: old_sim.run_episode(k, model, model, b0, policy, T)
                                ._replace(observations=())))

    def scan_runner(use_cond):
        def one(k):
            carry0, streams = _episode._episode_start(k, model, model, b0, new_pol)
            body = lambda c, t: _episode._episode_step(  # noqa: E731
                model, model, new_pol, float(model.discount), streams, c, t, use_cond)
            (_, _, _, done, _), (a, r, _, act, info, dr, _) = jax.lax.scan(
                body, carry0, jnp.arange(T, dtype=jnp.uint32))
            return dr.sum(), act.sum()
        return jax.jit(jax.vmap(one))

    one_dev = jax.local_devices()[:1]
    variants = {  # name -> (jitted keys -> episodes, chunk)
        "baseline": (old_runner(old_policy), min(n, 8192)),
        "baseline_one_chunk": (old_runner(old_policy), n),
        "baseline_runner_new_policy": (old_runner(new_pol), n),
        "scan_cond": (scan_runner(True), n),
        "scan_where": (scan_runner(False), n),
        "while_per_step": (simulate.make_batch_runner(model, model, b0, new_pol, T, one_dev,
                                                      per_step=True), n),
        "while": (simulate.make_batch_runner(model, model, b0, new_pol, T, one_dev), n),
    }
    compiled, compile_s = {}, {}
    for name, (fn, chunk) in variants.items():
        t0 = time.perf_counter()
        compiled[name] = fn.lower(simulate.episode_keys(key, 0, chunk)).compile()
        compile_s[name] = time.perf_counter() - t0

    def run(name):
        chunk = variants[name][1]
        for start in range(0, n, chunk):
            out = compiled[name](simulate.episode_keys(key, start, chunk))
            jax.tree_util.tree_map(np.asarray, out)

    for name in variants:
        run(name)  # warm-up
    wall = {k: [] for k in variants}
    cpu = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name in variants:
            c0, t0 = time.process_time(), time.perf_counter()
            run(name)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    steps = n * T  # Tiger has no terminal state: every episode takes every step
    for name in variants:
        print(json.dumps({
            "bench": "runner_ablation", "variant": name, "env": "tiger", "solver": "random",
            "seeds": n, "max_steps": T, "chunk_size": variants[name][1],
            "compile_s": round(compile_s[name], 3),
            "env_steps_per_s": steps / min(wall[name]),
            "median_env_steps_per_s": steps / float(np.median(wall[name])),
            "env_steps_per_cpu_s": steps / min(cpu[name]),
            "median_env_steps_per_cpu_s": steps / float(np.median(cpu[name])),
        }), flush=True)
    print(json.dumps({"bench": "runner_ablation_summary", "jax": jax.__version__,
                      "backend": jax.default_backend(), "cpu_count": os.cpu_count(),
                      "load_avg_1min": os.getloadavg()[0], "baseline_rev": args.baseline_rev,
                      "argv": sys.argv[1:]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
