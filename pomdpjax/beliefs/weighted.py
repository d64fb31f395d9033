"""Weighted particle beliefs (sequential importance resampling, log space)."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.beliefs.base import Belief
from pomdpjax.beliefs.particles import _take
from pomdpjax.models.protocol import check_model_action, check_observation
from pomdpjax.pytree import pytree_dataclass, static_field

__all__ = ["WeightedParticles", "systematic_resample"]


def systematic_resample(key: jax.Array, log_weights: jax.Array) -> jax.Array:
    """int32[N] ancestor indices by systematic resampling of normalised log weights."""
    n = log_weights.shape[0]
    u = (jax.random.uniform(key) + jnp.arange(n)) / n
    cdf = jnp.cumsum(jnp.exp(log_weights))
    return jnp.clip(jnp.searchsorted(cdf, u), 0, n - 1).astype(jnp.int32)


@pytree_dataclass
class WeightedParticles(Belief):
    """``N`` particles with log weights (bootstrap filter).

    Update: each particle moves by ``model.transition``, its log weight gains
    ``model.obs_log_prob(o, s', a)``; weights are normalised in log space; when the
    effective sample size ``1 / Σ w²`` falls below ``resample_threshold * N`` the set
    is resampled systematically and the weights reset to uniform.

    Attributes:
      states: pytree, leading axis ``N``.
      log_weights: float32[N], normalised (``logsumexp == 0``).
      ess: float32 scalar, effective sample size after the last reweighting.
      log_evidence: float32 scalar, ``log p(o | b, a)`` estimate of the last update
        (``-inf`` when every particle gave the observation zero likelihood; the
        weights are then reset to uniform over the moved particles, not NaN).
      resample_threshold: static float in [0, 1].
    """

    states: Any
    log_weights: jax.Array
    ess: jax.Array
    log_evidence: jax.Array
    resample_threshold: float = static_field(default=0.5)

    @property
    def num_particles(self) -> int:
        return self.log_weights.shape[0]

    @classmethod
    def from_states(cls, states: Any, log_weights: Any = None,
                    resample_threshold: float = 0.5) -> "WeightedParticles":
        n = jax.tree_util.tree_leaves(states)[0].shape[0]
        if log_weights is None:
            log_weights = jnp.full((n,), -jnp.log(n), jnp.float32)
        log_weights = jnp.asarray(log_weights, jnp.float32)
        if log_weights.shape != (n,):
            raise ValueError(f"log_weights must have shape [N={n}], got {log_weights.shape}")
        if not 0.0 <= resample_threshold <= 1.0:
            raise ValueError(f"resample_threshold must be in [0, 1], got {resample_threshold}")
        log_weights = log_weights - jax.nn.logsumexp(log_weights)
        ess = 1.0 / jnp.sum(jnp.exp(2 * log_weights))
        return cls(states, log_weights, ess, jnp.zeros((), jnp.float32), resample_threshold)

    @classmethod
    def from_model(cls, key: jax.Array, model: Any, num_particles: int, **kw) -> "WeightedParticles":
        if num_particles <= 0:
            raise ValueError(f"num_particles must be positive, got {num_particles}")
        return cls.from_states(jax.vmap(model.init_state)(jax.random.split(key, num_particles)), **kw)

    def sample(self, key: jax.Array) -> Any:
        return _take(self.states, jax.random.categorical(key, self.log_weights))

    def mean(self, fn=lambda s: s) -> jax.Array:
        vals = jax.vmap(fn)(self.states).astype(jnp.float32)
        return jnp.tensordot(jnp.exp(self.log_weights), vals, axes=(0, 0))

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "WeightedParticles":
        """Bootstrap-filter update (see the class docstring). Concrete actions and
        observations are range-checked against the model's specs."""
        check_model_action(model, action)
        check_observation(observation, model)
        n = self.num_particles
        k_move, k_res = jax.random.split(key)
        moved = jax.vmap(model.transition, in_axes=(0, 0, None))(
            jax.random.split(k_move, n), self.states, action)
        log_lik = jax.vmap(model.obs_log_prob, in_axes=(None, 0, None))(observation, moved, action)
        lw = self.log_weights + log_lik
        log_z = jax.nn.logsumexp(lw)
        ok = jnp.isfinite(log_z)
        lw = jnp.where(ok, lw - jnp.where(ok, log_z, 0.0), -jnp.log(n))
        ess = 1.0 / jnp.sum(jnp.exp(2 * lw))

        def resample(_):
            idx = systematic_resample(k_res, lw)
            return _take(moved, idx), jnp.full((n,), -jnp.log(n), jnp.float32)

        states, lw = jax.lax.cond(ess < self.resample_threshold * n, resample,
                                  lambda _: (moved, lw), None)
        return WeightedParticles(states, lw.astype(jnp.float32), ess.astype(jnp.float32),
                                 log_z.astype(jnp.float32), self.resample_threshold)
