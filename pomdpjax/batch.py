"""The main job: batch evaluation at scale, sharded over local devices, split over
processes, resumable from disk.

:func:`run_batch` runs on the evaluation engine of :func:`pomdpjax.simulate.evaluate`
(:mod:`pomdpjax._engine`: the same chunker, per-device programs and result type,
so the same seeds give the same episodes) and adds what a long job needs:

* **Processes** (:mod:`pomdpjax._distributed`). Under ``jax.distributed`` chunk
  ``c`` belongs to process ``c % num_processes``; each process runs its own
  chunks on its own local devices and the per-episode results are gathered at
  the end.
* **Files and resume** (:mod:`pomdpjax._store`). With ``out_dir`` every finished
  chunk is written at once, atomically; ``resume=True`` loads those chunks and
  runs only the missing ones, so a killed run loses at most the chunks in flight
  and the final per-episode results equal an uninterrupted run's. The layout of
  ``out_dir`` is in :mod:`pomdpjax._store`.
* **Progress and report** (:mod:`pomdpjax._report`): a progress bar, the summary,
  a plot of the returns.

The process settings a program makes before its first computation (cores,
devices, XLA flags, the compilation cache, the allocator) are in
:mod:`pomdpjax.runtime`; the names below that come from there
(``use_cores``, ``configure_host_devices``, ...) are the same functions.

Example::

    from pomdpjax import batch, runtime
    runtime.configure_host_devices()        # before JAX's first computation
    res = batch.run_batch(jax.random.key(0), m, m, b0, planner, 10_000, 100,
                          out_dir="runs/tiger", progress=True)
    batch.write_summary("runs/tiger", res.summary)
"""
from __future__ import annotations

import os
import time
from typing import Any, Callable, Sequence

import numpy as np

from pomdpjax._distributed import check_coordinator, gather, init_distributed, split_address
from pomdpjax._engine import (EvalResult, chunk_plan, clear_compiled, compile_chunks,
                              compile_per_device, default_chunk_size, load_on_devices,
                              local_mesh, padded_batch, run_chunk)
from pomdpjax._episode import check_count, check_models_match
from pomdpjax._report import ProgressBar, plot_returns, run_summary, warn_flagged
from pomdpjax._store import (MANIFEST_VERSION, RunDirError, load_episodes, make_manifest,
                             open_run_dir, read_chunks, records, write_chunk, write_episodes,
                             write_summary)
from pomdpjax.runtime import (DEVICE_FLAG, SMALL_LOOP_BYTES, available_cores,
                              compile_small_loops, configure_host_devices, default_cache_dir,
                              enable_compilation_cache, prefer_wide_vectors, use_cores,
                              xla_cpu_defaults)

__all__ = [
    "run_batch", "BatchResult", "chunk_plan", "default_chunk_size", "local_mesh",
    "compile_per_device", "load_on_devices", "clear_compiled",
    "init_distributed", "check_coordinator", "split_address",
    "RunDirError", "MANIFEST_VERSION", "load_episodes", "write_summary", "ProgressBar", "plot_returns",
    # process settings, from pomdpjax.runtime
    "configure_host_devices", "available_cores", "use_cores", "compile_small_loops",
    "SMALL_LOOP_BYTES", "prefer_wide_vectors", "xla_cpu_defaults", "enable_compilation_cache",
    "default_cache_dir",
]

#: The result of :func:`run_batch`: :class:`pomdpjax.simulate.EvalResult`.
BatchResult = EvalResult
_DEVICE_FLAG = DEVICE_FLAG
_split_address = split_address


def _progress_reporter(progress, total: int, pid: int, nproc: int):
    """``(bar or None, report(done) or None)`` for ``run_batch``'s ``progress``."""
    if progress is True:
        bar = ProgressBar(total, label=f"[process {pid}] " if nproc > 1 else "")
        return bar, bar.update
    if callable(progress):
        return None, lambda d: progress(d, total)
    return None, None


def _run_todo(todo, recs, problem, key, max_steps, mesh, batch, out, done, bar, report, on_chunk):
    """Compile, then run each chunk of ``todo`` (``(chunk, start, count)``), writing
    it to ``out`` and recording it in ``recs``; returns the timings and counts."""
    compiled, sharding, compile_s = compile_chunks(key, *problem, max_steps, mesh, batch,
                                                   cached=True)
    if bar is not None:
        bar.start(done)
    elif report is not None:
        report(done)
    steps = 0
    sims = 0.0
    computed: set[int] = set()
    t0 = time.perf_counter()
    for c, s, cnt in todo:
        ep = run_chunk(compiled, sharding, key, s, batch, cnt)
        r = records(s, ep, cnt)
        if out is not None:
            write_chunk(out, c, r)
        recs[c] = r
        computed.update(range(s, s + cnt))
        steps += int(ep.steps.sum())
        if "num_sims" in ep.info:
            sims += float(np.asarray(ep.info["num_sims"], np.float64).sum())
        done += cnt
        if on_chunk is not None:
            on_chunk(c, s, cnt)
        if report is not None:
            report(done)
    return {"compile_s": compile_s, "run_s": time.perf_counter() - t0, "steps": float(steps),
            "sims": sims}, computed


def _local_arrays(recs: dict, computed: set) -> dict:
    """This process's records as arrays (episode order within the process)."""
    flat = [x for c in sorted(recs) for x in recs[c]]
    info_keys = sorted({k for x in flat for k in x["info_sum"]})
    return {
        "index": np.asarray([x["episode"] for x in flat], np.int32),
        "disc": np.asarray([x["discounted_return"] for x in flat], np.float32),
        "ret": np.asarray([x["return"] for x in flat], np.float32),
        "steps": np.asarray([x["steps"] for x in flat], np.int32),
        "term": np.asarray([x["terminated"] for x in flat], bool),
        "bad": np.asarray([x.get("invalid_actions", 0) for x in flat], np.int32),
        "computed": np.asarray([x["episode"] in computed for x in flat], bool),
        "info": np.asarray([[x["info_sum"].get(k, 0.0) for k in info_keys] for x in flat],
                           np.float32).reshape(len(flat), len(info_keys)),
    }, info_keys


def run_batch(
    key: Any,
    env_model: Any,
    agent_model: Any,
    belief0: Any,
    planner: Any,
    num_episodes: int,
    max_steps: int,
    *,
    chunk_size: int | None = None,
    devices: Sequence[Any] | int | None = None,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    meta: dict | None = None,
    progress: Callable[[int, int], None] | bool | None = None,
    on_chunk: Callable[[int, int, int], None] | None = None,
    warn: bool = True,
) -> EvalResult:
    """Evaluate ``planner`` over ``num_episodes`` seeds: chunked, sharded over the
    local devices, split over ``jax.distributed`` processes, resumable from
    ``out_dir``.

    (Long for its docstring, the reference of the main job's settings; the body
    is the set-up and one loop over chunks.)

    Args:
      key: base PRNG key; episode ``i`` uses ``fold_in(key, i)`` (as
        :func:`pomdpjax.simulate.evaluate`, which gives the same episodes), so
        results do not depend on chunk size, device count or process count.
      env_model, agent_model, belief0, planner, max_steps: as in
        :func:`pomdpjax.simulate.run_episode`.
      num_episodes: a positive int.
      chunk_size: episodes per chunk (default :func:`default_chunk_size`). A chunk
        is padded up to a multiple of the device count; it is the unit written to
        disk and resumed.
      devices: local devices to shard over (list, count, or ``None`` for all).
      out_dir: where chunks, ``episodes.jsonl`` and ``summary.json`` go (see
        :mod:`pomdpjax._store`). Under several processes they may share it (a
        shared file system) or each use its own; the gathered results are written
        by process 0.
      resume: continue the run already in ``out_dir`` (its settings must match).
      meta: JSON-able description of the run (environment, solver, settings) kept
        in the manifest and checked on resume.
      progress: ``True`` for a :class:`ProgressBar` on stderr, or a callback
        ``(episodes done, total)`` called after compilation and after each chunk
        (this process's share).
      on_chunk: callback ``(chunk index, first episode, count)`` after a chunk is
        computed and written.
      warn: raise a ``RuntimeWarning`` for the summary's flags
        (:func:`pomdpjax._report.warn_flagged`); a program that reports them
        itself passes ``False``.

    Returns:
      :class:`pomdpjax.simulate.EvalResult` (``BatchResult``): all processes'
      episodes, on every process; ``info`` is ``{}`` (the files keep the per-step
      sums, ``info_sums``). ``summary`` holds
      :func:`pomdpjax._report.run_summary`'s keys, with ``compile_s`` and
      ``run_s`` of the slowest process and ``env_steps_per_s`` /
      ``plan_s_per_step`` over the steps computed in this call, and ``devices``,
      ``processes``, ``chunk_size``, ``computed_episodes``, ``resumed_episodes``.

    Raises:
      ValueError: a count is not a positive integer, the models do not match;
        :class:`RunDirError` for an unusable ``out_dir``.
    """
    import jax

    from pomdpjax.models.base import check_key

    n = check_count("num_episodes", num_episodes)
    T = check_count("max_steps", max_steps)
    if chunk_size is not None:
        check_count("chunk_size", chunk_size)
    check_key(key)
    check_models_match(env_model, agent_model)
    mesh = local_mesh(devices)
    ndev = int(mesh.size)
    pid, nproc = jax.process_index(), jax.process_count()
    chunk = min(int(chunk_size) if chunk_size is not None else default_chunk_size(n, ndev), n)
    plan = chunk_plan(n, chunk, pid, nproc)
    out = None
    if out_dir is not None:
        out = open_run_dir(out_dir, make_manifest(n, T, chunk, key, meta), resume)
    bar, report = _progress_reporter(progress, sum(c for _, _, c in plan), pid, nproc)

    recs = read_chunks(out, plan) if out is not None and resume else {}
    resumed = sum(len(r) for r in recs.values())
    todo = [(c, s, cnt) for c, s, cnt in plan if c not in recs]
    scalars = {"compile_s": 0.0, "run_s": 0.0, "steps": 0.0, "sims": 0.0}
    computed: set[int] = set()
    if todo:
        scalars, computed = _run_todo(todo, recs, (env_model, agent_model, belief0, planner),
                                      key, T, mesh, padded_batch(chunk, ndev), out, resumed,
                                      bar, report, on_chunk)
    elif report is not None:
        report(resumed)
    scalars["devices"] = float(ndev)

    local, info_keys = _local_arrays(recs, computed)
    if nproc > 1:
        max_plan = max(sum(c for _, _, c in chunk_plan(n, chunk, p, nproc)) for p in range(nproc))
        local, per_proc = gather(local, scalars, max_plan)
    else:
        per_proc = [scalars]
    order = np.argsort(local["index"], kind="stable")
    local = {k: v[order] for k, v in local.items()}
    if local["index"].shape[0] != n or not np.array_equal(local["index"], np.arange(n)):
        raise RuntimeError(f"gathered {local['index'].shape[0]} episodes, expected {n} "
                           f"(indices 0..{n - 1})")

    info_sums = {k: local["info"][:, i] for i, k in enumerate(info_keys)}
    n_computed = int(local["computed"].sum())
    summary = run_summary(
        local["disc"], local["ret"], local["steps"], info_sums, local["bad"],
        compile_s=max(p["compile_s"] for p in per_proc), run_s=max(p["run_s"] for p in per_proc),
        steps_done=sum(p["steps"] for p in per_proc), sims_done=sum(p["sims"] for p in per_proc),
        devices=int(sum(p["devices"] for p in per_proc)), processes=nproc, chunk_size=chunk,
        computed_episodes=n_computed, resumed_episodes=n - n_computed)
    result = EvalResult(local["disc"], local["ret"], local["steps"], {}, summary,
                        terminated=local["term"], invalid_actions=local["bad"],
                        info_sums=info_sums, index=local["index"].astype(np.int64),
                        computed=local["computed"])
    if out is not None and pid == 0:
        write_episodes(out, result)
    if warn:
        warn_flagged(summary)
    return result

