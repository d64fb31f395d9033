"""Batch evaluation: chunk plans, sharding, resumability, summaries, helpers.

The multi-device check runs in a subprocess, because the XLA host device count is
fixed when JAX creates its backend (once per process)."""
from __future__ import annotations

import io
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pomdpjax import batch, envs
from pomdpjax.policies import Planner, belief_update, random_policy
from pomdpjax.simulate import episode_keys, evaluate, run_episode

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiger():
    """(model, belief0, planner): one set of objects for the whole module, so that
    runs with the same step cap and chunk size reuse one compiled runner."""
    model = envs.make("tiger")
    return model, (lambda k: envs.make_belief("tiger", k, model)), random_policy(update_belief=True)


def _info_planner() -> Planner:
    """Random listen/open policy whose info is known by construction: ``num_sims``
    is always 7; ``tree_full`` is 1 on the steps where the action is 2."""

    def init(key, model, belief):
        return ()

    def plan(key, model, belief, state):
        a = jax.random.randint(key, (), 0, model.num_actions).astype(jnp.int32)
        return a, state, {"num_sims": jnp.int32(7), "tree_full": (a == 2),
                          "not_scalar": jnp.zeros(3)}

    return Planner(init, plan, belief_update, "info")


# ----------------------------------------------------------------------------- plans

@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 500), c=st.integers(1, 80), p=st.integers(1, 5))
def test_chunk_plan_covers_every_episode_once(n, c, p):
    seen = []
    for pid in range(p):
        for idx, start, count in batch.chunk_plan(n, c, pid, p):
            assert idx % p == pid
            assert start == idx * c and 0 < count <= c
            seen.extend(range(start, start + count))
    assert sorted(seen) == list(range(n))


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 10**6), w=st.integers(1, 64))
def test_default_chunk_size_bounds(n, w):
    c = batch.default_chunk_size(n, w)
    assert 1 <= c <= n
    assert c <= max(1024, w) + w
    assert c >= min(n, 32)
    assert c == n or c % w == 0
    chunks = -(-n // c)
    assert chunks * c - n < c  # the padding is less than one chunk
    assert batch.default_chunk_size(200, 2) == 50


def test_chunk_plan_rejects_non_positive():
    with pytest.raises(ValueError, match="positive"):
        batch.chunk_plan(0, 4)


# ----------------------------------------------------------------------------- runs

def test_matches_simulate_evaluate_with_padded_chunks(tiger):
    model, b0, planner = tiger
    key = jax.random.key(11)
    ref = evaluate(key, model, model, b0, planner, 33, 8, devices=jax.local_devices()[:1])
    r = batch.run_batch(key, model, model, b0, planner, 33, 8, chunk_size=10)  # 4 chunks, padded
    np.testing.assert_array_equal(r.index, np.arange(33))
    np.testing.assert_array_equal(r.discounted_returns, ref.discounted_returns)
    np.testing.assert_array_equal(r.returns, ref.returns)
    np.testing.assert_array_equal(r.steps, ref.steps)
    assert r.summary["mean_discounted_return"] == pytest.approx(
        ref.summary["mean_discounted_return"], rel=1e-6)
    assert r.summary["episodes"] == 33 and r.summary["computed_episodes"] == 33
    assert r.summary["chunk_size"] == 10 and r.summary["devices"] == 1


def test_main_job_and_evaluate_give_identical_episodes(tiger):
    # one engine: the same seeds give the same episodes, info sums and summary figures
    model, b0, _ = tiger
    key = jax.random.key(9)
    planner = _info_planner()
    with pytest.warns(RuntimeWarning, match="search tree was full"):
        ev = evaluate(key, model, model, b0, planner, 23, 6, chunk_size=8)
    r = batch.run_batch(key, model, model, b0, planner, 23, 6, chunk_size=5, warn=False)
    assert type(r) is type(ev) and batch.BatchResult is type(ev)
    for f in ("discounted_returns", "returns", "steps", "terminated", "invalid_actions", "index",
              "computed"):
        np.testing.assert_array_equal(getattr(r, f), getattr(ev, f), err_msg=f)
    assert sorted(r.info_sums) == sorted(ev.info_sums) == ["num_sims", "tree_full"]
    for k in r.info_sums:
        np.testing.assert_array_equal(r.info_sums[k], ev.info_sums[k], err_msg=k)
    for k in ("mean_discounted_return", "stderr", "total_steps", "mean_num_sims",
              "tree_full_steps", "invalid_action_steps", "total_sims"):
        assert r.summary[k] == pytest.approx(ev.summary[k], rel=1e-6), k
    assert ev.info["tree_full"].shape == (23, 6) and r.info == {}


def test_summary_reports_planner_info(tiger):
    model, b0, _ = tiger
    key = jax.random.key(5)
    planner = _info_planner()
    r = batch.run_batch(key, model, model, b0, planner, 40, 9, chunk_size=16)
    # Independent reference: a plain vmap of run_episode.
    ep = jax.jit(jax.vmap(lambda k: run_episode(k, model, model, b0, planner, 9)))(
        episode_keys(key, 0, 40))
    np.testing.assert_array_equal(r.discounted_returns, np.asarray(ep.discounted_return))
    s = r.summary
    total = int(np.asarray(ep.steps).sum())
    assert s["total_steps"] == total
    assert s["mean_num_sims"] == pytest.approx(7.0)
    assert s["total_sims"] == pytest.approx(7.0 * total)
    assert s["sims_per_s"] == pytest.approx(7.0 * total / s["run_s"], rel=1e-6)
    # tree_full counted by hand from the actions of the reference run (active steps).
    full = int(np.sum((np.asarray(ep.actions) == 2) & np.asarray(ep.active)))
    assert s["tree_full_steps"] == full
    assert "mean_not_scalar" not in s
    assert s["plan_s_per_step"] == pytest.approx(s["run_s"] / total)


def test_resume_after_interruption_gives_the_same_results(tiger, tmp_path):
    model, b0, planner = tiger
    key = jax.random.key(2)
    kw = dict(chunk_size=10, meta={"env": "tiger"})
    full = batch.run_batch(key, model, model, b0, planner, 55, 8, out_dir=tmp_path / "a", **kw)

    class Stop(Exception):
        pass

    def stop_after_two(c, s, n):
        if c == 1:
            raise Stop

    with pytest.raises(Stop):
        batch.run_batch(key, model, model, b0, planner, 55, 8, out_dir=tmp_path / "b",
                        on_chunk=stop_after_two, **kw)
    kept = sorted(p.name for p in (tmp_path / "b" / "chunks").glob("chunk-*.jsonl"))
    assert kept == ["chunk-000000.jsonl", "chunk-000001.jsonl"]
    assert not (tmp_path / "b" / "episodes.jsonl").exists()
    done = []
    r = batch.run_batch(key, model, model, b0, planner, 55, 8, out_dir=tmp_path / "b",
                        resume=True, on_chunk=lambda c, s, n: done.append(c), **kw)
    assert done == [2, 3, 4, 5]
    assert r.summary["resumed_episodes"] == 20 and r.summary["computed_episodes"] == 35
    np.testing.assert_array_equal(r.discounted_returns, full.discounted_returns)
    np.testing.assert_array_equal(r.steps, full.steps)
    a = batch.load_episodes(tmp_path / "a" / "episodes.jsonl")
    b = batch.load_episodes(tmp_path / "b" / "episodes.jsonl")
    assert a == b and [x["episode"] for x in a] == list(range(55))
    # A finished run resumes without computing anything.
    again = batch.run_batch(key, model, model, b0, planner, 55, 8, out_dir=tmp_path / "b",
                            resume=True, **kw)
    assert again.summary["computed_episodes"] == 0 and again.summary["run_s"] == 0.0
    np.testing.assert_array_equal(again.discounted_returns, full.discounted_returns)


def test_partial_or_corrupt_chunk_is_recomputed(tiger, tmp_path):
    model, b0, planner = tiger
    key = jax.random.key(4)
    full = batch.run_batch(key, model, model, b0, planner, 30, 8, chunk_size=10, out_dir=tmp_path)
    chunk = tmp_path / "chunks" / "chunk-000001.jsonl"
    chunk.write_text(chunk.read_text().splitlines()[0] + "\n")  # truncated by hand
    r = batch.run_batch(key, model, model, b0, planner, 30, 8, chunk_size=10, out_dir=tmp_path,
                        resume=True)
    assert r.summary["computed_episodes"] == 10
    np.testing.assert_array_equal(r.discounted_returns, full.discounted_returns)


def test_out_dir_guards(tiger, tmp_path):
    model, b0, planner = tiger
    key = jax.random.key(0)
    batch.run_batch(key, model, model, b0, planner, 12, 8, chunk_size=10, out_dir=tmp_path)
    with pytest.raises(batch.RunDirError, match="--resume"):
        batch.run_batch(key, model, model, b0, planner, 12, 8, chunk_size=10, out_dir=tmp_path)
    with pytest.raises(batch.RunDirError, match="num_episodes was 12, now 13"):
        batch.run_batch(key, model, model, b0, planner, 13, 8, chunk_size=10, out_dir=tmp_path,
                        resume=True)
    with pytest.raises(batch.RunDirError, match="key_data"):
        batch.run_batch(jax.random.key(1), model, model, b0, planner, 12, 8, chunk_size=10,
                        out_dir=tmp_path, resume=True)


def test_rejects_bad_arguments(tiger):
    model, b0, planner = tiger
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="num_episodes"):
        batch.run_batch(key, model, model, b0, planner, 0, 4)
    with pytest.raises(ValueError, match="max_steps"):
        batch.run_batch(key, model, model, b0, planner, 3, -1)
    with pytest.raises(ValueError, match="chunk_size"):
        batch.run_batch(key, model, model, b0, planner, 3, 4, chunk_size=0)
    with pytest.raises(ValueError, match="devices must be in"):
        batch.run_batch(key, model, model, b0, planner, 3, 4, devices=len(jax.local_devices()) + 1)
    with pytest.raises(TypeError, match="key"):
        batch.run_batch(0, model, model, b0, planner, 3, 4)


_SHARDED_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from pomdpjax import batch
    assert batch.configure_host_devices(2) == 2
    import jax
    from pomdpjax import envs
    from pomdpjax.policies import random_policy
    from pomdpjax.simulate import episode_keys, run_episode
    assert len(jax.local_devices()) == 2, jax.local_devices()
    m = envs.make("tiger")
    if sys.argv[2] == "pomcp":  # tree search on Philox keys, a particle belief
        from pomdpjax.beliefs import Particles
        from pomdpjax.solvers import make_solver
        b0 = lambda k: Particles.from_model(k, m, 64)
        pl = make_solver("pomcp", m, {"num_sims": 16, "max_depth": 4})
    else:
        b0 = lambda k: envs.make_belief("tiger", k, m)
        pl = random_policy(update_belief=True)
    key = jax.random.key(7)
    # Unsharded reference: a plain vmap of run_episode on one device.
    ref = jax.jit(jax.vmap(lambda k: run_episode(k, m, m, b0, pl, 12)))(episode_keys(key, 0, 101))
    ref = jax.tree_util.tree_map(np.asarray, ref)
    # device 1 runs a copy of device 0's compiled program (loaded, not compiled)
    from pomdpjax import _engine
    copies = []
    load = _engine._load_copy
    _engine._load_copy = lambda c, d: copies.append(d.id) or load(c, d)
    r2 = batch.run_batch(key, m, m, b0, pl, 101, 12, chunk_size=25, devices=2)
    assert copies == [1], copies
    # and when a copy cannot be loaded, each device compiles its own (the
    # fallback does not depend on the planner: checked once, on the cheap one)
    if sys.argv[2] != "pomcp":
        def refuse(c, d):
            raise RuntimeError("no copy")
        _engine._load_copy = refuse
        batch.clear_compiled()
        r3 = batch.run_batch(key, m, m, b0, pl, 101, 12, chunk_size=25, devices=2)
        np.testing.assert_array_equal(r3.discounted_returns, r2.discounted_returns)
    np.savez(sys.argv[1], ref_d=ref.discounted_return, ref_r=ref.undiscounted_return,
             ref_s=ref.steps,
             d2=r2.discounted_returns, r2=r2.returns, s2=r2.steps, dev2=r2.summary["devices"])
""")


def _sharded_vs_unsharded(tmp_path, planner: str) -> None:
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
    out = tmp_path / "res.npz"
    p = subprocess.run([sys.executable, "-c", _SHARDED_SCRIPT, str(out), planner], env=env,
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    z = np.load(out)
    assert int(z["dev2"]) == 2
    np.testing.assert_array_equal(z["d2"], z["ref_d"])
    np.testing.assert_array_equal(z["r2"], z["ref_r"])
    np.testing.assert_array_equal(z["s2"], z["ref_s"])
    assert np.unique(z["ref_d"]).size > 5  # the episodes really differ from one another


def test_sharded_equals_unsharded_episode_by_episode(tmp_path):
    _sharded_vs_unsharded(tmp_path, "random")


@pytest.mark.slow
def test_sharded_equals_unsharded_for_tree_search(tmp_path):
    _sharded_vs_unsharded(tmp_path, "pomcp")


_COPY_SCRIPT = textwrap.dedent("""
    import sys
    from types import SimpleNamespace
    from pomdpjax import batch
    assert batch.configure_host_devices(2) == 2
    if sys.argv[1]:
        batch.enable_compilation_cache(sys.argv[1])
    import jax, jax.numpy as jnp, numpy as np
    f = jax.jit(lambda k, x: jnp.cumsum(jax.random.uniform(k, x.shape)) @ x)
    items = [SimpleNamespace(device=d, args=jax.device_put((jax.random.key(i), jnp.arange(64.0)), d))
             for i, d in enumerate(jax.local_devices())]
    from pomdpjax import _engine
    copies = []
    load = _engine._load_copy
    _engine._load_copy = lambda c, d: copies.append(d.id) or load(c, d)
    cs = batch.load_on_devices(lambda it: f.lower(*it.args), items[0], items[1:])
    for c, it in zip(cs, items):   # each program runs on its own device, as f would
        np.testing.assert_array_equal(np.asarray(c(*it.args)), np.asarray(f(*it.args)))
        assert c(*it.args).devices() == {it.device}
    print(len(copies))
""")


@pytest.mark.slow
def test_device_copies_and_the_persistent_cache(tmp_path):
    # without the cache, device 1 loads a copy of device 0's executable; with it,
    # each device compiles (then loads from the cache) its own: a copy of a program
    # loaded from the cache fails at its first call, and copies would keep the
    # other devices' programs out of the cache
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
    made = []
    for cache in ("", tmp_path / "cache", tmp_path / "cache"):
        p = subprocess.run([sys.executable, "-c", _COPY_SCRIPT, str(cache)],
                           env=env, capture_output=True, text=True, timeout=300, cwd=REPO)
        assert p.returncode == 0, p.stderr[-3000:]
        made.append(int(p.stdout.strip().splitlines()[-1]))
    assert made == [1, 0, 0]
    assert len(list((tmp_path / "cache").glob("jit__lambda-*"))) == 2   # one per device


# ----------------------------------------------------------------------------- helpers

def test_progress_bar_lines_without_a_terminal():
    buf = io.StringIO()
    bar = batch.ProgressBar(100, stream=buf)
    bar.start(0)
    for d in (10, 20, 25, 100):
        bar.update(d)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[------------------------] 0/100 episodes")
    assert len(lines) == 4  # 0, 10, 20 and 100: 25 is in the same tenth as 20
    assert "100/100 episodes" in lines[-1] and "ep/s" in lines[-1] and "left" in lines[-1]
    assert batch.ProgressBar(5, stream=io.StringIO(), enabled=False).update(3) is None


def test_configure_host_devices_keeps_the_users_flag(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3 --foo")
    assert batch.configure_host_devices() is None
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3 --foo"
    with pytest.raises(ValueError, match="positive"):
        batch.configure_host_devices(0)


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("POMDPJAX_CACHE_DIR", str(tmp_path / "c"))
    assert batch.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("POMDPJAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert batch.default_cache_dir() == tmp_path / "x" / "pomdpjax" / "jax"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_check_coordinator():
    port = _free_port()
    with pytest.raises(ConnectionError, match="unreachable after 0.5 s"):
        batch.check_coordinator(f"127.0.0.1:{port}", 1, 0.5)
    with pytest.raises(ValueError, match="HOST:PORT"):
        batch.check_coordinator("localhost", 1, 0.5)
    with pytest.raises(ValueError, match="HOST:PORT"):
        batch.check_coordinator("localhost:99999", 1, 0.5)
    with socket.socket() as s:
        s.bind(("", 0))
        s.listen(1)
        busy = s.getsockname()[1]
        batch.check_coordinator(f"127.0.0.1:{busy}", 1, 0.5)  # reachable: returns
        with pytest.raises(ConnectionError, match="cannot be bound"):
            batch.check_coordinator(f"127.0.0.1:{busy}", 0, 0.5)
    batch.check_coordinator(f"127.0.0.1:{port}", 0, 0.5)  # free: process 0 can serve it


def test_plot_returns(tmp_path):
    pytest.importorskip("matplotlib")
    x = np.random.default_rng(0).normal(size=200)
    p = batch.plot_returns(tmp_path / "f" / "r.png", x, title="t")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


_CORES_SCRIPT = textwrap.dedent("""
    import os, sys, warnings
    from pomdpjax import batch
    for bad in (0, -1, True, 1.5):
        try:
            batch.use_cores(bad)
        except ValueError as e:
            assert "count must be a positive integer" in str(e), e
        else:
            raise SystemExit(f"use_cores({bad!r}) was accepted")
    before = sorted(os.sched_getaffinity(0))
    assert batch.use_cores(1) == before[:1]
    assert sorted(os.sched_getaffinity(0)) == before[:1] and batch.available_cores() == 1
    assert batch.use_cores(64) == before[:1]          # more than there are keeps them all
    import jax.numpy as jnp
    float(jnp.ones(3).sum())                          # the backend now exists
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        batch.use_cores(1)
    assert any("already exists" in str(x.message) for x in w), [str(x.message) for x in w]
    print("ok")
""")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_use_cores_restricts_the_process_and_warns_after_the_backend(tmp_path):
    # a subprocess: affinity belongs to the process, and the test runner must keep its cores
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
    p = subprocess.run([sys.executable, "-c", _CORES_SCRIPT], env=env, capture_output=True,
                       text=True, timeout=120, cwd=REPO)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]


_LOOPS_SCRIPT = textwrap.dedent("""
import os, sys
import pomdpjax
from pomdpjax import batch
before = os.environ.get("XLA_FLAGS", "")
pomdpjax.runtime.xla_cpu_defaults()                   # what the command line calls first
flags = os.environ.get("XLA_FLAGS", "")
assert before == os.environ.get("XLA_FLAGS_AT_START", ""), before   # import set nothing
print(flags)
import jax.numpy as jnp
float(jnp.ones(3).sum())                              # the backend now exists
assert batch.compile_small_loops() is False           # too late: nothing changes
assert batch.prefer_wide_vectors() is False
assert os.environ.get("XLA_FLAGS", "") == flags
""")


def test_xla_cpu_defaults_reject_bad_arguments():
    # checked before anything is read or set
    with pytest.raises(ValueError, match="threshold_bytes must be a positive integer"):
        batch.compile_small_loops(0)
    with pytest.raises(ValueError, match="width must be 128, 256 or 512"):
        batch.prefer_wide_vectors(300)


_LOOPS = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={batch.SMALL_LOOP_BYTES}"


# the defaults never ask for 512-bit vectors: that flag breaks vmapped MJX physics
@pytest.mark.parametrize("env_extra, expect", [
    ({}, _LOOPS),
    ({"POMDPJAX_XLA_DEFAULTS": "0"}, ""),
    ({"XLA_FLAGS": "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=7"},
     "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=7"),
    ({"XLA_FLAGS": "--xla_cpu_prefer_vector_width=256"},
     "--xla_cpu_prefer_vector_width=256 " + _LOOPS),
])
def test_xla_cpu_defaults_set_flags_unless_told_not_to(env_extra, expect):
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)                # the script prints the flags it ends with
    env.pop("POMDPJAX_XLA_DEFAULTS", None)
    env.update(env_extra)
    env["XLA_FLAGS_AT_START"] = env.get("XLA_FLAGS", "")
    p = subprocess.run([sys.executable, "-c", _LOOPS_SCRIPT], env=env, capture_output=True,
                       text=True, timeout=120, cwd=REPO)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == expect


_SEARCH_SCRIPT = textwrap.dedent("""
import pomdpjax as pj
pj.runtime.xla_cpu_defaults()                         # a no-op with POMDPJAX_XLA_DEFAULTS=0
import jax, numpy as np
from pomdpjax.envs import rocksample as rs
from pomdpjax.solvers.pomcp import pomcp
agent, roll = rs.knowledge(pj.make("rocksample-4-2"))
b = pj.Particles.from_model(jax.random.key(0), agent, 64)
pl = pomcp(num_sims=300, max_depth=15, exploration_const=5.0, rollout_policy=roll)
st = pl.init(jax.random.key(0), agent, b)
a, _, info = jax.jit(lambda k: pl.plan(k, agent, b, st))(jax.random.key(3))
print(int(a), np.asarray(info["visit_counts"]).tolist(),
      np.asarray(info["q_values"]).astype(np.float64).tolist())
""")


@pytest.mark.slow
def test_xla_cpu_defaults_give_the_same_search():
    outs = []
    for flag in ("1", "0"):
        env = dict(os.environ)
        env["XLA_FLAGS"] = os.environ.get("TEST_SUBPROCESS_XLA_FLAGS", "")
        env["POMDPJAX_XLA_DEFAULTS"] = flag
        p = subprocess.run([sys.executable, "-c", _SEARCH_SCRIPT], env=env, capture_output=True,
                           text=True, timeout=180, cwd=REPO)
        assert p.returncode == 0, p.stderr[-2000:]
        outs.append(p.stdout.strip())
    assert outs[0] == outs[1]
