"""Load/Unload: the shuttle cycle by hand, an exact belief update by hand, and the
tabular export's value of a hand policy against its closed form."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.beliefs import Histogram
from pomdpjax.envs.loadunload import (LEFT, OBS_LOAD, OBS_MIDDLE, OBS_UNLOAD, RIGHT, LoadUnloadState,
                                      make_loadunload)


@pytest.fixture(scope="module")
def model():
    return pj.make("loadunload")


def s(p, loaded):
    return LoadUnloadState(jnp.int32(p), jnp.asarray(loaded))


def test_shuttle_cycle(model):
    k = jax.random.key(0)
    x = s(2, False)
    rewards, obs = [], []
    for a in [LEFT, LEFT, LEFT, RIGHT, RIGHT, RIGHT, RIGHT, RIGHT, LEFT]:
        out = model.step(k, x, jnp.int32(a))
        rewards.append(float(out.reward))
        obs.append(int(out.observation))
        x = out.next_state
        assert not bool(out.done)
    #          to 1    to 0 (loads) bump   1      2      3    4 (+1)  bump   3
    assert rewards == [0, 0, 0, 0, 0, 0, 1.0, 0, 0]
    assert obs == [OBS_MIDDLE, OBS_LOAD, OBS_LOAD, OBS_MIDDLE, OBS_MIDDLE, OBS_MIDDLE,
                   OBS_UNLOAD, OBS_UNLOAD, OBS_MIDDLE]
    assert int(x.position) == 3 and not bool(x.loaded)


def test_histogram_update_by_hand(model):
    """Uniform start (unloaded), LEFT, observe 'middle': the cell was 2, 3 or 4 and
    is now 1, 2 or 3, each with probability 1/3, still unloaded."""
    b = Histogram.from_model(model)
    np.testing.assert_allclose(b.probs, np.tile([0.2, 0.0], 5), atol=1e-7)
    b2 = b.update(None, model, jnp.int32(LEFT), jnp.int32(OBS_MIDDLE))
    want = np.zeros(10)
    want[[2, 4, 6]] = 1 / 3                                   # index 2 * position + loaded
    np.testing.assert_allclose(b2.probs, want, atol=1e-6)
    np.testing.assert_allclose(np.exp(b2.log_evidence), 3 / 5, atol=1e-6)
    b3 = b2.update(None, model, jnp.int32(LEFT), jnp.int32(OBS_LOAD))   # only cell 1 reaches 0
    want = np.zeros(10)
    want[1] = 1.0
    np.testing.assert_allclose(b3.probs, want, atol=1e-6)


def test_tabular_value_of_the_shuttle_policy():
    """From (0, loaded), the policy 'right until the unload end, then left until the
    load end' earns 1 every 2(n-1) steps, first at step n-1 (0-based n-2):
    V = γ^(n-2) / (1 - γ^(2(n-1))). Evaluated on the tabular export by solving the
    policy's linear system."""
    n, g = 5, 0.95
    m = make_loadunload(n)
    tab = m.as_tabular()
    T, R = np.asarray(tab.T, np.float64), np.asarray(tab.R, np.float64)
    # the policy needs the loaded bit: go right when loaded, left otherwise
    act = np.array([RIGHT if (i % 2) else LEFT for i in range(2 * n)])
    P = T[act, np.arange(2 * n)]
    r = (T * R).sum(-1)[act, np.arange(2 * n)]
    V = np.linalg.solve(np.eye(2 * n) - g * P, r)
    np.testing.assert_allclose(V[2 * 0 + 1], g ** (n - 2) / (1 - g ** (2 * (n - 1))), rtol=1e-5)


def test_bad_length():
    with pytest.raises(ValueError, match=r"n \(corridor length\) must be >= 2, got 1"):
        make_loadunload(1)
