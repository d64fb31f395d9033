"""Batch evaluation benchmark: the main job from a shell, as a user runs it.

Runs ``python -m pomdpjax eval ... --json`` in subprocesses and prints one JSON
object with the figures of each run:

* ``cache``: the same job twice on an empty persistent compilation cache
  directory: the first run compiles (``cold``), the second loads the programs
  (``warm``). ``compile_s`` is the runner's lower + compile (or cache load) time.
* ``scaling``: the same job on 1 core (``taskset -c 0``, one device) and on 2 cores
  (two devices, one per core), with a warm cache. Throughput is episodes and
  environment steps per second of run time (compile excluded); ``wall_s`` is the
  whole command, Python start-up included.

Example::

    .venv/bin/python benchmarks/batch_eval.py --env rocksample-7-8 --solver pomcp \\
        --sims 100 --episodes 200 --max-steps 100 --what cache,scaling
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_eval(args: list[str], cache_dir: str, cores: str | None = None) -> dict:
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env["POMDPJAX_CACHE_DIR"] = cache_dir
    cmd = [sys.executable, "-m", "pomdpjax", "eval", *args, "--json", "--quiet"]
    if cores is not None:
        cmd = ["taskset", "-c", cores, *cmd]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=REPO)
    outer = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"failed ({p.returncode}): {' '.join(cmd)}\n{p.stderr[-3000:]}")
    res = json.loads(p.stdout)
    keep = ("episodes", "devices", "mean_discounted_return", "stderr", "mean_steps",
            "total_steps", "compile_s", "run_s", "wall_s", "env_steps_per_s", "sims_per_s",
            "plan_s_per_step", "tree_full_steps")
    out = {k: res[k] for k in keep if k in res}
    out["episodes_per_s"] = res["episodes"] / res["run_s"] if res["run_s"] > 0 else None
    out["process_wall_s"] = outer
    out["command"] = " ".join(cmd[cmd.index("-m"):] if cores is None else cmd)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="rocksample-7-8")
    p.add_argument("--solver", default="pomcp")
    p.add_argument("--sims", type=int, default=100)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--what", default="cache,scaling")
    a = p.parse_args()
    job = ["--env", a.env, "--solver", a.solver, "--episodes", str(a.episodes),
           "--max-steps", str(a.max_steps)]
    if a.solver != "random":
        job += ["--sims", str(a.sims)]
    if a.chunk_size:
        job += ["--chunk-size", str(a.chunk_size)]
    what = set(a.what.split(","))
    cache = tempfile.mkdtemp(prefix="pomdpjax-bench-cache-")
    result = {"job": job, "cpu_count": os.cpu_count(), "load_avg_start": os.getloadavg()}
    try:
        if "cache" in what:
            cold = run_eval(job + ["--devices", "2"], cache)
            warm = run_eval(job + ["--devices", "2"], cache)
            result["cache"] = {"cold": cold, "warm": warm}
        if "scaling" in what:
            # Throughput is over run time, which excludes compilation.
            one = run_eval(job + ["--devices", "1"], cache, cores="0")
            two = run_eval(job + ["--devices", "2"], cache)
            result["scaling"] = {"1_core": one, "2_cores": two,
                                 "speedup_env_steps_per_s": two["env_steps_per_s"]
                                 / one["env_steps_per_s"]}
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    result["load_avg_end"] = os.getloadavg()
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
