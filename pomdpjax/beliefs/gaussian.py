"""Gaussian beliefs: Kalman filter, extended through ``jax.jacfwd``.

A model usable with :class:`Gaussian` has vector states ``float32[d]`` and exposes
its noise structure::

    transition_mean(state, action) -> float32[d]     # f(s, a)
    transition_cov(state, action)  -> float32[d, d]  # Q(s, a)
    obs_mean(state, action)        -> float32[m]     # h(s', a)
    obs_cov(state, action)         -> float32[m, m]  # R(s', a)

For linear ``f`` and ``h`` the update is the exact Kalman filter; otherwise it is
the extended Kalman filter with Jacobians from ``jax.jacfwd`` at the mean. State-
dependent covariances are evaluated at the (predicted) mean.
"""
from __future__ import annotations

from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from pomdpjax.beliefs.base import Belief
from pomdpjax.pytree import pytree_dataclass

__all__ = ["Gaussian", "kalman_update"]


def kalman_update(mean, cov, model, action, observation):
    """One (extended) Kalman predict + correct step.

    Args:
      mean: float32[d]; cov: float32[d, d]; observation: float32[m].
    Returns:
      (mean', cov', log_evidence) with ``log_evidence = log N(o; h(mu_pred), S)``.
    """
    f = lambda x: model.transition_mean(x, action)
    h = lambda x: model.obs_mean(x, action)
    mu_p = f(mean)
    F = jax.jacfwd(f)(mean)
    P_p = F @ cov @ F.T + model.transition_cov(mean, action)
    y = jnp.asarray(observation, jnp.float32) - h(mu_p)
    H = jax.jacfwd(h)(mu_p)
    Rn = model.obs_cov(mu_p, action)
    S = H @ P_p @ H.T + Rn
    S = 0.5 * (S + S.T)
    chol = jnp.linalg.cholesky(S)
    K = jax.scipy.linalg.cho_solve((chol, True), H @ P_p).T   # P_p H^T S^-1
    mu = mu_p + K @ y
    I_KH = jnp.eye(mean.shape[0], dtype=mean.dtype) - K @ H
    P = I_KH @ P_p @ I_KH.T + K @ Rn @ K.T                    # Joseph form
    P = 0.5 * (P + P.T)
    z = jax.scipy.linalg.solve_triangular(chol, y, lower=True)
    log_ev = -0.5 * (z @ z) - jnp.sum(jnp.log(jnp.diag(chol))) - 0.5 * y.shape[0] * jnp.log(2 * jnp.pi)
    return mu, P, log_ev


@pytree_dataclass
class Gaussian(Belief):
    """A multivariate normal belief ``N(mean, cov)`` over vector states.

    Attributes:
      mean: float32[d].
      cov: float32[d, d], symmetric positive semi-definite.
      log_evidence: float32 scalar of the last update.
    """

    mean: jax.Array
    cov: jax.Array
    log_evidence: jax.Array

    @classmethod
    def create(cls, mean: Any, cov: Any) -> "Gaussian":
        m = np.asarray(mean, np.float32)
        c = np.asarray(cov, np.float32)
        if m.ndim != 1:
            raise ValueError(f"mean must have shape [d], got {m.shape}")
        if c.shape != (m.shape[0], m.shape[0]):
            raise ValueError(f"cov must have shape [d={m.shape[0]}, d={m.shape[0]}], got {c.shape}")
        if not np.allclose(c, c.T, atol=1e-6):
            raise ValueError("cov must be symmetric")
        if np.linalg.eigvalsh(c.astype(np.float64)).min() < -1e-6:
            raise ValueError("cov must be positive semi-definite")
        return cls(jnp.asarray(m), jnp.asarray(c), jnp.zeros((), jnp.float32))

    def sample(self, key: jax.Array) -> jax.Array:
        d = self.mean.shape[0]
        chol = jnp.linalg.cholesky(self.cov + 1e-9 * jnp.eye(d, dtype=self.cov.dtype))
        return self.mean + chol @ jax.random.normal(key, (d,), self.mean.dtype)

    def update(self, key: jax.Array, model: Any, action: jax.Array, observation: Any) -> "Gaussian":
        del key
        mu, P, log_ev = kalman_update(self.mean, self.cov, model, action, observation)
        chex.assert_equal_shape([mu, self.mean])
        return Gaussian(mu, P, log_ev.astype(jnp.float32))
