"""2D multi-object search (MOS): pomdpjax's PO-UCT against pomdp-py's own MOS code.

    .venv/bin/python benchmarks/object_search.py --pomdp-py-python PATH \
        [--worlds 20 --sims 400 --time-per-step 1.0 --time-worlds 20 --batch 1000] \
        [--modes sims,time,batch,peer] [--peer-results DIR] [--out FILE]

World ``i`` is pomdp-py's ``random_world(size, size, targets, obstacles)`` after
``random.seed(i)`` (:func:`pomdpjax.envs.mos.make_random_mos`, whose defaults are
the peer's settings: laser fov 90, range 1-4, angle increment 0.5, no occlusion,
sigma 0.05, epsilon 0.95, discount 0.99, stop after as many Finds as targets).
The environment starts from the world's true state
(:func:`~pomdpjax.envs.mos.environment`), the agent from a uniform prior
(:func:`~pomdpjax.envs.mos.agent`) held as exact per-target histograms
(:class:`~pomdpjax.beliefs.objects.ObjectHistograms`). PO-UCT as pomdp-py's MOS
demo: depth 10, discount 0.99, exploration constant 1000, uniform random rollouts
over the legal actions.

Modes (``--modes``, comma-separated):

* ``sims``: equal simulations. PO-UCT with ``num_sims = --sims`` and the tree kept
  between steps (``reuse_tree=True``, as pomdp-py), one episode per world, all
  ``--worlds`` worlds in one jitted ``vmap`` of :func:`pomdpjax.run_episode`
  over the stacked models and beliefs (compile time reported apart).
* ``time``: equal wall time. :func:`pomdpjax.solvers.pouct.pouct_for_time` with
  ``--time-per-step`` seconds a step, worlds ``0 .. --time-worlds - 1`` one at a
  time, stepped from Python (the budget is wall-clock). The timed planner
  searches a fresh tree each step (it does not keep the tree, pomdp-py does).
* ``batch``: simulations per second of ``plan`` calls (run time, no compile):
  batch 1 (``--batch1-calls`` successive calls on one world's initial belief in
  one jitted scan, on the first device) and batch B (``vmap(plan)`` over the
  initial beliefs of worlds ``0 .. B-1``, split evenly over the process's
  devices, one per core: one program compiled once and loaded on each device,
  dispatched together, as the main job runs), ``--sims`` simulations a call.
  Take batch 1 from a ``--cores 1`` run: one program runs fastest on one core.
* ``peer``: pomdp-py's runs, by ``../shared/anchors/pomdp_py_mos.py`` in the
  interpreter ``--pomdp-py-python`` (equal simulations, then equal time), or
  read from ``--peer-results DIR`` (``sims{N}.jsonl`` and ``time{T}s.jsonl``:
  the anchor's own output lines; each must end with its summary line, unless
  ``--allow-partial-peer``: then the worlds recorded so far, marked
  ``complete: false``, and a missing file is skipped).

``--ours-results FILE`` reuses pomdpjax's measurements from an earlier output of
this script and adds the peer and the comparisons (for a peer run that finishes
later). Comparisons are on the worlds both ran: the difference of mean
discounted returns with the standard error of the difference (and the paired
one); speed ratios are ours over the peer's mean rate over its worlds (the
anchor's summary) and over its fastest world's (the peer's rate falls on a
loaded host).

The process runs on ``--cores`` cores (default 1: pomdp-py runs on one, and
PO-UCT at batch 1 is fastest on one). Prints one JSON object (per-world rows,
summaries, ratios ours / pomdp-py, the stated targets met or missed, the
process's cold time to its first result, the load average at start and end) and
writes it to ``--out``.
"""
from __future__ import annotations

import time

_T0 = time.perf_counter()           # cold-process clock: before jax is imported

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from types import SimpleNamespace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ANCHOR = ROOT / ".." / "shared" / "anchors" / "pomdp_py_mos.py"
DEPTH, GAMMA, C = 10, 0.99, 1000.0
MODES = ("sims", "time", "batch", "peer")


# ----- worlds --------------------------------------------------------------------------

def worlds(n: int, size: int, targets: int, obstacles: int) -> tuple[list, list]:
    """(environment models, agent models) of worlds ``0 .. n-1``, ``world=None``
    so that worlds of one size share one structure (they differ in leaves only)."""
    from pomdpjax.envs import mos

    envs, agents = [], []
    for i in range(n):
        m = dataclasses.replace(mos.make_random_mos(size, size, targets, obstacles, seed=i),
                                world=None)
        envs.append(mos.environment(m))
        agents.append(mos.agent(m))
    return envs, agents


def stack(trees: list):
    """The pytrees ``trees`` (one structure) stacked on a new leading axis."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trees)


def initial_beliefs(agents_stacked):
    """ObjectHistograms of each stacked agent model's uniform prior (vmapped)."""
    import jax
    from pomdpjax.beliefs.objects import ObjectHistograms

    return jax.vmap(ObjectHistograms.from_model)(agents_stacked)


def planner(sims: int, max_obs: int | None, reuse_tree: bool = True):
    from pomdpjax.solvers.pouct import pouct

    return pouct(num_sims=sims, max_depth=DEPTH, exploration_const=C, discount=GAMMA,
                 max_obs=max_obs, reuse_tree=reuse_tree)


def summary(rows: list[dict]) -> dict:
    """Success rate, mean steps, mean discounted return and its standard error."""
    n = len(rows)
    d = np.array([r["discounted_return"] for r in rows], float)
    return {"worlds": n,
            "success_rate": float(np.mean([r["found"] == r["targets"] for r in rows])),
            "mean_steps": float(np.mean([r["steps"] for r in rows])),
            "mean_discounted_return": float(d.mean()),
            "stderr": float(d.std(ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
            "mean_undiscounted_return": float(np.mean([r["undiscounted_return"] for r in rows]))}


def settings_check(size: int, targets: int, obstacles: int) -> dict:
    """make_random_mos's defaults against the peer's settings (laser fov 90, range
    (1, 4), angle increment 0.5 degrees, no occlusion, sigma 0.05, epsilon 0.95,
    discount 0.99, stop after as many Finds as targets, move -2, Look -1, Find +-1000)."""
    from pomdpjax.envs import mos

    m = mos.make_random_mos(size, size, targets, obstacles, seed=0)
    cfg = mos.parse_sensor(m.world.sensor or mos.DEFAULT_SENSOR)
    ours = {"sensor": [cfg.kind, cfg.fov, cfg.min_range, cfg.max_range, cfg.angle_increment,
                       cfg.occlusion],
            "sigma": round(float(m.sigma), 6), "epsilon": round(float(m.epsilon), 6),
            "discount": m.discount, "stop_after_finds": m.stop_after_finds,
            "costs": [float(m.move_cost), float(m.look_cost), float(m.find_reward)],
            "agent_prior": mos.agent(m).prior}
    peer = {"sensor": ["laser", 90.0, 1.0, 4.0, 0.5, False], "sigma": 0.05, "epsilon": 0.95,
            "discount": 0.99, "stop_after_finds": True, "costs": [2.0, 1.0, 1000.0],
            "agent_prior": "uniform"}
    return {"ours": ours, "peer": peer,
            "mismatches": sorted(k for k in peer if ours[k] != peer[k])}


# ----- ours: equal simulations -----------------------------------------------------------

def equal_sims(args, envs, agents) -> dict:
    """All worlds' episodes in one jitted vmap of run_episode; compile apart."""
    import jax
    import pomdpjax as pj

    n = len(envs)
    env_s, ag_s = stack(envs), stack(agents)
    b0 = initial_beliefs(ag_s)
    pl = planner(args.sims, args.max_obs)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(args.seed), i))(np.arange(n))
    run = jax.jit(jax.vmap(lambda k, e, a, b: pj.run_episode(k, e, a, b, pl, args.max_steps)))
    t0 = time.perf_counter()
    run = run.lower(keys, env_s, ag_s, b0).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ep = jax.block_until_ready(run(keys, env_s, ag_s, b0))
    run_s = time.perf_counter() - t0
    steps = np.asarray(ep.steps)
    last = np.maximum(steps - 1, 0)
    found_all = np.asarray(ep.observations.objects.found)              # [n, T, targets]
    found = found_all[np.arange(n), last].sum(-1)
    sims = np.asarray(ep.info["num_sims"]).sum()
    rows = [{"world": i, "found": int(found[i]), "targets": int(envs[i].n_targets),
             "steps": int(steps[i]), "undiscounted_return": float(ep.undiscounted_return[i]),
             "discounted_return": float(ep.discounted_return[i]),
             "obs_overflow_per_step": float(np.asarray(ep.info["obs_overflow"])[i].sum() / max(steps[i], 1)),
             "tree_full_steps": int(np.asarray(ep.info["tree_full"])[i].sum())} for i in range(n)]
    return {"planner": {"solver": "pouct", "num_sims": args.sims, "max_depth": DEPTH,
                        "exploration_const": C, "discount": GAMMA, "reuse_tree": True,
                        "max_obs": args.max_obs, "rollout": "uniform over legal actions"},
            "max_steps": args.max_steps, "compile_s": compile_s, "run_s": run_s,
            "episode_sims_per_s": float(sims / run_s), "rows": rows, "summary": summary(rows),
            "note": ("episode_sims_per_s: all worlds' simulations over the batched episode run "
                     "(planning, belief updates and environment steps included)")}


# ----- ours: equal wall time -------------------------------------------------------------

def _time_fns(envs):
    import jax

    start = jax.jit(lambda k, e: e.init_state(k))
    step = jax.jit(lambda k, e, s, a: e.step(k, s, a))
    return start, step


def timed_episode(key, env, agent, belief, tp, fns, max_steps: int) -> dict:
    """One episode with host-side planning by the clock."""
    import jax

    start, step = fns
    k_s, k_p, k_run = jax.random.split(key, 3)
    state = start(k_s, env)
    ps = tp.init(k_p, agent, belief)
    disc = ret = 0.0
    steps, done, sims, plan_s = 0, False, [], 0.0
    while steps < max_steps and not done:
        k_plan, k_env, k_upd = jax.random.split(jax.random.fold_in(k_run, steps), 3)
        action, ps, info = tp.plan(k_plan, agent, belief, ps)
        plan_s += float(info["elapsed_s"])
        out = step(k_env, env, state, action)
        belief, ps = tp.update(k_upd, agent, belief, ps, action, out.observation)
        r = float(out.reward)
        disc += GAMMA ** steps * r
        ret += r
        sims.append(int(info["num_sims"]))
        state, done, steps = out.next_state, bool(out.done), steps + 1
    found = int(np.asarray(state.objects.found).sum())
    return {"found": found, "steps": steps, "undiscounted_return": ret,
            "discounted_return": disc, "sims_per_step": float(np.mean(sims)) if sims else 0.0,
            "sims_per_s": float(sum(sims) / plan_s) if plan_s else 0.0}


def equal_time(args, envs, agents) -> dict:
    """Worlds 0 .. time_worlds-1, one at a time, --time-per-step s a step."""
    import jax
    from pomdpjax.beliefs.objects import ObjectHistograms
    from pomdpjax.solvers.pouct import pouct_for_time

    tp = pouct_for_time(args.time_per_step, chunk_sims=args.chunk_sims,
                        max_sims=args.time_max_sims, max_depth=DEPTH, exploration_const=C,
                        discount=GAMMA, max_obs=args.max_obs)
    fns = _time_fns(envs)
    t0 = time.perf_counter()            # compile: one step of world 0
    timed_episode(jax.random.key(0), envs[0], agents[0], ObjectHistograms.from_model(agents[0]),
                  tp, fns, 1)
    warmup_s = time.perf_counter() - t0
    rows = []
    for i in range(min(args.time_worlds, len(envs))):
        t = time.perf_counter()
        r = timed_episode(jax.random.fold_in(jax.random.key(args.seed + 1), i), envs[i],
                          agents[i], ObjectHistograms.from_model(agents[i]), tp, fns,
                          args.max_steps)
        rows.append({"world": i, "targets": int(envs[i].n_targets), **r,
                     "wall_s": time.perf_counter() - t})
        print(json.dumps({"time_world": rows[-1]}), file=sys.stderr, flush=True)
    s = summary(rows)
    s["mean_sims_per_step"] = float(np.mean([r["sims_per_step"] for r in rows]))
    return {"planner": {"solver": "pouct_for_time", "time_per_step_s": args.time_per_step,
                        "chunk_sims": args.chunk_sims, "max_sims": args.time_max_sims,
                        "max_depth": DEPTH, "exploration_const": C, "discount": GAMMA,
                        "reuse_tree": False, "max_obs": args.max_obs},
            "max_steps": args.max_steps, "warmup_s": warmup_s, "rows": rows, "summary": s,
            "note": "the timed planner searches a fresh tree each step (pomdp-py keeps it)"}


# ----- ours: simulations per second ------------------------------------------------------

def _timed(fn, *xs, repeats: int = 3) -> float:
    """Best of ``repeats`` wall times of ``fn(*xs)``, waited to completion."""
    import jax

    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*xs))
        best = min(best, time.perf_counter() - t)
    return best


def speed(args) -> dict:
    """Simulations per second of plan calls at batch 1 and batch B (run time)."""
    import jax

    from pomdpjax.batch import load_on_devices
    import jax.numpy as jnp

    pl = planner(args.sims, args.max_obs, reuse_tree=False)
    out = {"num_sims": args.sims, "max_obs": args.max_obs}
    # batch 1: successive plan calls on world 0's prior in one jitted scan
    envs, agents = worlds(1, args.size, args.targets, args.obstacles)
    ag = agents[0]
    b = initial_beliefs(stack([ag]))
    b = jax.tree_util.tree_map(lambda x: x[0], b)

    def many(keys, model, belief):
        def body(c, k):
            a, _, info = pl.plan(k, model, belief, ())
            return c + info["num_sims"], a
        return jax.lax.scan(body, jnp.zeros((), jnp.int32), keys)

    keys = jax.random.split(jax.random.key(1), args.batch1_calls)
    t0 = time.perf_counter()
    f1 = jax.jit(many).lower(keys, ag, b).compile()
    c1 = time.perf_counter() - t0
    n1 = int(f1(keys, ag, b)[0])
    w1 = _timed(f1, keys, ag, b)
    out["batch1"] = {"plan_calls": args.batch1_calls, "sims_per_s": n1 / w1,
                     "s_per_plan_call": w1 / args.batch1_calls, "compile_s": c1}
    # batch B: vmap(plan) over B worlds' priors, one program per device (one device
    # per core with --cores N): compiled once, loaded on the other devices, as the
    # main job does (pomdpjax.batch.compile_per_device)
    devices = jax.local_devices()
    if args.batch % len(devices):
        raise SystemExit(f"--batch {args.batch} must be a multiple of the {len(devices)} devices")
    per = args.batch // len(devices)
    t0 = time.perf_counter()
    _, agents = worlds(args.batch, args.size, args.targets, args.obstacles)
    ag_s = stack(agents)
    bs = initial_beliefs(ag_s)
    build_s = time.perf_counter() - t0

    def one(k, model, belief):
        a, _, info = pl.plan(k, model, belief, ())
        return a, info["num_sims"]

    keys = jax.random.split(jax.random.key(2), args.batch)
    part = lambda x, i: x[i * per:(i + 1) * per]          # noqa: E731
    place = [SimpleNamespace(device=d, args=jax.device_put(
        jax.tree_util.tree_map(lambda x: part(x, i), (keys, ag_s, bs)), d))
        for i, d in enumerate(devices)]
    t0 = time.perf_counter()
    compiled = load_on_devices(lambda it: jax.jit(jax.vmap(one)).lower(*it.args),
                               place[0], place[1:], fallback=False)
    cb = time.perf_counter() - t0

    def run():
        return [f(*it.args) for f, it in zip(compiled, place)]     # asynchronous dispatch

    nb = int(sum(np.asarray(o[1]).sum() for o in run()))
    wb = _timed(run, repeats=2)
    out[f"batch{args.batch}"] = {"batch": args.batch, "devices": len(devices),
                                 "sims_per_s": nb / wb, "s_per_call": wb, "compile_s": cb,
                                 "build_worlds_s": build_s}
    return out


# ----- the peer --------------------------------------------------------------------------

def parse_peer(lines: list[str], what: str, partial: bool = False) -> dict:
    """The anchor's JSON lines: episode rows, then the summary line (required
    unless ``partial``: then the rows so far, marked ``complete: false``)."""
    recs = [json.loads(x) for x in lines if x.strip().startswith("{")]
    complete = bool(recs) and "success_rate" in recs[-1]
    rows = [r for r in recs if "world" in r]
    if not complete and partial and not rows:
        return {"complete": False, "no_worlds_yet": what}
    if not complete and not partial:
        raise SystemExit(f"peer {what}: no summary line (the run is incomplete; "
                         "--allow-partial-peer compares on the worlds done so far)")
    s = summary(rows)
    s["anchor_summary"] = recs[-1] if complete else None
    s["sims_per_s"] = float(np.mean([r["sims_per_s"] for r in rows]))
    return {"rows": rows, "summary": s, "complete": complete}


def peer_results(args) -> dict:
    """pomdp-py at equal simulations and equal time: recorded or run now."""
    runs = {"sims": (f"sims{args.sims}.jsonl", ["--sims", str(args.sims)]),
            "time": (f"time{args.time_per_step:g}s.jsonl",
                     ["--planning-time", str(args.time_per_step)])}
    out = {}
    for name, (fname, extra) in runs.items():
        if args.peer_results:
            path = Path(args.peer_results) / fname
            if not path.exists():
                if args.allow_partial_peer:
                    out[name] = {"missing": str(path)}
                    continue
                raise SystemExit(f"--peer-results: {path} not found")
            res = parse_peer(path.read_text().splitlines(), str(path), args.allow_partial_peer)
            res["source"] = str(path)
            res["recorded_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                               time.gmtime(path.stat().st_mtime))
        else:
            worlds_n = args.worlds if name == "sims" else args.time_worlds
            cmd = [args.pomdp_py_python, str(ANCHOR), "--worlds", str(worlds_n), "--max-steps",
                   str(args.max_steps), "--size", str(args.size), "--targets",
                   str(args.targets), "--obstacles", str(args.obstacles)] + extra
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
            res = parse_peer(p.stdout.splitlines(), " ".join(cmd))
            res["source"] = " ".join(cmd)
            res["wall_s"] = time.perf_counter() - t0
        out[name] = res
    if args.peer_results and (Path(args.peer_results) / "load_start.txt").exists():
        out["load_start_txt"] = (Path(args.peer_results) / "load_start.txt").read_text()
    return out


# ----- comparisons -----------------------------------------------------------------------

def compare(ours: dict, peer: dict) -> dict:
    """Ours minus pomdp-py on the worlds both ran: means, the standard error of the
    difference of independent means, and the paired one (same worlds)."""
    pr = {r["world"]: r for r in peer["rows"]}
    common = [r for r in ours["rows"] if r["world"] in pr]
    if len(common) < 2:
        return {"worlds": len(common)}
    a = np.array([r["discounted_return"] for r in common])
    b = np.array([pr[r["world"]]["discounted_return"] for r in common])
    n = len(common)
    se = float(np.sqrt(a.var(ddof=1) / n + b.var(ddof=1) / n))
    d = a - b
    po = summary([pr[r["world"]] for r in common])
    return {"worlds": n, "peer_complete": peer.get("complete", True), "ours_mean": float(a.mean()), "peer_mean": float(b.mean()),
            "diff": float(d.mean()), "se_diff": se,
            "se_diff_paired": float(d.std(ddof=1) / np.sqrt(n)),
            "ours_success_rate": summary(common)["success_rate"],
            "peer_success_rate": po["success_rate"],
            "ours_mean_steps": summary(common)["mean_steps"], "peer_mean_steps": po["mean_steps"]}


def targets(out: dict) -> dict:
    """The stated targets, met or missed (None: not measured)."""
    res = {}
    q = out.get("compare_sims")
    res["equal_sims_quality_within_1se_or_better"] = (
        None if not q or "diff" not in q else bool(q["diff"] >= -q["se_diff"]))
    t = out.get("compare_time")
    res["equal_time_clearly_better"] = (
        None if not t or "diff" not in t else bool(t["diff"] > 2 * t["se_diff"]))
    r = out.get("ratios", {})
    res["sims_per_s_batch1_ge_30x"] = None if "batch1" not in r else bool(r["batch1"] >= 30)
    rb = [v for k, v in r.items() if k.startswith("batch") and k[5:].isdigit() and k != "batch1"]
    res["sims_per_s_batchB_ge_300x"] = None if not rb else bool(rb[0] >= 300)
    fb = [v for k, v in r.items() if k.endswith("_vs_peer_fastest_world")]
    res["same_vs_peer_fastest_world"] = None if len(fb) < 2 else {
        "batch1_ge_30x": bool(fb[0] >= 30), "batchB_ge_300x": bool(fb[1] >= 300)}
    res["rules"] = ("quality: ours - peer >= -se_diff (se of the difference of the two means); "
                    "equal time: ours - peer > 2 se_diff; speed: ratio ours / peer sims_per_s")
    return res


# ----- command line ----------------------------------------------------------------------

def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--pomdp-py-python", default=None,
                   help="pomdp-py's interpreter (a virtual environment with pomdp-py, pygame "
                        "and opencv-python-headless); needed for the peer unless "
                        "--peer-results or --no-peer")
    p.add_argument("--no-peer", action="store_true", help="skip pomdp-py (no ratios)")
    p.add_argument("--peer-results", default=None,
                   help="a folder of the anchor's recorded JSONL (sims{N}.jsonl, time{T}s.jsonl)")
    p.add_argument("--allow-partial-peer", action="store_true",
                   help="with --peer-results: compare on the worlds recorded so far when a "
                        "run has no summary line yet (marked complete: false)")
    p.add_argument("--ours-results", default=None,
                   help="an earlier output of this script: its measurements of pomdpjax are "
                        "reused (modes sims, time, batch are not run again) and compared "
                        "with the peer")
    p.add_argument("--worlds", type=int, default=20)
    p.add_argument("--size", type=int, default=10)
    p.add_argument("--targets", type=int, default=3)
    p.add_argument("--obstacles", type=int, default=10)
    p.add_argument("--sims", type=int, default=400, help="simulations a step (equal sims)")
    p.add_argument("--time-per-step", type=float, default=1.0, help="seconds a step (equal time)")
    p.add_argument("--time-worlds", type=int, default=20, help="worlds run at equal time")
    p.add_argument("--time-max-sims", type=int, default=200_000,
                   help="cap on one timed step's simulations (the tree's capacity)")
    p.add_argument("--chunk-sims", type=int, default=256, help="simulations between clock checks")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--batch", type=int, default=1000, help="worlds planning at once (speed)")
    p.add_argument("--batch1-calls", type=int, default=10, help="plan calls timed at batch 1")
    p.add_argument("--max-obs", type=int, default=None,
                   help="observation-table width of the tree (default: the tree's, 16)")
    p.add_argument("--modes", default="sims,time,batch,peer")
    p.add_argument("--cores", type=int, default=1, help="cores this process runs on")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the JSON here too")
    args = p.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad:
        p.error(f"--modes: unknown {bad}; expected a comma-separated subset of {list(MODES)}")
    if "peer" in modes and args.no_peer:
        modes.remove("peer")
    if "peer" in modes and not (args.peer_results or args.pomdp_py_python):
        p.error("the peer needs --pomdp-py-python PATH or --peer-results DIR (or --no-peer)")
    for name in ("worlds", "sims", "time_worlds", "max_steps", "batch", "batch1_calls", "cores"):
        if getattr(args, name) <= 0:
            p.error(f"--{name.replace('_', '-')} must be a positive integer")
    if not args.time_per_step > 0:
        p.error("--time-per-step must be positive")
    args.modes = modes
    return args


def main(argv=None):
    load_start = os.getloadavg()
    args = parse_args(argv)
    import pomdpjax as pj

    pj.runtime.use_cores(args.cores)      # before JAX creates its backend
    pj.runtime.configure_host_devices(args.cores)  # one device per core (batch B)
    pj.runtime.xla_cpu_defaults()
    from _machine import emit, machine_info

    out = {"machine": machine_info(), "cores": args.cores, "load_avg_start": list(load_start),
           "settings": {k: v for k, v in vars(args).items() if k != "out"},
           "settings_check": settings_check(args.size, args.targets, args.obstacles)}
    first = None
    if args.ours_results:
        prev = json.loads(Path(args.ours_results).read_text())
        for k in ("equal_sims", "speed", "equal_time"):
            if k in prev:
                out[k] = prev[k]
        out["ours_from"] = {"file": args.ours_results, "machine": prev.get("machine"),
                            "load_avg_start": prev.get("load_avg_start"),
                            "load_avg_end": prev.get("load_avg_end"),
                            "cold_s_to_first_result": prev.get("cold_s_to_first_result"),
                            "wall_s": prev.get("wall_s")}
        args.modes = [m for m in args.modes if m == "peer"]
    need_worlds = max(args.worlds, args.time_worlds if "time" in args.modes else 0)
    if {"sims", "time"} & set(args.modes):
        envs, agents = worlds(need_worlds, args.size, args.targets, args.obstacles)
    if "sims" in args.modes:
        out["equal_sims"] = equal_sims(args, envs[:args.worlds], agents[:args.worlds])
        first = first or time.perf_counter() - _T0
        print(json.dumps({"equal_sims": out["equal_sims"]["summary"]}), file=sys.stderr, flush=True)
    if "batch" in args.modes:
        out["speed"] = speed(args)
        first = first or time.perf_counter() - _T0
        print(json.dumps({"speed": out["speed"]}), file=sys.stderr, flush=True)
    if "time" in args.modes:
        out["equal_time"] = equal_time(args, envs, agents)
        first = first or time.perf_counter() - _T0
    if "peer" in args.modes:
        out["pomdp_py"] = peer_results(args)
        peer = out["pomdp_py"]
        if "equal_sims" in out and "rows" in peer["sims"]:
            out["compare_sims"] = compare(out["equal_sims"], out["pomdp_py"]["sims"])
        if "equal_time" in out and "rows" in peer["time"]:
            out["compare_time"] = compare(out["equal_time"], out["pomdp_py"]["time"])
            out["compare_time"]["ours_mean_sims_per_step"] = out["equal_time"]["summary"]["mean_sims_per_step"]
            out["compare_time"]["peer_approx_sims_per_step"] = (
                out["pomdp_py"]["time"]["summary"]["sims_per_s"] * args.time_per_step)
        if "speed" in out and "rows" in peer["sims"]:
            p = out["pomdp_py"]["sims"]["summary"]["sims_per_s"]
            out["ratios"] = {k: v["sims_per_s"] / p for k, v in out["speed"].items()
                             if isinstance(v, dict)}
            fast = max(r["sims_per_s"] for r in out["pomdp_py"]["sims"]["rows"])
            for k, v in out["speed"].items():
                if isinstance(v, dict):
                    out["ratios"][f"{k}_vs_peer_fastest_world"] = v["sims_per_s"] / fast
            out["ratios"]["peer_sims_per_s"] = p
            out["ratios"]["peer_fastest_world_sims_per_s"] = fast
            out["ratios"]["peer_sims_per_s_from"] = ("the peer's equal-simulations run: the mean "
                                                     "of its worlds' rates (the anchor's summary), "
                                                     "and its fastest world's")
        out["targets"] = targets(out)
    out["cold_s_to_first_result"] = first
    out["wall_s"] = time.perf_counter() - _T0
    out["load_avg_end"] = list(os.getloadavg())
    emit(out, args.out)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
