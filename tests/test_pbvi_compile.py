"""How many XLA programs a PBVI solve builds (issue 37: a solve compiles a
handful of programs, not dozens).

Each solve runs after ``jax.clear_caches()``, so every program it needs is
built again in this process (compiled, or loaded from the session's persistent
cache: both count), and is bounded by iterations (``max_sweeps``), not seconds.
The bounds below are the counts measured on these runs plus a small margin; a
change that makes the kernels' shapes vary with the sets' sizes again (one
program per capacity) exceeds them.
"""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pomdpjax.models.io import load_model
from pomdpjax.solvers.pbvi import CompileCount, pbvi
from pomdpjax.solvers.pbvi.driver import (SMALL_MODEL_SIZE, optimize_programs_for,
                                          xla_optimizations)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "pomdp"

#: The most programs a solve below may build (measured count + margin).
MAX_PROGRAMS_TIGER = 18
MAX_PROGRAMS_HALLWAY = 16


def _file(name: str) -> Path:
    p = DATA / name
    if not p.exists():
        pytest.skip(f"{p} not present")
    return p


def test_compile_count_counts_each_new_shape_once():
    """The counter against a known truth: a fresh jitted function called at
    three shapes, then at one of them again, builds exactly three programs."""
    f = jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0)
    with CompileCount() as cc:
        for n in (3, 5, 7, 5):
            jax.block_until_ready(f(np.ones((n,), np.float32)))   # host inputs: no eager op
    assert cc.programs == 3, cc.by_function()
    assert 0 <= cc.cached <= cc.programs and cc.compiled == cc.programs - cc.cached
    assert sum(cc.by_function().values()) == 3
    with CompileCount() as cc2:
        jax.block_until_ready(f(np.ones((3,), np.float32)))   # in-memory cache: none built
    assert cc2.programs == 0


def test_tiger_solve_builds_a_bounded_number_of_programs(monkeypatch):
    """Tiger to its bounds' meeting (the sawtooth upper bound on): the lower
    bound reaches the optimum 19.3714 (Kaelbling et al.; SARSOP's converged
    value, REFERENCE.md) and the solve builds at most ``MAX_PROGRAMS_TIGER``
    programs; ``info`` reports the count and its split per function. The
    sweep's one program is built ahead, in the background, so that no sweep
    call builds one."""
    from pomdpjax.solvers.pbvi import driver

    sweep, built = driver.perseus_sweep, []

    class Counted:
        lower = staticmethod(sweep.lower)

        def __call__(self, *a, **k):
            with CompileCount() as cc:
                out = jax.block_until_ready(sweep(*a, **k))
            built.append(cc.programs)
            return out
    monkeypatch.setattr(driver, "perseus_sweep", Counted())
    m = load_model(_file("Tiger.pomdp"))
    jax.clear_caches()
    res = pbvi(m, time_limit=1e6, max_sweeps=40, seed=0, backend="xla")
    info = res.info
    assert len(built) == res.iterations and built[0] == 0 and sum(built) == 0, built
    assert info["programs_by_function"]["jit(perseus_sweep)"] == 1
    assert res.lower == pytest.approx(19.3714, abs=0.01)
    assert res.lower <= res.upper + 1e-4
    assert info["programs"] == sum(info["programs_by_function"].values())
    assert 0 <= info["programs_cached"] <= info["programs"]
    assert info["programs"] > 0                    # the caches were cleared: it built some
    assert info["optimized"] is False              # auto: S A O = 12, unoptimised programs
    assert info["programs"] <= MAX_PROGRAMS_TIGER, info["programs_by_function"]


def test_hallway_solve_builds_a_bounded_number_of_programs():
    """Hallway (60 states, 21 observations), a few sweeps with the FIB upper
    bound (a path that depends on the seed alone): at most
    ``MAX_PROGRAMS_HALLWAY`` programs while the vector set grows through its
    capacities."""
    m = load_model(_file("Hallway.pomdp"))
    jax.clear_caches()
    res = pbvi(m, time_limit=1e6, max_sweeps=6, seed=0, upper_bound="fib", backend="xla")
    assert res.iterations == 6
    assert np.isfinite(res.lower) and res.lower <= res.upper
    assert res.info["programs"] <= MAX_PROGRAMS_HALLWAY, res.info["programs_by_function"]


def test_optimize_programs_auto_follows_the_model_size_and_is_restored():
    """``"auto"`` leaves XLA's optimisations off exactly up to
    ``SMALL_MODEL_SIZE`` states x actions x observations; the context manager
    sets JAX's flag inside and restores it after (an error inside too)."""
    tiger = load_model(_file("Tiger.pomdp"))               # 2 x 3 x 2
    hallway = load_model(_file("Hallway.pomdp"))           # 60 x 5 x 21
    assert optimize_programs_for(tiger, "auto") is False
    assert optimize_programs_for(hallway, "auto") is True
    assert 2 * 3 * 2 <= SMALL_MODEL_SIZE < 60 * 5 * 21
    assert optimize_programs_for(tiger, True) is True
    with pytest.raises(ValueError, match="optimize_programs"):
        optimize_programs_for(tiger, "fast")
    flag = "jax_disable_most_optimizations"
    before = jax.config.read(flag)
    try:
        jax.config.update(flag, False)
        with xla_optimizations(False):
            assert jax.config.read(flag) is True
        assert jax.config.read(flag) is False
        with pytest.raises(RuntimeError):
            with xla_optimizations(False):
                raise RuntimeError("inside")
        assert jax.config.read(flag) is False
        with xla_optimizations(True):
            assert jax.config.read(flag) is False
    finally:
        jax.config.update(flag, before)


def test_auto_upper_bound_rule():
    """``upper_bound="auto"``: the sawtooth on concentrated beliefs or small models,
    the FIB on spread beliefs over many states (TagAvoid) and past
    MAX_SAWTOOTH_STATES (RockSample(11, 11)), whatever the beliefs."""
    from pomdpjax.solvers.pbvi.bounds import MAX_SAWTOOTH_STATES, UPPER_K, auto_upper_bound

    assert auto_upper_bound(None, 60) == "sawtooth"                 # Hallway: dense, small
    assert auto_upper_bound(None, UPPER_K) == "sawtooth"
    assert auto_upper_bound(None, 870) == "fib"                    # TagAvoid: spread beliefs
    assert auto_upper_bound(2048, 12545) == "sawtooth"             # RockSample_7_8
    assert auto_upper_bound(2048, MAX_SAWTOOTH_STATES) == "sawtooth"
    assert auto_upper_bound(2048, 247809) == "fib"                 # RockSample(11, 11)
