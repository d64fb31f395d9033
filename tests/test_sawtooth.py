"""The sawtooth upper bound and PBVI's use of it.

Truth: the dense ratio computation (the definition), positive homogeneity, the
converged lower bound on Tiger (every valid upper bound lies above it) and
SARSOP's converged Tiger value (REFERENCE.md: 19.3711 / 19.3721).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pomdpjax
from pomdpjax.solvers.alpha import linear_model
from pomdpjax.solvers.qmdp import fast_informed_bound
from pomdpjax.solvers.sawtooth import (UpperPoints, point_update, sawtooth_values,
                                       trajectory_update, upper_q, with_points)
import pomdpjax.solvers.pbvi as pbvi_mod
from pomdpjax.solvers.pbvi import kernels


def _sparse_beliefs(rng, n, S, k):
    B = np.zeros((n, S), np.float32)
    for i in range(n):
        B[i, rng.choice(S, k, replace=False)] = rng.dirichlet(np.ones(k))
    return B


def test_sawtooth_paths_agree_and_truncation_only_loosens():
    rng = np.random.default_rng(0)
    S, A = 24, 3
    q = rng.normal(size=(A, S)).astype(np.float32) + 5.0
    pts = np.concatenate([_sparse_beliefs(rng, 6, S, 2), _sparse_beliefs(rng, 4, S, 5)])
    corner = np.max(q, axis=0)
    vals = pts @ corner - rng.uniform(0.5, 3.0, size=len(pts))          # below the corners
    bd = with_points(q, pts, vals.astype(np.float32), 16)
    # queries: scaled copies of the points and random sparse vectors covering them
    P = np.concatenate([pts[:3] * 0.4, _sparse_beliefs(rng, 5, S, 8)])
    P[3:, :] += 0.5 * pts[:5]                                            # supports cover pts
    P = jnp.asarray(P[:, None, :], jnp.float32)                         # [M, 1, S]
    dense = np.asarray(sawtooth_values(bd, P))
    idx = jax.lax.top_k(P[:, 0], 16)[1]                                 # all non-zeros
    np.testing.assert_allclose(np.asarray(sawtooth_values(bd, P, idx)), dense, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(sawtooth_values(bd, P, None, 16)), dense, rtol=1e-5)
    # too few entries: never below the exact value (a valid, looser bound)
    assert np.all(np.asarray(sawtooth_values(bd, P, None, 3)) >= dense - 1e-5)
    # a point is its own value; homogeneity; never above FIB or the corners
    np.testing.assert_allclose(dense[:3, 0], 0.4 * np.minimum(vals[:3], np.max(pts[:3] @ q.T, 1)),
                               rtol=1e-5)
    np.testing.assert_allclose(np.asarray(sawtooth_values(bd, 3.0 * P)), 3.0 * dense, rtol=1e-5)
    assert np.all(dense[:, 0] <= np.max(np.asarray(P[:, 0]) @ q.T, axis=1) + 1e-5)


@pytest.fixture(scope="module")
def tiger():
    return linear_model(pomdpjax.make("tiger").as_tabular())


def test_upper_backups_converge_above_the_optimum_on_tiger(tiger):
    """Upper backups at the beliefs reachable by listening (and at the corners)
    bring the bound at b0 down to Tiger's optimum and never below a lower bound."""
    q = fast_informed_bound(tiger).policy.alphas
    ks = np.arange(-10, 11)
    p = 0.85 ** ks / (0.85 ** ks + 0.15 ** ks)
    B = np.stack([p, 1 - p], 1).astype(np.float32)
    store = UpperPoints(q, min_capacity=32)
    eye = jnp.eye(2, dtype=jnp.float32)
    update = jax.jit(point_update)
    for _ in range(250):
        bd = store.bound()
        v, cur = update(tiger, bd, jnp.asarray(B))
        store.add(B, np.minimum(np.asarray(v), np.asarray(cur)))
        store.lower_corners(np.asarray(update(tiger, bd, eye)[0]))
    up = np.asarray(sawtooth_values(store.bound(), jnp.asarray(B)[:, None, :]))[:, 0]
    lower = pbvi_mod.pbvi(pomdpjax.make("tiger").as_tabular(), 30.0, tol=1e-3,
                          upper_bound="fib").policy
    low = np.max(B @ np.asarray(lower.alphas).T, axis=1)
    assert np.all(up >= low - 1e-3), (up, low)
    assert len(store) == len(B)          # one point per distinct belief
    assert 19.3711 - 1e-3 <= up[10] <= 19.3721 + 2e-3, up[10]


def test_trajectory_update_carries_value_back(tiger):
    """One backward pass along a trajectory (listening from belief k = 5 back to
    b0, k the count of "hear left" minus "hear right") lowers the bound at an
    earlier step through the points made at the later ones, more than one
    backup against the starting bound does, and never does worse."""
    q = fast_informed_bound(tiger).policy.alphas
    ks = np.arange(5, -1, -1)
    p = 0.85 ** ks / (0.85 ** ks + 0.15 ** ks)
    traj = jnp.asarray(np.stack([p, 1 - p], 1)[:, None, :], jnp.float32)      # [H, 1, S]
    ok = jnp.ones((6, 1), bool)
    bd = UpperPoints(q, min_capacity=8).bound()
    vals, imp = trajectory_update(tiger, bd, traj, ok, window=2)
    vals = np.asarray(vals)[:, 0]
    single = np.asarray(point_update(tiger, bd, traj[:, 0])[0])
    assert np.all(vals <= single + 1e-4)
    assert vals[3] < single[3] - 1.0                  # k = 2, through the point at k = 1
    assert bool(imp[3, 0])                            # it becomes a new point


def test_pbvi_upper_bound_arguments(tiger):
    m = pomdpjax.make("tiger").as_tabular()
    with pytest.raises(ValueError, match="upper_bound"):
        pbvi_mod.pbvi(m, 1.0, upper_bound="hull")
    with pytest.raises(ValueError, match="upper_share"):
        pbvi_mod.pbvi(m, 1.0, upper_share=1.5)
    with pytest.raises(ValueError, match="upper_trajectories"):
        pbvi_mod.pbvi(m, 1.0, upper_trajectories=0)


def test_batched_and_looped_actions_back_up_the_same(monkeypatch):
    """The point backup gives the same vectors whether its actions run as one
    batch (small models) or in a loop (large ones)."""
    rng = np.random.default_rng(1)
    S, A, nO = 12, 4, 3
    T = rng.dirichlet(np.ones(S), size=(A, S))
    m = linear_model(pomdpjax.tabular_pomdp(T, rng.dirichlet(np.ones(nO), size=(A, S)),
                                            rng.normal(size=(A, S)), np.full(S, 1.0 / S), 0.9))
    B = jnp.asarray(rng.dirichlet(np.ones(S), size=7), jnp.float32)
    al = jnp.asarray(rng.normal(size=(5, S)), jnp.float32)
    ac = jnp.asarray(rng.integers(0, A, 5), jnp.int32)
    assert kernels.vectorise_actions(m, 7, 5, None)
    batched = kernels.point_backup(m, B, al, ac)
    monkeypatch.setattr(kernels, "vectorise_actions", lambda *a, **k: False)
    looped = kernels.point_backup(m, B, al, ac)
    for x, y in zip(batched, looped):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-6)
