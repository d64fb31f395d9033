"""Validation at construction, range checks at eager entry points, traceable constructors."""
from __future__ import annotations

import ast
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pomdpjax.beliefs import Gaussian, Histogram, Particles, WeightedParticles
from pomdpjax.envs.tiger import LISTEN, make_tiger
from pomdpjax.models import (Agent, BlackboxPOMDP, ComposedPOMDP, Environment, LinearGaussianPOMDP,
                             Problem, TabularPOMDP, tabular_pomdp)
from pomdpjax.models.sparse import SparseTabularPOMDP, to_sparse
from pomdpjax.pytree import replace


@pytest.fixture(scope="module")
def tiger():
    return make_tiger()


def two_state(discount=0.9):
    T = np.tile(np.eye(2), (3, 1, 1))
    O = np.tile(np.array([[0.8, 0.2], [0.3, 0.7]]), (3, 1, 1))
    return tabular_pomdp(T, O, np.zeros((3, 2)), [0.5, 0.5], discount)


def counter_blackbox(discount=0.9, num_actions=3):
    def step(p, key, s, a):
        return s + a, (s + a) % 2, -1.0, False

    return BlackboxPOMDP(jnp.zeros(()), lambda p, k: jnp.int32(0), step, num_actions, discount)


def lgp(**kw):
    eye = jnp.eye(2)
    args = dict(A=eye, B=jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), C=eye, Q=0.1 * eye,
                Rn=0.2 * eye, init_mean=jnp.zeros(2), init_cov=eye, goal=jnp.ones(2))
    args.update(kw)
    return LinearGaussianPOMDP(**args)


# ----- construction -------------------------------------------------------------------
@pytest.mark.parametrize("discount", [-0.9, 0.0, 1.5, float("nan")])
def test_every_model_class_rejects_a_discount_outside_0_1(tiger, discount):
    with pytest.raises(ValueError, match=r"ComposedPOMDP: discount must be in \(0, 1\]"):
        replace(tiger, discount=discount)
    with pytest.raises(ValueError, match=r"BlackboxPOMDP: discount must be in \(0, 1\]"):
        counter_blackbox(discount)
    m = two_state()
    with pytest.raises(ValueError, match=r"TabularPOMDP: discount must be in \(0, 1\]"):
        replace(m, discount=discount)
    with pytest.raises(ValueError, match=r"SparseTabularPOMDP: discount"):
        replace(to_sparse(m), discount=discount)
    with pytest.raises(ValueError, match=r"LinearGaussianPOMDP: discount"):
        lgp(discount=discount)
    assert replace(tiger, discount=1.0).discount == 1.0


def test_sizes_and_callables_are_checked_at_construction(tiger):
    with pytest.raises(ValueError, match="num_actions must be a positive int, got 0"):
        counter_blackbox(num_actions=0)
    with pytest.raises(ValueError, match="num_actions must be a positive int"):
        replace(tiger, num_actions=2.5)
    with pytest.raises(ValueError, match=r"policy_model.num_actions=3 but num_actions=4"):
        replace(tiger, num_actions=4)
    with pytest.raises(ValueError, match="num_obs must be a positive int"):
        replace(tiger, num_obs=0)
    with pytest.raises(TypeError, match="step_fn must be a function"):
        BlackboxPOMDP(None, lambda p, k: 0, "step", 3, 0.9)


def test_raw_constructors_check_shapes_of_concrete_arrays():
    m = two_state()
    with pytest.raises(ValueError, match=r"TabularPOMDP: O must have shape \[A=3, S=2, O\], got \(2, 2, 2\)"):
        replace(m, O=m.O[:2])
    with pytest.raises(ValueError, match=r"TabularPOMDP: b0 must have shape \[S=2\]"):
        TabularPOMDP(m.T, m.O, m.R, jnp.ones(3) / 3, m.terminal, 0.9)
    sp = to_sparse(m)
    with pytest.raises(ValueError, match=r"SparseTabularPOMDP: R must have shape \[A=3, S=2\]"):
        replace(sp, R=jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"TabularPOMDP: T has an empty axis A"):
        replace(m, T=m.T[:0], O=m.O[:0], R=m.R[:0])
    with pytest.raises(ValueError, match=r"LinearGaussianPOMDP: C must have shape \[m, d=2\], got \(2, 3\)"):
        lgp(C=jnp.ones((2, 3)))


def test_checks_never_break_unflattening_under_jit_vmap_and_tree_map():
    m = two_state()
    # a stacked batch of models is a valid model; vmap rebuilds it from tracers
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), m, replace(m, R=m.R + 1.0))
    rewards = jax.vmap(lambda mm: mm.reward(0, 1, 1))(batch)
    np.testing.assert_allclose(rewards, [0.0, 1.0])
    assert float(jax.jit(lambda mm: mm.R.sum())(m)) == 0.0
    jax.tree_util.tree_map(lambda x: None, m)               # placeholder leaves
    jax.vmap(lambda mm: mm.T, in_axes=(jax.tree_util.tree_map(lambda _: 0, batch),))(batch)
    sp = to_sparse(m)
    jax.jit(lambda mm: mm.predict(mm.b0, 0))(sp)
    jax.jit(lambda mm: mm.transition_mean(mm.init_mean, 1))(lgp())


# ----- eager range checks ---------------------------------------------------------------
def test_histogram_update_range_checks_action_and_observation(tiger):
    b = Histogram.from_model(tiger)
    with pytest.raises(ValueError, match=r"action=7 is out of range: expected an integer in \[0, 3\)"):
        b.update(None, tiger, 7, 0)
    with pytest.raises(ValueError, match=r"observation=2 is out of range: expected an integer in \[0, 2\)"):
        b.update(None, tiger, LISTEN, 2)
    with pytest.raises(TypeError, match="action must be an integer"):
        b.update(None, tiger, 1.7, 0)
    m = two_state()
    hb = Histogram.from_model(m)
    with pytest.raises(ValueError, match=r"observation=5 is out of range: expected an integer in \[0, 2\)"):
        hb.update(None, m, 0, 5)
    with pytest.raises(ValueError, match=r"action=3 is out of range"):
        hb.update(None, to_sparse(m), 3, 0)
    # traced values are not checked (documented: no host sync inside jit)
    out = jax.jit(lambda a, o: b.update(None, tiger, a, o).probs)(LISTEN, 0)
    np.testing.assert_allclose(out, [0.85, 0.15], rtol=1e-5)


def test_tabular_and_blackbox_steps_range_check(tiger):
    m = two_state()
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"state=7 is out of range: expected an integer in \[0, 2\)"):
        m.step(key, 7, 0)
    with pytest.raises(ValueError, match=r"state=7 is out of range"):
        to_sparse(m).step(key, 7, 0)
    with pytest.raises(ValueError, match=r"next_state=2 is out of range"):
        m.observe(key, 2, 0)
    with pytest.raises(ValueError, match=r"action=5 is out of range: expected an integer in \[0, 3\)"):
        counter_blackbox().step(key, jnp.int32(0), 5)
    with pytest.raises(ValueError, match=r"action=3 is out of range"):
        lgp().step(key, jnp.zeros(2), 3)
    with pytest.raises(ValueError, match=r"action=4 is out of range"):
        Environment.create(key, tiger).step(key, 4)
    assert int(counter_blackbox().step(key, jnp.int32(0), 2).next_state) == 2


def test_particle_and_gaussian_updates_range_check(tiger):
    key = jax.random.key(1)
    p = Particles.from_states(jnp.zeros(16, jnp.int32))
    w = WeightedParticles.from_states(jnp.zeros(16, jnp.int32))
    for belief in (p, w):
        with pytest.raises(ValueError, match=r"action=7 is out of range"):
            belief.update(key, tiger, 7, 0)
        with pytest.raises(ValueError, match=r"observation=3 is out of range"):
            belief.update(key, tiger, LISTEN, 3)
    m = lgp()
    g = Gaussian.create(jnp.zeros(2), jnp.eye(2))
    with pytest.raises(ValueError, match=r"action=3 is out of range"):
        g.update(key, m, 3, jnp.zeros(2))
    with pytest.raises(ValueError, match=r"observation must be a float array of shape \(2,\)"):
        g.update(key, m, 0, jnp.zeros(3))
    assert jax.jit(lambda o: g.update(key, m, 0, o))(jnp.zeros(2)).mean.shape == (2,)


def test_problem_create_checks_agent_against_environment(tiger):
    from pomdpjax.policies import random_policy

    key = jax.random.key(0)
    m2 = tabular_pomdp(np.tile(np.eye(2), (2, 1, 1)), np.full((2, 2, 2), 0.5), np.zeros((2, 2)),
                       [0.5, 0.5], 0.9)
    agent = Agent.create(key, m2, Histogram.from_model(m2), random_policy())
    with pytest.raises(ValueError, match=r"action_spec Discrete\(n=2\) but the environment's has Discrete\(n=3\)"):
        Problem.create(agent, Environment.create(key, tiger))
    m3 = two_state()
    ok = Agent.create(key, m3, Histogram.from_model(m3), random_policy())
    assert Problem.create(ok, Environment.create(key, tiger)).env.model is tiger


# ----- traceable constructors -------------------------------------------------------------
def test_gaussian_create_traces_under_vmap_jit_and_grad():
    means = jnp.arange(6.0).reshape(3, 2)
    covs = jnp.broadcast_to(jnp.eye(2), (3, 2, 2))
    b = jax.vmap(Gaussian.create)(means, covs)
    assert b.mean.shape == (3, 2) and b.cov.shape == (3, 2, 2) and b.log_evidence.shape == (3,)
    bj = jax.jit(Gaussian.create)(means[0], covs[0])
    np.testing.assert_allclose(bj.mean, means[0])
    key = jax.random.key(0)
    g = jax.grad(lambda m: Gaussian.create(m, 2.0 * jnp.eye(2)).sample(key).sum())(jnp.ones(2))
    np.testing.assert_allclose(g, [1.0, 1.0])
    batched = Gaussian.create(means, jnp.eye(2))            # a shared covariance
    assert batched.cov.shape == (3, 2, 2)
    samples = jax.vmap(lambda bb, k: bb.sample(k))(batched, jax.random.split(key, 3))
    assert samples.shape == (3, 2)


def test_gaussian_create_still_checks_concrete_values():
    with pytest.raises(ValueError, match=r"cov must have shape \[d=2, d=2\]"):
        Gaussian.create(jnp.zeros(2), jnp.eye(3))
    with pytest.raises(ValueError, match=r"cov must have shape \[d=2, d=2\] or \[3, d=2, d=2\]"):
        Gaussian.create(jnp.zeros((3, 2)), jnp.ones((4, 2, 2)))
    with pytest.raises(ValueError, match="symmetric"):
        Gaussian.create(jnp.zeros(2), jnp.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(ValueError, match="positive semi-definite"):
        Gaussian.create(jnp.zeros(2), -jnp.eye(2))
    with pytest.raises(ValueError, match=r"mean must have shape \[d\]"):
        Gaussian.create(0.0, jnp.eye(1))


def test_histogram_create_traces_and_checks_concrete_probs():
    h = jax.jit(Histogram.create)(jnp.array([0.25, 0.75]))
    np.testing.assert_allclose(h.probs, [0.25, 0.75])
    hv = jax.vmap(Histogram.create)(jnp.array([[0.5, 0.5], [1.0, 0.0]]))
    assert hv.probs.shape == (2, 2)
    with pytest.raises(ValueError, match="probs sums to 0.9"):
        Histogram.create([0.4, 0.5])


# ----- module layering ---------------------------------------------------------------------
def _imports(path: Path, package: str) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):               # function-level (lazy) imports count too
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(package):
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith(package))
    return out


def test_models_and_beliefs_have_no_import_cycle():
    root = Path(__file__).parents[1] / "pomdpjax"
    graph = {}
    for sub in ("models", "beliefs"):
        for path in (root / sub).rglob("*.py"):
            mod = "pomdpjax." + ".".join(path.relative_to(root).with_suffix("").parts)
            mod = mod.removesuffix(".__init__")
            graph[mod] = {m for m in _imports(path, "pomdpjax.") if m.startswith(("pomdpjax.models", "pomdpjax.beliefs"))}
    state: dict[str, int] = {}

    def visit(m, trail):
        if state.get(m) == 1:
            pytest.fail("import cycle: " + " -> ".join(trail[trail.index(m):] + [m]))
        if state.get(m) == 2 or m not in graph:
            return
        state[m] = 1
        for n in sorted(graph[m]):
            # a package's __init__ importing its own modules is not a cycle edge back
            if not (n.startswith(m + ".") and m in ("pomdpjax.models", "pomdpjax.beliefs",
                                                     "pomdpjax.models.io")):
                visit(n, trail + [m])
        state[m] = 2

    for m in sorted(graph):
        visit(m, [])
    assert "pomdpjax.models.tabular" not in graph["pomdpjax.models.protocol"]
