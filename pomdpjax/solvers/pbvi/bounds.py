"""PBVI's bounds at ``b0`` besides the vector set: the blind-policy vectors the
set starts from, the fast informed bound's one-step lookahead at ``b0``, and the
sawtooth rounds (upper backups along the guided trajectories, at the point
masses and at ``b0``; the bound itself is :mod:`pomdpjax.solvers.sawtooth`)."""
from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import device_array
from pomdpjax.solvers.alpha import (AlphaVectorPolicy, check_discount, linear_model,
                                    masked_reward, terminal_mask)
from pomdpjax.solvers.sawtooth import Sawtooth, UpperPoints, trajectory_update


@partial(jax.jit, static_argnames=("max_iter",))
def blind_vectors(model, tol, max_iter: int):
    """float32[A, S] blind-policy vectors and int32[A] the iterations each took.

    Each action iterates on its own (``lax.map`` of a ``while_loop`` over one
    ``[S]`` vector), from its own floor ``min_s R(a, s) / (1 - g)`` (with 0 in
    the minimum where terminal states exist): an action's loop stops when its
    own vector has converged. One loop over all actions from the global floor
    would make every action iterate as long as the slowest, from the lowest
    start (on RockSample_7_8 the moves converge in a few iterations and the
    checks in one, while the slowest action takes hundreds)."""
    r = masked_reward(model)                                          # [A, S]
    term = terminal_mask(model)
    # masked_reward is 0 at terminal states, so where they exist this minimum
    # is already at most 0
    rmin = jnp.min(r, axis=1)                                         # [A]
    g = model.discount

    def one(args):
        ra, a, lo = args

        def body(c):
            al, _, k = c
            al2 = jnp.where(term, 0.0, ra + g * model.expect_next(al, a))
            return al2, jnp.max(jnp.abs(al2 - al)), k + 1

        def cond(c):
            return (c[1] > tol) & (c[2] < max_iter)

        a0 = jnp.full(ra.shape, lo / (1.0 - g), jnp.float32)
        al, _, k = jax.lax.while_loop(cond, body, (a0, jnp.asarray(jnp.inf, jnp.float32),
                                                   jnp.asarray(0, jnp.int32)))
        return al, k

    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    return jax.lax.map(one, (r, acts, rmin))


def blind_lower_bound(model: Any, tol: float = 1e-4, max_iter: int = 10_000) -> AlphaVectorPolicy:
    """The blind-policy vectors: ``alpha_a`` = value of "always do ``a``" (from below).

    Each vector is iterated up from the constant ``min_s R(a, s) / (1 - g)`` (0
    in the minimum where terminal states exist), a floor of its blind policy's
    value from which the policy's backup only rises, so every iterate is a lower
    bound; it stops when an iteration changes it by at most ``tol``.

    Returns an :class:`AlphaVectorPolicy` with ``A`` vectors (``actions = arange(A)``);
    each vector is at most the value of its blind policy, so ``max_a alpha_a . b`` is
    a lower bound on ``V*(b)`` at every belief.
    """
    model = linear_model(model)
    check_discount(model, "blind lower bound")
    al, _ = blind_vectors(model, np.float32(tol), int(max_iter))
    return AlphaVectorPolicy(al, device_array(np.arange(model.num_actions), np.int32))


MAX_CORNER_STATES = 1024      # upper backups at every point mass up to this many states
# The sawtooth's rounds start at the later of the first sweep's end and two
# seconds of solving (compilation excluded); until then the time is the lower
# bound's alone. A round, with its compilation, before the first sweeps rarely
# tightens the bound and delays the lower bound's early progress (on Hallway2,
# which reaches SARSOP's bounds within its first seconds, several times over).
# A fixed wait after the first sweep instead delays RockSample_7_8's guided
# trajectories by an expansion, and with them its 60 s bound. Two seconds rather
# than one keeps a guided round from starting just before RockSample_7_8 reaches
# its 1 s bound and leaves its 10 s and 60 s bounds unchanged; Hallway and
# Hallway2 reach all three bounds before the start either way. Chosen by
# measurement on Hallway, Hallway2 and RockSample_7_8 (benchmarks/offline.py).
UPPER_START_S = 2.0
upper_trajectory = jax.jit(trajectory_update, static_argnames=(
    "support", "window", "sequential", "k", "tail_support", "tail_k"))
UPPER_K = 256                 # dense beliefs: sawtooth ratios on each successor's 256 largest entries (exact below 256 states)
MAX_SAWTOOTH_STATES = 1 << 16  # upper_bound="auto" keeps the FIB above this many states
UPPER_WINDOW = 4              # steps of new points scored along with the bound in a pass


def auto_upper_bound(support: int | None, num_states: int) -> str:
    """``upper_bound="auto"``'s choice: ``"sawtooth"`` where beliefs are
    concentrated (a sparse ``support``, or ``num_states <= UPPER_K``) and
    ``num_states <= MAX_SAWTOOTH_STATES``, else ``"fib"``. The sawtooth's ratios
    cost ``O(U S)`` per successor: on TagAvoid's spread beliefs over 870 states, and
    over RockSample(11, 11)'s 247,809 states, one round outlasts a usual time limit
    (``benchmarks/offline.py``; BENCHMARKS.md)."""
    concentrated = support is not None or num_states <= UPPER_K
    return "sawtooth" if concentrated and num_states <= MAX_SAWTOOTH_STATES else "fib"


def upper_k(support: int | None, S: int) -> int | None:
    """The sawtooth's ``k`` for beliefs without a static support (``None``: dense)."""
    return UPPER_K if support is None and S > UPPER_K else None


def sequential_upper(model: Any, M: int, U: int, support: int | None,
                     max_elements: int = 1 << 24) -> bool:
    """Whether upper Q-values at ``M`` beliefs loop over the actions rather than
    batch them (their ``[A, M, K, U]`` gathered rows or ``[A, M, O, S]``
    successors would exceed ``max_elements``)."""
    A, O, S = model.num_actions, model.num_obs, model.num_states
    K = S if support is None else support
    return A * M * max(K * U, O * S) > max_elements


def tighten_upper(model: Any, saw: UpperPoints, bound: Sawtooth, traj_b: jax.Array,
                  traj_ok: jax.Array, n_up: int, tail: jax.Array, b0: np.ndarray,
                  support: int | None, corner_support: int | None) -> float:
    """Upper backups along the first ``n_up`` new trajectories (last step first),
    then at ``tail`` float32[1 or 1 + S, S]: ``b0`` (float32[S], on the host too),
    then every point mass when there are ``S + 1`` rows, in one program, against
    ``bound`` (``saw.bound()``, already packed for the guided expansion); adds the
    new points to ``saw`` and
    returns the bound at ``b0``. The trajectories are sliced on the host and
    copied back, and the caller builds ``tail`` once: eager slices and
    concatenations would each compile a small program."""
    traj_h = np.asarray(traj_b)[:, :n_up]
    traj_b = device_array(traj_h, np.float32)
    traj_ok = device_array(np.asarray(traj_ok)[:, :n_up], bool)
    H, K, S = traj_b.shape
    k = upper_k(support, S)
    corners = tail.shape[0] > 1
    if not corners:
        t_sup, t_k = support, k
    else:
        t_sup = None if (support is None or corner_support is None) else max(support,
                                                                              corner_support)
        t_k = upper_k(t_sup, S)
    vals, imp, tv, tc = upper_trajectory(
        model, bound, traj_b, traj_ok, support=support, k=k, window=UPPER_WINDOW, tail=tail,
        tail_support=t_sup, tail_k=t_k,
        sequential=sequential_upper(model, max(K, tail.shape[0]),
                                    bound.num_points + UPPER_WINDOW * K, t_sup or t_k))
    imp = np.asarray(imp).reshape(-1)
    saw.add(traj_h.reshape(-1, S)[imp], np.asarray(vals).reshape(-1)[imp])
    tv, tc = np.asarray(tv), np.asarray(tc)
    if corners:
        saw.lower_corners(tv[1:])
    v0, cur0 = float(tv[0]), float(tc[0])
    if v0 < cur0:
        saw.add(b0[None], np.asarray([v0]))
    return min(v0, cur0)


@jax.jit
def lookahead_upper(model, b0, q_up):
    O = jnp.asarray(model.O, jnp.float32)
    R = masked_reward(model)

    def per_action(a):
        pred = model.predict(b0, a)                                  # [S']
        po = pred[:, None] * O[a]                                    # [S', O]
        # sum_o P(o) max_a' q(a') . b^{a,o} = sum_o max_a' q(a') . (pred * O[:, o])
        return R[a] @ b0 + model.discount * jnp.sum(jnp.max(q_up @ po, axis=0))

    return jnp.max(jax.vmap(per_action)(jnp.arange(model.num_actions, dtype=jnp.int32)))
