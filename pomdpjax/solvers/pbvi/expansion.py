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
                     sequential: bool = False, lower_set_t: jax.Array | None = None):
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
    :func:`~pomdpjax.solvers.sawtooth.upper_q`)."""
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
            # product [K, S] x [S, A] was a quarter of each step on RockSample_7_8)
            a_up = argmax(rows_dot(bv, bi, q_upper_t))
        else:
            # the lower bound's greedy action from each belief's ``support``
            # largest entries (exact where they hold its support, as on
            # RockSample, whose supports never grow along a trajectory;
            # otherwise a near-greedy choice, which only steers the expansion):
            # RockSample_7_8's expansion against 64 vectors 87-94 -> 68-73 ms,
            # against 256 vectors 125-132 -> 90-102 ms
            bv, bi = jax.lax.top_k(b, support)                        # [K, k]
            a_low = actions[argmax(rows_dot(bv, bi, alphas_t))]
        if a_up is None:
            a_up = argmax(b @ q_upper.T)
        if G:
            a_hsvi = argmax(upper_q(model, bound, b[:G], support, sequential, k))
            a_low = a_low.at[:G].set(a_hsvi)
            a_up = a_up.at[:G].set(a_hsvi)
        a_rand = jnp.minimum((u[:, 1] * A).astype(jnp.int32), A - 1)
        a = jnp.where(u[:, 0] < eps_random, a_rand,
                      jnp.where(u[:, 0] < eps_random + p_upper, a_up, a_low)).astype(jnp.int32)
        if hasattr(model, "num_successors"):
            # sparse transitions: each trajectory's own action (a cheap gather)
            pred = jax.vmap(model.predict)(b, a)                      # [K, S']
        else:
            # dense: every action's prediction, then a select; predicting with
            # each trajectory's own action gathered a copy of T[a] per trajectory
            # (TagAvoid: 48 MB per step, 0.75 s -> 0.29 s per expansion)
            preds = jax.vmap(lambda ai: predict_all(model, b, ai), out_axes=1)(
                jnp.arange(A, dtype=jnp.int32))                       # [K, A, S']
            pred = jnp.take_along_axis(preds, a[:, None, None], axis=1)[:, 0]
        po = pred[:, :, None] * O[a]                                  # [K, S', O]
        p_obs = jnp.maximum(jnp.sum(po, axis=1), 0.0)                 # [K, O]
        w = p_obs
        if G:
            pot = jnp.swapaxes(po[:G], 1, 2)                          # [G, O, S']
            if support is None:
                lo = jnp.max(jnp.einsum("gos,ns->gon", pot, alphas), axis=-1)
                up = sawtooth_values(bound, pot, None, k)
            else:
                idx = jax.lax.top_k(pred[:G], support)[1]             # [G, K]
                lo = jnp.max(rows_dot(jnp.take_along_axis(pot, idx[:, None, :], axis=2),
                                      idx, alphas_t), axis=-1)
                up = sawtooth_values(bound, pot, idx)
            gap = jnp.where(p_obs[:G] > 0, jnp.maximum(up - lo, 0.0), 0.0)   # [G, O]
            gap = jnp.where(jnp.sum(gap, axis=1, keepdims=True) > 0, gap, p_obs[:G])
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
    instead took 15 s for 640 RockSample beliefs. Dense models: the exact count."""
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

    Measured on TagAvoid (60 s, 2 idle cores): the earlier budget of 1.5e11 (1,072
    beliefs) filled the set and stalled at -6.488 after 49 s; 2,500 beliefs reached
    -6.260 in 61 s."""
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
    device, as a matrix product: rounding and hashing RockSample_7_8's 640
    trajectory beliefs of 12,800 entries on the host, as bytes, took 76 ms (up
    to 135 ms within a run); this takes about 6 ms, and an integer hash
    (``sum q_s m_s mod 2^32``) on device 37 ms."""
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
      cells), so the others were valued by whichever vector happened to fit.
    - ``corner_beliefs``: the point mass of every live state. ``None`` (auto):
      where the live states fill at most half of ``max_beliefs`` (Tiger, Hallway,
      Hallway2, TagAvoid; not RockSample_7_8's 12,800 states); ``True``: always
      (an error where they do not fit); ``False``: never. A belief that an
      observation collapses onto a state (TagAvoid's robot that sees its target)
      is then valued by a vector backed up there, not by the blind bound: the
      trajectory backups carry those values back to the first tagging plans.

    Measured warm on TagAvoid (2026-12-20, 07:35-07:50 UTC, a slow host, seeds
    0-7, one process per setting, alternating): to SARSOP's 1 s / 60 s bounds,
    medians 2.36 / 4.65 s without either and without the sweeps' ``always``
    rows (:func:`perseus_sweep`), 1.02 / 1.48 s with the corners and those rows,
    0.82 / 1.35 s with all three (worst seeds 1.00 / 2.06 s). Hallway, Hallway2
    and RockSample_7_8 moved within the noise (seeds 0-5 or 0-7)."""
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
    if corner_beliefs is None:
        corner_beliefs = 2 * live.size <= max_beliefs
    if corner_beliefs:
        if live.size + 1 > max_beliefs:
            raise ValueError(f"corner_beliefs=True needs max_beliefs of at least "
                             f"{live.size + 1} (b0 and a point mass per live state), "
                             f"got {max_beliefs}")
        eye = np.zeros((live.size, S))
        eye[np.arange(live.size), live] = 1.0
        rows.append(eye)
    if not rows:
        return np.zeros((0, S), np.float32)
    return np.concatenate(rows).astype(np.float32)


def default_exploration(obs_per_state: int | None) -> tuple[int, float, int | str, float]:
    """``(trajectories per expansion, p_upper, sweeps per expansion, horizons)``
    by default (``"auto"`` sweeps: 2, dropping to 1 after the first sweep alone
    that leaves the lower bound at ``b0`` unchanged; a trajectory's depth is
    ``horizons / (1 - g)`` steps): ``(24, 0.3, "auto", 1.5)`` where every state
    emits few observations (``observations_per_state`` not ``None``, as in
    TagAvoid: backups score few observations, so more beliefs per expansion
    cost little; an expansion and its sweep took 0.13-0.16 s with 24 against
    0.10-0.13 s with 16), ``(8, 0.5, 1, 2.0)`` otherwise.

    Depth (2026-12-21, warm, seeds 0-9 or 0-7, the depths alternating seed by
    seed in one process, each seed's faster of two runs): TagAvoid's 1 s bound
    took a median of 0.76 s (sum over seeds 8.57 s) with 40 steps (2 / (1 -
    g)), 0.67 s (6.67 s) with 35 and 0.65 s (6.65 s) with 30; to its 1 / 10 /
    60 s bounds over seeds 0-7, 0.85 / 1.11 / 1.17 s (sums 7.0 / 8.9 / 10.3 s)
    with 40 and 0.63 / 0.75 / 1.07 s (5.6 / 7.0 / 9.4 s) with 30. Its
    trajectories' last steps carry little value (0.95^30 = 0.21) and cost a
    quarter of each expansion and trajectory backup. RockSample_7_8, whose
    plans walk to rocks and out, was level with 30 (median 1.05 s against 1.04
    s) and slower with 35 (1.30 s): it keeps 40.

    Measured warm, medians of the times to SARSOP's 1 s / 10 s / 60 s bounds
    over seeds (one process, specs alternating seed by seed):

    - TagAvoid (2026-12-19, seeds 0-5): 2.57 / 3.63 / 4.29 s with 16
      trajectories, 1.34 / 1.96 / 3.06 s with 24, 2.12 / 2.81 / 4.32 s with 32
      (its 1 s bound over seeds 0-7: 2.35 and 2.26 s with 16 and 20, 1.31 s
      with 24, 1.50 s with 32). With ``p_upper`` 0.5 (2026-12-20, seeds 0-7, a
      slower host) its 1 s bound took 3.72 s against 3.78 s (mean 4.71 against
      4.06 s), and 5.87 s with 16 trajectories as well: so 24 and 0.3.
    - RockSample_7_8 (2026-12-20, seeds 0-7, its 1 s bound): 16 trajectories
      and 0.3 (the settings before) 3.91 / 4.85 s in two runs, 0.5 alone 2.10 /
      3.96 s, 8 trajectories alone 1.89 / 4.00 s, both 1.41 / 2.23 s (worst
      seed 2.1 / 4.6 s); with 8 trajectories, ``p_upper`` 0.3 / 0.4 / 0.6
      took 4.18 / 4.49 / 2.50 s, and with 0.5, 4 / 6 / 12 trajectories took
      3.20 / 2.41 / 1.81 s. Over seeds 0-5 to all three bounds: 5.25 / 6.01 /
      7.52 s before, 2.15 / 5.85 / 7.15 s with 8 and 0.5. (Earlier, with 0.3:
      24 trajectories 2.13 / 5.16 / 5.50 s against 16's 2.16 / 3.34 / 4.35 s.)
      Its FIB's greedy action heads for the rocks while the early lower bound
      only knows to leave; fewer trajectories per expansion update the lower
      bound's greedy action more often.
    - Hallway (seeds 0-5): 0.43 / 0.92 / 1.75 s before, 0.48 / 0.94 / 1.39 s
      with 8 and 0.5; Hallway2 0.20 / 0.43 / 0.70 s and 0.23 / 0.30 / 0.68 s.
    - On Tag's model with the opponent moving away with probability 0.5 or
      0.95 (also one observation per state) 24 trajectories were level with 16
      (lower bounds at 1, 2 and 4 s within 0.1 of each other, medians over six
      seeds).
    - One sweep per expansion from the start, not two until a sweep alone
      leaves the bound unchanged (2026-12-20, with 8 trajectories and 0.5):
      RockSample_7_8, whose bound only the trajectory backups move, reached
      its 1 s bound after a median of 2.40 s against 3.61 s over seeds 0-7,
      and over seeds 0-5 its 1 / 10 / 60 s bounds after 1.78 / 5.24 / 7.21 s
      against 2.30 / 6.57 / 6.94 s (a comparison on 2026-12-19, with 16
      trajectories: 1.99 s against 3.38 s). Hallway 0.42 / 0.88 / 1.36 s
      against 0.43 / 0.86 / 1.45 s, Hallway2 0.21 / 0.32 / 0.73 s against
      0.24 / 0.32 / 0.70 s. TagAvoid, whose sweeps alone do move its bound,
      4.98 s against 4.39 s (seeds 0-7, the day's slowest host): it keeps
      the rule."""
    return (8, 0.5, 1, 2.0) if obs_per_state is None else (24, 0.3, "auto", 1.5)
