"""A/B of ``pomdpjax/solvers/tree.py`` variants, compiled in one process and timed
alternately (a shared host's speed drifts over minutes; alternating rounds in one
process sees the same drift for every variant).

    git show 858c4c9:pomdpjax/solvers/tree.py > /tmp/tree_old.py
    taskset -c 0 .venv/bin/python benchmarks/tree_ab.py tiger 500 1000 10 /tmp/tree_old.py pomdpjax/solvers/tree.py
    taskset -c 0 .venv/bin/python benchmarks/tree_ab.py rocksample 10 1000 6 /tmp/tree_old.py pomdpjax/solvers/tree.py

Arguments: problem (``tiger``: PO-UCT depth 10; ``rocksample``: POMCP on
RockSample(7,8), depth 30, 1000 particles), batch (<= 10: that many successive
``plan`` calls in one ``lax.scan``, the batch-1 layout; else ``vmap(plan)`` over
that many beliefs), simulations per plan, rounds, then the variant files. Each
variant is loaded as a module and patched into the planners before they are
built; a variant must offer the API the planners call (``init_tree(cfg, model,
state, extra)``, ``run_simulations(..., select, leaf, hook)``: a ``tree.py`` from
858c4c9 on, where POMCP's reservoirs are a hook). Prints each variant's actions
and root Q-values (equal layouts give equal searches) and then one JSON line: best and median simulations/s (process CPU
time), the median's ratio to the first variant, and each variant's compile time
(lowering included, wall).
"""
import importlib.util
import json
import sys
import time

import pomdpjax as pj
import jax
import jax.numpy as jnp
import numpy as np
import pomdpjax.solvers.pomcp as pomcp_mod
import pomdpjax.solvers.pouct as pouct_mod

_PATCHED = ("init_tree", "root_info", "run_simulations", "search_key", "best_action", "KeptTree",
            "TreeSearchConfig", "check_tree_model", "obs_width", "reroot", "SearchTree")


def main():
    name, batch, sims, rounds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    files = sys.argv[5:]
    if name == "tiger":
        model = pj.make("tiger")
        belief = pj.Histogram.from_model(model)
    else:
        model = pj.make("rocksample-7-8", legal_moves_only=True)
        belief = pj.Particles.from_model(jax.random.key(0), model, 1000)
    keys = jax.random.split(jax.random.key(2), batch)
    compiled, compile_s = [], []
    for i, path in enumerate(files):
        spec = importlib.util.spec_from_file_location(f"tree_variant_{i}", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        for target in (pouct_mod, pomcp_mod):
            for k in _PATCHED:
                if hasattr(target, k):
                    setattr(target, k, getattr(mod, k))
        if name == "tiger":
            planner = pouct_mod.pouct(num_sims=sims, max_depth=10, exploration_const=50.0)
        else:
            planner = pomcp_mod.pomcp(num_sims=sims, max_depth=30, exploration_const=5.0,
                                      num_visits_init=1)
        state = planner.init(jax.random.key(0), model, belief)

        def one(k, b, s, planner=planner):
            a, _, info = planner.plan(k, model, b, s)
            return a, info["q_values"]

        if batch <= 10:
            def fn(keys, b, s, one=one):
                return jax.lax.scan(lambda c, k: (c, one(k, b, s)), 0, keys)[1]
            args = (keys, belief, state)
        else:
            fn = jax.vmap(one)
            bcast = lambda x: jnp.broadcast_to(x, (batch,) + x.shape)
            args = (keys, jax.tree_util.tree_map(bcast, belief), jax.tree_util.tree_map(bcast, state))
        t0 = time.perf_counter()
        f = jax.jit(fn).lower(*args).compile()
        compile_s.append(time.perf_counter() - t0)
        a, q = jax.block_until_ready(f(*args))
        print(path, "actions", np.bincount(np.asarray(a), minlength=model.num_actions).tolist(),
              "mean root Q", np.asarray(q).mean(0)[:3].tolist(), file=sys.stderr)
        compiled.append((f, args))
    times = [[] for _ in files]
    for _ in range(rounds):
        for i, (f, args) in enumerate(compiled):
            t0 = time.process_time()
            jax.block_until_ready(f(*args))
            times[i].append(time.process_time() - t0)
    n = batch * sims
    med0 = float(np.median(times[0]))
    print(json.dumps({"problem": name, "batch": batch, "sims": sims, "rounds": rounds, "variants": [
        {"file": p, "best_sims_per_s": n / min(t), "median_sims_per_s": n / float(np.median(t)),
         "median_ratio_to_first": med0 / float(np.median(t)), "compile_s": c}
        for p, t, c in zip(files, times, compile_s)]}))


if __name__ == "__main__":
    main()
