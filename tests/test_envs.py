"""Conformance suite over every registered environment, and tabular exports checked
against sampling frequencies of the generative functions."""
from __future__ import annotations

import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import pomdpjax as pj
from pomdpjax.envs import lightdark, loadunload, rocksample, tag
from pomdpjax.models.agent import Environment
from pomdpjax.models.protocol import model_action_spec
from pomdpjax.models.specs import Box
from pomdpjax.policies import random_policy
from pomdpjax.simulate import run_episode

#: concrete instances of the registry's patterns (any other pattern gets 3 per field).
CONCRETE = {"rocksample-{n}-{k}": "rocksample-7-8", "mos-{w}x{l}-{t}t-{o}o": "mos-5x5-2t-3o",
            "mos-world{n}": "mos-world0", "search3d-{n}n-{k}k": "search3d-4n-2k"}
MAX_STEPS = 15
BATCH = 8


def concrete_names() -> list[str]:
    out = []
    for name in pj.list_envs():
        if "{" in name:
            out.append(CONCRETE.get(name, re.sub(r"\{\w+\}", "3", name)))
        else:
            out.append(name)
    return out


#: the MJX scenes run physics in every step: tests/test_search3d_mjx.py covers them
#: (with MJX installed), on compiled programs shared across its tests.
ENV_NAMES = [n for n in concrete_names() if not n.startswith("search3d-mjx")]


def _box(model) -> Box | None:
    """The model's action box, or ``None`` for a finite action set."""
    spec = model_action_spec(model)
    return spec if isinstance(spec, Box) else None


def _an_action(model, t: int):
    """A valid action: ``t mod A``, or a point of the box that moves with ``t``."""
    box = _box(model)
    if box is None:
        return jnp.asarray(t % model.num_actions, jnp.int32)
    lo, hi = np.nan_to_num(box.low_array, neginf=-1.0), np.nan_to_num(box.high_array, posinf=1.0)
    return jnp.asarray(lo + (hi - lo) * ((t % 4) + 0.5) / 4, box.dtype)


def _shape_dtype(tree):
    return jax.tree_util.tree_map(lambda x: (jnp.shape(x), jnp.result_type(x)), tree)


class Compiled:
    """One environment with its jitted single and batched random-policy episodes
    (compiled once per module, reused by several tests)."""

    def __init__(self, name: str):
        self.name = name
        self.model = pj.make(name)
        self.belief = pj.make_belief(name, jax.random.key(1), self.model)
        planner = random_policy(update_belief=True)
        m, b = self.model, self.belief

        def episode(k):
            return run_episode(k, m, m, b, planner, MAX_STEPS)

        self.single = jax.jit(episode)
        self.batched = jax.jit(jax.vmap(episode))
        self.keys = jax.random.split(jax.random.key(7), BATCH)
        self._episodes = None

    @property
    def episodes(self):
        """``batched(keys)``, run once and shared by the tests that read it (a
        particle belief's episodes take seconds to run on the suite's unoptimised
        programs)."""
        if self._episodes is None:
            self._episodes = self.batched(self.keys)
        return self._episodes


_CACHE: dict[str, Compiled] = {}


@pytest.fixture(scope="module", params=ENV_NAMES)
def env(request) -> Compiled:
    if request.param not in _CACHE:
        _CACHE[request.param] = Compiled(request.param)
    return _CACHE[request.param]


def test_registry_lists_every_domain():
    names = pj.list_envs()
    for want in ("tiger", "rocksample-{n}-{k}", "tag", "lightdark", "loadunload"):
        assert want in names


# ----- conformance -----------------------------------------------------------------
def test_episode_single_equals_batched_and_is_deterministic(env):
    keys, batch = env.keys, env.episodes
    for i in (0, BATCH - 1):
        one = env.single(keys[i])
        again = env.single(keys[i])
        chex.assert_trees_all_equal(one, again)
        chex.assert_trees_all_close(jax.tree_util.tree_map(lambda x: x[i], batch), one,
                                    atol=1e-5, rtol=1e-5)
    assert batch.rewards.shape == (BATCH, MAX_STEPS) and batch.rewards.dtype == jnp.float32
    box = _box(env.model)
    acts = np.asarray(batch.actions)
    if box is None:
        assert batch.actions.dtype == jnp.int32
        assert np.all((acts >= 0) & (acts < env.model.num_actions))
    else:   # continuous actions: inside the box
        assert batch.actions.dtype == box.dtype and acts.shape[2:] == tuple(box.shape)
        assert np.all((acts >= box.low_array) & (acts <= box.high_array))
    assert np.all(np.isfinite(np.asarray(batch.rewards)))


def test_terminal_handling(env):
    """Once an episode stops being active it stays inactive with zero rewards; an
    episode ends early only when it reached a terminal state."""
    ep = env.episodes
    active = np.asarray(ep.active)
    rewards = np.asarray(ep.rewards)
    assert np.all(np.diff(active.astype(int), axis=1) <= 0)
    assert np.all(rewards[~active] == 0.0)
    steps = np.asarray(ep.steps)
    np.testing.assert_array_equal(steps, active.sum(1))
    assert np.all(np.asarray(ep.terminated)[steps < MAX_STEPS])
    s0 = env.model.init_state(jax.random.key(0))
    assert not bool(env.model.is_terminal(s0))
    assert jnp.shape(env.model.is_terminal(s0)) == () and jnp.result_type(env.model.is_terminal(s0)) == bool


def test_step_compiles_once_and_keeps_its_types(env):
    model = env.model
    chex.clear_trace_counter()

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(k, s, a):
        return model.step(k, s, a)

    s = model.init_state(jax.random.key(0))
    spec0 = _shape_dtype(s)
    for t in range(4):
        k = jax.random.key(10 + t)
        a = _an_action(model, t)
        out = step(k, s, a)
        assert _shape_dtype(out.next_state) == spec0, "step changed the state's shapes/dtypes"
        assert out.reward.shape == () and out.reward.dtype == jnp.float32
        assert out.done.shape == () and out.done.dtype == jnp.bool_
        key = model.obs_key(out.observation)
        # an int32 scalar, or an exact int32[W] vector (object-factored models)
        assert key.ndim in (0, 1) and key.dtype == jnp.int32
        s = jax.tree_util.tree_map(lambda x: x, out.next_state)
        if bool(out.done):
            s = model.init_state(k)


def test_legal_actions_mask(env):
    model = env.model
    if _box(model) is not None:
        pytest.skip("continuous actions: no legal-action mask")
    s = model.init_state(jax.random.key(0))
    mask = model.legal_actions(s)
    assert mask.shape == (model.num_actions,) and mask.dtype == jnp.bool_
    assert bool(jnp.any(mask))


def test_out_of_range_action_raises(env):
    model = env.model
    s = model.init_state(jax.random.key(0))
    box = _box(model)
    if box is not None:
        outside = jnp.asarray(np.nan_to_num(box.high_array, posinf=1e30) + 1.0, box.dtype)
        with pytest.raises(ValueError, match="action"):
            Environment(model, s).step(jax.random.key(0), outside)
        return
    bad = model.num_actions
    with pytest.raises(ValueError, match=rf"action={bad} is out of range.*\[0, {bad}\)"):
        Environment(model, s).step(jax.random.key(0), jnp.int32(bad))


@pytest.mark.parametrize("name", ["rocksample-4-2", "tag", "lightdark", "loadunload"])
def test_concrete_step_rejects_bad_action(name):
    model = pj.make(name)
    s = model.init_state(jax.random.key(0))
    for bad in (-1, model.num_actions):
        with pytest.raises(ValueError, match=rf"action={bad} is out of range"):
            model.step(jax.random.key(0), s, jnp.int32(bad))


def test_unknown_env_lists_valid_names():
    with pytest.raises(ValueError, match=r"unknown environment 'nope'.*valid names:.*rocksample.*tag.*tiger"):
        pj.make("nope")


def test_vmap_over_models():
    """Numeric parameters are leaves: a stacked batch of models vmaps."""
    models = [rocksample.make_rocksample(4, 2, half_efficiency=h) for h in (1.0, 1000.0)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *models)
    s = models[0].init_state(jax.random.key(0))
    p = jax.vmap(lambda m: m.check_accuracy(s.position, 0))(stacked)
    np.testing.assert_allclose(p, [m.check_accuracy(s.position, 0) for m in models], rtol=1e-6)
    assert p[0] < p[1]
    lds = [lightdark.make_lightdark(light_x=x) for x in (0.0, 5.0)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *lds)
    var = jax.vmap(lambda m: m.obs_variance(jnp.float32(0.0)))(stacked)
    np.testing.assert_allclose(var, [0.05 ** 2, 0.5 * 25 + 0.05 ** 2], rtol=1e-5)


# ----- tabular export vs sampling ------------------------------------------------------
def sampling_check(model, tab, state_index, n_draws: int, seed: int = 0, joint: bool = True):
    """Draw ``n_draws`` steps from every non-terminal (s, a) and compare them with
    the tabular export.

    ``joint=True`` compares the joint frequencies of (s', o) with
    ``T[a, s, s'] O[a, s', o]``; ``joint=False`` (for large S x O) compares the
    frequencies of s' with ``T[a, s, s']`` and requires ``O[a, s', o] > 0`` for
    every drawn pair (enough when observations are deterministic given s').

    Checks: (1) outcomes of probability zero are never drawn; (2) every sampled
    reward equals ``R[a, s, s']``; (3) a pooled chi-square test over all rows
    (cells with expected count < 5 merged per row) has p-value > 1e-4 (fixed seed,
    so the outcome is deterministic); (4) every frequency lies within 6 standard
    errors of its probability.
    """
    states = model.enumerate_states()
    S, A, nO = tab.num_states, tab.num_actions, tab.num_obs
    T, O, R = (np.asarray(x, np.float64) for x in (tab.T, tab.O, tab.R))
    rows = np.flatnonzero(~np.asarray(tab.terminal))
    ncat = S * nO if joint else S

    def draws(key, s_idx, a):
        s = jax.tree_util.tree_map(lambda x: x[s_idx], states)
        out = jax.vmap(model.step, in_axes=(0, None, None))(jax.random.split(key, n_draws), s, a)
        j = jax.vmap(state_index)(out.next_state)
        o = jax.vmap(model.obs_key)(out.observation)
        cat = j * nO + o if joint else j
        counts = jnp.zeros((ncat,), jnp.int32).at[cat].add(1)
        return counts, j, o, out.reward

    @jax.jit
    def for_action(key, a):
        keys = jax.random.split(key, len(rows))
        return jax.lax.map(lambda ks: draws(ks[0], ks[1], a), (keys, jnp.asarray(rows)))

    chi2, dof, worst = 0.0, 0, 0.0
    for a in range(A):
        counts, js, os_, rews = (np.asarray(x) for x in for_action(jax.random.key(seed + a), jnp.int32(a)))
        if joint:
            p = (T[a, rows][:, :, None] * O[a][None]).reshape(len(rows), -1)
        else:
            p = T[a, rows]
            assert np.all(O[a, js, os_] > 0), f"a={a}: drew an observation of probability 0"
        bad = np.argwhere((p <= 0) & (counts > 0))
        assert bad.size == 0, f"a={a} s={rows[bad[0, 0]]}: drew an outcome of probability 0"
        np.testing.assert_allclose(rews, R[a, rows[:, None], js], atol=1e-4,
                                   err_msg=f"sampled rewards differ from R[a={a}]")
        e = n_draws * p
        big = e >= 5
        e_rest, c_rest = np.where(big, 0, e).sum(1), np.where(big, 0, counts).sum(1)
        chi2 += float(np.sum(np.where(big, (counts - e) ** 2 / np.where(big, e, 1), 0.0)))
        chi2 += float(np.sum(np.where(e_rest > 0, (c_rest - e_rest) ** 2 / np.maximum(e_rest, 1e-300), 0.0)))
        cells = big.sum(1) + (e_rest > 0)
        dof += int(np.sum(np.maximum(cells - 1, 0)))
        se = np.sqrt(p * (1 - p) / n_draws) + 1e-12
        worst = max(worst, float(np.max(np.abs(counts / n_draws - p) / se)))
    pval = stats.chi2.sf(chi2, dof) if dof > 0 else 1.0
    assert pval > 1e-4, f"chi-square {chi2:.1f} on {dof} dof, p = {pval:.2e}"
    assert worst < 6.0, f"a frequency is {worst:.1f} standard errors off"
    return chi2, dof


def test_tiger_tabular_matches_sampling():
    model = pj.make("tiger")
    tab = model.as_tabular()
    np.testing.assert_allclose(tab.O[0], [[0.85, 0.15], [0.15, 0.85]], atol=1e-6)
    _, dof = sampling_check(model, tab, lambda s: s, n_draws=20000)
    assert dof > 0


def test_small_rocksample_tabular_matches_sampling():
    model = pj.make("rocksample-4-2")
    tab = model.as_tabular()
    assert tab.num_states == 4 * 4 * 4 + 1 and tab.num_actions == 7 and tab.num_obs == 3
    # (that the explicit rows sum to 1 before tabulate renormalises them is
    # test_explicit_interface_is_normalised_and_consistent)
    np.testing.assert_allclose(np.asarray(tab.b0).sum(), 1.0, atol=1e-6)
    _, dof = sampling_check(model, tab, model.state_index, n_draws=2000)
    assert dof > 0


def test_loadunload_tabular_matches_sampling():
    model = pj.make("loadunload")
    sampling_check(model, model.as_tabular(), model.state_index, n_draws=200)


@pytest.mark.slow
def test_tag_tabular_matches_sampling():
    model = pj.make("tag")
    _, dof = sampling_check(model, model.as_tabular(), model.state_index, n_draws=500, joint=False)
    assert dof > 1000


# ----- invariants of the explicit interface (property tests) ------------------------------
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_DISCRETE = ("rocksample-4-2", "tag", "loadunload", "tiger")
_MODELS: dict[str, tuple] = {}


def _explicit_checks(name):
    """A jitted ``(key, s_idx, a) -> (row sum of T, log T(s'|s,a), Σ_o O, log O(o|s',a))``."""
    if name not in _MODELS:
        model = pj.make(name)
        states = model.enumerate_states()
        index = getattr(model, "state_index", lambda s: s)
        n_obs = model.num_obs

        @jax.jit
        def f(key, i, a):
            s = jax.tree_util.tree_map(lambda x: x[i], states)
            row = jax.vmap(lambda s2: jnp.exp(model.transition_log_prob(s2, s, a)))(states)
            out = model.step(key, s, a)
            s2 = jax.tree_util.tree_map(lambda x: x[index(out.next_state)], states)
            obs = jax.vmap(lambda o: jnp.exp(model.obs_log_prob(o, s2, a)))(jnp.arange(n_obs))
            return (row.sum(), model.transition_log_prob(out.next_state, s, a), obs.sum(),
                    model.obs_log_prob(out.observation, out.next_state, a))

        _MODELS[name] = (model, f, int(jax.tree_util.tree_leaves(states)[0].shape[0]))
    return _MODELS[name]


@pytest.mark.parametrize("name", _DISCRETE)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_explicit_interface_is_normalised_and_consistent(name, data):
    """For any state and action: T(.|s,a) sums to 1 over the enumeration, O(.|s',a)
    sums to 1 over the observations, and what ``step`` draws has positive probability."""
    model, f, S = _explicit_checks(name)
    i = data.draw(st.integers(0, S - 1), label="state")
    a = data.draw(st.integers(0, model.num_actions - 1), label="action")
    seed = data.draw(st.integers(0, 2**31 - 1), label="seed")
    row, lt, obs, lo = f(jax.random.key(seed), jnp.int32(i), jnp.int32(a))
    np.testing.assert_allclose(float(row), 1.0, atol=1e-5)
    np.testing.assert_allclose(float(obs), 1.0, atol=1e-5)
    assert np.isfinite(float(lt)) and np.isfinite(float(lo))
