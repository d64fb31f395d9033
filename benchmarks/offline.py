"""Point-based value iteration against SARSOP's reference bounds (prints JSON).

For every file of ``../shared/data/pomdp`` with reference values in REFERENCE.md,
PBVI runs once *cold* (a fresh process state: compilation included, as a user
running ``pomdpjax solve`` sees it) and then *warm* (same seed): run time alone,
every function already compiled. A rerun with the same seed can still take a path
the cold run did not (the sawtooth's share of the time is counted in seconds, so
a faster run schedules its upper backups differently) and compile new shapes, so
warm runs are repeated (``--warm-tries``) until one compiles nothing (JAX's
``backend_compile`` events, counted with ``jax.monitoring``); that run is the
warm row, and the earlier ones are listed with their compilation counts (before
2026-12-19 the first rerun was reported, compilations included: RockSample_7_8's
5 compilations took 2.9 s of its 6.3 s). When the cold run stopped at the cap, a
warm-up run of 1.5 times the cap first compiles the shapes that the faster warm
run reaches. For each of SARSOP's 1 s, 10 s and 60 s lower bounds it reports the first
time PBVI's lower bound at ``b0`` reached it (``null``: not within the cap) and
the ratio to SARSOP's time (history seconds: wall time, compilation included).
Each run is capped at ``--cap`` seconds of solving (PBVI's time limit leaves
compilation out; a row's ``solver_compile_s`` is PBVI's own count of it, next to
``compile_s`` from JAX's backend events) and stops early once the 60 s bound is
reached. Then the final policy is simulated
(``pomdpjax.simulate.evaluate`` with a Histogram belief) and its mean discounted
return is compared with the bound.

``--backend`` sets ``pbvi``'s backend (default ``auto``: the NumPy host path for
the files up to RockSample_7_8's size, which compiles nothing, so its warm and
cold runs differ only by the seed's path; ``xla`` for the compiled kernels).

The path to a bound depends on the seed (which beliefs the trajectories find,
and so when the lower bound jumps): TagAvoid's 1 s bound took 1.0-3.2 s warm
over seeds 0-5 on one host. So ``--seeds N`` (default 5) also runs seeds 1 to
N - 1 warm, each repeated until a run compiles nothing, and every row reports
the median time to each bound over all N seeds (``seeds``) next to seed 0's.

The process runs with :func:`pomdpjax.runtime.tune_allocator` (freed memory kept
for reuse, as ``python -m pomdpjax`` runs), recorded as ``machine.allocator``;
``--default-allocator`` leaves glibc's settings.

``--cold`` measures instead what a user waits for: for each file, a fresh
``python -m pomdpjax solve FILE --solver pbvi --json --history`` process with
an empty compilation cache (a new temporary folder), then another with the
cache that run filled. Each row gives the process's whole wall time, its
programs (``programs``, ``programs_cached``) and compile seconds, and for each
of SARSOP's 1 s, 10 s and 60 s lower bounds the process time to reach it (the
process's start to the solver's start, ``wall_s - solve wall_s``, plus the
history's seconds), beside SARSOP's own time to it. Each process stops at the
60 s bound or at ``--cap`` seconds of solving.

    python benchmarks/offline.py [--cap 60] [--files Hallway.pomdp ...] [--backend auto|xla|numpy] [--episodes 1000] [--cores 1] [--warm-tries 4] [--seeds 5] [--default-allocator]
    python benchmarks/offline.py --cold [--cap 60] [--files Tiger.pomdp ...] [--cores 1]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pomdp"
# SARSOP (REFERENCE.md): lower bounds after 1 s, 10 s, 60 s.
SARSOP = {
    "Tiger.pomdp": {1: 19.3711, 10: 19.3711, 60: 19.3711},
    "Hallway.pomdp": {1: 0.8975, 10: 0.9709, 60: 0.9937},
    "Hallway2.pomdp": {1: 0.2151, 10: 0.2794, 60: 0.3590},
    "TagAvoid.pomdp": {1: -6.5329, 10: -6.3266, 60: -6.2007},
    "RockSample_7_8.pomdpx": {1: 19.7916, 10: 20.9413, 60: 21.1127},
}


def first_time(history, target):
    for t, lo, _ in history:
        if lo >= target:
            return float(t)
    return None


_COMPILES = [0, 0.0]          # backend compilations seen, and their seconds


def _count_compiles() -> None:
    import jax.monitoring

    def listen(event: str, secs: float, **_) -> None:
        if "backend_compile" in event:
            _COMPILES[0] += 1
            _COMPILES[1] += secs
    jax.monitoring.register_event_duration_secs_listener(listen)


BACKEND = ["auto"]             # --backend


def one_run(model, cap, target, seed):
    """``(result, wall seconds, compilations, their seconds)`` of one PBVI run."""
    from pomdpjax.solvers.pbvi import pbvi

    c0, s0 = _COMPILES
    t0 = time.perf_counter()
    res = pbvi(model, cap, seed=seed, target_lower=target, backend=BACKEND[0])
    wall = time.perf_counter() - t0
    return res, wall, _COMPILES[0] - c0, _COMPILES[1] - s0


def seed_runs(model, args, ref, warm0):
    """Seeds ``args.seed + 1 ..`` warm (each repeated until a run compiles
    nothing, at most ``args.warm_tries + 1`` runs), with seed ``args.seed``'s
    warm row ``warm0``: each seed's times to the bounds, and their medians and
    ratios to SARSOP (``null`` where fewer than half the seeds reached a bound)."""
    import statistics

    per_seed = [{"seed": args.seed, "time_to": warm0["time_to"],
                 "compilations": warm0["compilations"], "earlier_tries": None}]
    for seed in range(args.seed + 1, args.seed + args.seeds):
        tries = []
        for _ in range(max(1, args.warm_tries) + 1):
            res, wall, n_comp, comp_s = one_run(model, args.cap, ref[60], seed)
            if n_comp == 0:
                break
            tries.append({"wall_s": wall, "compilations": n_comp, "compile_s": comp_s})
        per_seed.append({"seed": seed,
                         "time_to": {str(k): first_time(res.history, v) for k, v in ref.items()},
                         "compilations": n_comp, "earlier_tries": tries})
    median, ratio, reached = {}, {}, {}
    for k in ref:
        ts = [r["time_to"][str(k)] for r in per_seed]
        ok = [t for t in ts if t is not None]
        reached[str(k)] = len(ok)
        # unreached seeds count as slower than every reached one
        m = statistics.median([t if t is not None else float("inf") for t in ts])
        median[str(k)] = None if m == float("inf") else m
        ratio[str(k)] = None if median[str(k)] is None else median[str(k)] / float(k)
    return {"runs": per_seed, "median_time_to": median, "median_ratio_vs_sarsop": ratio,
            "reached": reached}


def solve_process(path: Path, cap: float, target: float, cache_dir: str,
                  cores: int | None) -> dict:
    """One fresh ``python -m pomdpjax solve`` process (PBVI, JSON with its
    history) with the compilation cache in ``cache_dir``: its JSON, with
    ``process_s`` (the process's wall time) added."""
    import subprocess

    cmd = [sys.executable, "-m", "pomdpjax", "solve", str(path), "--solver", "pbvi",
           "--time-limit", str(cap), "--target-lower", str(target), "--json", "--history",
           "--cache-dir", cache_dir]
    if cores is not None:
        cmd += ["--cores", str(cores)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        return {"error": done.stderr.strip().splitlines()[-1:], "process_s": wall}
    out = json.loads(done.stdout)
    out["process_s"] = wall
    return out


def cold_rows(args) -> list[dict]:
    """``--cold``: per file, an empty-cache and a filled-cache solve process
    (:func:`solve_process`), each with its times to SARSOP's bounds."""
    import shutil
    import tempfile

    rows = []
    for name in args.files:
        if name not in SARSOP or not (DATA / name).exists():
            continue
        ref = SARSOP[name]
        cache = tempfile.mkdtemp(prefix="pomdpjax-cold-")
        row = {"file": name, "sarsop_lower": ref,
               "sarsop_time_s": {str(k): float(k) for k in ref}}
        try:
            for label in ("empty_cache", "filled_cache"):
                r = solve_process(DATA / name, args.cap, ref[60], cache, args.cores)
                if "error" in r:
                    row[label] = r
                    continue
                start = r["process_s"] - r["wall_s"]   # process start to the solver's start
                times = {}
                for k, v in ref.items():
                    t = first_time(r["history"], v)
                    times[str(k)] = None if t is None else start + t
                row[label] = {"process_s": r["process_s"], "solve_wall_s": r["wall_s"],
                              "compile_s": r.get("compile_s"), "programs": r.get("programs"),
                              "programs_cached": r.get("programs_cached"),
                              "lower": r["lower"], "upper": r["upper"],
                              "sweeps": r["iterations"], "process_time_to": times}
                print(json.dumps({"file": name, label: row[label]}), file=sys.stderr, flush=True)
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        rows.append(row)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cap", type=float, default=60.0, help="seconds per run (default 60)")
    ap.add_argument("--files", nargs="*", default=list(SARSOP))
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-warm", action="store_true", help="skip the warm (compiled) rerun")
    ap.add_argument("--warm-tries", type=int, default=4,
                    help="warm reruns at most, until one compiles nothing (default 4)")
    ap.add_argument("--seeds", type=int, default=5,
                    help="seeds 0..N-1 run warm; medians over them (default 5)")
    ap.add_argument("--cores", type=int, default=None,
                    help="run on this many cores (pomdpjax.batch.use_cores; default: all)")
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave malloc as it is (default: pomdpjax.runtime.tune_allocator, "
                         "as python -m pomdpjax does)")
    ap.add_argument("--backend", choices=("auto", "xla", "numpy"), default="auto",
                    help="pbvi's backend in the warm runs (default auto)")
    ap.add_argument("--cold", action="store_true",
                    help="fresh solve processes, empty then filled compilation cache")
    args = ap.parse_args(argv)
    BACKEND[0] = args.backend
    if not DATA.is_dir():
        print(json.dumps({"error": f"data folder {DATA} is absent"}))
        return 1
    if args.cold:
        print(json.dumps({"machine": {"cpus": os.cpu_count()}, "cap_s": args.cap,
                          "cold": cold_rows(args)}, indent=1))
        return 0
    from pomdpjax.runtime import tune_allocator, use_cores, xla_cpu_defaults

    tuned = False if args.default_allocator else tune_allocator()
    xla_cpu_defaults()                   # the command line's XLA:CPU settings
    if args.cores is not None:
        use_cores(args.cores)            # before JAX creates its backend
    import jax

    _count_compiles()
    from pomdpjax.beliefs import Histogram
    from pomdpjax.models.io import load_model
    from pomdpjax.simulate import evaluate

    from pomdpjax.batch import available_cores

    out = {"machine": {"cpus": os.cpu_count(), "cores_used": available_cores(),
                       "jax": jax.__version__,
                       "device": str(jax.devices()[0]),
                       "allocator": "tuned" if tuned else "default"},
           "cap_s": args.cap, "backend": args.backend, "results": []}
    for name in args.files:
        if name not in SARSOP or not (DATA / name).exists():
            continue
        model = load_model(DATA / name)
        ref = SARSOP[name]
        row = {"file": name, "states": model.num_states, "sarsop_lower": ref}
        def record(res, wall, n_comp, comp_s):
            times = {str(k): first_time(res.history, v) for k, v in ref.items()}
            return {
                "wall_s": wall, "lower": res.lower, "upper": res.upper,
                "sweeps": res.iterations, "beliefs": res.info["beliefs"],
                "vectors": res.info["vectors"], "time_to": times,
                "ratio_vs_sarsop": {k: (None if t is None else t / float(k)) for k, t in times.items()},
                "compilations": n_comp, "compile_s": comp_s,
                # the solver's own count (its time limit excludes it)
                "solver_compile_s": res.info.get("compile_s"),
            }

        res, *rest = one_run(model, args.cap, ref[60], args.seed)
        row["cold"] = record(res, *rest)
        last = res
        if not args.no_warm:
            if row["cold"]["time_to"]["60"] is None:
                # the cold run stopped at the cap, so the warm run (faster) would
                # reach array shapes it never compiled: a longer warm-up run first
                _, row["warmup_s"], *_ = one_run(model, 1.5 * args.cap, ref[60], args.seed)
            row["warm_tries"] = []
            for _ in range(max(1, args.warm_tries)):
                res, *rest = one_run(model, args.cap, ref[60], args.seed)
                row["warm"] = record(res, *rest)
                last = res
                if row["warm"]["compilations"] == 0:
                    break
                row["warm_tries"].append({"wall_s": row["warm"]["wall_s"],
                                          "compilations": row["warm"]["compilations"],
                                          "compile_s": row["warm"]["compile_s"]})
        if not args.no_warm and args.seeds > 1:
            row["seeds"] = seed_runs(model, args, ref, row["warm"])
        planner = last.policy.as_planner("pbvi")
        ev = evaluate(jax.random.key(args.seed + 1), model, model, Histogram.from_model(model),
                      planner, args.episodes, args.max_steps)
        s = ev.summary
        row["simulated"] = {"episodes": args.episodes, "max_steps": args.max_steps,
                            "mean_discounted_return": s["mean_discounted_return"],
                            "stderr": s["stderr"], "bound": last.lower,
                            "gap_in_se": (s["mean_discounted_return"] - last.lower) / s["stderr"]
                            if s["stderr"] > 0 else None,
                            "compile_s": s["compile_s"], "run_s": s["run_s"]}
        out["results"].append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
