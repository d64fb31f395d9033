"""Unweighted particle beliefs with rejection updates (as in POMCP)."""
from __future__ import annotations

from typing import Any, Callable

import chex
import jax
import jax.numpy as jnp

from pomdpjax.beliefs.base import Belief
from pomdpjax.models.protocol import cast_action, check_model_action, check_observation
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["Particles"]

Reinvigorate = Callable[[jax.Array, Any, jax.Array, Any], Any]


def _take(tree: Any, idx: jax.Array) -> Any:
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


@pytree_dataclass
class Particles(Belief):
    """A fixed-size set of ``N`` equally weighted states.

    The update is rejection sampling through the blackbox ``model.step``: in each
    round, ``N`` particles are drawn (with replacement) from the current set and
    stepped with the real action; those whose ``obs_key`` equals the real
    observation's are kept. Rounds repeat until ``N`` are kept or ``max_rounds``
    rounds have run. Missing slots are then filled from the survivors, passed
    through ``reinvigorate(key, state, action, observation) -> state`` when given
    (POMCP's domain-specific particle reinvigoration); their count is reported in
    ``num_invented``. When no proposal matched at all the set falls back to the
    propagated (unconditioned) proposals and ``num_invented == N`` says so.

    Attributes:
      states: pytree of particle states, leading axis ``N``.
      num_invented: int32 scalar, slots filled without a matching proposal in the
        last update (0 .. N).
      max_rounds: static int, proposal rounds of ``N`` per update.
      reinvigorate: static optional function (see above).
    """

    states: Any
    num_invented: jax.Array
    max_rounds: int = static_field(default=8)
    reinvigorate: Reinvigorate | None = static_field(default=None)

    @property
    def num_particles(self) -> int:
        return jax.tree_util.tree_leaves(self.states)[0].shape[0]

    @classmethod
    def from_states(cls, states: Any, max_rounds: int = 8,
                    reinvigorate: Reinvigorate | None = None) -> "Particles":
        """Wrap a stacked pytree of states (leading axis N)."""
        leaves = jax.tree_util.tree_leaves(states)
        if not leaves or jnp.ndim(leaves[0]) < 1:
            raise ValueError("states must be a pytree with a leading particle axis")
        n = leaves[0].shape[0]
        for leaf in leaves:
            if leaf.shape[0] != n:
                raise ValueError(f"every leaf of states needs leading axis {n}, got shape {leaf.shape}")
        if max_rounds <= 0:
            raise ValueError(f"max_rounds must be positive, got {max_rounds}")
        return cls(states, jnp.zeros((), jnp.int32), max_rounds, reinvigorate)

    @classmethod
    def from_model(cls, key: jax.Array, model: Any, num_particles: int, **kwargs) -> "Particles":
        """``num_particles`` draws from ``model.init_state``."""
        if num_particles <= 0:
            raise ValueError(f"num_particles must be positive, got {num_particles}")
        states = jax.vmap(model.init_state)(jax.random.split(key, num_particles))
        return cls.from_states(states, **kwargs)

    def sample(self, key: jax.Array) -> Any:
        return _take(self.states, jax.random.randint(key, (), 0, self.num_particles))

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "Particles":
        """Rejection update (see the class docstring). Concrete actions and
        observations are range-checked against the model's specs; the action is
        cast to the action spec's dtype."""
        check_model_action(model, action)
        check_observation(observation, model)
        n = self.num_particles
        target = model.obs_key(observation)
        action = cast_action(model, action)

        def propose(k):
            k_idx, k_step = jax.random.split(k)
            src = _take(self.states, jax.random.randint(k_idx, (n,), 0, n))
            out = jax.vmap(model.step, in_axes=(0, 0, None))(jax.random.split(k_step, n), src, action)
            keys = jax.vmap(model.obs_key)(out.observation)           # [n] or [n, W]
            match = jnp.all(keys.reshape(n, -1) == jnp.reshape(target, (-1,)), axis=-1)
            return out.next_state, match

        def cond(c):
            _, _, count, r, _ = c
            return (count < n) & (r < self.max_rounds)

        def body(c):
            k, buf, count, r, _ = c
            k, k_round = jax.random.split(k)
            nxt, match = propose(k_round)
            pos = count + jnp.cumsum(match) - 1
            dest = jnp.where(match & (pos < n), pos, n)  # n = dropped
            buf = jax.tree_util.tree_map(lambda b, x: b.at[dest].set(x, mode="drop"), buf, nxt)
            count = jnp.minimum(count + match.sum(), n)
            return k, buf, count, r + 1, nxt

        k_loop, k_fill, k_inv = jax.random.split(key, 3)
        init = (k_loop, self.states, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32), self.states)
        _, buf, count, _, last = jax.lax.while_loop(cond, body, init)

        # Fill the slots no proposal matched: copies of the survivors, or of the
        # unconditioned proposals when nothing matched; then reinvigorate them.
        slot = jnp.arange(n)
        any_kept = count > 0
        idx = jnp.where(any_kept, jax.random.randint(k_fill, (n,), 0, jnp.maximum(count, 1)), slot)
        pool = jax.tree_util.tree_map(lambda b, l: jnp.where(any_kept, b, l), buf, last)
        fill = _take(pool, idx)
        if self.reinvigorate is not None:
            fill = jax.vmap(self.reinvigorate, in_axes=(0, 0, None, None))(
                jax.random.split(k_inv, n), fill, action, observation)
        keep = slot < count

        def pick(b, f):
            return jnp.where(keep.reshape((n,) + (1,) * (b.ndim - 1)), b, f)

        states = jax.tree_util.tree_map(pick, buf, fill)
        chex.assert_trees_all_equal_shapes(states, self.states)
        return Particles(states, (n - count).astype(jnp.int32), self.max_rounds, self.reinvigorate)
