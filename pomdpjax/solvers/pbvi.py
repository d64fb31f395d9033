"""Point-based value iteration (PBVI / Perseus-style backups) with bounds.

The solver keeps a set ``B`` of reachable beliefs (``float32[M, S]``) and a set of
alpha vectors ``Gamma`` (``float32[N, S]``), and alternates

1. **backups**, vectorised over the whole belief set under one ``jit``: for every
   belief ``b`` and action ``a``, the predicted belief ``p = predict(b, a)``, the
   unnormalised successors ``p * O[a, :, o]`` for every observation, the vector of
   ``Gamma`` that is best at each, and the backed-up vector::

       alpha_{a,b} = R(a) + g expect_next(sum_o O[a, :, o] * alpha_{i*(b,a,o)}, a)

   Every action is scored at ``b`` without building its vector
   (``b . alpha_{a,b} = b . R(a) + g sum_o max_i p_o . alpha_i``), and only the best
   action's vector is formed; actions with the same transition rows share their
   prediction (:func:`transition_groups`). The best action's vector is kept for
   ``b`` when it improves on ``b``'s current
   value, otherwise ``b``'s current best vector is kept (the Perseus rule), so the
   value at every belief of ``B``, ``b0`` included, never decreases. ``Gamma``
   becomes the distinct winners. Cost per sweep: ``O(A * M * N * O * K)`` flops,
   ``K`` the largest support of a predicted belief (``S`` when beliefs are
   spread), plus ``A * M`` calls of ``predict`` (one per group) and ``M`` of
   ``expect_next``.
2. **belief expansion** by forward simulation: a batch of trajectories from ``b0``
   (one ``lax.scan``, all trajectories at once), each step choosing the lower
   bound's greedy action, the upper bound's greedy action or a random one, and an
   observation drawn from ``P(o | b, a)``; new distinct beliefs join ``B``, and the
   trajectories are backed up from their last step to their first
   (:func:`_trajectory_backup`).

Where beliefs are concentrated (a support of at most ``S / 2`` states), vectors
are scored on the supports only, through the transposed set ``float32[S, N]``:
the kernels gather its rows, which XLA:CPU does about 8x faster than gathering
columns of ``float32[N, S]`` (RockSample_7_8: a 16-belief backup against 1,152
vectors 380 ms -> 130 ms). The support is sized for nearly every belief, not the
widest: the few wider ones are scored densely (:func:`_lower_support`; on
TagAvoid only ``b0``, uniform over 870 states, and a few in a thousand exceed
28 states, which had kept every backup dense).

Bounds at ``b0``:

- **lower**: ``max_{alpha in Gamma} alpha . b0``. ``Gamma`` starts from the
  blind-policy vectors ("always do ``a``", iterated up from the constant
  ``min(R) / (1 - g)``, so each is the value of a real policy or below it) and every
  backed-up vector is the value of a conditional plan over vectors already in the
  set, so every vector is a lower bound on ``V*`` and so is their maximum.
- **upper**: the fast informed bound at ``b0`` (:mod:`pomdpjax.solvers.qmdp`),
  tightened by a one-step lookahead at ``b0``
  (``max_a R(b0,a) + g sum_o P(o|b0,a) FIB(b0^{a,o})``, never looser than FIB itself
  because the FIB is a fixed point of a relaxation of the Bellman operator), and
  where affordable by a sawtooth bound (:mod:`pomdpjax.solvers.sawtooth`) whose
  points are made by upper backups along a few HSVI-guided trajectories per
  expansion (upper-greedy action, observation drawn by weighted gap), at the
  point masses and at ``b0``; these rounds get at most ``upper_share`` of the
  time, after the first two seconds.

Two more exact reductions, both measured on TagAvoid (870 states, 30
observations): a backup scores only the observations of non-zero probability
(at most 3 per belief and action there; ``obs_support`` in
:func:`_point_backup`: the trajectory backup of 640 beliefs 1.8 s -> 0.6 s), and a
dense model whose rows of ``T`` have few successors is solved as successor lists
(:func:`_with_successor_lists`: an expansion and its sweep 2.5 s -> 1.2 s).

Belief and vector arrays are padded to power-of-two capacities (padding rows are
copies of ``b0`` and of an existing vector, harmless duplicates), so the compiled
sweep is reused until a capacity doubles.
"""
from __future__ import annotations

import dataclasses
import math
import time
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.models.sparse import SparseTabularPOMDP, to_sparse
from pomdpjax.pytree import device_array, pytree_dataclass, static_field
from pomdpjax.solvers.alpha import (AlphaVectorPolicy, OfflineResult, check_discount,
                                    check_time_limit, linear_model, masked_reward,
                                    terminal_mask)
from pomdpjax.solvers.qmdp import fast_informed_bound
from pomdpjax.solvers.sawtooth import (Sawtooth, UpperPoints, sawtooth_values, trajectory_update,
                                       upper_q)

__all__ = ["pbvi", "blind_lower_bound", "point_backup", "default_max_beliefs",
           "transition_groups", "observations_per_state"]


# ----- the blind-policy lower bound ------------------------------------------------
@partial(jax.jit, static_argnames=("max_iter",))
def _blind(model, tol, max_iter: int):
    """float32[A, S] blind-policy vectors and int32[A] the iterations each took.

    Each action iterates on its own (``lax.map`` of a ``while_loop`` over one
    ``[S]`` vector), from its own floor ``min_s R(a, s) / (1 - g)`` (with 0 in
    the minimum where terminal states exist): an action's loop stops when its
    own vector has converged. All actions in one loop from the global floor had
    every action iterate as long as the slowest, from the lowest start
    (RockSample_7_8: 271 iterations of all 13 actions, 32 ms, where its moves
    take 8-9 and its checks 1; now 5 ms)."""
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
    al, _ = _blind(model, np.float32(tol), int(max_iter))
    return AlphaVectorPolicy(al, device_array(np.arange(model.num_actions), np.int32))


# ----- the point-based backup ------------------------------------------------------
def _predict_all(model, beliefs, a, live: bool = False):
    """float32[M, S']: ``predict(b, a)`` for every row of beliefs float32[M, S].

    With predecessor lists (:class:`_Predecessors`), a gather of rows of
    ``beliefs.T``; ``live``: the caller's beliefs have no mass on terminal
    states and it needs no predicted mass there (the backups: every vector is
    0 on terminal states), so lists made for live states only serve too.
    Otherwise successor lists with at least 16 beliefs scatter rows of
    ``beliefs.T`` (``[S', M]``) rather than one belief at a time: XLA:CPU
    scatters contiguous rows faster (32 beliefs: RockSample_7_8 1.95 -> 1.00
    ms, TagAvoid 0.77 -> 0.23 ms)."""
    if (isinstance(model, _Predecessors) and (model.prev_exact or live)
            and beliefs.shape[0] >= 16):
        return _gather_predecessors(model, beliefs.T, a).T
    if hasattr(model, "num_successors") and beliefs.shape[0] >= 16:
        ns, p = model.next_states[a], model.next_probs[a]            # [S, K]
        M = beliefs.shape[0]
        mass = beliefs.T[:, None, :] * p[:, :, None]                  # [S, K, M]
        out = jnp.zeros((ns.shape[0], M), mass.dtype).at[ns.reshape(-1)].add(
            mass.reshape(-1, M))
        return out.T
    return jax.vmap(lambda b: model.predict(b, a))(beliefs)


def _argmax(x: jax.Array) -> jax.Array:
    """int32 ``argmax`` over the last axis (first maximum, like ``jnp.argmax``).

    Written as a max and a min over indices: XLA:CPU lowers ``jnp.argmax`` to a
    variadic reduction about 4x slower (0.56 ms vs 0.14 ms on ``[16, 21, 512]``,
    and it is the largest cost of a Hallway backup). Rows with a NaN give the last
    index (the solver rejects non-finite vectors anyway)."""
    mx = jnp.max(x, axis=-1, keepdims=True)
    io = jax.lax.broadcasted_iota(jnp.int32, x.shape, x.ndim - 1)
    n = x.shape[-1]
    return jnp.minimum(jnp.min(jnp.where(x >= mx, io, n), axis=-1), n - 1)


#: Gather sizes (``M * K * N`` floats) from which :func:`_rows_dot` loops over the
#: support: with one weight row per index row, and with more.
_LOOP_ELEMENTS = (1 << 18, 1 << 22)


def _rows_dot(w: jax.Array, idx: jax.Array, table_t: jax.Array) -> jax.Array:
    """``sum_k w[m, ..., k] * table_t[idx[m, k]]``: float32[M, ..., N], for
    weights float32[M, ..., K], indices int32[M, K] and a table float32[S, N]
    (the transposed vector set: row ``s`` holds every vector's entry at ``s``).

    What the sparse scores are made of: ``einsum("m...k,mkn->m...n", w,
    table_t[idx])``. Where that gather would be large (:data:`_LOOP_ELEMENTS`)
    it is a loop over the ``K`` indices instead, each trip gathering ``M`` rows
    and adding them into the ``[M, ..., N]`` result, so the ``[M, K, N]`` gather
    is never formed: XLA:CPU writes it out whole and reads it back (64 x 256 x
    512 floats are 33 MB). Measured on a 2-core host (one weight row, then two;
    the loop's time first): ``K = 256``, ``N = 512``, ``M = 64``: 19.1 ->
    1.5 ms and 14.3 -> 3.0 ms; ``N = 256``, ``M = 256``: 35.4 -> 1.8 ms and
    34.7 -> 3.9 ms; ``N = 64``, ``M = 64``: 1.9 -> 0.29 ms, but 0.78 -> 1.1 ms
    with two rows (each trip's small multiply costs more than the small gather
    saves), hence the larger threshold for several rows. With every action of
    a group batched (:func:`_point_backup`'s vmap) the weights gain a leading
    axis that this function does not see: below the thresholds the einsum
    over rows gathered once for the group is kept (RockSample_7_8's trajectory
    backups of 8 beliefs, with its group of eight checks, were 2.4x slower with
    the loop); above them the batched loop, which gathers each trip's rows once
    for the group, beats a loop over its actions (:func:`_vectorise_actions`:
    32 beliefs against 512 vectors 19.0 -> 11.3 ms). The sum runs in another order:
    scores move by round-off, and every vector built from them is a lower bound
    either way."""
    M, K = idx.shape
    lead = w.shape[1:-1]
    X = int(np.prod(lead, dtype=int))
    if M * K * table_t.shape[1] < _LOOP_ELEMENTS[X > 1]:
        out = jnp.einsum("mxk,mkn->mxn", w.reshape(M, -1, K), table_t[idx])
        return out.reshape((M,) + lead + (table_t.shape[1],))
    w_t = jnp.moveaxis(w.reshape(M, -1, K), 2, 0)                     # [K, M, X]
    idx_t = idx.T                                                     # [K, M]

    def add(k, acc):
        return acc + w_t[k][:, :, None] * table_t[idx_t[k]][:, None, :]

    acc = jnp.zeros((M, w_t.shape[2], table_t.shape[1]), table_t.dtype)
    return jax.lax.fori_loop(0, K, add, acc, unroll=8).reshape((M,) + lead + (table_t.shape[1],))


def _point_backup(model: Any, beliefs: jax.Array, alphas: jax.Array, actions: jax.Array,
                  support: int | None = None, alphas_t: jax.Array | None = None,
                  obs_support: int | None = None, groups: tuple | None = None,
                  obs_per_state: int | None = None, obs_lists: tuple | None = None,
                  belief_support: tuple | None = None):
    """One point-based backup of ``alphas`` at every belief.

    Args:
      model: linear-algebra model.
      beliefs: float32[M, S].
      alphas: float32[N, S]; actions: int32[N].
      support: ``None`` (dense scoring) or a static size at least the number of
        non-zero entries of every belief and of every predicted belief
        ``predict(b, a)``: scores then use those entries only (exact, and
        ``S / support`` times cheaper).
      alphas_t: ``alphas.T`` (float32[S, N]) when the caller already holds it
        (sparse scoring gathers its rows); computed when ``None``.
      obs_support: ``None``, or a static number ``k`` of observations: for each
        action whose every belief has at most ``k`` observations of non-zero
        probability, only those are scored (``O / k`` times cheaper; TagAvoid's
        beliefs have at most 3 of its 30). Exact either way: an observation of
        probability zero scores 0 against every vector, so the dense backup picks
        row 0 for it, and so does this one; a batch with a wider belief takes the
        dense branch (``lax.cond``).
      groups: ``None``, or a static partition of the actions into tuples of
        actions with the same transition rows (:func:`transition_groups`): each
        group predicts and finds the support once (RockSample's eight checks do
        not move the state); on the batched-actions path it also gathers the
        vector rows once.
      obs_per_state: ``None``, or a static ``k`` at least the number of
        observations of non-zero probability in any state under any action
        (:func:`observations_per_state`): the best action's vector is then built
        from the picked vectors' entries at those ``k`` observations per state
        instead of all ``O`` (exact; TagAvoid, ``k = 1`` of 30).
      obs_lists: with ``obs_per_state``, :func:`_obs_lists` when the caller has
        it (loops compute it once: inside a loop body XLA:CPU sorted ``O`` again
        on every trip, 16% of a TagAvoid trajectory backup); computed when
        ``None``.
      belief_support: with ``support``, ``jax.lax.top_k(beliefs, support)``
        when the caller has it (the sweep keeps it for its whole belief set:
        XLA:CPU's top_k of 32 x 12,800 entries took 5.5 ms per step on
        RockSample_7_8); computed when ``None``.

    Returns:
      ``(new_alphas float32[M, S], new_actions int32[M], new_values float32[M],
      old_best int32[M], old_values float32[M])``: the backed-up vector of the best
      action at each belief, its value there, and the best current vector and its
      value (for the keep-the-better rule).
    """
    O = jnp.asarray(model.O, jnp.float32)                             # [A, S', O]
    R = masked_reward(model)                                          # [A, S]
    term = terminal_mask(model)
    gamma = model.discount
    M, S = beliefs.shape
    if support is None:
        old_vals_all = beliefs @ alphas.T                             # [M, N]
    else:
        alphas_t = alphas.T if alphas_t is None else alphas_t         # [S, N]
        b_val, b_idx = (jax.lax.top_k(beliefs, support) if belief_support is None
                        else belief_support)                          # [M, K]
        old_vals_all = _rows_dot(b_val, b_idx, alphas_t)
    old_best = _argmax(old_vals_all)
    old_vals = jnp.max(old_vals_all, axis=1)

    # Beliefs without their terminal mass: every vector is 0 on terminal states,
    # so this changes no score and makes the value identity below exact.
    b_live = jnp.where(term[None], 0.0, beliefs)
    r_live = b_live @ R.T                                             # [M, A]

    # one successor per state (RockSample): the predicted support is the image
    # of the belief's (``b_idx``, which covers ``b_live``'s too; terminal states'
    # images carry no predicted mass), so no top_k over the S' entries of every
    # prediction
    one_succ = support is not None and getattr(model, "num_successors", None) == 1

    def predicted(a):
        """(predict(b, a) [M, S'] (None where the next two hold all of it), and
        with ``support`` its top entries' indices [M, K] and its entries there
        [M, K] (each state counted once), or None)."""
        # no predicted mass on terminal states is needed: every vector is 0
        # there, so it scores 0, and an observation whose only mass it is
        # picks row 0 with or without it
        if one_succ:
            # the successors of the belief's support entries, sorted, each state
            # counted once (two entries can move to one state): every non-zero
            # entry of the prediction is among them, so the scores are exact.
            # RockSample_7_8: seven top_k over 12,800 entries per step were half
            # of a trajectory backup (640 beliefs, one core: 705 -> 427 ms)
            idx = jnp.sort(model.next_states[a][b_idx, 0], axis=1)    # [M, K]
            first = _first_of_runs(idx)
            if isinstance(model, _Predecessors):
                # the prediction at those K states only, along their predecessor
                # lists (live ones serve: see _predict_all), never over all S'
                # states: RockSample_7_8, 8 beliefs, 0.15-0.18 -> 0.09-0.10 ms
                # per action, 32 beliefs 0.37 -> 0.27-0.29 ms
                pred_c = _predict_at(model, b_live, a, idx)
                return None, idx, jnp.where(first, pred_c, 0.0)
            pred = _predict_all(model, b_live, a, live=True)          # [M, S']
            return pred, idx, jnp.where(first, jnp.take_along_axis(pred, idx, axis=1), 0.0)
        pred = _predict_all(model, b_live, a, live=True)              # [M, S']
        if support is None:
            return pred, None, None
        # Only the predicted belief's support matters: with ``support`` at least
        # its size, top_k returns every non-zero entry (and some zeros), so the
        # scores are exact at O(M O N support) instead of O(M O N S).
        pred_c, idx = jax.lax.top_k(pred, support)                    # [M, K]
        return pred, idx, pred_c

    def backup_action(a, shared=None):
        """(pick int32[M, O], value float32[M]): the vector picked for each
        observation and the backed-up vector's value at each belief,
        ``b.R(a) + g sum_o max_n (p_o . alpha_n)`` (= ``b . alpha_a``, since
        ``b . expect_next(f, a) = predict(b, a) . f``), without building
        ``alpha_a``. ``shared``: :func:`predicted` for an action with the same
        transitions."""
        pred, idx, pred_c = predicted(a) if shared is None else shared

        def scores_of(oi=None):                                       # [M, k, N]
            """The scores of every vector at each successor ``pred * O[a, :, o]``,
            for all observations (``oi`` None) or those of int32[M, k] ``oi``."""
            if support is None:
                o_t = O[a].T[None] if oi is None else O[a].T[oi]      # [(M,) k, S']
                return jnp.einsum("mos,ns->mon", pred[:, None, :] * o_t, alphas)
            o_c = O[a][idx]                                           # [M, K, O]
            if oi is not None:
                o_c = jnp.take_along_axis(o_c, oi[:, None, :], axis=2)   # [M, K, k]
            # the successors on the prediction's support only, and the rows of the
            # transposed set there (a row gather is about 8x faster than the
            # column gather ``alphas[:, idx]`` on XLA:CPU)
            return _rows_dot(jnp.swapaxes(o_c, 1, 2) * pred_c[:, None, :], idx, alphas_t)

        def picks_all(pred, p_obs):
            sc = scores_of()
            return _argmax(sc), jnp.sum(jnp.max(sc, axis=2), axis=1)

        def picks_few(pred, p_obs):
            # the other observations (probability zero at b) take row 0, as in
            # the dense backup, and add nothing to the value; only the k
            # successors are scored
            _, oi = jax.lax.top_k(p_obs, obs_support)                 # [M, k]
            sc = scores_of(oi)
            pick = jnp.zeros(p_obs.shape, jnp.int32)
            pick = pick.at[jnp.arange(pick.shape[0])[:, None], oi].set(_argmax(sc))
            return pick, jnp.sum(jnp.max(sc, axis=2), axis=1)

        if obs_support is None:
            pick, fut_val = picks_all(pred, None)
        else:
            p_obs = (pred @ O[a] if pred is not None                  # [M, O]
                     else jnp.einsum("mk,mko->mo", pred_c, O[a][idx]))
            few = jnp.all(jnp.sum(p_obs > 0, axis=1) <= obs_support)
            pick, fut_val = jax.lax.cond(few, picks_few, picks_all, pred, p_obs)
        return pick, r_live[:, a] + gamma * fut_val

    A = model.num_actions
    acts = jnp.arange(A, dtype=jnp.int32)
    if obs_support is None and _vectorise_actions(model, M, alphas.shape[0], support, groups):
        # small problems: all actions as one batch (a few large ops instead of a
        # loop of many small ones; the loop's per-op overhead dominated Hallway)
        if groups is None or len(groups) == A:
            pick_all, val_all = jax.vmap(backup_action)(acts)         # [A, M, O], [A, M]
        else:
            picks, vals = [None] * A, [None] * A
            for g in groups:
                shared = predicted(g[0])
                pg, vg = jax.vmap(lambda a: backup_action(a, shared))(
                    jnp.asarray(g, jnp.int32))
                for j, a in enumerate(g):
                    picks[a], vals[a] = pg[j], vg[j]
            pick_all, val_all = jnp.stack(picks), jnp.stack(vals)
        new_act = _argmax(val_all.T)                                  # first best, as below
        pick = jnp.take_along_axis(pick_all, new_act[None, :, None], axis=0)[0]
    else:
        def per_action(shared, carry, a):
            best_pick, best_act, best_val = carry
            pick_a, val = backup_action(a, shared)
            # the first best action, whatever order the groups visit them in
            better = (val > best_val) | ((val == best_val) & (a < best_act))
            best_pick = jnp.where(better[:, None], pick_a, best_pick)
            best_act = jnp.where(better, a, best_act)
            best_val = jnp.where(better, val, best_val)
            return (best_pick, best_act, best_val), None

        carry = (jnp.zeros((M, model.num_obs), jnp.int32), jnp.zeros((M,), jnp.int32),
                 jnp.full((M,), -jnp.inf, jnp.float32))
        if groups is None or len(groups) == A:
            carry, _ = jax.lax.scan(partial(per_action, None), carry, acts)
        else:
            # a loop over each group's actions, sharing its prediction and support
            # (RockSample_7_8's eight checks), after one loop over the single
            # actions. When it also shared the gathered rows ``alphas_t[idx]``
            # (before :func:`_rows_dot`), against 512 vectors, six runs each
            # alternating in one process: its last sweep 450-612 -> 336-396 ms, a
            # trajectory backup 369-468 -> 312-424 ms (a loop per single action
            # instead had made the backup 10% slower). Without ``obs_support``,
            # this path is taken where the batched one's gathers would pass 2^24
            # floats (``M K N > 2^21`` with eight actions); from ``M K N = 2^22``
            # :func:`_rows_dot` loops over the support and never forms those rows,
            # and between the two each action gathers its own.
            singles = [g[0] for g in groups if len(g) == 1]
            if singles:
                carry, _ = jax.lax.scan(partial(per_action, None), carry,
                                        jnp.asarray(singles, jnp.int32))
            for g in groups:
                if len(g) > 1:
                    carry, _ = jax.lax.scan(partial(per_action, predicted(g[0])), carry,
                                            jnp.asarray(g, jnp.int32))
        pick, new_act, _ = carry
    # Only the best action's vector is built (A times fewer [M, O, S] gathers and
    # expectations: a 16-belief backup on RockSample_7_8 75 -> 53 ms).
    if obs_per_state is None and O.shape[-1] <= _UNROLL_OBS:
        # written out term by term, one row gather per observation: as a
        # multiply-and-reduce over O, XLA:CPU handed it to YNNPACK (RockSample_7_8,
        # O = 2: a trajectory backup of 640 beliefs 869 -> 705 ms, one core;
        # Hallway, O = 21: a sweep 79 -> 67 ms)
        Ot = jnp.swapaxes(O, 1, 2)                                    # [A, O, S']
        fut = alphas[pick[:, 0]] * Ot[new_act, 0]
        for o in range(1, O.shape[-1]):
            fut = fut + alphas[pick[:, o]] * Ot[new_act, o]
    elif obs_per_state is None:
        sel = alphas[pick]                                            # [M, O, S']
        fut = jnp.einsum("mos,mso->ms", sel, O[new_act])              # [M, S']
    else:
        # each successor state has at most ``obs_per_state`` observations of
        # non-zero probability (TagAvoid: one): gather the picked vectors' entries
        # at those only, not all O of them ([M, S', k], not [M, O, S'])
        ov, oi = _obs_lists(model, obs_per_state) if obs_lists is None else obs_lists
        ov, oi = ov[new_act], oi[new_act]                             # [M, S', k]
        vi = jnp.take_along_axis(pick, oi.reshape(M, -1), axis=1).reshape(oi.shape)
        ent = alphas[vi, jnp.arange(S)[None, :, None]]                # [M, S', k]
        fut = ent[..., 0] * ov[..., 0]
        for j in range(1, obs_per_state):       # written out: see SparseTabularPOMDP.expect_next
            fut = fut + ent[..., j] * ov[..., j]
    if hasattr(model, "num_successors"):
        nxt = jax.vmap(lambda f, a: model.expect_next(f[None], a)[0])(fut, new_act)
    else:       # dense rows of T: one expectation per action, masked (no [M, S, S] gather)
        nxt = jnp.sum(jax.vmap(lambda a: model.expect_next(
            jnp.where((new_act == a)[:, None], fut, 0.0), a))(acts), axis=0)
    new_alpha = jnp.where(term[None], 0.0, R[new_act] + gamma * nxt)  # [M, S]
    new_val = jnp.sum(new_alpha * beliefs, axis=1)
    return new_alpha, new_act, new_val, old_best, old_vals


def _obs_lists(model: Any, k: int) -> tuple[jax.Array, jax.Array]:
    """``(probs float32[A, S', k], obs int32[A, S', k])``: the ``k`` likeliest
    observations in every state under every action (all of non-zero probability
    when ``k >= observations_per_state(model)``)."""
    return jax.lax.top_k(jnp.asarray(model.O, jnp.float32), k)


def _vectorise_actions(model: Any, M: int, N: int, support: int | None,
                       groups: tuple | None = None, max_elements: int = 1 << 24) -> bool:
    """Whether :func:`_point_backup` runs all actions as one batch (or, with
    ``groups``, each group of actions as one batch, sharing its prediction and
    gathered rows): when its largest intermediate (the ``[A, M, O, N]`` scores,
    the ``[A, M, O, S]`` successor beliefs or the ``[A, M, K, N]`` gathered
    rows; with ``groups``, the largest group's scores and successors and one
    group's rows) stays under ``max_elements`` (64 MB of float32). Never with
    ``obs_support``: under ``vmap`` its ``lax.cond`` would run both branches.

    By groups, RockSample_7_8's eight checks (one group) predict and gather
    their rows once instead of eight times a step, where its thirteen actions
    had run as a loop: a trajectory backup of 640 beliefs against 256 vectors
    224-268 ms -> 200-229 ms (2026-12-19, one process, alternating). Where
    :func:`_rows_dot` loops over the support (``M K N`` from
    :data:`_LOOP_ELEMENTS`) no rows are gathered and they are not counted: a
    backup of 32 beliefs against 512 vectors then runs batched, 19.0 ->
    11.3 ms."""
    A, O, S = model.num_actions, model.num_obs, model.num_states
    K = S if support is None else support
    rows = M * K * N
    if support is not None and rows >= _LOOP_ELEMENTS[O > 1]:
        rows = 0                      # :func:`_rows_dot` loops: no rows are gathered
    if groups is None or len(groups) == A:
        return A * M * O * max(N, S) <= max_elements and A * rows <= max_elements
    g = max(len(x) for x in groups)
    return g * M * O * max(N, S) <= max_elements and g * rows <= max_elements


def observations_per_state(model: Any) -> int | None:
    """The most observations of non-zero probability in any state under any
    action (host side, on a concrete model), when it is at most a quarter of
    ``O``; ``None`` otherwise (the backups then build vectors over every
    observation). A static argument of the backups (:func:`_point_backup`):
    TagAvoid 1 of 30, RockSample_7_8 2 of 2 (``None``), Hallway 16 of 21
    (``None``)."""
    O = np.asarray(model.O)
    k = int(np.max(np.sum(O > 0, axis=-1)))
    return k if 4 * k <= O.shape[-1] else None


def transition_groups(model: Any) -> tuple[tuple[int, ...], ...] | None:
    """The actions grouped by identical transition rows (host side, on a concrete
    model), in order of their first action; ``None`` when every action moves the
    state its own way. A static argument of the backups (:func:`_point_backup`)."""
    # rows of host copies (indexing the device arrays compiles small programs)
    if hasattr(model, "num_successors"):
        ns, npr = np.asarray(model.next_states), np.asarray(model.next_probs)
        keys = [ns[a].tobytes() + npr[a].tobytes() for a in range(model.num_actions)]
    else:
        T = np.asarray(model.T)
        keys = [T[a].tobytes() for a in range(model.num_actions)]
    groups: dict[bytes, list[int]] = {}
    for a, k in enumerate(keys):
        groups.setdefault(k, []).append(a)
    if len(groups) == model.num_actions:
        return None
    return tuple(tuple(g) for g in groups.values())


point_backup = jax.jit(_point_backup, static_argnames=("support", "obs_support", "groups",
                                                    "obs_per_state"))

#: Observation counts up to which a backup builds its vector term by term.
_UNROLL_OBS = 32

#: Rows per block of the sweep's value computations (the belief buffer is padded
#: to a multiple of it).
_ROWS = 64


def _sweep_rows(M: int, N: int, batch: int, mixed: bool) -> int:
    """Rows of :func:`_perseus_sweep`'s output for ``M`` beliefs, ``N`` vectors,
    batches of ``batch`` and (``mixed``) wide beliefs among narrow ones."""
    return min(M, max(2 * N, 8 * batch)) + (2 * batch if mixed else batch)


@partial(jax.jit, static_argnames=("batch", "support", "obs_support", "groups", "obs_per_state",
                                   "wide_batch", "pending_only"), donate_argnames=("out",))
def _perseus_sweep(model, key, beliefs, valid, alphas, actions, batch: int, support: int | None = None,
                   obs_support: int | None = None, groups: tuple | None = None,
                   obs_per_state: int | None = None, wide: jax.Array | None = None,
                   wide_idx: jax.Array | None = None, belief_support: tuple | None = None,
                   wide_batch: int | None = None, pending_only: bool = True,
                   always: jax.Array | None = None, out: tuple | None = None):
    """One Perseus sweep, entirely on device (one ``lax.while_loop``).

    Repeatedly picks ``batch`` beliefs at random among those whose value has not
    yet reached its value under ``alphas`` (and those flagged in ``always`` that
    have not been backed up yet), backs them up against ``alphas`` (the old
    set), keeps the new vector when it is at least as good at its belief and the
    old best vector otherwise, and marks every belief that the new vectors cover.

    Args:
      beliefs: float32[M, S]; valid: bool[M] (padding rows False).
      alphas: float32[N, S]; actions: int32[N] (padding rows are copies).
      support, obs_support, groups, obs_per_state: as in :func:`_point_backup`;
        with ``support``, the beliefs flagged in ``wide`` are exempt from it.
      wide: ``None``, or bool[M]: beliefs wider than ``support`` (themselves or
        a prediction; see :func:`_widths`). They are drawn after the others,
        in batches of their own of ``wide_batch`` rows (static, at most ``batch``;
        default ``batch``), backed up densely (``lax.cond``), and their values are
        computed densely at the rows ``wide_idx`` int32[W] (every wide row, padded
        with any row: a dense value is right for every row). Why a batch of their
        own: TagAvoid has two wide beliefs (``b0`` among them) in thousands, and
        the dense backup of a whole batch of 32 rows (``[32 * 30, 870] x [870,
        512]`` per action) had been the largest single cost of its sweeps.
      belief_support: with ``support``, ``jax.lax.top_k(beliefs, support)``
        (:func:`_support_buffer` keeps it up to date as rows are added); computed
        when ``None``. XLA:CPU's top_k of RockSample_7_8's 1,600 x 12,800
        buffer took 0.25-0.29 s per sweep, and again 5.5 ms per batch.
      pending_only: after each batch, score its vectors at the beliefs still
        pending only (default; a covered or backed-up belief stays so, so the
        sweep is the same), gathered in blocks of ``_ROWS``, rather than at
        every valid belief. TagAvoid's sweep over 3,488 beliefs (416 vectors,
        13 batches): 87-112 ms -> 61-85 ms; RockSample_7_8's and Hallway's,
        whose costs are their backups, unchanged (2026-12-19, one process,
        alternating).
      always: ``None``, or bool[M]: beliefs backed up in every sweep, covered
        or not (the solver flags ``b0`` and the wide beliefs). In plain
        Perseus a belief covered by an old vector, which some other belief
        keeps, is never backed up again while that lasts; the wide ones, drawn
        last, always were covered by then: TagAvoid's lower bound at ``b0``,
        with the corner beliefs (:func:`_initial_beliefs`), stayed at -6.5365
        for 18 sweeps (seed 6) while one backup of ``b0`` against the vectors
        built by then gave -6.014.
      out: ``None``, or ``(float32[C, S], int32[C])`` (``C`` as below,
        :func:`_sweep_rows`), buffers the new set is written into, donated: the
        caller passes the last sweep's outputs back, so no rows are zeroed or
        allocated (rows past ``count`` keep what they held). RockSample_7_8's
        1,056 x 12,800 output: zeroing it and the loop's copy of it had been
        17-60 ms of each 170-290 ms sweep.

    Returns:
      ``(new_alphas float32[C, S], new_actions int32[C], count, complete)``,
      ``C = min(M, max(2 N, 8 batch)) + batch`` (``+ 2 batch`` with ``wide``:
      a batch of narrow beliefs may end part-full before the wide ones): the first
      ``count`` rows are the new set. With ``complete`` (bool) True every valid
      belief's value under it is at least its value under ``alphas``; False
      when the buffer filled first (:func:`_sweep_set` then adds the old set).
    """
    M, S = beliefs.shape
    mixed = support is not None and wide is not None
    wb = int(batch) if wide_batch is None else max(1, min(int(wide_batch), int(batch)))
    lists = None if obs_per_state is None else _obs_lists(model, obs_per_state)
    # Values are computed for the valid rows only, in blocks of ``_ROWS`` (the
    # buffer keeps its final size all run, so early sweeps are mostly padding:
    # TagAvoid's last sweep holds 4,203 beliefs in 8,192 rows).
    blk = _ROWS if M % _ROWS == 0 else M
    n_blocks = (jnp.sum(valid.astype(jnp.int32)) + blk - 1) // blk

    rows_of = lambda x, lo: jax.lax.dynamic_slice_in_dim(x, lo, blk)
    if support is None:
        alphas_t = None

        def block_max(lo, vecs_t):                                    # [blk]
            return jnp.max(rows_of(beliefs, lo) @ vecs_t, axis=1)

        def rows_max(r, vecs_t):                                      # [blk]
            return jnp.max(beliefs[r] @ vecs_t, axis=1)
    else:
        # sparse beliefs: each one's support (at most ``support`` entries), kept
        # by the caller from sweep to sweep; values then cost O(M support N)
        # instead of O(M S N)
        alphas_t = alphas.T                                           # [S, N]
        bv, bi = (jax.lax.top_k(beliefs, support) if belief_support is None
                  else belief_support)                                # [M, K]

        def block_max(lo, vecs_t):
            return jnp.max(_rows_dot(rows_of(bv, lo), rows_of(bi, lo), vecs_t), axis=1)

        def rows_max(r, vecs_t):
            return jnp.max(_rows_dot(bv[r], bi[r], vecs_t), axis=1)

    def values_of(vecs_t, rows=None):
        """float32[M]: each valid belief's best value over the vectors
        ``vecs_t`` float32[S, n] (-inf on the padding rows). With ``rows``
        bool[M], only the flagged rows are scored (others -inf; a few others may
        get their exact value): they are gathered in blocks, as many as they fill."""
        if rows is None or not pending_only:
            def body(i, out):
                return jax.lax.dynamic_update_slice(out, block_max(i * blk, vecs_t), (i * blk,))
            nb = n_blocks
        else:
            flag = rows.astype(jnp.int32)
            pos = jnp.where(rows, jnp.cumsum(flag) - 1, M)
            perm = jnp.zeros((M,), jnp.int32).at[pos].set(jnp.arange(M, dtype=jnp.int32),
                                                          mode="drop")
            nb = (jnp.sum(flag) + blk - 1) // blk

            def body(i, out):
                r = jax.lax.dynamic_slice_in_dim(perm, i * blk, blk)
                return out.at[r].max(rows_max(r, vecs_t))
        out = jax.lax.fori_loop(0, nb, body, jnp.full((M,), -jnp.inf, jnp.float32))
        if wide_idx is not None and support is not None:
            dense = jnp.max(beliefs[wide_idx] @ vecs_t, axis=1)
            out = out.at[wide_idx].set(jnp.where(valid[wide_idx], dense, -jnp.inf))
        return out

    v_old = values_of(alphas.T if alphas_t is None else alphas_t)
    # Output rows: one per belief (``M``) at most, but no more than twice the
    # input set's rows or eight batches, whichever is more (shapes the caller
    # already has, so no new compilation): a sweep writes one batch per step,
    # and a step's vectors cover far more beliefs than its batch (measured in
    # 10 s runs: at most 0.75 times the input's rows on Tiger, the Hallways and
    # TagAvoid, 1.5 times in RockSample_7_8's first sweep, of 64). With ``M +
    # batch`` rows, RockSample_7_8's 1,632 x 12,800 floats were zeroed and
    # copied out in every sweep. Warm, seeds 0-3, the same paths, against the
    # previous commit, alternating (2026-12-21): seconds in sweeps
    # RockSample_7_8 1.18-1.31 -> 1.00-1.08, TagAvoid 1.78-1.87 -> 1.48-1.65.
    # A sweep that fills its buffer stops with beliefs pending (``complete``
    # False) and the caller keeps the old set as well (:func:`_sweep_set`).
    cap = _sweep_rows(M, alphas.shape[0], batch, mixed)
    if out is None:
        buf_a = jnp.zeros((cap, S), jnp.float32)
        buf_u = jnp.zeros((cap,), jnp.int32)
    else:
        buf_a, buf_u = out
        if buf_a.shape != (cap, S) or buf_u.shape != (cap,):
            raise ValueError(f"out must be float32[{cap}, {S}] and int32[{cap}] buffers, got "
                             f"{buf_a.shape} and {buf_u.shape}")
    v_new = jnp.full((M,), -jnp.inf, jnp.float32)

    always = jnp.zeros((M,), bool) if always is None else always

    def todo(v_new, done):
        return valid & ~done & ((v_new < v_old) | always)

    def cond(c):
        _, _, n, v_new, done, _ = c
        return jnp.any(todo(v_new, done)) & (n + batch <= cap)

    def body(c):
        buf_a, buf_u, n, v_new, done, key = c
        key, k = jax.random.split(key)
        pending = todo(v_new, done)
        u = jax.random.uniform(k, (M,))

        def sparse(pend):
            prio = jnp.where(pend, u, 3.0)
            _, idx = jax.lax.top_k(-prio, batch)                      # [batch]
            sub = None if support is None else (bv[idx], bi[idx])
            out = _point_backup(model, beliefs[idx], alphas, actions, support, alphas_t,
                                obs_support, groups, obs_per_state, lists, sub)
            return (idx, pend[idx]) + out[:4]

        if mixed:
            # the narrow beliefs first; once none is pending, the wide ones, in
            # batches of ``wb`` rows backed up densely (the batch's other rows are
            # not picked: they repeat the first row's results)
            def dense(pend):
                prio = jnp.where(pend, u, 3.0)
                _, idx = jax.lax.top_k(-prio, batch)                  # distinct rows
                out = _point_backup(model, beliefs[idx[:wb]], alphas, actions, None, None,
                                    obs_support, groups, obs_per_state, lists)
                fill = lambda x: jnp.concatenate(
                    [x[:wb], jnp.broadcast_to(x[:1], (batch - wb,) + x.shape[1:])])
                picked = pend[idx] & (jnp.arange(batch) < wb)
                return (idx, picked) + tuple(fill(x) for x in out[:4])

            narrow = pending & ~wide
            idx, picked, al, ac, val, ob = jax.lax.cond(jnp.any(narrow), lambda: sparse(narrow),
                                                        lambda: dense(pending))
        else:
            idx, picked, al, ac, val, ob = sparse(pending)
        keep_new = val >= v_old[idx]
        cand = jnp.where(keep_new[:, None], al, alphas[ob])
        cand_u = jnp.where(keep_new, ac, actions[ob])
        first = jnp.argmax(picked)                                    # a picked row
        cand = jnp.where(picked[:, None], cand, cand[first])
        cand_u = jnp.where(picked, cand_u, cand_u[first])
        buf_a = jax.lax.dynamic_update_slice(buf_a, cand, (n, 0))
        buf_u = jax.lax.dynamic_update_slice(buf_u, cand_u, (n,))
        # a picked belief is covered by its own candidate (up to round-off)
        done = done.at[idx].set(done[idx] | picked)
        # only the beliefs still pending need the new values: once covered or
        # done a belief stays so (``v_new`` only grows)
        v_new = jnp.maximum(v_new, values_of(cand.T, todo(v_new, done)))
        return buf_a, buf_u, n + batch, v_new, done, key

    buf_a, buf_u, n, v_new, done, _ = jax.lax.while_loop(
        cond, body, (buf_a, buf_u, jnp.asarray(0, jnp.int32), v_new, jnp.zeros((M,), bool), key))
    return buf_a, buf_u, n, ~jnp.any(todo(v_new, done))


def _host_rows(x: jax.Array, n: int) -> np.ndarray:
    """A host copy of the first ``n`` rows of ``x`` that holds no reference to
    its buffer. On a CPU ``np.asarray(x)`` is a view of the buffer, kept with
    ``x``, and JAX then copies a donated ``x`` instead of reusing it; the
    DLPack view here is dropped once its rows are copied."""
    if next(iter(x.devices())).platform == "cpu":
        view = np.from_dlpack(x)
        rows = np.array(view[:n])
        del view
        return rows
    return np.asarray(x)[:n]


def _sweep_set(buf_a: jax.Array, buf_u: jax.Array, count: Any, complete: Any,
               alphas: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The new set from :func:`_perseus_sweep`'s outputs, on the host: its
    first ``count`` rows, followed by the old set ``alphas`` float32[N, S],
    ``actions`` int32[N] when the sweep stopped with beliefs pending (its
    buffer full), so that no belief's value falls. Sliced on the host: slicing
    the device array compiles a program per count. The rows are copied
    (:func:`_host_rows`), so the buffers can be donated to the next sweep."""
    count = int(count)
    new_a, new_u = _host_rows(buf_a, count), _host_rows(buf_u, count)
    if not bool(complete):
        new_a = np.concatenate([new_a, np.asarray(alphas, np.float32)])
        new_u = np.concatenate([new_u, np.asarray(actions, np.int32)])
    return new_a, new_u


@partial(jax.jit, static_argnames=("support", "window", "obs_support", "groups", "obs_per_state"),
         donate_argnames=("out",))
def _trajectory_backup(model, traj_b, traj_ok, alphas, actions, support: int | None = None,
                       window: int = 4, obs_support: int | None = None,
                       groups: tuple | None = None, obs_per_state: int | None = None,
                       wide: jax.Array | None = None, traj_support: jax.Array | None = None,
                       root: jax.Array | None = None, out: tuple | None = None,
                       alphas_t: jax.Array | None = None):
    """Back up trajectory beliefs from the last step to the first (HSVI-style).

    Each step is backed up against the set plus the vectors of the ``window``
    steps backed up just before it (the steps after it along the trajectories),
    so one pass carries value back along the whole trajectory (a Perseus sweep
    over a fixed set moves it one step). Older new vectors are kept in the output
    but no longer scored: a belief's best successors are nearly always the next
    step's, and scoring all ``H K`` new rows at every step tripled the cost of
    the pass on TagAvoid. Every vector is still a valid lower bound.

    Args:
      traj_b: float32[H, K, S] beliefs (step-major); traj_ok: bool[H, K].
      alphas: float32[C, S]; actions: int32[C] (padding rows are copies of row 0).
      window: steps of new vectors scored along with the set (static, >= 1).
      support, obs_support, groups, obs_per_state: as in :func:`_point_backup`.
      wide: ``None``, or bool[H, K]: beliefs wider than ``support``, left out
        (their scores would not be exact; the sweeps back them up densely). A
        dense branch for them, as in the sweep, added compilation for a few
        beliefs in a thousand on TagAvoid.
      traj_support: ``None``, or int32[H, K, support], sorted indices covering each
        belief's support (repeats allowed), as :func:`_simulate_beliefs` tracks
        them for one-successor models: they replace the backup's ``top_k`` of
        every step's beliefs (RockSample_7_8: 8 x 12,800 entries, 0.75 ms a step).
      root: ``None``, or float32[S], the trajectories' first belief (``b0``,
        within ``support``): backed up last, as one more step, against the set
        and the first steps' new vectors, so that the value at ``b0`` rises
        with this pass rather than with the next sweep's backup of it.
      out: ``None``, or ``(float32[H' K, S], int32[H' K])`` buffers (the last
        call's outputs) the vectors are written into, donated: every row is
        written, so nothing of what they held remains. Fresh output buffers,
        and the copy of ``traj_b`` that putting the root in front of it had
        made, were 20 ms of each 150 ms call on RockSample_7_8 (most of it
        the first touch of new memory).
      alphas_t: ``None``, or ``alphas.T`` (float32[S, C]) when the caller
        holds it (the expansion's simulation takes the same set): with
        ``support``, the transposed working set is copied from it instead of
        transposing the whole working set again.

    Returns:
      ``(float32[H' K, S], int32[H' K])``, ``H' = H`` (``H + 1`` with
      ``root``): the new vectors, step by step from the last, the root's in
      the first of the last ``K`` rows (rows that did not improve their belief
      are copies of row 0 of the set). The set itself is not returned: the
      caller holds it, and joining the two here had copied RockSample_7_8's
      256 x 12,800 set into a new buffer and back to the host in every
      expansion.
    """
    H, K, S = traj_b.shape
    C = alphas.shape[0]
    W = max(1, min(int(window), H))
    lists = None if obs_per_state is None else _obs_lists(model, obs_per_state)
    ok = traj_ok if (support is None or wide is None) else traj_ok & ~wide
    if root is not None:
        # the root as step -1: its row first, the step's other rows unused (the
        # step's beliefs are selected in the loop: putting them in front of
        # ``traj_b`` copied it whole)
        ok = jnp.concatenate([(jnp.arange(K) == 0)[None], ok])
        root_b = jnp.broadcast_to(root, (K, S))
        if traj_support is not None:
            r_sup = jnp.sort(jax.lax.top_k(root, traj_support.shape[-1])[1])
            root_sup = jnp.broadcast_to(r_sup, (K,) + r_sup.shape)
        H = H + 1

    def step_of(x, x_root, d):
        """Step ``d`` of x [H, ...] as passed in (``x_root`` at step 0 where
        ``root`` puts it first)."""
        if root is None:
            return x[d]
        return jnp.where(d == 0, x_root, x[jnp.maximum(d - 1, 0)])
    # working set: the set, then a ring of the last W steps' vectors
    work = jnp.concatenate([alphas, jnp.broadcast_to(alphas[:1], (W * K, S))])
    worku = jnp.concatenate([actions, jnp.broadcast_to(actions[:1], (W * K,))])
    # sparse scoring gathers rows of the transposed set: keep both layouts rather
    # than transposing the working set at every step (30 ms on RockSample)
    if support is None:
        workt = jnp.zeros((0, 0), jnp.float32)
    elif alphas_t is None:
        workt = work.T
    else:       # the caller's transposed set, copied rather than transposed again
        workt = jnp.concatenate([alphas_t, jnp.broadcast_to(alphas_t[:, :1], (S, W * K))],
                                axis=1)
    if out is None:
        out = jnp.broadcast_to(alphas[:1], (H * K, S))
        outu = jnp.broadcast_to(actions[:1], (H * K,))
    else:
        out, outu = out
        if out.shape != (H * K, S) or outu.shape != (H * K,):
            raise ValueError(f"out must be float32[{H * K}, {S}] and int32[{H * K}] buffers, "
                             f"got {out.shape} and {outu.shape}")

    def backup(i, c):
        work, worku, workt, out, outu = c
        d = H - 1 - i
        bel = step_of(traj_b, None if root is None else root_b, d)
        bsup = None if traj_support is None else _support_values(
            bel, step_of(traj_support, None if root is None else root_sup, d))
        al, ac, val, _, old_v = _point_backup(model, bel, work, worku, support,
                                              workt if support is not None else None,
                                              obs_support, groups, obs_per_state, lists,
                                              belief_support=bsup)
        use = ok[d] & (val > old_v)
        al = jnp.where(use[:, None], al, alphas[0])
        ac = jnp.where(use, ac, actions[0])
        slot = C + (i % W) * K
        work = jax.lax.dynamic_update_slice(work, al, (slot, 0))
        worku = jax.lax.dynamic_update_slice(worku, ac, (slot,))
        out = jax.lax.dynamic_update_slice(out, al, (i * K, 0))
        outu = jax.lax.dynamic_update_slice(outu, ac, (i * K,))
        return work, worku, workt, out, outu

    def body(i, c):
        if support is not None:
            # the last step's new vectors join the transposed layout here, read
            # back from ``work`` (a loop carry, so a plain read): written at the
            # end of that step, XLA:CPU fused the transposed write with a second,
            # transposed computation of the vectors (0.44 ms of each 2 ms step on
            # RockSample_7_8). Done at every step, skipped ones too, so that
            # ``workt`` is ``work.T`` whenever a step begins (at the first, it
            # rewrites the ring's initial copies).
            work, worku, workt, out, outu = c
            last = C + ((i + W - 1) % W) * K
            workt = jax.lax.dynamic_update_slice(
                workt, jax.lax.dynamic_slice_in_dim(work, last, K).T, (0, last))
            c = work, worku, workt, out, outu
        # steps where every trajectory has ended (terminal or impossible) are
        # skipped: their rows are copies of row 0
        def skip(i, c):
            work, worku, workt, out, outu = c
            out = jax.lax.dynamic_update_slice(out, jnp.broadcast_to(alphas[:1], (K, S)),
                                               (i * K, 0))
            outu = jax.lax.dynamic_update_slice(outu, jnp.broadcast_to(actions[:1], (K,)),
                                                (i * K,))
            return work, worku, workt, out, outu

        return jax.lax.cond(jnp.any(ok[H - 1 - i]), backup, skip, i, c)

    _, _, _, out, outu = jax.lax.fori_loop(0, H, body, (work, worku, workt, out, outu))
    return out, outu


def _support_values(beliefs: jax.Array, idx: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(float32[M, k], int32[M, k])``: the entries of beliefs float32[M, S] at
    sorted indices idx int32[M, k] that cover their supports, a repeated index's
    entry counted once (0 at its repeats), and ``idx``: what
    ``jax.lax.top_k(beliefs, k)`` gives the scores (each non-zero entry once)."""
    return jnp.where(_first_of_runs(idx), jnp.take_along_axis(beliefs, idx, axis=1), 0.0), idx


def _first_of_runs(idx: jax.Array) -> jax.Array:
    """bool[M, k]: where each row of sorted indices idx int32[M, k] holds a value
    for the first time (so a state reached twice is counted once)."""
    return jnp.concatenate([jnp.ones(idx.shape[:1] + (1,), bool), idx[:, 1:] != idx[:, :-1]],
                           axis=1)


# ----- belief expansion by forward simulation --------------------------------------
@partial(jax.jit, static_argnames=("num_traj", "depth", "num_guided", "support", "k", "sequential"))
def _simulate_beliefs(model, key, lower_set, q_upper, b0, eps_random, p_upper,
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
            a_low = actions[_argmax(b @ alphas.T)]
        elif track:
            bv, bi = _support_values(b, sup)
            a_low = actions[_argmax(_rows_dot(bv, bi, alphas_t))]
            # the FIB's greedy action on the support as well (exact; the dense
            # product [K, S] x [S, A] was a quarter of each step on RockSample_7_8)
            a_up = _argmax(_rows_dot(bv, bi, q_upper_t))
        else:
            # the lower bound's greedy action from each belief's ``support``
            # largest entries (exact where they hold its support, as on
            # RockSample, whose supports never grow along a trajectory;
            # otherwise a near-greedy choice, which only steers the expansion):
            # RockSample_7_8's expansion against 64 vectors 87-94 -> 68-73 ms,
            # against 256 vectors 125-132 -> 90-102 ms
            bv, bi = jax.lax.top_k(b, support)                        # [K, k]
            a_low = actions[_argmax(_rows_dot(bv, bi, alphas_t))]
        if a_up is None:
            a_up = _argmax(b @ q_upper.T)
        if G:
            a_hsvi = _argmax(upper_q(model, bound, b[:G], support, sequential, k))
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
            preds = jax.vmap(lambda ai: _predict_all(model, b, ai), out_axes=1)(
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
                lo = jnp.max(_rows_dot(jnp.take_along_axis(pot, idx[:, None, :], axis=2),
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


def _max_pred_support(model, beliefs):
    """int32: an upper bound on the number of non-zero entries of ``predict(b, a)``
    over rows ``b`` of beliefs float32[M, S] and all actions.

    Sparse models (``K`` successors per state): ``K`` times the largest support of
    a belief, which is exact for deterministic transitions (``K = 1``, RockSample)
    and costs one pass over the beliefs; predicting every belief under every action
    instead took 15 s for 640 RockSample beliefs. Dense models: the exact count."""
    if hasattr(model, "num_successors"):
        return _sparse_support_bound(beliefs, int(model.num_successors))
    return _dense_pred_support(model, beliefs)


@partial(jax.jit, static_argnames=("k",))
def _sparse_support_bound(beliefs, k: int):
    return jnp.minimum(jnp.max(jnp.sum(beliefs > 0, axis=-1)) * k, beliefs.shape[-1])


@jax.jit
def _dense_pred_support(model, beliefs):
    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    pred = jax.vmap(lambda a: _predict_all(model, beliefs, a))(acts)   # [A, M, S]
    return jnp.max(jnp.sum(pred > 0, axis=-1))


def _widths(model, beliefs):
    """int32[M]: for each row ``b`` of beliefs float32[M, S], the most non-zero
    entries of ``b`` and of ``predict(b, a)`` over the actions: the smallest
    static support with which the backups score ``b`` exactly (the largest
    sizes the upper bound's support, the rest the lower backups'). One-successor
    models (RockSample) need no prediction: their widths are the beliefs' own."""
    own = jnp.sum(beliefs > 0, axis=-1).astype(jnp.int32)
    if getattr(model, "num_successors", None) == 1:
        return own
    if isinstance(model, _Predecessors) and model.prev_exact:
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
    pred = jax.vmap(lambda a: jnp.sum(_predict_all(model, beliefs, a) > 0, axis=-1))(acts)
    return jnp.maximum(own, jnp.max(pred, axis=0).astype(jnp.int32))


def _lower_support(widths: np.ndarray, S: int, current: int | None | str = "unset",
                   penalty: int = 16) -> int | None:
    """The static support of the lower-bound backups for beliefs of these
    ``widths`` (:func:`_widths`): the power of two ``k >= 16`` (at most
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


def _pow2_bucket(k: int, n: int, minimum: int) -> int | None:
    """A static size >= k (power of two, >= minimum), or None (dense) when it
    would not save at least half of the ``n`` entries."""
    b = max(minimum, 1 << max(0, int(k) - 1).bit_length())
    return None if 2 * b > n else b


def _support_bucket(k: int, S: int) -> int | None:
    """A static belief-support size for ``k`` non-zero states (>= 16), or None."""
    return _pow2_bucket(k, S, 16)


@pytree_dataclass
class _Predecessors(SparseTabularPOMDP):
    """Successor lists and their transpose, the predecessor lists (PBVI-internal).

    Attributes (besides :class:`~pomdpjax.models.SparseTabularPOMDP`'s):
      prev_states: int32[A, S', D], the states ``s`` with ``T(s' | s, a) > 0``
        (padding points at ``S``, a zero row appended to the values gathered);
      prev_probs: float32[A, S', D], those probabilities (padding is 0).

    Prediction is then a gather, ``p'[s'] = sum_j p[prev[s', j]] w[s', j]``,
    instead of a scatter-add over the successor lists. XLA:CPU's scatter is
    slow where its output leaves the cache: the predicted supports of 640
    TagAvoid beliefs under its five actions (:func:`_widths`) took 44 ms
    as a scatter and 1.3 ms as this gather (in-degree ``D = 6``). Only for
    bounded in-degrees (:func:`_with_predecessor_lists`).

    ``prev_exact`` False: the lists hold only the transitions between live
    (non-terminal) states, and serve only the backups' predictions of live
    mass (:func:`_predict_all` with ``live``); :meth:`predict` is then the
    scatter. RockSample_7_8's terminal states have thousands of predecessors
    and its live states at most 2: the last sweep of a run to SARSOP's 1 s
    bound (a 1,600-row buffer, 256 vectors) took 181-239 ms with the scatter
    and 164-239 ms with these lists (medians of ten 208 and 182 ms,
    2026-12-19, one process, alternating)."""

    prev_states: Any = None
    prev_probs: Any = None
    prev_exact: bool = static_field(default=True)

    def predict(self, probs: jax.Array, action: jax.Array) -> jax.Array:
        """float32[S']: ``sum_s probs[s] T[a, s, s']`` for probs float32[S] (a
        gather; the scatter of the successor lists without ``prev_exact``)."""
        if not self.prev_exact:
            return SparseTabularPOMDP.predict(self, probs, action)
        return _gather_predecessors(self, probs[:, None], action)[:, 0]


def _gather_predecessors(model: _Predecessors, rows: jax.Array, a) -> jax.Array:
    """float32[S', M]: ``sum_s rows[s] T[a, s, s']`` for rows float32[S, M], by
    gathering rows at the predecessor lists; the sum over them is written out
    term by term (see ``SparseTabularPOMDP.expect_next``)."""
    rows = jnp.concatenate([rows, jnp.zeros((1,) + rows.shape[1:], rows.dtype)])
    idx, w = model.prev_states[a], model.prev_probs[a]               # [S', D]
    out = rows[idx[:, 0]] * w[:, 0, None]
    for j in range(1, idx.shape[-1]):
        out = out + rows[idx[:, j]] * w[:, j, None]
    return out


def _predict_at(model: _Predecessors, beliefs: jax.Array, a, idx: jax.Array) -> jax.Array:
    """float32[M, K]: ``predict(b, a)[idx]`` for beliefs float32[M, S] and
    states int32[M, K], gathered along the predecessor lists of those states
    only (the sum written out term by term; live lists: as in
    :func:`_predict_all` with ``live``)."""
    M = beliefs.shape[0]
    rows = jnp.concatenate([beliefs, jnp.zeros((M, 1), beliefs.dtype)], axis=1)
    prev, w = model.prev_states[a][idx], model.prev_probs[a][idx]      # [M, K, D]
    vals = jnp.take_along_axis(rows, prev.reshape(M, -1), axis=1).reshape(prev.shape)
    out = vals[..., 0] * w[..., 0]
    for j in range(1, prev.shape[-1]):
        out = out + vals[..., j] * w[..., j]
    return out


def _with_predecessor_lists(model: Any, max_in: int = 16) -> Any:
    """``model`` (successor lists) as a :class:`_Predecessors` when no state has
    more than ``max_in`` distinct predecessors under any action (TagAvoid:
    ``D = 6``), or else when no live state has more than ``max_in`` live
    predecessors (``prev_exact`` False; RockSample_7_8: ``D = 2``); otherwise
    ``model`` itself. Host side, once per solve."""
    if isinstance(model, _Predecessors) or not hasattr(model, "num_successors"):
        return model
    lists = _predecessor_lists(model, max_in, None)
    exact = lists is not None
    term = np.asarray(terminal_mask(model))
    if not exact and term.any():
        lists = _predecessor_lists(model, max_in, term)
    if lists is None:
        return model
    fields = {f.name: getattr(model, f.name) for f in dataclasses.fields(model)}
    return _Predecessors(**fields, prev_states=device_array(lists[0], np.int32),
                         prev_probs=device_array(lists[1], np.float32), prev_exact=exact)


def _predecessor_lists(model: Any, max_in: int, term: np.ndarray | None):
    """``(int32[A, S, D], float32[A, S, D])`` predecessor lists of the
    successor lists (of the transitions between non-terminal states only, when
    ``term`` bool[S] is given), or ``None`` when some state has more than
    ``max_in`` predecessors under some action."""
    ns, pr = np.asarray(model.next_states), np.asarray(model.next_probs, np.float64)
    A, S, _ = ns.shape
    lists = []
    for a in range(A):
        m = pr[a] > 0
        if term is not None:
            m &= ~term[:, None] & ~term[ns[a]]
        src = np.broadcast_to(np.arange(S)[:, None], ns[a].shape)[m]
        dst, w = ns[a][m], pr[a][m]
        # merge repeated (s, s') pairs, then group by s'
        key, inv = np.unique(dst.astype(np.int64) * S + src, return_inverse=True)
        w = np.bincount(inv, weights=w, minlength=key.size)
        dst, src = key // S, key % S
        counts = np.bincount(dst, minlength=S)
        if counts.max(initial=0) > max_in:
            return None
        lists.append((dst, src, w, counts))
    D = max(1, max(int(c.max(initial=0)) for *_, c in lists))
    prev = np.full((A, S, D), S, np.int32)
    prob = np.zeros((A, S, D), np.float32)
    for a, (dst, src, w, counts) in enumerate(lists):
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(dst.size) - start[dst]          # rank within its group (sorted by s')
        prev[a, dst, pos] = src
        prob[a, dst, pos] = w
    return prev, prob


def _with_successor_lists(model: Any, min_states: int = 256, ratio: int = 16) -> Any:
    """``model`` as a :class:`~pomdpjax.models.SparseTabularPOMDP` when it is a
    dense model of at least ``min_states`` states whose rows of ``T`` have at most
    ``S / ratio`` non-zero entries; otherwise ``model`` itself."""
    if hasattr(model, "num_successors") or not hasattr(model, "T"):
        return model
    S = model.num_states
    if S < min_states:
        return model
    k = int(np.max(np.sum(np.asarray(model.T) > 0, axis=-1)))
    if k * ratio > S:
        return model
    return to_sparse(model, K=k)


def _obs_bucket(counts: np.ndarray, num_obs: int, q: float = 0.9) -> int | None:
    """A static ``obs_support`` (power of two, >= 2) covering the ``q`` quantile of
    the observation counts seen, or None (dense) when it would not save at least
    half of the observations. Only speed depends on it: a batch with a wider
    belief takes the dense branch."""
    if counts.size == 0:
        return None
    return _pow2_bucket(int(np.ceil(np.quantile(counts, q))), num_obs, 2)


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


def _capacity(n: int, minimum: int = 32) -> int:
    return max(minimum, 1 << (int(n) - 1).bit_length())


def _pad_set(alphas: np.ndarray, actions: np.ndarray, cap: int) -> tuple[jax.Array, jax.Array]:
    """The set padded to ``cap`` rows with copies of its first vector (a copy
    changes no max, so the kernels need no mask), on the device: float32[cap, S]
    and int32[cap], uploaded once for every kernel that takes it."""
    n = alphas.shape[0]
    return (device_array(np.concatenate([alphas, np.repeat(alphas[:1], cap - n, 0)]), np.float32),
            device_array(np.concatenate([actions, np.repeat(actions[:1], cap - n)]), np.int32))


_FINGERPRINT = 64             # entries per row in a vector's fingerprint


def _fingerprints(alphas: np.ndarray) -> np.ndarray:
    """A short key per row (a void-dtype array [N], hashable through ``.tobytes()``
    and sortable by ``np.unique``): the bytes of ``_FINGERPRINT`` evenly spaced
    entries, ``-0.0`` folded into ``0.0``. Equal rows have equal keys; rows with
    equal keys are compared whole, so the keys only narrow the search. Keying rows
    by all their bytes took 43 ms for 900 RockSample_7_8 vectors of 12,800 entries
    (a copy of each row), more than the rest of the dedupe."""
    N, S = alphas.shape
    cols = np.unique(np.linspace(0, S - 1, min(S, _FINGERPRINT)).astype(np.int64))
    fp = np.ascontiguousarray(alphas[:, cols] + np.float32(0.0))
    return fp.view(np.dtype((np.void, fp.dtype.itemsize * cols.size))).reshape(N)


def _distinct_in_group(alphas: np.ndarray, members: np.ndarray) -> list[int]:
    """The rows of ``members`` (indices, ascending) that repeat no earlier member
    (the rare groups whose fingerprints agree while their rows differ)."""
    kept: list[int] = []
    rest = members
    while rest.size:
        kept.append(int(rest[0]))
        rest = rest[1:][~np.all(alphas[rest[1:]] == alphas[rest[0]], axis=1)]
    return kept


def _dedupe(alphas: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rows of ``alphas`` without exact repeats (first occurrences, in order;
    ``-0.0 == 0.0``, the vectors being finite).

    Rows are grouped by :func:`_fingerprints` (``np.unique`` of the short keys)
    and each row of a group is compared with its group's first row in one array
    comparison; only rows that differ from it while sharing its key are compared
    one by one. A row sort by ``np.unique(axis=0)`` took 3 s on 768 RockSample
    vectors of 12,800 entries; comparing rows pairwise in Python (a dict of keys,
    ``np.array_equal`` per pair) made 27,000 comparisons over a TagAvoid run, whose
    trajectory backups return hundreds of copies of row 0: 0.22 s of 4.1 s.
    Replaying one run's dedupes and archive additions (2026-12-20, medians of
    five replays): TagAvoid seed 2, 36 calls, 325 -> 162 ms; RockSample_7_8
    seed 1, 7 calls, 30.6 -> 34.6 ms (its rows are few and long)."""
    N = alphas.shape[0]
    if N == 0:
        return alphas, actions
    _, first, inv = np.unique(_fingerprints(alphas), return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    lead = first[inv]                                   # each row's group's first row
    later = np.flatnonzero(lead != np.arange(N))
    # each row against its group's first row: a large group's rows against that
    # row broadcast (gathering a copy of it for each of 323 RockSample_7_8 rows
    # made the comparison five times slower), the rest in one comparison (a call
    # per group cost more for TagAvoid's hundreds of pairs)
    leads, sizes = np.unique(lead[later], return_counts=True)
    big = np.isin(lead[later], leads[sizes >= 8])
    same = np.zeros(later.size, bool)
    for g in leads[sizes >= 8]:
        at = np.flatnonzero(lead[later] == g)
        same[at] = np.all(alphas[later[at]] == alphas[g], axis=1)
    rest = later[~big]
    same[~big] = np.all(alphas[rest] == alphas[lead[rest]], axis=1)
    keep = np.zeros(N, bool)
    keep[first] = True
    odd = later[~same]                                  # same key, another row
    for g in np.unique(inv[odd]):
        members = np.flatnonzero(inv == g)              # ascending; the first is kept
        for i in _distinct_in_group(alphas, members)[1:]:
            keep[i] = True
    idx = np.flatnonzero(keep)
    return alphas[idx], actions[idx]


class _VectorArchive:
    """Every distinct vector a run builds, with its action (host memory).

    Each vector a backup builds is ``R_a + g sum_o g_{a,o}`` of vectors that are in
    the archive already (or is a blind policy's fixed point), so it is at most
    ``H V`` of the archive's value function ``V`` at every belief, and so is their
    maximum: ``V <= H V`` everywhere (uniform improvability). The greedy policy of
    such a ``V`` earns at least ``V(b)`` from every belief ``b``, and ``V`` is at
    least the sweeps' lower bound, whose set is a subset. Perseus's own set keeps
    only the vectors that win somewhere on the belief set, and off the set its
    greedy choice can earn less than the bound (RockSample_7_8, 2,000 episodes:
    20.65 +- 0.15 against a bound of 21.12).

    Rows are indexed by fingerprint; an added batch is deduplicated
    (:func:`_dedupe`), looked up by key, and compared with the rows found in one
    array comparison. Each batch's new rows are kept as one block (a growing
    array copied RockSample_7_8's 12,800-entry rows at every doubling)."""

    def __init__(self) -> None:
        self._index: dict[bytes, list[int]] = {}
        self._rows: list[np.ndarray] = []       # views into each batch's block
        self._acts: list[int] = []

    def add(self, alphas: np.ndarray, actions: np.ndarray, distinct: bool = False) -> None:
        """Adds the rows not held yet (``distinct``: the caller's rows repeat
        none of their own, as :func:`_dedupe`'s output, so they are not
        deduplicated again)."""
        alphas = np.asarray(alphas, np.float32)
        actions = np.asarray(actions).reshape(-1)
        if not distinct:
            alphas, actions = _dedupe(alphas, actions)
        keys = [k.tobytes() for k in _fingerprints(alphas)]
        found = [self._index.get(k) for k in keys]
        hit = np.asarray([i for i, f in enumerate(found) if f is not None], np.int64)
        same = np.zeros(len(keys), bool)
        if hit.size:
            held = np.stack([self._rows[found[i][0]] for i in hit])
            same[hit] = np.all(held == alphas[hit], axis=1)
            for i in hit[~same[hit]]:                  # same key as another row
                same[i] = any(np.array_equal(self._rows[j], alphas[i]) for j in found[i][1:])
        new = np.flatnonzero(~same)
        block = alphas[new]
        for j, i in enumerate(new):
            self._index.setdefault(keys[i], []).append(len(self._rows))
            self._rows.append(block[j])
            self._acts.append(int(actions[i]))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.stack(self._rows), np.asarray(self._acts, np.int32)


@partial(jax.jit, donate_argnums=0)
def _put_beliefs(buf: jax.Array, dst: jax.Array, src: jax.Array, src_idx: jax.Array) -> jax.Array:
    """``buf`` with the rows ``src[src_idx]`` (``src`` float32[..., S] as rows,
    ``d K + k`` for [H, K, S]), each divided by its sum, written at
    ``dst`` (indices past the end are dropped), in place (the buffer is donated)."""
    rows = src.reshape(-1, src.shape[-1])[src_idx]
    return buf.at[dst].set(rows / jnp.sum(rows, axis=1, keepdims=True), mode="drop")


def _belief_buffer(buf: jax.Array | None, n_dev: int, pending: list, b0: np.ndarray,
                   cap: int) -> tuple[jax.Array, int]:
    """The sweep's belief buffer float32[cap, S] on device: ``b0``, the beliefs,
    then copies of ``b0``, and the number of beliefs in it (``b0`` counted; a
    new buffer, ``buf`` None, holds ``b0`` alone).

    ``pending``: the beliefs added since the last call, as ``(src, rows)``
    pairs (float32[..., S] on device, int[n] of its rows), in order; each row is
    normalised and written in place after the last, in one update per pair
    (padded to a power-of-two count, at least 64, so the update compiles a few
    times per run). The list is emptied. The beliefs stay on the device: the
    expansion's float32[H, K, S] trajectories are written straight from its
    output. Building and uploading the whole buffer had taken 0.23 s per sweep
    on RockSample_7_8 (1,600 x 12,800); copying each expansion's new beliefs
    to the host, one array per belief, and back (2026-12-22, seeds 0-4 warm)
    about 40 ms of each run of 0.6-1.8 s."""
    if buf is not None and buf.shape[0] != cap:
        raise ValueError(f"the belief buffer has {buf.shape[0]} rows, expected {cap}")
    if buf is None:
        # copies of b0 made on device, then the beliefs written in: uploading the
        # whole buffer took 0.12 s on RockSample_7_8 (1,600 x 12,800 floats)
        buf, n_dev = _broadcast_rows(device_array(b0, np.float32), cap), 1
    for src, rows in pending:
        rows = np.asarray(rows, np.int64)
        if rows.size == 0:
            continue
        dst = _new_rows(n_dev, n_dev + rows.size, cap)
        at = np.zeros(dst.shape[0], np.int32)
        at[:rows.size] = rows
        buf = _put_beliefs(buf, device_array(dst, dst.dtype), src, device_array(at, np.int32))
        n_dev += rows.size
    pending.clear()
    return buf, n_dev


@partial(jax.jit, static_argnames=("n", "S"))
def _zero_rows(n: int, S: int) -> tuple[jax.Array, jax.Array]:
    """``(float32[n, S], int32[n])`` zeros, made on device (one program; an
    upload from the host would copy every row)."""
    return jnp.zeros((n, S), jnp.float32), jnp.zeros((n,), jnp.int32)


@partial(jax.jit, static_argnames=("n",))
def _broadcast_rows(row: jax.Array, n: int) -> jax.Array:
    """float32[n, S]: ``n`` copies of ``row``."""
    return jnp.broadcast_to(row, (n,) + row.shape)


def _new_rows(n_old: int, n_new: int, cap: int) -> np.ndarray:
    """int32[W]: the rows ``n_old:n_new``, padded with ``cap`` (past the end:
    dropped) to a power-of-two count of at least 64, so that the in-place
    updates compile a few times per run."""
    idx = np.full(max(64, 1 << (n_new - n_old - 1).bit_length()), cap, np.int32)
    idx[:n_new - n_old] = np.arange(n_old, n_new)
    return idx


@partial(jax.jit, static_argnames=("k",))
def _top_k(x: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    return jax.lax.top_k(x, k)


@partial(jax.jit, static_argnames=("k", "n"))
def _last_row_top_k(x: jax.Array, k: int, n: int) -> tuple[jax.Array, jax.Array]:
    """The top_k of the last row of ``x``, broadcast to ``n`` rows (one program,
    not eager slices and broadcasts)."""
    v, i = jax.lax.top_k(x[-1], k)
    return jnp.broadcast_to(v, (n, k)), jnp.broadcast_to(i, (n, k))


@partial(jax.jit, static_argnames=("k",), donate_argnames=("vals", "idxs"))
def _put_top_k(vals, idxs, rows_at, buf, k: int):
    """``(vals, idxs)`` with the rows ``rows_at`` int32[W] replaced by the
    top_k of ``buf``'s rows there (indices past the end are dropped)."""
    v, i = jax.lax.top_k(buf[jnp.minimum(rows_at, buf.shape[0] - 1)], k)
    return vals.at[rows_at].set(v, mode="drop"), idxs.at[rows_at].set(i, mode="drop")


def _support_buffer(sup_buf: tuple | None, buf: jax.Array, n_old: int, n_new: int,
                    k: int | None, copies_after: bool = False) -> tuple | None:
    """``jax.lax.top_k(buf, k)`` for the belief buffer, kept from sweep to sweep:
    only the rows ``n_old:n_new`` added since are recomputed (all of them when
    ``k`` or the buffer's size changed; ``copies_after``: the rows from
    ``n_new`` on are copies of the last row, as in :func:`_belief_buffer`, and
    its top_k is broadcast to them). ``sup_buf``: the last result, with its
    ``k``, as ``(vals, idxs, k)``; ``None`` when ``k`` is ``None`` (dense)."""
    if k is None:
        return None
    if sup_buf is None or sup_buf[2] != k or sup_buf[0].shape[0] != buf.shape[0]:
        # every row past ``n_new`` is a copy of the last (``b0``): its top_k is
        # broadcast, and only the rows before are computed (RockSample_7_8: the
        # top_k of the whole 1,600 x 12,800 buffer took 56 ms)
        if not copies_after or n_new == 0 or n_new >= buf.shape[0]:
            return (*_top_k(buf, k), k)
        vals, idxs = _last_row_top_k(buf, k, buf.shape[0])
        at = _new_rows(0, n_new, buf.shape[0])
        at = device_array(at, at.dtype)
        return (*_put_top_k(vals, idxs, at, buf, k), k)
    if n_new == n_old:
        return sup_buf
    at = _new_rows(n_old, n_new, buf.shape[0])
    return (*_put_top_k(sup_buf[0], sup_buf[1], device_array(at, at.dtype), buf, k), k)


def _belief_keys(beliefs: jax.Array) -> jax.Array:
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
def _widths_and_keys(model, beliefs):
    """``(int32[M], uint32[M, 2])``: :func:`_widths` and
    :func:`_belief_keys` of beliefs float32[..., S] (flattened to ``M`` rows
    here, not by an eager reshape), in one program."""
    beliefs = beliefs.reshape(-1, beliefs.shape[-1])
    return _widths(model, beliefs), _belief_keys(beliefs)


@jax.jit
def _transpose(x: jax.Array) -> jax.Array:
    """``x.T`` as one program (an eager transpose compiles one per shape too)."""
    return x.T


@jax.jit
def _split_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``jax.random.split(key)`` as a pair, in one program (split, then unpacking
    the result, compiled two on a cold start)."""
    a, b = jax.random.split(key)
    return a, b


def _keys_to_int(keys: Any) -> list[int]:
    """The host-side set keys (Python ints) of :func:`_belief_keys`' rows."""
    k = np.asarray(keys).astype(np.uint64)
    return ((k[:, 0] << np.uint64(32)) | k[:, 1]).tolist()


@jax.jit
def _root_predictions(model, b0):
    """float32[A, S']: ``predict(b0, a)`` for every action."""
    return jax.vmap(lambda a: _predict_all(model, b0[None], a)[0])(
        jnp.arange(model.num_actions, dtype=jnp.int32))


def _initial_beliefs(model: Any, b0: jax.Array, max_beliefs: int, root_children: bool,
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
    rows (:func:`_perseus_sweep`), 1.02 / 1.48 s with the corners and those rows,
    0.82 / 1.35 s with all three (worst seeds 1.00 / 2.06 s). Hallway, Hallway2
    and RockSample_7_8 moved within the noise (seeds 0-5 or 0-7)."""
    S = model.num_states
    t = getattr(model, "terminal", None)
    term = np.zeros(S, bool) if t is None else np.asarray(t, bool)
    live = np.flatnonzero(~term)
    rows = []
    if root_children and 4 * model.num_actions * model.num_obs <= max_beliefs:
        pred = np.asarray(_root_predictions(model, b0), np.float64)        # [A, S']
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


def _default_exploration(obs_per_state: int | None) -> tuple[int, float, int | str, float]:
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


def pbvi(model: Any, time_limit: float = 10.0, *, seed: int = 0, max_beliefs: int | None = None,
         num_trajectories: int | None = None, depth: int | None = None,
         sweeps_per_expansion: int | str | None = None,
         batch: int = 32, trajectory_backups: bool = True, keep_all_vectors: bool = False,
         policy_vectors: str = "all",
         sparse_beliefs: bool = True, sparse_observations: bool = True,
         sparse_transitions: bool = True,
         eps_random: float = 0.05, p_upper: float | None = None,
         root_children: bool = True, corner_beliefs: bool | None = None,
         upper_bound: str = "auto",
         upper_share: float = 0.2, upper_trajectories: int = 4,
         target_lower: float | None = None,
         tol: float = 1e-4, max_sweeps: int = 100_000, verbose: bool = False) -> OfflineResult:
    """Point-based value iteration within a time limit.

    Args:
      model: a tabular model (dense or sparse).
      time_limit: wall-clock budget in seconds (> 0), compilation included; checked
        between sweeps, so a run overshoots by at most one sweep.
      seed: seeds the belief-expansion simulation (same seed, same belief set).
      max_beliefs: cap on ``|B|`` (default :func:`default_max_beliefs`).
      num_trajectories: trajectories per expansion (default
        :func:`_default_exploration`: 24 where every state emits few
        observations, as in TagAvoid, 8 otherwise); depth: their length
        (default ``min(100, 1.5 / (1 - g))`` where every state emits few
        observations, ``min(100, 2 / (1 - g))`` otherwise).
      sweeps_per_expansion: Perseus sweeps of the whole set per expansion (an
        expansion is followed by one sweep; the others sweep the set alone).
        ``"auto"``: 2, dropping to 1 for the rest of the run after the first
        sweep alone that leaves the lower bound at ``b0`` unchanged (within
        ``tol (1 - g)``). ``None`` (default): :func:`_default_exploration`'s,
        ``"auto"`` where every state emits few observations (TagAvoid), 1
        otherwise. Measured, 60 s on one core: sweeps alone move
        TagAvoid's bound (SARSOP's 1 s bound after 18.6 s with 2, 46.4 s with 1)
        and never RockSample_7_8's (its 1 s bound after 32 s with 1, 51 s with 2).
      batch: beliefs backed up at once inside a sweep (larger: fewer steps, more
        redundant vectors).
      trajectory_backups: after each expansion, back up the new trajectories'
        beliefs from their last step to their first (carries value back along a
        whole trajectory at once), then ``b0`` (unless it is wider than the
        support), before the Perseus sweep. Backing up ``b0`` in the pass
        rather than in the sweep after it: RockSample_7_8, seeds 0-9, four
        alternating runs of each, time to SARSOP's 1 s bound summed over the
        seeds 10.4-12.9 s -> 10.1-11.2 s (medians over seeds 0-4 1.07-1.45 s
        -> 1.07-1.18 s); Hallway, Hallway2 and TagAvoid (whose ``b0`` is wide)
        level.
      sparse_beliefs: score vectors only on the supports of the beliefs and of
        their predictions (exact, and ``S / support`` times cheaper where beliefs
        are concentrated, as in RockSample or Tag). The support is one static
        size, chosen from the beliefs' widths by :func:`_lower_support`; the few
        beliefs wider than it (TagAvoid's uniform ``b0``) are scored densely in
        the sweeps and left out of the trajectory backups.
        ``sparse_observations`` also turns on building vectors from each state's
        own observations (:func:`observations_per_state`).
      sparse_observations: score, for each belief and action, only the
        observations of non-zero probability when every belief of a batch has at
        most ``k`` of them (``k`` the 90th percentile of the counts seen along the
        expansion trajectories, rounded up to a power of two; exact, and
        ``O / k`` times cheaper where observations are nearly deterministic, as
        in TagAvoid); off when ``k`` would exceed ``O / 2``.
      sparse_transitions: solve a dense model whose rows of ``T`` have few
        non-zero entries (at most ``S / 16``, and ``S >= 256``) as successor lists
        (:func:`~pomdpjax.models.to_sparse`; TagAvoid: 5 of 870): the same
        vectors up to round-off, and prediction and expectation cost ``O(S K)``
        instead of ``O(S^2)`` (TagAvoid: an expansion and its sweep 2.5 s -> 1.2 s).
      keep_all_vectors: back up against every vector ever built instead of only
        the sweep's winners (a higher bound per sweep, slower sweeps: measured warm
        on 2026-12-18, against the default's figures of the same morning,
        RockSample_7_8's 10 s bound 8.2 s -> 15.2 s, Hallway's 1 s bound 0.53 s ->
        8.7 s, TagAvoid's 1 s bound 5.2 s either way).
      policy_vectors: the returned policy's vectors. ``"all"`` (default): every
        distinct vector the run built (:class:`_VectorArchive`); its value function
        is uniformly improvable (``V <= H V`` at every belief), so the greedy policy
        earns at least the lower bound from ``b0`` and at least ``V(b)`` from every
        belief, on the belief set or off it. Measured, to SARSOP's 60 s bound: 514
        vectors against 175 kept by the sweeps (RockSample_7_8), 8,956 against 516
        (TagAvoid), 8,159 against 467 (Hallway). ``"final"``: the last sweep's set
        alone (smaller; its greedy policy can earn less than the bound off the
        belief set: RockSample_7_8 20.65 +- 0.15 against 21.12, 2,000 episodes).
      eps_random, p_upper: probabilities of a random action and of the upper bound's
        (the FIB's) greedy action during expansion (otherwise the lower
        bound's). ``p_upper=None`` (default): :func:`_default_exploration`'s, 0.3
        where every state emits few observations (TagAvoid), 0.5 otherwise, at
        most ``1 - eps_random``. Measured on
        one core (seed 0, time to SARSOP's 1 s lower bound): ``eps_random`` 0.2 ->
        0.05 took TagAvoid 12.3 s -> 9.4 s, Hallway 1.14 s -> 0.81 s, RockSample_7_8
        over 60 s -> 24 s, Hallway2 0.26 s -> 0.43 s; with 0 RockSample_7_8 stalled
        at 19.03.
      root_children, corner_beliefs: beliefs in the set from the start, besides
        ``b0``: its children (every action, every observation) and the point
        mass of every live state (``None``: where they fill at most half of
        ``max_beliefs``); see :func:`_initial_beliefs`. With them, and with
        ``b0`` and the wide beliefs backed up in every sweep, TagAvoid reached
        SARSOP's 1 s bound after a median of 0.82 s against 2.36 s (seeds 0-7).
      upper_bound: ``"sawtooth"`` (the FIB and a sawtooth bound that tightens
        as the solver runs), ``"fib"`` (the FIB with a lookahead at ``b0`` only)
        or ``"auto"`` (default: the sawtooth where beliefs are concentrated, a
        predicted support of at most ``S / 2``, or ``S <= 256``; TagAvoid's spread
        beliefs over 870 states keep the FIB, where the sawtooth's first round
        took 25 s).
      upper_share: the largest share of the wall time (counted from the end of
        the first sweep, and at least 2 s from the start) spent on the
        sawtooth's rounds: its guided trajectories, upper backups along them,
        at the point masses and at ``b0``. Being a
        share of seconds, it makes the schedule depend on the clock: with the
        sawtooth on, two runs with the same seed can take different paths
        (RockSample_7_8 took 5 or 6 sweeps to its final bound from one warm run
        to the next). A share of backups instead was deterministic but
        misjudged their costs (Hallway's 10 s bound 1.0 s -> 5.7 s); with
        ``upper_bound="fib"`` the run depends on the seed alone.
      upper_trajectories: trajectories per expansion that follow HSVI's rule
        (upper-greedy action, observation drawn in proportion to its weighted
        gap) and along which the upper bound is backed up; the others stay as
        above.
      target_lower: stop as soon as the lower bound at ``b0`` reaches this value.
      tol: stop when ``upper - lower <= tol``, or when the belief set is full and a
        sweep improves the lower bound by less than ``tol * (1 - g)``.
      max_sweeps: cap on backups.

    Returns:
      :class:`OfflineResult` with the vectors of ``policy_vectors`` as the policy, ``lower``,
      ``upper`` (the smallest upper bound at ``b0`` found), ``history`` of
      ``(seconds, lower, upper)`` after every sweep and after every trajectory
      backup that raised the lower bound (a run with ``target_lower`` stops
      there when it meets the target), and ``info`` with ``beliefs``,
      ``vectors`` (the last set), ``policy_vectors``, ``time_to_target``,
      ``sweeps_per_expansion`` (the last used), ``trajectories`` (per
      expansion), ``depth``, ``p_upper``,
      ``support`` and ``obs_support`` (the static sizes of the last backups,
      ``None``: dense), ``upper_kind`` (``"sawtooth"`` or ``"fib+lookahead"``),
      ``upper_points`` and ``upper_s`` (the sawtooth's points and seconds).
    """
    tl = check_time_limit(time_limit, "time_limit")
    if tl is None:
        raise ValueError("time_limit must be a positive number of seconds, got None")
    if isinstance(sweeps_per_expansion, str) and sweeps_per_expansion != "auto":
        raise ValueError(f"sweeps_per_expansion must be a positive integer, 'auto' or None, "
                         f"got {sweeps_per_expansion!r}")
    for name, v in (("num_trajectories", 1 if num_trajectories is None else num_trajectories),
                    ("sweeps_per_expansion", 1 if sweeps_per_expansion in (None, "auto")
                     else sweeps_per_expansion),
                    ("batch", batch),
                    ("max_sweeps", max_sweeps)):
        if int(v) <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v}")
    if max_beliefs is not None and int(max_beliefs) <= 0:
        raise ValueError(f"max_beliefs must be a positive integer, got {max_beliefs}")
    if not 0.0 <= upper_share <= 1.0:
        raise ValueError(f"upper_share must be in [0, 1], got {upper_share}")
    if int(upper_trajectories) <= 0:
        raise ValueError(f"upper_trajectories must be a positive integer, got {upper_trajectories}")
    if policy_vectors not in ("all", "final"):
        raise ValueError(f"policy_vectors must be 'all' or 'final', got {policy_vectors!r}")
    if upper_bound not in ("auto", "sawtooth", "fib"):
        raise ValueError(f"upper_bound must be 'auto', 'sawtooth' or 'fib', got {upper_bound!r}")
    if not 0.0 <= eps_random <= 1.0:
        raise ValueError(f"eps_random must be a probability, got {eps_random}")
    if p_upper is not None and not (0.0 <= p_upper <= 1.0 and eps_random + p_upper <= 1.0):
        raise ValueError(f"eps_random={eps_random} and p_upper={p_upper} must be probabilities "
                         f"with sum at most 1")
    t0 = time.perf_counter()
    model = linear_model(model)
    if sparse_transitions:
        model = _with_predecessor_lists(_with_successor_lists(model))
    gamma = check_discount(model, "pbvi")
    S = model.num_states
    groups = transition_groups(model)
    obs_k = observations_per_state(model) if sparse_observations else None
    traj_default, p_default, spe_default, horizons = _default_exploration(obs_k)
    if depth is None:
        depth = int(min(100, max(1, round(horizons / (1.0 - gamma)))))
    if int(depth) <= 0:
        raise ValueError(f"depth must be a positive integer, got {depth}")
    if num_trajectories is None:
        num_trajectories = traj_default
    if p_upper is None:
        p_upper = min(p_default, 1.0 - eps_random)
    max_b = int(max_beliefs) if max_beliefs is not None else default_max_beliefs(model)
    b0 = np.asarray(model.b0, np.float32)
    # host arrays go to the device with ``device_array``: ``jnp.asarray`` and eager
    # operations would each compile a small program (cold runs)
    b0_j = device_array(b0, np.float32)

    # Upper bound: FIB, with a one-step lookahead at b0.
    fib = fast_informed_bound(model)
    q_up = fib.policy.alphas
    upper = min(float(fib.upper), float(_lookahead_upper(model, b0_j, q_up)))
    # each belief's width (:func:`_widths`): it sizes the supports
    w0, k0 = _widths_and_keys(model, b0_j)
    widths = [int(np.asarray(w0)[0])]   # one per belief
    max_support = widths[0]
    support = _support_bucket(max_support, S) if sparse_beliefs else None
    if upper_bound == "auto":
        # the sawtooth's ratios cost O(U S) per successor on spread beliefs over
        # many states: TagAvoid's first round took 25 s (its FIB stays)
        upper_bound = "sawtooth" if (support is not None or S <= _UPPER_K) else "fib"
    saw = UpperPoints(q_up) if upper_bound == "sawtooth" else None
    upper_s = 0.0                  # seconds spent on sawtooth backups
    upper_from = None              # they are budgeted from the first sweep's end (>= 2 s)
    # the upper backups' last rows: b0, then every point mass up to _MAX_CORNER_STATES
    corner_support = None
    upper_tail = device_array(b0[None], np.float32)
    if saw is not None and S <= _MAX_CORNER_STATES:
        eye = np.eye(S, dtype=np.float32)
        upper_tail = device_array(np.concatenate([b0[None], eye]), np.float32)
        corner_support = _support_bucket(
            int(_max_pred_support(model, device_array(eye, np.float32))), S)

    # smallest vector capacity: as large as keeps one batch's backup near 3e8 flops
    # (fewer capacities, fewer compilations)
    def min_capacity(num_obs):
        per_vec = int(batch) * num_obs * S * model.num_actions
        return int(min(512, max(64, 1 << int(math.log2(max(1.0, 3e8 / per_vec))))))

    min_cap = min_capacity(model.num_obs)
    # the lower backups' support (:func:`_lower_support`), set at the first
    # expansion; beliefs wider than it (``b0`` on TagAvoid) are scored densely
    lsup: int | None | str = "unset" if sparse_beliefs else None

    blind = blind_lower_bound(model)
    alphas = np.asarray(blind.alphas)
    actions = np.asarray(blind.actions)
    archive = _VectorArchive()
    archive.add(alphas, actions)
    # the beliefs live in the sweep's device buffer (:func:`_belief_buffer`): row 0
    # is b0, and ``pending`` holds those queued since the last sweep
    n_beliefs = 1
    pending: list = []
    B_dev, n_dev = None, 0         # the sweep's belief buffer, on device (its first n_dev rows)
    sweep_out = None               # the sweep's output buffers (donated from sweep to sweep)
    traj_out = None                # the trajectory backup's (donated from call to call)
    sup_buf = None                 # its rows' top_k (:func:`_support_buffer`)
    seen = set(_keys_to_int(k0))   # the beliefs' keys (:func:`_belief_keys`)
    key = jax.random.key(seed)

    def add_beliefs(keys, src, rows, row_widths) -> tuple[int, bool]:
        """Queues the rows ``rows`` of ``src`` (float32[..., S] on device) whose
        keys are new, for the belief buffer (normalised there), until the set
        holds ``max_b``: ``(rows added, whether the set is full)``."""
        nonlocal n_beliefs
        take = []
        full = False
        for h, r, wd in zip(_keys_to_int(keys), rows, row_widths):
            if n_beliefs >= max_b:
                full = True
                break
            if h not in seen:
                seen.add(h)
                take.append(int(r))
                widths.append(int(wd))
                n_beliefs += 1
        pending.append((src, np.asarray(take, np.int64)))
        return len(take), full

    init = _initial_beliefs(model, b0_j, max_b, root_children, corner_beliefs)
    if init.shape[0]:
        init_j = device_array(init, np.float32)
        iw, ik = _widths_and_keys(model, init_j)
        add_beliefs(np.asarray(ik), init_j, np.arange(init.shape[0]), np.asarray(iw))

    # b0's support only (RockSample_7_8: 256 of 12,800 states), in float64
    b0_nz = np.flatnonzero(b0)
    b0_p = b0[b0_nz].astype(np.float64)

    def lower_at_b0(al):
        return float(np.max(al[:, b0_nz].astype(np.float64) @ b0_p))

    lower = lower_at_b0(alphas)
    hist = [(time.perf_counter() - t0, lower, upper)]
    time_to_target = 0.0 if (target_lower is not None and lower >= target_lower) else None

    def record(what: str) -> bool:
        """Append ``(seconds, lower, upper)`` to the history; True when the lower
        bound meets ``target_lower`` for the first time."""
        nonlocal time_to_target
        now = time.perf_counter() - t0
        hist.append((now, lower, upper))
        if verbose:
            print(f"[pbvi] t={now:.2f}s {what} lower={lower:.4f} upper={upper:.4f}")
        if target_lower is not None and lower >= target_lower and time_to_target is None:
            time_to_target = now
            return True
        return False

    sweeps = 0
    full = False
    stalls = 0
    upper_stalls = 0
    saturated = False
    if sweeps_per_expansion is None:
        sweeps_per_expansion = spe_default
    spe_auto = sweeps_per_expansion == "auto"
    spe = 2 if spe_auto else int(sweeps_per_expansion)
    since_expansion = spe          # sweeps since the last expansion
    obs_support = None             # set from the first expansion's observation counts
    obs_dense = not sparse_observations
    while True:
        if time.perf_counter() - t0 >= tl or sweeps >= max_sweeps:
            break
        if time_to_target is not None and target_lower is not None:
            break
        if upper - lower <= tol:
            break
        upper_before = upper
        lower_start = lower
        tighten = False
        # --- expansion
        expand = not full and since_expansion >= spe
        if expand:
            since_expansion = 0
            key, k = _split_key(key)
            n_al = alphas.shape[0]
            cap_a = _capacity(n_al, min_cap)
            al_pad, ac_pad = _pad_set(alphas, actions, cap_a)
            # upper backups (and the trajectories that guide them) take at most
            # ``upper_share`` of the time so far, unless the lower bound has
            # stalled (then the time would go to sweeps that change nothing)
            tighten = (saw is not None and upper_from is not None
                       and (stalls > 0
                            or upper_s <= upper_share * (time.perf_counter() - upper_from)))
            n_up = min(int(upper_trajectories), int(num_trajectories))
            tu = time.perf_counter()
            bound = saw.bound() if tighten else None
            kk = _upper_k(support, S)
            # the set transposed once, for the simulation's and the trajectory
            # backup's row gathers (each had transposed it: 5-11 ms a time on
            # RockSample_7_8's 256-512 x 12,800 sets)
            al_pad_t = _transpose(al_pad) if support is not None else None
            new_b, ok, n_obs, new_sup = _simulate_beliefs(
                model, k, (al_pad, ac_pad), q_up, b0_j,
                np.float32(eps_random), np.float32(p_upper),
                num_traj=int(num_trajectories), depth=int(depth), bound=bound,
                num_guided=n_up if tighten else 0, support=support, k=kk,
                sequential=tighten and _sequential_upper(model, n_up, bound.num_points,
                                                         support or kk),
                lower_set_t=al_pad_t)
            if tighten:
                jax.block_until_ready(new_b)
                upper_s += time.perf_counter() - tu
            tw, tkeys = _widths_and_keys(model, new_b)
            tw = np.asarray(tw).reshape(ok.shape)
            max_support = max(max_support, int(tw.max()))
            support = _support_bucket(max_support, S) if sparse_beliefs else None
            if sparse_beliefs:
                lsup = _lower_support(np.concatenate([np.asarray(widths), tw[np.asarray(ok)]]),
                                      S, lsup)
            traj_wide = None if lsup is None else device_array(tw > lsup, bool)
            if not obs_dense:
                kb = _obs_bucket(np.asarray(n_obs)[np.asarray(ok)], model.num_obs)
                if kb is None:
                    obs_dense, obs_support = True, None
                else:        # only grows: each new size is a new compilation
                    first = obs_support is None
                    obs_support = max(obs_support or 0, kb)
                    if first:
                        # cheaper backups afford a larger belief set (sized once,
                        # so the belief buffer keeps one shape) and a larger
                        # smallest vector capacity (TagAvoid 64 -> 512: three
                        # compilations of each kernel fewer)
                        min_cap = min_capacity(obs_support)
                        if max_beliefs is None:
                            max_b = default_max_beliefs(model, num_obs=obs_support)
            if _capacity(n_al, min_cap) != cap_a:
                # a capacity raised by the observation count above: the trajectory
                # backup takes it already (TagAvoid: one compilation fewer, 1.3 s)
                cap_a = _capacity(n_al, min_cap)
                al_pad, ac_pad = _pad_set(alphas, actions, cap_a)
                al_pad_t = None
            if trajectory_backups:
                with_root = lsup is None or widths[0] <= lsup
                rows_tb = (ok.shape[0] + with_root) * ok.shape[1]
                if traj_out is not None and traj_out[0].shape[0] != rows_tb:
                    traj_out = None
                buf_a, buf_u = _trajectory_backup(model, new_b, ok, al_pad, ac_pad, support=lsup,
                                                  obs_support=obs_support, groups=groups,
                                                  obs_per_state=obs_k, wide=traj_wide,
                                                  traj_support=new_sup if lsup == support
                                                  else None,
                                                  root=b0_j if with_root else None,
                                                  out=traj_out, alphas_t=al_pad_t)
                # the set and its new vectors, joined on the host (the set is here);
                # the rows are copied off the buffers, which the next call reuses
                new_a, new_u = _host_rows(buf_a, rows_tb), _host_rows(buf_u, rows_tb)
                traj_out = (buf_a, buf_u)
                alphas, actions = _dedupe(np.concatenate([alphas, new_a]),
                                          np.concatenate([actions, new_u]))
                archive.add(alphas, actions, distinct=True)
                # the set with its new vectors is a valid lower bound already:
                # where they raise b0's value, it is recorded (and a target met)
                # now, not after the sweep. RockSample_7_8, seeds 0-9, the two
                # alternating seed by seed in one process: 5 of 10 runs met
                # SARSOP's 1 s bound here, sum of times 11.27 -> 10.66 s
                traj_lower = lower_at_b0(new_a)
                if traj_lower > lower:
                    lower = traj_lower
                    if record(f"trajectory backup |Gamma|={alphas.shape[0]}"):
                        break
            if tighten:
                tu = time.perf_counter()
                upper = min(upper, _tighten_upper(model, saw, bound, new_b, ok, n_up,
                                                  upper_tail, b0, support, corner_support))
                upper_s += time.perf_counter() - tu
            # trajectory by trajectory (host-side transposes: no compilation)
            ok_t = np.asarray(ok).swapaxes(0, 1).reshape(-1)
            rows_t = np.arange(ok.size).reshape(ok.shape).swapaxes(0, 1).reshape(-1)[ok_t]
            new_w = tw.swapaxes(0, 1).reshape(-1)[ok_t]
            new_k = np.asarray(tkeys).reshape(ok.shape + (2,)).swapaxes(0, 1).reshape(-1, 2)[ok_t]
            added, full = add_beliefs(new_k, new_b, rows_t, new_w)
            saturated = added == 0
        # --- backup
        M = n_beliefs
        n_al = alphas.shape[0]
        # The belief buffer has its final size from the start and the vector buffer
        # doubles from min_cap: a handful of compilations per run (compilation, not
        # arithmetic, dominates small problems on a CPU).
        # a multiple of 64 rows: with 1,550 (RockSample_7_8's cap) a sweep over 83
        # beliefs took 1.9-3.0 s, with 1,536 or 1,600 rows 0.34-0.37 s
        cap_m = -(-max_b // 64) * 64
        cap_a = _capacity(n_al, min_cap)
        n_before = n_dev   # a rebuilt buffer has a new size: its top_k is redone whole
        B_dev, n_dev = _belief_buffer(B_dev, n_dev, pending, b0, cap_m)
        al_pad, ac_pad = _pad_set(alphas, actions, cap_a)
        valid = np.arange(cap_m) < M
        key, k = _split_key(key)
        sup = None if lsup == "unset" else lsup
        sup_buf = _support_buffer(sup_buf, B_dev, n_before, n_dev, sup, copies_after=True)
        wide, wide_idx, wide_batch = None, None, None
        rows = (np.flatnonzero(np.asarray(widths) > sup) if sup is not None
                else np.zeros(0, np.int64))
        if rows.size:
            # without wide beliefs (RockSample_7_8) the sweep has no dense
            # branch: 1.9 s to compile instead of 2.8 s, three times a run
            wide = np.zeros(cap_m, bool)
            wide[rows] = True
            wide_idx = np.zeros(_capacity(max(1, rows.size), 16), np.int32)
            wide_idx[:rows.size] = rows
            wide, wide_idx = device_array(wide, bool), device_array(wide_idx, np.int32)
            # the wide beliefs' own batches: a power of two, at least 8 (TagAvoid has
            # 2 to 4 wide beliefs: sized to their count, the sweep compiled twice,
            # 3.3 s each on a 2-core host; a dense backup of 8 rows costs ~2 ms)
            wide_batch = _capacity(max(1, rows.size), 8)
        # b0 and the wide beliefs are backed up in every sweep (``always``)
        always = np.zeros(cap_m, bool)
        always[0] = True
        always[rows] = True
        sweep_b = int(min(batch, cap_m))
        n_out = _sweep_rows(cap_m, cap_a, sweep_b, sup is not None and wide is not None)
        if sweep_out is None or sweep_out[0].shape[0] != n_out:
            sweep_out = _zero_rows(n_out, S)
        buf_a, buf_u, count, complete = _perseus_sweep(model, k, B_dev, device_array(valid, bool),
                                             al_pad, ac_pad,
                                             batch=sweep_b, support=sup,
                                             obs_support=obs_support, groups=groups,
                                             obs_per_state=obs_k, wide=wide,
                                             wide_idx=wide_idx, wide_batch=wide_batch,
                                             belief_support=None if sup_buf is None
                                             else sup_buf[:2],
                                             always=device_array(always, bool),
                                             out=sweep_out)
        # ``keep_all_vectors`` keeps the old set as an incomplete sweep does
        new_a, new_u = _sweep_set(buf_a, buf_u, count, bool(complete) and not keep_all_vectors,
                                  alphas, actions)
        sweep_out = (buf_a, buf_u)     # the next sweep writes into them
        alphas, actions = _dedupe(new_a, new_u)
        archive.add(alphas, actions, distinct=True)
        if not np.all(np.isfinite(alphas)):
            raise FloatingPointError("pbvi produced non-finite alpha vectors (check the model)")
        sweeps += 1
        if upper_from is None:
            upper_from = max(time.perf_counter(), t0 + _UPPER_START_S)
        new_lower = lower_at_b0(alphas)
        improved = new_lower - lower_start
        lower = new_lower
        record(f"sweep={sweeps} |B|={M} |Gamma|={alphas.shape[0]}")
        since_expansion += 1
        if spe_auto and not expand and improved < tol * (1.0 - gamma):
            spe = 1                # a sweep alone did not move the bound at b0
        # a stall: the set is full or adds nothing new and the lower bound does
        # not move; with the sawtooth, its last two rounds must not have moved
        # the upper bound either
        thr = tol * (1.0 - gamma)
        stalls = stalls + 1 if ((full or saturated) and improved < thr) else 0
        if tighten:
            upper_stalls = upper_stalls + 1 if upper_before - upper < thr else 0
        if stalls >= 3 and (saw is None or full or upper_stalls >= 2):
            break
    pol_a, pol_u = archive.arrays() if policy_vectors == "all" else (alphas, actions)
    policy = AlphaVectorPolicy(device_array(pol_a, np.float32), device_array(pol_u, np.int32))
    value = float(np.max(np.asarray(pol_a, np.float32) @ b0))      # as policy.value(b0)
    return OfflineResult(policy=policy, lower=lower, upper=upper, value=value,
                         wall_s=time.perf_counter() - t0, iterations=sweeps, history=tuple(hist),
                         info={"solver": "pbvi", "beliefs": n_beliefs,
                               "vectors": int(alphas.shape[0]),
                               "policy_vectors": int(pol_a.shape[0]),
                               "time_to_target": time_to_target,
                               "sweeps_per_expansion": spe, "trajectories": int(num_trajectories),
                               "depth": int(depth),
                               "p_upper": float(p_upper),
                               "support": None if lsup == "unset" else lsup,
                               "obs_support": obs_support,
                               "upper_points": 0 if saw is None else len(saw),
                               "upper_s": upper_s,
                               "upper_kind": "fib+lookahead" if saw is None else "sawtooth"})


# ----- the sawtooth upper bound (pomdpjax.solvers.sawtooth) -------------------------
_MAX_CORNER_STATES = 1024      # upper backups at every point mass up to this many states
# The first sweep, and at least the first two seconds, are the lower bound's alone:
# the sawtooth's first round, with its compilation, delayed Hallway2's 1 s bound
# from 0.35 s to 1.4 s. Waiting a further second after the first sweep delayed
# RockSample_7_8's guided trajectories by one expansion (60 s bound 15.4 s -> 23.7 s).
# Two seconds from the start rather than one (2026-12-19, warm, alternating in
# one process, nine runs each, two of them compiling 3-5 programs):
# RockSample_7_8's 1 s bound 1.38-1.94 s against 1.73-2.68 s (median 1.71
# against 1.75; with 1 s a guided round sometimes began just before the bound:
# 2.6 s), its 10 s and 60 s bounds the same (medians 4.3 s); Hallway and
# Hallway2 reach all three bounds before either start.
_UPPER_START_S = 2.0
_upper_trajectory = jax.jit(trajectory_update, static_argnames=(
    "support", "window", "sequential", "k", "tail_support", "tail_k"))
_UPPER_K = 256                 # dense beliefs: sawtooth ratios on each successor's 256 largest entries (exact below 256 states)
_UPPER_WINDOW = 4              # steps of new points scored along with the bound in a pass


def _upper_k(support: int | None, S: int) -> int | None:
    """The sawtooth's ``k`` for beliefs without a static support (``None``: dense)."""
    return _UPPER_K if support is None and S > _UPPER_K else None


def _sequential_upper(model: Any, M: int, U: int, support: int | None,
                      max_elements: int = 1 << 24) -> bool:
    """Whether upper Q-values at ``M`` beliefs loop over the actions rather than
    batch them (their ``[A, M, K, U]`` gathered rows or ``[A, M, O, S]``
    successors would exceed ``max_elements``)."""
    A, O, S = model.num_actions, model.num_obs, model.num_states
    K = S if support is None else support
    return A * M * max(K * U, O * S) > max_elements


def _tighten_upper(model: Any, saw: UpperPoints, bound: Sawtooth, traj_b: jax.Array,
                   traj_ok: jax.Array, n_up: int, tail: jax.Array, b0: np.ndarray,
                   support: int | None, corner_support: int | None) -> float:
    """Upper backups along the first ``n_up`` new trajectories (last step first),
    then at ``tail`` float32[1 or 1 + S, S]: ``b0`` (float32[S], on the host too),
    then every point mass when there are ``S + 1`` rows, in one program, against
    ``bound`` (``saw.bound()``, already packed for the guided expansion); adds the
    new points to ``saw`` and
    returns the bound at ``b0``. The trajectories are sliced on the host and
    copied back, and the caller builds ``tail`` once: eager slices and
    concatenations each compiled a small program."""
    traj_h = np.asarray(traj_b)[:, :n_up]
    traj_b = device_array(traj_h, np.float32)
    traj_ok = device_array(np.asarray(traj_ok)[:, :n_up], bool)
    H, K, S = traj_b.shape
    k = _upper_k(support, S)
    corners = tail.shape[0] > 1
    if not corners:
        t_sup, t_k = support, k
    else:
        t_sup = None if (support is None or corner_support is None) else max(support,
                                                                              corner_support)
        t_k = _upper_k(t_sup, S)
    vals, imp, tv, tc = _upper_trajectory(
        model, bound, traj_b, traj_ok, support=support, k=k, window=_UPPER_WINDOW, tail=tail,
        tail_support=t_sup, tail_k=t_k,
        sequential=_sequential_upper(model, max(K, tail.shape[0]),
                                     bound.num_points + _UPPER_WINDOW * K, t_sup or t_k))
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
def _lookahead_upper(model, b0, q_up):
    O = jnp.asarray(model.O, jnp.float32)
    R = masked_reward(model)

    def per_action(a):
        pred = model.predict(b0, a)                                  # [S']
        po = pred[:, None] * O[a]                                    # [S', O]
        # sum_o P(o) max_a' q(a') . b^{a,o} = sum_o max_a' q(a') . (pred * O[:, o])
        return R[a] @ b0 + model.discount * jnp.sum(jnp.max(q_up @ po, axis=0))

    return jnp.max(jax.vmap(per_action)(jnp.arange(model.num_actions, dtype=jnp.int32)))


# ----- registry: ``eval --solver pbvi`` -------------------------------------------
DEFAULT_TIME_LIMIT = 10.0


def _pbvi_factory(model, settings):
    """PBVI for ``time_limit`` seconds (default 10); ``particles``, when given, caps
    the belief set."""
    tl = settings.get("time_limit")
    res = pbvi(model, DEFAULT_TIME_LIMIT if tl is None else tl,
               max_beliefs=settings.get("particles"))
    return res.policy.as_planner("pbvi")


def _register() -> None:
    from pomdpjax.solvers.registry import register_solver

    register_solver("pbvi", _pbvi_factory)


_register()
