"""3D multi-object search on the voxel model: PO-UCT against greedy coverage and
random, over the IROS 2021 scalability grid (after Zheng et al.).

    .venv/bin/python benchmarks/search3d.py [--grid 4x2,4x4,8x2,8x4,16x2,16x4] \
        [--seeds 100 --sims 400 --max-steps 100 --cores 1] [--out FILE]
    .venv/bin/python benchmarks/search3d.py --mjx small --seeds 50 --max-steps 50 \
        --policies pouct-coverage,greedy,random

``--mjx small`` (or ``large``) runs the MJX scene instead of the grid: world ``i``
is ``search3d_mjx.make_search3d_mjx(scene, seed=i)`` (one compiled scene shared by
every placement; the scene's far plane, 7 voxels, unless ``--far``), the agent
``search3d_mjx.agent(env)`` (the furniture's occlusion; ``--no-occlusion``: the
obstacle voxels' only), the same policies and summary.

For each ``n x k`` of ``--grid`` (``n`` voxels a side, ``k`` targets, the far
plane of the IROS grid: 3, 4, 7 for n = 4, 8, 16), world ``i`` is
``make_search3d(n, k, seed=i)`` for ``i < --seeds``; the environment starts
from the world's true state, the agent from a uniform prior per target
(``ObjectHistograms``). Each policy runs every world's episode in one jitted
``vmap`` of :func:`pomdpjax.run_episode` (``--batch B``: chunks of ``B``
worlds vmapped, the chunks one after another by ``lax.map``; compile time
reported apart):

* ``pouct``: PO-UCT, ``--sims`` simulations a step, depth 10, exploration
  constant 1000, discount 0.99, random rollouts over the legal actions, the tree
  kept between steps;
* ``pouct-smart``: the same with
  :func:`pomdpjax.envs.search3d.baselines.smart_rollout` rollouts;
* ``pouct-heuristic``: the same, no rollouts: the leaf is
  :func:`pomdpjax.envs.search3d.heuristic.heuristic_value` (the sampled state's
  targets reached by the fewest moves, a look and a detect);
* ``pouct-coverage``: :func:`pomdpjax.envs.search3d.heuristic.coverage_pouct`
  (same settings; the belief-aware coverage leaf and its DETECT / greedy action
  prior, no rollouts);
* ``greedy``: :func:`pomdpjax.envs.search3d.baselines.greedy_policy`
  (find threshold 0.99);
* ``random``: uniform over the legal actions.

Reported per cell and policy: success rate (every target found within
``--max-steps``), mean steps of the successful episodes ("steps to find all"),
mean steps, mean discounted return and its standard error, the batch's run time
and its time per step (run time over the longest episode's steps). Prints one
JSON object and writes it to ``--out``.
"""
from __future__ import annotations

import time

_T0 = time.perf_counter()           # cold-process clock: before jax is imported

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

DEPTH, GAMMA, C = 10, 0.99, 1000.0
POLICIES = ("pouct", "pouct-smart", "pouct-heuristic", "pouct-coverage", "greedy", "random")


def grid_cell(text: str) -> tuple[int, int]:
    """``"8x2"`` -> ``(8, 2)``."""
    try:
        n, k = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a grid cell is NxK (e.g. 8x2), got {text!r}") from None
    if n < 2 or k < 1:
        raise argparse.ArgumentTypeError(f"a grid cell needs n >= 2 and k >= 1, got {text!r}")
    return n, k


def worlds(n: int, k: int, seeds: int, far: float | None = None):
    """Stacked (environment, agent) models of worlds ``0 .. seeds-1`` and the
    first agent model (concrete, for the greedy policy). ``world=None`` so that
    the worlds share one structure."""
    import jax
    import jax.numpy as jnp

    from pomdpjax.envs import search3d as s3

    ms = [dataclasses.replace(s3.make_search3d(n, k, far, seed=i), world=None) for i in range(seeds)]
    stack = lambda trees: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    return stack([s3.environment(m) for m in ms]), stack([s3.agent(m) for m in ms]), s3.agent(ms[0])


def mjx_worlds(scene: str, seeds: int, far: float | None = None, occlusion: bool = True):
    """The MJX scene's worlds ``make_search3d_mjx(scene, seed=i, far=far)`` and
    their agents ``agent(env, occlusion)``, stacked as
    :func:`worlds` stacks the voxel ones: one compiled scene (the first world's;
    the targets are mocap data, so every placement shares it) and ``world=None``."""
    import jax
    import jax.numpy as jnp

    from pomdpjax.envs import search3d_mjx as sm

    envs = [sm.make_search3d_mjx(scene, seed=i, far=far) for i in range(seeds)]
    envs = [dataclasses.replace(e, scene=envs[0].scene,
                                abstract=dataclasses.replace(e.abstract, world=None)) for e in envs]
    agents = [sm.agent(e, occlusion=occlusion) for e in envs]
    stack = lambda trees: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)  # noqa: E731
    return stack(envs), stack(agents), agents[0]


def policy(name: str, sims: int, agent0, preferred_visits: int = 200):
    from pomdpjax.envs.search3d import baselines
    from pomdpjax.solvers.pouct import pouct

    if name in ("pouct", "pouct-smart"):
        smart = baselines.smart_rollout(agent0) if name == "pouct-smart" else None
        return pouct(num_sims=sims, max_depth=DEPTH, exploration_const=C, discount=GAMMA,
                     reuse_tree=True, rollout_policy=smart)
    if name == "pouct-heuristic":
        from pomdpjax.envs.search3d.heuristic import heuristic_pouct

        return heuristic_pouct(num_sims=sims, max_depth=DEPTH, exploration_const=C,
                               discount=GAMMA, reuse_tree=True)
    if name == "pouct-coverage":
        from pomdpjax.envs.search3d.heuristic import coverage_pouct

        return coverage_pouct(num_sims=sims, max_depth=DEPTH, exploration_const=C,
                              discount=GAMMA, reuse_tree=True, preferred_visits=preferred_visits)
    if name == "greedy":
        return baselines.greedy_policy(agent0, find_threshold=0.99)
    return baselines.random_legal_policy()


def run_cell(n: int, k: int, name: str, args, models) -> dict:
    """One policy on one grid cell's worlds: summary, compile and run time."""
    import jax

    import pomdpjax as pj
    from pomdpjax.beliefs.objects import ObjectHistograms

    env_s, ag_s, agent0 = models
    b0 = jax.vmap(ObjectHistograms.from_model)(ag_s)
    pl = policy(name, args.sims, agent0, args.preferred_visits)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(args.seed), i))(
        np.arange(args.seeds))
    one = lambda x: pj.run_episode(*x, pl, args.max_steps)  # noqa: E731
    if args.batch is None or args.batch >= args.seeds:
        run = jax.jit(lambda *x: jax.vmap(one)(x))
    else:           # vmapped chunks of --batch worlds, one chunk after another
        run = jax.jit(lambda *x: jax.lax.map(one, x, batch_size=args.batch))
    t0 = time.perf_counter()
    run = run.lower(keys, env_s, ag_s, b0).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ep = jax.block_until_ready(run(keys, env_s, ag_s, b0))
    run_s = time.perf_counter() - t0
    steps = np.asarray(ep.steps)
    found = np.asarray(ep.observations.objects.found)[np.arange(args.seeds),
                                                      np.maximum(steps - 1, 0)].sum(-1)
    ok = found == k
    d = np.asarray(ep.discounted_return, float)
    return {"policy": name, "success_rate": float(ok.mean()),
            "mean_steps_to_find_all": float(steps[ok].mean()) if ok.any() else None,
            "mean_steps": float(steps.mean()), "mean_discounted_return": float(d.mean()),
            "stderr": float(d.std(ddof=1) / np.sqrt(d.size)), "compile_s": compile_s,
            "run_s": run_s, "s_per_step": run_s / max(int(steps.max()), 1)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--grid", default="4x2,4x4,8x2,8x4,16x2,16x4",
                   help="comma-separated NxK cells (voxels a side x targets)")
    p.add_argument("--policies", default=",".join(POLICIES))
    p.add_argument("--seeds", type=int, default=100, help="worlds per cell")
    p.add_argument("--sims", type=int, default=400, help="PO-UCT simulations a step")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--cores", type=int, default=1, help="cores this process runs on")
    p.add_argument("--batch", type=int, default=None,
                   help="episodes vmapped together (default: every seed at once); the "
                        "chunks run one after another in the same program")
    p.add_argument("--seed", type=int, default=0, help="episode key seed")
    p.add_argument("--mjx", default=None, choices=("small", "large"),
                   help="run the MJX scene search3d-mjx-SCENE instead of --grid")
    p.add_argument("--preferred-visits", type=int, default=200,
                   help="pouct-coverage: prior visits of the greedy action at a new node")
    p.add_argument("--far", type=float, default=None,
                   help="far plane in voxels (default: the grid's 3, 4, 7 for n = 4, 8, 16; "
                        "the MJX scene's own)")
    p.add_argument("--no-occlusion", action="store_true",
                   help="with --mjx: the agent's model occludes by obstacle voxels only "
                        "(search3d_mjx.agent(env, occlusion=False))")
    p.add_argument("--out", default=None, help="write the JSON here too")
    args = p.parse_args(argv)
    args.grid = [grid_cell(c) for c in args.grid.split(",") if c]
    args.policies = [c for c in args.policies.split(",") if c]
    bad = [c for c in args.policies if c not in POLICIES]
    if bad:
        p.error(f"--policies: unknown {bad}; expected a subset of {list(POLICIES)}")
    if args.preferred_visits < 0:
        p.error("--preferred-visits must be >= 0")
    for name in ("seeds", "sims", "max_steps", "cores"):
        if getattr(args, name) <= (1 if name == "seeds" else 0):
            p.error(f"--{name.replace('_', '-')} must be a positive integer"
                    + (" > 1" if name == "seeds" else ""))
    return args


def main(argv=None):
    load_start = os.getloadavg()
    args = parse_args(argv)
    import pomdpjax as pj

    pj.runtime.use_cores(args.cores)      # before JAX creates its backend
    pj.runtime.xla_cpu_defaults()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _machine import emit, machine_info

    out = {"machine": machine_info(), "load_avg_start": list(load_start),
           "settings": {k: (v if k != "grid" else [f"{n}x{kk}" for n, kk in v])
                        for k, v in vars(args).items() if k != "out"},
           "planner": {"solver": "pouct", "num_sims": args.sims, "max_depth": DEPTH,
                       "exploration_const": C, "discount": GAMMA, "reuse_tree": True},
           "cells": []}
    cells = [("mjx", None)] if args.mjx else args.grid
    for n, k in cells:
        if args.mjx:
            models = mjx_worlds(args.mjx, args.seeds, args.far, not args.no_occlusion)
            n, k = models[2].n, models[2].n_targets
        else:
            models = worlds(n, k, args.seeds, args.far)
        cell = {"n": n, "k": k, "far": float(np.asarray(models[2].far)), "results": []}
        if args.mjx:
            cell["scene"] = f"search3d-mjx-{args.mjx}"
        for name in args.policies:
            cell["results"].append(run_cell(n, k, name, args, models))
            print(json.dumps({"n": n, "k": k, **cell["results"][-1]}), file=sys.stderr, flush=True)
        out["cells"].append(cell)
    out["wall_s"] = time.perf_counter() - _T0
    out["load_avg_end"] = list(os.getloadavg())
    emit(out, args.out)


if __name__ == "__main__":
    main()
