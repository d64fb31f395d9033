"""Exact (tabular) beliefs: a probability vector over enumerated states."""
from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.beliefs.base import Belief
from pomdpjax.models.protocol import check_model_action, check_observation, is_concrete
from pomdpjax.models.tabular import TabularPOMDP, validate_distribution
from pomdpjax.pytree import pytree_dataclass
from pomdpjax import sampling

__all__ = ["Histogram"]


def normalise_posterior(log_post: jax.Array, log_pred: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(probs float32[S], log_evidence float32)`` from unnormalised log
    posteriors; where the observation was impossible (evidence ``-inf``) the
    probabilities are the prediction ``exp(log_pred)``, never NaN."""
    log_z = jax.nn.logsumexp(log_post)
    ok = jnp.isfinite(log_z)
    post = jnp.where(ok, jnp.exp(log_post - jnp.where(ok, log_z, 0.0)), jnp.exp(log_pred))
    return post.astype(jnp.float32), log_z.astype(jnp.float32)


@pytree_dataclass
class Histogram(Belief):
    """An exact belief over ``S`` enumerated states, updated by Bayes' rule.

    Attributes:
      probs: float32[S], sums to one.
      states: the enumerated states, a pytree with leading axis ``S`` (for a
        tabular model, ``arange(S)``). ``sample`` returns one of them.
      log_evidence: float32 scalar, ``log p(o | b, a)`` of the last update
        (``-inf`` when the observation was impossible under the belief; the belief
        is then the predicted one, not NaN).
    """

    probs: jax.Array
    states: Any
    log_evidence: jax.Array

    @classmethod
    def create(cls, probs: Any, states: Any = None) -> "Histogram":
        """Checked constructor. ``states`` defaults to ``arange(S)``.

        Shapes are always checked; the probabilities (non-negative, summing to
        one) only when ``probs`` is concrete, so ``create`` works under ``jit``,
        ``vmap`` and ``grad``. The raw constructor ``Histogram(probs, states,
        log_evidence)`` checks nothing.
        """
        p = jnp.asarray(probs, jnp.float32)
        if p.ndim != 1:
            raise ValueError(f"probs must have shape [S], got {p.shape}")
        if is_concrete(p):
            validate_distribution(np.asarray(probs, dtype=np.float64), "probs", ("s",))
        if states is None:
            states = jnp.arange(p.shape[0], dtype=jnp.int32)
        n = jax.tree_util.tree_leaves(states)[0].shape[0]
        if n != p.shape[0]:
            raise ValueError(f"states has leading axis {n}, expected S={p.shape[0]} (len(probs))")
        return cls(p, states, jnp.zeros((), jnp.float32))

    @classmethod
    def from_model(cls, model: Any) -> "Histogram":
        """The model's initial belief over ``model.enumerate_states()`` (traceable)."""
        states = model.enumerate_states()
        if isinstance(model, TabularPOMDP):
            probs = model.b0
        else:
            probs = jnp.exp(jax.vmap(model.init_log_prob)(states))
        probs = jnp.asarray(probs / probs.sum(), jnp.float32)
        return cls(probs, states, jnp.zeros((), jnp.float32))

    def sample(self, key: jax.Array) -> Any:
        i = sampling.categorical(key, self.probs)
        return jax.tree_util.tree_map(lambda x: x[i], self.states)

    def mean(self, fn=lambda s: s) -> jax.Array:
        """Expectation of ``fn(state)`` under the belief."""
        vals = jax.vmap(fn)(self.states)
        return jnp.tensordot(self.probs, vals.astype(jnp.float32), axes=(0, 0))

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "Histogram":
        """Exact Bayes update ``b'(s') ∝ O(o|s',a) Σ_s T(s'|s,a) b(s)``; ``key`` unused.

        Concrete actions and observations are range-checked against the model's
        specs (``ValueError`` naming the argument and the valid range).
        """
        del key
        check_model_action(model, action)
        check_observation(observation, model)
        if hasattr(model, "predict") and hasattr(model, "O"):   # (sparse) tabular models
            log_pred = jnp.log(model.predict(self.probs, action))    # [S]
            log_lik = jnp.log(model.O[action, :, observation])       # [S]
        else:
            log_t = jax.vmap(lambda s: jax.vmap(
                lambda s2: model.transition_log_prob(s2, s, action))(self.states))(self.states)  # [S, S']
            log_pred = jax.nn.logsumexp(jnp.log(self.probs)[:, None] + log_t, axis=0)
            log_lik = jax.vmap(lambda s2: model.obs_log_prob(observation, s2, action))(self.states)
        post, log_z = normalise_posterior(log_pred + log_lik, log_pred)
        chex.assert_shape(post, self.probs.shape)
        return Histogram(post, self.states, log_z)
