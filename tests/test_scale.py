"""The reward range and the exploration constant derived from it."""
from __future__ import annotations

import jax
import numpy as np
import pytest

import pomdpjax as pj
from pomdpjax.models.sparse import sparse_tabular_pomdp
from pomdpjax.models.tabular import tabular_pomdp
from pomdpjax.solvers.scale import auto_exploration_const, reward_range


def two_state_tabular(R, T=None, terminal=None):
    T = np.full((1, 2, 2), 0.5) if T is None else T
    O = np.full((1, 2, 2), 0.5)
    return tabular_pomdp(T, O, R, np.array([0.5, 0.5]), 0.9, terminal)


def test_tiger_exact_from_its_parts_and_its_table():
    tiger = pj.make("tiger")                           # composed, enumerable: exact
    assert reward_range(tiger) == (-100.0, 10.0)
    assert reward_range(tiger.as_tabular()) == (-100.0, 10.0)
    assert auto_exploration_const(tiger) == 110.0
    assert auto_exploration_const(tiger, scale=0.5) == 55.0


def test_tabular_skips_unreachable_transitions_and_terminal_states():
    T = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    R = np.array([[[2.0, 1000.0], [-3.0, 5.0]]])       # 1000: T = 0; -3: T = 0
    assert reward_range(two_state_tabular(R, T)) == (2.0, 5.0)
    R2 = np.array([[[2.0, 2.0], [-50.0, -50.0]]])      # state 1 terminal: not counted
    assert reward_range(two_state_tabular(R2, terminal=np.array([False, True]))) == (2.0, 2.0)


def test_constant_rewards_fall_back():
    m = two_state_tabular(np.full((1, 2, 2), 3.0))
    assert reward_range(m) == (3.0, 3.0)
    assert auto_exploration_const(m) == 1.0
    assert auto_exploration_const(m, fallback=2.5) == 2.5


def test_sparse_uses_expected_rewards():
    m = sparse_tabular_pomdp(np.array([[[0], [1]]]), np.ones((1, 2, 1)), np.full((1, 2, 2), 0.5),
                             np.array([[-4.0, 6.0]]), np.array([0.5, 0.5]), 0.9)
    assert reward_range(m) == (-4.0, 6.0)


def test_sampled_estimate_is_seeded_and_finds_tigers_range():
    tiger = pj.make("tiger")
    a = reward_range(tiger, jax.random.key(3), method="sample", num_rollouts=16, horizon=16)
    b = reward_range(tiger, jax.random.key(3), method="sample", num_rollouts=16, horizon=16)
    assert a == b == (-100.0, 10.0)


def test_bad_arguments_are_named():
    tiger = pj.make("tiger")
    with pytest.raises(ValueError, match="method"):
        reward_range(tiger, method="exakt")
    with pytest.raises(ValueError, match="key"):
        reward_range(tiger, method="sample")
    with pytest.raises(ValueError, match="num_rollouts"):
        reward_range(tiger, jax.random.key(0), method="sample", num_rollouts=0)
    with pytest.raises(ValueError, match="method='exact'"):
        reward_range(pj.make("lightdark"), method="exact")
    with pytest.raises(ValueError, match="key"):
        auto_exploration_const(pj.make("lightdark"))
    with pytest.raises(ValueError, match="scale"):
        auto_exploration_const(tiger, scale=0.0)
    with pytest.raises(ValueError, match="fallback"):
        auto_exploration_const(tiger, fallback=float("nan"))
