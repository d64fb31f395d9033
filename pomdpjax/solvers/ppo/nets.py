"""The recurrent actor-critic network of :mod:`pomdpjax.solvers.ppo`, in plain JAX.

Parameters are a dict pytree of float32 arrays (``H`` hidden units, ``D`` input
features, ``A`` actions)::

    embed:  w [D, H], b [H]                 input layer (ReLU)
    gru:    wi [H, 3H], wh [H, 3H], bi [3H], bh [3H]   gates r, z, n
    actor:  w1 [H, H], b1 [H], w2 [H, A], b2 [A]        logits
    critic: w1 [H, H], b1 [H], w2 [H, 1], b2 [1]        value

The GRU follows the usual gate equations (``r`` and ``z`` sigmoid gates, the
candidate ``n = tanh(x Wi_n + bi_n + r * (h Wh_n + bh_n))``, ``h' = (1 - z) n + z h``).
A step whose ``start`` flag is set begins an episode: its hidden state is reset to
zeros before the cell runs.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["init", "initial_hidden", "step", "unroll", "count_params"]

Params = dict[str, dict[str, jax.Array]]


def _dense(key: jax.Array, n_in: int, n_out: int, scale: float) -> tuple[jax.Array, jax.Array]:
    w = jax.nn.initializers.orthogonal(scale)(key, (n_in, n_out), jnp.float32)
    return w, jnp.zeros((n_out,), jnp.float32)


def init(key: jax.Array, obs_size: int, num_actions: int, hidden: int = 64) -> Params:
    """Fresh parameters (orthogonal weights, zero biases; the policy's last layer
    scaled by 0.01 so the first policy is near uniform).

    Args:
      key: a ``jax.random`` key.
      obs_size: ``D``, the length of the float32 input vector.
      num_actions: ``A``.
      hidden: ``H``, width of the embedding, the GRU and the heads.
    """
    for name, v in (("obs_size", obs_size), ("num_actions", num_actions), ("hidden", hidden)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    k = jax.random.split(key, 7)
    ew, eb = _dense(k[0], obs_size, hidden, np.sqrt(2.0))
    wi, bi = _dense(k[1], hidden, 3 * hidden, 1.0)
    wh, bh = _dense(k[2], hidden, 3 * hidden, 1.0)
    a1, ab1 = _dense(k[3], hidden, hidden, np.sqrt(2.0))
    a2, ab2 = _dense(k[4], hidden, num_actions, 0.01)
    c1, cb1 = _dense(k[5], hidden, hidden, np.sqrt(2.0))
    c2, cb2 = _dense(k[6], hidden, 1, 1.0)
    return {"embed": {"w": ew, "b": eb},
            "gru": {"wi": wi, "wh": wh, "bi": bi, "bh": bh},
            "actor": {"w1": a1, "b1": ab1, "w2": a2, "b2": ab2},
            "critic": {"w1": c1, "b1": cb1, "w2": c2, "b2": cb2}}


def count_params(params: Params) -> int:
    """Total number of scalars in ``params``."""
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(params)))


def initial_hidden(params: Params, batch_shape: tuple[int, ...] = ()) -> jax.Array:
    """float32[*batch_shape, H] zeros: the hidden state at an episode's start."""
    return jnp.zeros((*batch_shape, params["gru"]["bh"].shape[-1] // 3), jnp.float32)


def _gru(p: dict[str, jax.Array], h: jax.Array, x: jax.Array) -> jax.Array:
    gi = x @ p["wi"] + p["bi"]
    gh = h @ p["wh"] + p["bh"]
    ir, iz, in_ = jnp.split(gi, 3, axis=-1)
    hr, hz, hn = jnp.split(gh, 3, axis=-1)
    r = jax.nn.sigmoid(ir + hr)
    z = jax.nn.sigmoid(iz + hz)
    n = jnp.tanh(in_ + r * hn)
    return (1.0 - z) * n + z * h


def _head(p: dict[str, jax.Array], h: jax.Array) -> jax.Array:
    return jnp.tanh(h @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]


def step(params: Params, h: jax.Array, x: jax.Array, start: jax.Array
         ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One step: ``(h', logits, value)``.

    Args:
      params: from :func:`init`.
      h: float32[..., H], the hidden state before this step.
      x: float32[..., D], this step's input features.
      start: bool[...], this step begins an episode (``h`` is replaced by zeros).

    Returns:
      ``h'`` float32[..., H], ``logits`` float32[..., A], ``value`` float32[...].
    """
    h = jnp.where(start[..., None], jnp.zeros_like(h), h)
    e = jax.nn.relu(x @ params["embed"]["w"] + params["embed"]["b"])
    h = _gru(params["gru"], h, e)
    return h, _head(params["actor"], h), _head(params["critic"], h)[..., 0]


def unroll(params: Params, h0: jax.Array, xs: jax.Array, starts: jax.Array
           ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`step` scanned over a leading time axis (one ``lax.scan``).

    Args:
      h0: float32[B, H] hidden state before the first step.
      xs: float32[T, B, D]; starts: bool[T, B] (reset before step ``t``).

    Returns:
      ``h_T`` float32[B, H], ``logits`` float32[T, B, A], ``values`` float32[T, B].
    """
    def body(h: jax.Array, inp: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, Any]:
        h, logits, value = step(params, h, *inp)
        return h, (logits, value)

    h_last, (logits, values) = jax.lax.scan(body, h0, (xs, starts))
    return h_last, logits, values
