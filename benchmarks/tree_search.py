"""Tree-search speed and quality, side by side with pomdp-py in the same invocation.

    .venv/bin/python benchmarks/tree_search.py speed [--sims 1000] [--batch 1000]
    .venv/bin/python benchmarks/tree_search.py quality --env rocksample-7-8 --legal-only --sims 1000 --episodes 200
    .venv/bin/python benchmarks/tree_search.py quality --env rocksample-7-8 --legal-only --smart-rollout --num-visits-init 0 --sims 1000 --episodes 100
    .venv/bin/python benchmarks/tree_search.py budget --time-limit 1.0
    .venv/bin/python benchmarks/tree_search.py steptime --env tag --sims 3000 --steps 20
    .venv/bin/python benchmarks/tree_search.py time --budget 0.05 --calls 5 --long 1.0

``speed`` measures planning throughput (simulations per second) of PO-UCT on Tiger
(depth 10) and POMCP on RockSample(7,8) (depth 30, 1000 particles) at batch 1
(``plan`` called step after step on one belief, in a process on one core) and at
batch B (``vmap(plan)`` over B beliefs and keys, one program per core, as the main
job runs), each in its own child process (``speed-part``: cores and devices are
fixed when JAX starts), compile time apart, then runs
``../shared/anchors/pomdp_py_bench.py`` (pomdp-py in its own virtual environment:
the interpreter named by ``--pomdp-py-python``, else by the environment variable
``POMDP_PY_PYTHON``, else the first ``python3`` on ``PATH`` that imports
``pomdp_py``; none found is an error that says how to install one, unless
``--no-peer``) on the same problems with the same simulations and depth,
once before pomdpjax's parts and once after, and prints ratios against the mean
of the two (both are in the JSON: the host's speed drifts). Wall-clock and
process-CPU rates are both reported (the machine is shared: the CPU rate is the
less disturbed one).

``quality`` evaluates a planner over many seeds with :func:`pomdpjax.evaluate` and
prints the mean discounted return with its standard error. ``budget`` grows POMCP
trees on RockSample(7,8) by wall-clock budget (chunks between clock checks) and
reports how many simulations fit. ``steptime`` times whole steps at batch 1 (plan
and update inside one jitted episode) with a fresh tree per step and with
``reuse_tree``, for the domain-knowledge POMCP settings of RockSample and Tag.
``time`` plans Tiger (PO-UCT, depth 10) by wall-clock budget at batch 1 on one
core with :func:`pomdpjax.solvers.pouct.pouct_plan_for_time`: the wall time of
``--calls`` successive calls with ``--budget`` seconds each (the first one
compiles), then the simulations that fit ``--long`` seconds.

Every mode prints one JSON object on stdout.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

import pomdpjax as pj
from pomdpjax import batch as pj_batch
from _machine import machine_info
from pomdpjax.solvers.pomcp import pomcp
from pomdpjax.solvers.pouct import pouct

ROOT = Path(__file__).resolve().parents[1]
ANCHOR = ROOT / ".." / "shared" / "anchors" / "pomdp_py_bench.py"


def _timed(fn, *args, repeats=3):
    """(min wall s, min cpu s) over ``repeats`` calls of a compiled function."""
    walls, cpus = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus)


def _problem(name):
    if name == "tiger":
        model = pj.make("tiger")
        belief = pj.Histogram.from_model(model)
        planner = lambda sims: pouct(num_sims=sims, max_depth=10, exploration_const=50.0)
        return model, belief, planner, "pouct", 10
    model = pj.make("rocksample-7-8", legal_moves_only=True)   # pomdp-py's rules filter illegal moves
    belief = pj.Particles.from_model(jax.random.key(0), model, 1000)
    planner = lambda sims: pomcp(num_sims=sims, max_depth=30, exploration_const=5.0,
                                 num_visits_init=1)
    return model, belief, planner, "pomcp", 30


def _batch1(name: str, sims: int, steps: int) -> dict:
    """Batch 1: ``steps`` successive ``plan`` calls inside one jitted scan (as the
    episode runner does), on this process's cores."""
    model, belief, make_planner, solver, depth = _problem(name)
    planner = make_planner(sims)
    state = planner.init(jax.random.key(0), model, belief)

    def many(keys, b, s):
        def body(c, k):
            a, _, info = planner.plan(k, model, b, s)
            return c + info["num_sims"], a
        return jax.lax.scan(body, jnp.zeros((), jnp.int32), keys)

    keys1 = jax.random.split(jax.random.key(1), steps)
    t0, c0 = time.perf_counter(), time.process_time()
    f1 = jax.jit(many).lower(keys1, belief, state).compile()
    compile1 = (time.perf_counter() - t0, time.process_time() - c0)
    n1 = int(f1(keys1, belief, state)[0])
    w1, cpu1 = _timed(f1, keys1, belief, state)
    return {"problem": name, "solver": solver, "sims_per_step": sims, "max_depth": depth,
            "plan_calls": steps, "sims_per_s_wall": n1 / w1, "sims_per_s_cpu": n1 / cpu1,
            "compile_s_wall": compile1[0], "compile_s_cpu": compile1[1]}


def _batched(name: str, sims: int, batch: int, per_device: bool) -> dict:
    """Batch B: ``vmap(plan)`` over B beliefs and keys. ``per_device``: one
    program per local device on its B / D beliefs, dispatched together (the main
    job's layout, :func:`pomdpjax.batch.compile_per_device`: compiled once, loaded
    on the other devices); else one program
    on the default device."""
    model, belief, make_planner, solver, depth = _problem(name)
    planner = make_planner(sims)
    state = planner.init(jax.random.key(0), model, belief)
    devices = jax.local_devices() if per_device else [jax.local_devices()[0]]
    if batch % len(devices):
        raise SystemExit(f"--batch {batch} must be a multiple of the {len(devices)} devices")
    per = batch // len(devices)

    def one(k, b, s):      # the action depends on the whole search (nothing is elided)
        a, _, info = planner.plan(k, model, b, s)
        return a, info["num_sims"]

    keys = jax.random.split(jax.random.key(2), batch)
    args = []
    for i, d in enumerate(devices):
        bb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (per,) + x.shape), belief)
        sb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (per,) + x.shape), state)
        args.append(jax.device_put((keys[i * per:(i + 1) * per], bb, sb), d))
    t0, c0 = time.perf_counter(), time.process_time()
    # compiled once, loaded on the other devices (as the main job does)
    place = [SimpleNamespace(device=d, args=a) for d, a in zip(devices, args)]
    compiled = pj_batch.load_on_devices(lambda it: jax.jit(jax.vmap(one)).lower(*it.args),
                                        place[0], place[1:], fallback=False)
    compileb = (time.perf_counter() - t0, time.process_time() - c0)

    def run():
        return [f(*a) for f, a in zip(compiled, args)]      # asynchronous dispatch

    nb = int(sum(np.asarray(o[1]).sum() for o in run()))
    wb, cpub = _timed(run, repeats=2)
    return {"problem": name, "solver": solver, "sims_per_step": sims, "max_depth": depth,
            "batch": batch, "devices": len(devices), "sims_per_s_wall": nb / wb,
            "sims_per_s_cpu": nb / cpub, "compile_s_wall": compileb[0],
            "compile_s_cpu": compileb[1]}


def cmd_speed_part(args) -> dict:
    """One measurement in its own process (cores and devices are fixed when JAX
    starts): ``batch1`` on ``--cores`` cores, or ``batch`` with one device per core
    (``--per-device``) or one device."""
    if args.part == "batch1":
        return _batch1(args.problem, args.sims, args.steps)
    return _batched(args.problem, args.sims, args.batch, args.per_device)


def _part(name: str, args, part: str, cores: int | None, per_device: bool = False) -> dict:
    """Run one :func:`cmd_speed_part` in a child process and return its JSON."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "speed-part", "--part", part,
           "--problem", name, "--sims", str(args.sims), "--batch", str(args.batch),
           "--steps", str(args.steps)]
    if cores is not None:
        cmd += ["--cores", str(cores)]
    if per_device:
        cmd += ["--per-device"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["cores"] = cores or pj_batch.available_cores()
    return res


PEER_HELP = ("pomdp-py's interpreter (a virtual environment with `pip install pomdp-py`, "
             "e.g. `python3 -m venv DIR && DIR/bin/pip install pomdp-py`, then DIR/bin/python); "
             "default: $POMDP_PY_PYTHON, else the first python3 on PATH that imports pomdp_py")


def find_pomdp_py(given: str | None) -> str | None:
    """The interpreter to run pomdp-py with: ``given``, else ``$POMDP_PY_PYTHON``,
    else ``python3`` on ``PATH`` if it imports ``pomdp_py``; ``None`` if none."""
    import shutil

    if given:
        return given
    if os.environ.get("POMDP_PY_PYTHON"):
        return os.environ["POMDP_PY_PYTHON"]
    for name in ("python3", "python"):
        exe = shutil.which(name)
        if exe and subprocess.run([exe, "-c", "import pomdp_py"], capture_output=True).returncode == 0:
            return exe
    return None


def pomdp_py(python: str, name: str, sims: int, episodes: int, steps: int | None) -> dict:
    if not Path(python).exists() or not ANCHOR.exists():
        return {"error": f"pomdp-py not run: {python} or {ANCHOR} missing"}
    cmd = [python, str(ANCHOR), "tiger" if name == "tiger" else "rocksample", "--sims", str(sims),
           "--episodes", str(episodes)]
    if steps:
        cmd += ["--steps", str(steps)]
    t0, c0 = time.perf_counter(), os.times()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    c1 = os.times()
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1:] or "failed", "cmd": " ".join(cmd)}
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["cmd"] = " ".join(cmd)
    res["wall_s"] = time.perf_counter() - t0
    res["child_cpu_s"] = (c1.children_user + c1.children_system) - (c0.children_user + c0.children_system)
    return res


def cmd_speed(args) -> dict:
    """Batch 1 on one core and batch B with one device per core (the layouts that
    run fastest: see :func:`pomdpjax.batch.use_cores`), each in its own process;
    ``--compare-layouts`` adds batch 1 on all cores and batch B on one device over
    all cores. Then pomdp-py on the same problems, and the ratios."""
    peer_python = None if args.no_peer else find_pomdp_py(args.pomdp_py_python)
    if peer_python is None and not args.no_peer:
        raise SystemExit("speed: no pomdp-py interpreter found; pass --pomdp-py-python "
                         "(" + PEER_HELP + ") or --no-peer")
    out = {"machine": machine_info(), "pomdp_py_python": peer_python, "results": []}
    for name in args.problems.split(","):
        # pomdp-py before and after pomdpjax's parts: a shared host's speed drifts
        # over minutes, and the mean of the two brackets the same stretch of time
        def peer_run():
            if peer_python is None:
                return {"error": "--no-peer"}
            return pomdp_py(peer_python, name, args.sims, args.peer_episodes,
                            args.peer_steps if name == "rocksample" else None)

        before = peer_run()
        mine = {"batch1": _part(name, args, "batch1", cores=1),
                f"batch{args.batch}": _part(name, args, "batch", cores=None, per_device=True)}
        if args.compare_layouts:
            mine["batch1_all_cores"] = _part(name, args, "batch1", cores=None)
            mine[f"batch{args.batch}_one_device"] = _part(name, args, "batch", cores=None)
        after = peer_run()
        runs = [r for r in (before, after) if "sims_per_s" in r]
        peer = dict(after if "sims_per_s" in after else before)
        if runs:
            peer["sims_per_s"] = float(np.mean([r["sims_per_s"] for r in runs]))
            peer["sims_per_s_before_after"] = [r.get("sims_per_s") for r in (before, after)]
        row = {"pomdpjax": mine, "pomdp_py": peer}
        if "sims_per_s" in peer:
            p = peer["sims_per_s"]
            for k, v in mine.items():
                row[f"ratio_{k}_wall"] = v["sims_per_s_wall"] / p
        out["results"].append(row)
        print(json.dumps(row), file=sys.stderr)
    return out


def cmd_quality(args) -> dict:
    model = pj.make(args.env, **({"legal_moves_only": True} if args.legal_only else {}))
    kw = dict(num_sims=args.sims, max_depth=args.max_depth, exploration_const=args.c,
              num_visits_init=args.num_visits_init, reuse_tree=args.reuse_tree)
    agent = model
    if args.smart_rollout:
        # Silver & Veness's preferred-action rollout: the agent model carries the
        # history statistics it reads; the environment keeps the plain rules.
        from pomdpjax.envs import rocksample as rs

        if not isinstance(model, rs.RockSample):
            raise SystemExit("--smart-rollout is for RockSample only")
        agent = rs.with_knowledge(model)
        kw["rollout_policy"] = rs.smart_rollout(agent)
        if args.prior_visits > 0:
            from pomdpjax.solvers.tree import preferred_actions_prior

            kw["action_prior"] = preferred_actions_prior(
                lambda st: rs.preferred_actions(agent, st), args.prior_visits, args.prior_value)
    elif args.prior_visits > 0:
        raise SystemExit("--prior-visits needs --smart-rollout (RockSample's preferred actions)")
    if args.chase_rollout:
        from pomdpjax.envs import tag

        if not isinstance(model, tag.Tag):
            raise SystemExit("--chase-rollout is for Tag only")
        kw["rollout_policy"] = tag.chase_rollout(model, p_random=args.chase_p_random)
    planner = pomcp(**kw) if args.solver == "pomcp" else pouct(**kw)
    n = args.particles

    reinv = None
    if args.reinvigorate:
        from pomdpjax.envs import tag

        if not isinstance(model, tag.Tag):
            raise SystemExit("--reinvigorate is for Tag only")
        reinv = tag.reinvigorate

    def belief0(k):
        return pj.Particles.from_model(k, agent, n, reinvigorate=reinv)

    if args.exact_belief:
        if args.solver != "pouct" or reinv is not None:
            raise SystemExit("--exact-belief needs --solver pouct and no --reinvigorate")
        # the registry's exact belief: RockBelief on RockSample, a Histogram on Tag
        belief0 = pj.envs.make_exact_belief(args.env, agent)

    t0 = time.perf_counter()
    res = pj.evaluate(jax.random.key(args.seed), model, agent, belief0, planner, args.episodes,
                      args.max_steps, chunk_size=args.chunk_size)
    s = res.summary
    steps = s["total_steps"]
    return {"env": args.env, "legal_moves_only": bool(args.legal_only), "solver": args.solver, "smart_rollout": bool(args.smart_rollout),
            "chase_rollout": bool(args.chase_rollout), "reinvigorate": bool(args.reinvigorate),
            "chase_p_random": args.chase_p_random, "exact_belief": bool(args.exact_belief),
            "reuse_tree": bool(args.reuse_tree),
            "prior_visits": args.prior_visits, "prior_value": args.prior_value,
            "num_visits_init": args.num_visits_init, "sims": args.sims, "max_depth": args.max_depth,
            "exploration_const": args.c, "particles": n, "episodes": s["episodes"],
            "max_steps": args.max_steps, "mean_discounted_return": s["mean_discounted_return"],
            "stderr": s["stderr"], "mean_steps": s["mean_steps"], "compile_s": s["compile_s"],
            "run_s": s["run_s"], "plan_s_per_step": s["run_s"] / max(steps, 1),
            "sims_per_s": steps * args.sims / max(s["run_s"], 1e-9),
            "tree_full_steps": float(np.sum(res.info.get("tree_full", np.zeros(1)))),
            "wall_s": time.perf_counter() - t0}


def cmd_budget(args) -> dict:
    """Simulations that fit a wall-clock budget per step (batch 1, host-side clock)."""
    from pomdpjax.envs import rocksample as rs
    from pomdpjax.solvers.pomcp import pomcp_plan_for_time
    from pomdpjax.solvers.pouct import pouct_plan_for_time

    model = pj.make("rocksample-7-8", legal_moves_only=True)
    extra = dict(num_visits_init=1)
    if args.smart_rollout:
        model = rs.with_knowledge(model)
        extra = dict(num_visits_init=0, rollout_policy=rs.smart_rollout(model))
    if args.exact_belief:
        if args.solver != "pouct":
            raise SystemExit("--exact-belief needs --solver pouct")
        belief = rs.RockBelief.from_model(model)
    else:
        belief = pj.Particles.from_model(jax.random.key(0), model, 1000)
    plan_for_time = pomcp_plan_for_time if args.solver == "pomcp" else pouct_plan_for_time
    rows = []
    for seed in range(args.repeats):
        a, info = plan_for_time(jax.random.key(seed), model, belief, args.time_limit,
                                chunk_sims=args.chunk, max_sims=args.max_sims, max_depth=30,
                                exploration_const=5.0, **extra)
        rows.append({"num_sims": int(info["num_sims"]), "elapsed_s": info["elapsed_s"],
                     "action": int(a), "tree_full": bool(info["tree_full"])})
    return {"problem": "rocksample(7,8)", "solver": args.solver, "smart_rollout": bool(args.smart_rollout),
            "exact_belief": bool(args.exact_belief),
            "time_limit_s": args.time_limit,
            "chunk_sims": args.chunk, "runs": rows,
            "median_sims": float(np.median([r["num_sims"] for r in rows]))}


def cmd_steptime(args) -> dict:
    """Batch-1 wall time per step of POMCP with domain knowledge (RockSample's
    preferred-action rollout on the knowledge model, or Tag's chase), a fresh tree
    per step against ``reuse_tree``: one jitted ``run_episode`` of ``--steps`` steps
    per seed, compiled apart, time divided by the steps the episode took.
    ``--max-obs`` narrows the tree's observation tables."""
    rocksample = args.env.startswith("rocksample")
    if not (rocksample or args.env == "tag"):
        raise SystemExit("steptime: --env rocksample-N-K or tag")
    model = pj.make(args.env, **({"legal_moves_only": True} if rocksample else {}))
    # the registered domain-knowledge hook, as `eval --rollout knowledge` uses it
    agent, rollout = pj.envs.make_knowledge(args.env, model)
    kw = dict(exploration_const=5.0 if rocksample else 10.0,
              num_visits_init=0 if rocksample else 1, rollout_policy=rollout)
    out = {"machine": machine_info(), "env": args.env, "sims": args.sims, "steps": args.steps,
           "max_obs": args.max_obs}
    for reuse in (False, True):
        planner = pomcp(num_sims=args.sims, max_depth=30, reuse_tree=reuse,
                        max_obs=args.max_obs, **kw)
        b0 = pj.Particles.from_model(jax.random.key(0), agent, 1000)
        run = jax.jit(lambda k: pj.run_episode(k, model, agent, b0, planner, args.steps))
        t0 = time.perf_counter()
        run = run.lower(jax.random.key(0)).compile()
        compile_s = time.perf_counter() - t0
        per_step = []
        for seed in range(args.repeats):
            t0 = time.perf_counter()
            ep = run(jax.random.key(seed))
            jax.block_until_ready(ep.rewards)
            per_step.append((time.perf_counter() - t0) / max(int(ep.active.sum()), 1))
        out["reuse" if reuse else "fresh"] = {"compile_s": compile_s, "s_per_step": per_step,
                                              "median_s_per_step": float(np.median(per_step))}
    return out


def cmd_time(args) -> dict:
    """Tiger PO-UCT by wall-clock budget, batch 1: per-call wall time of
    ``--calls`` calls with ``--budget`` s (the first compiles; a planner
    compiled once keeps the later ones near the budget), then the simulations
    that fit ``--long`` s (median of ``--repeats``)."""
    from pomdpjax.solvers.pouct import pouct_plan_for_time

    model = pj.make("tiger")
    belief = pj.Histogram.from_model(model)
    kw = dict(chunk_sims=args.chunk, max_sims=args.max_sims, max_depth=10, exploration_const=50.0)

    def call(seed, budget):
        t0 = time.perf_counter()
        a, info = pouct_plan_for_time(jax.random.key(seed), model, belief, budget, **kw)
        int(a)
        return {"wall_s": time.perf_counter() - t0, "num_sims": int(info["num_sims"]),
                "elapsed_s": float(info["elapsed_s"])}

    short = [call(i, args.budget) for i in range(args.calls)]
    long = [call(100 + i, args.long) for i in range(args.repeats)]
    later = [r["wall_s"] for r in short[1:]]
    return {"machine": machine_info(), "problem": "tiger", "solver": "pouct", "max_depth": 10,
            "chunk_sims": args.chunk, "max_sims": args.max_sims, "budget_s": args.budget,
            "calls": short, "max_later_call_wall_s": max(later) if later else None,
            "long_budget_s": args.long, "long_runs": long,
            "median_sims_in_long_budget": float(np.median([r["num_sims"] for r in long]))}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="mode", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--problems", default="tiger,rocksample")
    s.add_argument("--sims", type=int, default=1000)
    s.add_argument("--batch", type=int, default=1000)
    s.add_argument("--steps", type=int, default=10, help="plan calls timed at batch 1")
    s.add_argument("--pomdp-py-python", default=None, help=PEER_HELP)
    s.add_argument("--no-peer", action="store_true", help="measure pomdpjax only (no ratios)")
    s.add_argument("--peer-episodes", type=int, default=2)
    s.add_argument("--peer-steps", type=int, default=10)
    s.add_argument("--compare-layouts", action="store_true",
                   help="also batch 1 on all cores and batch B on one device")
    sp = sub.add_parser("speed-part", help="(internal) one speed measurement")
    sp.add_argument("--part", choices=["batch1", "batch"], required=True)
    sp.add_argument("--problem", required=True)
    sp.add_argument("--sims", type=int, default=1000)
    sp.add_argument("--batch", type=int, default=1000)
    sp.add_argument("--steps", type=int, default=10)
    sp.add_argument("--cores", type=int, default=None)
    sp.add_argument("--per-device", action="store_true")
    q = sub.add_parser("quality")
    q.add_argument("--env", default="rocksample-7-8")
    q.add_argument("--solver", default="pomcp", choices=["pomcp", "pouct"])
    q.add_argument("--sims", type=int, default=1000)
    q.add_argument("--max-depth", type=int, default=30)
    q.add_argument("--c", type=float, default=5.0)
    q.add_argument("--particles", type=int, default=1000)
    q.add_argument("--episodes", type=int, default=200)
    q.add_argument("--max-steps", type=int, default=100)
    q.add_argument("--chunk-size", type=int, default=None)
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--legal-only", action="store_true",
                   help="RockSample: the model masks off-grid moves and sampling off rocks")
    q.add_argument("--num-visits-init", type=int, default=1)
    q.add_argument("--smart-rollout", action="store_true",
                   help="RockSample: Silver & Veness's preferred-action rollout "
                        "(pomdpjax.envs.rocksample.smart_rollout)")
    q.add_argument("--chase-rollout", action="store_true",
                   help="Tag: rollouts chase the simulated opponent (pomdpjax.envs.tag.chase_rollout)")
    q.add_argument("--chase-p-random", type=float, default=0.0,
                   help="Tag: probability of a uniform action in the chase rollout")
    q.add_argument("--reuse-tree", action="store_true",
                   help="keep the subtree under the real action and observation between steps")
    q.add_argument("--exact-belief", action="store_true",
                   help="plan from an exact Histogram belief (PO-UCT; enumerable models such as Tag)")
    q.add_argument("--prior-visits", type=int, default=0,
                   help="with --smart-rollout: tree prior, visits of each preferred action")
    q.add_argument("--prior-value", type=float, default=0.0,
                   help="with --prior-visits: initial Q-value of each preferred action")
    q.add_argument("--reinvigorate", action="store_true",
                   help="Tag: particle reinvigoration (pomdpjax.envs.tag.reinvigorate)")
    bgt = sub.add_parser("budget")
    bgt.add_argument("--time-limit", type=float, default=1.0)
    bgt.add_argument("--chunk", type=int, default=1000)
    bgt.add_argument("--max-sims", type=int, default=200_000)
    bgt.add_argument("--repeats", type=int, default=3)
    bgt.add_argument("--smart-rollout", action="store_true")
    bgt.add_argument("--solver", default="pomcp", choices=["pomcp", "pouct"])
    bgt.add_argument("--exact-belief", action="store_true",
                     help="with --solver pouct: RockSample's exact belief (RockBelief)")
    st = sub.add_parser("steptime")
    st.add_argument("--env", default="rocksample-7-8")
    st.add_argument("--sims", type=int, default=1000)
    st.add_argument("--steps", type=int, default=20)
    st.add_argument("--repeats", type=int, default=3)
    st.add_argument("--max-obs", type=int, default=None,
                    help="width of the observation tables (default: the tree's)")
    tm = sub.add_parser("time", help="Tiger PO-UCT by wall-clock budget: per-call wall time")
    tm.add_argument("--budget", type=float, default=0.05, help="seconds per call")
    tm.add_argument("--calls", type=int, default=5)
    tm.add_argument("--long", type=float, default=1.0, help="the budget whose simulations are counted")
    tm.add_argument("--repeats", type=int, default=3)
    tm.add_argument("--chunk", type=int, default=256)
    tm.add_argument("--max-sims", type=int, default=1_000_000)
    tm.add_argument("--cores", type=int, default=1, help="cores for XLA (batch 1 runs best on one)")
    args = p.parse_args()
    pj.runtime.xla_cpu_defaults()        # the command line's XLA:CPU settings (import sets none)
    if args.mode == "time" and args.cores:
        pj_batch.use_cores(args.cores)
    if args.mode == "speed-part":
        # before JAX creates its backend: the cores, then one device per core
        if args.cores is not None:
            pj_batch.use_cores(args.cores)
        if args.per_device:
            pj_batch.configure_host_devices()
    out = {"speed": cmd_speed, "speed-part": cmd_speed_part, "quality": cmd_quality, "budget": cmd_budget,
           "steptime": cmd_steptime, "time": cmd_time}[args.mode](args)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
