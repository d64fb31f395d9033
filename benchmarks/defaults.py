"""Which PO-UCT / POMCP defaults give a good first result: tree reuse, search depth
and exploration constant, measured on Tiger, RockSample(7,8) and Tag.

Every setting is scored by ``pomdpjax.evaluate`` (mean discounted return ± its
standard error over seeded episodes; episode ``i`` uses ``fold_in(key(seed), i)``)
with the planners of :func:`pomdpjax.solvers.pouct.pouct` and
:func:`pomdpjax.solvers.pomcp.pomcp`. The exploration constant is either a number
or ``auto``: ``R_max - R_min`` of the planner's model
(:func:`pomdpjax.solvers.scale.auto_exploration_const`; exact on Tiger and Tag,
estimated from random walks with a fixed key on RockSample).

Problems (the agent plans on the environment's domain-knowledge model where it has
one, as ``eval --rollout knowledge`` does):

* ``tiger``: PO-UCT from the exact belief, POMCP from 1,000 particles; 20 steps.
* ``rocksample``: RockSample(7,8), knowledge rollouts; PO-UCT from the exact
  ``RockBelief``, POMCP from the registry's 1,000 particles; 100 steps.
* ``tag``: Tag, chase rollouts; PO-UCT from the exact histogram, POMCP from the
  registry's particles (with reinvigoration); 100 steps.

With ``--pomdp-py-python`` pointing at an interpreter that has pomdp-py, pomdp-py's
POUCT runs Tiger at 1,000 simulations, depth 3, c = 50 (its own tree reuse) in the
same invocation, through ``../shared/anchors/pomdp_py_bench.py``'s episode
function, in a child process started first and collected last.

Usage (prints one JSON object per setting, then a summary object)::

    .venv/bin/python benchmarks/defaults.py --problems tiger --episodes 500
    .venv/bin/python benchmarks/defaults.py --problems rocksample,tag --episodes 100 --sims 500
    .venv/bin/python benchmarks/defaults.py --problems tiger --only pouct --settings T3auto,F10c50
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from _machine import machine_info

ROOT = Path(__file__).resolve().parents[1]
ANCHOR = ROOT / ".." / "shared" / "anchors" / "pomdp_py_bench.py"

#: Per problem: steps per episode, and the settings ``(reuse, depth, c)`` tried,
#: named ``T3auto`` (reuse, depth 3, auto c) / ``F10c50`` (fresh, depth 10, c = 50).
PROBLEMS = {
    "tiger": dict(max_steps=20, grid=["F20c1.41", "F10c50", "F3c50", "F3auto", "F10auto",
                                      "T3c50", "T3auto", "T10c50", "T10auto", "T20auto",
                                      "T3c1.41"]),
    "rocksample": dict(max_steps=100, grid=["F30c5", "T30c5", "F30auto", "T30auto",
                                            "T10auto", "T30c1.41"]),
    "tag": dict(max_steps=100, grid=["F30c10", "T30c10", "F30auto", "T30auto", "T10auto",
                                     "T30c1.41"]),
}


def parse_setting(name: str) -> tuple[bool, int, str]:
    """``"T3auto"`` -> ``(True, 3, "auto")``; ``"F10c50"`` -> ``(False, 10, "50")``."""
    if name[0] not in "TF":
        raise ValueError(f"setting {name!r} must start with T (reuse) or F (fresh)")
    rest = name[1:]
    digits = len(rest) - len(rest.lstrip("0123456789"))
    depth, c = int(rest[:digits]), rest[digits:]
    if c != "auto":
        if not c.startswith("c"):
            raise ValueError(f"setting {name!r}: expected 'auto' or c<number> after the depth")
        c = c[1:]
        float(c)
    return name[0] == "T", depth, c


def build(problem: str, key):
    """``(env_model, agent_model, beliefs, rollout, auto_c)`` for a problem;
    ``beliefs`` maps "pouct" / "pomcp" to the initial belief each plans from."""
    import jax

    import pomdpjax as pj
    from pomdpjax import envs
    from pomdpjax.beliefs import Particles
    from pomdpjax.solvers.scale import auto_exploration_const

    k_b, k_c = jax.random.split(key)
    if problem == "tiger":
        env = agent = pj.make("tiger")
        rollout = None
        beliefs = {"pouct": pj.Histogram.from_model(agent),
                   "pomcp": Particles.from_model(k_b, agent, 1000)}
    else:
        name = "rocksample-7-8" if problem == "rocksample" else "tag"
        env = pj.make(name)
        agent, rollout = envs.make_knowledge(name, env)
        beliefs = {"pouct": envs.make_exact_belief(name, agent),
                   "pomcp": envs.make_belief(name, k_b, agent)}
    return env, agent, beliefs, rollout, auto_exploration_const(agent, k_c)


def run_setting(problem, planner_name, setting, sims, episodes, seed, built) -> dict:
    import jax

    import pomdpjax as pj
    from pomdpjax.solvers.pomcp import pomcp
    from pomdpjax.solvers.pouct import pouct

    env, agent, beliefs, rollout, auto_c = built
    reuse, depth, c = parse_setting(setting)
    const = auto_c if c == "auto" else float(c)
    make = pouct if planner_name == "pouct" else pomcp
    planner = make(sims, max_depth=depth, exploration_const=const, reuse_tree=reuse,
                   rollout_policy=rollout)
    t0 = time.perf_counter()
    res = pj.evaluate(jax.random.key(seed), env, agent, beliefs[planner_name], planner,
                      num_episodes=episodes, max_steps=PROBLEMS[problem]["max_steps"])
    s = res.summary
    return {"problem": problem, "planner": planner_name, "setting": setting, "reuse_tree": reuse,
            "max_depth": depth, "exploration_const": round(const, 4), "c_rule": c,
            "sims": sims, "episodes": episodes, "max_steps": PROBLEMS[problem]["max_steps"],
            "mean": round(float(s["mean_discounted_return"]), 3),
            "stderr": round(float(s["stderr"]), 3),
            "tree_full_steps": int(s.get("tree_full_steps", 0) or 0),
            "compile_s": round(float(s.get("compile_s", float("nan"))), 1),
            "wall_s": round(time.perf_counter() - t0, 1)}


PEER = """
import json, math, sys
sys.path.insert(0, {anchors!r})
from pomdp_py_bench import tiger_episode
rets = [tiger_episode({sims}, {depth}, {steps}, seed)[2] for seed in range({episodes})]
m = sum(rets) / len(rets)
sd = math.sqrt(sum((r - m) ** 2 for r in rets) / (len(rets) - 1))
import pomdp_py
print(json.dumps({{"system": "pomdp-py " + getattr(pomdp_py, "__version__", "?"),
                  "mean": m, "stderr": sd / math.sqrt(len(rets)), "episodes": len(rets)}}))
"""


def start_peer(python: str, sims: int, depth: int, episodes: int):
    """pomdp-py's POUCT on Tiger (c = 50, its tree kept between steps) as a child
    process, or ``None`` with the reason when it cannot run."""
    if not Path(python).exists() or not ANCHOR.exists():
        return None, f"pomdp-py not run: {python} or {ANCHOR} missing"
    code = PEER.format(anchors=str(ANCHOR.resolve().parent), sims=sims, depth=depth, steps=20,
                       episodes=episodes)
    proc = subprocess.Popen([python, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    return proc, None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problems", default="tiger", help="comma-separated: tiger, rocksample, tag")
    p.add_argument("--only", default="pouct,pomcp", help="planners: pouct, pomcp")
    p.add_argument("--settings", default=None,
                   help="comma-separated settings (T3auto, F10c50, ...); default: each problem's grid")
    p.add_argument("--sims", type=int, default=1000)
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", default=None, help="persistent compilation cache folder")
    p.add_argument("--pomdp-py-python", default="/tmp/pomdp-py-venv/bin/python")
    p.add_argument("--peer-episodes", type=int, default=100)
    p.add_argument("--peer-depth", type=int, default=3)
    args = p.parse_args(argv)

    import jax

    from pomdpjax.batch import enable_compilation_cache

    if args.cache:
        enable_compilation_cache(args.cache)
    problems = args.problems.split(",")
    peer, peer_err = (None, None)
    if "tiger" in problems and args.peer_episodes > 0:
        peer, peer_err = start_peer(args.pomdp_py_python, args.sims, args.peer_depth,
                                    args.peer_episodes)
    rows = []
    for problem in problems:
        if problem not in PROBLEMS:
            raise SystemExit(f"--problems: unknown {problem!r}; valid: {', '.join(PROBLEMS)}")
        built = build(problem, jax.random.key(args.seed + 1))
        grid = args.settings.split(",") if args.settings else PROBLEMS[problem]["grid"]
        for planner_name in args.only.split(","):
            for setting in grid:
                row = run_setting(problem, planner_name, setting, args.sims, args.episodes,
                                  args.seed, built)
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = {"machine": machine_info(), "rows": len(rows)}
    if peer is not None:
        out, err = peer.communicate(timeout=3600)
        summary["pomdp_py_tiger"] = (json.loads(out.strip().splitlines()[-1]) if peer.returncode == 0
                                     else {"error": err.strip().splitlines()[-1:]})
        summary["pomdp_py_tiger"].update(sims=args.sims, max_depth=args.peer_depth,
                                         exploration_const=50, reuse_tree=True)
    elif peer_err:
        summary["pomdp_py_tiger"] = {"error": peer_err}
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
