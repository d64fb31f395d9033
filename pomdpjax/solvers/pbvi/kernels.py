"""PBVI's backup kernels: the point-based backup of a batch of beliefs against a
vector set (dense, or on the beliefs' supports and observations), and the
gathers and reductions it is made of. Every function here is traced inside the
sweeps' and the trajectory backups' programs (none is jitted on its own)."""
from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.alpha import masked_reward, terminal_mask
from pomdpjax.solvers.pbvi.structure import Predecessors, gather_predecessors, predict_at


def predict_all(model, beliefs, a, live: bool = False):
    """float32[M, S']: ``predict(b, a)`` for every row of beliefs float32[M, S].

    With predecessor lists (:class:`Predecessors`), a gather of rows of
    ``beliefs.T``; ``live``: the caller's beliefs have no mass on terminal
    states and it needs no predicted mass there (the backups: every vector is
    0 on terminal states), so lists made for live states only serve too.
    Otherwise successor lists with at least 16 beliefs scatter rows of
    ``beliefs.T`` (``[S', M]``) rather than one belief at a time: XLA:CPU
    scatters contiguous rows markedly faster (RockSample_7_8, TagAvoid)."""
    if (isinstance(model, Predecessors) and (model.prev_exact or live)
            and beliefs.shape[0] >= 16):
        return gather_predecessors(model, beliefs.T, a).T
    if hasattr(model, "num_successors") and beliefs.shape[0] >= 16:
        ns, p = model.next_states[a], model.next_probs[a]            # [S, K]
        M = beliefs.shape[0]
        mass = beliefs.T[:, None, :] * p[:, :, None]                  # [S, K, M]
        out = jnp.zeros((ns.shape[0], M), mass.dtype).at[ns.reshape(-1)].add(
            mass.reshape(-1, M))
        return out.T
    return jax.vmap(lambda b: model.predict(b, a))(beliefs)


def argmax(x: jax.Array) -> jax.Array:
    """int32 ``argmax`` over the last axis (first maximum, like ``jnp.argmax``).

    Written as a max and a min over indices: XLA:CPU lowers ``jnp.argmax`` to a
    variadic reduction several times slower, which would be the largest cost of
    a Hallway backup (``[16, 21, 512]`` scores). Rows with a NaN give the last
    index (the solver rejects non-finite vectors anyway)."""
    mx = jnp.max(x, axis=-1, keepdims=True)
    io = jax.lax.broadcasted_iota(jnp.int32, x.shape, x.ndim - 1)
    n = x.shape[-1]
    return jnp.minimum(jnp.min(jnp.where(x >= mx, io, n), axis=-1), n - 1)


#: Gather sizes (``M * K * N`` floats) from which :func:`rows_dot` loops over the
#: support: with one weight row per index row, and with more.
LOOP_ELEMENTS = (1 << 18, 1 << 22)


def rows_dot(w: jax.Array, idx: jax.Array, table_t: jax.Array) -> jax.Array:
    """``sum_k w[m, ..., k] * table_t[idx[m, k]]``: float32[M, ..., N], for
    weights float32[M, ..., K], indices int32[M, K] and a table float32[S, N]
    (the transposed vector set: row ``s`` holds every vector's entry at ``s``).

    What the sparse scores are made of: ``einsum("m...k,mkn->m...n", w,
    table_t[idx])``. Where that gather would be large (:data:`LOOP_ELEMENTS`)
    it is a loop over the ``K`` indices instead, each trip gathering ``M`` rows
    and adding them into the ``[M, ..., N]`` result, so the ``[M, K, N]`` gather
    is never formed: XLA:CPU writes it out whole and reads it back (64 x 256 x
    512 floats are 33 MB). On large gathers (``K = 256`` with ``N`` and ``M``
    in the hundreds) the loop is many times faster, with one weight row or
    two; on small ones (``K = 256``, ``N = M = 64``) it is faster with one
    weight row but slower with two (each trip's small multiply costs more than
    the small gather saves), hence the larger threshold for several rows. With
    every action of a group batched (:func:`point_backup`'s vmap) the weights
    gain a leading axis that this function does not see: below the thresholds
    the einsum over rows gathered once for the group is kept (the loop would
    make RockSample_7_8's trajectory backups of 8 beliefs, with its group of
    eight checks, over twice as slow); above them the batched loop, which
    gathers each trip's rows once for the group, beats a loop over its actions
    (:func:`vectorise_actions`). The sum runs in another order:
    scores move by round-off, and every vector built from them is a lower bound
    either way."""
    M, K = idx.shape
    lead = w.shape[1:-1]
    X = int(np.prod(lead, dtype=int))
    if M * K * table_t.shape[1] < LOOP_ELEMENTS[X > 1]:
        out = jnp.einsum("mxk,mkn->mxn", w.reshape(M, -1, K), table_t[idx])
        return out.reshape((M,) + lead + (table_t.shape[1],))
    w_t = jnp.moveaxis(w.reshape(M, -1, K), 2, 0)                     # [K, M, X]
    idx_t = idx.T                                                     # [K, M]

    def add(k, acc):
        return acc + w_t[k][:, :, None] * table_t[idx_t[k]][:, None, :]

    acc = jnp.zeros((M, w_t.shape[2], table_t.shape[1]), table_t.dtype)
    return jax.lax.fori_loop(0, K, add, acc, unroll=8).reshape((M,) + lead + (table_t.shape[1],))


def point_backup(model: Any, beliefs: jax.Array, alphas: jax.Array, actions: jax.Array,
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
      obs_lists: with ``obs_per_state``, :func:`observation_lists` when the caller has
        it (loops compute it once: inside a loop body XLA:CPU sorts ``O`` again
        on every trip, a noticeable share of a TagAvoid trajectory backup);
        computed when ``None``.
      belief_support: with ``support``, ``jax.lax.top_k(beliefs, support)``
        when the caller has it (the sweep keeps it for its whole belief set:
        XLA:CPU's top_k of 32 x 12,800 entries at every step is a visible cost
        on RockSample_7_8); computed when ``None``.

    Returns:
      ``(new_alphas float32[M, S], new_actions int32[M], new_values float32[M],
      old_best int32[M], old_values float32[M])``: the backed-up vector of the best
      action at each belief, its value there, and the best current vector and its
      value (for the keep-the-better rule).
    """
    O = jnp.asarray(model.O, jnp.float32)                             # [A, S', O]
    R = masked_reward(model)                                          # [A, S]
    term = terminal_mask(model)
    M, S = beliefs.shape
    b_idx = None
    if support is None:
        old_vals_all = beliefs @ alphas.T                             # [M, N]
    else:
        alphas_t = alphas.T if alphas_t is None else alphas_t         # [S, N]
        b_val, b_idx = (jax.lax.top_k(beliefs, support) if belief_support is None
                        else belief_support)                          # [M, K]
        old_vals_all = rows_dot(b_val, b_idx, alphas_t)
    old_best = argmax(old_vals_all)
    old_vals = jnp.max(old_vals_all, axis=1)

    # Beliefs without their terminal mass: every vector is 0 on terminal states,
    # so this changes no score and makes the value identity below exact.
    b_live = jnp.where(term[None], 0.0, beliefs)
    ctx = BackupInputs(model=model, O=O, alphas=alphas, alphas_t=alphas_t, b_live=b_live,
                       b_idx=b_idx, r_live=b_live @ R.T, support=support,
                       obs_support=obs_support)
    pick, new_act = best_actions(ctx, groups)
    new_alpha = best_vectors(model, O, R, term, alphas, pick, new_act, obs_per_state, obs_lists)
    new_val = jnp.sum(new_alpha * beliefs, axis=1)
    return new_alpha, new_act, new_val, old_best, old_vals


class BackupInputs(NamedTuple):
    """What the steps of :func:`point_backup` read, inside its trace: the model,
    ``O`` float32[A, S', O], the set ``alphas`` float32[N, S] (and ``alphas_t``
    float32[S, N] with ``support``), the beliefs without their terminal mass
    ``b_live`` float32[M, S], their support indices ``b_idx`` int32[M, K] (with
    ``support``), ``r_live = b_live @ R.T`` float32[M, A], and the static sizes."""

    model: Any
    O: jax.Array
    alphas: jax.Array
    alphas_t: jax.Array | None
    b_live: jax.Array
    b_idx: jax.Array | None
    r_live: jax.Array
    support: int | None
    obs_support: int | None


def predicted(ctx: BackupInputs, a: Any) -> tuple:
    """(predict(b, a) [M, S'] (None where the next two hold all of it), and
    with ``support`` its top entries' indices [M, K] and its entries there
    [M, K] (each state counted once), or None)."""
    model, support = ctx.model, ctx.support
    # no predicted mass on terminal states is needed: every vector is 0
    # there, so it scores 0, and an observation whose only mass it is
    # picks row 0 with or without it
    # one successor per state (RockSample): the predicted support is the image
    # of the belief's (``b_idx``, which covers ``b_live``'s too; terminal states'
    # images carry no predicted mass), so no top_k over the S' entries of every
    # prediction
    if support is not None and getattr(model, "num_successors", None) == 1:
        # the successors of the belief's support entries, sorted, each state
        # counted once (two entries can move to one state): every non-zero
        # entry of the prediction is among them, so the scores are exact.
        # RockSample_7_8: top_k over 12,800 entries for each of its seven
        # predictions per step would be a large share of a trajectory backup
        idx = jnp.sort(model.next_states[a][ctx.b_idx, 0], axis=1)   # [M, K]
        first = first_of_runs(idx)
        if isinstance(model, Predecessors):
            # the prediction at those K states only, along their predecessor
            # lists (live ones serve: see predict_all), never over all S'
            # states (cheaper on RockSample_7_8 at 8 and at 32 beliefs)
            pred_c = predict_at(model, ctx.b_live, a, idx)
            return None, idx, jnp.where(first, pred_c, 0.0)
        pred = predict_all(model, ctx.b_live, a, live=True)          # [M, S']
        return pred, idx, jnp.where(first, jnp.take_along_axis(pred, idx, axis=1), 0.0)
    pred = predict_all(model, ctx.b_live, a, live=True)              # [M, S']
    if support is None:
        return pred, None, None
    # Only the predicted belief's support matters: with ``support`` at least
    # its size, top_k returns every non-zero entry (and some zeros), so the
    # scores are exact at O(M O N support) instead of O(M O N S).
    pred_c, idx = jax.lax.top_k(pred, support)                        # [M, K]
    return pred, idx, pred_c


def action_backup(ctx: BackupInputs, a: Any, shared: tuple | None = None) -> tuple:
    """(pick int32[M, O], value float32[M]): the vector picked for each
    observation and the backed-up vector's value at each belief,
    ``b.R(a) + g sum_o max_n (p_o . alpha_n)`` (= ``b . alpha_a``, since
    ``b . expect_next(f, a) = predict(b, a) . f``), without building
    ``alpha_a``. ``shared``: :func:`predicted` for an action with the same
    transitions."""
    O, support, obs_support = ctx.O, ctx.support, ctx.obs_support
    pred, idx, pred_c = predicted(ctx, a) if shared is None else shared

    def scores_of(oi=None):                                           # [M, k, N]
        """The scores of every vector at each successor ``pred * O[a, :, o]``,
        for all observations (``oi`` None) or those of int32[M, k] ``oi``."""
        if support is None:
            o_t = O[a].T[None] if oi is None else O[a].T[oi]          # [(M,) k, S']
            return jnp.einsum("mos,ns->mon", pred[:, None, :] * o_t, ctx.alphas)
        o_c = O[a][idx]                                               # [M, K, O]
        if oi is not None:
            o_c = jnp.take_along_axis(o_c, oi[:, None, :], axis=2)   # [M, K, k]
        # the successors on the prediction's support only, and the rows of the
        # transposed set there (a row gather is several times faster than the
        # column gather ``alphas[:, idx]`` on XLA:CPU)
        return rows_dot(jnp.swapaxes(o_c, 1, 2) * pred_c[:, None, :], idx, ctx.alphas_t)

    def picks_all(pred, p_obs):
        sc = scores_of()
        return argmax(sc), jnp.sum(jnp.max(sc, axis=2), axis=1)

    def picks_few(pred, p_obs):
        # the other observations (probability zero at b) take row 0, as in
        # the dense backup, and add nothing to the value; only the k
        # successors are scored
        _, oi = jax.lax.top_k(p_obs, obs_support)                     # [M, k]
        sc = scores_of(oi)
        pick = jnp.zeros(p_obs.shape, jnp.int32)
        pick = pick.at[jnp.arange(pick.shape[0])[:, None], oi].set(argmax(sc))
        return pick, jnp.sum(jnp.max(sc, axis=2), axis=1)

    if obs_support is None:
        pick, fut_val = picks_all(pred, None)
    else:
        p_obs = (pred @ O[a] if pred is not None                      # [M, O]
                 else jnp.einsum("mk,mko->mo", pred_c, O[a][idx]))
        few = jnp.all(jnp.sum(p_obs > 0, axis=1) <= obs_support)
        pick, fut_val = jax.lax.cond(few, picks_few, picks_all, pred, p_obs)
    return pick, ctx.r_live[:, a] + ctx.model.discount * fut_val


def best_actions(ctx: BackupInputs, groups: tuple | None) -> tuple[jax.Array, jax.Array]:
    """``(pick int32[M, O], action int32[M])``: each belief's first best action
    (by :func:`action_backup`'s value) and the vectors it picks for each
    observation; all actions (or each group of them) as one batch where
    :func:`vectorise_actions` allows, otherwise a loop over them."""
    model = ctx.model
    M = ctx.b_live.shape[0]
    A = model.num_actions
    acts = jnp.arange(A, dtype=jnp.int32)
    if ctx.obs_support is None and vectorise_actions(model, M, ctx.alphas.shape[0],
                                                     ctx.support, groups):
        # small problems: all actions as one batch (a few large ops instead of a
        # loop of many small ones; the loop's per-op overhead dominates Hallway)
        if groups is None or len(groups) == A:
            # [A, M, O], [A, M]
            pick_all, val_all = jax.vmap(lambda a: action_backup(ctx, a))(acts)
        else:
            picks, vals = [None] * A, [None] * A
            for g in groups:
                shared = predicted(ctx, g[0])
                pg, vg = jax.vmap(lambda a: action_backup(ctx, a, shared))(
                    jnp.asarray(g, jnp.int32))
                for j, a in enumerate(g):
                    picks[a], vals[a] = pg[j], vg[j]
            pick_all, val_all = jnp.stack(picks), jnp.stack(vals)
        new_act = argmax(val_all.T)                                   # first best, as below
        pick = jnp.take_along_axis(pick_all, new_act[None, :, None], axis=0)[0]
        return pick, new_act

    def per_action(shared, carry, a):
        best_pick, best_act, best_val = carry
        pick_a, val = action_backup(ctx, a, shared)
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
        # actions (one loop for all of them: a loop per single action makes
        # the backup slower). The gathered rows ``alphas_t[idx]`` are not
        # shared by a group. Without ``obs_support``, this path is taken where
        # the batched one's gathers would pass 2^24 floats (``M K N > 2^21``
        # with eight actions); from ``M K N = 2^22`` :func:`rows_dot` loops over
        # the support and never forms those rows, and between the two each
        # action gathers its own.
        singles = [g[0] for g in groups if len(g) == 1]
        if singles:
            carry, _ = jax.lax.scan(partial(per_action, None), carry,
                                    jnp.asarray(singles, jnp.int32))
        for g in groups:
            if len(g) > 1:
                carry, _ = jax.lax.scan(partial(per_action, predicted(ctx, g[0])), carry,
                                        jnp.asarray(g, jnp.int32))
    pick, new_act, _ = carry
    return pick, new_act


def best_vectors(model: Any, O: jax.Array, R: jax.Array, term: jax.Array, alphas: jax.Array,
                 pick: jax.Array, new_act: jax.Array, obs_per_state: int | None,
                 obs_lists: tuple | None) -> jax.Array:
    """float32[M, S]: the backed-up vector of each belief's best action
    ``new_act`` int32[M] from the vectors it picks, ``pick`` int32[M, O]:
    ``R[a] + g expect_next(sum_o O[a, :, o] * alphas[pick[o]], a)``, 0 on
    terminal states (``obs_per_state``, ``obs_lists``: as in
    :func:`point_backup`)."""
    M, S = pick.shape[0], alphas.shape[1]
    gamma = model.discount
    # Only the best action's vector is built (A times fewer [M, O, S] gathers and
    # expectations).
    if obs_per_state is None and O.shape[-1] <= UNROLL_OBS:
        # written out term by term, one row gather per observation: as a
        # multiply-and-reduce over O, XLA:CPU hands it to YNNPACK, which is
        # slower here (RockSample_7_8, O = 2: trajectory backups; Hallway, O = 21:
        # sweeps)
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
        ov, oi = observation_lists(model, obs_per_state) if obs_lists is None else obs_lists
        ov, oi = ov[new_act], oi[new_act]                             # [M, S', k]
        vi = jnp.take_along_axis(pick, oi.reshape(M, -1), axis=1).reshape(oi.shape)
        ent = alphas[vi, jnp.arange(S)[None, :, None]]                # [M, S', k]
        fut = ent[..., 0] * ov[..., 0]
        for j in range(1, obs_per_state):       # written out: see SparseTabularPOMDP.expect_next
            fut = fut + ent[..., j] * ov[..., j]
    if hasattr(model, "num_successors"):
        nxt = jax.vmap(lambda f, a: model.expect_next(f[None], a)[0])(fut, new_act)
    else:       # dense rows of T: one expectation per action, masked (no [M, S, S] gather)
        acts = jnp.arange(model.num_actions, dtype=jnp.int32)
        nxt = jnp.sum(jax.vmap(lambda a: model.expect_next(
            jnp.where((new_act == a)[:, None], fut, 0.0), a))(acts), axis=0)
    return jnp.where(term[None], 0.0, R[new_act] + gamma * nxt)      # [M, S]


def observation_lists(model: Any, k: int) -> tuple[jax.Array, jax.Array]:
    """``(probs float32[A, S', k], obs int32[A, S', k])``: the ``k`` likeliest
    observations in every state under every action (all of non-zero probability
    when ``k >= observations_per_state(model)``)."""
    return jax.lax.top_k(jnp.asarray(model.O, jnp.float32), k)


def vectorise_actions(model: Any, M: int, N: int, support: int | None,
                      groups: tuple | None = None, max_elements: int = 1 << 24) -> bool:
    """Whether :func:`point_backup` runs all actions as one batch (or, with
    ``groups``, each group of actions as one batch, sharing its prediction and
    gathered rows): when its largest intermediate (the ``[A, M, O, N]`` scores,
    the ``[A, M, O, S]`` successor beliefs or the ``[A, M, K, N]`` gathered
    rows; with ``groups``, the largest group's scores and successors and one
    group's rows) stays under ``max_elements`` (64 MB of float32). Never with
    ``obs_support``: under ``vmap`` its ``lax.cond`` would run both branches.

    By groups, RockSample_7_8's eight checks (one group) predict and gather
    their rows once instead of eight times a step, which makes its trajectory
    backups faster than a loop over its thirteen actions. Where
    :func:`rows_dot` loops over the support (``M K N`` from
    :data:`LOOP_ELEMENTS`) no rows are gathered and they are not counted: a
    backup of 32 beliefs against 512 vectors then runs batched, faster than
    the loop over actions."""
    A, O, S = model.num_actions, model.num_obs, model.num_states
    K = S if support is None else support
    rows = M * K * N
    if support is not None and rows >= LOOP_ELEMENTS[O > 1]:
        rows = 0                      # :func:`rows_dot` loops: no rows are gathered
    if groups is None or len(groups) == A:
        return A * M * O * max(N, S) <= max_elements and A * rows <= max_elements
    g = max(len(x) for x in groups)
    return g * M * O * max(N, S) <= max_elements and g * rows <= max_elements


#: Observation counts up to which a backup builds its vector term by term.
UNROLL_OBS = 32


def support_values(beliefs: jax.Array, idx: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(float32[M, k], int32[M, k])``: the entries of beliefs float32[M, S] at
    sorted indices idx int32[M, k] that cover their supports, a repeated index's
    entry counted once (0 at its repeats), and ``idx``: what
    ``jax.lax.top_k(beliefs, k)`` gives the scores (each non-zero entry once)."""
    return jnp.where(first_of_runs(idx), jnp.take_along_axis(beliefs, idx, axis=1), 0.0), idx


def first_of_runs(idx: jax.Array) -> jax.Array:
    """bool[M, k]: where each row of sorted indices idx int32[M, k] holds a value
    for the first time (so a state reached twice is counted once)."""
    return jnp.concatenate([jnp.ones(idx.shape[:1] + (1,), bool), idx[:, 1:] != idx[:, :-1]],
                           axis=1)
