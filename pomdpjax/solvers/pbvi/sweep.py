"""PBVI's sweeps: the Perseus sweep over the whole belief set (one device loop)
and the trajectory backup (HSVI-style, last step first), with the host side of
their outputs."""
from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.solvers.pbvi.kernels import (observation_lists, point_backup, rows_dot,
                                           support_values)


#: Rows per block of the sweep's value computations (the belief buffer is padded
#: to a multiple of it).
ROWS = 64


def sweep_rows(M: int, N: int, batch: int, mixed: bool) -> int:
    """Rows of :func:`perseus_sweep`'s output for ``M`` beliefs, ``N`` vectors,
    batches of ``batch`` and (``mixed``) wide beliefs among narrow ones.

    One per belief (``M``) at most, but no more than twice the input set's rows
    or eight batches, whichever is more (shapes the caller already has, so no
    new compilation), plus one batch (two with ``mixed``: a batch of narrow
    beliefs may end part-full before the wide ones): a sweep writes one batch
    per step, and a step's vectors cover far more beliefs than its batch, so a
    sweep's new set seldom outgrows its input (on Tiger, the Hallways and
    TagAvoid it stays below the input's rows; RockSample_7_8's first sweep,
    from 64 vectors, exceeds them, within twice). Sized ``M + batch``, the
    output would be zeroed and copied out whole in every sweep (1,632 x 12,800
    floats on RockSample_7_8), a visible share of RockSample_7_8's and
    TagAvoid's sweep time. A sweep that fills its buffer stops with beliefs pending (``complete``
    False) and the caller keeps the old set as well (:func:`sweep_set`)."""
    return min(M, max(2 * N, 8 * batch)) + (2 * batch if mixed else batch)


@partial(jax.jit, static_argnames=("batch", "support", "obs_support", "groups", "obs_per_state",
                                   "wide_batch", "pending_only"), donate_argnames=("out",))
def perseus_sweep(model, key, beliefs, valid, alphas, actions, batch: int,
                  support: int | None = None, obs_support: int | None = None,
                  groups: tuple | None = None,
                  obs_per_state: int | None = None, wide: jax.Array | None = None,
                  wide_idx: jax.Array | None = None, belief_support: tuple | None = None,
                  wide_batch: int | None = None, pending_only: bool = True,
                  always: jax.Array | None = None, out: tuple | None = None):
    """One Perseus sweep, entirely on device (one ``lax.while_loop``).

    (Long for its docstring, the reference of its settings; the body is one
    loop, its batches in :func:`batch_backup` and its scoring in
    :func:`belief_values`.)

    Repeatedly picks ``batch`` beliefs at random among those whose value has not
    yet reached its value under ``alphas`` (and those flagged in ``always`` that
    have not been backed up yet), backs them up against ``alphas`` (the old
    set), keeps the new vector when it is at least as good at its belief and the
    old best vector otherwise, and marks every belief that the new vectors cover.

    Args:
      beliefs: float32[M, S]; valid: bool[M] (padding rows False).
      alphas: float32[N, S]; actions: int32[N] (padding rows are copies).
      support, obs_support, groups, obs_per_state: as in :func:`point_backup`;
        with ``support``, the beliefs flagged in ``wide`` are exempt from it.
      wide: ``None``, or bool[M]: beliefs wider than ``support`` (themselves or
        a prediction; see :func:`widths_of`). They are drawn after the others,
        in batches of their own of ``wide_batch`` rows (static, at most ``batch``;
        default ``batch``), backed up densely (``lax.cond``), and their values are
        computed densely at the rows ``wide_idx`` int32[W] (every wide row, padded
        with any row: a dense value is right for every row). Why a batch of their
        own: TagAvoid has two wide beliefs (``b0`` among them) in thousands, and
        the dense backup of a whole batch of 32 rows (``[32 * 30, 870] x [870,
        512]`` per action) would be the largest single cost of its sweeps.
      belief_support: with ``support``, ``jax.lax.top_k(beliefs, support)``
        (:func:`support_buffer` keeps it up to date as rows are added); computed
        when ``None``, at the cost of a top_k of the whole buffer per sweep
        (1,600 x 12,800 entries on RockSample_7_8) or of each batch's rows.
      pending_only: after each batch, score its vectors at the beliefs still
        pending only (default; a covered or backed-up belief stays so, so the
        sweep is the same), gathered in blocks of ``ROWS``, rather than at
        every valid belief. This speeds up sweeps over thousands of beliefs
        in few batches, as TagAvoid's; RockSample_7_8's and Hallway's, whose
        costs are their backups, are unchanged.
      always: ``None``, or bool[M]: beliefs backed up in every sweep, covered
        or not (the solver flags ``b0`` and the wide beliefs). In plain
        Perseus a belief covered by an old vector, which some other belief
        keeps, is never backed up again while that lasts; the wide ones, drawn
        last, are always covered by then. Without ``always``, TagAvoid's lower
        bound at ``b0``, with the corner beliefs (:func:`initial_beliefs`), can
        stay unchanged for many sweeps while one backup of ``b0`` against the
        vectors built by then would raise it well above.
      out: ``None``, or ``(float32[C, S], int32[C])`` (``C`` as below,
        :func:`sweep_rows`), buffers the new set is written into, donated: the
        caller passes the last sweep's outputs back, so no rows are zeroed or
        allocated (rows past ``count`` keep what they held). On RockSample_7_8's
        1,056 x 12,800 output, zeroing it and the loop's copy of it would be a
        sizeable share of each sweep.

    Returns:
      ``(new_alphas float32[C, S], new_actions int32[C], count, complete)``,
      ``C = min(M, max(2 N, 8 batch)) + batch`` (``+ 2 batch`` with ``wide``:
      a batch of narrow beliefs may end part-full before the wide ones): the first
      ``count`` rows are the new set. With ``complete`` (bool) True every valid
      belief's value under it is at least its value under ``alphas``; False
      when the buffer filled first (:func:`sweep_set` then adds the old set).
    """
    M, S = beliefs.shape
    mixed = support is not None and wide is not None
    wb = int(batch) if wide_batch is None else max(1, min(int(wide_batch), int(batch)))
    lists = None if obs_per_state is None else observation_lists(model, obs_per_state)
    alphas_t, bv, bi = None, None, None
    if support is not None:
        # sparse beliefs: each one's support (at most ``support`` entries), kept
        # by the caller from sweep to sweep; values then cost O(M support N)
        # instead of O(M S N)
        alphas_t = alphas.T                                           # [S, N]
        bv, bi = (jax.lax.top_k(beliefs, support) if belief_support is None
                  else belief_support)                                # [M, K]
    values_of = belief_values(beliefs, valid, bv, bi, wide_idx, pending_only)
    v_old = values_of(alphas.T if alphas_t is None else alphas_t)
    cap = sweep_rows(M, alphas.shape[0], batch, mixed)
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
        backup = partial(point_backup, model, alphas=alphas, actions=actions,
                         obs_support=obs_support, groups=groups, obs_per_state=obs_per_state,
                         obs_lists=lists)
        idx, picked, al, ac, val, ob = batch_backup(
            backup, beliefs, u, pending, None if not mixed else wide, batch, wb, support,
            alphas_t, bv, bi)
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


def batch_backup(backup: Any, beliefs: jax.Array, u: jax.Array, pending: jax.Array,
                 wide: jax.Array | None, batch: int, wb: int, support: int | None,
                 alphas_t: jax.Array | None, bv: jax.Array | None,
                 bi: jax.Array | None) -> tuple:
    """One batch of :func:`perseus_sweep`: the ``batch`` pending beliefs of
    smallest ``u`` float32[M] (uniforms), backed up by ``backup``
    (:func:`~pomdpjax.solvers.pbvi.kernels.point_backup` with the set and the
    static sizes bound). With ``wide`` bool[M], the narrow beliefs first (on
    ``support``, with their supports ``bv, bi``); once none is pending, the wide
    ones, ``wb`` rows backed up densely (the batch's other rows are not picked:
    they repeat the first row's results). Returns ``(rows int32[batch], picked
    bool[batch], vectors, actions, values, old best)``."""
    def sparse(pend):
        prio = jnp.where(pend, u, 3.0)
        _, idx = jax.lax.top_k(-prio, batch)                          # [batch]
        sub = None if support is None else (bv[idx], bi[idx])
        out = backup(beliefs[idx], support=support, alphas_t=alphas_t, belief_support=sub)
        return (idx, pend[idx]) + out[:4]

    if wide is None:
        return sparse(pending)

    def dense(pend):
        prio = jnp.where(pend, u, 3.0)
        _, idx = jax.lax.top_k(-prio, batch)                          # distinct rows
        out = backup(beliefs[idx[:wb]], support=None, alphas_t=None)
        fill = lambda x: jnp.concatenate(
            [x[:wb], jnp.broadcast_to(x[:1], (batch - wb,) + x.shape[1:])])
        picked = pend[idx] & (jnp.arange(batch) < wb)
        return (idx, picked) + tuple(fill(x) for x in out[:4])

    narrow = pending & ~wide
    return jax.lax.cond(jnp.any(narrow), lambda: sparse(narrow), lambda: dense(pending))


def belief_values(beliefs: jax.Array, valid: jax.Array, bv: jax.Array | None,
                  bi: jax.Array | None, wide_idx: jax.Array | None,
                  pending_only: bool) -> Any:
    """:func:`perseus_sweep`'s scoring of its belief set float32[M, S] (valid
    rows bool[M]; supports ``bv, bi`` float32/int32[M, K], or None: dense; the
    wide rows ``wide_idx`` scored densely): a function ``values_of(vecs_t,
    rows=None)`` -> float32[M], each valid belief's best value over the vectors
    ``vecs_t`` float32[S, n] (-inf on the padding rows). With ``rows`` bool[M]
    (and ``pending_only``), only the flagged rows are scored (others -inf; a few
    others may get their exact value): they are gathered in blocks, as many as
    they fill. Values are computed for the valid rows only, in blocks of
    :data:`ROWS` (the buffer keeps its final size all run, so early sweeps are
    mostly padding: TagAvoid's last sweep holds 4,203 beliefs in 8,192 rows)."""
    M = beliefs.shape[0]
    support = None if bv is None else bv.shape[1]
    blk = ROWS if M % ROWS == 0 else M
    n_blocks = (jnp.sum(valid.astype(jnp.int32)) + blk - 1) // blk

    rows_of = lambda x, lo: jax.lax.dynamic_slice_in_dim(x, lo, blk)
    if support is None:
        def block_max(lo, vecs_t):                                    # [blk]
            return jnp.max(rows_of(beliefs, lo) @ vecs_t, axis=1)

        def rows_max(r, vecs_t):                                      # [blk]
            return jnp.max(beliefs[r] @ vecs_t, axis=1)
    else:
        def block_max(lo, vecs_t):
            return jnp.max(rows_dot(rows_of(bv, lo), rows_of(bi, lo), vecs_t), axis=1)

        def rows_max(r, vecs_t):
            return jnp.max(rows_dot(bv[r], bi[r], vecs_t), axis=1)

    def values_of(vecs_t, rows=None):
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

    return values_of


def host_rows(x: jax.Array, n: int) -> np.ndarray:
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


def sweep_set(buf_a: jax.Array, buf_u: jax.Array, count: Any, complete: Any,
              alphas: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The new set from :func:`perseus_sweep`'s outputs, on the host: its
    first ``count`` rows, followed by the old set ``alphas`` float32[N, S],
    ``actions`` int32[N] when the sweep stopped with beliefs pending (its
    buffer full), so that no belief's value falls. Sliced on the host: slicing
    the device array compiles a program per count. The rows are copied
    (:func:`host_rows`), so the buffers can be donated to the next sweep."""
    count = int(count)
    new_a, new_u = host_rows(buf_a, count), host_rows(buf_u, count)
    if not bool(complete):
        new_a = np.concatenate([new_a, np.asarray(alphas, np.float32)])
        new_u = np.concatenate([new_u, np.asarray(actions, np.int32)])
    return new_a, new_u


@partial(jax.jit, static_argnames=("support", "window", "obs_support", "groups", "obs_per_state"),
         donate_argnames=("out",))
def trajectory_backup(model, traj_b, traj_ok, alphas, actions, support: int | None = None,
                      window: int = 4, obs_support: int | None = None,
                      groups: tuple | None = None, obs_per_state: int | None = None,
                      wide: jax.Array | None = None, traj_support: jax.Array | None = None,
                      root: jax.Array | None = None, out: tuple | None = None,
                      alphas_t: jax.Array | None = None):
    """Back up trajectory beliefs from the last step to the first (HSVI-style).

    (Long for its docstring, the reference of its settings; the body is the
    working set's set-up and one loop over the steps.)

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
      support, obs_support, groups, obs_per_state: as in :func:`point_backup`.
      wide: ``None``, or bool[H, K]: beliefs wider than ``support``, left out
        (their scores would not be exact; the sweeps back them up densely). A
        dense branch for them, as in the sweep, would add compilation for a few
        beliefs in a thousand on TagAvoid.
      traj_support: ``None``, or int32[H, K, support], sorted indices covering each
        belief's support (repeats allowed), as :func:`simulate_beliefs` tracks
        them for one-successor models: they replace the backup's ``top_k`` of
        every step's beliefs (RockSample_7_8: 8 x 12,800 entries a step).
      root: ``None``, or float32[S], the trajectories' first belief (``b0``,
        within ``support``): backed up last, as one more step, against the set
        and the first steps' new vectors, so that the value at ``b0`` rises
        with this pass rather than with the next sweep's backup of it.
      out: ``None``, or ``(float32[H' K, S], int32[H' K])`` buffers (the last
        call's outputs) the vectors are written into, donated: every row is
        written, so nothing of what they held remains. Fresh output buffers,
        like a copy of ``traj_b`` with the root put in front of it, would be
        a visible share of each call on RockSample_7_8 (most of it the first
        touch of new memory).
      alphas_t: ``None``, or ``alphas.T`` (float32[S, C]) when the caller
        holds it (the expansion's simulation takes the same set): with
        ``support``, the transposed working set is copied from it instead of
        transposing the whole working set again.

    Returns:
      ``(float32[H' K, S], int32[H' K])``, ``H' = H`` (``H + 1`` with
      ``root``): the new vectors, step by step from the last, the root's in
      the first of the last ``K`` rows (rows that did not improve their belief
      are copies of row 0 of the set). The set itself is not returned: the
      caller holds it, and joining the two here would copy the set (256 x
      12,800 on RockSample_7_8) into a new buffer and back to the host in
      every expansion.
    """
    H, K, S = traj_b.shape
    C = alphas.shape[0]
    W = max(1, min(int(window), H))
    lists = None if obs_per_state is None else observation_lists(model, obs_per_state)
    ok = traj_ok if (support is None or wide is None) else traj_ok & ~wide
    if root is not None:
        # the root as step -1: its row first, the step's other rows unused (the
        # step's beliefs are selected in the loop: putting them in front of
        # ``traj_b`` would copy it whole)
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
    # than transposing the working set at every step (costly on RockSample)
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
        bsup = None if traj_support is None else support_values(
            bel, step_of(traj_support, None if root is None else root_sup, d))
        al, ac, val, _, old_v = point_backup(model, bel, work, worku, support,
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
            # end of that step, XLA:CPU fuses the transposed write with a second,
            # transposed computation of the vectors (a sizeable share of each step on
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
