"""The sawtooth upper bound (Hauskrecht 2000; HSVI, Smith & Simmons 2004/2005).

An upper bound on ``V*`` that tightens where it is backed up. It holds

- ``corner`` float32[S]: upper values at the point-mass beliefs (here the fast
  informed bound's, ``max_a q[a, s]``), and the FIB vectors ``q`` float32[A, S];
- points ``(b_i, v_i)``: beliefs float32[U, S] with upper values ``v_i``, kept as
  ``delta_i = v_i - corner . b_i <= 0``.

Its value at a belief ``b`` (or any non-negative vector: it is positively
homogeneous, so ``sum_o P(o) V(b^{a,o}) = sum_o V(p_{a,o})`` for the unnormalised
successors ``p_{a,o}``) is::

    V(b) = min( max_a q[a] . b,
                corner . b + min_i min(0, delta_i * min_{s: b_i(s) > 0} b(s) / b_i(s)) )

Each point's term is the value of the linear interpolation between ``b_i`` and the
corners (the "sawtooth"); it is ``0`` unless the support of ``b`` covers that of
``b_i``. Every term is an upper bound on ``V*`` because ``V*`` is convex, the corners
are upper bounds at the vertices and every ``v_i`` is an upper bound at ``b_i``; so is
their minimum. A point's value comes from an upper backup::

    v(b) = max_a R(b, a) + g sum_o V(p_{a,o}),   p_{a,o} = predict(b_live, a) * O[a, :, o]

(``b_live``: ``b`` without its terminal-state mass, which is worth 0), an upper
bound whenever ``V`` is.

Where beliefs are concentrated (a support of at most ``K`` states) the ratios are
computed on each successor's support only, by gathering rows of the transposed
reciprocal table ``inv_t[s, i] = 1 / b_i(s)`` (0 off the support): a point counts
when all of its ``nnz_i`` non-zero entries lie in that support, which is exact.
This is the same gather as the lower bound's sparse scoring and costs about as much.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.pytree import device_array, pytree_dataclass
from pomdpjax.solvers.alpha import masked_reward, terminal_mask

__all__ = ["Sawtooth", "UpperPoints", "point_update", "sawtooth_values",
           "trajectory_update", "upper_q", "with_points"]


@pytree_dataclass
class Sawtooth:
    """A sawtooth upper bound (see the module doc).

    Attributes:
      corner: float32[S] upper values at the point masses.
      q: float32[A, S] vectors whose maximum is also an upper bound (FIB).
      inv_t: float32[S, U] ``1 / b_i(s)`` on each point's support, 0 elsewhere,
        one column per point (padding columns: any finite values, with ``delta``
        0); transposed so that sparse scoring gathers its rows.
      delta: float32[U] ``v_i - corner . b_i`` (<= 0; 0 on padding rows).
      nnz: int32[U] the number of non-zero entries of each ``b_i``.
    """

    corner: jax.Array
    q: jax.Array
    inv_t: jax.Array
    delta: jax.Array
    nnz: jax.Array

    @property
    def num_points(self) -> int:
        return self.delta.shape[0]


def with_points(q: Any, points: np.ndarray, values: np.ndarray, capacity: int,
                corner: np.ndarray | None = None) -> Sawtooth:
    """A :class:`Sawtooth` over FIB vectors ``q`` float32[A, S] and points
    float32[n, S] (normalised beliefs) with upper values float32[n], padded to
    ``capacity >= n`` rows (host-side construction, no compilation). ``corner``:
    upper values at the point masses (default ``max_a q[a]``; any smaller upper
    bounds, e.g. from backups at the point masses)."""
    q = np.asarray(q, np.float32)
    corner = np.max(q, axis=0) if corner is None else np.asarray(corner, np.float32)
    points = np.asarray(points, np.float32)
    n, S = points.shape
    if capacity < n:
        raise ValueError(f"capacity {capacity} is below the {n} points")
    inv = np.zeros((capacity, S), np.float32)
    pos = points > 0
    inv[:n][pos] = 1.0 / points[pos]
    inv[n:, :] = 1.0                       # finite padding; its delta is 0
    delta = np.zeros((capacity,), np.float32)
    delta[:n] = np.minimum(np.asarray(values, np.float64) - points.astype(np.float64) @ corner, 0.0)
    nnz = np.zeros((capacity,), np.int32)
    nnz[:n] = pos.sum(axis=1)
    nnz[n:] = S
    return Sawtooth(device_array(corner, np.float32), device_array(q, np.float32),
                    device_array(np.ascontiguousarray(inv.T), np.float32),
                    device_array(delta, np.float32), device_array(nnz, np.int32))


def sawtooth_values(bound: Sawtooth, p: jax.Array, idx: jax.Array | None = None,
                    k: int | None = None) -> jax.Array:
    """float32[M, J]: the bound at non-negative vectors p float32[M, J, S].

    Args:
      bound: the bound.
      p: float32[M, J, S], e.g. the ``J`` unnormalised successors of ``M`` beliefs
        (the bound is positively homogeneous).
      idx: int32[M, K] indices that contain the support of every ``p[m, j]``
        (ratios on those entries only, ``O(M J U K)``; exact).
      k: without ``idx``, the ratios use each ``p[m, j]``'s ``k`` largest entries
        (``O(M J U k)``). Always a valid upper bound: a point whose support lies
        in those entries gets its exact ratio, any other point is skipped (its
        ratio is taken as 0, which only loosens the bound where ``p`` has more
        than ``k`` non-zero entries). ``idx`` and ``k`` both ``None``: dense
        ratios, ``O(M J U S)``.
    """
    fib = jnp.max(jnp.einsum("mjs,as->mja", p, bound.q), axis=-1)    # [M, J]
    lin = p @ bound.corner                                            # [M, J]
    if idx is None and k is None:
        inv = bound.inv_t.T                                           # [U, S]
        r = jnp.min(jnp.where(inv[None, None] > 0, p[:, :, None, :] * inv[None, None],
                              jnp.inf), axis=-1)                      # [M, J, U]
        # a padding row has delta 0; its finite ratio then contributes 0
    else:
        if idx is not None:
            rows = bound.inv_t[idx][:, None]                          # [M, 1, K, U]
            pc = jnp.take_along_axis(p, idx[:, None, :], axis=2)      # [M, J, K]
        else:
            pc, ik = jax.lax.top_k(p, k)                              # [M, J, k]
            rows = bound.inv_t[ik]                                    # [M, J, k, U]
        pos = rows > 0
        r = jnp.min(jnp.where(pos, pc[..., None] * rows, jnp.inf), axis=2)   # [M, J, U]
        covered = jnp.sum(pos, axis=2, dtype=jnp.int32)               # [M, 1 or J, U]
        r = jnp.where(covered == bound.nnz, r, 0.0)
    saw = lin + jnp.minimum(jnp.min(r * bound.delta, axis=-1), 0.0)
    return jnp.minimum(fib, saw)


def upper_q(model: Any, bound: Sawtooth, beliefs: jax.Array, support: int | None = None,
            sequential: bool = False, k: int | None = None) -> jax.Array:
    """float32[M, A]: upper Q-values ``R(b, a) + g sum_o V(p_{a,o})`` at beliefs
    float32[M, S] (``support`` as in the lower-bound backup: a static size at least
    the support of every prediction, or ``None``). ``sequential``: loop over the
    actions (``lax.map``) instead of batching them (less memory on large models)."""
    O = jnp.asarray(model.O, jnp.float32)                             # [A, S', O]
    R = masked_reward(model)                                          # [A, S]
    live = jnp.where(terminal_mask(model)[None], 0.0, beliefs)

    def per_action(a):
        pred = jax.vmap(lambda b: model.predict(b, a))(live)          # [M, S']
        po = pred[:, None, :] * O[a].T[None]                          # [M, O, S']
        idx = None if support is None else jax.lax.top_k(pred, support)[1]
        fut = jnp.sum(sawtooth_values(bound, po, idx, k), axis=1)     # [M]
        return beliefs @ R[a] + model.discount * fut

    acts = jnp.arange(model.num_actions, dtype=jnp.int32)
    q = jax.lax.map(per_action, acts) if sequential else jax.vmap(per_action)(acts)
    return q.T


def _support_idx(p: jax.Array, support: int | None) -> jax.Array | None:
    return None if support is None else jax.lax.top_k(p, support)[1]


def point_update(model: Any, bound: Sawtooth, beliefs: jax.Array, support: int | None = None,
                 sequential: bool = False, k: int | None = None) -> tuple[jax.Array, jax.Array]:
    """Upper backups at beliefs float32[M, S] (normalised).

    Returns ``(backed float32[M], current float32[M])``: the backed-up value
    ``max_a`` of :func:`upper_q` and the bound's current value at each belief
    (``support``: a static size at least every belief's and every prediction's
    support, or ``None``)."""
    q = upper_q(model, bound, beliefs, support, sequential, k)
    cur = sawtooth_values(bound, beliefs[:, None, :], _support_idx(beliefs, support), k)[:, 0]
    return jnp.max(q, axis=1), cur


def trajectory_update(model: Any, bound: Sawtooth, traj_b: jax.Array, traj_ok: jax.Array,
                      support: int | None = None, window: int = 4,
                      sequential: bool = False, k: int | None = None,
                      tail: jax.Array | None = None, tail_support: int | None = None,
                      tail_k: int | None = None):
    """Upper backups along trajectories, from the last step to the first.

    Each step is backed up against the bound plus the points made at the
    ``window`` steps backed up just before it (as the lower bound's trajectory
    backup does), so one pass carries the upper value back along a trajectory.

    Args:
      bound: the bound (its padding rows have ``delta`` 0).
      traj_b: float32[H, K, S] normalised beliefs (step-major); traj_ok: bool[H, K].
      support, sequential: as in :func:`point_update`.

      tail: optional float32[T, S] beliefs (``b0``, the point masses) backed up
        after the pass, against the bound and the points of the pass's last
        ``window`` steps (the trajectories' first steps, which are ``b0``'s
        successors); ``tail_support``, ``tail_k``: their ``support`` and ``k``.
        One program for the whole round: each compilation is costly.

    Returns:
      ``(values float32[H, K], improved bool[H, K])``: the backed-up value at each
      belief and whether it lowers the bound there (new points for the caller);
      with ``tail``, also ``(tail_values float32[T], tail_current float32[T])``
      as :func:`point_update` returns them.
    """
    H, K, S = traj_b.shape
    U = bound.num_points
    W = max(1, min(int(window), H))
    pad = lambda x, v: jnp.concatenate([x, jnp.full((W * K,) + x.shape[1:], v, x.dtype)])
    work = Sawtooth(bound.corner, bound.q,
                    jnp.concatenate([bound.inv_t, jnp.ones((S, W * K), jnp.float32)], axis=1),
                    pad(bound.delta, 0.0), pad(bound.nnz, S))

    def step(i, c):
        work, vals, imp = c
        d = H - 1 - i
        b = traj_b[d]
        v, cur = point_update(model, work, b, support, sequential, k)
        use = traj_ok[d] & (v < cur - 1e-6 * jnp.maximum(jnp.abs(cur), 1.0))
        pos = b > 0
        inv = jnp.where(pos, 1.0 / jnp.where(pos, b, 1.0), 0.0)
        inv = jnp.where(use[:, None], inv, 1.0)
        delta = jnp.where(use, jnp.minimum(v - b @ work.corner, 0.0), 0.0)
        nnz = jnp.where(use, jnp.sum(pos, axis=1, dtype=jnp.int32), S)
        slot = U + (i % W) * K
        work = Sawtooth(work.corner, work.q,
                        jax.lax.dynamic_update_slice(work.inv_t, inv.T, (0, slot)),
                        jax.lax.dynamic_update_slice(work.delta, delta, (slot,)),
                        jax.lax.dynamic_update_slice(work.nnz, nnz, (slot,)))
        return work, vals.at[d].set(v), imp.at[d].set(use)

    def body(i, c):
        return jax.lax.cond(jnp.any(traj_ok[H - 1 - i]), step, lambda i, c: c, i, c)

    init = (work, jnp.zeros((H, K), jnp.float32), jnp.zeros((H, K), bool))
    work, vals, imp = jax.lax.fori_loop(0, H, body, init)
    if tail is None:
        return vals, imp
    tv, tc = point_update(model, work, tail, tail_support, sequential, tail_k)
    return vals, imp, tv, tc


class UpperPoints:
    """Host-side store of a sawtooth bound's points (one per distinct belief, its
    smallest value kept) and corner values; :meth:`bound` packs them into a
    :class:`Sawtooth` whose capacity doubles from ``min_capacity`` (a handful of
    shapes, so of compilations, per run)."""

    def __init__(self, q: Any, min_capacity: int = 256):
        self.q = np.asarray(q, np.float32)
        self.corner = np.max(self.q, axis=0)
        self.min_capacity = int(min_capacity)
        self._rows: list[np.ndarray] = []
        self._vals: list[float] = []
        self._index: dict[bytes, int] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, beliefs: np.ndarray, values: np.ndarray) -> None:
        """Add points float32[n, S] (normalised) with upper values float32[n]."""
        # keyed by the exact float32 row: merging merely close beliefs would give
        # one belief another's value, which need not bound it
        r = np.ascontiguousarray(beliefs, np.float32) + np.float32(0.0)
        for key, row, v in zip((x.tobytes() for x in r), r, values):
            i = self._index.get(key)
            if i is None:
                self._index[key] = len(self._rows)
                self._rows.append(np.asarray(row, np.float32))
                self._vals.append(float(v))
            else:
                self._vals[i] = min(self._vals[i], float(v))

    def lower_corners(self, values: np.ndarray) -> None:
        """Take ``min(corner, values)`` (upper backups at the point masses)."""
        self.corner = np.minimum(self.corner, np.asarray(values, np.float32))

    def bound(self) -> Sawtooth:
        n = len(self._rows)
        cap = max(self.min_capacity, 1 << max(0, n - 1).bit_length())
        S = self.q.shape[1]
        pts = np.stack(self._rows) if n else np.zeros((0, S), np.float32)
        return with_points(self.q, pts, np.asarray(self._vals, np.float32), cap, self.corner)
