"""Beliefs as flat float vectors a policy network reads: :func:`belief_features`.

=====================  ==========================================================
belief                 features (float32[D])
=====================  ==========================================================
``Histogram``          its probabilities ``probs`` (``[S]``)
``RockBelief``         each rock's probability of being good ``p_good`` (``[k]``)
``ObjectHistograms``   each object's probabilities, flattened (``[n * V]``)
``Gaussian``           its mean, then its covariance's diagonal (``[2 d]``)
``Particles``          the mean, then the standard deviation, over the particles of
                       each particle state flattened to floats (``[2 F]``)
``WeightedParticles``  the same, weighted by the particles' weights
=====================  ==========================================================
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from pomdpjax.beliefs import Gaussian, Histogram, Particles, WeightedParticles
from pomdpjax.beliefs.objects import ObjectHistograms
from pomdpjax.envs.rocksample import RockBelief

__all__ = ["belief_features", "flat_states"]


def flat_states(states: Any) -> jax.Array:
    """float32[N, F]: a stacked pytree of ``N`` states, each flattened to floats
    (leaves in pytree order)."""
    leaves = jax.tree_util.tree_leaves(states)
    n = leaves[0].shape[0]
    return jnp.concatenate([jnp.reshape(x, (n, -1)).astype(jnp.float32) for x in leaves], axis=1)


def _moments(x: jax.Array, w: jax.Array) -> jax.Array:
    """Weighted mean and standard deviation over axis 0 of ``x`` [N, F]; ``w`` [N]
    sums to one."""
    mean = w @ x
    var = w @ jnp.square(x - mean)
    return jnp.concatenate([mean, jnp.sqrt(jnp.maximum(var, 0.0))])


def belief_features(belief: Any) -> jax.Array:
    """The belief as a float32 vector (the table in the module docstring).

    Raises:
      TypeError: a belief of another type (give ``BeliefObservation`` a
        ``features`` function for it).
    """
    if isinstance(belief, Histogram):
        return jnp.asarray(belief.probs, jnp.float32)
    if isinstance(belief, RockBelief):
        return jnp.asarray(belief.p_good, jnp.float32)
    if isinstance(belief, ObjectHistograms):
        return jnp.ravel(belief.probs).astype(jnp.float32)
    if isinstance(belief, Gaussian):
        return jnp.concatenate([belief.mean, jnp.diagonal(belief.cov)]).astype(jnp.float32)
    if isinstance(belief, Particles):
        x = flat_states(belief.states)
        return _moments(x, jnp.full((x.shape[0],), 1.0 / x.shape[0], jnp.float32))
    if isinstance(belief, WeightedParticles):
        return _moments(flat_states(belief.states), jax.nn.softmax(belief.log_weights))
    raise TypeError(f"belief_features: no features for a {type(belief).__name__} belief; pass "
                    "BeliefObservation(env, features=fn) with fn(belief) -> float32[D]")
