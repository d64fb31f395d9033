"""PBVI's belief set: expansion by forward simulation, the beliefs that join the
set before any expansion, the beliefs' keys and widths, and the static sizes
(supports, observation counts, the set's cap) chosen from them."""
from __future__ import annotations

import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.alpha import terminal_mask
from pomdpjax.solvers.pbvi.kernels import argmax, predict_all, rows_dot, support_values
from pomdpjax.solvers.pbvi.structure import Predecessors
from pomdpjax.solvers.sawtooth import Sawtooth, sawtooth_values, upper_q


@partial(jax.jit, static_argnames=("num_traj", "depth", "num_guided", "support", "k", "sequential"))
def simulate_beliefs(model, key, lower_set, q_upper, b0, eps_random, p_upper,
                     num_traj: int, depth: int, bound: Sawtooth | None = None,
                     num_guided: int = 0, support: int | None = None, k: int | None = None,
                     sequential: bool = False, lower_set_t: jax.Array | None = None,
                     guided: jax.Array | None = None):
    """Step-major: float32[depth, num_traj, S] beliefs along forward-simulated
    trajectories, bool[depth, num_traj] "is a live belief" flags, and
    int32[depth, num_traj] the number of observations of non-zero probability
    after each step's action (it sizes the backups' ``obs_support``).

    Each step takes a random action (probability ``eps_random``), the upper
    bound's greedy action (``p_upper``; the FIB's, ``q_upper``) or the lower
    bound's, and draws the observation from ``P(o | b, a)``. With a sawtooth
    ``bound``, the first ``num_guided`` trajectories follow HSVI's rule instead
    (the action of the largest upper Q-value, except for ``eps_random`` random
    ones; the observation drawn in proportion to its weighted gap
    ``P(o) (V_up - V_lo)(b^{a,o})``, sampled rather than maximised so that the
    guided trajectories differ), so the upper backups along them tighten the
    bound where it matters at ``b0`` (``support``, ``k``, ``sequential``: as in
    :func:`~pomdpjax.solvers.sawtooth.upper_q`). ``guided``: ``None``, or a
    traced bool: where False the first ``num_guided`` trajectories follow the
    plain rule too (their HSVI branch is skipped by ``lax.cond``), so that a
    run with the sawtooth on calls one program whether or not its round is
    due."""
    O = jnp.asarray(model.O, jnp.float32)
    term = terminal_mask(model)
    A = model.num_actions
    G = num_guided if bound is not None else 0

    alphas, actions = lower_set
    alphas_t = (None if support is None
                else alphas.T if lower_set_t is None else lower_set_t)   # [S, N]
    # one successor per state (RockSample): each belief's support is tracked as
    # the sorted successors of the last one's (a belief's support never grows),
    # instead of a top_k of every step's beliefs
    track = support is not None and getattr(model, "num_successors", None) == 1
    q_upper_t = q_upper.T if track else None                         # [S, A]

    def step(carry, u):
        # all trajectories at once: b float32[K, S], alive bool[K], u float32[K, 3]
        # uniforms (mode, random action, observation), drawn up front: random-bit
        # generation inside the scan body compiles far slower on CPU
        b, alive, sup = carry
        a_up = None
        if support is None:
            a_low = actions[argmax(b @ alphas.T)]
        elif track:
            bv, bi = support_values(b, sup)
            a_low = actions[argmax(rows_dot(bv, bi, alphas_t))]
            # the FIB's greedy action on the support as well (exact; the dense
            # product [K, S] x [S, A] would be a large share of each step on
            # RockSample_7_8)
            a_up = argmax(rows_dot(bv, bi, q_upper_t))
        else:
            # the lower bound's greedy action from each belief's ``support``
            # largest entries (exact where they hold its support, as on
            # RockSample, whose supports never grow along a trajectory;
            # otherwise a near-greedy choice, which only steers the expansion),
            # cheaper than the dense product on RockSample_7_8, the more so the
            # more vectors
            bv, bi = jax.lax.top_k(b, support)                        # [K, k]
            a_low = actions[argmax(rows_dot(bv, bi, alphas_t))]
        if a_up is None:
            a_up = argmax(b @ q_upper.T)
        if G:
            if guided is None:
                a_hsvi = argmax(upper_q(model, bound, b[:G], support, sequential, k))
                a_low = a_low.at[:G].set(a_hsvi)
                a_up = a_up.at[:G].set(a_hsvi)
            else:
                a_hsvi = jax.lax.cond(
                    guided, lambda: argmax(upper_q(model, bound, b[:G], support, sequential,
                                                   k)).astype(a_low.dtype),
                    lambda: a_low[:G])
                a_up = jnp.where(guided, a_up.at[:G].set(a_hsvi.astype(a_up.dtype)), a_up)
                a_low = a_low.at[:G].set(a_hsvi)
        a_rand = jnp.minimum((u[:, 1] * A).astype(jnp.int32), A - 1)
        a = jnp.where(u[:, 0] < eps_random, a_rand,
                      jnp.where(u[:, 0] < eps_random + p_upper, a_up, a_low)).astype(jnp.int32)
        if hasattr(model, "num_successors"):
            # sparse transitions: each trajectory's own action (a cheap gather)
            pred = jax.vmap(model.predict)(b, a)                      # [K, S']
        else:
            # dense: every action's prediction, then a select; predicting with
            # each trajectory's own action would gather a copy of T[a] per
            # trajectory (TagAvoid: 48 MB per step)
            preds = jax.vmap(lambda ai: predict_all(model, b, ai), out_axes=1)(
                jnp.arange(A, dtype=jnp.int32))                       # [K, A, S']
            pred = jnp.take_along_axis(preds, a[:, None, None], axis=1)[:, 0]
        po = pred[:, :, None] * O[a]                                  # [K, S', O]
        p_obs = jnp.maximum(jnp.sum(po, axis=1), 0.0)                 # [K, O]
        w = p_obs
        if G:
            def weighted_gap():
                pot = jnp.swapaxes(po[:G], 1, 2)                      # [G, O, S']
                if support is None:
                    lo = jnp.max(jnp.einsum("gos,ns->gon", pot, alphas), axis=-1)
                    up = sawtooth_values(bound, pot, None, k)
                else:
                    idx = jax.lax.top_k(pred[:G], support)[1]         # [G, K]
                    lo = jnp.max(rows_dot(jnp.take_along_axis(pot, idx[:, None, :], axis=2),
                                          idx, alphas_t), axis=-1)
                    up = sawtooth_values(bound, pot, idx)
                gap = jnp.where(p_obs[:G] > 0, jnp.maximum(up - lo, 0.0), 0.0)   # [G, O]
                return jnp.where(jnp.sum(gap, axis=1, keepdims=True) > 0, gap, p_obs[:G])
            gap = (weighted_gap() if guided is None
                   else jax.lax.cond(guided, weighted_gap, lambda: p_obs[:G]))
            w = w.at[:G].set(gap)
        cdf = jnp.cumsum(w, axis=1)
        o = jnp.minimum(jnp.sum(cdf < u[:, 2:3] * cdf[:, -1:], axis=1), p_obs.shape[1] - 1)
        p_o = jnp.take_along_axis(p_obs, o[:, None], axis=1)[:, 0]    # [K]
        nb = jnp.take_along_axis(po, o[:, None, None], axis=2)[:, :, 0] / jnp.maximum(
            p_o, 1e-30)[:, None]
        live_mass = jnp.sum(jnp.where(term[None], 0.0, nb), axis=1)
        alive2 = alive & (live_mass > 1e-6) & (p_o > 0)
        nb = jnp.where(alive2[:, None], nb, b)
        n_obs = jnp.sum(p_obs > 0, axis=1).astype(jnp.int32)
        if track:
            nxt = jnp.sort(model.next_states[a[:, None], sup, 0], axis=1)   # [K, support]
            sup = jnp.where(alive2[:, None], nxt, sup)
        return (nb, alive2, sup), (nb, alive2, n_obs, sup)

    us = jax.random.uniform(key, (num_traj, depth, 3), jnp.float32)
    b_init = jnp.broadcast_to(b0, (num_traj, b0.shape[0]))
    sup0 = (jnp.broadcast_to(jnp.sort(jax.lax.top_k(b0, support)[1]), (num_traj, support))
            if track else jnp.zeros((num_traj, 0), jnp.int32))
    _, (bs, ok, n_obs, sups) = jax.lax.scan(
        step, (b_init, jnp.ones((num_traj,), bool), sup0), jnp.swapaxes(us, 0, 1))
    return bs, ok, n_obs, (sups if track else None)


def max_pred_support(model, beliefs):
    """int32: an upper bound on the number of non-zero entries of ``predict(b, a)``
    over rows ``b`` of beliefs float32[M, S] and all actions.

    Sparse models (``K`` successors per state): ``K`` times the largest support of
    a belief, which is exact for deterministic transitions (``K = 1``, RockSample)
    and costs one pass over the beliefs; predicting every belief under every action
    instead costs seconds for RockSample's 640 trajectory beliefs. Dense models:
    the exact count."""
    if hasattr(model, "num_successors"):
        return sparse_support_bound(beliefs, int(model.num_successors))
    return dense_pred_support(model, beliefs)


@partial(jax.jit, static_argnames=("k",))
def sparse_support_bound(beliefs, k: int):
    return jnp.minimum(jnp.max(jnp.sum(beliefs > 0, axis=-1)) * k, beliefs.shape[-1])


@jax.jit
def dense_pred_support(model, beliefs):
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    pred = jax.vmap(lambda a: predict_all(model, beliefs, a))(acts)   # [A, M, S]
    return jnp.max(jnp.sum(pred > 0, axis=-1))


def widths_of(model, beliefs):
    """int32[M]: for each row ``b`` of beliefs float32[M, S], the most non-zero
    entries of ``b`` and of ``predict(b, a)`` over the actions: the smallest
    static support with which the backups score ``b`` exactly (the largest
    sizes the upper bound's support, the rest the lower backups'). One-successor
    models (RockSample) need no prediction: their widths are the beliefs' own."""
    own = jnp.sum(beliefs > 0, axis=-1).astype(jnp.int32)
    if getattr(model, "num_successors", None) == 1:
        return own
    if isinstance(model, Predecessors) and model.prev_exact:
        # which states each prediction reaches: an ``or`` over the predecessor
        # lists of the beliefs' non-zero pattern (no masses, no sums)
        nz = jnp.concatenate([(beliefs > 0).T, jnp.zeros((1, beliefs.shape[0]), bool)])
        w = own
        for a in range(model.num_actions):
            idx = jnp.where(model.prev_probs[a] > 0, model.prev_states[a], model.num_states)
            hit = jnp.any(nz[idx], axis=1)                               # [S', M]
            w = jnp.maximum(w, jnp.sum(hit, axis=0).astype(jnp.int32))
        return w
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    pred = jax.vmap(lambda a: jnp.sum(predict_all(model, beliefs, a) > 0, axis=-1))(acts)
    return jnp.maximum(own, jnp.max(pred, axis=0).astype(jnp.int32))


def lower_support(widths: np.ndarray, S: int, current: int | None | str = "unset",
                  penalty: int = 16) -> int | None:
    """The static support of the lower-bound backups for beliefs of these
    ``widths`` (:func:`widths_of`): the power of two ``k >= 16`` (at most
    ``S / 2``) that minimises ``k`` per belief within it plus ``penalty S`` per
    wider belief (scored densely, and a wide belief makes its whole batch dense),
    or ``None`` (dense) when no ``k`` beats ``S`` per belief. Once set
    (``current`` other than ``"unset"``) it only grows (each new size compiles
    the kernels again), ``None`` counting as the largest.

    TagAvoid: every belief but ``b0`` and a few others spans at most 28 of the 870
    states and their predictions, so ``k = 32`` where the largest width would
    give ``None``."""
    if widths.size == 0:
        return None if current == "unset" else current
    M = widths.size
    best, best_cost = None, float(M) * S
    k = 16
    while 2 * k <= S:
        n_wide = int(np.sum(widths > k))
        cost = float(M - n_wide) * k + float(penalty) * n_wide * S
        if cost < best_cost:
            best, best_cost = k, cost
        k *= 2
    if current == "unset":
        return best
    if current is None or best is None:
        return None
    return max(best, current)


def pow2_bucket(k: int, n: int, minimum: int) -> int | None:
    """A static size >= k (power of two, >= minimum), or None (dense) when it
    would not save at least half of the ``n`` entries."""
    b = max(minimum, 1 << max(0, int(k) - 1).bit_length())
    return None if 2 * b > n else b


def support_bucket(k: int, S: int) -> int | None:
    """A static belief-support size for ``k`` non-zero states (>= 16), or None."""
    return pow2_bucket(k, S, 16)


def obs_bucket(counts: np.ndarray, num_obs: int, q: float = 0.9) -> int | None:
    """A static ``obs_support`` (power of two, >= 2) covering the ``q`` quantile of
    the observation counts seen, or None (dense) when it would not save at least
    half of the observations. Only speed depends on it: a batch with a wider
    belief takes the dense branch."""
    if counts.size == 0:
        return None
    return pow2_bucket(int(np.ceil(np.quantile(counts, q))), num_obs, 2)


def default_max_beliefs(model: Any, flops: float = 8e11, num_obs: int | None = None) -> int:
    """Belief-set cap so that one dense sweep would cost about ``flops``
    (``M^2 A O S``; TagAvoid 2,475 beliefs, RockSample_7_8 1,550, Hallway and
    Hallway2 8,192). ``num_obs``: the observations a backup scores, when fewer
    than the model's (``obs_support``; TagAvoid with 2: 8,192).

    The budget was chosen by measurement on TagAvoid (``benchmarks/offline.py``):
    with a budget about a fifth as large (some 1,000 beliefs) the set fills and
    the lower bound stalls well short of the one about 2,500 beliefs reach."""
    cost = model.num_actions * (num_obs or model.num_obs) * model.num_states
    return int(min(8192, max(64, math.sqrt(flops / cost))))


def belief_keys(beliefs: jax.Array) -> jax.Array:
    """uint32[M, 2]: a key for each row of beliefs float32[M, S], for the
    host's set of beliefs seen: the bits of two random projections ``q . r_j``
    of the row rounded to 6 decimals (``q = round(1e6 b)``, ``r_j`` fixed
    uniforms in ``[1, 2)``). Rows equal after rounding get equal keys (the
    projections of equal rows are equal, up to the rare row whose sum XLA
    orders differently: then one belief is kept twice, which only costs its
    backups); two different rows share both keys only where both projections
    of their difference vanish to float32 precision (about ``2^-23`` of the
    sum each), and such a collision only keeps a belief out of the set. On
    device, as a matrix product: rounding and hashing the rows on the host, as
    bytes, and an integer hash (``sum q_s m_s mod 2^32``) on device are both
    several times slower on long beliefs (RockSample_7_8's 640 trajectory
    beliefs of 12,800 entries)."""
    q = jnp.round(jnp.clip(beliefs, 0.0, 1.0) * 1e6)                      # [M, S]
    r = jax.random.uniform(jax.random.key(0x5EED), (beliefs.shape[-1], 2), jnp.float32,
                           1.0, 2.0)
    return jax.lax.bitcast_convert_type(q @ r, jnp.uint32)


@jax.jit
def widths_and_keys(model, beliefs):
    """``(int32[M], uint32[M, 2])``: :func:`widths_of` and
    :func:`belief_keys` of beliefs float32[..., S] (flattened to ``M`` rows
    here, not by an eager reshape), in one program."""
    beliefs = beliefs.reshape(-1, beliefs.shape[-1])
    return widths_of(model, beliefs), belief_keys(beliefs)


def keys_to_int(keys: Any) -> list[int]:
    """The host-side set keys (Python ints) of :func:`belief_keys`' rows."""
    k = np.asarray(keys).astype(np.uint64)
    return ((k[:, 0] << np.uint64(32)) | k[:, 1]).tolist()


@jax.jit
def root_predictions(model, b0):
    """float32[A, S']: ``predict(b0, a)`` for every action."""
    return jax.vmap(lambda a: predict_all(model, b0[None], a)[0])(
        jnp.arange(model.num_actions, dtype=jnp.int32))


def initial_beliefs(model: Any, b0: jax.Array, max_beliefs: int, root_children: bool,
                    corner_beliefs: bool | None) -> np.ndarray:
    """float32[K, S]: the beliefs that join PBVI's set next to ``b0`` before any
    expansion (``K`` may be 0): ``b0``'s children, then the corners.

    - ``root_children``: the posterior after every action and every observation of
      non-zero probability from ``b0`` (a live belief, as the expansion keeps them;
      at most ``A O``), when they fill at most a quarter of ``max_beliefs``. The
      bound at ``b0`` is its backup over them, and an expansion's trajectories
      reach only some of them (TagAvoid: 24 trajectories against 29 robot
      cells), so the others would be valued by whichever vector happens to fit.
    - ``corner_beliefs``: the point mass of every live state. ``None`` (auto):
      where the live states fill at most half of ``max_beliefs`` (Tiger, Hallway,
      Hallway2, TagAvoid; not RockSample_7_8's 12,800 states); ``True``: always
      (an error where they do not fit); ``False``: never. A belief that an
      observation collapses onto a state (TagAvoid's robot that sees its target)
      is then valued by a vector backed up there, not by the blind bound: the
      trajectory backups carry those values back to the first tagging plans.

    With both, and with the sweeps' ``always`` rows (:func:`perseus_sweep`),
    TagAvoid reaches SARSOP's 1 s and 60 s bounds in a fraction of the time it
    needs without them, the corners and ``always`` rows giving most of the
    gain; on Hallway, Hallway2 and RockSample_7_8 they make no difference
    beyond the noise (measured with ``benchmarks/offline.py``)."""
    S = model.num_states
    t = getattr(model, "terminal", None)
    term = np.zeros(S, bool) if t is None else np.asarray(t, bool)
    live = np.flatnonzero(~term)
    rows = []
    if root_children and 4 * model.num_actions * model.num_obs <= max_beliefs:
        pred = np.asarray(root_predictions(model, b0), np.float64)        # [A, S']
        po = pred[:, :, None] * np.asarray(model.O, np.float64)            # [A, S', O]
        p_o = po.sum(axis=1)                                               # [A, O]
        kids = np.swapaxes(po / np.maximum(p_o, 1e-30)[:, None], 1, 2)     # [A, O, S']
        keep = (p_o > 0) & (kids[..., ~term].sum(axis=-1) > 1e-6)
        rows.append(kids[keep])
    rows += corner_rows(live, S, max_beliefs, corner_beliefs)
    if not rows:
        return np.zeros((0, S), np.float32)
    return np.concatenate(rows).astype(np.float32)


def default_exploration(obs_per_state: int | None) -> tuple[int, float, int | str, float]:
    """``(trajectories per expansion, p_upper, sweeps per expansion, horizons)``
    by default (``"auto"`` sweeps: 2, dropping to 1 after the first sweep alone
    that leaves the lower bound at ``b0`` unchanged; a trajectory's depth is
    ``horizons / (1 - g)`` steps): ``(24, 0.3, "auto", 1.5)`` where every state
    emits few observations (``observations_per_state`` not ``None``, as in
    TagAvoid), ``(8, 0.5, 1, 2.0)`` otherwise.

    Chosen by measurement of the times to SARSOP's 1 s / 10 s / 60 s bounds on
    TagAvoid, RockSample_7_8, Hallway and Hallway2 (``benchmarks/offline.py``,
    several seeds per setting). The reasons, setting by setting:

    - Trajectories. Where every state emits few observations the backups score
      few of them, so more beliefs per expansion cost little: on TagAvoid 24
      trajectories bring the bounds sooner than 16, 20 or 32 (on Tag's model
      with the opponent moving away with probability 0.5 or 0.95, also one
      observation per state, 24 and 16 are level). Otherwise 8: on
      RockSample_7_8 the FIB's greedy action heads for the rocks while the
      early lower bound only knows to leave, and fewer trajectories per
      expansion update the lower bound's greedy action more often (4, 6, 12
      and 16 are all slower there); Hallway and Hallway2 barely depend on it.
    - ``p_upper``. 0.5 on RockSample_7_8, where following the FIB leads the
      expansion to the rocks (with 8 trajectories 0.3, 0.4 and 0.6 are
      slower; 8 trajectories and 0.5 together gain more than either alone).
      On TagAvoid 0.5 gains nothing over 0.3 and is worse on average, so 0.3.
    - Depth. On TagAvoid (``g = 0.95``) the last steps of a trajectory of
      ``2 / (1 - g)`` = 40 steps carry little value (``0.95^30 = 0.21``) and
      cost a quarter of each expansion and trajectory backup, so 30 steps
      bring its bounds sooner (35 lies between). RockSample_7_8, whose plans
      walk to rocks and out, gains nothing from 30 steps and loses with 35:
      it keeps ``2 / (1 - g)``.
    - Sweeps per expansion. One from the start where only the trajectory
      backups move the bound, as on RockSample_7_8, which "auto" delays
      (Hallway and Hallway2 are level either way); "auto" on TagAvoid, whose
      sweeps alone do move its bound."""
    return (8, 0.5, 1, 2.0) if obs_per_state is None else (24, 0.3, "auto", 1.5)


def corner_rows(live: np.ndarray, num_states: int, max_beliefs: int,
                corner_beliefs: bool | None) -> list[np.ndarray]:
    """``[float64[L, S]]``: the point mass of every live state (``live``, int[L]),
    or ``[]`` when ``corner_beliefs`` is off (``None``: on where they fill at
    most half of ``max_beliefs``). Shared by both backends' initial beliefs.

    Raises:
      ValueError: ``corner_beliefs=True`` with ``max_beliefs < L + 1``.
    """
    if corner_beliefs is None:
        corner_beliefs = 2 * live.size <= max_beliefs
    if not corner_beliefs:
        return []
    if live.size + 1 > max_beliefs:
        raise ValueError(f"corner_beliefs=True needs max_beliefs of at least "
                         f"{live.size + 1} (b0 and a point mass per live state), "
                         f"got {max_beliefs}")
    eye = np.zeros((live.size, num_states))
    eye[np.arange(live.size), live] = 1.0
    return [eye]


def exploration_settings(obs_k: Any, gamma: float, depth: int | None,
                         num_trajectories: int | None, p_upper: float | None,
                         eps_random: float) -> tuple[int, int, float, Any]:
    """``(depth, num_trajectories, p_upper, sweeps_per_expansion default)``: the
    expansion's settings with :func:`default_exploration`'s defaults filled in
    (``depth``: ``min(100, horizons / (1 - gamma))``; ``p_upper`` at most
    ``1 - eps_random``). Shared by both backends.

    Raises:
      ValueError: ``depth`` not positive.
    """
    traj_default, p_default, spe_default, horizons = default_exploration(obs_k)
    if depth is None:
        depth = int(min(100, max(1, round(horizons / (1.0 - gamma)))))
    if int(depth) <= 0:
        raise ValueError(f"depth must be a positive integer, got {depth}")
    trajectories = int(traj_default if num_trajectories is None else num_trajectories)
    p_up = min(p_default, 1.0 - eps_random) if p_upper is None else p_upper
    return int(depth), trajectories, p_up, spe_default
